"""Late and lost commands: impact velocity and settling against the gap length.

**Lockstep core** (the default): the pure-core study of
:func:`beatup_control.gaps.command_gaps`. The closed loop runs to a steady pick (``--ppm``,
default 300 and 600), then the commands answering 1, 2, 5 or 10 consecutive states, starting
at each phase of the pick, never reach the drive; the drive applies the forecast entries of
the last command it holds, then holds its last entry while ``command_timeout`` (3 ms)
allows, then brakes. For each horizon (0: the plain command, the controller's default, and
10) the worst impact-velocity error over every phase, against the set point, and the worst
settling time of the two picks measured. Deterministic: no timing is measured. Writes
``bench/results/command_gaps.{md,json}``.

**Realtime** (``--realtime``): ``loom_sim`` (``mode: realtime``, 1 kHz) with
``drop_commands: g`` and ``drop_commands_every: 211`` (not a multiple of the pick, so the
gaps walk through every phase) and ``beatup_controller`` with ``command_horizon: h`` run as
two processes for ``--seconds`` (default 40) after a warm-up, on a fresh ROS domain each,
for g in 0 (no injection: the jitter floor of the machine), 1, 2, 5, 10 and each horizon and
speed. A listener in this process (its own context) keeps the raw bytes of ``joint_states``
and ``beater/reference`` and decodes them after the run; the per-pick metrics are those of
the offline path and of the bag reports (:func:`beatup_control.metrics.pick_metrics`: the
impact velocity, and the settling time against the nominal DRRD, ``points[1]`` of
``beater/reference``). Each injected gap is scored like a phase of the lockstep study: the
worst of the pick it starts in and the next. The lost commands are known from the loom's
stamps (``BEATUP_TRACE``: the stamp of state 0), the commands late by nature from the
trace's arrival times (:func:`benchlib.loop_stats`). Writes
``bench/results/command_gaps_realtime.{md,json}`` (after every run, so a partial matrix is
kept).

    .venv/bin/python bench/command_gaps.py [--stride 1] [--horizons 0 5 10] [--ppm 300 600]
    .venv/bin/python bench/command_gaps.py --realtime [--seconds 40] [--gaps 0 1 2 5 10]
"""

from __future__ import annotations

import argparse
import dataclasses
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
    random_domain,
    ros_env,
)
import numpy as np

from beatup_control import profile as profile_module
from beatup_control.gaps import GapResult, command_gaps
from beatup_control.metrics import pick_metrics
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.faults import hold_limit
from beatup_sim.model import BeaterParams, ShaftParams
from beatup_sim.sensor import Sensor

