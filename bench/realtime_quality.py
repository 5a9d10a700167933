"""Realtime beat-up quality: every pick against the set point, while the loom is used.

For each loom speed (``--ppm``, default 300 and 600) and each condition, ``loom_sim``
(realtime, 1 kHz) and ``beatup_controller`` run as two processes for ``--seconds`` (default
600) after a warm-up, on a fresh ROS domain:

- ``quiet``: nothing else on the domain but this benchmark's listener;
- ``churn``: every ``--join-every`` s (default 5) a new process joins the domain as
  ``ros2 topic list`` / ``ros2 param get`` / ``ros2 param set`` do (its own participant), lists
  the topics, gets a parameter of each node and sets one live parameter of each to the value
  it has, and leaves;
- ``watched``: ``beatup_record`` (every default topic) and ``beatup_monitor`` run beside.

Reported per run: picks, picks whose impact velocity is off ``beat_up_velocity`` by more
than 1 % and 0.2 %, the worst deviation, the loom's watchdog trips, overruns and skipped
periods (``/diagnostics``), the oldest command the loom held when it sent a state (in
periods: 1 is the answer to the state before; the watchdog trips past ``command_horizon`` +
2), the longest gap between consecutive ``joint_states`` stamps and between their sends,
periods served and commands lost (``BEATUP_TRACE`` of both nodes,
:func:`benchlib.loop_stats`), and, in the same condition and just before, the bare rclpy
echo's periods served (``bench/loop_latency.py --echo`` as responder, ``--echo-seconds``),
the load, and the cores the hypervisor took from this virtual machine over the window
(``stolen cores``, /proc/stat ``steal``: a runnable thread waited for a physical CPU; a run
with a large value says more about the host than about the nodes), and the machine probe
(:data:`PROBE`, ``--no-probe`` to leave it out): the state gaps over 5 ms, how many of them
the machine itself stalled through (the probe at SCHED_FIFO 60 woke 3 ms or more late between
the instant the state before the gap was due and the send after it), and the probe's worst
wake-up.
Impacts and diagnostics come from one listener node of this benchmark, on the domain
before the loom starts (a participant that does not join mid-run).

    .venv/bin/python bench/realtime_quality.py                       # 2 x 3 x 10 min
    .venv/bin/python bench/realtime_quality.py --seconds 60 --ppm 300 --conditions churn
    .venv/bin/python bench/realtime_quality.py --env FASTDDS_BUILTIN_TRANSPORTS=UDPv4

Output: a table on stdout, ``bench/results/realtime_quality.{md,json}`` (``--out``).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import subprocess
import sys
import tempfile
import threading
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
    random_domain,
    ros_env,
)
from loop_latency import READY, _wait_for
import numpy as np

CONDITIONS = ('quiet', 'churn', 'watched')
WARMUP = 3.0  # s after the first impact before the window opens

# What a joining ``ros2`` command does: a participant of its own, a graph query, parameter
# services of both nodes (get, and a set of a live parameter to the value it has), gone.
JOINER = r'''
import sys, rclpy
from rclpy.parameter import Parameter
from rcl_interfaces.srv import GetParameters, SetParameters
rclpy.init()
node = rclpy.create_node('bench_joiner')
try:
    deadline = node.get_clock().now().nanoseconds + 2_000_000_000
    while node.get_clock().now().nanoseconds < deadline and len(node.get_node_names()) < 3:
        rclpy.spin_once(node, timeout_sec=0.05)
    node.get_topic_names_and_types()
    for target, name in (('loom_sim', 'picks_per_minute'),
                         ('beatup_controller', 'beat_up_velocity')):
        get = node.create_client(GetParameters, f'/{target}/get_parameters')
        put = node.create_client(SetParameters, f'/{target}/set_parameters')
        if not get.wait_for_service(timeout_sec=2.0) or not put.wait_for_service(timeout_sec=2.0):
            continue
        fut = get.call_async(GetParameters.Request(names=[name]))
        rclpy.spin_until_future_complete(node, fut, timeout_sec=2.0)
        if fut.result() is None or not fut.result().values:
            continue
        value = fut.result().values[0]
        same = Parameter(name, value=value.double_value).to_parameter_msg()
        req = SetParameters.Request(parameters=[same])
        fut = put.call_async(req)
        rclpy.spin_until_future_complete(node, fut, timeout_sec=2.0)
finally:
    node.destroy_node()
    rclpy.try_shutdown()
'''


class Listener:
    """Impacts and the loom's diagnostics, from a node on its own context and thread."""

    def __init__(self, domain: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        import rclpy
        from rclpy.context import Context
        from std_msgs.msg import Float64MultiArray

        from beatup_common.interfaces import DIAGNOSTICS, IMPACT, QOS, decode_impact
        from beatup_common.ros.executors import make_executor

        self._rclpy = rclpy
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain)
        self.node = rclpy.create_node('bench_listener', context=self.context)
        self.impacts: list[Any] = []
        self.loom: dict[str, str] = {}
        self.node.create_subscription(
            Float64MultiArray, IMPACT, lambda m: self.impacts.append(decode_impact(m)),
            QOS[IMPACT])
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._diag, 10)
        self.executor = make_executor(self.context)
        self.executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _diag(self, msg: Any) -> None:
        for status in msg.status:
            if status.name.endswith('loom_sim'):
                self.loom = {kv.key: kv.value for kv in status.values}

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def close(self) -> None:
        """Stop spinning and shut the context down."""
        self._stop.set()
        self._thread.join()
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)


