"""The 1 kHz loop over DDS against the rclpy floor: ``loom_sim`` + ``beatup_controller``.

Runs, in one invocation and on one fresh ROS domain, the realtime loom (``python -m
beatup_sim.ros.node``, config/loom.yaml, ``mode:=realtime``, 1 kHz) against

1. ``echo``: a bare rclpy node (this file with ``--echo``) that answers each
   ``joint_states`` with a ``joint_commands`` message and computes nothing: the same message
   types, QoS (``beatup_common.interfaces.QOS``; ``joint_states`` read with the
   controller's depth 1, ``CONTROL_STATE_QOS``: a late echo answers the newest state, as
   the controller does), executor and spin loop (``beatup_common.ros.executors``) as the
   controller; the baseline;
2. ``controller``: ``python -m beatup_control.ros.node`` with config/loom.yaml and
   config/controller.yaml (autostart, closed loop, Ruckig re-plan after every impact);

each for ``--seconds`` (default 60) after a 3 s warm-up, each as its own pair of processes.
Extra controller variants can be added (``--variant publish_reference:=false``).

Timing comes from the nodes' opt-in traces (``BEATUP_TRACE``, :mod:`beatup_common.ros.trace`):
the loom keeps the monotonic time of every state it sends and every command it receives,
the responder the time its state callback starts and ends and the time its command publish
returns. From them: the round trip from the state's stamp (the instant the period was due)
and from the state's send to the command's arrival at the loom, the periods whose command
did not arrive before the next state (not served), and the responder's compute per cycle.
CPU per process and the machine's load are sampled by psutil twice a second. A measurement
during which other users kept more than ``--max-others`` cores busy is repeated (up to
``--retries`` times) and the quietest attempt kept; every attempt is in the JSON.

    .venv/bin/python bench/loop_latency.py                 # 60 s each, table on stdout
    .venv/bin/python bench/loop_latency.py --seconds 20 --variant publish_reference:=false
    .venv/bin/python bench/loop_latency.py --baseline /path/to/previous/src  # before/after
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time
from typing import Any

from benchlib import (
    CONTROLLER_MODULE,
    REPO,
    SIM_MODULE,
    Processes,
    Sampler,
    load_traces,
    log,
    loop_stats,
    machine,
    node_command,
    pct,
    random_domain,
    ros_env,
    shown,
)
import numpy as np

READY = {'echo': 'echo ready', 'controller': 'active: DRRD starts'}


def echo_main() -> int:
    """Run the baseline responder: answer each joint_states with joint_commands."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from sensor_msgs.msg import JointState

    from beatup_common.interfaces import CONTROL_STATE_QOS, JOINT_COMMANDS, JOINT_STATES, QOS
    from beatup_common.ros.executors import make_executor, spin
    from beatup_common.ros.messages import new_command_message
    from beatup_common.ros.trace import LoopTrace

    rclpy.init()
    node = rclpy.create_node('bench_echo')
    try:
        trace = LoopTrace.from_env(node.get_fully_qualified_name())
        pub = node.create_publisher(JointState, JOINT_COMMANDS, QOS[JOINT_COMMANDS])
        send = pub.publish if trace is None else trace.wrap('command', pub.publish)
        cmd = new_command_message()

        def on_state(msg: JointState) -> None:
            cmd.header.stamp = msg.header.stamp
            send(cmd)

        cb = on_state if trace is None else trace.wrap('state', on_state)
        node.create_subscription(JointState, JOINT_STATES, cb, CONTROL_STATE_QOS)
        executor = make_executor()
        executor.add_node(node)
        node.get_logger().info('echo ready')
        spin(executor)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


def _wait_for(path: Path, text: str, timeout: float, procs: list) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors='replace'):
            return time.monotonic()
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f'a process ended before "{text}": see {path}')
        time.sleep(0.1)
    raise TimeoutError(f'"{text}" not seen within {timeout:g} s: see {path}')