GAPS = (1, 2, 5, 10)
RISE_LEAD_DEFAULT = profile_module.RISE_LEAD
#: Period of the injected runs in the realtime part [periods]: not a multiple of the pick
#: (200 periods at 300 ppm, 100 at 600), so that successive runs start at every phase.
EVERY = 211
WARMUP = 3.0  # s after the controller is active before the window opens
READY = 'active: DRRD starts'  # the controller's log line once it controls
SKIP_PICKS = 3  # picks after the first impact before the window opens


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--stride', type=int, default=1, help='try every n-th phase')
    parser.add_argument('--horizons', type=int, nargs='+',
                        default=sorted({0, 5, ControllerNodeParams().command_horizon, 10}))
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0],
                        help='loom speeds [picks/min]')
    parser.add_argument('--out', type=Path, default=None,
                        help='output stem (default bench/results/command_gaps[_realtime])')
    parser.add_argument('--no-learning', action='store_true',
                        help="lockstep: the controller's learning of J, c, K off")
    parser.add_argument('--realtime', action='store_true',
                        help='two realtime processes per gap, horizon and speed (ROS)')
    parser.add_argument('--seconds', type=float, default=40.0,
                        help='realtime: measured window of each run [s]')
    parser.add_argument('--gaps', type=int, nargs='+', default=None,
                        help='gap lengths (lockstep default 1 2 5 10; realtime 0 1 2 5 10, '
                        '0: no injection, the jitter floor)')
    parser.add_argument('--inertia-scale', type=float, default=1.0,
                        help="lockstep: the loom's J times this (the controller is told it)")
    parser.add_argument('--told-nominal', action='store_true',
                        help='lockstep: the controller is told the default beater, not the '
                        "loom's")
    parser.add_argument('--encoder-counts', type=int, default=0,
                        help='lockstep: a quantised angle (counts/rev), the controller told')
    parser.add_argument('--velocity-noise', type=float, default=0.0,
                        help='lockstep: velocity noise [rad/s] (seeded), the controller told')
    parser.add_argument('--warm-picks', type=int, default=3,
                        help='lockstep: picks run before the gap (the learning converging)')
    parser.add_argument('--rise-lead', type=int, default=None,
                        help='lockstep study: plan the rise this many periods ahead '
                        '(beatup_control.profile.RISE_LEAD of the generator, default 12)')
    parser.add_argument('--every', type=int, default=EVERY,
                        help='realtime: drop_commands_every [periods]')
    parser.add_argument('--set', action='append', default=[], type=lambda s: s.split('=', 1),
                        metavar='NAME=VALUE',
                        help='realtime: a parameter of both nodes (as -p): thread_priority=50')
    args = parser.parse_args(argv)
    if args.realtime:
        args.out = args.out or REPO / 'bench' / 'results' / 'command_gaps_realtime'
        args.gaps = args.gaps or [0, *GAPS]
        return realtime(args, argv if argv is not None else sys.argv[1:])
    args.out = args.out or REPO / 'bench' / 'results' / 'command_gaps'
    learning = LearningParams(learning=False) if args.no_learning else None
    if args.rise_lead is not None:
        # A study of longer horizons: the generator reads the module's constant each period
        # (the batch mode and the pick-to-pick map keep their own).
        profile_module.RISE_LEAD = args.rise_lead
    told = BeaterParams()
    beater = dataclasses.replace(told, shaft_inertia=told.shaft_inertia * args.inertia_scale,
                                 beater_inertia=told.beater_inertia * args.inertia_scale)
    feedback = FeedbackParams()
    sensor = None
    if args.encoder_counts or args.velocity_noise:
        feedback = dataclasses.replace(
            feedback, encoder_counts=args.encoder_counts,
            velocity_noise=args.velocity_noise or feedback.velocity_noise)

        def sensor() -> Sensor:
            return Sensor(args.encoder_counts, args.velocity_noise, seed=1)
    rows = []
    for ppm in args.ppm:
        shaft = ShaftParams(picks_per_minute=ppm)
        for horizon in args.horizons:
            for gap in args.gaps or GAPS:
                t0 = time.perf_counter()
                r = command_gaps(gap, horizon, shaft=shaft, phases=slice(0, None, args.stride),
                                 learning=learning, beater=beater, feedback=feedback,
                                 controller_beater=told if args.told_nominal else None,
                                 sensor=sensor, warm_picks=args.warm_picks)
                rows.append(lockstep_row(ppm, r))
                log(f'{ppm:g} ppm, horizon {horizon:2d}, gap {gap:2d}: worst '
                    f'{100 * r.worst_error:.3f} %, settling {1e3 * r.settling_time.max():.1f} '
                    f'ms ({time.perf_counter() - t0:.0f} s)')
    table = lockstep_markdown(rows, args.stride, args.no_learning,
                              lockstep_command(args, argv if argv is not None else sys.argv[1:]),
                              lockstep_variant(args))
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(table)
    args.out.with_suffix('.json').write_text(json.dumps(
        {'stride': args.stride, 'learning': not args.no_learning,
         'command': lockstep_command(args, argv if argv is not None else sys.argv[1:]),
         'variant': lockstep_variant(args), 'rows': rows}, indent=1))
    return 0