# The machine's own stalls: a process of its own (no interpreter lock shared with anything) at
# SCHED_FIFO 60 where this process may (else at the default policy, and said so) sleeps 1 ms
# at a time and notes every wake-up more than 1 ms late (monotonic ns at the wake-up, ns
# late). At SCHED_FIFO 60, above the nodes and every normal process, nothing inside this
# virtual machine but the kernel delays it: a late wake-up is the host not running the VM.
PROBE = r'''
import os, signal, sys, time
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(60))
    policy = 'SCHED_FIFO 60'
except OSError:
    policy = 'default'
stop = []
for sig in (signal.SIGINT, signal.SIGTERM):
    signal.signal(sig, lambda *_: stop.append(1))
rows = []
while not stop:
    t = time.monotonic_ns()
    time.sleep(0.001)
    now = time.monotonic_ns()
    if now - t > 2_000_000:
        rows.append(f'{now} {now - t - 1_000_000}')
with open(sys.argv[1], 'w') as out:
    out.write(policy + '\n' + ''.join(r + '\n' for r in rows))
'''
MACHINE_STALL_NS = 3_000_000  # a probe wake-up this late within a state gap: the machine's


def probe_rows(path: Path) -> tuple[str, np.ndarray]:
    """Return the probe's policy and its late wake-ups, ``(n, 2)`` int64: wake-up, late [ns]."""
    lines = path.read_text().splitlines() if path.exists() else []
    if not lines:
        return 'not run', np.zeros((0, 2), np.int64)
    rows = [tuple(map(int, line.split())) for line in lines[1:] if line.strip()]
    return lines[0], np.array(rows, np.int64).reshape(-1, 2)


def late_within(probe: np.ndarray, start: int, end: int) -> np.ndarray:
    """Return the probe's late wake-ups (:func:`probe_rows`) overlapping [start, end] [ns]."""
    return probe[(probe[:, 0] > start) & (probe[:, 0] - probe[:, 1] < end)]


def lost_within(probe: np.ndarray, start: int, end: int) -> int:
    """Return the time [ns] within [start, end] the probe was due to run and had no core.

    The sum over its late wake-ups (:func:`probe_rows`) of the part of each lateness (from
    the instant it was due to the wake-up) inside the interval. A stall of the machine is
    often a brown-out, not one pause: many wake-ups a few milliseconds late in a row, each
    far shorter than the whole; this is what they add up to (lateness under the probe's
    1 ms threshold is not recorded and not counted).
    """
    late = late_within(probe, start, end)
    if not len(late):
        return 0
    due = np.maximum(late[:, 0] - late[:, 1], start)
    return int(np.sum(np.maximum(np.minimum(late[:, 0], end) - due, 0)))


def gap_interval(states: np.ndarray, i: int, lookback: int = 200) -> tuple[int, int]:
    """Return the steady-clock interval [ns] of the stamp gap after state ``i``.

    A stalled loom catches up in a burst: the states it owed are sent at once, late, and the
    gap in the stamps comes after the last of them, when the stall is long over. So the
    interval starts when state ``i`` was due (its stamp on the steady clock, through the
    earliest send of the ``lookback`` states before it: the on-time ones) and ends with the
    send of state ``i + 1``.
    """
    j = max(0, i - lookback)
    offset = int(np.min(states[j:i + 1, 1] - states[j:i + 1, 0]))
    return int(states[i, 0]) + offset, int(states[i + 1, 1])


