"""The DRRD reference of the beater, planned with Ruckig and locked to the main-shaft phase.

Each pick (one main-shaft revolution) is Dwell, Rise, Return, Dwell (the cam law of the
paper's Fig. 1 mechanism, here produced by a drive). The windows are fractions of the pick
(:class:`~beatup_control.params.ProfileParams`); their lengths in seconds follow from the
shaft speed. Two jerk-limited Ruckig segments make the motion:

- **rise**: from rest at ``back_position`` to the fell, arriving with the beat-up velocity
  (Ruckig ``target_velocity``) at the end of the rise window (Ruckig ``minimum_duration`` =
  the window, so the time-optimal profile is stretched to end exactly at the window end);
- **return**: from the fell with the beat-up velocity back to rest at ``back_position`` at the
  end of the return window (again ``minimum_duration``).

The reference is continuous in position, velocity and acceleration; just after the rise end it
runs a few milliradians beyond the fell, which the beater never follows: it has hit the fell.

Three references are kept apart:

- the **nominal** DRRD (:meth:`DrrdGenerator.nominal`): rise and return as planned from the
  shaft phase, re-planned only when the shaft speed changes enough to move a window end by
  more than ``relock_tolerance`` (run-up, speed change), never after an impact;
- the **tracked** reference (:meth:`DrrdGenerator.tracked`): the nominal, except after an
  impact, when it is re-planned from the measured post-impact state (:meth:`replan`) onto the
  nominal: Ruckig to the nominal's own state ``rejoin_fraction`` of a pick later, or, when
  that cannot be met, to rest at ``back_position`` by the end of the return window;
- a jerk-limited **stop** to rest at ``back_position`` (:meth:`DrrdGenerator.stop`).

All planning is offline (``Ruckig.calculate`` and ``Trajectory.at_time``), so the reference is
a deterministic function of the calls made; time is always an argument. The feasibility of a
parameter set at a loom speed is checked by :func:`nominal_drrd` (raises
:class:`InfeasibleProfile`), at configure time and before a parameter change is accepted.

This module imports nothing from ROS.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

from ruckig import InputParameter, Result, Ruckig, RuckigError, Trajectory

from beatup_control.params import ProfileParams
from beatup_sim.model import TWO_PI, BeaterParams

__all__ = [
    'RefPoint', 'InfeasibleProfile', 'Segment', 'NominalDrrd', 'DrrdGenerator', 'plan',
    'nominal_drrd', 'window_durations', 'feedforward', 'max_shaft_speed', 'STAGES',
    'RISE_LEAD',
]

#: Slack allowed between a planned duration and its window [s] (rounding of Ruckig's time).
_TIME_EPS = 1e-9
#: After an impact, later join points are tried this fraction of a pick apart ...
_REJOIN_STEP = 0.025
#: ... at most this many times, before falling back to rest at the end of the return;
_REJOIN_TRIES = 12
#: ... and the first one met is refined by this many bisections towards the last one missed.
_REJOIN_REFINE = 2
#: The rise of a pick is planned this many control periods before it starts (at least two:
#: the torque up to the next period is committed). The controller's forecast of the next
#: commands (:meth:`BeatupController.forecast`, the ``command_horizon`` entries of each
#: command) reaches ``horizon + 2`` periods ahead: with the rise planned this early a
#: forecast of up to 10 entries sees the rise begin instead of more dwell. At the fastest
#: feasible speed (about 690 ppm, 87 periods a pick) the plan still comes after the pick's
#: start (phase 0.15 - 12/87 > 0), where the pick-to-pick map takes its section. A longer
#: horizon needs this at least ``horizon + 2`` (20 entries: 22, which at 600 ppm plans the
#: rise before the pick's start; docs/realtime.md, "The default horizon").
RISE_LEAD = 12
#: Stages of the generator, in order of a pick.
STAGES = ('idle', 'wait', 'rise', 'return', 'stop')
_IDLE, _WAIT, _RISE, _RETURN, _STOP = range(5)


_tuple_new = tuple.__new__


class RefPoint(NamedTuple):
    """One point of a reference: position [rad], velocity [rad/s], acceleration [rad/s²]."""

    position: float
    velocity: float
    acceleration: float


class InfeasibleProfile(ValueError):
    """A DRRD that cannot be met at the given loom speed within the kinematic limits."""


def feedforward(beater: BeaterParams, point: RefPoint) -> float:
    """Return the torque ``J θ'' + c θ' + K θ`` [N·m] that moves the beater along ``point``."""
    return (beater.inertia * point.acceleration + beater.damping * point.velocity
            + beater.shaft_stiffness * point.position)


def window_durations(profile: ProfileParams, shaft_speed: float) -> tuple[float, float]:
    """Return the rise and return window lengths [s] at a constant shaft speed [rad/s]."""
    if not shaft_speed > 0.0:
        raise InfeasibleProfile(f'shaft speed {shaft_speed!r} rad/s: the loom is stopped')
    pick = TWO_PI / shaft_speed
    return profile.rise_fraction * pick, profile.return_fraction * pick


