"""The runtime control law: observer, LQR feedback with integral action, feedforward, limits.

One :class:`ControlLaw` object holds the law's whole state as plain floats and is advanced
once per control period in two calls, so that the caller can act on the estimate in between
(detect an impact, re-plan the reference):

1. :meth:`ControlLaw.observe` takes the measured angle and velocity of state k and returns the
   current estimate ``x̂[k|k]`` (Kalman current-estimator form, see
   :mod:`beatup_control.design`);
2. :meth:`ControlLaw.command` takes the reference at state k and the feedforward torque for
   the period the command will be applied over, and returns the saturated command ``u[k]``.

The command is ``u = u_ff + v + I`` with the state feedback
``v = -(k_θ e_θ + k_ω e_ω + k_u v[k-1])`` on the error ``e = x̂ - r`` and the delay state
``v[k-1]`` (the feedback part of the command being applied during this period), and the
integral term ``I = -k_q q`` kept in torque units. The command is saturated to
``±torque_limit``; the integral is **anti-windup** protected by clamping: it does not integrate
while the command is saturated in the direction the integration would push it, and its
magnitude never grows beyond ``integral_limit``. ``v[k-1]`` is formed from the *saturated*
command, so the design model stays true under saturation.

**Bumpless re-design**: :meth:`ControlLaw.swap` installs new gains at the next period. At that
period the command is computed with the old gains, and the integral term is set so that the
new gains give exactly the same command (``I_new = u_old - u_ff - v_new``); from then on the
new gains act and the integrator bleeds the difference off. The estimate carries over.

**Time-varying gain** (``FeedbackParams.kalman_gain = 'time_varying'``): the law propagates
the filter's covariance every period (``P⁻ = Φ P Φᵀ + Γ Γᵀ σ²``, σ the unmodelled torque of
the period, :attr:`ControlLaw.process_noise` or what the controller sets from the learned
model) and forms the gain ``M = P⁻ (P⁻ + R)⁻¹`` from it; an impact restarts the estimate from
the measurement with ``P = R`` (:meth:`ControlLaw.restart_estimate`). With σ fixed the gain
converges to the design's steady-state one. :attr:`ControlLaw.nis` follows the normalised
squared velocity innovation, for the controller to see a model gone wrong.

Modes: ``closed_loop`` (all of the above), ``feedforward_only`` (``u = sat(u_ff)``, the
integral held at zero), ``off`` (``u = 0``). The observer runs in every mode on the torque
actually applied, so a switch to ``closed_loop`` starts from a valid estimate.

No clock is read: the period is the design's. No numpy in the hot path.

This module imports nothing from ROS.
"""

from __future__ import annotations

from beatup_control.design import Design
from beatup_control.learning import EFFORT_TOLERANCE
from beatup_control.params import MODES

__all__ = ['ControlLaw', 'held_feedforward', 'zoh_predict', 'NIS_LIMIT', 'NIS_PERIODS']

#: Periods the running mean :attr:`ControlLaw.nis` averages over (an exponential mean).
NIS_PERIODS = 10
#: Above this running mean of the normalised squared innovation the model is taken for wrong
#: (the mean of 10 chi-square(1) values is 1 with a standard deviation of about 0.45; 4 is
#: some 7 of them above it).
NIS_LIMIT = 4.0


def held_feedforward(J, c, K, T, p1, v1, pm, p2, v2):  # noqa: ANN001, ANN201
    """Return the feedforward torque averaged over a held period ``[t1, t2]``, ``T`` long.

    ``J Δθ'ref / T + c Δθref / T + K mean(θref)`` with the mean by Simpson's rule from the
    reference at ``t1`` (``p1``, ``v1``), at the mid-period (``pm``) and at ``t2`` (``p2``,
    ``v2``): the torque that, held over the period, changes the reference's velocity by
    exactly its change (see :mod:`beatup_control.controller`). Floats or numpy arrays alike,
    in one order of operations, so that :meth:`~beatup_control.controller.BeatupController.
    update` and the batch mode (:mod:`beatup_control.batch`) give the same bits.
    """
    return J * (v2 - v1) / T + c * (p2 - p1) / T + K * (p1 + 4.0 * pm + p2) / 6.0


def zoh_predict(p11, p12, p21, p22, g1, g2, theta, omega, u):  # noqa: ANN001, ANN201
    """Return the state one period on, ``Φ x + Γ u``: floats or numpy arrays alike."""
    return (p11 * theta + p12 * omega + g1 * u, p21 * theta + p22 * omega + g2 * u)


