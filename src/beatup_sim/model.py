"""Beater physics: exact stepping of ``J θ'' + c θ' + K θ = T_c + T_i`` with impacts.

The beater (inertia ``J = J_s + J_b``, shaft stiffness K, damping c) is driven by the
commanded torque ``T_c`` held constant over each step (zero-order hold) and stepped with the
closed-form matrix exponential of the 2x2 system, so that a free response matches the
analytic solution to rounding error. The cloth fell at ``θ = fell_position`` is a unilateral
stop: when the beater reaches it moving forward, the crossing instant inside the step is
found, the velocity jumps by the impulse-momentum balance (paper Eq. 3 to 13, see
:func:`paper_velocity_jump`) or by Newton restitution, and the rest of the step is integrated
from the post-impact state.

The loom's main shaft turns at the loom speed (one revolution a pick) and may run up from
rest; the model exposes its angle so that a controller can synchronise to it.

Nothing here imports ROS; time and step length are arguments, never read from a clock.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
import math
from typing import NamedTuple

from beatup_common.records import ImpactRecord
from beatup_common.schema import ParameterError, param, validate
from beatup_sim import paper

__all__ = [
    'BeaterParams', 'ShaftParams', 'ImpactRecord', 'Transition', 'transition',
    'paper_velocity_jump', 'MainShaft', 'LoomModel', 'TWO_PI',
]

TWO_PI = 2.0 * math.pi
#: At most this many impacts are resolved inside one step (chatter guard).
MAX_IMPACTS_PER_STEP = 8
#: An approach slower than this [rad/s] is resting contact, not an impact.
CONTACT_VELOCITY = 1e-9


@dataclasses.dataclass(frozen=True)
class BeaterParams:
    """Physical parameters of the beater, the cloth fell and the impact law."""

    shaft_inertia: float = param(
        0.003, 'kg*m^2', 'Follower shaft inertia J_s (paper Eq. 1)', low=1e-6, high=10.0)
    beater_inertia: float = param(
        0.012, 'kg*m^2', 'Beater (slay and reed) inertia J_b (paper Eq. 1)', low=1e-6,
        high=10.0)
    shaft_stiffness: float = param(
        30.0, 'N*m/rad', 'Shaft stiffness K (paper Eq. 1)', low=1e-3, high=1e6)
    damping: float = param(
        0.03, 'N*m*s/rad', 'Viscous damping c; the paper has none, default ~2% of critical',
        low=0.0, high=1e3)
    max_displacement: float = param(
        0.35, 'rad', 'Maximum beater displacement beta; tau = theta/beta (paper Eq. 9)',
        low=0.01, high=1.5)
    beater_length: float = param(
        0.15, 'm', 'Beater length l from the axis of rotation to the impact point',
        low=0.01, high=2.0)
    shed_angle: float = param(
        0.30, 'rad', 'Angle a subtended by the shed opening (paper Eq. 5)', low=0.01,
        high=1.5)
    fell_position: float = param(
        0.28, 'rad', 'Beater angle at which the reed meets the cloth fell', low=0.005,
        high=1.5, live=True)
    torque_limit: float = param(
        40.0, 'N*m', 'Largest torque the drive applies; commands are saturated to it',
        low=0.01, high=1e4)
    impact_model: str = param(
        'paper', '', 'Impact law: paper (impulse-momentum, Eq. 13) or newton (restitution)',
        choices=('paper', 'newton'), live=True)
    restitution: float = param(
        0.5, '', 'Newton coefficient of restitution e (impact_model = newton)', low=0.0,
        high=1.0, live=True)
    fell_tolerance: float = param(
        1e-9, 'rad', 'Largest penetration of the fell left at the end of a step', low=1e-12,
        high=1e-3)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    def _check(self) -> None:
        if self.fell_position > self.max_displacement:
            raise ParameterError(
                'fell_position', f'{self.fell_position!r} rad lies beyond max_displacement '
                f'{self.max_displacement!r} rad; allowed [0.005, max_displacement] rad')

    @property
    def inertia(self) -> float:
        """Total inertia ``J = J_s + J_b`` [kg·m²] (paper Eq. 1)."""
        return self.shaft_inertia + self.beater_inertia

    @property
    def fell_tau(self) -> float:
        """Non-dimensional displacement of the fell, ``τ = θ_fell/β``."""
        return self.fell_position / self.max_displacement


@dataclasses.dataclass(frozen=True)
class ShaftParams:
    """The loom's main shaft: speed and run-up after a stop."""

    picks_per_minute: float = param(
        300.0, 'ppm', 'Loom speed; one main-shaft revolution a pick', low=1.0, high=3000.0,
        live=True)
    run_up_time: float = param(
        0.0, 's', 'Time the shaft takes from rest to full speed (0: starts at full speed)',
        low=0.0, high=60.0)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    @property
    def speed(self) -> float:
        """Nominal shaft speed Ω [rad/s]."""
        return self.picks_per_minute * TWO_PI / 60.0