def _pick_angles(profile: ProfileParams, pick: int) -> tuple[float, float, float]:
    """Shaft angles [rad] where ``pick``'s rise starts, its beat comes and its return ends."""
    return ((pick + profile.rise_start) * TWO_PI, (pick + profile.rise_end) * TWO_PI,
            (pick + profile.return_end) * TWO_PI)


class Segment:
    """A Ruckig trajectory placed in absolute time: starts at ``t0`` [s].

    Optional constant-velocity stretches may come before (``head`` [s]) and after (``tail``
    [s]) the Ruckig part: the beat-up approach, in which the reference holds the beat-up
    velocity for ``approach_time`` on both sides of the nominal contact, so that the impact
    velocity does not hang on the exact instant the beater meets the fell. :meth:`at` holds
    the final point after the end (Ruckig itself would extrapolate) and, before ``t0``,
    answers from the segment this one replaced (:meth:`follows`) or holds the start point.
    """

    __slots__ = ('trajectory', 't0', 'duration', 't1', 'start', 'end', 'head', 'tail',
                 '_rk_t0', '_rk_t1', '_tail_p0', 'before', 'at_time')

    def __init__(self, trajectory: Trajectory, t0: float, start: RefPoint, end: RefPoint,
                 head: float = 0.0, tail: float = 0.0) -> None:
        self.trajectory = trajectory
        self.at_time = trajectory.at_time
        """``trajectory.at_time``, bound once (the controller calls it twice a period)."""
        self.t0 = t0
        self.head = head
        self.tail = tail
        self.duration = head + trajectory.duration + tail
        self._rk_t0 = t0 + head
        self._rk_t1 = self._rk_t0 + trajectory.duration
        self.t1 = t0 + self.duration
        self.start = start
        self.end = end
        self._tail_p0 = end.position - end.velocity * tail
        self.before: Segment | None = None
        """The segment this one replaced, still answering for times before ``t0``."""

    def follows(self, previous: Segment) -> Segment:
        """Let ``previous`` answer for times before ``t0`` (one level kept); return self."""
        previous.before = None
        self.before = previous
        return self

    def at(self, t: float) -> RefPoint:
        """Return the reference point at absolute time ``t`` [s]."""
        # (tuple.__new__ builds the RefPoints: NamedTuple.__new__ without its Python call)
        if t >= self._rk_t1:
            end = self.end
            if t >= self.t1:
                return end
            v = end.velocity
            return _tuple_new(RefPoint, (self._tail_p0 + v * (t - self._rk_t1), v, 0.0))
        dt = t - self._rk_t0
        if dt < 0.0:
            start = self.start
            if t > self.t0:
                v = start.velocity
                return _tuple_new(RefPoint, (start.position + v * (t - self.t0), v, 0.0))
            before = self.before
            return start if before is None or t == self.t0 else before.at(t)
        p, v, a = self.at_time(dt)
        return _tuple_new(RefPoint, (p[0], v[0], a[0]))  # RefPoint(...) without its __new__

    def at_two(self, ta: float, tb: float) -> tuple[float, RefPoint | tuple[float, float, float]]:
        """Return the position at ``ta`` and the point at ``tb`` (``ta <= tb``) in one call.

        ``(at(ta).position, at(tb))``, the same numbers; both inside the Ruckig part (the
        common case: the controller's mid-period and end-of-period reference) without the
        dispatch of :meth:`at`.
        """
        rk0 = self._rk_t0
        dta = ta - rk0
        if dta >= 0.0 and tb < self._rk_t1:
            at_time = self.at_time
            pa = at_time(dta)[0][0]
            p, v, a = at_time(tb - rk0)
            return pa, (p[0], v[0], a[0])
        return self.at(ta)[0], self.at(tb)


class _Planner:
    """One-DoF offline Ruckig with a reused input parameter (no per-call allocation)."""

    def __init__(self, profile: ProfileParams) -> None:
        self._otg = Ruckig(1)
        self._inp = InputParameter(1)
        self.set_limits(profile)

    def set_limits(self, profile: ProfileParams) -> None:
        inp = self._inp
        inp.max_velocity = [profile.max_velocity]
        inp.max_acceleration = [profile.max_acceleration]
        inp.max_jerk = [profile.max_jerk]

    def plan(self, start: RefPoint, target: RefPoint, t0: float, duration: float | None,
             tail: float = 0.0, head: float = 0.0) -> Segment:
        inp = self._inp
        inp.current_position = [start.position + start.velocity * head]
        inp.current_velocity = [start.velocity]
        inp.current_acceleration = [0.0 if head > 0.0 else start.acceleration]
        inp.target_position = [target.position - target.velocity * tail]
        inp.target_velocity = [target.velocity]
        inp.target_acceleration = [0.0 if tail > 0.0 else target.acceleration]
        if duration is not None:
            duration -= tail + head
        inp.minimum_duration = duration if duration is not None and duration > 0.0 else None
        trajectory = Trajectory(1)
        try:
            result = self._otg.calculate(inp, trajectory)
        except (RuckigError, ValueError) as exc:
            # (ruckig 0.19.4's Python Result enum lacks some error codes, e.g. -101 for an
            # input it cannot time: that surfaces as ValueError)
            raise InfeasibleProfile(f'Ruckig refused the input: {exc}') from exc
        if result not in (Result.Working, Result.Finished):
            raise InfeasibleProfile(
                f'Ruckig found no trajectory from {tuple(start)} to {tuple(target)}: {result}')
        return Segment(trajectory, t0, start, target, head, tail)


