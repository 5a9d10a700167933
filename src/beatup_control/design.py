"""Feedback design from the beater model with python-control: LQR + integral + Kalman filter.

The plant is the paper's Eq. 1 with the model's damping, ``J θ'' + c θ' + K θ = u``, with J,
c and K read from :class:`beatup_sim.model.BeaterParams` (the parameters the simulation
uses). It is discretised at the control period T by exact zero-order hold
(``control.c2d(..., 'zoh')``: the drive holds each command over a period) and carries the
**one-period transport delay** of the ROS loop (docs/CONTRACT.md): the command computed from
state k is applied over the period starting at state k+1. With ``e = x - r`` the error to a
reference that the feedforward moves exactly, the design model is, per period,

    e[k+1] = Φ e[k] + Γ v[k-1]        (v = feedback torque; v[k-1] is in the loop already)
    q[k+1] = q[k] + T e_θ[k]           (integral of the position error)

so the state of the regulator is ``z = [e_θ, e_θ', v[k-1], q]``: the delay is a state, the
previous command, known exactly to the controller. The law is ``v[k] = -k·z[k]``.

Why LQR with integral action rather than pole placement
--------------------------------------------------------
- The delay state makes the regulator 4th order. Pole placement asks for four pole
  locations, one of them tied to the delay, and nothing keeps a hand-placed set robust: fast
  poles on a delayed plant quickly cost gain and phase margin. LQR picks all four gains from
  weights that mean something physical (Bryson: one over the square of the largest acceptable
  position error, velocity error, integrated error and feedback torque), is stabilising by
  construction for any positive weights, and its gains move continuously with the weights,
  which is what a live retune (``ros2 param set``) needs for a bumpless swap.
- The margins are then *checked*, not assumed: discrete LQR with a delay and an observer has
  no guaranteed margins, so :func:`design` computes them on the loop broken at the plant input
  and refuses a design below the thresholds (:class:`DesignRefused`).
- Integral action removes the steady position error the spring K would otherwise leave
  against any feedforward mismatch; its torque is clamped (anti-windup, in
  :mod:`beatup_control.law`).

Observer
--------
A steady-state Kalman filter (``control.dlqe``) on ``x = [θ, θ']`` with the known applied
torque as input, fusing the measured angle (noise ``position_noise``, encoder quantisation)
and the measured velocity (``velocity_noise``; make it large for an angle-only encoder) with
the model, against an unmodelled torque ``process_noise`` per period entering like the
command. It is used in *current-estimator* form, ``x̂[k|k] = x̂[k|k-1] + M (y[k] - x̂[k|k-1])``
with ``M = P (P + R)⁻¹`` from the a-priori covariance P, so the command uses the measurement
of the same period. With ``observer = 'none'`` the measurements are used directly (M = I).
With ``kalman_gain = 'time_varying'`` the law (:mod:`beatup_control.law`) forms M every period
from the covariance it propagates, which converges to this steady-state gain; with
``process_noise_estimate`` the design is checked at ``process_noise_min`` as well.

Margins
-------
:func:`loop_transfer` builds, with python-control, the loop broken at the plant input: the
command u[k] leaves the controller, is delayed one period, drives the ZOH plant, is measured,
and comes back through the observer, regulator and integrator (the controller's own memory of
its previous command stays inside the controller). :func:`design` evaluates it on a dense grid
up to the Nyquist frequency and hands the frequency response to
``control.stability_margins``; the polynomial route of python-control 0.10.2 finds spurious
crossings on this loop (its transfer function carries a ~1e-15 leading coefficient), and
``control.bandwidth`` evaluates discrete systems at ``z = jω`` rather than ``e^{jωT}``, so the
bandwidth is found here from ``frequency_response`` of the input complementary sensitivity
``L/(1+L)`` (-3 dB).

This module imports nothing from ROS.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import control
import numpy as np

from beatup_control.params import FeedbackParams
from beatup_sim.model import BeaterParams

__all__ = [
    'Design', 'DesignReport', 'DesignRefused', 'design', 'plant', 'loop_transfer',
    'frequency_grid', 'measurement_noise', 'stability_margins',
]

#: Points of the frequency grid on which the margins are computed: 80 a decade up to Nyquist.
#: The margins agree with those of a 2000-point grid to 1e-7 dB and 1e-5 deg (measured); with
#: :func:`stability_margins` a design takes about 5 ms (docs/performance.md).
GRID_POINTS = 400


class DesignReport(NamedTuple):
    """What a feedback design achieves, computed with python-control.

    Frequencies are in rad/s (discrete-time responses at ``z = e^{jωT}``, ω up to π/T).
    """

    accepted: bool
    """False when the design is refused (margins below the thresholds, or unstable)."""
    reason: str
    """Why it was refused ('' when accepted)."""
    period: float
    """Control period T [s]."""
    gain: tuple[float, float, float, float]
    """LQR gain k on ``[e_θ, e_θ', v[k-1], q]`` (N·m/rad, N·m·s/rad, -, N·m/(rad·s))."""
    observer_gain: tuple[float, float, float, float]
    """Current-estimator gain M, row-major 2x2 (identity without observer)."""
    poles: tuple[complex, ...]
    """Closed-loop poles in z (plant, delay, observer, regulator, integrator)."""
    regulator_poles: tuple[complex, ...]
    """Poles of the LQR loop, eig(A - B k), in z."""
    observer_poles: tuple[complex, ...]
    """Poles of the estimation error, eig(Φ (I - M)), in z."""
    gain_margin: float
    """Gain margin at the plant input [dB] (inf: the phase never crosses -180°)."""
    phase_margin: float
    """Phase margin at the plant input [deg]."""
    gain_crossover: float
    """Frequency at which |L| = 1 [rad/s]."""
    phase_crossover: float
    """Frequency of the gain margin [rad/s] (nan if none)."""
    stability_margin: float
    """Smallest distance of L to -1 (1 / peak of the input sensitivity)."""
    bandwidth: float
    """-3 dB bandwidth of the input complementary sensitivity L/(1+L) [rad/s]."""

    @property
    def max_pole_radius(self) -> float:
        """Largest |z| of the closed-loop poles (< 1: stable)."""
        return max(abs(p) for p in self.poles)

    def continuous_poles(self) -> tuple[complex, ...]:
        """Return the closed-loop poles as continuous-time equivalents ``ln(z)/T`` [1/s]."""
        return tuple(complex(np.log(complex(p))) / self.period for p in self.poles if p != 0)

    def summary(self) -> dict[str, str]:
        """Return the report as key/value text, for logs and /diagnostics."""
        def fmt_poles(poles: tuple[complex, ...]) -> str:
            return ' '.join(f'{p.real:.4g}{p.imag:+.4g}j' for p in poles)
        return {
            'design accepted': str(self.accepted),
            'design reason': self.reason,
            'gain margin [dB]': f'{self.gain_margin:.3g}',
            'phase margin [deg]': f'{self.phase_margin:.3g}',
            'gain crossover [rad/s]': f'{self.gain_crossover:.4g}',
            'phase crossover [rad/s]': f'{self.phase_crossover:.4g}',
            'stability margin': f'{self.stability_margin:.3g}',
            'bandwidth [rad/s]': f'{self.bandwidth:.4g}',
            'max pole radius': f'{self.max_pole_radius:.6g}',
            'closed-loop poles (z)': fmt_poles(self.poles),
            'lqr gain': ' '.join(f'{k:.6g}' for k in self.gain),
            'observer gain': ' '.join(f'{m:.6g}' for m in self.observer_gain),
        }


class DesignRefused(ValueError):
    """A feedback design whose margins fall below the thresholds; ``report`` says by how much."""

    def __init__(self, report: DesignReport) -> None:
        super().__init__(f'feedback design refused: {report.reason}')
        self.report = report


@dataclasses.dataclass(frozen=True)
class Design:
    """An accepted feedback design: everything the runtime law needs, as plain floats."""

    period: float
    """Control period T [s]."""
    phi: tuple[float, float, float, float]
    """ZOH transition Φ over T, row-major."""
    gamma: tuple[float, float]
    """ZOH input vector Γ over T [rad/(N·m), rad/(N·m·s)]."""
    gain: tuple[float, float, float, float]
    """LQR gain on ``[e_θ, e_θ', v[k-1], q]``."""
    observer_gain: tuple[float, float, float, float]
    """Current-estimator gain M, row-major."""
    report: DesignReport
    """Margins, poles and bandwidth of this design."""
    feedback: FeedbackParams
    """The parameters it was designed from."""


def measurement_noise(feedback: FeedbackParams) -> np.ndarray:
    """Return the Kalman filter's measurement-noise covariance R [rad², (rad/s)²], 2x2.

    ``diag(position_noise² + q²/12, velocity_noise²)`` with q the sensor's count
    (:attr:`FeedbackParams.position_variance`): derived from the sensor's datasheet values, so
    a coarser encoder makes the filter trust the angle less without a hand-tuned weight.
    """
    return np.diag([feedback.position_variance, feedback.velocity_noise**2])


def plant(beater: BeaterParams, period: float) -> control.StateSpace:
    """Return the ZOH-discretised beater, states/outputs ``[θ, θ']``, input torque.

    ``control.c2d`` of ``A = [[0, 1], [-K/J, -c/J]]``, ``B = [0, 1/J]`` (paper Eq. 1 with the
    model's damping), exact for a torque held over each period.
    """
    J, c, K = beater.inertia, beater.damping, beater.shaft_stiffness
    a = np.array([[0.0, 1.0], [-K / J, -c / J]])
    b = np.array([[0.0], [1.0 / J]])
    return control.c2d(control.ss(a, b, np.eye(2), np.zeros((2, 1))), period, 'zoh')


def _regulator_model(phi: np.ndarray, gamma: np.ndarray, period: float
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Return the delay- and integrator-augmented error model, ``[e_θ, e_θ', v[k-1], q]``."""
    a = np.zeros((4, 4))
    a[:2, :2] = phi
    a[:2, 2:3] = gamma
    a[3, 0] = period
    a[3, 3] = 1.0
    b = np.array([[0.0], [0.0], [1.0], [0.0]])
    return a, b


def _controller(phi: np.ndarray, gamma: np.ndarray, k: np.ndarray, m: np.ndarray,
                period: float) -> control.StateSpace:
    """Return the controller as a discrete system from the measurement ``[θ, θ']`` to u.

    States ``[x̂[k|k-1] (2), v[k-1], q]``; with the reference at zero this is exactly what
    :class:`beatup_control.law.ControlLaw` computes.
    """
    kx, ku, kq = k[:2], k[2], k[3]
    im = np.eye(2) - m
    # x̂post = (I - M) x̂ + M y;  u = -kx x̂post - ku v - kq q
    c_u = np.concatenate([-kx @ im, [-ku, -kq]])
    d_u = -kx @ m
    a = np.zeros((4, 4))
    b = np.zeros((4, 2))
    a[:2, :2] = phi @ im          # x̂⁺ = Φ x̂post + Γ v[k-1]
    a[:2, 2:3] = gamma
    b[:2] = phi @ m
    a[2] = c_u                    # v⁺ = u
    b[2] = d_u
    a[3, :2] = period * im[0]     # q⁺ = q + T θ̂post
    a[3, 3] = 1.0
    b[3] = period * m[0]
    return control.ss(a, b, c_u.reshape(1, -1), d_u.reshape(1, -1), period)


def delayed_plant(p: control.StateSpace) -> control.StateSpace:
    """Return the discrete plant ``p`` behind a one-period transport delay of its input.

    The state is ``[θ, θ', u_applied]``: the command enters the delay state and drives the
    plant one period later; the output is ``[θ, θ']``.
    """
    a = np.zeros((3, 3))
    a[:2, :2] = np.asarray(p.A)
    a[:2, 2:3] = np.asarray(p.B)
    return control.ss(a, np.array([[0.0], [0.0], [1.0]]),
                      np.hstack([np.eye(2), np.zeros((2, 1))]), np.zeros((2, 1)), p.dt)


def loop_transfer(beater: BeaterParams, design_: Design) -> control.StateSpace:
    """Return the loop transfer L(z) broken at the plant input, for negative feedback.

    The command leaves the controller, waits one period (the transport delay), drives the
    ZOH plant, whose ``[θ, θ']`` go back through the controller: ``L = -C(z) z⁻¹ P(z)``.
    """
    T = design_.period
    p = plant(beater, T)
    phi, gamma = np.asarray(p.A), np.asarray(p.B)
    delayed = delayed_plant(p)
    ctrl = _controller(phi, gamma, np.asarray(design_.gain), np.asarray(
        design_.observer_gain).reshape(2, 2), T)
    return -ctrl * delayed


def frequency_grid(period: float, points: int = GRID_POINTS) -> np.ndarray:
    """Return a log-spaced grid [rad/s] from 1e-2 rad/s to just below Nyquist π/T."""
    return np.logspace(-2.0, math.log10(math.pi / period * (1.0 - 1e-9)), points)


def frequency_response(system: control.StateSpace, omega: np.ndarray) -> np.ndarray:
    """Return the SISO response ``C (zI - A)⁻¹ B + D`` at ``z = e^{jωT}`` for every ω at once.

    The same values as ``system.frequency_response(omega)`` (python-control solves one linear
    system per frequency; this stacks them into one batched solve, 30 times faster on the
    design grid, which keeps a live re-design short).
    """
    a, b, c, d = (np.asarray(m) for m in (system.A, system.B, system.C, system.D))
    z = np.exp(1j * omega * system.dt)
    n = a.shape[0]
    resolvent = z[:, None, None] * np.eye(n)[None] - a[None]
    x = np.linalg.solve(resolvent, np.broadcast_to(b, (z.size, n, 1)))
    return (c @ x).ravel() + d[0, 0]


def stability_margins(system: control.StateSpace, omega: np.ndarray, response: np.ndarray
                      ) -> tuple[float, float, float, float, float]:
    """Return ``(gain margin, phase margin [deg], stability margin, ω_pc, ω_gc)`` of a loop.

    python-control's ``stability_margins`` on frequency data (its ``frd`` method), step by
    step: the crossings of ``arg(-L) = 0`` (where ``Re L <= 0``) and of ``|L| = 1`` bracketed
    on the grid ``omega`` and refined with ``brentq``, the local minima of ``|1 + L|`` refined
    with ``minimize_scalar``; the smallest ``|log GM|``, ``|PM|`` and ``|1 + L|`` win. The one
    difference: the refinement evaluates the loop itself, ``system`` at ``z = e^{jωT}``, where
    python-control evaluates a spline through ``response`` one frequency at a time. The
    margins are those of the loop (on the grid the same numbers), and a live re-design, which
    is mostly this, takes a quarter of the time: on a machine with few cores, its work on
    another core slows the control path for as long as it runs.
    """
    from scipy import optimize
    a, b, c, d = (np.asarray(m) for m in (system.A, system.B, system.C, system.D))
    eye, T = np.eye(a.shape[0]), system.dt

    def at(w: float) -> complex:
        return complex((c @ np.linalg.solve(np.exp(1j * w * T) * eye - a, b))[0, 0]
                       + d[0, 0])

    def arg(w: float) -> float:
        return float(np.angle(-at(w)))

    def mod(w: float) -> float:
        return abs(at(w)) - 1.0

    def dstab(w: float) -> float:
        return abs(at(w) + 1.0)

    on_grid = np.angle(-response)
    idx = np.nonzero(np.diff(np.sign(on_grid)))[0]
    idx = idx[response.real[idx] <= 0]
    w180 = [optimize.brentq(arg, omega[i], omega[i + 1]) for i in idx]
    idx = np.nonzero(np.diff(np.sign(np.abs(response) - 1.0)))[0]
    wc = [optimize.brentq(mod, omega[i], omega[i + 1]) for i in idx]
    idx = np.nonzero(np.diff(np.sign(np.diff(np.abs(response + 1.0)))) > 0)[0]
    ws = [optimize.minimize_scalar(dstab, bracket=(omega[i], omega[i + 1])).x for i in idx]
    ws = [w for w in ws if omega[0] <= w <= omega[-1]]
    with np.errstate(divide='ignore'):
        gms = [1.0 / abs(at(w)) for w in w180]
    pms = [float(np.remainder(np.angle(at(w), deg=True), 360.0) - 180.0) for w in wc]
    sms = [dstab(w) for w in ws]
    if any(not math.isinf(g) for g in gms):
        kg = int(np.argmin(np.abs(np.log(gms))))
        gm, wpc = gms[kg], w180[kg]
    else:
        gm, wpc = math.inf, math.nan
    if pms:
        kp = int(np.argmin(np.abs(pms)))
        pm, wgc = pms[kp], wc[kp]
    else:
        pm, wgc = math.inf, math.nan
    sm = min(sms) if sms else math.inf
    return gm, pm, sm, wpc, wgc


def _bandwidth(loop: np.ndarray, omega: np.ndarray) -> float:
    """-3 dB bandwidth of L/(1+L) from the loop response ``loop`` on the grid ``omega``."""
    mag = 20.0 * np.log10(np.abs(loop / (1.0 + loop)))
    level = mag[0] - 3.0
    below = np.nonzero(mag < level)[0]
    if below.size == 0:
        return math.inf
    i = int(below[0])
    if i == 0:
        return float(omega[0])
    x0, x1 = math.log(omega[i - 1]), math.log(omega[i])
    frac = (mag[i - 1] - level) / (mag[i - 1] - mag[i])
    return math.exp(x0 + frac * (x1 - x0))


def design(beater: BeaterParams, feedback: FeedbackParams) -> Design:
    """Design the LQR + integral + Kalman feedback at ``feedback.control_rate``.

    Returns
    -------
    Design
        Gains as plain floats and the :class:`DesignReport`.

    Raises
    ------
    DesignRefused
        When the closed loop is unstable or the gain or phase margin at the plant input is
        below ``min_gain_margin`` / ``min_phase_margin``; ``exc.report`` holds the numbers.

    """
    T = feedback.period
    p = plant(beater, T)
    phi, gamma = np.asarray(p.A), np.asarray(p.B)
    a, b = _regulator_model(phi, gamma, T)
    q = np.diag([feedback.weight_position, feedback.weight_velocity, 0.0,
                 feedback.weight_integral])
    k, _, reg_poles = control.dlqr(a, b, q, np.array([[feedback.weight_torque]]))
    k = np.asarray(k).ravel()
    if feedback.observer == 'kalman':
        rn = measurement_noise(feedback)
        # Process noise enters through the torque input: Q = Γ Γᵀ σ², symmetrised (dlqe
        # checks symmetry exactly, and the product's rounding breaks it for some σ).
        g = np.asarray(gamma).reshape(2, 1)
        qn = g @ g.T * feedback.process_noise**2
        _, cov, _ = control.dlqe(phi, np.eye(2), np.eye(2), (qn + qn.T) / 2, rn)
        m = np.asarray(cov) @ np.linalg.inv(np.asarray(cov) + rn)
    else:
        m = np.eye(2)
    obs_poles = np.linalg.eigvals(phi @ (np.eye(2) - m))

    provisional = Design(T, tuple(float(v) for v in phi.ravel()),  # type: ignore[arg-type]
                         (float(gamma[0, 0]), float(gamma[1, 0])),
                         tuple(float(v) for v in k),  # type: ignore[arg-type]
                         tuple(float(v) for v in m.ravel()),  # type: ignore[arg-type]
                         None, feedback)  # type: ignore[arg-type]
    loop = loop_transfer(beater, provisional)
    closed_poles = np.linalg.eigvals(np.asarray(control.feedback(loop, 1).A))
    omega = frequency_grid(T)
    response = frequency_response(loop, omega)
    gm, pm, sm, wpc, wgc = stability_margins(loop, omega, response)
    gm_db = 20.0 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    radius = float(np.max(np.abs(closed_poles)))
    reasons = []
    if radius >= 1.0:
        reasons.append(f'closed loop unstable (pole radius {radius:.6g})')
    if gm_db < feedback.min_gain_margin:
        reasons.append(f'gain margin {gm_db:.3g} dB < min_gain_margin '
                       f'{feedback.min_gain_margin:.3g} dB')
    if not np.isfinite(pm) or pm < feedback.min_phase_margin:
        reasons.append(f'phase margin {pm:.3g} deg < min_phase_margin '
                       f'{feedback.min_phase_margin:.3g} deg')
    if feedback.process_noise_estimate and feedback.observer == 'kalman':
        # The estimated process noise may go down to process_noise_min: the steady-state
        # gain there must keep the margins too (the time-varying gain tends to it).
        low = dataclasses.replace(feedback, process_noise=feedback.process_noise_min,
                                  process_noise_estimate=False)
        try:
            design(beater, low)
        except DesignRefused as exc:
            reasons.append(f'at process_noise_min: {exc.report.reason}')
    report = DesignReport(
        accepted=not reasons, reason='; '.join(reasons), period=T,
        gain=provisional.gain, observer_gain=provisional.observer_gain,
        poles=tuple(complex(z) for z in sorted(closed_poles, key=abs)),
        regulator_poles=tuple(complex(z) for z in sorted(reg_poles, key=abs)),
        observer_poles=tuple(complex(z) for z in sorted(obs_poles, key=abs)),
        gain_margin=gm_db, phase_margin=float(pm), gain_crossover=float(wgc),
        phase_crossover=float(wpc), stability_margin=float(sm),
        bandwidth=_bandwidth(response, omega) if radius < 1.0 else math.nan)
    if reasons:
        raise DesignRefused(report)
    return dataclasses.replace(provisional, report=report)
