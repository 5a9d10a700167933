"""``BeatupController``: the beat-up control core the controller node (and the offline loop) calls.

It ties together the phase-locked DRRD reference (:mod:`beatup_control.profile`), the feedback
design (:mod:`beatup_control.design`) and the runtime law (:mod:`beatup_control.law`). It is
pure Python: no ROS import, no clock; every time is the stamp passed in.

API
---
``BeatupController(beater, profile, feedback, shaft_speed=None)``
    Designs the feedback from ``beater`` (J, c, K, torque limit; the sim's own parameters);
    raises :class:`~beatup_control.design.DesignRefused` when the margins are too small and,
    when ``shaft_speed`` [rad/s] is given, :class:`~beatup_control.profile.InfeasibleProfile`
    when the DRRD cannot be met at that loom speed (configure time).
``start()``
    Arm: from the next :meth:`update` the reference holds the beater where it is and the DRRD
    begins with the next pick whose rise has not yet begun (synchronised to the shaft). A
    beater found moving (faster than 0.01 rad/s, as after :meth:`restart`) is brought to rest
    at ``back_position`` by a jerk-limited segment first.
``stop()``
    From the next :meth:`update`, a jerk-limited Ruckig stop to rest at ``back_position``, then
    zero torque (:attr:`stopped`).
``update(stamp, theta, omega, shaft_angle, shaft_speed, effort=nan) -> Command``
    Once per state message (state k, stamp in seconds); returns the command answering it, to
    be applied over the period starting at state k+1 (docs/CONTRACT.md). ``effort``: the
    torque the loom reports it applied over the period that ended at state k, for the
    estimator and the learning (NaN: not reported).
``update_values(stamp, theta, omega, shaft_angle, shaft_speed, effort=nan) -> tuple``
    The same as plain values (torque, reference, nominal, flags, demand), without building
    the ``Command``: what the offline loop calls.
``skip(periods)``
    States that never arrived (lost messages): the estimate is carried over the gap with the
    command the drive held through it, so the next update compares the measurement with a
    prediction of its own instant.
``restart()``
    Forget the time line (a loom restarted, a clock jump): estimate, integral, pending
    impacts and schedule; a controller that was running starts again as after
    :meth:`start`, synchronised to the next pick of the new time line (returns True); one
    that was idle, stopping or stopped stays idle at zero torque (returns False).
``on_impact(record)``
    An impact record (``beatup_sim.model.ImpactRecord`` or anything with ``time`` in the
    stamps' time base): the first update whose stamp is at or after ``record.time`` restarts
    the estimate from its measured state and re-plans from it. The state carrying the
    post-impact velocity may be seen *before* the record (the two arrive in the same period,
    in either order): an update whose measured velocity falls ``impact_detection`` below the
    model's prediction near the fell does the same at once, and a record arriving afterwards
    for that impact is not re-planned twice. Both orders give the same commands.
``redesign(feedback) -> DesignReport``
    New weights/thresholds/mode/observer: raises ``DesignRefused`` and keeps the old design,
    or swaps the new gains in bumplessly at the next update.
``set_profile(profile, shaft_speed)``
    Raises ``InfeasibleProfile`` (the old profile stays) or uses the new profile from the next
    pick's rise.
``set_beater(beater, shaft_speed=None) -> DesignReport``
    A new fell position (the only live beater parameter): re-design and re-check.
``check(shaft_speed) -> NominalDrrd``
    Feasibility of the profile in force at a loom speed (raises ``InfeasibleProfile``).
``nominal(stamp)``
    The nominal DRRD at any instant of the current schedule (no re-plan).
``forecast(periods) -> tuple``
    After an update: the commands it predicts for the next ``periods`` states (the
    feedforward of the schedule in force and the feedback on the estimate propagated
    without measurement), which the drive applies in turn when the next commands are late
    or lost (docs/CONTRACT.md); :meth:`skip` then coasts the estimate with them. Once an
    impact has been seen, an impact ahead is foreseen (the velocity jump of the last one) and
    the entries after it come from a preview of the re-plan there.
``report``, ``counters``, ``beater``, ``profile``, ``feedback``, ``state``
    The design report; counts of impacts, re-plans, detections, re-locks, late segments and
    saturated periods; the parameters in force; ``idle | running | stopping | stopped``.

Timing of one update
--------------------
With the one-period delay, the command computed now is applied over ``[t + T, t + 2T]``.
The feedback compares the estimate with the tracked reference at ``t``; the feedforward is
``J θ''ref + c θ'ref + K θref`` *averaged over the period it is held*:
``J Δθ'ref / T + c Δθref / T + K mean(θref)`` between ``t + T`` and ``t + 2T`` (Simpson for
the mean), so that the held torque gives the reference's velocity change over the period
exactly, even when the jerk of the Ruckig segment switches inside the period (evaluating
``J θ''ref`` at the mid-period instant leaves ~0.1 rad/s at the fell at 300 ppm).

After an impact the re-plan starts at ``t + T`` from the state the model predicts there under
the torque already on its way, so no period of the new reference is lost; for the update that
re-plans, the error is zero by construction (the reference starts at the estimate) and the
delay state is rebased. Re-locks of a window to the shaft phase start at ``t + T`` too.

Hot path: plain floats and NamedTuples, no numpy.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
import enum
import math
from typing import NamedTuple, Protocol

from beatup_common.schema import ParameterError
from beatup_control.design import Design, DesignReport, design
from beatup_control.law import NIS_LIMIT, ControlLaw, held_feedforward
from beatup_control.learning import ModelLearner
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.profile import (
    RISE_LEAD,
    STAGES,
    DrrdGenerator,
    NominalDrrd,
    RefPoint,
    Segment,
    nominal_drrd,
)
from beatup_sim.model import TWO_PI, BeaterParams, transition

__all__ = ['BeatupController', 'Command', 'ReferencePoint', 'Flags', 'ImpactLike']


class Flags(enum.IntFlag):
    """Bits of :attr:`Command.flags` (a plain int in the hot path; decode with ``Flags(x)``)."""

    RUNNING = 1
    """The DRRD is being generated (started, not stopping)."""
    REPLANNED = 2
    """The reference was re-planned from the measured state this period (impact or stop)."""
    LATE = 4
    """A segment planned this period could not meet its window."""
    SATURATED = 8
    """The command was clipped to the torque limit."""
    INTEGRAL_CLAMPED = 16
    """The anti-windup stopped the integral this period."""
    IMPACT = 32
    """An impact was taken into account this period."""
    IMPACT_DETECTED = 64
    """... inferred from the velocity jump in the state, before its record."""
    STOPPING = 128
    """A jerk-limited stop is in progress."""
    STOPPED = 256
    """Stopped: zero torque."""
    REDESIGNED = 512
    """A new feedback design took effect this period."""
    IDLE = 1024
    """Not started: zero torque."""


_RUNNING, _REPLANNED, _LATE, _SATURATED, _CLAMPED, _IMPACT, _DETECTED = (1, 2, 4, 8, 16, 32,
                                                                        64)
_STOPPING, _STOPPED, _REDESIGNED, _IDLE = 128, 256, 512, 1024
_STATE_FLAGS = {'idle': _IDLE, 'running': _RUNNING, 'stopping': _STOPPING,
                'stopped': _STOPPED}
_tuple_new = tuple.__new__
#: Generator stages in which an impact is taken (and foreseen by the forecast).
_IMPACT_STAGES = (STAGES.index('rise'), STAGES.index('return'))
#: Forecasts up to this many entries never reach a rise that is not planned yet (a rise
#: is planned RISE_LEAD periods before it starts, entry i is held over period k + 2 + i).
_PLANNED_AHEAD = RISE_LEAD - 2
#: Commands kept for the torques the drive holds while a late one is on its way (forecast).
_SENT_KEPT = 128
#: Above this |θ'| [rad/s] a start finds the beater moving and brings it to rest first.
_MOVING = 1e-2


class ReferencePoint(NamedTuple):
    """A reference point at a state's stamp, with the feedforward torque."""

    position: float
    """[rad]"""
    velocity: float
    """[rad/s]"""
    acceleration: float
    """[rad/s²]"""
    feedforward: float
    """[N·m]: for the tracked reference, the torque fed forward in this command (averaged over
    the period it is held, see the module docstring); for the nominal,
    ``J θ'' + c θ' + K θ`` of the nominal at the stamp."""