def measure(kind: str, seconds: float, domain: int, params: dict[str, str] | None = None,
            skip: float = 3.0, label: str | None = None,
            pythonpath: str | None = None) -> dict[str, Any]:
    """One loom + responder pair for ``skip + seconds``; return the stats and the load."""
    label = label or kind
    with tempfile.TemporaryDirectory(prefix='beatup-trace-') as tmp:
        trace = Path(tmp) / 'trace'
        extra = {'BEATUP_TRACE': str(trace)}
        if pythonpath:
            extra['PYTHONPATH'] = pythonpath
        env = ros_env(domain, **extra)
        errlog = Path(tmp) / 'responder.log'
        with Processes() as procs:
            sim = procs.start(node_command(SIM_MODULE, {'mode': 'realtime'}), env)
            if kind == 'echo':
                cmd = [sys.executable, __file__, '--echo']
            else:
                cmd = node_command(CONTROLLER_MODULE, params)
            with open(errlog, 'w') as err:
                resp = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err)
            procs.procs.append(resp)
            with Sampler([sim.pid, resp.pid]) as sampler:
                _wait_for(errlog, READY[kind], 60.0, [sim, resp])
                t_ready = time.monotonic()
                end = t_ready + skip + seconds + 0.5
                shown = t_ready
                while time.monotonic() < end:
                    time.sleep(0.2)
                    if any(p.poll() is not None for p in (sim, resp)):
                        raise RuntimeError(f'{label}: a node ended early (see {errlog})')
                    if time.monotonic() - shown >= 10.0:
                        shown = time.monotonic()
                        s = sampler.samples[-1]
                        log(f'    {label}: {shown - t_ready - skip:5.1f}/{seconds:g} s, '
                            f'load {s.load1:.2f}')
                codes = procs.stop()
        traces = load_traces(trace)
    sim_t = traces.get('loom_sim')
    resp_t = traces.get('bench_echo' if kind == 'echo' else 'beatup_controller')
    if sim_t is None or resp_t is None:
        raise RuntimeError(f'{label}: traces missing ({sorted(traces)}), exit codes {codes}')
    stats = loop_stats(sim_t, resp_t, skip=skip, seconds=seconds)
    load = sampler.window(stats['t_start'], stats['t_end'])
    stats['cpu_sim'] = load['cpu'].get(sim.pid, float('nan'))
    stats['cpu_responder'] = load['cpu'].get(resp.pid, float('nan'))
    stats.update(label=label, kind=kind, load1=load['load1'], load1_max=load['load1_max'],
                 others=load['others'], machine_busy=load['machine'], exit_codes=codes)
    return stats