class Transition(NamedTuple):
    """Exact zero-order-hold transition over one interval: ``x⁺ = Φ x + Γ u``."""

    p11: float
    p12: float
    p21: float
    p22: float
    g1: float
    g2: float


def transition(inertia: float, damping: float, stiffness: float, h: float) -> Transition:
    """Return the exact discrete transition of ``J θ'' + c θ' + K θ = u`` over ``h`` seconds.

    With ``A = [[0, 1], [-K/J, -c/J]]`` and ``B = [0, 1/J]``, ``Φ = exp(A h)`` is evaluated in
    closed form (Cayley-Hamilton: ``exp(A h) = e^{s h} (C I + S (A - s I))`` with ``s = tr/2``)
    for under-, critically and over-damped cases alike, and ``Γ = A⁻¹ (Φ - I) B``.
    """
    a21 = -stiffness / inertia
    a22 = -damping / inertia
    s = 0.5 * a22
    q2 = s * s + a21  # (tr/2)^2 - det
    if q2 < 0.0:
        w = math.sqrt(-q2)
        c_ = math.cos(w * h)
        s_ = math.sin(w * h) / w
    elif q2 > 0.0:
        w = math.sqrt(q2)
        c_ = math.cosh(w * h)
        s_ = math.sinh(w * h) / w
    else:
        c_, s_ = 1.0, h
    e = math.exp(s * h)
    # M = A - s I = [[-s, 1], [a21, a22 - s]]
    p11 = e * (c_ - s * s_)
    p12 = e * s_
    p21 = e * a21 * s_
    p22 = e * (c_ + (a22 - s) * s_)
    # Γ = A^{-1} (Φ - I) B, A^{-1} = [[a22, -1], [-a21, 0]] / det, det = -a21, B = [0, 1/J]
    det = -a21
    b = 1.0 / inertia
    g1 = (a22 * p12 - (p22 - 1.0)) * b / det
    g2 = (-a21 * p12) * b / det
    return Transition(p11, p12, p21, p22, g1, g2)


def _free_angle(inertia: float, damping: float, stiffness: float
                ) -> Callable[[float, float, float, float], float]:
    """Return ``angle(h, theta, omega, u)``: θ after ``h`` seconds, ``Φ11 θ + Φ12 θ' + Γ1 u``.

    The first row of :func:`transition` by the same operations (the same bits), with what does
    not depend on ``h`` formed once: the fell-crossing bisection evaluates it ~50 times an
    impact.
    """
    a21 = -stiffness / inertia
    a22 = -damping / inertia
    s = 0.5 * a22
    q2 = s * s + a21
    m22 = a22 - s
    det = -a21
    b = 1.0 / inertia
    exp = math.exp
    if q2 < 0.0:
        w = math.sqrt(-q2)
        cos, sin = math.cos, math.sin
    elif q2 > 0.0:
        w = math.sqrt(q2)
        cos, sin = math.cosh, math.sinh
    else:
        w = 0.0

    def angle(h: float, theta: float, omega: float, u: float) -> float:
        if w:
            c_ = cos(w * h)
            s_ = sin(w * h) / w
        else:
            c_, s_ = 1.0, h
        e = exp(s * h)
        p12 = e * s_
        g1 = (a22 * p12 - (e * (c_ + m22 * s_) - 1.0)) * b / det
        return e * (c_ - s * s_) * theta + p12 * omega + g1 * u

    return angle