def plan(profile: ProfileParams, start: RefPoint, target: RefPoint,
         duration: float | None = None, t0: float = 0.0, tail: float = 0.0,
         head: float = 0.0) -> Segment:
    """Plan one jerk-limited segment from ``start`` to ``target`` within the profile limits.

    Parameters
    ----------
    profile : ProfileParams
        Supplies the velocity, acceleration and jerk limits.
    start, target : RefPoint
        Initial and final states; the initial state may lie outside the limits (a velocity
        jump after an impact): Ruckig brings it back inside first.
    duration : float, optional
        Ruckig ``minimum_duration`` [s]: the segment lasts exactly this long when it can,
        longer when the limits need more time (check ``Segment.duration``).
    t0 : float
        Absolute start time of the segment [s].
    tail : float
        Constant-velocity tail [s] at the end: Ruckig plans to the point ``tail`` seconds
        before ``target`` on a line of constant ``target.velocity`` (``target.acceleration``
        must then be 0), and the segment follows that line into ``target``.
    head : float
        Constant-velocity head [s] at the start: the segment first follows ``start.velocity``
        for ``head`` seconds (``start.acceleration`` is taken as 0), then Ruckig.

    Raises
    ------
    InfeasibleProfile
        Ruckig found no trajectory (invalid input or no solution).

    """
    return _Planner(profile).plan(start, target, t0, duration, tail, head)


class NominalDrrd(NamedTuple):
    """The nominal DRRD of one pick at a constant shaft speed, checked feasible."""

    shaft_speed: float
    """Shaft speed [rad/s] the windows were computed for."""
    pick_period: float
    """Duration of one pick [s]."""
    rise: Segment
    """Rise segment, starting at time 0 at the rise start."""
    ret: Segment
    """Return segment, starting at the rise end."""
    rise_start: float
    """Shaft phase of the rise start."""
    peak_feedforward: float
    """Largest |J θ'' + c θ' + K θ| over the pick [N·m]."""
    min_rise: float
    """Shortest possible rise within the limits [s]."""
    min_return: float
    """Shortest possible return within the limits [s]."""

    def at_phase(self, phase: float) -> RefPoint:
        """Return the nominal reference at shaft phase ``phase`` (fraction of the pick)."""
        phase = phase % 1.0
        t = (phase - self.rise_start) * self.pick_period
        if t < 0.0:
            return self.rise.start
        if t < self.rise.t1:
            return self.rise.at(t)
        return self.ret.at(t)


def _peak_feedforward(beater: BeaterParams, segment: Segment, samples: int = 400) -> float:
    peak = 0.0
    for i in range(samples + 1):
        point = segment.at(segment.t0 + segment.duration * i / samples)
        peak = max(peak, abs(feedforward(beater, point)))
    return peak


def nominal_drrd(profile: ProfileParams, beater: BeaterParams,
                 shaft_speed: float) -> NominalDrrd:
    """Plan the nominal DRRD at ``shaft_speed`` [rad/s] and check that it is feasible.

    Raises
    ------
    InfeasibleProfile
        With the reason: the back position is not behind the fell, a window is shorter than
        the fastest rise or return within the limits at this loom speed, or the nominal
        feedforward needs more than ``torque_headroom * torque_limit``.

    """
    fell = beater.fell_position
    if not profile.back_position < fell:
        raise InfeasibleProfile(
            f'back_position {profile.back_position!r} rad is not behind the fell at '
            f'{fell!r} rad')
    rise_window, return_window = window_durations(profile, shaft_speed)
    planner = _Planner(profile)
    rest = RefPoint(profile.back_position, 0.0, 0.0)
    beat = RefPoint(fell, profile.beat_up_velocity, 0.0)
    rise = planner.plan(rest, beat, 0.0, rise_window, profile.approach_time)
    ppm = shaft_speed * 60.0 / TWO_PI
    min_rise = rise.trajectory.independent_min_durations[0] + profile.approach_time
    if rise.duration > rise_window + _TIME_EPS:
        raise InfeasibleProfile(
            f'rise window {1e3 * rise_window:.2f} ms at {ppm:.4g} ppm is shorter than the '
            f'fastest rise within the limits, {1e3 * min_rise:.2f} ms (rise_fraction, '
            f'max_velocity, max_acceleration, max_jerk, beat_up_velocity)')
    ret = planner.plan(beat, rest, rise.t1, return_window, head=profile.approach_time)
    min_return = ret.trajectory.independent_min_durations[0] + profile.approach_time
    if ret.duration > return_window + _TIME_EPS:
        raise InfeasibleProfile(
            f'return window {1e3 * return_window:.2f} ms at {ppm:.4g} ppm is shorter than the '
            f'fastest return within the limits, {1e3 * min_return:.2f} ms (return_fraction, '
            f'max_velocity, max_acceleration, max_jerk)')
    peak = max(_peak_feedforward(beater, rise), _peak_feedforward(beater, ret),
               abs(feedforward(beater, rest)))
    budget = profile.torque_headroom * beater.torque_limit
    if peak > budget:
        raise InfeasibleProfile(
            f'the nominal feedforward needs {peak:.3g} N*m at {ppm:.4g} ppm, more than '
            f'torque_headroom x torque_limit = {budget:.3g} N*m (lower max_acceleration or '
            f'beat_up_velocity, or lengthen the windows)')
    return NominalDrrd(shaft_speed, TWO_PI / shaft_speed, rise, ret, profile.rise_start, peak,
                       min_rise, min_return)


