"""Parameters of the beat-up controller: the DRRD profile and the feedback design.

Two frozen, validated dataclasses built with :func:`beatup_common.schema.param`, so the
controller node declares its ROS parameters (unit, range, description, live or read-only)
from them and the table of docs/nodes.md is rendered from them:

- :class:`ProfileParams`: the Dwell-Rise-Return-Dwell reference of each pick, locked to the
  main-shaft phase, and its kinematic limits (the Ruckig limits);
- :class:`FeedbackParams`: the control mode, the control rate, the LQR and Kalman weights,
  the anti-windup limit and the margin thresholds below which a design is refused.

The physical parameters the controller needs (J, c, K, the fell position, the torque limit)
are *not* repeated here: they are read from :class:`beatup_sim.model.BeaterParams`, the same
object the simulation uses, so each parameter lives in one place.

This module imports nothing from ROS.
"""

from __future__ import annotations

import dataclasses
import math

from beatup_common.schema import ParameterError, param, validate

__all__ = ['ProfileParams', 'FeedbackParams', 'LearningParams', 'MODES', 'OBSERVERS',
           'KALMAN_GAINS']

#: Control modes: full control, the open-loop baseline, zero torque.
MODES = ('closed_loop', 'feedforward_only', 'off')
#: State sources for the feedback: the steady-state Kalman filter, or the raw measurement.
OBSERVERS = ('kalman', 'none')
#: The Kalman filter's gain: the steady-state one of the design, or propagated each period.
KALMAN_GAINS = ('steady', 'time_varying')


@dataclasses.dataclass(frozen=True)
class ProfileParams:
    """The DRRD reference of one pick and its kinematic limits.

    A pick is one main-shaft revolution, starting at a whole revolution of the unwrapped
    shaft angle. In phase order it is: a dwell at rest at ``back_position``
    (``dwell_fraction``), the rise to the fell (``rise_fraction``), the return to rest at
    ``back_position`` (``return_fraction``) and a second dwell (the remainder,
    :attr:`dwell_after_fraction`). Window lengths in seconds follow from the shaft speed.
    """

    dwell_fraction: float = param(
        0.15, '', 'Fraction of the pick at rest at back_position before the rise',
        low=0.0, high=0.95, live=True)
    rise_fraction: float = param(
        0.35, '', 'Fraction of the pick for the rise from rest to the fell; the reference '
        'reaches the fell with beat_up_velocity at its end', low=0.01, high=0.95, live=True)
    return_fraction: float = param(
        0.40, '', 'Fraction of the pick for the return from the fell to rest at back_position',
        low=0.01, high=0.95, live=True)
    beat_up_velocity: float = param(
        3.0, 'rad/s', 'Reference velocity at the fell at the end of the rise (Ruckig target '
        'velocity): the speed that packs the weft', low=0.01, high=100.0, live=True)
    approach_time: float = param(
        0.003, 's', 'The reference holds the beat-up velocity this long before and after the '
        'nominal contact (constant-velocity approach), so the impact velocity does not hang '
        'on the exact instant of contact', low=0.0, high=0.1, live=True)
    back_position: float = param(
        0.0, 'rad', 'Rest position of the dwells; must lie behind the fell', low=-1.5,
        high=1.5, live=True)
    max_velocity: float = param(
        25.0, 'rad/s', 'Velocity limit of the reference (Ruckig max_velocity)', low=0.1,
        high=1000.0, live=True)
    max_acceleration: float = param(
        1500.0, 'rad/s^2', 'Acceleration limit of the reference (Ruckig max_acceleration)',
        low=1.0, high=1e6, live=True)
    max_jerk: float = param(
        1e6, 'rad/s^3', 'Jerk limit of the reference (Ruckig max_jerk)', low=10.0, high=1e9,
        live=True)
    rejoin_fraction: float = param(
        0.15, '', 'After an impact the re-planned reference meets the nominal DRRD this '
        'fraction of a pick later at the earliest (later if Ruckig cannot meet it; at the '
        'latest: rest at back_position at the end of the return window)', low=0.01, high=1.0,
        live=True)
    torque_headroom: float = param(
        0.8, '', 'Largest fraction of torque_limit the nominal feedforward may use; the rest '
        'is left to the feedback (a profile needing more is infeasible)', low=0.1, high=1.0,
        live=True)
    relock_tolerance: float = param(
        2e-4, 's', 'The window in progress is re-planned when the shaft phase predicts its '
        'end this much earlier or later than planned (loom speed changes, run-up)',
        low=1e-6, high=0.1, live=True)
    min_shaft_speed: float = param(
        0.5, 'rad/s', 'Below this main-shaft speed the loom counts as stopped: no new rise '
        'starts', low=1e-3, high=100.0, live=True)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    def _check(self) -> None:
        used = self.dwell_fraction + self.rise_fraction + self.return_fraction
        if used > 1.0 + 1e-12:
            raise ParameterError(
                'return_fraction', f'dwell_fraction + rise_fraction + return_fraction = '
                f'{used:.6g} exceeds one pick; allowed sum <= 1')
        if self.beat_up_velocity > self.max_velocity:
            raise ParameterError(
                'beat_up_velocity', f'{self.beat_up_velocity!r} rad/s exceeds max_velocity '
                f'{self.max_velocity!r} rad/s; allowed (0, max_velocity] rad/s')

    @property
    def dwell_after_fraction(self) -> float:
        """Fraction of the pick at rest after the return (the remainder of the pick)."""
        return max(0.0, 1.0 - self.dwell_fraction - self.rise_fraction - self.return_fraction)

    @property
    def rise_start(self) -> float:
        """Shaft phase (fraction of the pick) at which the rise begins."""
        return self.dwell_fraction

    @property
    def rise_end(self) -> float:
        """Shaft phase at which the rise ends: the nominal instant of the beat-up."""
        return self.dwell_fraction + self.rise_fraction

    @property
    def return_end(self) -> float:
        """Shaft phase at which the return ends at rest at ``back_position``."""
        return self.dwell_fraction + self.rise_fraction + self.return_fraction