def paper_velocity_jump(params: BeaterParams, tau: float, shaft_speed: float) -> float:
    """Velocity jump at impact from the non-dimensional law, paper Eq. 13 [rad/s].

    ``Δτ·|Φ| = 1 + 3τ² + 2τ³ + 4τ⁴`` gives the jump of the non-dimensional velocity. The
    displacement scale is β (``τ = θ/β``, Eq. 9) and the time scale is the main-shaft angle,
    as in the cam laws the paper's rise and return velocities come from, so one unit of
    non-dimensional velocity is ``β Ω`` rad/s with Ω the shaft speed [rad/s]. The jump
    opposes the forward motion (Ho < 0 in Eq. 10). See docs/model.md for the reading.
    """
    g = float(paper.velocity_law(tau))
    phi = abs(paper.phi(params.max_displacement, params.beater_length, params.shed_angle))
    return -params.max_displacement * shaft_speed * g / phi


class MainShaft:
    """The loom's main shaft: an unwrapped angle, one revolution (2π rad) a pick."""

    def __init__(self, params: ShaftParams, angle: float = 0.0) -> None:
        self.params = params
        self.angle = angle
        self.speed = 0.0 if params.run_up_time > 0.0 else params.speed

    @property
    def params(self) -> ShaftParams:
        """The shaft parameters in force."""
        return self._params

    @params.setter
    def params(self, params: ShaftParams) -> None:
        self._params = params
        self._target = params.speed  # the set speed, read every step

    @property
    def pick(self) -> int:
        """Completed revolutions, the number of the pick in progress (from 0)."""
        return int(self.angle // TWO_PI)

    @property
    def phase(self) -> float:
        """Fraction of the current pick elapsed, in [0, 1)."""
        return (self.angle % TWO_PI) / TWO_PI

    def advance(self, h: float) -> None:
        """Turn the shaft through ``h`` seconds, ramping the speed toward the set speed."""
        target = self._target
        if self.speed == target:
            self.angle += target * h
            return
        rate = target / self.params.run_up_time if self.params.run_up_time > 0 else math.inf
        dv = target - self.speed
        reach = abs(dv) / rate  # time to reach the set speed
        sign = 1.0 if dv > 0 else -1.0
        if reach >= h:
            v1 = self.speed + sign * rate * h
            self.angle += 0.5 * (self.speed + v1) * h
            self.speed = v1
        else:
            self.angle += 0.5 * (self.speed + target) * reach + target * (h - reach)
            self.speed = target


class LoomModel:
    """Beater and main shaft stepped together on a fixed step ``dt``.

    Parameters
    ----------
    beater : BeaterParams
        Physics of the beater and the impact law.
    shaft : ShaftParams
        Loom speed and run-up.
    dt : float
        Step [s]; the command torque is held over each step.
    theta, omega : float
        Initial beater angle [rad] and velocity [rad/s].

    """

    def __init__(self, beater: BeaterParams, shaft: ShaftParams, dt: float,
                 theta: float = 0.0, omega: float = 0.0) -> None:
        if not (math.isfinite(dt) and dt > 0.0):
            raise ParameterError('dt', f'{dt!r} s is not a positive finite step')
        self.dt = dt
        self.time = 0.0
        self.theta = float(theta)
        self.omega = float(omega)
        self.applied_torque = 0.0
        self.impact_count = 0
        self.shaft = MainShaft(shaft)
        self._pending: dict[str, object] = {}
        self._pending_due = False  # a pick boundary passed but the new fell was not clear
        self._set_beater(beater)

    @property
    def beater(self) -> BeaterParams:
        """The beater parameters in force."""
        return self._beater

    def _set_beater(self, beater: BeaterParams) -> None:
        self._beater = beater
        self._step = transition(beater.inertia, beater.damping, beater.shaft_stiffness, self.dt)
        # Read every step: the torque limit and the fell (plus the tolerance left on it).
        self._limit = beater.torque_limit
        self._fell = beater.fell_position
        self._fell_limit = beater.fell_position + beater.fell_tolerance

    def schedule(self, beater: BeaterParams | None = None,
                 shaft: ShaftParams | None = None) -> None:
        """Apply new parameters at the start of the next pick, without a jump in state.

        A fell moved behind a beater that is beyond it at that instant waits until the beater
        is back behind the new fell (the cloth cannot move into the reed).
        """
        if beater is not None:
            self._pending['beater'] = beater
        if shaft is not None:
            self._pending['shaft'] = shaft

    def _apply_pending(self) -> bool:
        """Apply what is pending; return False while a new fell would lie behind θ."""
        beater = self._pending.get('beater')
        if beater is not None and self.theta <= beater.fell_position:  # type: ignore[attr-defined]
            del self._pending['beater']
            self._set_beater(beater)  # type: ignore[arg-type]
        shaft = self._pending.pop('shaft', None)
        if shaft is not None:
            self.shaft.params = shaft  # type: ignore[assignment]
        return not self._pending

    def saturate(self, torque: float) -> float:
        """Return ``torque`` clipped to ``±torque_limit``; NaN or inf raise ValueError."""
        if not math.isfinite(torque):
            raise ValueError(f'torque {torque!r} N*m is not finite; it never enters the state')
        limit = self._limit
        return limit if torque > limit else -limit if torque < -limit else torque

    def step(self, torque: float) -> list[ImpactRecord]:
        """Advance one step ``dt`` with ``torque`` [N·m] held; return the impacts in it."""
        # saturate(), inlined (the hot path of every simulation).
        torque = float(torque)
        if not math.isfinite(torque):
            raise ValueError(f'torque {torque!r} N*m is not finite; it never enters the state')
        limit = self._limit
        u = limit if torque > limit else -limit if torque < -limit else torque
        self.applied_torque = u
        dt = self.dt
        shaft = self.shaft
        if not self._pending:
            # _advance_beater(u, dt)'s free-motion step, inlined: no crossing of the fell.
            theta, omega = self.theta, self.omega
            p11, p12, p21, p22, g1, g2 = self._step
            th1 = p11 * theta + p12 * omega + g1 * u
            if th1 <= self._fell_limit:
                om1 = p21 * theta + p22 * omega + g2 * u
                if th1 > self._fell:  # within tolerance: rest on the fell
                    th1, om1 = self._fell, min(om1, 0.0)
                self.theta, self.omega = th1, om1
                impacts = []
            else:
                impacts = self._advance_through_fell(u, dt)
            target = shaft._target
            if shaft.speed == target:  # shaft.advance(dt) at the set speed, inlined
                shaft.angle += target * dt
            else:
                shaft.advance(dt)
            self.time += dt
            return impacts
        pick_before = shaft.pick
        impacts = self._advance_beater(u, dt)
        shaft.advance(dt)
        self.time += dt
        if self._pending and (self._pending_due or shaft.pick != pick_before):
            self._pending_due = not self._apply_pending()
        return impacts

    def steps(self, torque: float, n: int) -> list[ImpactRecord]:
        """Make ``n`` calls of :meth:`step` with ``torque`` held; return all their impacts.

        The same arithmetic as the calls one by one (the same bits), in one call: the free
        steps that cross no fell run on local floats, the rest through :meth:`step`.
        """
        if self._pending:
            out: list[ImpactRecord] = []
            for _ in range(n):
                out += self.step(torque)
            return out
        u = self.applied_torque = self.saturate(float(torque))  # (once for the n steps)
        dt = self.dt
        shaft = self.shaft
        target = shaft._target
        steady = shaft.speed == target  # the shaft at its set speed stays there
        turn = target * dt  # (the products with the held torque and the set speed, formed once)
        p11, p12, p21, p22, g1, g2 = self._step
        gu1, gu2 = g1 * u, g2 * u
        fell, fell_limit = self._fell, self._fell_limit
        theta, omega = self.theta, self.omega
        angle, time = shaft.angle, self.time
        for i in range(n):
            th1 = p11 * theta + p12 * omega + gu1
            if th1 > fell_limit:
                # This step crosses the fell: the rest one by one, as step() makes them.
                self.theta, self.omega, self.time = theta, omega, time
                if steady:
                    shaft.angle = angle
                impacts = self._advance_through_fell(u, dt)
                if shaft.speed == target:
                    shaft.angle += target * dt
                else:
                    shaft.advance(dt)
                self.time += dt
                for _ in range(n - i - 1):
                    impacts += self.step(torque)
                return impacts
            om1 = p21 * theta + p22 * omega + gu2
            if th1 > fell:  # within tolerance: rest on the fell
                th1, om1 = fell, min(om1, 0.0)
            theta, omega = th1, om1
            if steady:
                angle += turn
            else:
                shaft.advance(dt)
            time += dt
        self.theta, self.omega, self.time = theta, omega, time
        if steady:
            shaft.angle = angle
        return []

    # -- beater stepping with the unilateral fell --------------------------------------

    def _advance_beater(self, u: float, h: float) -> list[ImpactRecord]:
        if h == self.dt:
            # The common step: free motion over the whole step, no crossing of the fell.
            theta, omega = self.theta, self.omega
            p11, p12, p21, p22, g1, g2 = self._step
            th1 = p11 * theta + p12 * omega + g1 * u
            if th1 <= self._fell_limit:
                om1 = p21 * theta + p22 * omega + g2 * u
                if th1 > self._fell:  # within tolerance: rest on the fell
                    th1, om1 = self._fell, min(om1, 0.0)
                self.theta, self.omega = th1, om1
                return []
        return self._advance_through_fell(u, h)

    def _advance_through_fell(self, u: float, h: float) -> list[ImpactRecord]:
        """Advance the beater over ``h`` whose free motion reaches the fell: the impacts."""
        p = self._beater
        fell = p.fell_position
        theta, omega = self.theta, self.omega
        t0 = 0.0
        impacts: list[ImpactRecord] = []
        tr = self._step if h == self.dt else transition(
            p.inertia, p.damping, p.shaft_stiffness, h)
        while True:
            remaining = h - t0
            if remaining != h:
                tr = transition(p.inertia, p.damping, p.shaft_stiffness, remaining)
            th1 = tr.p11 * theta + tr.p12 * omega + tr.g1 * u
            om1 = tr.p21 * theta + tr.p22 * omega + tr.g2 * u
            if th1 <= fell + p.fell_tolerance or len(impacts) >= MAX_IMPACTS_PER_STEP:
                if th1 > fell:  # chatter guard reached, or within tolerance: rest on the fell
                    th1, om1 = fell, min(om1, 0.0)
                break
            tc = self._crossing(theta, omega, u, remaining)
            hit = transition(p.inertia, p.damping, p.shaft_stiffness, tc)
            v_before = hit.p21 * theta + hit.p22 * omega + hit.g2 * u
            t0 += tc
            theta = fell
            if v_before <= CONTACT_VELOCITY:
                omega = 0.0  # resting contact: pressed against the fell, no impact
                if tc == 0.0:
                    th1, om1 = fell, 0.0
                    break
                continue
            omega = self._impact(v_before)
            impacts.append(self._record(t0, v_before, omega))
        self.theta, self.omega = th1, om1
        return impacts

    def _crossing(self, theta: float, omega: float, u: float, h: float) -> float:
        """Return the first instant in [0, h] at which θ(t) reaches the fell (bisection)."""
        p = self._beater
        fell = p.fell_position
        if theta >= fell:
            return 0.0
        angle = _free_angle(p.inertia, p.damping, p.shaft_stiffness)
        lo, hi = 0.0, h
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            if mid == lo or mid == hi:
                break
            if angle(mid, theta, omega, u) >= fell:
                hi = mid
            else:
                lo = mid
        return hi

    def _impact(self, v_before: float) -> float:
        p = self._beater
        if p.impact_model == 'newton':
            return -p.restitution * v_before
        after = v_before + paper_velocity_jump(p, p.fell_tau, self.shaft.speed)
        # The cloth cannot be penetrated: a jump too small to reverse the beater leaves it
        # pressed against the fell (perfectly plastic), see docs/model.md.
        return min(after, 0.0)

    def _record(self, t_in_step: float, v_before: float, v_after: float) -> ImpactRecord:
        self.impact_count += 1
        p = self._beater
        return ImpactRecord(
            time=self.time + t_in_step, pick=self.shaft.pick, tau=p.fell_tau,
            velocity_before=v_before, velocity_after=v_after,
            impulse=p.inertia * (v_after - v_before))