class DrrdGenerator:
    """Phase-locked DRRD reference with re-plans, advanced once per control period.

    Parameters
    ----------
    profile : ProfileParams
        Windows, beat-up velocity, back position and limits.
    beater : BeaterParams
        Supplies the fell position.
    period : float
        Control period T [s]: the look-ahead for planning a rise and the shortest window
        remainder still worth re-planning are multiples of it.

    Notes
    -----
    Call :meth:`advance` with the state's time and shaft angle/speed before reading
    :meth:`tracked` or :meth:`nominal` for that period. A new profile (:meth:`set_profile`)
    takes effect at the next pick, so a change never makes the reference jump.

    """

    def __init__(self, profile: ProfileParams, beater: BeaterParams, period: float) -> None:
        self._period = period
        self._take_limits(profile)
        self._next_profile: ProfileParams | None = None
        self._beater = beater
        self._planner = _Planner(profile)
        self._stage = _IDLE
        self._pick = 0
        self._angles = (0.0, 0.0, 0.0)
        self._rest = RefPoint(profile.back_position, 0.0, 0.0)
        self._rise: Segment | None = None
        self._ret: Segment | None = None
        self._override: Segment | None = None
        self._settle_until = -math.inf
        self._speed = 0.0
        self._join_hint = (0.0, 0.0)  # (shaft speed, join offset [s]) of the last re-plan
        self._rise_due = math.nan  # while waiting: when the rise starts at this speed [s]
        self._returned_t = math.nan  # time [s] and shaft angle [rad] of the last return period
        self._returned_angle = math.nan
        self._preview: tuple[tuple[tuple[Any, ...], float], Any] | None = None  # (key, rise)
        self.version = 0
        """Incremented whenever a segment is planned or dropped: evaluations made under an
        older version may differ (the controller caches evaluations under it)."""
        self.replans = 0
        """Re-plans after impacts so far."""
        self.relocks = 0
        """Re-plans of a window in progress after a shaft-speed change so far."""
        self.late = 0
        """Segments that could not meet their window (planned longer than asked)."""

    # -- configuration ----------------------------------------------------------------

    @property
    def profile(self) -> ProfileParams:
        """The profile parameters in force."""
        return self._profile

    @property
    def stage(self) -> str:
        """One of :data:`STAGES`: idle, wait (dwell before the rise), rise, return, stop."""
        return STAGES[self._stage]

    @property
    def pick(self) -> int:
        """Pick number of the DRRD being generated (or waited for)."""
        return self._pick

    @property
    def rejoined(self) -> bool:
        """True when the tracked reference is the nominal (no re-plan in progress)."""
        return self._override is None

    def set_profile(self, profile: ProfileParams) -> None:
        """Use ``profile`` from the next pick on (check it first with :func:`nominal_drrd`)."""
        self._next_profile = profile

    def set_beater(self, beater: BeaterParams) -> None:
        """Use a new fell position from the next segment planned on."""
        self._beater = beater
        self._join_hint = (0.0, 0.0)

    def start(self, position: float | None = None, velocity: float = 0.0,
              t0: float | None = None) -> None:
        """Start generating, synchronised to the next pick whose rise has not begun.

        ``position`` [rad] is the rest the reference holds until that rise (default:
        ``back_position``); the rise starts from it. A beater found moving (``velocity``
        [rad/s] given with the time ``t0`` [s] it was measured at, as after a restart on a
        new time line) is first brought to rest at ``back_position`` by a jerk-limited
        segment from ``(position, velocity, 0)``, and the pick is the first whose rise
        begins after that segment ends.
        """
        self._apply_profile()
        rest = self._profile.back_position if position is None else position
        self._rise = self._ret = self._override = None
        self._rise_due = math.nan
        self._settle_until = -math.inf
        if t0 is not None and position is not None and velocity != 0.0:
            back = RefPoint(self._profile.back_position, 0.0, 0.0)
            try:
                self._override = self._planner.plan(RefPoint(position, velocity, 0.0), back,
                                                    t0, None)
                self._settle_until = self._override.t1
                rest = back.position
            except InfeasibleProfile:
                self._override = None
        self._rest = RefPoint(rest, 0.0, 0.0)
        self.version += 1
        self._stage = _WAIT
        self._pick = -1  # chosen at the next advance, from the shaft angle

    def hold(self, point: RefPoint) -> None:
        """Stop generating and hold ``point`` (velocity and acceleration are set to zero)."""
        self._rest = RefPoint(point.position, 0.0, 0.0)
        self._rise = self._ret = self._override = None
        self.version += 1
        self._stage = _IDLE

    def _take_limits(self, profile: ProfileParams) -> None:
        self._profile = profile
        # (read every period by advance(), formed once)
        self._min_speed = profile.min_shaft_speed
        self._relock = profile.relock_tolerance
        self._guard = 5.0 * self._period  # no re-lock this close to a window's end

    def _apply_profile(self) -> None:
        if self._next_profile is not None:
            self._take_limits(self._next_profile)
            self._planner.set_limits(self._profile)
            self._next_profile = None
            self._join_hint = (0.0, 0.0)

    # -- evaluation -------------------------------------------------------------------

    def nominal(self, t: float) -> RefPoint:
        """Return the nominal DRRD (no re-plan after impacts) at time ``t`` [s]."""
        rise = self._rise
        if rise is None:
            return self._rest
        if t < rise.t1:
            return rise.at(t)  # the rest (its start) before it, or the segment it replaced
        return self._ret.at(t)  # type: ignore[union-attr]

    def tracked(self, t: float) -> RefPoint:
        """Return the reference the feedback tracks at time ``t`` [s]."""
        override = self._override
        if override is not None and (t < override.t1 or self._stage == _STOP):
            return override.at(t)
        rise = self._rise  # nominal(t), inlined
        if rise is None:
            return self._rest
        if t < rise.t1:
            return rise.at(t)
        return self._ret.at(t)  # type: ignore[union-attr]

    def tracked_source(self, ta: float, tb: float) -> Segment | RefPoint | None:
        """Return what answers :meth:`tracked` at every ``t`` in ``[ta, tb]`` (``ta <= tb``).

        A :class:`Segment` (``tracked(t)`` is its ``at(t)``), the rest point held, or None
        when the answer changes between ``ta`` and ``tb`` (call :meth:`tracked`). The
        controller evaluates the held period's reference through it: one dispatch for two
        instants.
        """
        override = self._override
        if override is not None:
            if tb < override.t1 or self._stage == _STOP:
                return override
            if ta < override.t1:
                return None
        rise = self._rise
        if rise is None:
            return self._rest
        if tb < rise.t1:
            return rise
        if ta >= rise.t1:
            return self._ret
        return None

    @property
    def stopped(self) -> bool:
        """True once a stop (:meth:`stop`) has reached rest."""
        return self._stage == _STOP and self._override is None

    # -- the schedule -----------------------------------------------------------------

    def advance(self, t: float, shaft_angle: float, shaft_speed: float) -> bool:
        """Move the schedule to time ``t`` [s] with the shaft angle [rad] and speed [rad/s].

        Starts the rise of the pick when its phase comes (looking one period and a half
        ahead), moves on to the return and to the next pick, and re-plans the window in
        progress when the shaft speed predicts its end more than ``relock_tolerance`` away
        from the plan. Returns True when a segment had to be planned longer than its window.
        """
        stage = self._stage
        self._speed = shaft_speed
        if stage == _IDLE:
            return False
        if stage == _STOP:
            override = self._override
            if override is not None and t >= override.t1:
                self._rest = override.end
                self._override = None
                self.version += 1
            return False
        override = self._override
        if override is not None and t >= override.t1:
            self._override = None
            self.version += 1
        late = False
        if stage == _WAIT:
            if self._pick < 0:
                # (after a settling segment: the shaft angle at its end, at this speed)
                ahead = max(0.0, self._settle_until - t) * max(shaft_speed, 0.0)
                self._choose_pick(shaft_angle + ahead)
            if shaft_speed < self._min_speed:
                return False
            a_r0, a_r1, a_ret = self._angles
            t_r0 = self._rise_due = t + (a_r0 - shaft_angle) / shaft_speed
            if t_r0 <= t + RISE_LEAD * self._period:
                # The torque up to t + T is committed: the rise starts at t + T at the earliest.
                late = self._start_rise(t, max(t_r0, t + self._period), shaft_angle,
                                        shaft_speed)
        elif stage == _RISE:
            rise = self._rise
            assert rise is not None
            if t >= rise.t1:
                self._stage = _RETURN
            elif (shaft_speed >= self._min_speed and t > rise.t0
                  and t < rise.t1 - rise.tail - self._guard):
                predicted = t + (self._angles[1] - shaft_angle) / shaft_speed
                # (_drifted's first test inlined: most periods have not drifted)
                if (not abs(predicted - rise.t1) <= self._relock
                        and self._drifted(predicted, rise.t1, t, rise.duration)):
                    late = self._relock_rise(t, predicted, shaft_speed)
        if self._stage == _RETURN:
            ret = self._ret
            assert ret is not None
            # (preview_rise: the next pick's rise from here)
            self._returned_t, self._returned_angle = t, shaft_angle
            if t >= ret.t1 and self._override is None:
                self._next_pick(ret.end, t, shaft_angle, shaft_speed)
            elif (shaft_speed >= self._min_speed and t < ret.t1
                  and t + self._period > ret._rk_t0):  # (_rk_t0: t0 + head)
                predicted = t + (self._angles[2] - shaft_angle) / shaft_speed
                if (not abs(predicted - ret.t1) <= self._relock
                        and self._drifted(predicted, ret.t1, t, ret.duration)):
                    late = self._relock_return(t, predicted)
        if late:
            self.late += 1
        return late

    def _choose_pick(self, shaft_angle: float) -> None:
        turns = shaft_angle / TWO_PI
        pick = math.floor(turns)
        if turns - pick > self._profile.rise_start + 1e-12:
            pick += 1  # the rise of this pick has begun: synchronise to the next one
        self._set_pick(pick)

    def _set_pick(self, pick: int) -> None:
        self._pick = pick
        self._angles = _pick_angles(self._profile, pick)

    def _next_pick(self, rest: RefPoint, t: float, shaft_angle: float,
                   shaft_speed: float) -> None:
        self._rest = rest
        self._rise = self._ret = None
        self.version += 1
        self._apply_profile()
        self._set_pick(self._pick + 1)
        self._stage = _WAIT
        # When the rise is due at this speed (the wait stage sets it again each period).
        self._rise_due = (t + (self._angles[0] - shaft_angle) / shaft_speed
                          if shaft_speed >= self._min_speed else math.nan)

    def _drifted(self, predicted: float, planned: float, t: float, window: float) -> bool:
        if abs(predicted - planned) <= self._profile.relock_tolerance:
            return False
        remaining = planned - t
        return remaining > max(5.0 * self._period, 0.1 * window)

    def _targets(self) -> tuple[RefPoint, RefPoint]:
        p = self._profile
        beat = RefPoint(self._beater.fell_position, p.beat_up_velocity, 0.0)
        return beat, RefPoint(p.back_position, 0.0, 0.0)

    def _start_rise(self, t: float, t_r0: float, shaft_angle: float, speed: float) -> bool:
        _, a_r1, a_ret = self._angles
        start_angle = max(shaft_angle + (t_r0 - t) * speed, self._angles[0])
        rise_window = (a_r1 - start_angle) / speed
        beat, rest = self._targets()
        try:
            rise = self._planner.plan(self._rest, beat, t_r0, rise_window,
                                      self._profile.approach_time)
            ret = self._planner.plan(beat, rest, rise.t1, (a_ret - a_r1) / speed,
                                     head=self._profile.approach_time)
        except InfeasibleProfile:
            return True  # keep dwelling; retried next period
        self._rise, self._ret = rise, ret
        self.version += 1
        self._stage = _RISE
        return (rise.duration > rise_window + _TIME_EPS
                or ret.duration > (a_ret - a_r1) / speed + _TIME_EPS)

    def _relock_rise(self, t: float, predicted_end: float, speed: float) -> bool:
        rise = self._rise
        assert rise is not None
        beat, rest = self._targets()
        ts = t + self._period  # the torque up to t + T is committed
        window = predicted_end - ts
        return_window = (self._angles[2] - self._angles[1]) / speed
        try:
            new_rise = self._planner.plan(rise.at(ts), beat, ts, window, rise.tail)
            new_ret = self._planner.plan(beat, rest, new_rise.t1, return_window,
                                         head=self._profile.approach_time)
        except InfeasibleProfile:
            return True
        self._rise, self._ret = new_rise.follows(rise), new_ret
        self.version += 1
        self.relocks += 1
        return (new_rise.duration > window + _TIME_EPS
                or new_ret.duration > return_window + _TIME_EPS)

    def _relock_return(self, t: float, predicted_end: float) -> bool:
        ret = self._ret
        assert ret is not None
        override = self._override
        ts = t + self._period
        tracked_then = self.tracked(ts)
        window = predicted_end - ts
        try:
            new_ret = self._planner.plan(ret.at(ts), ret.end, ts, window)
        except InfeasibleProfile:
            return True
        self._ret = new_ret.follows(ret)
        self.version += 1
        self.relocks += 1
        late = new_ret.duration > window + _TIME_EPS
        if override is not None:
            # Keep the re-planned reference joining the (moved) nominal.
            step = _REJOIN_STEP * TWO_PI / max(self._speed, self._profile.min_shaft_speed)
            late = self._replan_from(ts, tracked_then, override.t1, step) or late
            if self._override is not None and self._override is not override:
                self._override.follows(override)
        return late

    # -- re-plans ---------------------------------------------------------------------

    def replan(self, t0: float, position: float, velocity: float, acceleration: float,
               shaft_speed: float) -> bool:
        """Re-plan the tracked reference from a measured state at ``t0`` [s] (after impact).

        The new segment starts at ``(position, velocity, acceleration)`` and meets the nominal
        DRRD, in position, velocity and acceleration, at the earliest of the instants
        ``rejoin_fraction``, ``rejoin_fraction + 0.025``, ... of a pick (at ``shaft_speed``
        [rad/s]) after ``t0`` that lies behind the fell on the nominal's way back and that
        Ruckig can meet on time (refined by two bisections); failing that, the target is rest
        at ``back_position`` by the end of the return window. The join found is remembered:
        the next re-plan at the same shaft speed starts its search there (one Ruckig call in
        steady running instead of several). Returns True when even the rest target is late
        (the segment is planned longer than the time left).
        """
        if self._stage in (_IDLE, _STOP):
            return False
        speed, offset, step = self._join(shaft_speed)
        self.replans += 1
        late = self._replan_from(t0, RefPoint(position, velocity, acceleration), t0 + offset,
                                 step)
        override = self._override
        if override is not None and override.end is not self._ret_end():
            self._join_hint = (speed, override.t1 - t0)
        else:
            self._join_hint = (0.0, 0.0)
        if late:
            self.late += 1
        return late

    def preview_replan(self, t0: float, position: float, velocity: float, acceleration: float,
                       shaft_speed: float) -> Segment | None:
        """Return the segment :meth:`replan` would plan now, changing nothing.

        The same search from the same join hint, the same Ruckig calls and the same numbers
        (the controller's forecast previews the re-plan after an impact it foresees), but no
        segment is installed and neither the hint, the version nor a counter moves. None
        when :meth:`replan` would keep the tracked reference as it is (idle, stopping, or no
        segment could be planned). The tracked reference once re-planned is the segment
        before its end and :meth:`nominal` from there on.
        """
        if self._stage in (_IDLE, _STOP):
            return None
        _, offset, step = self._join(shaft_speed)
        return self._plan_from(t0, RefPoint(position, velocity, acceleration), t0 + offset,
                               step)[0]

    def preview_rise(self, until: float = math.inf) -> tuple[Segment, Segment] | None:
        """Return the rise and return :meth:`advance` will plan for the next pick.

        While the generator returns from the beat or waits for a rise it has not planned
        yet (it plans one :data:`RISE_LEAD` periods before it starts), the segments it will
        plan if the shaft keeps the speed of the last :meth:`advance`: the same Ruckig calls
        from the rest to the beat and back, in the windows of that speed; nothing is
        installed. None when the rise starts at or after ``until`` [s], when there is no
        such pick (idle, stopping, a rise planned, a settling segment, a profile change
        pending for the next pick) or the plan fails. The controller's forecast looks past
        the rise's planning with it. Kept for the pick while the predicted start moves by
        less than a microsecond (one pair of Ruckig calls a pick in steady running).
        """
        stage, speed = self._stage, self._speed
        if not speed >= self._min_speed:
            return None
        if stage == _WAIT:
            if self._pick < 0 or self._override is not None:
                return None
            pick, angles, rest, t_r0 = self._pick, self._angles, self._rest, self._rise_due
        elif stage == _RETURN and self._next_profile is None:
            pick = self._pick + 1
            angles = _pick_angles(self._profile, pick)
            t_r0 = self._returned_t + (angles[0] - self._returned_angle) / speed
            rest = self._ret.end  # type: ignore[union-attr]
        else:
            return None
        if not t_r0 < until:
            return None
        key = (pick, speed, rest, self._profile, self._beater)
        cached = self._preview
        if cached is not None:
            (old, due), segments = cached
            # (tuple equality tests each item for identity first: the profile and beater
            # in force are the same objects)
            if abs(due - t_r0) < 1e-6 and old == key:
                return segments
        a_r0, a_r1, a_ret = angles
        beat, back = self._targets()
        approach = self._profile.approach_time
        try:
            rise = self._planner.plan(rest, beat, t_r0, (a_r1 - a_r0) / speed, approach)
            ret = self._planner.plan(beat, back, rise.t1, (a_ret - a_r1) / speed, head=approach)
            segments: tuple[Segment, Segment] | None = (rise, ret)
        except InfeasibleProfile:
            segments = None
        self._preview = ((key, t_r0), segments)
        return segments

    def _join(self, shaft_speed: float) -> tuple[float, float, float]:
        """Return the speed, the first join offset [s] and the step [s] of a re-plan."""
        speed = max(shaft_speed, self._profile.min_shaft_speed)
        pick = TWO_PI / speed
        offset = self._profile.rejoin_fraction * pick
        hint_speed, hint = self._join_hint
        if hint > offset and abs(hint_speed - speed) <= 1e-3 * speed:
            offset = hint  # the earliest join found last time at this speed
        return speed, offset, _REJOIN_STEP * pick

    def _ret_end(self) -> RefPoint | None:
        return None if self._ret is None else self._ret.end

    def _replan_from(self, t0: float, start: RefPoint, join: float, step: float) -> bool:
        """Plan the tracked reference from ``start`` at ``t0`` onto the nominal (install it).

        :meth:`_plan_from`'s segment becomes the override; returns whether it is late (or
        none could be planned, the tracked reference then kept).
        """
        segment, late = self._plan_from(t0, start, join, step)
        if segment is not None:
            self._override = segment
            self.version += 1
        return late

    def _plan_from(self, t0: float, start: RefPoint, join: float, step: float
                   ) -> tuple[Segment | None, bool]:
        """Plan a reference from ``start`` at ``t0`` onto the nominal; change nothing.

        Tries to meet the nominal's own state at ``join``, then ``step`` later each time (at
        most :data:`_REJOIN_TRIES` times) while that point lies before the end of the return
        window; a candidate counts only when it is behind the fell on its way back and the
        segment meets it in time. Otherwise the target is rest at the end of the return.
        Returns the segment (None: none could be planned) and whether it is late.
        """
        ret = self._ret
        if ret is None or self._stage == _WAIT:
            rest = RefPoint(self._profile.back_position, 0.0, 0.0)
            try:
                return self._planner.plan(start, rest, t0, None), False
            except InfeasibleProfile:
                return None, True
        t_end = ret.t1
        candidate = max(join, ret.t0)
        previous = None  # the last candidate that failed
        for _ in range(_REJOIN_TRIES):
            if candidate >= t_end:
                break
            segment = self._try_join(t0, start, candidate)
            if segment is not None:
                if previous is not None:
                    # Refine between the failed and the met candidate (bisection).
                    low, high = previous, candidate
                    for _ in range(_REJOIN_REFINE):
                        mid = 0.5 * (low + high)
                        better = self._try_join(t0, start, mid)
                        if better is None:
                            low = mid
                        else:
                            high, segment = mid, better
                return segment, False
            previous = candidate
            candidate += step
        try:
            segment = self._planner.plan(start, ret.end, t0, t_end - t0)
        except InfeasibleProfile:
            return None, True
        return segment, segment.t1 > max(t_end, t0) + _TIME_EPS

    def _try_join(self, t0: float, start: RefPoint, join: float) -> Segment | None:
        """Return a segment meeting the nominal at ``join``, or None if it cannot on time."""
        target = self.nominal(join)
        if not (target.position < self._beater.fell_position - 1e-3 and target.velocity <= 0.0):
            return None  # not yet behind the fell on the way back
        try:
            segment = self._planner.plan(start, target, t0, join - t0)
        except InfeasibleProfile:
            return None
        return segment if segment.t1 <= join + _TIME_EPS else None

    def stop(self, t0: float, position: float, velocity: float, acceleration: float) -> float:
        """Plan a jerk-limited stop from ``(position, velocity, acceleration)`` at ``t0``.

        The reference comes to rest at ``back_position`` as fast as the limits allow and
        stays there; :attr:`stopped` turns True at the end. Returns the stop's duration [s].
        """
        rest = RefPoint(self._profile.back_position, 0.0, 0.0)
        start = RefPoint(position, velocity, acceleration)
        try:
            segment = self._planner.plan(start, rest, t0, None)
        except InfeasibleProfile:
            segment = None
        self._stage = _STOP
        self._rise = self._ret = None
        self.version += 1
        if segment is None:
            self._rest = rest
            self._override = None
            self.version += 1
            return 0.0
        self._rest = rest
        self._override = segment
        self.version += 1
        return segment.duration


def max_shaft_speed(profile: ProfileParams, beater: BeaterParams, high: float = 400.0,
                    tolerance: float = 1e-3) -> float:
    """Return the highest shaft speed [rad/s] at which the profile is feasible (bisection).

    ``high`` bounds the search (400 rad/s is 3820 ppm); returns 0 when the profile is
    infeasible already at 1 rad/s (e.g. the back position is not behind the fell).
    """
    def feasible(speed: float) -> bool:
        try:
            nominal_drrd(profile, beater, speed)
        except InfeasibleProfile:
            return False
        return True

    low = 1.0
    if not feasible(low):
        return 0.0
    if feasible(high):
        return high
    while high - low > tolerance * low:
        mid = 0.5 * (low + high)
        if feasible(mid):
            low = mid
        else:
            high = mid
    return low
