"""Resident memory of each node at start and after 20,000 picks (lockstep, two processes).

``python -m beatup_sim.ros.node`` (``mode:=lockstep``) and ``python -m beatup_control.ros.node``
(``use_sim_time:=true``) run as two processes on a fresh ROS domain, as fast as lockstep goes,
at ``--ppm`` (default 600, near the fastest the default profile allows, to get there
quickly). The resident set size (psutil) of each process is sampled with the pick count the
loom reports on ``/diagnostics``; the table gives it at pick 100 (start, after warm-up), every
``--every`` picks, and at the end, with the growth.

    .venv/bin/python bench/memory.py [--picks 20000] [--ppm 600]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import sys
import time

from benchlib import (
    CONTROLLER_MODULE,
    REPO,
    SIM_MODULE,
    Processes,
    log,
    machine,
    node_command,
    random_domain,
    ros_env,
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=20000)
    parser.add_argument('--ppm', type=float, default=600.0)
    parser.add_argument('--every', type=int, default=2000)
    parser.add_argument('--json', type=Path, default=REPO / 'bench' / 'results' / 'memory.json')
    args = parser.parse_args(argv)
    env = ros_env(random_domain())
    os.environ.update({k: env[k] for k in ('ROS_DOMAIN_ID', 'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                           'ROS_LOG_DIR')})
    from diagnostic_msgs.msg import DiagnosticArray
    import psutil
    import rclpy
    from rclpy.context import Context

    from beatup_common.interfaces import DIAGNOSTICS, QOS

    info = machine()
    log(f'{info["nproc"]} cores ({info["cpu"]}), load {info["loadavg"]}, domain '
        f'{env["ROS_DOMAIN_ID"]}')
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    node = rclpy.create_node('bench_memory', context=ctx)
    pick = [-1]

    def on_diag(msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name.endswith('loom_sim'):
                for kv in status.values:
                    if kv.key == 'pick':
                        pick[0] = int(kv.value)

    node.create_subscription(DiagnosticArray, DIAGNOSTICS, on_diag, QOS[DIAGNOSTICS])
    from rclpy.executors import SingleThreadedExecutor
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(node)
    rows = []
    physics = {'picks_per_minute': args.ppm}
    t_start = time.monotonic()
    try:
        with Processes() as procs:
            sim = procs.start(node_command(SIM_MODULE, {'mode': 'lockstep', **physics}), env)
            ctl = procs.start(node_command(CONTROLLER_MODULE, {'use_sim_time': True,
                                                                **physics}), env)
            ps = {'loom_sim': psutil.Process(sim.pid),
                  'beatup_controller': psutil.Process(ctl.pid)}
            marks = [100] + list(range(args.every, args.picks + 1, args.every))
            if marks[-1] != args.picks:
                marks.append(args.picks)
            shown = 0.0
            while marks:
                executor.spin_once(timeout_sec=0.2)
                if sim.poll() is not None or ctl.poll() is not None:
                    raise RuntimeError('a node ended early')
                if pick[0] >= marks[0]:
                    row = {'pick': pick[0], 't': time.monotonic() - t_start,
                           'load1': os.getloadavg()[0]}
                    for name, p in ps.items():
                        row[name] = p.memory_info().rss
                    rows.append(row)
                    marks.pop(0)
                    log(f'  pick {pick[0]}: loom_sim {row["loom_sim"] / 2**20:.1f} MiB, '
                        f'controller {row["beatup_controller"] / 2**20:.1f} MiB, '
                        f'{row["t"]:.0f} s, load {row["load1"]:.2f}')
                if time.monotonic() - shown > 30:
                    shown = time.monotonic()
                    log(f'  ... pick {pick[0]}/{args.picks}, {shown - t_start:.0f} s')
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    first, last = rows[0], rows[-1]
    elapsed = last['t'] - first['t']
    print(f'Lockstep, two processes, {args.ppm:g} ppm: picks {first["pick"]} to '
          f'{last["pick"]} took {elapsed:.0f} s ({(last["pick"] - first["pick"]) / elapsed:.1f} '
          f'picks/s); machine {info["nproc"]} cores, load at the end {last["load1"]:.2f}.\n')
    print('| pick | s | loom_sim RSS MiB | beatup_controller RSS MiB | load1 |')
    print('|---|---|---|---|---|')
    for r in rows:
        print(f"| {r['pick']} | {r['t']:.0f} | {r['loom_sim'] / 2**20:.1f} | "
              f"{r['beatup_controller'] / 2**20:.1f} | {r['load1']:.2f} |")
    print(f"| growth | | {(last['loom_sim'] - first['loom_sim']) / 2**20:+.1f} | "
          f"{(last['beatup_controller'] - first['beatup_controller']) / 2**20:+.1f} | |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'machine': info, 'ppm': args.ppm, 'rows': rows}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
