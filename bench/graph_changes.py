"""The realtime loop while participants join and leave: stock DDS transports against beatup's.

Runs, in one invocation, the realtime loom (``python -m beatup_sim.ros.node``) and the
controller (``python -m beatup_control.ros.node``), both with config/loom.yaml and
config/controller.yaml, once per variant, each variant on its own fresh ROS domain:

- ``stock``: ``BEATUP_DDS_PROFILE=off``, rmw_fastrtps's LOCALHOST transports (shared memory
  and UDPv4), as any ROS 2 node has them;
- ``udp``: the default of every beatup executable (:mod:`beatup_common.dds`): UDPv4 bound to
  127.0.0.1, no shared memory, discovery on this host (config/fastdds_localhost.xml);
- ``stock+rt``, ``udp+rt`` (with ``--realtime``): the same with ``thread_priority:=50`` on
  both nodes (SCHED_FIFO: needs root or CAP_SYS_NICE; refused, the nodes log it and run at
  the default priority);
- ``udp/no-dds``, ``udp+rt/no-dds``: the controls: ``udp`` and ``udp+rt`` with joiners that
  start the same Python process and import rclpy but create no participant, so that what a
  join costs in CPU is told apart from what the graph change does.

While the loop runs, a busy-loop process keeps one core busy and ``--joins`` participants
join the graph one after the other, each in a fresh process with the stock transports, as a
``ros2`` command does: it waits until it has discovered both nodes, stays ``--stay`` s,
leaves, and the next one starts ``--pause`` s later.

Timing comes from the nodes' traces (``BEATUP_TRACE``): the stamps of the states the loom
sent (a gap of more than one period is a period the loom's timer skipped), the round trip of
each state to the command answering it, and the periods served (the command arrived before
the next state). The controller's log gives its stale-state events and new time lines, the
loom's log its watchdog trips after the start.

    .venv/bin/python bench/graph_changes.py                     # stock and udp, 20 joins
    .venv/bin/python bench/graph_changes.py --joins 12 --variants stock,udp,udp/no-dds \
        --realtime --markdown                                   # bench/results/graph_changes.md

``--joiner`` runs one joining participant (used by this script and tests/test_graph_changes.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import subprocess
import sys
import tempfile
import time
from typing import Any

from benchlib import (
    CONTROLLER_MODULE,
    PERIOD_NS,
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
)
import numpy as np

NODES = ('loom_sim', 'beatup_controller')
VARIANTS = {
    'stock': ({'BEATUP_DDS_PROFILE': 'off'}, {}),
    'udp': ({}, {}),
    'stock+rt': ({'BEATUP_DDS_PROFILE': 'off'}, {'thread_priority': 50}),
    'udp+rt': ({}, {'thread_priority': 50}),
}
#: Variants whose joiners start a process like the others but create no participant.
CONTROLS = {'udp/no-dds': 'udp', 'udp+rt/no-dds': 'udp+rt'}
#: /diagnostics counters compared before and after the joins: (node, key).
COUNTERS = (('loom_sim', 'watchdog_trips'), ('loom_sim', 'overruns'),
            ('loom_sim', 'skipped_periods'), ('beatup_controller', 'resyncs'),
            ('beatup_controller', 'stale_events'), ('beatup_controller', 'missed_periods'))
#: Printed by the controller once it runs the loop (its log, at start).
READY = 'active: DRRD starts'
BUSY = 'while True: pass'


def joiner_main(stay: float, timeout: float = 20.0, participant: bool = True) -> int:
    """Join the graph with the stock transports, wait for both nodes, stay, leave.

    Prints ``met <seconds>`` (time from init to discovering both nodes) and returns 0, or 1
    when the nodes were not discovered within ``timeout``. Without ``participant`` (the
    control: the CPU a join costs, without the graph change) it imports rclpy, stays and
    prints ``met 0``.
    """
    import rclpy

    if not participant:
        time.sleep(stay)
        print('met 0', flush=True)
        return 0
    t0 = time.monotonic()
    rclpy.init()
    node = rclpy.create_node('graph_joiner')
    met = None
    try:
        deadline = t0 + timeout
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.02)
            names = {n for n, _ in node.get_node_names_and_namespaces()}
            if set(NODES) <= names:
                met = time.monotonic() - t0
                break
        end = time.monotonic() + stay
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.02)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    print(f'met {met}' if met is not None else 'met none', flush=True)
    return 0 if met is not None else 1


def joiner_command(stay: float, participant: bool = True) -> list[str]:
    """Return the command line of one joining participant (or of the no-DDS control)."""
    return [sys.executable, str(Path(__file__).resolve()), '--joiner', '--stay', str(stay)
            ] + ([] if participant else ['--no-participant'])


def wait_for(path: Path, text: str, timeout: float, procs: list) -> None:
    """Wait until ``text`` is in the file ``path``; raise if a process of ``procs`` ends."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors='replace'):
            return
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f'a process ended before "{text}": see {path}')
        time.sleep(0.1)
    raise TimeoutError(f'"{text}" not seen within {timeout:g} s: see {path}')