def lockstep_row(ppm: float, r: GapResult) -> dict[str, Any]:
    """One row of the lockstep table (and its per-phase arrays) from a :class:`GapResult`."""
    return dict(ppm=ppm, gap=r.gap, horizon=r.horizon, braked=r.braked,
                phases=int(r.phase.size), worst_error=r.worst_error,
                median_error=float(np.median(r.impact_error)),
                worst_settling=float(r.settling_time.max()),
                nominal_settling=r.nominal_settling, nominal_error=r.nominal_error,
                within_1pct=int((r.impact_error <= 0.01).sum()),
                worst_phase=int(r.phase[int(np.argmax(r.impact_error))]),
                phase=r.phase.tolist(), error=r.impact_error.tolist(),
                settling=r.settling_time.tolist())


def drive(braked: bool, horizon: int) -> str:
    """Name what the drive does over the gap: ``brakes``, ``forecast`` or ``holds``."""
    return 'brakes' if braked else ('forecast' if horizon else 'holds')


def lockstep_command(args: argparse.Namespace, argv: list[str]) -> str:
    """Return the command line of a lockstep run, as published (no machine path)."""
    words = ['.venv/bin/python', 'bench/command_gaps.py']
    skip = False
    for word in argv:
        if skip:
            skip = False
            try:
                words.append(str(Path(word).resolve().relative_to(REPO)))
            except ValueError:
                words.append(Path(word).name)  # outside the repository: its name only
            continue
        words.append(word)
        skip = word == '--out'
    return ' '.join(words)


def lockstep_variant(args: argparse.Namespace) -> str:
    """Describe what differs from the default plant, sensor and controller."""
    parts = []
    if args.no_learning:
        parts.append('Learning of J, c, K off.')
    if args.inertia_scale != 1.0:
        parts.append(f"The loom's J x {args.inertia_scale:g}"
                     + (' (the controller told the default J).' if args.told_nominal
                        else ' (the controller told it).'))
    elif args.told_nominal:
        parts.append('The controller told the default beater.')
    if args.warm_picks != 3:
        parts.append(f'The gap in pick {args.warm_picks} (default 3).')
    if args.rise_lead is not None:
        parts.append(f'The rise planned {args.rise_lead} periods ahead (RISE_LEAD; default '
                     f'{RISE_LEAD_DEFAULT}).')
    if args.encoder_counts or args.velocity_noise:
        parts.append(f'Sensor: {args.encoder_counts} counts/rev (0: exact), velocity noise '
                     f'{args.velocity_noise:g} rad/s (seed 1), the controller told.')
    return ' '.join(parts)


def lockstep_markdown(rows: list[dict[str, Any]], stride: int, no_learning: bool = False,
                      command: str | None = None, variant: str | None = None) -> str:
    """Return the lockstep table, one line per speed, horizon and gap."""
    speeds = ' '.join(f'{p:g}' for p in dict.fromkeys(r['ppm'] for r in rows))
    if command is None:
        command = (f'.venv/bin/python bench/command_gaps.py --stride {stride} --ppm {speeds}'
                   + (' --no-learning' if no_learning else ''))
    if variant is None:
        variant = 'Learning of J, c, K off.' if no_learning else ''
    lines = [
        f'Command gaps started at every {stride}. phase of a steady pick (command_timeout '
        '3 ms, safe_damping 5 N*m*s/rad), worst of the two picks after the gap; impact error '
        'against the set point (3 rad/s). Lockstep core (`beatup_control.gaps`), deterministic.',
        (variant + ' ' if variant else '') + f'Command: `{command}`.',
        '',
        '| ppm | horizon | gap (periods) | drive | impact error worst / median % | phases '
        'within 1 % | worst at phase | settling worst ms (no gap) |',
        '|---|---|---|---|---|---|---|---|']
    for r in rows:
        lines.append(
            f"| {r['ppm']:g} | {r['horizon']} | {r['gap']} | {drive(r['braked'], r['horizon'])} "
            f"| {100 * r['worst_error']:.3f} / {100 * r['median_error']:.3f} | "
            f"{r['within_1pct']}/{r['phases']} | {r['worst_phase']} | "
            f"{1e3 * r['worst_settling']:.1f} ({1e3 * r['nominal_settling']:.1f}) |")
    return '\n'.join(lines) + '\n'


