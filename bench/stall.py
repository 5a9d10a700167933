"""A stalled loom process, and whether the beat-up sees it.

Runs the realtime loom and the controller (config/loom.yaml, config/controller.yaml) as two
processes on a fresh domain and stops the loom's process (SIGSTOP) for ``--stall`` seconds
(default 0.334), ``--stalls`` times, ``--every`` seconds apart (not a multiple of the pick, so
the stalls fall at different phases), then lets it go on (SIGCONT). This process listens to
``beater/impact`` and ``/diagnostics``.

Per stall: the loom's ``overruns`` and ``skipped_periods`` (from its last status), and the
impact velocities of the picks from the stall to 1 s after it, against the set point. With
``--baseline DIR`` the nodes of another source tree run the same stalls first (their loom
skipped a long lag: stamps jumped, the physics stood still).

    .venv/bin/python bench/stall.py [--stalls 6] [--baseline /path/to/previous/src]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import signal
import sys
import threading
import time
from typing import Any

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

SET_POINT = 3.0  # config/controller.yaml beat_up_velocity [rad/s]


def _listen(domain: int, stop: threading.Event, out: dict[str, list]) -> None:
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    from diagnostic_msgs.msg import DiagnosticArray
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Float64MultiArray

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_stall', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)

    def on_impact(m: Float64MultiArray) -> None:
        out['impacts'].append((time.monotonic(), int(m.data[1]), abs(m.data[3])))

    def on_diag(m: DiagnosticArray) -> None:
        for s in m.status:
            if s.name.endswith('loom_sim'):
                v = {kv.key: kv.value for kv in s.values}
                out['loom'].append((time.monotonic(), int(v.get('overruns', 0)),
                                    int(v.get('skipped_periods', 0))))

    node.create_subscription(Float64MultiArray, 'beater/impact', on_impact,
                             QoSProfile(depth=1000))
    node.create_subscription(DiagnosticArray, '/diagnostics', on_diag, 100)
    try:
        while not stop.is_set():
            ex.spin_once(timeout_sec=0.05)
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def measure(label: str, args: argparse.Namespace, pythonpath: str | None) -> dict[str, Any]:
    domain = random_domain()
    extra = {'PYTHONPATH': pythonpath} if pythonpath else {}
    env = ros_env(domain, **extra)
    out: dict[str, list] = {'impacts': [], 'loom': []}
    stop = threading.Event()
    listener = threading.Thread(target=_listen, args=(domain, stop, out))
    listener.start()
    stalls = []
    try:
        with Processes() as procs:
            sim = procs.start(node_command(SIM_MODULE, {'mode': 'realtime',
                                                        'diagnostics_rate': 10.0}), env)
            procs.start(node_command(CONTROLLER_MODULE), env)
            deadline = time.monotonic() + 60
            while len(out['impacts']) < 5:
                if time.monotonic() > deadline:
                    raise RuntimeError(f'{label}: no picks')
                time.sleep(0.1)
            for i in range(args.stalls):
                time.sleep(args.every)
                t0 = time.monotonic()
                os.kill(sim.pid, signal.SIGSTOP)
                time.sleep(args.stall)
                os.kill(sim.pid, signal.SIGCONT)
                stalls.append((t0, time.monotonic()))
                log(f'  {label}: stall {i + 1}/{args.stalls}')
            time.sleep(1.5)
    finally:
        stop.set()
        listener.join()
    rows = []
    imp = out['impacts']
    for t0, t1 in stalls:
        after = [(p, v) for t, p, v in imp if t0 <= t <= t1 + 1.0]
        before = [(o, s) for t, o, s in out['loom'] if t < t0]
        later = [(o, s) for t, o, s in out['loom'] if t > t1 + 0.2]
        d_over = later[0][0] - before[-1][0] if before and later else None
        d_skip = later[0][1] - before[-1][1] if before and later else None
        v = [x for _, x in after]
        err = max((abs(x / SET_POINT - 1.0) for x in v), default=float('nan'))
        picks = [p for p, _ in after]
        window = [p for t, p, _ in imp if t0 - 0.5 <= t <= t1 + 1.0]
        missing = ([p for p in range(min(window), max(window) + 1) if p not in window]
                   if window else [])
        rows.append({'stall_s': t1 - t0, 'overruns': d_over, 'skipped_periods': d_skip,
                     'impacts': v, 'picks': picks, 'picks_without_impact': missing,
                     'worst_error': err})
    quiet = [v for t, _, v in imp if not any(a - 0.5 <= t <= b + 1.0 for a, b in stalls)]
    return {'label': label, 'stalls': rows,
            'undisturbed_worst_error': max(abs(x / SET_POINT - 1.0) for x in quiet[3:])}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--stall', type=float, default=0.334)
    parser.add_argument('--stalls', type=int, default=6)
    parser.add_argument('--every', type=float, default=2.3)
    parser.add_argument('--baseline', type=Path, default=None)
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' / 'stall')
    args = parser.parse_args(argv)
    info = machine()
    runs = []
    if args.baseline is not None:
        runs.append(measure('baseline', args, str(args.baseline)))
    runs.append(measure('this tree', args, None))
    lines = [f'Loom process stopped {args.stall:g} s, {args.stalls} times {args.every:g} s '
             f'apart; load1 {info["loadavg"][0]:.2f} at start.',
             f'Command: `.venv/bin/python bench/stall.py --stalls {args.stalls}'
             f'{" --baseline <previous src>" if args.baseline else ""}`.', '',
             '| nodes | stall | overruns | skipped periods | impact velocities within 1 s '
             'after (rad/s) | worst error % | picks without a beat-up |',
             '|---|---|---|---|---|---|---|']
    for r in runs:
        for i, s in enumerate(r['stalls'], 1):
            v = ', '.join(f'{x:.3f}' for x in s['impacts'])
            lines.append(f"| {r['label']} | {i} ({1e3 * s['stall_s']:.0f} ms) | "
                         f"{s['overruns']} | {s['skipped_periods']} | {v} | "
                         f"{100 * s['worst_error']:.1f} | {len(s['picks_without_impact'])} |")
        lines.append(f"| {r['label']} | none | | | (the other picks) | "
                     f"{100 * r['undisturbed_worst_error']:.1f} | |")
    table = '\n'.join(lines) + '\n'
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(table)
    args.out.with_suffix('.json').write_text(json.dumps({'machine': info, 'runs': runs},
                                                         indent=1, default=float))
    return 0


if __name__ == '__main__':
    sys.exit(main())
