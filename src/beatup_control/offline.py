"""The closed loop without ROS: ``LoomModel`` and ``BeatupController`` in one Python loop.

The loop is the lockstep contract of docs/CONTRACT.md, period by period:

1. the loom is at state k (time ``k T``): the impact records of the last period are handed to
   :meth:`BeatupController.on_impact`, then the state to :meth:`BeatupController.update`,
   which returns command k;
2. the model steps k -> k+1 (``sim_rate / control_rate`` sub-steps) with command k-1 held,
   and command k is kept for the next period (the one-period transport delay).

The controller object is the one the controller node calls, so this loop and a lockstep run
over ROS give the same numbers. An optional sensor (``beatup_sim.sensor.Sensor``: encoder
quantisation, velocity noise) sits between the model and the controller, as in the loom node.

``beatup_offline`` (:func:`main`) runs the closed loop and the feedforward-only baseline on
the same scenario and prints the comparison table.

This module imports nothing from ROS.
"""

from __future__ import annotations

from array import array
from collections.abc import Callable, Sequence
import dataclasses
from heapq import heappop, heappush
import math
import time
from typing import Any, Protocol

import numpy as np

from beatup_common.schema import replace
from beatup_control.controller import BeatupController
from beatup_control.metrics import GOALS, PickMetrics, Summary, goals, pick_metrics, summarize
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_sim.faults import brake_torque, drive_torque, hold_limit
from beatup_sim.model import TWO_PI, BeaterParams, ImpactRecord, LoomModel, ShaftParams

__all__ = ['Run', 'run', 'model_substeps', 'compare', 'markdown_table', 'SensorLike',
           'ROWS', 'format_value', 'assignments', 'run_record', 'SENSOR_NAMES']


#: Values in a row of the loop (:class:`Run`'s arrays but the impacts and update times).
_COLUMNS = 13


class SensorLike(Protocol):
    """What the loop needs from a sensor model (``beatup_sim.sensor.Sensor``)."""

    def position(self, angle: float) -> float: ...  # noqa: D102

    def velocity(self, velocity: float) -> float: ...  # noqa: D102


@dataclasses.dataclass(frozen=True)
class Run:
    """The recorded arrays of one offline run, one entry per control period (state k)."""

    t: np.ndarray
    """State time ``k / control_rate`` [s] (the stamp the controller node passes)."""
    theta: np.ndarray
    """True beater angle [rad]."""
    omega: np.ndarray
    """True beater velocity [rad/s]."""
    reference_position: np.ndarray
    """Tracked reference at the state [rad]."""
    reference_velocity: np.ndarray
    """[rad/s]"""
    nominal_position: np.ndarray
    """Nominal DRRD at the state [rad]."""
    nominal_velocity: np.ndarray
    """[rad/s]"""
    torque: np.ndarray
    """Torque applied over the period starting at the state (command k-1) [N·m]."""
    command: np.ndarray
    """Command k computed from the state [N·m]."""
    shaft_angle: np.ndarray
    """Unwrapped main-shaft angle [rad]."""
    shaft_speed: np.ndarray
    """Main-shaft speed [rad/s]."""
    flags: np.ndarray
    """:class:`beatup_control.controller.Flags` of each command."""
    demand: np.ndarray
    """Command k before saturation [N·m] (what the law asked for)."""
    impacts: list[ImpactRecord]
    """Every impact of the run."""
    update_time: np.ndarray | None
    """Time each controller update took [s] (``time_updates=True``), else None."""
    beater: BeaterParams
    """The loom's truth (the model stepped)."""
    shaft: ShaftParams
    profile: ProfileParams
    feedback: FeedbackParams
    counters: dict[str, int]
    """The controller's counters at the end."""
    controller_beater: BeaterParams | None = None
    """What the controller was told of the beater (None: the truth)."""
    learning: dict[str, Any] | None = None
    """The controller's learning state at the end (:attr:`BeatupController.learning`)."""

    def metrics(self, settle_fraction: float = 0.05) -> PickMetrics:
        """Return the per-pick metrics (:func:`beatup_control.metrics.pick_metrics`).

        The torque of each period is the one applied; it is saturated at the loom's limit,
        and the demand is the unsaturated command of the period (command k-1).
        """
        demand = np.concatenate([[0.0], self.demand[:-1]])
        return pick_metrics(self.t, self.theta, self.omega, self.nominal_position,
                            self.nominal_velocity, self.torque, self.shaft_angle, self.impacts,
                            settle_fraction, torque_limit=self.beater.torque_limit,
                            demand=demand)

    def summary(self, skip: int = 10) -> Summary:
        """Return the run's :class:`~beatup_control.metrics.Summary`."""
        return summarize(self.metrics(), skip=skip, set_velocity=self.profile.beat_up_velocity,
                         from_rest=bool(self.shaft_speed.size and self.shaft_speed[0] == 0.0))