# -- realtime -----------------------------------------------------------------------------


class Listener:
    """Raw ``joint_states`` and ``beater/reference``, impacts and diagnostics, own context.

    The two 1 kHz topics are kept as their serialized bytes (raw subscriptions: nothing is
    deserialized while the loop runs), so that the listener costs the machine little;
    :meth:`decode` turns them into arrays after the run.
    """

    def __init__(self, domain: int) -> None:
        from diagnostic_msgs.msg import DiagnosticArray
        import rclpy
        from rclpy.context import Context
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory

        from beatup_common.interfaces import (
            DIAGNOSTICS,
            IMPACT,
            JOINT_STATES,
            QOS,
            REFERENCE,
            decode_impact,
        )
        from beatup_common.ros.executors import make_executor

        self._rclpy = rclpy
        self.context = Context()
        # No rclpy SIGINT handler: Ctrl-C stops the bench (and, on the way out, its nodes).
        rclpy.init(context=self.context, domain_id=domain,
                   signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('bench_gap_listener', context=self.context)
        self.states: list[bytes] = []
        self.references: list[bytes] = []
        self.impacts: list[Any] = []
        self.status: dict[str, dict[str, str]] = {}
        deep = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.node.create_subscription(JointState, JOINT_STATES, self.states.append, deep,
                                      raw=True)
        self.node.create_subscription(JointTrajectory, REFERENCE, self.references.append,
                                      deep, raw=True)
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
            self.status[status.name.rsplit('/', 1)[-1].rsplit('.', 1)[-1]] = {
                kv.key: kv.value for kv in status.values}

    def _spin(self) -> None:
        while not self._stop.is_set() and self.context.ok():
            self.executor.spin_once(timeout_sec=0.1)

    def caught_up(self, stamp: float) -> bool:
        """Return True once a state and an impact stamped ``stamp`` [s] or later arrived."""
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState

        if not self.states or not self.impacts or self.impacts[-1].time < stamp:
            return False
        h = deserialize_message(self.states[-1], JointState).header.stamp
        return h.sec + 1e-9 * h.nanosec >= stamp

    def close(self) -> None:
        """Stop spinning and shut the context down."""
        self._stop.set()
        self._thread.join()
        self.executor.shutdown()
        self.node.destroy_node()
        self._rclpy.try_shutdown(context=self.context)

    def decode(self) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Return the states and the nominal reference as arrays, in stamp order.

        States: ``stamp`` [ns], ``theta``, ``omega``, ``effort``, ``shaft`` (the beater's and
        the shaft's joints picked by name); reference: ``stamp`` [ns], the nominal DRRD
        position and velocity (``points[1]``; NaN when absent).
        """
        from rclpy.serialization import deserialize_message
        from sensor_msgs.msg import JointState
        from trajectory_msgs.msg import JointTrajectory

        from beatup_common.interfaces import BEATER_JOINT, SHAFT_JOINT

        rows = []
        for raw in self.states:
            m = deserialize_message(raw, JointState)
            names = list(m.name)
            b, s = names.index(BEATER_JOINT), names.index(SHAFT_JOINT)
            rows.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                         _at(m.position, b), _at(m.velocity, b), _at(m.effort, b),
                         _at(m.position, s)))
        st = np.array(rows, dtype=object).reshape(-1, 5)
        stamp = st[:, 0].astype(np.int64)
        stamp, first = np.unique(stamp, return_index=True)  # sorted, a resend once
        cols = st[first, 1:].astype(float)
        states = {'stamp': stamp, 'theta': cols[:, 0], 'omega': cols[:, 1],
                  'effort': cols[:, 2], 'shaft': cols[:, 3]}
        rows = []
        for raw in self.references:
            m = deserialize_message(raw, JointTrajectory)
            p = m.points[1] if len(m.points) > 1 else None
            rows.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                         _at(p.positions, 0) if p is not None else np.nan,
                         _at(p.velocities, 0) if p is not None else np.nan))
        rf = np.array(rows, dtype=object).reshape(-1, 3)
        rstamp, first = np.unique(rf[:, 0].astype(np.int64), return_index=True)
        rcols = rf[first, 1:].astype(float)
        return states, {'stamp': rstamp, 'position': rcols[:, 0], 'velocity': rcols[:, 1]}


def _at(values: Any, i: int) -> float:
    return float(values[i]) if i < len(values) else np.nan


def on_stamps(stamps: np.ndarray, src: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (at the sorted stamps ``src``) at ``stamps``: the same stamp, else NaN."""
    out = np.full(stamps.size, np.nan)
    if src.size == 0:
        return out
    pos = np.clip(np.searchsorted(src, stamps), 0, src.size - 1)
    hit = src[pos] == stamps
    out[hit] = values[pos[hit]]
    return out


def score(states: dict[str, np.ndarray], reference: dict[str, np.ndarray], impacts: list[Any],
          base_ns: int, gap: int, every: int, target: float, window_ns: tuple[int, int]
          ) -> dict[str, Any]:
    """Score every injected gap of one realtime run like a phase of the lockstep study.

    The impact velocity of pick n is ``velocity_before`` of its first impact message (the
    record carries its pick); the settling time is that of
    :func:`beatup_control.metrics.pick_metrics` over the states received, with the nominal
    reference matched by stamp and the torque the loom applied, for the picks the listener
    holds 90 % of the states of (a listener starved by the load loses states, never an
    impact: that topic keeps 1000). Pick n starts at state ``n P + offset`` (P periods a
    pick, the shaft turning at its set speed; the offset from the states received). The gap
    starting at state ``k0 = n every`` (the loom's :class:`beatup_sim.faults.GapInjector`: the
    commands answering ``k0 ... k0 + gap - 1`` are lost) scores the worst impact error and
    settling time of the pick it starts in and the next, when both lie in ``window_ns``
    (stamps), from :data:`SKIP_PICKS` picks after the first impact to the last impact; a pick
    without an impact counts as an infinite error. With ``gap`` 0 the same instants are scored,
    nothing being lost: the jitter floor. The picks no gap touches are counted apart.
    """
    stamp = states['stamp']
    k = np.round((stamp - base_ns) / PERIOD_NS).astype(np.int64)
    turns = states['shaft'] / (2.0 * np.pi)
    m = pick_metrics(stamp * 1e-9, states['theta'], states['omega'],
                     on_stamps(stamp, reference['stamp'], reference['position']),
                     on_stamps(stamp, reference['stamp'], reference['velocity']),
                     states['effort'], states['shaft'], impacts)
    out: dict[str, Any] = {'states_received': int(stamp.size)}
    if len(m) < 2 or not impacts:
        return {**out, 'picks': 0, 'gaps_scored': 0, 'note': 'no complete picks or impacts'}
    per_pick = int(np.median(m.samples[m.samples > 0.9 * np.median(m.samples)]))
    offset = float(np.median(k - turns * per_pick))
    whole = m.samples >= 0.9 * per_pick
    settle_of = {int(p): (float(x) if np.isfinite(x) else np.inf)
                 for p, x, ok in zip(m.pick, m.settling_time, whole) if ok and not np.isnan(x)}
    first: dict[int, float] = {}
    for r in sorted(impacts, key=lambda r: r.time):
        first.setdefault(int(r.pick), abs(r.velocity_before) / target - 1.0)
    w0 = (window_ns[0] - base_ns) // PERIOD_NS
    w1 = (window_ns[1] - base_ns) // PERIOD_NS
    k_first = round((min(r.time for r in impacts) * 1e9 - base_ns) / PERIOD_NS)
    k_last = round((max(r.time for r in impacts) * 1e9 - base_ns) / PERIOD_NS)
    w0, w1 = max(w0, k_first + SKIP_PICKS * per_pick), min(w1, k_last)

    def start(n: int) -> float:
        return n * per_pick + offset

    n0 = int(np.ceil((w0 - offset) / per_pick))
    n1 = int(np.floor((w1 - offset) / per_pick))  # picks n0 .. n1 - 1 lie in the window
    picks = range(n0, n1)
    err = {n: abs(first[n]) if n in first else np.inf for n in picks}
    phases, errors, settling, touched = [], [], [], set()
    for k0 in range(-(-int(start(n0)) // every) * every, int(start(n1)), every):
        n = int(np.floor((k0 - offset) / per_pick))
        if n < n0 or n + 1 >= n1:
            continue
        phases.append(int(round(k0 - start(n))))
        errors.append(float(max(err[n], err[n + 1])))
        st = [settle_of[j] for j in (n, n + 1) if j in settle_of]
        settling.append(float(max(st)) if st else np.nan)
        touched.update((n, n + 1))
    errors_a, settle_a = np.array(errors), np.array(settling)
    settle_ok = settle_a[np.isfinite(settle_a) | np.isinf(settle_a)]
    rest = [n for n in picks if n not in touched]
    all_err = np.array([err[n] for n in picks]) if len(picks) else np.zeros(0)
    n = errors_a.size
    return {
        **out, 'picks': len(picks), 'gaps_scored': int(n), 'phases_tried': len(set(phases)),
        'per_pick': per_pick, 'picks_without_impact': int(sum(n not in first for n in picks)),
        'picks_settling_scored': int(sum(n in settle_of for n in picks)),
        'worst_error': float(errors_a.max()) if n else None,
        'median_error': float(np.median(errors_a)) if n else None,
        'within_1pct': int((errors_a <= 0.01).sum()),
        'worst_phase': phases[int(np.argmax(errors_a))] if n else None,
        'worst_settling': float(settle_ok.max()) if settle_ok.size else None,
        'median_settling': float(np.median(settle_ok)) if settle_ok.size else None,
        'untouched_picks': len(rest),
        'untouched_off_1pct': int(sum(err[j] > 0.01 for j in rest)),
        'all_off_1pct': int((all_err > 0.01).sum()),
        'all_worst_error': float(all_err.max()) if all_err.size else None,
        'phase': phases, 'error': errors, 'settling': settling,
    }


def _int(text: str | None) -> int | None:
    try:
        return int(float(text)) if text is not None else None
    except ValueError:
        return None


def _wait_for(path: Path, text: str, timeout: float, procs: list[Any]) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors='replace'):
            return
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f'a node ended before "{text}"')
        time.sleep(0.1)
    raise TimeoutError(f'"{text}" not seen within {timeout:g} s')


def run_realtime(ppm: float, gap: int, horizon: int, seconds: float, every: int,
                 label: str, both: dict[str, str] | None = None) -> dict[str, Any]:
    """One realtime loom and controller with ``gap`` commands lost every ``every`` periods."""
    domain = random_domain()
    with tempfile.TemporaryDirectory(prefix='beatup-gaps-') as tmp:
        trace = Path(tmp) / 'trace'
        env = ros_env(domain, BEATUP_TRACE=str(trace))
        listener = Listener(domain)
        try:
            with Processes() as procs:
                speed = {'picks_per_minute': ppm, **(both or {})}
                sim = procs.start(node_command(SIM_MODULE, {
                    'mode': 'realtime', **speed, 'drop_commands': gap,
                    'drop_commands_every': every}), env)
                errlog = Path(tmp) / 'controller.log'
                with open(errlog, 'w') as err:
                    ctl = subprocess.Popen(
                        node_command(CONTROLLER_MODULE, {**speed, 'command_horizon': horizon}),
                        env=env, stdout=subprocess.DEVNULL, stderr=err)
                procs.procs.append(ctl)
                with Sampler([sim.pid, ctl.pid]) as sampler:
                    _wait_for(errlog, READY, 90.0, [sim, ctl])
                    t0 = time.monotonic()
                    end, shown = t0 + WARMUP + seconds + 1.5, t0
                    while time.monotonic() < end:
                        time.sleep(0.2)
                        if any(p.poll() is not None for p in (sim, ctl)):
                            raise RuntimeError('a node ended early')
                        if time.monotonic() - shown >= 10.0:
                            shown = time.monotonic()
                            log(f'    {label}: {shown - t0 - WARMUP:4.0f}/{seconds:g} s, '
                                f'{len(listener.impacts)} impacts, '
                                f'load {sampler.samples[-1].load1:.2f}')
                    # The listener (default priority) may be behind: let it catch up with
                    # the end of the window before the nodes stop.
                    due, wait = time.time() - 1.0, time.monotonic() + 20.0
                    while not listener.caught_up(due) and time.monotonic() < wait:
                        time.sleep(0.2)
                    status = {k: dict(v) for k, v in listener.status.items()}
                    procs.stop()
            traces = load_traces(trace)
        finally:
            listener.close()
        states, reference = listener.decode()
        impacts = list(listener.impacts)
    sim_t = traces.get('loom_sim')
    if sim_t is None:
        raise RuntimeError(f'no loom trace ({sorted(traces)})')
    # Only the states this loom sent (a random domain may be shared with another run).
    own = np.isin(states['stamp'], sim_t['state'][:, 0])
    foreign = int((~own).sum())
    states = {k: v[own] for k, v in states.items()}
    stats = loop_stats(sim_t, None, skip=WARMUP, seconds=seconds)
    base_stamp, base_wall = int(sim_t['meta_stamp_base_ns']), int(sim_t['meta_wall_base_ns'])
    window = tuple(round(x * 1e9) - base_wall + base_stamp
                   for x in (stats['t_start'], stats['t_end']))
    loom, control = status.get('loom_sim', {}), status.get('beatup_controller', {})
    target = float(control.get('beat_up_velocity [rad/s]', ProfileParams().beat_up_velocity))
    out = {'ppm': ppm, 'gap': gap, 'horizon': horizon, 'every': every,
           'window_s': stats['window_s'], 'set_point': target, 'foreign_states': foreign}
    out.update(score(states, reference, impacts, base_stamp, gap, every, target, window))
    load = sampler.window(stats['t_start'], stats['t_end'])
    out.update({
        'late_by_nature': stats['unserved'], 'longest_late_run': stats['longest_unserved_run'],
        'periods': stats['periods'], 'references_received': int(reference['stamp'].size),
        'watchdog_trips': _int(loom.get('watchdog_trips')),
        'commands_dropped': _int(loom.get('commands_dropped')),
        'forecast_periods': _int(loom.get('forecast_periods')),
        'overruns': _int(loom.get('overruns')),
        'skipped_periods': _int(loom.get('skipped_periods')),
        'load1': load['load1'], 'others': load['others'], 'ours': load['ours']})
    return out


def _pct(x: float | None, digits: int = 2) -> str:
    if x is None:
        return '—'
    return '∞' if not np.isfinite(x) else f'{100 * x:.{digits}f}'


def _ms(x: float | None) -> str:
    if x is None:
        return '—'
    return 'never' if not np.isfinite(x) else f'{1e3 * x:.0f}'


def realtime_markdown(rows: list[dict[str, Any]], command: str, seconds: float) -> str:
    """Return the realtime table, one line per speed, horizon and gap (0: no injection)."""
    hold = hold_limit(3_000_000, PERIOD_NS)  # periods held within command_timeout (3 ms)
    lines = [
        f'Realtime loom and controller, two processes, {seconds:g} s a run after a '
        f'{WARMUP:g} s warm-up; `drop_commands: g` consecutive commands lost every '
        f'`drop_commands_every: {rows[0]["every"] if rows else EVERY}` periods, so the gaps '
        'start at every phase of the pick in turn. Each gap is scored by the worst of the '
        'pick it starts in and the next (as the lockstep table); gap 0: the same scoring '
        'with nothing injected, the jitter floor of the machine in the same invocation. A '
        'command that arrives late is, to the drive, a lost one (it takes the latest command '
        'at the entry of the period), so a delay of g periods is this table\'s gap g; the '
        'loom\'s own late commands are counted in "late by nature". Impact error against the '
        'set point; settling against the nominal DRRD (`beatup_control.metrics`).',
        f'Command: `{command}`.',
        '',
        '| ppm | horizon | gap | drive | gaps (phases) | impact error worst / median % | '
        'gaps within 1 % | worst at phase | settling worst / median ms (picks) | other picks off '
        '> 1 % | watchdog trips | late by nature (longest run) | load |',
        '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        if 'failed' in r or not r.get('gaps_scored'):
            why = r.get('failed') or r.get('note', 'no gap scored')
            lines.append(f"| {r['ppm']:g} | {r['horizon']} | {r['gap']} | failed: {why} |"
                         + ' |' * 9)
            continue
        g, h = r['gap'], r['horizon']
        drive_ = '—' if g == 0 else drive(g > max(h, hold), h)
        shared = ' (domain shared)' if r.get('foreign_states') else ''
        lines.append(
            f"| {r['ppm']:g}{shared} | {h} | {g} | {drive_} | {r['gaps_scored']} "
            f"({r['phases_tried']}/{r['per_pick']}) | {_pct(r['worst_error'], 3)} / "
            f"{_pct(r['median_error'], 3)} | {r['within_1pct']}/{r['gaps_scored']} | "
            f"{'—' if r['worst_phase'] is None else r['worst_phase']} | "
            f"{_ms(r['worst_settling'])} / {_ms(r['median_settling'])} "
            f"({r['picks_settling_scored']}/{r['picks']}) | "
            f"{r['untouched_off_1pct']}/{r['untouched_picks']} | {r['watchdog_trips']} | "
            f"{r['late_by_nature']} ({r['longest_late_run']}) | {r['load1']:.1f} |")
    return '\n'.join(lines) + '\n'


def realtime(args: argparse.Namespace, argv: list[str]) -> int:
    """Run the realtime matrix; write the table and the JSON after every run."""
    runs = [(ppm, h, g) for ppm in args.ppm for h in args.horizons for g in args.gaps]
    log(f'{len(runs)} runs of {args.seconds:g} s (+ {WARMUP:g} s warm-up and start-up): '
        f'about {len(runs) * (args.seconds + WARMUP + 10) / 60:.0f} min')
    command = ' '.join(['.venv/bin/python bench/command_gaps.py', *argv])
    rows: list[dict[str, Any]] = []
    args.out.parent.mkdir(parents=True, exist_ok=True)
    t_all = time.monotonic()
    for i, (ppm, horizon, gap) in enumerate(runs, 1):
        label = f'[{i}/{len(runs)}] {ppm:g} ppm, horizon {horizon}, gap {gap}'
        log(label)
        t0 = time.monotonic()
        try:
            row = run_realtime(ppm, gap, horizon, args.seconds, args.every, label,
                               dict(args.set))
        except Exception as exc:  # noqa: BLE001 (a failed run is reported, the rest go on)
            import traceback
            where = traceback.extract_tb(exc.__traceback__)[-1]
            row = {'ppm': ppm, 'gap': gap, 'horizon': horizon,
                   'failed': f'{exc!r} (line {where.lineno})'[:200]}
            log(f'  failed: {row["failed"]}')
        rows.append(row)
        if row.get('gaps_scored'):
            log(f"  -> {row['gaps_scored']} gaps, worst {_pct(row['worst_error'], 3)} %, "
                f"within 1 % {row['within_1pct']}, settling worst "
                f"{_ms(row['worst_settling'])} ms, trips {row['watchdog_trips']}, late by "
                f"nature {row['late_by_nature']}, load {row['load1']:.1f} "
                f"({time.monotonic() - t0:.0f} s; {(time.monotonic() - t_all) / 60:.1f} min)")
        table = realtime_markdown(rows, command, args.seconds)
        args.out.with_suffix('.md').write_text(table)
        args.out.with_suffix('.json').write_text(json.dumps(
            {'machine': machine(), 'command': command, 'seconds': args.seconds,
             'warmup': WARMUP, 'rows': rows}, indent=1))
    print(table)
    return 0

if __name__ == '__main__':
    sys.exit(main())