@dataclasses.dataclass(frozen=True)
class FeedbackParams:
    """Control mode, control rate, LQR and Kalman weights, anti-windup and margin thresholds.

    The LQR weights follow Bryson's rule: a weight is one over the square of the largest
    acceptable value of its variable (``weight_position = 1/(1 mrad)^2 = 1e6``).
    """

    mode: str = param(
        'closed_loop', '', 'closed_loop: feedforward + feedback + re-plan after impacts; '
        'feedforward_only: the open-loop baseline (nominal feedforward torque only); off: '
        'zero torque', choices=MODES, live=True)
    control_rate: float = param(
        1000.0, 'Hz', 'Control rate 1/T: one state in, one command out per period (must '
        'equal the loom state_rate)', low=10.0, high=20000.0)
    weight_position: float = param(
        1e6, '1/rad^2', 'LQR weight on the position error (Bryson: 1/max error^2)',
        low=1e-6, high=1e12, live=True)
    weight_velocity: float = param(
        25.0, '1/(rad/s)^2', 'LQR weight on the velocity error', low=0.0, high=1e10,
        live=True)
    weight_integral: float = param(
        1e8, '1/(rad*s)^2', 'LQR weight on the integral of the position error (integral '
        'action, removes steady offsets)', low=1e-6, high=1e14, live=True)
    weight_torque: float = param(
        1.0, '1/(N*m)^2', 'LQR weight on the feedback torque (larger: gentler feedback)',
        low=1e-9, high=1e6, live=True)
    observer: str = param(
        'kalman', '', 'State for the feedback: kalman (steady-state Kalman filter fusing the '
        'measured angle and velocity with the model) or none (measurements used directly)',
        choices=OBSERVERS, live=True)
    encoder_counts: int = param(
        0, 'counts/rev', 'Resolution of the angle sensor, from its datasheet: counts per '
        'revolution (0: not quantised). The Kalman filter takes the quantisation as noise of '
        'variance q^2/12 (q = 2 pi / counts) on top of position_noise, and reads a count at '
        'its middle (the sensor reports the last count passed, q/2 below the angle on '
        'average)', low=0, high=2**30, live=True)
    position_noise: float = param(
        1e-4, 'rad', 'Standard deviation of the angle measurement besides the quantisation '
        '(jitter, interpolation error) assumed by the Kalman filter', low=1e-9, high=1.0,
        live=True)
    velocity_noise: float = param(
        0.05, 'rad/s', 'Standard deviation of the velocity measurement, from the sensor\'s '
        'datasheet, assumed by the Kalman filter (large: the filter estimates velocity from '
        'the angle alone)', low=1e-9, high=1e6, live=True)
    process_noise: float = param(
        1.0, 'N*m', 'Standard deviation of the unmodelled torque per period assumed by the '
        'Kalman filter (larger: faster, noisier estimate)', low=1e-9, high=1e4, live=True)
    kalman_gain: str = param(
        'steady', '', 'Gain of the Kalman filter: steady (the steady-state gain of the design, '
        'control.dlqe) or time_varying (the covariance propagated every period and the gain '
        'formed from it; after an impact the filter restarts from the measurement with the '
        'measurement\'s covariance; it converges to the steady-state gain)',
        choices=KALMAN_GAINS, live=True)
    process_noise_estimate: bool = param(
        False, '', 'Take the unmodelled torque of each period from what is known of the learned '
        'model: delta_J theta\'\' + delta_c theta\' + delta_K theta of the reference, with the '
        'variances of the learned estimates, plus process_noise_min, at most process_noise; '
        'needs kalman_gain time_varying, and learning on (otherwise process_noise is used)',
        live=True)
    process_noise_min: float = param(
        0.01, 'N*m', 'Unmodelled torque left when the model is known exactly (drive ripple, '
        'what J, c and K do not describe); the design\'s margins are checked at it too',
        low=1e-9, high=1e4, live=True)
    integral_limit: float = param(
        10.0, 'N*m', 'Anti-windup: the integral term is clamped to this torque, and stops '
        'integrating while the command saturates in its direction', low=0.0, high=1e4,
        live=True)
    min_gain_margin: float = param(
        6.0, 'dB', 'A design whose gain margin at the plant input is below this is refused',
        low=0.0, high=40.0, live=True)
    min_phase_margin: float = param(
        35.0, 'deg', 'A design whose phase margin at the plant input is below this is '
        'refused', low=0.0, high=89.0, live=True)
    impact_detection: float = param(
        1.0, 'rad/s', 'An impact is inferred (and the re-plan done at once) when the measured '
        'velocity falls this far below the model prediction near the fell, before the impact '
        'message arrives', low=0.01, high=1000.0, live=True)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    def _check(self) -> None:
        if self.process_noise_estimate and self.kalman_gain != 'time_varying':
            raise ParameterError(
                'process_noise_estimate', 'true needs kalman_gain time_varying (a steady gain '
                'is designed for one process_noise)')
        if self.process_noise_estimate and self.process_noise_min > self.process_noise:
            raise ParameterError(
                'process_noise_min', f'{self.process_noise_min!r} N*m exceeds process_noise '
                f'{self.process_noise!r} N*m; allowed (0, process_noise]')

    @property
    def period(self) -> float:
        """Control period T = 1/control_rate [s]."""
        return 1.0 / self.control_rate

    @property
    def position_resolution(self) -> float:
        """One count of the angle sensor, q = 2π / encoder_counts [rad] (0: not quantised)."""
        return 2.0 * math.pi / self.encoder_counts if self.encoder_counts else 0.0

    @property
    def position_variance(self) -> float:
        """Variance of the angle measurement the Kalman filter assumes [rad²].

        ``position_noise² + q²/12``: a quantisation error uniform over one count (once the
        reading is taken at the middle of its count, :attr:`position_offset`) has variance
        q²/12, and it is independent of the other angle noise.
        """
        q = self.position_resolution
        return self.position_noise**2 + q * q / 12.0

    @property
    def position_offset(self) -> float:
        """What the controller adds to every measured angle: half a count, q/2 [rad].

        The sensor reports the last count passed (``floor(θ / q) q``), so the angle lies in
        ``[reading, reading + q)``; its middle is the unbiased reading. Without it the
        reading is q/2 low while the beater moves and anything between 0 and q low at rest,
        an error the filter cannot tell from the motion (see docs/control.md).
        """
        return 0.5 * self.position_resolution