def machine_gaps(states: np.ndarray, probe: np.ndarray, limit_ms: float = 5.0
                 ) -> dict[str, Any]:
    """State gaps over ``limit_ms`` and how many of them the machine itself stalled through.

    ``states``: the loom's ``state`` trace rows in the window (stamp, send start, send end
    [ns]); ``probe``: :func:`probe_rows`. A gap between two consecutive stamps counts as the
    machine's when a probe wake-up at least :data:`MACHINE_STALL_NS` late overlaps its
    :func:`gap_interval`.
    """
    if len(states) < 2:
        return {'state_gaps_over_limit': 0, 'state_gaps_machine': 0, 'probe_worst_ms': 0.0}
    gaps = np.diff(states[:, 0])
    big = np.nonzero(gaps > limit_ms * 1e6)[0]
    t0, t1 = states[0, 1], states[-1, 2]
    in_win = probe[(probe[:, 0] >= t0) & (probe[:, 0] - probe[:, 1] <= t1)]
    late = in_win[in_win[:, 1] >= MACHINE_STALL_NS]
    machine = 0
    for i in big:
        if len(late_within(late, *gap_interval(states, int(i)))):
            machine += 1
    worst = float(in_win[:, 1].max() * 1e-6) if len(in_win) else 0.0
    return {'state_gaps_over_limit': int(big.size), 'state_gaps_machine': machine,
            'probe_worst_ms': worst}


def _churn(env: dict[str, str], every: float, stop: threading.Event, count: list[int]) -> None:
    while not stop.wait(every):
        subprocess.run([sys.executable, '-c', JOINER], env=env, stdout=subprocess.DEVNULL,
                       stderr=subprocess.DEVNULL, timeout=30)
        count[0] += 1