class Command(NamedTuple):
    """The answer to one state message."""

    torque: float
    """Command [N·m], within ±torque_limit, to apply over the period starting at the next
    state."""
    reference: ReferencePoint
    """The reference the feedback tracks (after re-plans), at the state's stamp."""
    nominal: ReferencePoint
    """The nominal DRRD (no re-plan) at the state's stamp."""
    flags: int
    """OR of :class:`Flags` bits."""


class ImpactLike(Protocol):
    """What :meth:`BeatupController.on_impact` needs from an impact record: its time [s]."""

    time: float


def _previewing(tracked: Callable[[float], RefPoint], rise: Segment, ret: Segment
                ) -> Callable[[float], RefPoint]:
    """Return ``tracked`` with a previewed rise and return from the rise's start on."""
    t_rise, t_ret, at_rise, at_ret = rise.t0, rise.t1, rise.at, ret.at

    def at(t: float) -> RefPoint:
        if t < t_rise:
            return tracked(t)
        return at_rise(t) if t < t_ret else at_ret(t)

    return at


class BeatupController:
    """The beat-up controller: DRRD reference, re-plans, feedback; see the module docstring.

    Parameters
    ----------
    beater : BeaterParams
        J, c, K, the fell position and the torque limit (the simulation's own parameters).
    profile : ProfileParams
        The DRRD and its limits.
    feedback : FeedbackParams
        Mode, rate, weights, observer, anti-windup, margin thresholds.
    shaft_speed : float, optional
        Loom speed [rad/s] to check the profile's feasibility at now.

    """

    def __init__(self, beater: BeaterParams, profile: ProfileParams, feedback: FeedbackParams,
                 shaft_speed: float | None = None, learning: LearningParams | None = None
                 ) -> None:
        self._beater = beater
        self._learning = learning if learning is not None else LearningParams()
        self._take_feedback(feedback)
        self._design: Design = design(beater, feedback)
        if shaft_speed is not None:
            nominal_drrd(profile, beater, shaft_speed)
        self._profile = profile
        self._period = feedback.period
        T = self._period
        # (stamp + 1.5 T, stamp + 2 T and the cache's tolerance, the products formed once)
        self._T15, self._T2, self._tol = 1.5 * T, 2.0 * T, 1e-6 * T
        self._generator = DrrdGenerator(profile, beater, self._period)
        self._law = ControlLaw(self._design, beater.torque_limit, feedback.integral_limit,
                               'off')
        self._set_model(beater)
        self._learner: ModelLearner | None = None
        self._new_learner()
        self._state = 'idle'
        self._start_requested = False
        self._stop_requested = False
        self._impacts: list[ImpactLike] = []
        self._last_replan = -math.inf
        self._jump: float | None = None  # velocity jump at the last impact (forecast)
        self._coasted = False  # states bridged (skip) since the last update
        self._redesigned = False
        self._stamp = math.nan  # stamp of the last update [s]
        self._forecast: tuple[float, ...] = ()  # the last forecast (what the drive goes on with)
        self._torque = 0.0  # the last update's command
        # The commands sent with their forecasts, newest last: (stamp, the stamp of the
        # first period the drive takes it for, (torque, *entries)), for the torques the drive
        # holds while a late command is on its way (forecast).
        self._sent: deque[tuple[float, float, tuple[float, ...]]] = deque(maxlen=_SENT_KEPT)
        # The last forecast's references and feedforwards, before any impact foreseen:
        # (key, stamp, refs, ffs, r1, r2), reused shifted by the periods the stamp moved on.
        self._fc_base: tuple | None = None
        self._cache: tuple[int, float, RefPoint, float, RefPoint] = (
            -1, math.nan, RefPoint(0.0, 0.0, 0.0), math.nan, RefPoint(0.0, 0.0, 0.0))
        self.counters = {'impacts': 0, 'replans': 0, 'detected': 0, 'duplicates': 0,
                         'late': 0, 'saturated': 0, 'updates': 0, 'skipped': 0,
                         'restarts': 0, 'learned': 0}
        """Counts since construction: impact records, re-plans after impacts, impacts
        inferred from the state, records already handled by detection, late segments,
        saturated commands, updates, periods skipped (lost states), restarts, picks whose
        learned model was taken up."""

    def _set_model(self, beater: BeaterParams) -> None:
        self._J = beater.inertia
        self._c = beater.damping
        self._K = beater.shaft_stiffness
        self._fell = beater.fell_position

    def _new_learner(self) -> None:
        """Learning on: a learner starting from the given model; off: none, given model."""
        b = self._beater
        self._J, self._c, self._K = b.inertia, b.damping, b.shaft_stiffness
        self._law.set_model(None)
        self._learner = (ModelLearner(b.inertia, b.damping, b.shaft_stiffness, self._period,
                                      self._learning) if self._learning.learning else None)
        self._fell_guard = self._fell - self._learning.learning_fell_margin
        self._law.assume_process_noise(None)

    @property
    def process_noise(self) -> float:
        """The unmodelled torque the Kalman filter assumes now [N·m] (estimated or given)."""
        return self._law.process_noise

    def _use_estimate(self) -> None:
        """Feedforward, observer and predictions from the learned (J, c, K) from now on."""
        assert self._learner is not None
        J, c, K = self._learner.estimate
        self._J, self._c, self._K = J, c, K
        self._law.set_model(tuple(transition(J, c, K, self._period)))  # type: ignore[arg-type]
        self.counters['learned'] += 1

    @property
    def learning(self) -> LearningParams:
        """Learning parameters in force."""
        return self._learning

    @property
    def learner(self) -> ModelLearner | None:
        """The model learner (None with learning off)."""
        return self._learner

    @property
    def model(self) -> tuple[float, float, float]:
        """(J, c, K) the feedforward and the observer use now (learned or given)."""
        return self._J, self._c, self._K

    def set_learning(self, learning: LearningParams) -> None:
        """Take new learning parameters.

        Switching learning on or off starts from the given model (bumpless: the gains stay,
        only the model the feedforward and the observer use moves).
        """
        switched = learning.learning != self._learning.learning
        self._learning = learning
        if switched:
            self._new_learner()
        else:
            self._fell_guard = self._fell - learning.learning_fell_margin
            if self._learner is not None:
                self._learner.params = learning

    # -- parameters -------------------------------------------------------------------

    @property
    def beater(self) -> BeaterParams:
        """Beater parameters in force."""
        return self._beater

    @property
    def profile(self) -> ProfileParams:
        """Profile parameters accepted last (in force from the next pick)."""
        return self._profile

    @property
    def feedback(self) -> FeedbackParams:
        """Feedback parameters in force."""
        return self._feedback

    @property
    def report(self) -> DesignReport:
        """Report of the feedback design in force."""
        return self._design.report

    @property
    def design(self) -> Design:
        """The feedback design in force."""
        return self._design

    @property
    def demand(self) -> float:
        """The last command before saturation [N·m] (what the law asked of the drive)."""
        return self._law.demand

    @property
    def generator(self) -> DrrdGenerator:
        """The DRRD generator (stage, pick, counters)."""
        return self._generator

    @property
    def state(self) -> str:
        """``idle`` (not started), ``running``, ``stopping`` or ``stopped``."""
        return self._state

    @property
    def stopped(self) -> bool:
        """True once a stop has brought the reference to rest; the torque is then zero."""
        return self._state == 'stopped'

    def check(self, shaft_speed: float) -> NominalDrrd:
        """Check the profile in force at ``shaft_speed`` [rad/s]; raise InfeasibleProfile."""
        return nominal_drrd(self._profile, self._beater, shaft_speed)

    def redesign(self, feedback: FeedbackParams, designed: Design | None = None
                 ) -> DesignReport:
        """Design for ``feedback``; raise DesignRefused (keeping the old) or swap bumplessly.

        ``designed``: the result of ``design(beater, feedback)`` already computed (the node
        designs once, when it validates the parameter change).
        """
        if feedback.control_rate != self._feedback.control_rate:
            raise ParameterError('control_rate', 'read-only while the controller exists')
        new = designed if designed is not None else design(self._beater, feedback)
        self._install(new, feedback)
        return new.report

    def _take_feedback(self, feedback: FeedbackParams) -> None:
        self._feedback = feedback
        # Read every update: the sensor's half count, the mode's test and the impact
        # detection's threshold.
        self._angle_offset = feedback.position_offset
        self._closed_loop = feedback.mode == 'closed_loop'
        self._detect = -feedback.impact_detection

    def _install(self, new: Design, feedback: FeedbackParams) -> None:
        self._design = new
        self._take_feedback(feedback)
        self._law.swap(new)
        self._law.integral_limit = feedback.integral_limit
        if not feedback.process_noise_estimate:
            self._law.assume_process_noise(None)
        if self._state == 'running':
            self._law.mode = feedback.mode
        self._redesigned = True

    def set_profile(self, profile: ProfileParams, shaft_speed: float | None) -> None:
        """Accept ``profile`` if feasible at ``shaft_speed`` [rad/s] (else InfeasibleProfile).

        ``shaft_speed`` None: the caller has checked it (the node validates a change off the
        control path and installs it at a period boundary without the check's Ruckig plans).
        """
        if shaft_speed is not None:
            nominal_drrd(profile, self._beater, shaft_speed)
        self._profile = profile
        self._generator.set_profile(profile)

    def set_beater(self, beater: BeaterParams, shaft_speed: float | None = None,
                   designed: Design | None = None) -> DesignReport:
        """Accept new beater parameters (fell position): re-design and re-check the profile.

        ``designed``: ``design(beater, feedback in force)`` already computed, if any.
        """
        if shaft_speed is not None:
            nominal_drrd(self._profile, beater, shaft_speed)
        new = designed if designed is not None else design(beater, self._feedback)
        self._beater = beater
        self._set_model(beater)
        self._jump = None  # a new fell: no impact seen there yet
        self._generator.set_beater(beater)
        self._install(new, self._feedback)
        self._new_learner()
        return new.report

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        """Start at the next update, synchronised to the next pick (see the module docstring).

        While running it only cancels a stop not yet taken up; from ``stopping`` or
        ``stopped`` it starts again.
        """
        if self._state == 'running':
            self._stop_requested = False
            return
        self._start_requested = True

    def stop(self) -> None:
        """Stop at the next update: jerk-limited to rest at ``back_position``, then zero.

        A start not yet taken up is cancelled; does nothing when not running.
        """
        self._start_requested = False
        if self._state == 'running':
            self._stop_requested = True

    def skip(self, periods: int) -> None:
        """Account for ``periods`` >= 1 control periods whose states never arrived."""
        if periods > 0:
            self._law.coast(periods, self._forecast)
            self._coasted = True
            self.counters['skipped'] += periods
            if self._learner is not None:
                self._learner.lost()

    def restart(self) -> bool:
        """Forget the time line; restart at the next update if running (module docstring).

        Returns whether the DRRD starts again with the next pick: True when the controller
        was running (and no stop was asked) or a start was pending; False when it was idle,
        stopping or stopped, which it then stays (idle, zero torque) until :meth:`start`.
        """
        running = ((self._state == 'running' and not self._stop_requested)
                   or self._start_requested)
        law = ControlLaw(self._design, self._beater.torque_limit,
                         self._feedback.integral_limit, 'off')
        self._law = law
        self._new_learner()
        self._generator = DrrdGenerator(self._profile, self._beater, self._period)
        self._fc_base = None
        self._sent.clear()
        self._impacts.clear()
        self._last_replan = -math.inf
        self._cache = (-1, math.nan, RefPoint(0.0, 0.0, 0.0), math.nan,
                       RefPoint(0.0, 0.0, 0.0))
        self._state = 'idle'
        self._stop_requested = False
        self._start_requested = running
        self.counters['restarts'] += 1
        return running

    def on_impact(self, record: ImpactLike) -> None:
        """Take an impact record into account at the next update (see the module docstring)."""
        self.counters['impacts'] += 1
        if 0.0 <= self._last_replan - record.time <= self._period * (1.0 + 1e-9):
            self.counters['duplicates'] += 1  # already re-planned from the state
            return
        self._impacts.append(record)

    def nominal(self, stamp: float) -> RefPoint:
        """Return the nominal DRRD reference at ``stamp`` [s] (no re-plan after impacts)."""
        return self._generator.nominal(stamp)

    # -- the hot path -----------------------------------------------------------------

    def update(self, stamp: float, theta: float, omega: float, shaft_angle: float,
               shaft_speed: float, effort: float = math.nan) -> Command:
        """Return the command answering the state at ``stamp`` [s].

        Parameters
        ----------
        stamp : float
            Time of the state [s] (sim time in lockstep).
        theta, omega : float
            Measured beater angle [rad] and velocity [rad/s]; the angle as the sensor
            reports it (its last count passed): half a count,
            :attr:`FeedbackParams.position_offset`, is added here.
        shaft_angle, shaft_speed : float
            Unwrapped main-shaft angle [rad] and speed [rad/s].
        effort : float
            The torque the loom reports it applied over the period that ended at this state
            [N·m] (``effort`` of the beater joint); NaN when it reports none. A period whose
            torque was not the command sent for it (a forecast entry, an older command held,
            the brake) is left out of the regression (:mod:`beatup_control.learning`), and
            the estimator's prediction takes the torque applied
            (:meth:`ControlLaw.take_applied`).

        """
        torque, rp, rv, ra, ff, np_, nv, na, flags, _ = self.update_values(
            stamp, theta, omega, shaft_angle, shaft_speed, effort)
        # tuple.__new__: the NamedTuples without their Python-level __new__ (same objects).
        return _tuple_new(Command, (
            torque, _tuple_new(ReferencePoint, (rp, rv, ra, ff)),
            _tuple_new(ReferencePoint, (np_, nv, na,
                                        self._J * na + self._c * nv + self._K * np_)), flags))

    def update_values(self, stamp: float, theta: float, omega: float, shaft_angle: float,
                      shaft_speed: float, effort: float = math.nan
                      ) -> tuple[float, float, float, float, float, float, float, float, int,
                                 float]:
        """:meth:`update` as plain values, without building the :class:`Command`.

        Returns ``(torque, reference position, velocity, acceleration, feedforward, nominal
        position, velocity, acceleration, flags, demand)``: the fields of the command (the
        nominal's feedforward left out) and :attr:`demand`; the same numbers as
        :meth:`update`, which is this and the command built from it (the offline loop
        calls this one).
        """
        law = self._law
        gen = self._generator
        T = self._period
        counters = self.counters
        counters['updates'] += 1
        theta += self._angle_offset  # the middle of the count (FeedbackParams.position_offset)
        self._stamp = stamp
        self._forecast = ()
        learner = self._learner
        if learner is not None:
            pick = shaft_angle // TWO_PI  # (a whole float: compared with the int as is)
            # ModelLearner.pick, its common case inlined: the same pick, the speed steady.
            if pick != learner._pick:
                if learner.pick(int(pick), shaft_speed, self._state == 'running'):
                    self._use_estimate()
            elif not learner._frozen and (self._state != 'running' or (
                    shaft_speed != learner._speed0  # (steady: the common case, no abs)
                    and abs(shaft_speed - learner._speed0) > learner._speed_band)):
                learner._frozen = True
        if effort == effort:  # reported (not NaN): the prior under the torque really applied
            law.take_applied(effort)
        if law._started and law._pending is None and not law._half and not law._tv:
            # ControlLaw.observe, inlined (no swap pending, no quantised angle).
            pt, pw = law.prior_theta, law.prior_omega
            rt, rw = theta - pt, omega - pw
            law.innovation = rw
            th = law.theta_hat = pt + law._m11 * rt + law._m12 * rw
            om = law.omega_hat = pw + law._m21 * rt + law._m22 * rw
        else:
            th, om = law.observe(theta, omega)
        # Impact records due at this state (taken in every state and mode: none piles up).
        impacts = self._impacts
        recorded = False
        if impacts:
            recorded = impacts[0].time <= stamp + 1e-12
            while impacts and impacts[0].time <= stamp + 1e-12:
                impacts.pop(0)
        flags = 0
        if self._redesigned:
            flags |= _REDESIGNED
            self._redesigned = False
        if self._start_requested:
            self._start_requested = False
            self._state = 'running'
            if abs(om) > _MOVING:
                gen.start(th, om, stamp)  # moving (a restart): jerk-limited to rest first
            else:
                gen.start(th)
            law.mode = self._feedback.mode
        replanned = False
        state = self._state
        if state == 'running':
            late = gen.advance(stamp, shaft_angle, shaft_speed)
            if self._stop_requested:
                self._stop_requested = False
                self._begin_stop(stamp, law)
                replanned = True
                flags |= _REPLANNED
            elif self._closed_loop and (recorded or law.innovation < self._detect):
                # (the test _take_impact starts with, done here: most periods have no impact)
                impact = self._take_impact(recorded, stamp, th, om, theta, omega)
                if impact:
                    flags |= impact
                    late = self._replan(stamp, shaft_speed) or late
                    replanned = True
                    flags |= _REPLANNED
            if late:
                flags |= _LATE
                counters['late'] += 1
        elif state == 'stopping':
            gen.advance(stamp, shaft_angle, shaft_speed)
            if gen.stopped:
                self._state = 'stopped'
                law.mode = 'off'
        state = self._state
        flags |= _STATE_FLAGS[state]
        self._coasted = False
        # References: the tracked one at the stamp (feedback) and over [t + T, t + 2T], the
        # period the command is held over (feedforward, averaged over that period).
        if state == 'idle' or state == 'stopped':
            rp, rv, ra = th, om, 0.0
            np_, nv, na = rp, rv, ra
            ff = 0.0
        else:
            # The last update evaluated t + T and t + 2T of its own stamp: reuse them when the
            # schedule has not changed since and the stamps are one period apart.
            version = gen.version
            t1, t2 = stamp + T, stamp + self._T2
            c_version, c_t1, c_r1, c_t2, c_r2 = self._cache
            tol = self._tol
            same = c_version == version
            r1 = c_r2 if same and abs(c_t2 - t1) < tol else gen.tracked(t1)
            tm = stamp + self._T15
            # tracked(tm) and tracked(t2) by one dispatch: the segment (or the point) that
            # answers for both.
            src = gen.tracked_source(tm, t2)
            if src is None:
                pm = gen.tracked(tm)[0]
                r2 = gen.tracked(t2)
            elif isinstance(src, Segment):
                pm, r2 = src.at_two(tm, t2)
            else:
                pm = src[0]
                r2 = src
            self._cache = (version, t1, r1, t2, r2)
            p1, p2 = r1[0], r2[0]
            # held_feedforward(J, c, K, T, p1, v1, pm, p2, v2), inlined: the same operations.
            ff = (self._J * (r2[1] - r1[1]) / T + self._c * (p2 - p1) / T
                  + self._K * (p1 + 4.0 * pm + p2) / 6.0)
            if replanned:
                rp, rv = th, om = law.theta_hat, law.omega_hat
                ra = (law.applied - self._c * om - self._K * th) / self._J
                np_, nv, na = gen.nominal(stamp)
            else:
                rp, rv, ra = ref = (c_r1 if same and abs(c_t1 - stamp) < tol
                                    else gen.tracked(stamp))
                np_, nv, na = ref if gen._override is None else gen.nominal(stamp)
        if learner is not None:
            # The period that ended at this state was free motion: running, no impact taken,
            # away from the fell. law.applied is the torque held over the next period.
            if state == 'running' and not flags & _IMPACT and theta < self._fell_guard:
                if effort != effort:  # ModelLearner.sample's common case, inlined: no effort
                    learner._window.fromlist([theta, omega, law.applied, effort])
                else:
                    learner.sample(theta, omega, law.applied, True, effort)
            elif learner._window:  # (an empty window stays empty)
                learner.sample(theta, omega, law.applied, False, effort)
        if law._tv and learner is not None and self._feedback.process_noise_estimate:
            # The unmodelled torque over the period to the next state: what the learned
            # model's uncertainty leaves of the reference's motion, over the floor.
            # The innovations far above their predicted variance say the model is wrong now
            # (the loom changed): process_noise until they are not.
            fb = self._feedback
            q2 = learner.torque_variance(ra, rv, rp) + fb.process_noise_min**2
            high = fb.process_noise**2
            if law.nis > NIS_LIMIT:
                law.alarms += 1
                q2 = high
            law.assume_process_noise(q2 if q2 < high else high)
        torque = law.command(rp, rv, ff)
        if law.saturated:
            flags |= _SATURATED
            counters['saturated'] += 1
        if law.clamped:
            flags |= _CLAMPED
        self._torque = torque
        return torque, rp, rv, ra, ff, np_, nv, na, flags, law.demand

    def _held(self, late: int) -> tuple[float, ...]:
        """Return the torques the drive applies over the ``late`` periods after this command's.

        The command answering the state at the last update reaches the drive ``late``
        periods late; meanwhile the drive takes, each period, the newest of the earlier
        commands that has reached it (each as late as it was when sent) and applies its
        entry for the period, its last past them. Empty when no earlier command is known
        (none sent since the last restart).
        """
        sent = self._sent
        if not sent:
            return ()
        T = self._period
        stamp = self._stamp
        out = []
        for j in range(late):
            period = stamp + (j + 1.5) * T  # (half a period: the stamps' rounding)
            for s, due, e in reversed(sent):
                if due < period:
                    i = round((stamp - s) / T) + j
                    out.append(e[i] if i < len(e) else e[-1])
                    break
            else:
                return ()
        return tuple(out)

    def forecast(self, periods: int, impacts: bool = True, late: int = 0
                 ) -> tuple[float, ...]:
        """Return the commands predicted for the ``periods`` states after the last update.

        Entry ``i`` (from 0) is the command for state ``k + 1 + i`` (applied over the period
        from state ``k + 2 + i``), what :meth:`update` would return there if the beater moved
        as the model predicts under the commands in turn and the schedule in force went on.
        Only kept for :meth:`skip`: states that never arrive are bridged with these torques,
        which the drive applied meanwhile.

        **Through the impact**: once an impact has been seen, a predicted angle that reaches
        the fell is taken for an impact, and the entries from the first state after it are
        what :meth:`update` would do there: the estimate restarted at the predicted
        post-impact state and the reference re-planned from it
        (:meth:`DrrdGenerator.preview_replan`, the same Ruckig search as :meth:`update`'s
        re-plan; nothing is installed). The post-impact state is not the plant's law: the
        velocity jumps by what it jumped at the last impact seen, the difference between
        the measured velocity and the model's prediction at its first state after it
        (:attr:`impact_jump`; kept over :meth:`restart`, the loom being the same, forgotten
        by :meth:`set_beater`). Before any impact has been seen (and with ``impacts`` False,
        and in ``feedforward_only``, which re-plans nothing) no impact is foreseen. Re-locks
        to the shaft, stops, re-designs and the model learned at the next pick are not
        foreseen. Cost: one more comparison an entry, and when the horizon holds an impact
        one re-plan preview (one Ruckig call in steady running, from the join hint).

        **A late command** (``late`` > 0: the command of the last update reaches the drive
        ``late`` periods after the period it was for, which the drive then starts from its
        entry ``late``): the periods before it are driven by the earlier commands already
        sent (:meth:`_held`), so the entries for them are those torques, the prediction is
        propagated under them, and the law's commands begin where this one can take effect.
        A controller that answers every state some periods late so keeps its feedback on the
        state the beater will be in when it acts, not on one the drive has left behind (a
        loop delayed by 3 periods or more is unstable without; docs/realtime.md).
        """
        if periods <= 0:
            return ()
        state = self._state
        if state == 'idle' or state == 'stopped' or math.isnan(self._stamp):
            self._forecast = (0.0,) * periods
            return self._forecast
        T = self._period
        J, c, K = self._J, self._c, self._K
        gen = self._generator
        tracked = gen.tracked
        stamp = self._stamp
        segments = None
        if periods > _PLANNED_AHEAD:
            # The horizon may reach a rise not planned yet: the one the generator will plan,
            # previewed.
            segments = gen.preview_rise(stamp + (periods + 2) * T)
            if segments is not None:
                tracked = _previewing(tracked, *segments)
        # The references and feedforwards of the entries depend only on the schedule in
        # force (the generator's version, the preview) and the model: those of the last
        # forecast are reused, shifted by the periods the stamp moved on, and only the new
        # entries at the end are evaluated (two reference evaluations each).
        key = (gen, gen.version, segments, T, J, c, K)
        base = self._fc_base
        first = 1
        if base is not None and base[0] == key and len(base[2]) == periods:
            moved = (stamp - base[1]) / T
            shift = round(moved)
            if 0 <= shift < periods and abs(moved - shift) < 1e-6:
                refs, ffs, r1, r2 = base[2][shift:], base[3][shift:], base[4], base[5]
                first = periods - shift + 1
        if first == 1:
            cache = self._cache
            r1, r2 = cache[2], cache[4]  # the reference at t + T and t + 2T of the update
            refs = []
            ffs = []
        for i in range(first, periods + 1):
            # State k + i: reference at its stamp, feedforward over the period it is held.
            ref = r1
            start = r2
            mid = tracked(stamp + (i + 1.5) * T)
            end = tracked(stamp + (i + 2) * T)
            refs.append((ref[0], ref[1]))
            ffs.append(held_feedforward(J, c, K, T, start[0], start[1], mid[0], end[0],
                                        end[1]))
            r1, r2 = start, end
        self._fc_base = (key, stamp, refs, ffs, r1, r2)
        impact = None
        jump = self._jump
        if (impacts and jump is not None and state == 'running' and self._closed_loop
                and gen._stage in _IMPACT_STAGES):
            refs, ffs = list(refs), list(ffs)  # (replan changes them; the base stays)

            def replan(i: int, theta: float, omega: float, torque: float) -> None:
                # The update of state k + 1 + i re-plans from its stamp + T (_replan).
                t0 = stamp + (i + 2) * T
                segment = gen.preview_replan(t0, theta, omega,
                                             (torque - c * omega - K * theta) / J, gen._speed)
                if segment is None:
                    return
                at, t_end, nominal = segment.at, segment.t1, gen.nominal
                r1 = at(t0)
                for j in range(i, periods):
                    t = stamp + (j + 2.5) * T
                    mid = at(t) if t < t_end else nominal(t)
                    t = stamp + (j + 3) * T
                    end = at(t) if t < t_end else nominal(t)
                    ffs[j] = held_feedforward(J, c, K, T, r1[0], r1[1], mid[0], end[0],
                                              end[1])
                    if j + 1 < periods:
                        refs[j + 1] = (r1[0], r1[1])
                    r1 = end

            impact = (self._fell, jump, replan)
        held = self._held(min(late, periods)) if late > 0 else ()
        if held:  # over the period after this command's the drive holds held[0]
            self._law.drive_holds(held[0])
        self._forecast = tuple(self._law.forecast(refs, ffs, impact, held[1:]))
        sent = self._sent
        if not sent or sent[-1][0] != stamp:
            sent.append((stamp, stamp + (1 + late) * T, (self._torque, *self._forecast)))
        return self._forecast

    @property
    def impact_jump(self) -> float | None:
        """The velocity jump the forecast foresees at an impact [rad/s] (None: none seen yet).

        Measured minus predicted velocity at the first state after the last impact taken (the
        prediction being the model's without an impact, moving forward).
        """
        return self._jump

    def _take_impact(self, recorded: bool, stamp: float, th: float, om: float, theta: float,
                     omega: float) -> int:
        """Return the impact flags for this update (0: none) and reset the estimate."""
        if recorded:
            # This state is after the impact: restart the estimate from it (the velocity has
            # jumped; the filter's prediction has not). The same as when the impact is
            # inferred below, so either message order gives the same command.
            self._learn_jump(omega)
            self._law.restart_estimate(theta, omega)
            self._last_replan = stamp
            return _IMPACT
        law = self._law
        if law.innovation < -self._feedback.impact_detection:
            near = self._fell - (abs(om) + abs(law.innovation)) * self._period - 2e-3
            stage = self._generator.stage
            if th > near and stage in ('rise', 'return'):
                self._learn_jump(omega)
                law.restart_estimate(theta, omega)  # the measured post-impact state
                self._last_replan = stamp
                self.counters['detected'] += 1
                return _IMPACT | _DETECTED
        return 0

    def _learn_jump(self, omega: float) -> None:
        """Keep the velocity jump of the impact just taken (the forecast foresees it).

        Not after bridged states (:meth:`skip`): the prior then spans periods no state was
        seen in, and its error would be taken for part of the jump.
        """
        predicted = self._law.prior_omega  # the model's, without the impact
        if predicted > 0.0 and not self._coasted:
            self._jump = omega - predicted

    def _replan(self, stamp: float, shaft_speed: float) -> bool:
        law = self._law
        self.counters['replans'] += 1
        th, om = law.predict()
        acc = (law.applied - self._c * om - self._K * th) / self._J
        late = self._generator.replan(stamp + self._period, th, om, acc, shaft_speed)
        law.rebase()
        return late

    def _begin_stop(self, stamp: float, law: ControlLaw) -> None:
        th, om = law.predict()
        acc = (law.applied - self._c * om - self._K * th) / self._J
        self._generator.stop(stamp + self._period, th, om, acc)
        law.rebase()
        self._state = 'stopping'