class DiagnosticsWatch:
    """The latest /diagnostics values of each node, received in a thread of this process."""

    def __init__(self, domain: int) -> None:
        import threading

        from diagnostic_msgs.msg import DiagnosticArray
        import rclpy
        from rclpy.context import Context

        from beatup_common.interfaces import DIAGNOSTICS, QOS
        from beatup_common.ros.executors import make_executor

        self.latest: dict[str, dict[str, str]] = {}
        self._context = Context()
        rclpy.init(context=self._context, domain_id=domain)
        self._node = rclpy.create_node('graph_changes_watch', context=self._context)
        self._node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_array,
                                       QOS[DIAGNOSTICS])
        self._executor = make_executor(self._context, 'single')
        self._executor.add_node(self._node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _on_array(self, msg: Any) -> None:
        for status in msg.status:
            name = status.name.split(':')[0].strip().lstrip('/')
            self.latest[name] = {kv.key: kv.value for kv in status.values}

    def _spin(self) -> None:
        while not self._stop.is_set():
            self._executor.spin_once(timeout_sec=0.1)

    def value(self, node: str, key: str) -> int:
        """Return an integer value of the last status of ``node`` (-1: none received)."""
        try:
            return int(float(self.latest[node][key]))
        except (KeyError, ValueError):
            return -1

    def close(self) -> None:
        """Stop the thread and shut the context down."""
        import rclpy

        self._stop.set()
        self._thread.join()
        self._executor.shutdown()
        self._node.destroy_node()
        rclpy.try_shutdown(context=self._context)


def stamp_gaps(states: np.ndarray) -> np.ndarray:
    """Return the gaps between consecutive state stamps, in control periods."""
    return np.diff(states[:, 0]) / PERIOD_NS


def run(label: str, joins: int, *, env_extra: dict[str, str] | None = None,
        params: dict[str, Any] | None = None, stay: float = 0.5, pause: float = 0.5,
        busy: bool = True, warmup: float = 3.0, folder: Path | None = None,
        progress: bool = True, participant: bool = True) -> dict[str, Any]:
    """Run the loom and the controller while ``joins`` participants join; return the numbers.

    ``folder`` keeps the logs and traces (default: a temporary folder, removed).
    """
    with tempfile.TemporaryDirectory(prefix='beatup-graph-') as tmp:
        out = Path(folder or tmp)
        out.mkdir(parents=True, exist_ok=True)
        return _run(label, joins, out, env_extra or {}, params or {}, stay, pause, busy,
                    warmup, progress, participant)


def _run(label: str, joins: int, out: Path, env_extra: dict[str, str],
         params: dict[str, Any], stay: float, pause: float, busy: bool, warmup: float,
         progress: bool, participant: bool) -> dict[str, Any]:
    trace = out / f'trace-{label.replace("/", "-")}'
    domain = random_domain()
    env = ros_env(domain, BEATUP_TRACE=str(trace), **env_extra)
    joiner_env = {k: v for k, v in env.items() if k not in ('BEATUP_TRACE', 'BEATUP_DDS_PROFILE')}
    logs = {name: out / f'{label.replace("/", "-")}-{name}.log' for name in NODES}
    met: list[float | None] = []
    watch = DiagnosticsWatch(domain)
    with Processes() as procs:
        started = []
        for name, module in zip(NODES, (SIM_MODULE, CONTROLLER_MODULE)):
            node_params = dict(params, mode='realtime') if name == 'loom_sim' else params
            with open(logs[name], 'w') as f:
                p = subprocess.Popen(node_command(module, node_params), env=env,
                                     stdout=f, stderr=subprocess.STDOUT)
            procs.procs.append(p)
            started.append(p)
        wait_for(logs['beatup_controller'], READY, 60.0, started)
        if busy:
            procs.start([sys.executable, '-c', BUSY], env)
        with Sampler([p.pid for p in started]) as sampler:
            time.sleep(warmup)
            start_counts = {(node, key): watch.value(node, key) for node, key in COUNTERS}
            t_joins = time.monotonic()
            for i in range(joins):
                if any(p.poll() is not None for p in started):
                    raise RuntimeError(f'{label}: a node ended (see {out})')
                done = subprocess.run(joiner_command(stay, participant), env=joiner_env,
                                      capture_output=True, text=True, timeout=60)
                words = done.stdout.split()
                met.append(float(words[1]) if words[:1] == ['met'] and words[1] != 'none'
                           else None)
                if progress:
                    log(f'    {label}: join {i + 1}/{joins}')
                time.sleep(pause)
            t_end = time.monotonic()
            time.sleep(2.5)  # one more /diagnostics report (1 Hz) after the last join
        before = dict(start_counts)
        after = {(node, key): watch.value(node, key) for node, key in COUNTERS}
        codes = procs.stop()
    watch.close()
    traces = load_traces(trace)
    sim, ctl = traces.get('loom_sim'), traces.get('beatup_controller')
    if sim is None or ctl is None:
        raise RuntimeError(f'{label}: traces missing ({sorted(traces)}), exit codes {codes}')
    skip = (t_joins * 1e9 - sim['command'][0, 1]) * 1e-9
    stats = loop_stats(sim, ctl, skip=skip, seconds=t_end - t_joins)
    window = (sim['state'][:, 1] >= t_joins * 1e9) & (sim['state'][:, 1] < t_end * 1e9)
    gaps = stamp_gaps(sim['state'][window])
    load = sampler.window(t_joins, t_end)
    ctl_log = logs['beatup_controller'].read_text(errors='replace')
    sim_log = logs['loom_sim'].read_text(errors='replace')
    return {
        'label': label, 'joins': joins, 'met': met, 'exit_codes': codes,
        'seconds': t_end - t_joins, 'periods': stats['periods'], 'served': stats['served'],
        'served_rate': stats['served_rate'],
        'longest_unserved_run': stats['longest_unserved_run'],
        'max_command_age': stats['max_command_age'],
        'skipped_by_timer': stats['skipped_by_timer'],
        'max_stamp_gap': float(gaps.max()) if gaps.size else float('nan'),
        'stamp_gaps_over_5': int((gaps > 5).sum()),
        'new_time_lines': ctl_log.count('new time line'),
        'stale_events': ctl_log.count('state stale'),
        'diagnostics': {f'{node}.{key}': after[(node, key)] - before[(node, key)]
                        for node, key in COUNTERS},
        'diagnostics_before': {f'{node}.{key}': v for (node, key), v in before.items()},
        'diagnostics_after': {f'{node}.{key}': v for (node, key), v in after.items()},
        'rt_send_us': stats['rt_send_us'], 'rt_stamp_us': stats['rt_stamp_us'],
        'load1': load['load1'], 'machine_busy': load['machine'], 'others': load['others'],
        'cpu': {name: load['cpu'].get(p.pid, float('nan')) for name, p in zip(NODES, started)},
        'realtime_log': [line for line in (sim_log + ctl_log).splitlines()
                         if 'real time:' in line or 'DDS transports' in line],
    }


def summary(r: dict[str, Any]) -> dict[str, Any]:
    """Return the JSON-able numbers of one run."""
    out = {k: v for k, v in r.items() if k not in ('rt_send_us', 'rt_stamp_us')}
    for name in ('rt_send_us', 'rt_stamp_us'):
        p50, p99, p999, mx = pct(r[name])
        out[name] = {'p50': p50, 'p99': p99, 'p99.9': p999, 'max': mx}
    return out


def markdown(results: list[dict[str, Any]], command: str) -> str:
    """Return the results as a markdown table (a row per variant)."""
    lines = [f'`{command}`', '',
             '| variant | joins | periods | served | skipped by the loom | max stamp gap '
             '[periods] | gaps > 5 | watchdog trips | new time lines | stale events | round '
             'trip p50 / p99 / max [us] | busy cores |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in results:
        s = summary(r)
        rt = s['rt_send_us']
        lines.append(
            f"| {r['label']} | {r['joins']} | {r['periods']} | "
            f"{100 * r['served_rate']:.3f} % | {r['skipped_by_timer']} | "
            f"{r['max_stamp_gap']:.0f} | {r['stamp_gaps_over_5']} | "
            f"{r['diagnostics']['loom_sim.watchdog_trips']} | {r['new_time_lines']} | "
            f"{r['stale_events']} | {rt['p50']:.0f} / {rt['p99']:.0f} / {rt['max']:.0f} | "
            f"{r['machine_busy']:.2f} |")
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    """Entry point (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--joiner', action='store_true', help='run one joining participant')
    ap.add_argument('--stay', type=float, default=0.5, help='seconds a joiner stays')
    ap.add_argument('--no-participant', action='store_true',
                    help='with --joiner: the control, no participant')
    ap.add_argument('--joins', type=int, default=20, help='joins per variant')
    ap.add_argument('--pause', type=float, default=0.5, help='seconds between joins')
    ap.add_argument('--variants', default='stock,udp', help='comma-separated, of: '
                    + ', '.join([*VARIANTS, *CONTROLS]))
    ap.add_argument('--realtime', action='store_true',
                    help='add the stock+rt and udp+rt variants (SCHED_FIFO 50)')
    ap.add_argument('--no-busy', action='store_true', help='no busy-loop process')
    ap.add_argument('--markdown', action='store_true', help='print a markdown table')
    ap.add_argument('--name', default='graph_changes', help='results file stem')
    args = ap.parse_args(argv)
    if args.joiner:
        return joiner_main(args.stay, participant=not args.no_participant)
    variants = args.variants.split(',') + (['stock+rt', 'udp+rt'] if args.realtime else [])
    command = 'python bench/graph_changes.py ' + ' '.join(sys.argv[1:] if argv is None
                                                          else argv)
    results = []
    for label in variants:
        env_extra, params = VARIANTS[CONTROLS.get(label, label)]
        log(f'{label}: {args.joins} joins')
        r = run(label, args.joins, env_extra=env_extra, params=params, stay=args.stay,
                pause=args.pause, busy=not args.no_busy, participant=label not in CONTROLS)
        log(f'{label}: max stamp gap {r["max_stamp_gap"]:.0f} periods, '
            f'{r["new_time_lines"]} new time lines, served {100 * r["served_rate"]:.3f} %')
        results.append(r)
    folder = REPO / 'bench' / 'results'
    table = markdown(results, command.strip())
    (folder / f'{args.name}.json').write_text(json.dumps(
        {'command': command.strip(), 'machine': machine(),
         'results': [summary(r) for r in results]}, indent=1) + '\n')
    (folder / f'{args.name}.md').write_text(table)
    print(table if args.markdown else json.dumps([summary(r) for r in results], indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