def run_one(kind: str, ppm: float, condition: str, seconds: float,
            args: argparse.Namespace) -> dict[str, Any]:
    """One loom + responder (``controller`` or ``echo``) under a condition; the numbers."""
    domain = random_domain()
    with tempfile.TemporaryDirectory(prefix='beatup-rtq-') as tmp:
        trace = Path(tmp) / 'trace'
        env = ros_env(domain, BEATUP_TRACE=str(trace), **dict(args.env))
        listener = Listener(domain)
        stop, joins, codes = threading.Event(), [0], []
        probe_file = Path(tmp) / 'probe.txt'
        try:
            with Processes() as procs:
                if args.probe:
                    procs.start([sys.executable, '-c', PROBE, str(probe_file)], env)
                speed = {'picks_per_minute': ppm}  # (the controller's own `mode` differs)
                sim = procs.start(node_command(SIM_MODULE, {'mode': 'realtime', **speed,
                                                            **dict(args.loom_set)}), env)
                errlog = Path(tmp) / 'responder.log'
                cmd = ([sys.executable, str(REPO / 'bench' / 'loop_latency.py'), '--echo']
                       if kind == 'echo' else node_command(
                           CONTROLLER_MODULE, {**speed, **dict(args.set)}))
                with open(errlog, 'w') as err:
                    resp = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err)
                procs.procs.append(resp)
                if condition == 'watched' or args.record:
                    procs.start([sys.executable, '-m', 'beatup_control.tools.record', '-o',
                                 str(Path(tmp) / 'bag')], env)
                    procs.start([sys.executable, '-m', 'beatup_control.tools.monitor'], env)
                with Sampler([sim.pid, resp.pid]) as sampler:
                    _wait_for(errlog, READY[kind], 60.0, [sim, resp])
                    if condition == 'churn':
                        threading.Thread(target=_churn, args=(env, args.join_every, stop, joins),
                                         daemon=True).start()
                    t0 = time.monotonic()
                    end, shown = t0 + WARMUP + seconds + 0.5, t0
                    while time.monotonic() < end:
                        time.sleep(0.2)
                        if any(p.poll() is not None for p in (sim, resp)):
                            raise RuntimeError(f'{kind}: a node ended early (see {errlog})')
                        if time.monotonic() - shown >= 30.0:
                            shown = time.monotonic()
                            log(f'    {kind} {ppm:g} ppm {condition}: '
                                f'{shown - t0 - WARMUP:5.0f}/{seconds:g} s, '
                                f'{len(listener.impacts)} impacts, joins {joins[0]}, '
                                f'load {sampler.samples[-1].load1:.2f}')
                    stop.set()
                    loom_diag = dict(listener.loom)
                    codes = procs.stop()
            traces = load_traces(trace)
            probe_policy, probe = probe_rows(probe_file)
            if args.keep is not None:
                import shutil
                dest = args.keep / f'{kind}-{ppm:g}-{condition}'
                shutil.rmtree(dest, ignore_errors=True)
                shutil.copytree(trace, dest)
                if probe_file.exists():
                    shutil.copy(probe_file, dest / 'probe.txt')
                (dest / 'impacts.json').write_text(json.dumps(
                    [r._asdict() for r in listener.impacts]))
                if (Path(tmp) / 'bag').exists():
                    shutil.copytree(Path(tmp) / 'bag', dest / 'bag')
        finally:
            stop.set()
            listener.close()
    sim_t = traces.get('loom_sim')
    resp_t = traces.get('bench_echo' if kind == 'echo' else 'beatup_controller')
    if sim_t is None or resp_t is None:
        raise RuntimeError(f'{kind}: traces missing ({sorted(traces)}), exit codes {codes}')
    stats = loop_stats(sim_t, resp_t, skip=WARMUP, seconds=seconds)
    load = sampler.window(stats['t_start'], stats['t_end'])
    states = sim_t['state']
    win = (states[:, 1] >= stats['t_start'] * 1e9) & (states[:, 1] < stats['t_end'] * 1e9)
    st = states[win]
    out = {
        'kind': kind, 'ppm': ppm, 'condition': condition, 'window_s': stats['window_s'],
        'periods': stats['periods'], 'served_rate': stats['served_rate'],
        'commands_lost': stats['periods'] - stats['answered'],
        'longest_unserved_run': stats['longest_unserved_run'],
        'max_command_age': stats['max_command_age'], 'late_answers': stats['late_answers'],
        'longest_stamp_gap_ms': float(np.diff(st[:, 0]).max() * 1e-6) if len(st) > 1 else 0.0,
        'longest_send_gap_ms': float(np.diff(st[:, 1]).max() * 1e-6) if len(st) > 1 else 0.0,
        'joins': joins[0], 'load1': load['load1'], 'others': load['others'],
        'steal': load['steal'],
        'probe': probe_policy if args.probe else 'off',
        **machine_gaps(st, probe),
        'watchdog_trips': _int(loom_diag.get('watchdog_trips')),
        'overruns': _int(loom_diag.get('overruns')),
        'skipped_periods': _int(loom_diag.get('skipped_periods')),
    }
    if kind == 'controller':
        out.update(_picks(listener.impacts, args.set_velocity))
    return out


def _int(text: str | None) -> int | None:
    try:
        return int(float(text)) if text is not None else None
    except ValueError:
        return None


def _picks(impacts: list[Any], target: float, skip_picks: int = 3) -> dict[str, Any]:
    """First impact of each pick against the set beat-up velocity, after ``skip_picks``.

    A pick between the first and the last counted that has no impact counts as off.
    """
    first: dict[int, float] = {}
    if impacts:
        start = impacts[0].pick + skip_picks
        for imp in impacts:
            if imp.pick >= start and imp.pick not in first:
                first[imp.pick] = abs(imp.velocity_before)
    if not first:
        return {'picks': 0, 'off_1pct': None, 'off_02pct': None, 'worst_pct': None}
    dev = np.array([abs(v - target) / target for v in first.values()])
    span = max(first) - min(first) + 1
    missing = span - len(first)
    return {'picks': int(span), 'picks_without_impact': int(missing),
            'off_1pct': int((dev > 0.01).sum() + missing),
            'off_02pct': int((dev > 0.002).sum() + missing),
            'worst_pct': float(100 * dev.max())}


def _steal(row: dict[str, Any]) -> str:
    steal = row.get('steal')  # (not in results written before it was measured)
    return '—' if steal is None else f'{steal:.2f}'


def _machine(row: dict[str, Any]) -> str:
    if 'state_gaps_over_limit' not in row:  # (results written before the probe)
        return '— | —'
    probe = '—' if row.get('probe') in ('off', 'not run') else f'{row["probe_worst_ms"]:.1f}'
    return f'{row["state_gaps_over_limit"]} ({row["state_gaps_machine"]}) | {probe}'