def quiet_measure(kind: str, args: argparse.Namespace, domain: int,
                  params: dict[str, str] | None = None, label: str | None = None,
                  pythonpath: str | None = None
                  ) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Measure, repeating while other users kept the machine busy; keep the quietest."""
    attempts = []
    for attempt in range(args.retries + 1):
        log(f'  {label or kind}: attempt {attempt + 1} (load now {_load():.2f})')
        r = measure(kind, args.seconds, domain, params, label=label, pythonpath=pythonpath)
        log(f'  {label or kind}: served {100 * r["served_rate"]:.3f} %, round trip p50 '
            f'{np.median(r["rt_send_us"]):.0f} us, others busy {r["others"]:.2f} cores, '
            f'load {r["load1"]:.2f}')
        attempts.append(r)
        if r['others'] <= args.max_others:
            break
    best = min(attempts, key=lambda r: r['others'])
    return best, attempts


def _load() -> float:
    return os.getloadavg()[0]


def summary(r: dict[str, Any]) -> dict[str, Any]:
    """Return the JSON-able numbers of one measurement."""
    keys = ('label', 'kind', 'window_s', 'periods', 'served', 'unserved', 'served_rate',
            'longest_unserved_run', 'skipped_by_timer', 'answered', 'cpu_sim',
            'cpu_responder', 'load1', 'load1_max', 'others', 'machine_busy')
    out = {k: r[k] for k in keys}
    for name in ('rt_stamp_us', 'rt_send_us', 'timer_late_us', 'callback_us',
                 'in_to_command_us'):
        if name in r:
            p50, p99, p999, mx = pct(r[name])
            out[name] = {'p50': p50, 'p99': p99, 'p99.9': p999, 'max': mx}
    return out


def plot_cdf(results: list[dict[str, Any]], path: Path) -> None:
    """CDF of the round trip (stamp to arrival, and send to arrival) per measurement."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 4.2))
    colors = {'echo': 'tab:gray', 'controller': 'tab:blue'}
    for i, r in enumerate(results):
        color = colors.get(r['label'], f'C{i + 2}')
        for key, style, what in (('rt_stamp_us', '-', 'from stamp'),
                                 ('rt_send_us', ':', 'from send')):
            v = np.sort(r[key])
            if v.size == 0:
                continue
            y = np.arange(1, v.size + 1) / v.size
            ax.plot(v, y, style, color=color, label=f'{r["label"]} ({what})')
    ax.set_xscale('log')
    ax.set_xlabel('round trip to the command\'s arrival at loom_sim [µs]')
    ax.set_ylabel('fraction of periods')
    ax.set_ylim(0, 1.0)
    ax.grid(True, which='both', alpha=0.3)
    ax.legend(loc='lower right', fontsize=8)
    ax.set_title('1 kHz loop over DDS: beatup_controller vs bare rclpy echo')
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(rows: list[dict[str, Any]], base: dict[str, Any]) -> str:
    """Return the results table, with ratios against the echo (``base``)."""
    lines = [
        '| responder | window s | round trip p50 / p99 / p99.9 / max µs | x echo p50 | '
        'x echo p99 | from stamp p50 / p99 µs | served % | not served (longest run) | '
        'compute p50 / p99 µs | callback p50 / p99 µs | CPU loom / responder % | load1 | '
        'others busy cores |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    b = base['rt_send_us']
    nan = float('nan')
    for r in rows:
        s, d = r['rt_send_us'], r['rt_stamp_us']
        c, cb = r.get('in_to_command_us', {}), r.get('callback_us', {})
        lines.append(
            f"| {r['label']} | {r['window_s']:.1f} | {s['p50']:.0f} / {s['p99']:.0f} / "
            f"{s['p99.9']:.0f} / {s['max']:.0f} | {s['p50'] / b['p50']:.2f} | "
            f"{s['p99'] / b['p99']:.2f} | {d['p50']:.0f} / {d['p99']:.0f} | "
            f"{100 * r['served_rate']:.3f} | {r['unserved']} ({r['longest_unserved_run']}) | "
            f"{c.get('p50', nan):.1f} / {c.get('p99', nan):.1f} | "
            f"{cb.get('p50', nan):.1f} / {cb.get('p99', nan):.1f} | "
            f"{100 * r['cpu_sim']:.0f} / {100 * r['cpu_responder']:.0f} | "
            f"{r['load1']:.2f} | {r['others']:.2f} |")
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=60.0,
                        help='measured seconds per responder (default 60)')
    parser.add_argument('--variant', action='append', default=[], metavar='NAME:=VALUE',
                        help='also run the controller with this parameter (repeatable; '
                        'comma-separate several parameters for one variant)')
    parser.add_argument('--retries', type=int, default=1,
                        help='repeat a measurement this often while the machine was busy')
    parser.add_argument('--max-others', type=float, default=0.35,
                        help='cores other users may keep busy during a kept measurement')
    parser.add_argument('--json', type=Path, default=REPO / 'bench' / 'results' /
                        'loop_latency.json', help='write the results here')
    parser.add_argument('--plot', type=Path, default=REPO / 'docs' / 'loop_latency_cdf.png')
    parser.add_argument('--baseline', type=Path, default=None,
                        help='also run the controller of this source tree (its PYTHONPATH, '
                        'e.g. a checkout of the previous release\'s src)')
    parser.add_argument('--echo', action='store_true', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.echo:
        return echo_main()
    domain = random_domain()
    info = machine()
    log(f'ROS_DOMAIN_ID {domain}, {info["nproc"]} cores ({info["cpu"]}), load '
        f'{info["loadavg"]}')
    plan: list[tuple[str, str, dict[str, str] | None, str | None]] = [
        ('echo', 'echo', None, None), ('controller', 'controller', None, None)]
    if args.baseline is not None:
        plan.append(('controller', 'baseline controller', None, str(args.baseline)))
    for v in args.variant:
        params = dict(item.split(':=', 1) for item in v.split(','))
        plan.append(('controller', f'controller {v}', params, None))
    kept, everything = [], []
    for i, (kind, label, params, path) in enumerate(plan, 1):
        log(f'[{i}/{len(plan)}] {label}, {args.seconds:g} s')
        best, attempts = quiet_measure(kind, args, domain, params, label, path)
        kept.append(best)
        everything.append([summary(a) for a in attempts])
    rows = [summary(r) for r in kept]
    print(markdown(rows, rows[0]))
    plot_cdf(kept, args.plot)
    log(f'plot: {shown(args.plot)}')
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'machine': info, 'seconds': args.seconds,
                                     'domain': domain, 'kept': rows,
                                     'attempts': everything}, indent=1))
    log(f'json: {shown(args.json)}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