@dataclasses.dataclass(frozen=True)
class LearningParams:
    """Pick-to-pick learning of the beater model (J, c, K) from the measured free motion.

    See :mod:`beatup_control.learning` and docs/control.md ("Learning the loom").
    """

    learning: bool = param(
        True, '', 'Learn J, c and K of the loom pick by pick from the measured free motion '
        '(least squares between impacts) and use them in the feedforward and the observer; '
        'false: the model parameters as given', live=True)
    learning_gain: float = param(
        0.5, '', 'Fraction of the way from the estimate to the last pick\'s least-squares fit '
        'taken each pick (lambda; the estimate error shrinks by 1 - lambda a pick)',
        low=0.01, high=1.0, live=True)
    learning_window: int = param(
        10, 'periods', 'Length of one regression window (no impact and no sample near the '
        'fell in it); longer windows average the velocity noise', low=2, high=200,
        live=True)
    learning_range: float = param(
        0.5, '', 'The estimates of J and K stay within this fraction of the given values '
        '(0.5: from half to one and a half times)', low=0.0, high=0.9, live=True)
    learning_max_damping_ratio: float = param(
        0.5, '', 'The damping estimate stays within [0, 2 zeta sqrt(K J)] for this zeta',
        low=0.0, high=5.0, live=True)
    learning_drift: float = param(
        1e-5, '1/pick', 'How much J, c and K may change from one pick to the next (standard '
        'deviation, a fraction of the given values): with it and the variance of each '
        'pick\'s fit the learner takes the Kalman gain of a slowly drifting parameter, at most '
        'learning_gain (noisy data are averaged over more picks; exact data take learning_gain)',
        low=0.0, high=1.0, live=True)
    learning_fell_margin: float = param(
        0.01, 'rad', 'Samples closer than this to the fell are left out of the regression '
        '(an impact may be in them)', low=0.0, high=0.5, live=True)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)