def markdown(rows: list[dict[str, Any]]) -> str:
    """Return the results table, one line per speed and condition, the echo beside."""
    echo = {(r['ppm'], r['condition']): r for r in rows if r['kind'] == 'echo'}
    lines = [
        '| ppm | condition | picks | off > 1 % | off > 0.2 % | worst % | watchdog trips | '
        'oldest command held [periods] | longest state gap ms | periods served % | '
        'commands lost | echo served % | joins | load | stolen cores | '
        'state gaps > 5 ms (the machine stalled) | machine probe worst ms |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        if r['kind'] != 'controller':
            continue
        e = echo.get((r['ppm'], r['condition']))
        worst = '—' if r.get('worst_pct') is None else f'{r["worst_pct"]:.2f}'
        lines.append(
            f'| {r["ppm"]:g} | {r["condition"]} | {r["picks"]} | {r["off_1pct"]} | '
            f'{r["off_02pct"]} | {worst} | {r["watchdog_trips"]} | '
            f'{r.get("max_command_age", "—")} | {r["longest_stamp_gap_ms"]:.1f} | '
            f'{100 * r["served_rate"]:.3f} | '
            f'{r["commands_lost"]} | '
            f'{"—" if e is None else format(100 * e["served_rate"], ".3f")} | {r["joins"]} | '
            f'{r["load1"]:.2f} | {_steal(r)} | {_machine(r)} |')
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    """Run the matrix of speeds and conditions; write the table and the JSON."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=600.0)
    parser.add_argument('--echo-seconds', type=float, default=60.0)
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0])
    parser.add_argument('--conditions', nargs='+', choices=CONDITIONS, default=list(CONDITIONS))
    parser.add_argument('--join-every', type=float, default=5.0)
    parser.add_argument('--set-velocity', type=float, default=3.0,
                        help='beat_up_velocity of the configuration [rad/s]')
    parser.add_argument('--env', action='append', default=[], type=lambda s: s.split('=', 1),
                        metavar='NAME=VALUE', help='extra environment of every process')
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' /
                        'realtime_quality')
    parser.add_argument('--set', action='append', default=[], type=lambda s: s.split('=', 1),
                        metavar='NAME=VALUE', help="a controller parameter (as the node's -p)")
    parser.add_argument('--loom-set', action='append', default=[],
                        type=lambda s: s.split('=', 1), metavar='NAME=VALUE',
                        help='a loom_sim parameter (as the node\'s -p)')
    parser.add_argument('--no-probe', dest='probe', action='store_false',
                        help='run without the machine probe (a SCHED_FIFO 60 process that '
                             'times its own 1 ms sleeps, to tell the machine\'s stalls)')
    parser.add_argument('--keep', type=Path, default=None, metavar='DIR',
                        help='keep each run\'s traces and impacts under DIR (for analysis), '
                        'and the bag the recorder wrote')
    parser.add_argument('--record', action='store_true',
                        help='run beatup_record in every condition (with --keep: every '
                        'message of a pick gone wrong kept; it adds the recorder\'s load)')
    args = parser.parse_args(argv)
    rows = []
    for ppm in args.ppm:
        for condition in args.conditions:
            for kind, seconds in (('echo', args.echo_seconds), ('controller', args.seconds)):
                if seconds <= 0:
                    continue
                log(f'{kind}, {ppm:g} ppm, {condition}: {seconds:g} s')
                rows.append(run_one(kind, ppm, condition, seconds, args))
                log(f'  -> {json.dumps(rows[-1])}')
                _write(args, argv, rows)  # after each run: a long matrix cut short keeps it
    print(markdown(rows))
    return 0


def _write(args: argparse.Namespace, argv: list[str] | None, rows: list[dict[str, Any]]) -> None:
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(
        f'`.venv/bin/python bench/realtime_quality.py {" ".join(argv or sys.argv[1:])}`\n\n'
        + markdown(rows))
    args.out.with_suffix('.json').write_text(json.dumps(
        {'machine': machine(), 'args': {k: str(v) for k, v in vars(args).items()
                                        if k != 'out'}, 'rows': rows}, indent=1))


if __name__ == '__main__':
    sys.exit(main())