class ControlLaw:
    """The per-period control law with explicit state.

    Parameters
    ----------
    design : Design
        Gains, observer gain and the ZOH model, from :func:`beatup_control.design.design`.
    torque_limit : float
        The drive's torque limit [N·m] (``BeaterParams.torque_limit``).
    integral_limit : float
        Largest magnitude of the integral torque [N·m].
    mode : str
        ``closed_loop``, ``feedforward_only`` or ``off``.

    """

    __slots__ = (
        '_design', '_pending', '_limit', '_int_limit', '_mode', '_p11', '_p12', '_p21', '_p22',
        '_g1', '_g2', '_kt', '_kw', '_ku', '_kq', '_m11', '_m12', '_m21', '_m22', '_period',
        '_half',
        'theta_hat', 'omega_hat', 'prior_theta', 'prior_omega', 'integral', 'feedback_prev',
        'applied', 'saturated', 'clamped', 'innovation', '_old', '_started', 'demand', '_model',
        'prior_torque', 'substituted', '_kq_step', '_tv', '_r1', '_r2', '_q2', '_q2_given',
        'nis', 'alarms',
        'covariance', 'prior_covariance')

    def __init__(self, design: Design, torque_limit: float, integral_limit: float,
                 mode: str = 'closed_loop') -> None:
        self._limit = float(torque_limit)
        self._int_limit = float(integral_limit)
        self._pending: Design | None = None
        self._model: tuple[float, float, float, float, float, float] | None = None
        self._old: tuple[float, float, float, float, float, float] | None = None
        self.mode = mode
        self.covariance = (0.0, 0.0, 0.0)
        """A-posteriori covariance ``(P_θθ, P_θω, P_ωω)`` of the estimate (time-varying gain)."""
        self.prior_covariance = (0.0, 0.0, 0.0)
        """A-priori covariance of the next state's prediction (time-varying gain)."""
        self.nis = 1.0
        """Running mean (over some :data:`NIS_PERIODS`) of the squared velocity innovation
        over its predicted variance, ``ν² / (P⁻_ωω + R_ωω)`` (time-varying gain): 1 while the
        filter's covariance is right, far above when the model is wrong."""
        self.alarms = 0
        """Periods whose process noise was raised because :attr:`nis` was above
        :data:`NIS_LIMIT` (counted by the controller, which raises it)."""
        self._load(design)
        self.theta_hat = 0.0
        """Estimated angle x̂[k|k] [rad] after the last :meth:`observe`."""
        self.omega_hat = 0.0
        """Estimated velocity [rad/s] after the last :meth:`observe`."""
        self.prior_theta = 0.0
        self.prior_omega = 0.0
        self.integral = 0.0
        """Integral term I [N·m]."""
        self.feedback_prev = 0.0
        """Delay state v[k-1]: feedback part of the torque applied during this period [N·m]."""
        self.applied = 0.0
        """Torque applied during the current period (the previous command) [N·m]."""
        self.saturated = False
        """True when the last command was clipped to the torque limit."""
        self.demand = 0.0
        """The last command before saturation [N·m]."""
        self.clamped = False
        """True when the last integration was stopped by the anti-windup."""
        self.innovation = 0.0
        """Last velocity innovation, measured minus predicted [rad/s] (impact detection)."""
        self._started = False
        self.prior_torque = 0.0
        """The torque the prior assumed over the period that ends at the next state [N·m]."""
        self.substituted = 0
        """Periods whose prior was corrected to the torque the drive reported applied."""

    def _load(self, design: Design) -> None:
        self._design = design
        self._period = design.period
        self._p11, self._p12, self._p21, self._p22 = design.phi
        self._g1, self._g2 = design.gamma
        if self._model is not None:
            self._p11, self._p12, self._p21, self._p22, self._g1, self._g2 = self._model
        self._kt, self._kw, self._ku, self._kq = design.gain
        self._kq_step = -self._kq * self._period  # the integral's step is this times e_θ
        self._m11, self._m12, self._m21, self._m22 = design.observer_gain
        fb = design.feedback
        kalman = fb is not None and fb.observer == 'kalman'
        self._half = 0.5 * fb.position_resolution if kalman else 0.0
        self._tv = kalman and fb.kalman_gain == 'time_varying'
        if kalman:
            self._r1, self._r2 = fb.position_variance, fb.velocity_noise**2
            self._q2_given = fb.process_noise**2
        else:
            self._r1 = self._r2 = self._q2_given = 0.0
        self._q2 = self._q2_given

    def set_model(self, model: tuple[float, float, float, float, float, float] | None
                  ) -> None:
        """Use the ZOH model ``(Φ11, Φ12, Φ21, Φ22, Γ1, Γ2)`` from now on.

        It replaces that of the design for the observer and the predictions (None: the
        design's again); the gains stay. A learned model (:mod:`beatup_control.learning`)
        comes in this way.
        """
        self._model = model
        if model is None:
            self._p11, self._p12, self._p21, self._p22 = self._design.phi
            self._g1, self._g2 = self._design.gamma
        else:
            self._p11, self._p12, self._p21, self._p22, self._g1, self._g2 = model

    @property
    def time_varying(self) -> bool:
        """True when the Kalman gain is formed each period from the propagated covariance."""
        return self._tv

    @property
    def process_noise(self) -> float:
        """Unmodelled torque the time-varying filter assumes per period [N·m] (std)."""
        return self._q2 ** 0.5

    def assume_process_noise(self, variance: float | None) -> None:
        """Take the unmodelled torque's variance [N²·m²] for the next periods.

        None: the design's ``process_noise`` again (also what a swap of the design sets).
        """
        self._q2 = self._q2_given if variance is None else variance

    @property
    def design(self) -> Design:
        """The design in force (a pending swap takes effect at the next period)."""
        return self._design

    @property
    def mode(self) -> str:
        """``closed_loop``, ``feedforward_only`` or ``off``."""
        return self._mode

    @mode.setter
    def mode(self, mode: str) -> None:
        if mode not in MODES:
            raise ValueError(f'mode {mode!r} is not one of {", ".join(MODES)}')
        if mode != 'closed_loop':
            self.integral = 0.0
        self._mode = mode

    @property
    def integral_limit(self) -> float:
        """Largest magnitude of the integral term [N·m]."""
        return self._int_limit

    @integral_limit.setter
    def integral_limit(self, value: float) -> None:
        self._int_limit = float(value)

    def reset(self, theta: float, omega: float, applied: float = 0.0) -> None:
        """Start from a measured state: estimate = measurement, integral and delay state 0."""
        self.theta_hat = self.prior_theta = float(theta)
        self.omega_hat = self.prior_omega = float(omega)
        self.integral = 0.0
        self.feedback_prev = 0.0
        self.applied = float(applied)
        self.prior_torque = self.applied
        self.saturated = self.clamped = False
        self.innovation = 0.0
        self._started = True
        # The estimate is the measurement: its covariance is the measurement's.
        self.covariance = (self._r1, 0.0, self._r2)
        self.nis = 1.0
        self._propagate_covariance()

    def swap(self, design: Design) -> None:
        """Install ``design`` bumplessly at the next period (see the module docstring)."""
        self._pending = design

    def restart_estimate(self, theta: float, omega: float) -> None:
        """Restart the estimate from the measured state (after an impact).

        The velocity jumped by an amount the model does not know, and within the period the
        angle followed it: the prediction says nothing the measurement does not, and the
        estimate is the measurement. With the time-varying gain its covariance is then the
        measurement's, ``diag(position_variance, velocity_noise²)``, from which the filter
        forgets the raw measurement at the rate the covariance sets (not at the steady-state
        gain's).
        """
        self.theta_hat = theta
        self.omega_hat = omega
        if self._tv:
            self.covariance = (self._r1, 0.0, self._r2)
            self.nis = 1.0  # the jump was the impact's, not the model's

    def _propagate_covariance(self) -> None:
        """A-priori covariance of the next state: ``Φ P Φᵀ + Γ Γᵀ σ²`` (model in use)."""
        a, b, d = self.covariance
        p11, p12, p21, p22 = self._p11, self._p12, self._p21, self._p22
        g1, g2, q2 = self._g1, self._g2, self._q2
        t11 = p11 * a + p12 * b
        t12 = p11 * b + p12 * d
        t21 = p21 * a + p22 * b
        t22 = p21 * b + p22 * d
        self.prior_covariance = (t11 * p11 + t12 * p12 + g1 * g1 * q2,
                                 t11 * p21 + t12 * p22 + g1 * g2 * q2,
                                 t21 * p21 + t22 * p22 + g2 * g2 * q2)

    def _steady_prior(self) -> tuple[float, float, float]:
        """Return the a-priori covariance the design's gain M stands for: ``(I - M)⁻¹ M R``."""
        m11, m12, m21, m22 = self._m11, self._m12, self._m21, self._m22
        i11, i12, i21, i22 = 1.0 - m11, -m12, -m21, 1.0 - m22
        det = i11 * i22 - i12 * i21
        # (I - M)⁻¹ = [[i22, -i12], [-i21, i11]] / det; times M R (R diagonal)
        a11, a12, a21, a22 = m11 * self._r1, m12 * self._r2, m21 * self._r1, m22 * self._r2
        pa = (i22 * a11 - i12 * a21) / det
        pb = (i22 * a12 - i12 * a22) / det
        pd = (-i21 * a12 + i11 * a22) / det
        return pa, pb, pd

    def _gain(self) -> None:
        """Kalman gain from the a-priori covariance, ``M = P⁻ (P⁻ + R)⁻¹``; P = (I - M) P⁻."""
        pa, pb, pd = self.prior_covariance
        r1, r2 = self._r1, self._r2
        sa, sd = pa + r1, pd + r2
        det = sa * sd - pb * pb
        m11 = (pa * sd - pb * pb) / det
        m12 = pb * r1 / det
        m21 = pb * r2 / det
        m22 = (pd * sa - pb * pb) / det
        self._m11, self._m12, self._m21, self._m22 = m11, m12, m21, m22
        self.covariance = (pa - (m11 * pa + m12 * pb), pb - (m11 * pb + m12 * pd),
                           pd - (m21 * pb + m22 * pd))

    def rebase(self) -> None:
        """Count the torque applied during this period as feedforward (after a re-plan).

        A re-planned reference starts from the state predicted under the torque already
        being applied, so the feedback part of that torque, the delay state, is zero.
        """
        self.feedback_prev = 0.0

    def coast(self, periods: int, forecast: tuple[float, ...] = ()) -> None:
        """Carry the prior over ``periods`` control periods whose states never arrived.

        A lost state is answered by no command, so the drive holds the last one
        (:attr:`applied` after :meth:`command`) through the gap, or, when that command
        carried ``forecast`` entries (:meth:`forecast`), applies them in turn: the prior is
        propagated with what the drive applied, and the next :meth:`observe` fuses a
        measurement ``periods + 1`` periods after the last one into a prediction of that
        instant, not of one period after.
        """
        th, om, a = self.prior_theta, self.prior_omega, self.applied
        last = len(forecast) - 1
        used = self.prior_torque
        for p in range(periods):
            th, om = (self._p11 * th + self._p12 * om + self._g1 * a,
                      self._p21 * th + self._p22 * om + self._g2 * a)
            used = a
            if last >= 0:
                a = forecast[p if p < last else last]
            if self._tv:  # no measurement fused: the prior's covariance grows on
                self.covariance = self.prior_covariance
                self._propagate_covariance()
        self.prior_theta, self.prior_omega = th, om
        self.prior_torque = used
        self.applied = a

    def drive_holds(self, torque: float) -> None:
        """Take it that the drive applies ``torque`` over the next period, not the last command.

        The last command reaches the drive late, after the period it was for, which the
        drive spends on what it held (:meth:`forecast` with ``held``). The next prediction
        is made under ``torque`` and the delay state is its feedback part (``torque`` minus
        the command's feedforward), as if the law had commanded it.
        """
        self.feedback_prev += torque - self.applied
        self.applied = torque

    def predict(self) -> tuple[float, float]:
        """Return the state predicted at the next period from the estimate and applied torque."""
        return zoh_predict(self._p11, self._p12, self._p21, self._p22, self._g1, self._g2,
                           self.theta_hat, self.omega_hat, self.applied)

    def take_applied(self, effort: float) -> None:
        """Correct the prior to the torque the drive reports it applied over the last period.

        The prior of this state was propagated under :attr:`prior_torque`, the command the
        law believed held (``x̂⁻ = Φ x̂ + Γ u``). When the drive applied something else (a late
        command made it apply a forecast entry or hold an older command, the watchdog
        braked), by more than :data:`~beatup_control.learning.EFFORT_TOLERANCE`, the prior
        moves by ``Γ (effort - u)``, exact for a torque held over the period; ``effort`` NaN
        (not reported) changes nothing. Call before :meth:`observe`.
        """
        d = effort - self.prior_torque
        if (d > EFFORT_TOLERANCE or d < -EFFORT_TOLERANCE) and self._started:
            self.prior_theta += self._g1 * d
            self.prior_omega += self._g2 * d
            self.substituted += 1

    def observe(self, theta: float, omega: float) -> tuple[float, float]:
        """Fuse the measured angle [rad] and velocity [rad/s] of this period into the estimate.

        Returns the estimate ``(θ̂, θ̂')`` of this period.
        """
        if not self._started:
            self.reset(theta, omega)
            return theta, omega
        pt, pw = self.prior_theta, self.prior_omega
        rt, rw = theta - pt, omega - pw
        half = self._half
        if half:
            # A quantised angle (``theta`` the middle of its count) says only that the angle
            # lies within half a count of it: a prior inside the count is not corrected, one
            # outside is corrected by its distance to the count's edge.
            rt = rt - half if rt > half else rt + half if rt < -half else 0.0
        self.innovation = rw
        tv = self._tv
        if tv:
            z2 = rw * rw / (self.prior_covariance[2] + self._r2)
            self.nis += (z2 - self.nis) / NIS_PERIODS
            self._gain()
        pending = self._pending
        if pending is not None:
            # Keep what the old law would have estimated and commanded (bumpless swap).
            old_t = pt + self._m11 * rt + self._m12 * rw
            old_w = pw + self._m21 * rt + self._m22 * rw
            self._old = (old_t, old_w, self._kt, self._kw, self._ku, self.integral)
            covariance = self.covariance
            self._load(pending)
            self._pending = None
            if self._tv:
                if tv:
                    self.covariance = covariance
                else:  # switched on: from the steady-state gain's covariance (same gain)
                    self.prior_covariance = self._steady_prior()
                    self._gain()
        self.theta_hat = pt + self._m11 * rt + self._m12 * rw
        self.omega_hat = pw + self._m21 * rt + self._m22 * rw
        return self.theta_hat, self.omega_hat

    def forecast(self, references, feedforwards, impact=None, held=()):  # noqa: ANN001, ANN201
        """Return the commands the law would give over the next periods, if nothing surprised it.

        Called after :meth:`command` of state k: entry ``i`` (from 0) is the command the law
        predicts for state ``k + 1 + i``, computed from the estimate propagated without
        measurement (the prior, then ``Φ x̂ + Γ u`` with the commands applied in turn), the
        delay state, the integral and the anti-windup exactly as :meth:`command` would.
        ``references`` holds ``(position, velocity)`` of the reference at those states and
        ``feedforwards`` the feedforward over the period each command is held. Nothing of the
        law's state changes. A command that carries these ``forecast`` entries lets the drive
        keep applying what the controller intended when the next commands are late or lost
        (docs/CONTRACT.md, "Late commands").

        ``impact``: None (no impact foreseen), or ``(fell, jump, replan)`` to foresee the
        first impact the propagated estimate reaches. The first state ``i`` whose predicted
        angle is at or beyond ``fell`` [rad], moving forward, is taken for the first state
        after an impact: its velocity jumps by ``jump`` [rad/s] (never to above 0: the cloth
        cannot be penetrated) and its angle is the fell plus that velocity times the time the
        prediction spent beyond the fell, as the estimate restarted from a measurement there
        would be (:meth:`restart_estimate`). As after a re-plan, the reference at that state
        is the estimate and the delay state is zero (:meth:`rebase`);
        ``replan(i, theta, omega, torque)`` is called with the state predicted one period on
        and the torque applied over that period, and may replace the entries from ``i`` on
        of ``references`` and ``feedforwards`` (lists) in place with those of the reference
        re-planned there (the reference at ``i`` itself is the estimate).

        ``held``: the torques the drive applies as the first entries whatever this command
        says, because it will reach the drive late (:meth:`BeatupController.forecast` with
        ``late``, after :meth:`drive_holds` took the one over the period after the command's
        own). The estimate is propagated under them, the integral integrates on, the delay
        state is their feedback part, and the law's own commands begin after them, where
        this command can take effect.
        """
        limit = self._limit
        mode = self._mode
        out = []
        if mode == 'off':
            return [0.0] * len(feedforwards)
        if mode == 'feedforward_only':
            for ff in feedforwards:
                out.append(limit if ff > limit else -limit if ff < -limit else ff)
            return out
        p11, p12, p21, p22, g1, g2 = (self._p11, self._p12, self._p21, self._p22, self._g1,
                                      self._g2)
        kt, kw, ku, kq = self._kt, self._kw, self._ku, self._kq
        step_t, bound = self._period, self._int_limit
        th, om = self.prior_theta, self.prior_omega  # x̂[k+1|k]: under the torque applied now
        applied = self.applied  # u[k], applied over the next period
        fb_prev, integral = self.feedback_prev, self.integral
        fell = impact[0] if impact is not None else 0.0
        n_held = len(held)
        for i in range(len(feedforwards)):
            rp, rv = references[i]
            if impact is not None and th >= fell and om > 0.0:
                # The predicted state lies past the fell: the first one after an impact.
                jump, replan = impact[1], impact[2]
                impact = None
                after = om + jump
                if after > 0.0:
                    after = 0.0
                th, om = fell + after * ((th - fell) / om), after
                fb_prev = 0.0
                replan(i, p11 * th + p12 * om + g1 * applied,
                       p21 * th + p22 * om + g2 * applied, applied)
                rp, rv = th, om
            ff = feedforwards[i]
            et = th - rp
            ew = om - rv
            step = -kq * step_t * et
            if i < n_held:
                u = held[i]  # a period the drive applies what it holds: integrate on
            else:
                raw = ff - (kt * et + kw * ew + ku * fb_prev) + integral
                u = limit if raw > limit else -limit if raw < -limit else raw
                if (raw > limit and step > 0.0) or (raw < -limit and step < 0.0):
                    step = 0.0
            new = integral + step
            if (new > bound or new < -bound) and abs(new) > abs(integral):
                new = integral if abs(integral) > bound else (bound if new > 0.0 else -bound)
            integral = new
            fb_prev = u - ff
            th, om = p11 * th + p12 * om + g1 * applied, p21 * th + p22 * om + g2 * applied
            applied = u
            out.append(u)
        return out

    def command(self, ref_position: float, ref_velocity: float, feedforward: float) -> float:
        """Return the saturated command [N·m] for the period after this one.

        Parameters
        ----------
        ref_position, ref_velocity : float
            Reference at the time of this period's state [rad, rad/s].
        feedforward : float
            ``J θ'' + c θ' + K θ`` of the reference over the period the command is applied
            [N·m].

        """
        limit = self._limit
        mode = self._mode
        et = self.theta_hat - ref_position
        ew = self.omega_hat - ref_velocity
        self.clamped = False
        if mode == 'closed_loop':
            old = self._old
            fb_prev = self.feedback_prev
            states = -(self._kt * et + self._kw * ew + self._ku * fb_prev)
            if old is not None:
                ot, ow, kt, kw, ku, integral = old
                old_u = feedforward + integral - (kt * (ot - ref_position)
                                                  + kw * (ow - ref_velocity)
                                                  + ku * fb_prev)
                self.integral = old_u - feedforward - states
                self._old = None
            integral = self.integral
            raw = feedforward + states + integral
            u = limit if raw > limit else -limit if raw < -limit else raw
            step = self._kq_step * et  # -k_q T e_θ
            if (raw > limit and step > 0.0) or (raw < -limit and step < 0.0):
                step = 0.0
                self.clamped = True
            new = integral + step
            bound = self._int_limit
            if (new > bound or new < -bound) and abs(new) > abs(integral):
                new = integral if abs(integral) > bound else (bound if new > 0.0 else -bound)
                self.clamped = True
            self.integral = new
        elif mode == 'feedforward_only':
            self._old = None
            raw = feedforward
            u = limit if raw > limit else -limit if raw < -limit else raw
        else:
            self._old = None
            raw = u = 0.0
        self.saturated = raw != u
        self.demand = raw
        self.feedback_prev = u - feedforward
        # Prior for the next period: the torque applied now is the previous command.
        th, om, a = self.theta_hat, self.omega_hat, self.applied
        self.prior_theta = self._p11 * th + self._p12 * om + self._g1 * a
        self.prior_omega = self._p21 * th + self._p22 * om + self._g2 * a
        self.prior_torque = a
        self.applied = u
        if self._tv:
            self._propagate_covariance()
        return u