def model_substeps(sim_rate: float, feedback: FeedbackParams) -> int:
    """Return the model steps a control period, ``sim_rate / control_rate``; raise ValueError."""
    T = feedback.period
    substeps = round(sim_rate * T)
    if substeps < 1 or abs(substeps - sim_rate * T) > 1e-9 * sim_rate * T:
        raise ValueError(f'sim_rate {sim_rate!r} Hz is not an integer multiple of the control '
                         f'rate {feedback.control_rate!r} Hz')
    return substeps


def run(beater: BeaterParams | None = None, shaft: ShaftParams | None = None,
        profile: ProfileParams | None = None, feedback: FeedbackParams | None = None,
        picks: int = 100, sim_rate: float = 2000.0, sensor: SensorLike | None = None,
        impacts_first: bool = True, time_updates: bool = False,
        update_clock: Callable[[], float] = time.perf_counter,
        progress: Callable[[int, int], None] | None = None,
        drop: Callable[[], bool] | None = None, horizon: int = 0,
        lose: Callable[[int], bool] | None = None, late: Callable[[int], int] | None = None,
        tell_late: bool = False, command_timeout: float = 0.003,
        safe_torque: float = 0.0, safe_damping: float = 5.0,
        controller_beater: BeaterParams | None = None, learning: LearningParams | None = None,
        hook: Callable[[int, BeatupController, LoomModel], None] | None = None,
        report_effort: bool = True) -> Run:
    """Run the loop until the shaft has completed ``picks`` picks.

    The last sample recorded is the first state of pick ``picks``, so the metrics see
    ``picks`` complete picks.

    Parameters
    ----------
    beater, shaft, profile, feedback
        Parameter sets (defaults when None). ``beater`` is the loom's truth, the model
        stepped. ``shaft.run_up_time > 0`` runs the loom up from rest.
    picks : int
        Complete picks to run.
    sim_rate : float
        Model step rate [Hz], an integer multiple of ``feedback.control_rate``.
    sensor : SensorLike, optional
        Applied to the angle and velocity the controller sees.
    impacts_first : bool
        Hand the impact records of a period to the controller before the state that follows
        them (True), or after it (False: the controller sees the post-impact state first and
        must infer the impact from it, as when the messages arrive in that order).
    time_updates : bool
        Record the time each ``update`` call takes [s].
    update_clock : callable
        The clock it is read from: ``time.perf_counter`` (wall time, the default) or
        ``time.thread_time`` (CPU time, which other processes on the machine inflate less).
    progress : callable, optional
        Called as ``progress(pick, picks)`` at each new pick.
    drop : callable, optional
        Lost states: called once for every state after the first (e.g. a
        ``beatup_sim.faults.DropInjector``, as the loom node's ``drop_states``); True loses
        it: no update, the command held for one more period, and the next state that gets
        through is preceded by :meth:`BeatupController.skip`, as the controller node does.
        The row of a lost state holds the references at its stamp and the held command.
    controller_beater : BeaterParams, optional
        What the controller is told of the beater (its own model parameters); default the
        truth, ``beater``.
    learning : LearningParams, optional
        The controller's learning parameters (default: :class:`LearningParams`, on).
    hook : callable, optional
        Called as ``hook(k, controller, model)`` before each state k is read: a scenario's
        events (a stop, a restart, a speed change) act on the controller and the loom here.
    report_effort : bool
        Hand the controller the torque the loom applied over the period that ended at each
        state (the ``effort`` of ``joint_states``: the model's last step), as the loom node
        reports it (True), or nothing (False: a loom that reports no effort; the learning then
        takes its own commands as applied).
    horizon : int
        Forecast entries each command carries (:meth:`BeatupController.forecast`), as the
        controller node's ``command_horizon``: over a lost state or command the drive applies
        them in turn (with none it holds the last command).
    lose : callable, optional
        Lost commands: called with ``k`` for every command; True loses command k (the
        controller does not know). The drive applies what it holds as the loom node does
        (:func:`beatup_sim.faults.drive_torque`): the forecast entry for the period, then the
        last entry while ``command_timeout`` allows, then the brake at every model step; a
        lockstep loom with ``drop_commands`` runs the same. The ``torque`` row of a braked
        period holds its first step's torque.
    late : callable, optional
        Late commands: called with ``k`` for every command; returns the periods ``d >= 0``
        the command answering state k reaches the drive late (0: in time for the period
        after the state). The drive takes, each period, the newest command that has reached
        it and applies its entry for the period, as the realtime loom node does: a command
        ``d`` periods late is applied from its entry ``d`` (the ones before it held the
        older commands' entries). The controller sees every state. Not with ``lose``.
    tell_late : bool
        With ``late``: the controller is told how late each command will be
        (:meth:`BeatupController.forecast` with ``late``, as the controller node estimates it
        from its clock); else it is not.
    command_timeout : float
        The loom's watchdog [s] (``LoomNodeParams.command_timeout``).
    safe_torque, safe_damping : float
        The drive's brake [N·m, N·m·s/rad] (``LoomNodeParams``).

    """
    if late is not None and lose is not None:
        raise ValueError('late and lose are not combined: a lost command is one never late')
    beater = beater or BeaterParams()
    shaft = shaft or ShaftParams()
    profile = profile or ProfileParams()
    feedback = feedback or FeedbackParams()
    T = feedback.period
    substeps = model_substeps(sim_rate, feedback)
    model = LoomModel(beater, shaft, T / substeps)
    ctrl = BeatupController(controller_beater or beater, profile, feedback,
                            shaft_speed=shaft.speed, learning=learning)
    ctrl.start()
    # One row a period (t, θ, θ', reference p/v, nominal p/v, torque, command, shaft angle
    # and speed, flags, demand) into one flat array of doubles: no object kept a period (no
    # garbage collection over the rows, a quarter of the memory of a list of tuples), and
    # fromlist takes a list in half the time extend takes a tuple. Columns split at the end.
    rows = array('d')
    row_ = rows.fromlist
    ut: list[float] = []
    ut_ = ut.append
    impacts: list[ImpactRecord] = []
    pending: list[ImpactRecord] = []
    held: float | None = 0.0
    entries: tuple[float, ...] | None = None  # no command yet: the safe torque, 0
    offset = 0
    hold = hold_limit(round(command_timeout * 1e9), round(T * 1e9))
    limit = beater.torque_limit
    forecast = ctrl.forecast
    lost = 0
    k = 0
    nan = math.nan
    shown = -1
    update = ctrl.update_values  # update() without building the Command
    on_impact = ctrl.on_impact
    step = model.step
    steps_held = model.steps
    shaft_ = model.shaft
    steps = range(substeps)
    rate = feedback.control_rate
    clock = update_clock
    arrived: list[tuple[int, int, tuple[float, ...]]] = []  # late: (due, k, entries)
    newest = -1  # late: the newest command k that has reached the drive
    if (hook is None and sensor is None and drop is None and lose is None and not horizon
            and not time_updates and late is None):
        # The plain loop (no hook, sensor, lost state or command, forecast or timing): the
        # general loop below with those branches taken out; the same calls in the same order.
        while True:
            stamp = k / rate
            theta, omega = model.theta, model.omega
            angle, speed = shaft_.angle, shaft_.speed
            # No command is lost here: the torque the loom applied over the period is the
            # command the controller sent for it, bit for bit, so reporting it changes
            # nothing (tests/test_learning.py, tests/test_law.py) and it is not passed.
            if pending:
                if impacts_first:
                    for record in pending:
                        on_impact(record)
                cmd = update(stamp, theta, omega, angle, speed)
                if not impacts_first:
                    for record in pending:
                        on_impact(record)
                pending = []
            else:
                cmd = update(stamp, theta, omega, angle, speed)
            torque, rp, rv, _, _, np_, nv, _, flags, demand = cmd
            row_([stamp, theta, omega, rp, rv, np_, nv, held, torque, angle, speed, flags,
                  demand])
            if angle // TWO_PI >= picks:  # shaft_.pick, inlined
                break  # this first sample of pick `picks` completes the last pick
            records = steps_held(held, substeps)
            if records:
                pending.extend(records)
                impacts.extend(records)
            held = torque
            k += 1
            if progress is not None:
                pick = int(shaft_.angle // TWO_PI)
                if pick != shown:
                    shown = pick
                    progress(shown, picks)
    else:
        while True:
            if hook is not None:
                hook(k, ctrl, model)
            stamp = k / rate  # as the ROS stamp k * period_ns / 1e9
            theta = true_theta = model.theta
            omega = true_omega = model.omega
            if sensor is not None:
                theta, omega = sensor.position(theta), sensor.velocity(omega)
            angle, speed = shaft_.angle, shaft_.speed
            if drop is not None and k > 0 and drop():
                # Lost: no answer; the period passes with the command held, and the impacts of
                # the periods before wait for the next state that gets through.
                lost += 1
                dropped = True
                torque, flags = (0.0 if held is None else held), 0
                demand = torque
                (rp, rv, _), (np_, nv, _) = ctrl.generator.tracked(stamp), ctrl.nominal(stamp)
            else:
                dropped = False
                if lost:
                    ctrl.skip(lost)
                    lost = 0
                if pending and impacts_first:
                    for record in pending:
                        on_impact(record)
                effort = model.applied_torque if report_effort else nan
                if time_updates:
                    t0 = clock()
                    cmd = update(stamp, theta, omega, angle, speed, effort)
                    ut_(clock() - t0)
                else:
                    cmd = update(stamp, theta, omega, angle, speed, effort)
                if pending and not impacts_first:
                    for record in pending:
                        on_impact(record)
                pending = []
                torque, rp, rv, _, _, np_, nv, _, flags, demand = cmd
            if held is None:
                applied = brake_torque(model.omega, safe_torque, safe_damping, limit)
            else:
                applied = held
            row_([stamp, true_theta, true_omega, rp, rv, np_, nv, applied, torque, angle, speed,
                  flags, demand])
            if shaft_.angle // TWO_PI >= picks:  # shaft_.pick, inlined
                break  # this first sample of pick `picks` completes the last pick
            if held is None:
                for _ in steps:
                    applied = brake_torque(model.omega, safe_torque, safe_damping, limit)
                    records = step(applied)
                    if records:
                        pending.extend(records)
                        impacts.extend(records)
            else:
                records = steps_held(held, substeps)  # substeps x step(held), in one call
                if records:
                    pending.extend(records)
                    impacts.extend(records)
            if late is not None and not dropped:
                # Command k reaches the drive in time for period k + 1 + d; the drive takes
                # the newest one there by period k + 1 and the entry for the period.
                d = late(k)
                entries_k = ((torque, *forecast(horizon, late=d if tell_late else 0)) if horizon
                             else (torque,))
                heappush(arrived, (k + 1 + d, k, entries_k))
                while arrived and arrived[0][0] <= k + 1:
                    _, m, e = heappop(arrived)
                    if m > newest:
                        newest, entries = m, e
                offset = k - newest
                held = 0.0 if entries is None else drive_torque(entries, offset, hold)
            elif late is not None:  # a lost state: no command; what reached the drive goes on
                held = 0.0 if entries is None else drive_torque(entries, k - newest, hold)
            elif lose is None and not horizon:
                held = torque
            else:
                if dropped or (lose is not None and lose(k)):
                    offset += 1
                else:
                    entries = (torque, *forecast(horizon)) if horizon else (torque,)
                    offset = 0
                held = 0.0 if entries is None else drive_torque(entries, offset, hold)
            k += 1
            if progress is not None:
                pick = int(shaft_.angle // TWO_PI)  # shaft_.pick, inlined
                if pick != shown:
                    shown = pick
                    progress(shown, picks)
    a = np.frombuffer(rows).reshape(-1, _COLUMNS).T.copy()
    return Run(a[0], a[1], a[2], a[3], a[4], a[5], a[6], a[7], a[8], a[9], a[10],
               a[11].astype(np.int64), a[12], impacts,
               np.asarray(ut) if time_updates else None, beater, shaft, profile, feedback,
               dict(ctrl.counters), controller_beater, _learning_state(ctrl))


def _learning_state(ctrl: BeatupController) -> dict[str, Any]:
    learner = ctrl.learner
    out: dict[str, Any] = {'learning': ctrl.learning.learning, 'model': list(ctrl.model)}
    if learner is not None:
        out.update(picks_learned=learner.picks_learned, picks_frozen=learner.picks_frozen,
                   periods_substituted=learner.periods_substituted,
                   last_fit=list(learner.last_fit))
    return out


def compare(picks_per_minute: float, picks: int, run_up_time: float = 0.0,
            modes: Sequence[str] = ('closed_loop', 'feedforward_only'),
            beater: BeaterParams | None = None, profile: ProfileParams | None = None,
            feedback: FeedbackParams | None = None,
            progress: Callable[[str, int, int], None] | None = None,
            controller_beater: BeaterParams | None = None,
            learning: LearningParams | None = None,
            sensor: Callable[[], SensorLike | None] | None = None) -> dict[str, Run]:
    """Run the same scenario in each mode; return the runs by mode.

    ``beater`` is the loom's truth, ``controller_beater`` what the controller is told (default
    the truth); ``sensor`` makes a fresh sensor for each run (the same seed, the same noise).
    """
    shaft = ShaftParams(picks_per_minute=picks_per_minute, run_up_time=run_up_time)
    feedback = feedback or FeedbackParams()
    out = {}
    for mode in modes:
        cb = None if progress is None else (lambda p, n, m=mode: progress(m, p, n))
        out[mode] = run(beater, shaft, profile, replace(feedback, mode=mode), picks=picks,
                        progress=cb, controller_beater=controller_beater, learning=learning,
                        sensor=None if sensor is None else sensor())
    return out


#: ``--plant`` names besides the BeaterParams fields: the loom node's sensor settings.
SENSOR_NAMES = ('encoder_counts', 'velocity_noise', 'seed')


def _convert(default: Any, text: str, name: str) -> Any:
    if isinstance(default, bool):
        if text.lower() not in ('true', 'false', '1', '0'):
            raise ValueError(f'{name}: {text!r} is not a bool (true or false)')
        return text.lower() in ('true', '1')
    if isinstance(default, int):
        return int(text)
    if isinstance(default, float):
        return float(text)
    return text


def assignments(items: Sequence[str], groups: dict[str, Any]) -> dict[str, Any]:
    """Apply ``NAME=VALUE`` items to the parameter sets ``groups`` (by name); return them.

    Each name must be a field of exactly one group; the value is converted to the field's
    type and the changed set validated (:class:`~beatup_common.schema.ParameterError`).
    """
    changes: dict[str, dict[str, Any]] = {g: {} for g in groups}
    for item in items:
        name, sep, text = item.partition('=')
        name = name.strip()
        if not sep:
            raise ValueError(f'{item!r} is not NAME=VALUE')
        owner = [g for g, obj in groups.items()
                 if name in {f.name for f in dataclasses.fields(obj)}]
        if not owner:
            known = sorted(f.name for obj in groups.values() for f in dataclasses.fields(obj))
            raise ValueError(f'unknown parameter {name!r}; known: {", ".join(known)}')
        g = owner[0]
        changes[g][name] = _convert(getattr(groups[g], name), text.strip(), name)
    return {g: replace(obj, **changes[g]) if changes[g] else obj for g, obj in groups.items()}


def _jsonable(value: Any) -> Any:
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return None if math.isnan(v) else ('inf' if v == math.inf else '-inf'
                                           if v == -math.inf else v)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_jsonable(v) for v in value]
    return value


def run_record(r: Run, torque_limit: float | None = None) -> dict[str, Any]:
    """Return ``{'summary', 'goals', 'per_pick', 'learning'}`` of a run, JSON-ready.

    Every per-pick metric as a list (NaN as null, an infinite settling time as ``"inf"``).
    """
    m = r.metrics()
    s = summarize(m, set_velocity=r.profile.beat_up_velocity,
                  from_rest=bool(r.shaft_speed.size and r.shaft_speed[0] == 0.0))
    limit = r.beater.torque_limit if torque_limit is None else torque_limit
    return _jsonable({'summary': s.as_dict(), 'goals': goals(s, limit),
                      'per_pick': {f: getattr(m, f) for f in m._fields},
                      'learning': r.learning or {}})


def format_value(value: float, spec: str) -> str:
    """Format a table value: ``n/a`` for NaN, ``never`` for inf, else ``format(value, spec)``."""
    if isinstance(value, float) and math.isnan(value):
        return 'n/a'
    if isinstance(value, float) and math.isinf(value):
        return 'never'
    return format(value, spec)


ROWS: tuple[tuple[str, str, Callable[[Summary], Any], str], ...] = (
    ('picks', '', lambda s: s.picks, 'd'),
    ('picks without impact', '', lambda s: s.picks_without_impact, 'd'),
    ('impact velocity mean', 'rad/s', lambda s: s.impact_velocity_mean, '.4f'),
    ('impact velocity CV', '%', lambda s: 100 * s.impact_velocity_cv, '.3f'),
    ('starting mark: max dev. from the set velocity', '%', lambda s: 100 * s.starting_mark,
     '.3f'),
    ('started from rest (1: yes)', '', lambda s: int(s.from_rest), 'd'),
    ('secondary impacts (all picks)', '', lambda s: s.secondary_impacts, 'd'),
    ('secondary impacts after pick 10', '', lambda s: s.secondary_impacts_after_skip, 'd'),
    ('peak post-impact velocity error, mean', 'rad/s', lambda s: s.peak_error_mean, '.3f'),
    ('peak post-impact velocity error, max', 'rad/s', lambda s: s.peak_error_max, '.3f'),
    ('pick-to-pick growth factor', '', lambda s: s.growth_factor, '.3f'),
    ('settling to 5 % of the jump, max', 'pick', lambda s: s.settling_max, '.3f'),
    ('settling, mean', 'ms', lambda s: 1e3 * s.settling_mean, '.2f'),
    ('tracking RMS error vs nominal, mean', 'mrad', lambda s: 1e3 * s.tracking_rms_mean,
     '.3f'),
    ('torque peak', 'N*m', lambda s: s.torque_peak, '.2f'),
    ('demand peak (unsaturated command)', 'N*m', lambda s: s.demand_peak, '.2f'),
    ('saturated periods', '%', lambda s: 100 * s.saturated_share, '.3f'),
)


def markdown_table(results: dict[str, dict[str, Run]], torque_limit: float | None = None
                   ) -> str:
    """Return a markdown table, one column per ``results[scenario][mode]`` run."""
    columns = [(name, mode, r.summary()) for name, runs in results.items()
               for mode, r in runs.items()]
    head = '| metric | unit | ' + ' | '.join(f'{n} {m}' for n, m, _ in columns) + ' |'
    lines = [head, '|---|---|' + '---|' * len(columns)]
    for label, unit, get, spec in ROWS:
        cells = ' | '.join(format_value(get(s), spec) for _, _, s in columns)
        lines.append(f'| {label} | {unit} | {cells} |')
    if torque_limit is not None:
        checks = [goals(s, torque_limit) for _, _, s in columns]
        for goal in GOALS:
            cells = ' | '.join('yes' if c[goal] else '**no**' for c in checks)
            lines.append(f'| goal: {goal} | | {cells} |')
    return '\n'.join(lines) + '\n'
