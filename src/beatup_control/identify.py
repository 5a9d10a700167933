"""Commissioning: identify J, c, K, the fell and the impact law of a loom from a test run.

The loom steps ``J θ'' + c θ' + K θ = u`` exactly with the torque held over each control
period ``h`` (zero-order hold, :func:`beatup_sim.model.transition`), so the sampled angle obeys
the exact discrete model ``x[k+1] = Φ(h) x[k] + Γ(h) u[k]``, ``y[k] = θ[k] + b`` (b: the
encoder's offset, half a count for a floor-quantising encoder). The run has three stages,
played open loop (the torque never depends on the noise, so the fit is not biased by
feedback):

1. **pilot**: a small jerk-limited motion (random Ruckig moves and rests inside the travel,
   well behind the fell), its torque the feedforward ``J θ_r'' + c θ_r' + K θ_r`` of the prior
   parameters; fitted to a first model;
2. **excitation**: the same kind of motion over the whole impact-free travel, designed from
   the pilot's model so that the real motion stays inside the travel; J, c and K are fitted
   on the pilot and excitation together;
3. **beat-ups**: a few slow approaches from the back, each planned from the measured state
   with the fitted model, holding a set approach velocity from the end of the impact-free
   travel to ``max_displacement``; the beater meets the fell on the way. The fell comes from
   the states just before each impact, the impact law from the velocity jumps.

The fit is an output-error fit of the exact discrete model to the encoder angle (the
velocity noise never enters): for given (J, c, K) the initial state of every contiguous
segment and the offset b enter linearly and are solved for (variable projection); (J, c, K)
minimise the residual by Gauss-Newton (:func:`scipy.optimize.least_squares`) from the
equation-error (ARX) estimate of the same discrete model, mapped back to J, c, K. The 95 %
intervals are ``1.96 sqrt(var)`` with, per parameter, the larger of the white-noise variance
``σ² (JᵀJ)⁻¹`` and the Newey-West one (the encoder's quantisation error is correlated while
the beater creeps or rests). :class:`Commissioning` is the whole run as a state machine fed
one state at a time (the ``beatup_identify`` node and :func:`simulate` drive it). Nothing
here imports ROS; time is an argument.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple, Sequence

import numpy as np
from ruckig import InputParameter, Ruckig, Trajectory
from ruckig import Result as RuckigResult
from scipy.optimize import least_squares
from scipy.signal import lfilter

from beatup_common.records import ImpactRecord
from beatup_common.schema import ParameterError, param, specs, validate
from beatup_sim.model import BeaterParams, ShaftParams, paper_velocity_jump, transition

__all__ = [
    'IdentifyParams', 'Plant', 'Excitation', 'PlantFit', 'FellFit', 'LawFit', 'Result',
    'segments', 'design_excitation', 'fit_plant', 'plant_refusals', 'estimate_fell',
    'fit_impact_law', 'controller_notes', 'Commissioning', 'simulate', 'parameter_yaml',
    'transition_at', 'STAGES',
]

#: z for a two-sided 95 % interval.
Z95 = 1.959963984540054
#: Stages of a commissioning run, in order.
STAGES = ('pilot', 'excitation', 'beatups', 'tail', 'done')


@dataclasses.dataclass(frozen=True)
class IdentifyParams:
    """The commissioning run: excitation, beat-ups and the acceptance thresholds."""

    travel_min: float = param(
        0.0, 'rad', 'Lowest angle the excitation moves the beater to (the back of its travel)',
        low=-1.5, high=1.0)
    travel_fraction: float = param(
        0.5, '', 'The impact-free excitation reaches travel_min + this fraction of '
        '(fell_position - travel_min), fell_position being the prior', low=0.05, high=0.9)
    torque_fraction: float = param(
        0.5, '', 'Peak feedforward torque of the excitation as a fraction of torque_limit',
        low=0.001, high=1.0)
    max_velocity: float = param(
        10.0, 'rad/s', 'Velocity limit of the excitation moves', low=0.01, high=100.0)
    max_jerk: float = param(
        2e5, 'rad/s^3', 'Jerk limit of the excitation moves and beat-ups', low=1.0, high=1e8)
    pilot_scale: float = param(
        0.3, '', 'Pilot amplitude as a fraction of the excitation travel and torque',
        low=0.01, high=1.0)
    pilot_duration: float = param(
        1.0, 's', 'Length of the pilot stage', low=0.05, high=60.0)
    excitation_duration: float = param(
        4.0, 's', 'Length of the impact-free excitation stage', low=0.1, high=600.0)
    max_move_time: float = param(
        0.3, 's', 'Excitation moves last between their shortest time and this', low=0.0,
        high=10.0)
    max_rest_time: float = param(
        0.3, 's', 'Rests (free decay) after each excitation move last up to this', low=0.0,
        high=10.0)
    beatups: int = param(
        6, '', 'Number of slow beat-ups (0: identify J, c, K only, no fell, no impact law)',
        low=0, high=1000)
    beatup_velocity_min: float = param(
        0.5, 'rad/s', 'Approach velocity of the slowest beat-up', low=0.01, high=50.0)
    beatup_velocity_max: float = param(
        2.0, 'rad/s', 'Approach velocity of the fastest beat-up', low=0.01, high=50.0)
    beatup_rest: float = param(
        0.2, 's', 'Rest at travel_min after each beat-up', low=0.0, high=10.0)
    tail_time: float = param(
        0.2, 's', 'Zero torque at the end, while the last impacts arrive', low=0.0, high=10.0)
    seed: int = param(1, '', 'Seed of the random excitation moves', low=0, high=2**31 - 1)
    max_interval: float = param(
        0.02, '', 'Refuse when a 95 % interval of J, c or K is wider than this fraction of '
        'the value (+-)', low=1e-6, high=10.0)
    max_residual: float = param(
        2e-4, 'rad', 'Refuse when the RMS angle residual of the fit exceeds this', low=1e-9,
        high=1.0)
    min_span: float = param(
        0.005, 'rad', 'Refuse when the impact-free motion spans less than this', low=0.0,
        high=10.0)
    min_impacts: int = param(
        3, '', 'Refuse the fell and impact law with fewer usable impacts', low=1, high=10000)
    law_tolerance: float = param(
        0.05, '', 'Refuse when the best impact law leaves an RMS residual above this fraction '
        'of the RMS velocity after impact', low=1e-9, high=10.0)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    def _check(self) -> None:
        if self.beatup_velocity_max < self.beatup_velocity_min:
            raise ParameterError('beatup_velocity_max', f'{self.beatup_velocity_max!r} rad/s '
                                 f'is below beatup_velocity_min {self.beatup_velocity_min!r}')


class Plant(NamedTuple):
    """A linear beater model: total inertia J [kg·m²], damping c [N·m·s/rad], stiffness K."""

    inertia: float
    damping: float
    stiffness: float

    @classmethod
    def of(cls, beater: BeaterParams) -> Plant:
        """Return the model of ``beater``."""
        return cls(beater.inertia, beater.damping, beater.shaft_stiffness)

    def feedforward(self, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> np.ndarray:
        """Return ``J a + c v + K p`` [N·m]."""
        return self.inertia * a + self.damping * v + self.stiffness * p


def transition_at(plant: Plant, t: np.ndarray) -> tuple[np.ndarray, ...]:
    """Return ``Φ(t)`` and ``Γ(t)`` element-wise for an array of intervals ``t`` [s].

    The closed form of :func:`beatup_sim.model.transition`, vectorised, with the over-damped
    case written in exponentials of ``(s ± w) t`` so that long intervals do not overflow
    (and with ``expm1`` so that a nearly critical damping loses no digits).
    Returns ``(p11, p12, p21, p22, g1, g2)``.
    """
    J, c, K = plant
    t = np.asarray(t, dtype=float)
    a21, a22 = -K / J, -c / J
    s = 0.5 * a22
    q2 = s * s + a21
    if q2 < 0.0:
        w = math.sqrt(-q2)
        e = np.exp(s * t)
        ec, es = e * np.cos(w * t), e * np.sin(w * t) / w
    elif q2 > 0.0:
        w = math.sqrt(q2)
        em, ep = np.exp((s - w) * t), np.exp((s + w) * t)
        small = 2.0 * w * t < 1.0
        d = np.expm1(2.0 * w * np.where(small, t, 0.0))  # e^{(s+w)t} = em (1 + d)
        ec = 0.5 * (ep + em)
        es = np.where(small, 0.5 * em * d, 0.5 * (ep - em)) / w
    else:
        e = np.exp(s * t)
        ec, es = e, e * t
    p11 = ec - s * es
    p12 = es
    p21 = a21 * es
    p22 = ec + (a22 - s) * es
    det = -a21
    g1 = (a22 * p12 - (p22 - 1.0)) / (J * det)
    g2 = (-a21 * p12) / (J * det)
    return p11, p12, p21, p22, g1, g2


# -- excitation ------------------------------------------------------------------------


class Excitation(NamedTuple):
    """A planned open-loop excitation: one torque a period and the motion it should make."""

    torque: np.ndarray
    """Torque over period k [N·m] (held from sample k to k + 1)."""
    position: np.ndarray
    """Reference angle at sample k [rad] (what the beater does if the model is right)."""


class _Mover:
    """Offline Ruckig planning of one-DoF moves, sampled at the period midpoints."""

    def __init__(self, v_max: float, a_max: float, j_max: float) -> None:
        self.otg = Ruckig(1)
        self.inp = InputParameter(1)
        self.inp.max_velocity = [v_max]
        self.inp.max_acceleration = [a_max]
        self.inp.max_jerk = [j_max]

    def move(self, start: Sequence[float], target: Sequence[float],
             duration: float | None = None) -> Trajectory:
        inp = self.inp
        inp.current_position, inp.current_velocity, inp.current_acceleration = (
            [start[0]], [start[1]], [start[2]])
        inp.target_position, inp.target_velocity, inp.target_acceleration = (
            [target[0]], [target[1]], [target[2]])
        inp.minimum_duration = duration
        traj = Trajectory(1)
        result = self.otg.calculate(inp, traj)
        if result not in (RuckigResult.Working, RuckigResult.Finished):
            raise ValueError(f'Ruckig found no move from {start} to {target}: {result}')
        return traj


def _sample(traj: Trajectory, t: np.ndarray) -> np.ndarray:
    """Return (p, v, a) of ``traj`` at times ``t``, shape (3, n).

    After its end the trajectory goes on at its final velocity (rest, for a move to rest).
    """
    out = np.empty((3, t.size))
    dur = traj.duration
    for i, ti in enumerate(t):
        p, v, a = traj.at_time(min(max(ti, 0.0), dur))
        if ti <= dur:
            out[:, i] = (p[0], v[0], a[0])
        else:
            out[:, i] = (p[0] + v[0] * (ti - dur), v[0], 0.0)
    return out


def _accel_budget(plant: Plant, torque: float, low: float, high: float,
                  v_max: float) -> float:
    """Largest acceleration [rad/s²] whose feedforward stays within ``torque`` [N·m]."""
    static = plant.stiffness * max(abs(low), abs(high)) + abs(plant.damping) * v_max
    spare = torque - static
    if spare <= 0.0:
        raise ValueError(f'the torque budget {torque:.4g} N*m does not even hold the beater '
                         f'at {max(abs(low), abs(high)):.4g} rad ({static:.4g} N*m)')
    return spare / plant.inertia


def design_excitation(plant: Plant, low: float, high: float, torque: float, duration: float,
                      h: float, *, v_max: float = 10.0, j_max: float = 2e5,
                      max_move_time: float = 0.3, max_rest_time: float = 0.3,
                      seed: int = 1) -> Excitation:
    """Design a jerk-limited random-move excitation between ``low`` and ``high`` [rad].

    Moves between uniformly drawn targets, each planned by Ruckig from rest to rest with a
    random minimum duration up to ``max_move_time`` (quick moves excite the inertia, slow ones
    the stiffness), each followed by a random rest (free decay excites the damping). The
    acceleration limit is set so that the feedforward ``J θ'' + c θ' + K θ`` of ``plant``
    never exceeds ``torque``. The torque of period k is the feedforward at its midpoint.
    Starts and ends at rest at ``low``.
    """
    if not high > low:
        raise ValueError(f'empty travel [{low!r}, {high!r}] rad')
    a_max = _accel_budget(plant, torque, low, high, v_max)
    mover = _Mover(v_max, a_max, j_max)
    rng = np.random.default_rng(seed)
    n = max(1, round(duration / h))
    pieces: list[np.ndarray] = []
    starts: list[np.ndarray] = []
    total = 0
    pos = low
    while total < n:
        target = float(rng.uniform(low, high))
        if total > 0.8 * n:
            target = low  # end at rest where we started
        traj = mover.move((pos, 0.0, 0.0), (target, 0.0, 0.0),
                          float(rng.uniform(0.0, max_move_time)) or None)
        rest = float(rng.uniform(0.0, max_rest_time))
        m = max(1, math.ceil((traj.duration + rest) / h))
        pieces.append(_sample(traj, (np.arange(m) + 0.5) * h))
        starts.append(_sample(traj, np.arange(m) * h)[0])
        total += m
        pos = target
        if target == low and total > 0.8 * n:
            break
    ref = np.concatenate(pieces, axis=1)
    u = plant.feedforward(ref[0], ref[1], ref[2])
    return Excitation(u, np.concatenate(starts))


def _beatup(plant: Plant, start: tuple[float, float], low: float, cruise_from: float,
            cruise_to: float, velocity: float, torque: float, rest: float, h: float,
            v_max: float, j_max: float) -> np.ndarray:
    """Torques of one beat-up from the state ``start``: approach, cruise, return, rest."""
    a_max = _accel_budget(plant, torque, min(low, start[0]), cruise_to, max(v_max, velocity))
    mover = _Mover(max(v_max, velocity), a_max, j_max)
    approach = mover.move((start[0], start[1], 0.0), (cruise_from, velocity, 0.0))
    cruise = (cruise_to - cruise_from) / velocity
    back = mover.move((cruise_to, velocity, 0.0), (low, 0.0, 0.0))
    t1 = approach.duration
    t2 = t1 + cruise
    t3 = t2 + back.duration
    m = math.ceil((t3 + rest) / h)
    t = (np.arange(m) + 0.5) * h
    ref = np.empty((3, m))
    a = t < t1
    ref[:, a] = _sample(approach, t[a])
    b = (t >= t1) & (t < t2)
    ref[0, b], ref[1, b], ref[2, b] = cruise_from + velocity * (t[b] - t1), velocity, 0.0
    c = t >= t2
    ref[:, c] = _sample(back, t[c] - t2)
    return plant.feedforward(ref[0], ref[1], ref[2])


# -- data ------------------------------------------------------------------------------


class _Segment(NamedTuple):
    y: np.ndarray  # angle at samples 0..n-1 [rad]
    u: np.ndarray  # torque over periods 0..n-2 [N·m]
    first: int  # index of sample 0 in the recording


def segments(y: np.ndarray, u: np.ndarray, valid: np.ndarray,
             min_length: int = 10) -> list[_Segment]:
    """Split a recording into contiguous runs of periods whose torque is known.

    ``y[k]`` is the angle at sample k, ``u[k]`` the torque held from sample k to k + 1 and
    ``valid[k]`` whether that period may be used (torque as commanded, no impact, no gap).
    Runs shorter than ``min_length`` samples are dropped.
    """
    out = []
    n = len(valid)
    k = 0
    while k < n:
        if not valid[k]:
            k += 1
            continue
        j = k
        while j < n and valid[j]:
            j += 1
        if j - k + 1 >= min_length:
            out.append(_Segment(np.asarray(y[k:j + 1], float), np.asarray(u[k:j], float), k))
        k = j
    return out


# -- the fit of J, c, K ----------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PlantFit:
    """J, c, K fitted on the impact-free data, with 95 % intervals (± half-widths)."""

    plant: Plant
    interval: Plant
    offset: float
    """Angle offset b of the readings [rad] (``y = θ + b``)."""
    residual_rms: float
    """RMS angle residual [rad]."""
    signal_rms: float
    """RMS of the angle about its mean [rad]."""
    span: float
    """Range of the angle over the data [rad]."""
    samples: int
    segments: int
    arx: Plant | None
    """The equation-error estimate the fit started from (None if it gave no plant)."""
    quantum: float = 0.0
    """Smallest step between two readings [rad]: the encoder's count (tiny if analog)."""

    @property
    def quantisation_rms(self) -> float:
        """RMS error of a reading from its quantisation alone, ``q/sqrt(12)`` [rad]."""
        return self.quantum / math.sqrt(12.0)

    def relative_interval(self) -> Plant:
        """Return the ± half-widths as fractions of the values."""
        return Plant(*(w / abs(v) if v else math.inf for w, v in zip(self.interval, self.plant)))


def _forced(plant: Plant, seg: _Segment, h: float) -> np.ndarray:
    p11, p12, p21, p22, g1, g2 = (float(x) for x in transition(*plant, h))
    b = [0.0, g1, p12 * g2 - p22 * g1]
    a = [1.0, -(p11 + p22), p11 * p22 - p12 * p21]
    return lfilter(b, a, np.concatenate([seg.u, [0.0]]))


def _design_matrix(plant: Plant, segs: list[_Segment], h: float):
    n = sum(s.y.size for s in segs)
    cols = 2 * len(segs) + 1
    B = np.zeros((n, cols))
    f = np.empty(n)
    y = np.empty(n)
    B[:, -1] = 1.0
    row = 0
    for i, s in enumerate(segs):
        m = s.y.size
        p11, p12, *_ = transition_at(plant, np.arange(m) * h)
        B[row:row + m, 2 * i] = p11
        B[row:row + m, 2 * i + 1] = p12
        f[row:row + m] = _forced(plant, s, h)
        y[row:row + m] = s.y
        row += m
    return B, f, y


def _projected(plant: Plant, segs: list[_Segment], h: float) -> tuple[np.ndarray, np.ndarray]:
    B, f, y = _design_matrix(plant, segs, h)
    z, *_ = np.linalg.lstsq(B, y - f, rcond=None)
    return y - f - B @ z, z


def _arx(segs: list[_Segment], h: float) -> Plant | None:
    """Equation-error fit of the discrete model, mapped back to (J, c, K); None if invalid."""
    rows, rhs = [], []
    for s in segs:
        y, u = s.y, s.u
        if y.size < 3:
            continue
        rows.append(np.column_stack([y[1:-1], y[:-2], u[1:], u[:-1], np.ones(y.size - 2)]))
        rhs.append(y[2:])
    if not rows:
        return None
    A = np.vstack(rows)
    scale = np.abs(A).max(axis=0)
    scale[scale == 0] = 1.0
    theta, *_ = np.linalg.lstsq(A / scale, np.concatenate(rhs), rcond=None)
    a1, a2, b1, b2, _ = theta / scale
    roots = np.roots([1.0, -a1, -a2]).astype(complex)
    if np.any(np.abs(roots) <= 0.0) or np.any(np.abs(roots) >= 1.0):
        return None
    s = np.log(roots) / h
    kj = float(np.real(s[0] * s[1]))
    cj = float(-np.real(s[0] + s[1]))
    den = 1.0 - a1 - a2
    if not (kj > 0 and den != 0):
        return None
    K = den / (b1 + b2)
    if not K > 0:
        return None
    J = K / kj
    return Plant(J, cj * J, K)


def fit_plant(segs: list[_Segment], h: float, prior: Plant) -> PlantFit:
    """Fit (J, c, K) to the segments by output error (see the module docstring).

    Raises ValueError when there is nothing to fit.
    """
    if not segs:
        raise ValueError('no impact-free data to fit')
    arx = _arx(segs, h)
    scale = np.array(prior, float)
    scale[1] = max(scale[1], 1e-3 * math.sqrt(prior[0] * prior[2]))  # c may be 0

    def residual(x: np.ndarray) -> np.ndarray:
        J, c, K = x * scale
        if J <= 0 or K <= 0:
            return np.full(n_rows, 1e3)
        try:
            with np.errstate(over='raise', invalid='raise'):
                r = _projected(Plant(J, c, K), segs, h)[0]
        except (OverflowError, FloatingPointError, np.linalg.LinAlgError):
            return np.full(n_rows, 1e3)  # a step far off: a plant that explodes
        return r if np.isfinite(r).all() else np.full(n_rows, 1e3)

    n_rows = sum(s.y.size for s in segs)
    best = None
    for start in ([arx] if arx is not None else []) + [prior]:
        x0 = np.array(start, float) / scale
        try:
            sol = least_squares(residual, x0, method='lm', x_scale='jac', xtol=1e-14,
                                ftol=1e-14, gtol=1e-14, max_nfev=400)
        except ValueError:
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    assert best is not None
    plant = Plant(*(float(v) for v in best.x * scale))
    r, z = _projected(plant, segs, h)
    dof = max(1, r.size - 3 - (2 * len(segs) + 1))
    jac = best.jac / scale  # d r / d (J, c, K)
    try:
        var = np.maximum(_variances(jac, r, dof), 0.0)
        half = Plant(*(float(Z95 * math.sqrt(v)) for v in var))
    except np.linalg.LinAlgError:
        half = Plant(math.inf, math.inf, math.inf)
    y = np.concatenate([s.y for s in segs])
    steps = np.diff(np.unique(y))
    return PlantFit(plant=plant, interval=half, offset=float(z[-1]),
                    residual_rms=float(math.sqrt(np.mean(r * r))),
                    signal_rms=float(np.std(y)), span=float(np.ptp(y)), samples=int(r.size),
                    segments=len(segs), arx=arx,
                    quantum=float(steps.min()) if steps.size else 0.0)


#: Lags of the Newey-West covariance [periods]: the residual of an encoder is correlated
#: while the beater creeps or rests, and white-noise intervals are then too narrow
#: (tests/test_identify.py::test_intervals_hold_with_a_coarse_encoder, 4096 counts).
HAC_LAGS = 50


def _variances(jac: np.ndarray, r: np.ndarray, dof: int) -> np.ndarray:
    """Variances of (J, c, K): the larger of the white and the Newey-West estimates.

    White: ``σ² (JᵀJ)⁻¹``. Newey-West (Bartlett weights, :data:`HAC_LAGS` lags):
    ``(JᵀJ)⁻¹ S (JᵀJ)⁻¹`` with ``S = Σ_l w_l Σ_t g_t g_{t-l}ᵀ``, ``g_t = J_t r_t``, which
    holds for correlated residuals too. The larger variance of each parameter is kept.
    """
    ainv = np.linalg.inv(jac.T @ jac)
    white = ainv * float(r @ r) / dof
    g = jac * r[:, None]
    s = g.T @ g
    for lag in range(1, min(HAC_LAGS, r.size - 1) + 1):
        m = g[lag:].T @ g[:-lag]
        s += (1.0 - lag / (HAC_LAGS + 1)) * (m + m.T)
    robust = ainv @ s @ ainv * r.size / dof
    return np.maximum(np.diag(robust), np.diag(white))


#: A residual up to this many times the encoder's own quantisation error is no poor fit.
QUANTISATION_MARGIN = 1.5


def plant_refusals(fit: PlantFit, params: IdentifyParams) -> list[str]:
    """Return the reasons to refuse ``fit`` (an empty list when it is good)."""
    out = []
    if fit.span < params.min_span:
        out.append(f'excitation too small: the impact-free motion spans {fit.span:.3g} rad '
                   f'< min_span {params.min_span:g} rad')
    J, c, K = fit.plant
    if not (J > 0 and K > 0 and c >= 0):
        out.append(f'fit gives no physical plant: J {J:.4g}, c {c:.4g}, K {K:.4g}')
    limit = max(params.max_residual, QUANTISATION_MARGIN * fit.quantisation_rms)
    if fit.residual_rms > limit:
        out.append(f'poor fit: RMS angle residual {fit.residual_rms:.3g} rad > '
                   f'{limit:.3g} rad (max_residual, or {QUANTISATION_MARGIN:g} x the '
                   f'{fit.quantisation_rms:.2g} rad of the encoder\'s quantisation): the loom '
                   f'is not the linear model J, c, K (friction, backlash, a torque not '
                   f'reported)')
    for name, rel in zip(('J', 'c', 'K'), fit.relative_interval()):
        if not rel <= params.max_interval:
            out.append(f'excitation too small: the 95 % interval of {name} is '
                       f'+-{100 * rel:.3g} % > max_interval {100 * params.max_interval:g} % '
                       f'(lengthen excitation_duration, raise torque_fraction, or use a '
                       f'finer encoder)')
    return out


# -- fell and impact law ---------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FellFit:
    """The fell position from the states just before the impacts."""

    position: float
    interval: float
    """95 % half-width [rad]."""
    impacts: int
    """Impacts used (the first of a period, from a clean state)."""
    spread: float
    """Standard deviation of the single-impact estimates [rad]."""


def estimate_fell(plant: Plant, offset: float, h: float, stamps: np.ndarray, y: np.ndarray,
                  u: np.ndarray, valid_u: np.ndarray,
                  impacts: Sequence[ImpactRecord]) -> FellFit | None:
    """Return the fell position from each impact's preceding sample, or None with none.

    For an impact at ``t_k + τ`` (``t_k`` the last sample before it) with approach velocity
    ``v`` (from the impact record, exact), the model gives the angle at ``t_k`` from the fell
    ``f``: eliminating the velocity at ``t_k`` from ``θ(τ) = f`` and ``θ'(τ) = v``,
    ``f = (θ_k det Φ + Φ12 v + (Γ1 Φ22 - Φ12 Γ2) u) / Φ22`` with ``Φ, Γ`` over τ and
    ``θ_k = y_k - b``. Only the first impact after a sample is used, and only when the torque
    of that period is known.
    """
    if not impacts:
        return None
    t = np.asarray(stamps, dtype=np.int64)
    times = sorted(impacts, key=lambda r: r.time)
    estimates = []
    seen: set[int] = set()
    for rec in times:
        k = int(np.searchsorted(t, round(rec.time * 1e9), side='right')) - 1
        if k < 0 or k >= len(valid_u) or k in seen:
            seen.add(k)
            continue
        seen.add(k)
        if not valid_u[k]:
            continue
        tau = rec.time - t[k] * 1e-9
        if not 0.0 <= tau <= 1.5 * h:
            continue
        p11, p12, p21, p22, g1, g2 = transition(*plant, tau)
        det = p11 * p22 - p12 * p21
        theta = y[k] - offset
        estimates.append((theta * det + p12 * rec.velocity_before
                          + (g1 * p22 - p12 * g2) * u[k]) / p22)
    if not estimates:
        return None
    e = np.array(estimates)
    spread = float(np.std(e, ddof=1)) if e.size > 1 else math.inf
    return FellFit(float(np.mean(e)), Z95 * spread / math.sqrt(e.size), int(e.size), spread)


@dataclasses.dataclass(frozen=True)
class LawFit:
    """The impact law that fits the velocity jumps best, and how well each law fits."""

    model: str
    """``paper`` or ``newton``."""
    restitution: float
    """Newton's e fitted by least squares (reported whichever law is chosen)."""
    residual: dict[str, float]
    """RMS residual of the velocity after impact [rad/s], per law."""
    relative: dict[str, float]
    """The same over the RMS velocity after impact."""
    impacts: int
    jump_ratio: float
    """Mean measured jump over the paper law's jump (impacts the paper law does not clip)."""


def fit_impact_law(impacts: Sequence[ImpactRecord], beater: BeaterParams,
                   shaft_speed: np.ndarray | float) -> LawFit | None:
    """Fit Newton's restitution and test the paper law on the velocity jumps.

    ``beater`` holds the geometry and the fitted fell (the paper law's jump depends on
    ``τ = fell/β``, the geometry and the loom speed ``shaft_speed`` [rad/s], one per impact
    or one for all); its jump has no free parameter. Newton's law ``v⁺ = -e v⁻`` has one,
    fitted by least squares. The law with the smaller RMS residual of ``v⁺`` is chosen.
    """
    if not impacts:
        return None
    vb = np.array([r.velocity_before for r in impacts])
    va = np.array([r.velocity_after for r in impacts])
    omega = np.broadcast_to(np.asarray(shaft_speed, dtype=float), vb.shape)
    e = float(-(vb @ va) / (vb @ vb))
    jump = np.array([paper_velocity_jump(beater, beater.fell_tau, w) for w in omega])
    pred = {'paper': np.minimum(vb + jump, 0.0), 'newton': -e * vb}
    scale = math.sqrt(float(np.mean(va * va))) or math.sqrt(float(np.mean(vb * vb))) or 1.0
    residual = {k: math.sqrt(float(np.mean((va - p) ** 2))) for k, p in pred.items()}
    relative = {k: v / scale for k, v in residual.items()}
    free = va < 0.0
    ratio = float(np.mean((va - vb)[free] / jump[free])) if free.any() else math.nan
    model = min(residual, key=residual.get)
    return LawFit(model, e, residual, relative, int(vb.size), ratio)


# -- the result ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Result:
    """What a commissioning run found, and why it was refused (if it was)."""

    plant: PlantFit | None
    fell: FellFit | None
    law: LawFit | None
    beater: BeaterParams | None
    """The identified beater parameters (None when refused before a plant was found)."""
    refusals: tuple[str, ...]
    notes: tuple[str, ...] = ()

    @property
    def accepted(self) -> bool:
        """True when nothing was refused."""
        return not self.refusals

    def summary(self) -> list[str]:
        """Human-readable lines: the values with their intervals, then the verdict."""
        out = []
        if self.plant is not None:
            f = self.plant
            for name, unit, v, w in zip(('J', 'c', 'K'), ('kg*m^2', 'N*m*s/rad', 'N*m/rad'),
                                        f.plant, f.interval):
                out.append(f'{name} = {v:.6g} {unit} +- {w:.3g} ({100 * w / abs(v):.3g} %, '
                           f'95 %)')
            out.append(f'angle residual RMS {f.residual_rms:.3g} rad over {f.samples} samples '
                       f'in {f.segments} segment(s), span {f.span:.3g} rad')
        if self.fell is not None:
            out.append(f'fell_position = {self.fell.position:.6g} rad +- '
                       f'{self.fell.interval:.2g} (95 %, {self.fell.impacts} impacts)')
        if self.law is not None:
            lw = self.law
            res = ', '.join(f'{k} {v:.3g} rad/s ({100 * lw.relative[k]:.3g} %)'
                            for k, v in lw.residual.items())
            out.append(f'impact law: {lw.model} (residual RMS: {res}; Newton e = '
                       f'{lw.restitution:.4g}; measured/paper jump {lw.jump_ratio:.4g}; '
                       f'{lw.impacts} impacts)')
        out += [f'note: {n}' for n in self.notes]
        out += ([f'REFUSED: {r}' for r in self.refusals] if self.refusals else ['accepted'])
        return out


def _yaml_float(value: float) -> str:
    """Return ``value`` as YAML reads a float back (``1e-09`` would be a string)."""
    text = repr(float(value))
    mantissa, e, exponent = text.partition('e')
    if e and '.' not in mantissa:
        text = f'{mantissa}.0e{exponent}'
    return text


def parameter_yaml(result: Result, shaft: ShaftParams, node: str = '/beatup_controller') -> str:
    """Return the parameter file of an accepted result (every BeaterParams and ShaftParams).

    Only the total inertia ``J = J_s + J_b`` is identifiable: it is split in the proportion of
    the prior. Geometry, torque limit and loom speed are copied from the prior.
    """
    if not result.accepted or result.beater is None:
        raise ValueError('refused: ' + '; '.join(result.refusals))
    b = result.beater
    f, fell, law = result.plant, result.fell, result.law
    assert f is not None and fell is not None and law is not None
    how = {
        'shaft_inertia': f'identified J split as the prior J_s/J; J = {f.plant.inertia:.6g} '
                         f'+- {f.interval.inertia:.2g} (95 %)',
        'beater_inertia': 'identified (the rest of J)',
        'shaft_stiffness': f'identified, +- {f.interval.stiffness:.2g} (95 %)',
        'damping': f'identified, +- {f.interval.damping:.2g} (95 %)',
        'fell_position': f'identified, +- {fell.interval:.2g} (95 %, {fell.impacts} impacts)',
        'impact_model': 'identified: residual RMS ' + ', '.join(
            f'{k} {v:.3g} rad/s' for k, v in law.residual.items()),
        'restitution': ('identified (least squares, Newton law)' if law.model == 'newton'
                        else f'the prior\'s (unused by the paper law; Newton fit '
                             f'{law.restitution:.4g})'),
    }
    lines = [
        '# Commissioning result of beatup_identify: the controller\'s model of this loom.',
        '# Use: beatup_controller --ros-args --params-file config/controller.yaml',
        '#      --params-file <this file>  (every physical parameter; last, it wins over /**)',
        f'{node}:', '  ros__parameters:',
    ]

    def emit(obj: Any) -> None:
        for spec in specs(obj):
            value = getattr(obj, spec.name)
            text = (_yaml_float(value) if isinstance(value, float) else
                    str(value).lower() if isinstance(value, bool) else str(value))
            note = how.get(spec.name, 'copied from the loom parameters (not identified)')
            lines.append(f'    {spec.name}: {text}  # {spec.unit or "-"}; {note}')

    emit(b)
    emit(shaft)
    return '\n'.join(lines) + '\n'


def controller_notes(beater: BeaterParams, shaft: ShaftParams,
                     profile: Any = None, feedback: Any = None) -> list[str]:
    """Return why the controller would refuse ``beater`` (design or DRRD), if it would.

    ``profile`` and ``feedback`` default to the controller's defaults. An identified loom
    the controller refuses is still identified right: the reason says what to change.
    """
    from beatup_control.design import DesignRefused, design
    from beatup_control.params import FeedbackParams, ProfileParams
    from beatup_control.profile import InfeasibleProfile, nominal_drrd

    out = []
    try:
        design(beater, feedback or FeedbackParams())
    except DesignRefused as err:
        out.append(f'the controller would refuse the feedback design: {err}')
    try:
        nominal_drrd(profile or ProfileParams(), beater, shaft.speed)
    except InfeasibleProfile as err:
        out.append(f'the controller would refuse the DRRD: {err}')
    return out


# -- the run as a state machine --------------------------------------------------------


class Commissioning:
    """A commissioning run fed one loom state at a time (see the module docstring).

    Parameters
    ----------
    prior : BeaterParams
        What is known of the loom before: the first design, the geometry, the torque limit
        and the fell the impact-free travel stays behind.
    params : IdentifyParams
        The run.
    period : float
        Control period h [s] (the state rate's reciprocal).

    Call :meth:`update` with each new state (in stamp order, each once) and send the torque
    it returns as the answer to that state; call :meth:`impact` with each impact. The
    torque answering state k is applied from state k + 1 to k + 2 (the loom's one-period
    delay); the run reads the torque applied from the state's effort and uses a period only
    when it is the torque it commanded. When :attr:`done`, :attr:`result` holds the outcome.

    """

    def __init__(self, prior: BeaterParams, params: IdentifyParams, period: float) -> None:
        self.prior = prior
        self.params = params
        self.h = period
        self._period_ns = round(period * 1e9)
        self.stage = 'pilot'
        self.result: Result | None = None
        self.log: list[str] = []
        self.impacts: list[ImpactRecord] = []
        self._stamps: list[int] = []
        self._y: list[float] = []
        self._omega: list[float] = []
        self._effort: list[float] = []
        self._shaft: list[float] = []
        self._sent: list[float] = []
        self._stage_of: list[int] = []
        self._fits: dict[str, PlantFit] = {}
        self._model = Plant.of(prior)
        p = params
        self.low = p.travel_min
        self.high = p.travel_min + p.travel_fraction * (prior.fell_position - p.travel_min)
        if not self.high > self.low:
            raise ParameterError('travel_min', f'{p.travel_min!r} rad is not behind the fell '
                                 f'{prior.fell_position!r} rad')
        span = self.high - self.low
        self._guard = (self.low - 0.5 * span, min(self.high + 0.5 * span,
                                                  0.5 * (self.high + prior.fell_position)))
        self._i = 0
        self._abort: str | None = None
        try:
            self._plan = self._excitation(self._model, p.pilot_scale, p.pilot_duration, p.seed)
        except ValueError as err:
            self._plan = np.zeros(0)
            self._abort = f'excitation too small: {err}'
        self._beatups_left = p.beatups
        self._velocities = list(np.linspace(p.beatup_velocity_min, p.beatup_velocity_max,
                                            p.beatups)) if p.beatups else []

    @property
    def done(self) -> bool:
        """True once the run has ended (:attr:`result` is set)."""
        return self.result is not None

    @property
    def samples(self) -> int:
        """States taken so far."""
        return len(self._y)

    def _excitation(self, model: Plant, scale: float, duration: float, seed: int) -> np.ndarray:
        p = self.params
        high = self.low + scale * (self.high - self.low)
        torque = scale * p.torque_fraction * self.prior.torque_limit
        # Holding the beater at the far end takes at most half the torque budget.
        reach = 0.5 * torque / model.stiffness
        if max(abs(self.low), abs(high)) > reach:
            high = min(high, reach)
            if not high > self.low + 1e-6:
                raise ValueError(
                    f'the torque budget {torque:.3g} N*m cannot move the beater away from '
                    f'travel_min {self.low:g} rad (raise torque_fraction)')
        exc = design_excitation(model, self.low, high, torque, duration, self.h,
                                v_max=p.max_velocity, j_max=p.max_jerk,
                                max_move_time=p.max_move_time, max_rest_time=p.max_rest_time,
                                seed=seed)
        return exc.torque

    def impact(self, record: ImpactRecord) -> None:
        """Record an impact (any time before the run ends)."""
        self.impacts.append(record)
        if self.stage in ('pilot', 'excitation') and self._abort is None:
            self._abort = (
                f'an impact (approach {record.velocity_before:.3g} rad/s) during the '
                f'impact-free {self.stage}: the fell lies closer than {self.high:.4g} rad; '
                f'lower travel_fraction or correct the fell_position prior')

    def update(self, stamp_ns: int, position: float, velocity: float, effort: float,
               shaft_velocity: float) -> float:
        """Take the state at ``stamp_ns`` and return the torque answering it [N·m]."""
        if self.result is not None:
            return 0.0
        self._stamps.append(int(stamp_ns))
        self._y.append(float(position))
        self._omega.append(float(velocity))
        self._effort.append(float(effort))
        self._shaft.append(float(shaft_velocity))
        self._stage_of.append(STAGES.index(self.stage))
        if self.stage in ('pilot', 'excitation') and self._abort is None:
            lo, hi = self._guard
            if not lo <= position <= hi:
                self._abort = (f'the beater left the travel guard [{lo:.4g}, {hi:.4g}] rad '
                               f'({position:.4g} rad) during the {self.stage}: the prior is '
                               f'too far from the loom; lower torque_fraction or pilot_scale')
        if self._abort is not None:
            self._finish([self._abort])
            return self._answer(0.0)
        while self._i >= len(self._plan):
            if not self._next_stage():
                return self._answer(0.0)
        u = float(self._plan[self._i])
        self._i += 1
        return self._answer(u)

    def _answer(self, u: float) -> float:
        self._sent.append(u)
        return u

    # -- stage transitions -----------------------------------------------------------

    def _data(self):
        """Arrays of the recording and the validity of each period's torque."""
        stamps = np.array(self._stamps, dtype=np.int64)
        y = np.array(self._y)
        effort = np.array(self._effort)
        n = y.size
        u = np.zeros(n)  # torque over period k: the effort the loom reports at k + 1
        u[:-1] = effort[1:]
        sent = np.array(self._sent + [math.nan] * (n - len(self._sent)))
        expected = np.full(n, math.nan)
        expected[1:] = sent[:-1]  # torque over period k: the answer to state k - 1
        # A drive that reports no effort (NaN): trust that it applied what it was sent.
        u = np.where(np.isnan(u), expected, u)
        valid = np.isclose(u, expected, rtol=1e-12, atol=1e-12)
        valid[-1] = False
        gaps = np.diff(stamps) != self._period_ns
        valid[:-1] &= ~gaps
        stage = np.array(self._stage_of)
        return stamps, y, u, valid, stage

    def _impact_periods(self, stamps: np.ndarray) -> np.ndarray:
        hit = np.zeros(stamps.size, bool)
        for rec in self.impacts:
            k = int(np.searchsorted(stamps, round(rec.time * 1e9), side='right')) - 1
            if 0 <= k < hit.size:
                hit[k] = True
        return hit

    def _fit_free(self) -> PlantFit | None:
        stamps, y, u, valid, stage = self._data()
        free = valid & np.isin(stage, [0, 1]) & ~self._impact_periods(stamps)
        segs = segments(y, u, free)
        if not segs:
            return None
        return fit_plant(segs, self.h, self._model)

    def _next_stage(self) -> bool:
        """Move on when the plan of a stage is used up; False once the run has ended."""
        p = self.params
        if self.stage == 'pilot':
            fit = self._fit_free()
            if fit is not None and not plant_refusals(
                    fit, dataclasses.replace(p, max_interval=0.5, min_span=0.0)):
                self._model = fit.plant
                self.log.append(f'pilot: J {fit.plant[0]:.5g}, c {fit.plant[1]:.4g}, K '
                                f'{fit.plant[2]:.5g}')
            else:
                self.log.append('pilot: no usable fit; the excitation is designed from the '
                                'prior')
            self.stage = 'excitation'
            try:
                self._plan = self._excitation(self._model, 1.0, p.excitation_duration,
                                              p.seed + 1)
            except ValueError as err:
                self._finish([f'excitation too small: {err}'])
                return False
            self._i = 0
            return True
        if self.stage == 'excitation':
            fit = self._fit_free()
            if fit is None:
                self._finish(['no usable impact-free data (every period lost or refused)'])
                return False
            self._fits['free'] = fit
            reasons = plant_refusals(fit, p)
            self.log.append(f'excitation: J {fit.plant[0]:.6g}, c {fit.plant[1]:.5g}, K '
                            f'{fit.plant[2]:.6g}')
            if reasons:
                self._finish(reasons)
                return False
            self._model = fit.plant
            self.stage = 'beatups'
        if self.stage == 'beatups':
            if self._velocities:
                v = float(self._velocities.pop(0))
                self._plan = self._beatup_plan(v)
                self._i = 0
                return True
            self.stage = 'tail'
            self._plan = np.zeros(max(1, round(p.tail_time / self.h)))
            self._i = 0
            return True
        if self.stage == 'tail':
            self._finish([])
            return False
        return False

    def _beatup_plan(self, velocity: float) -> np.ndarray:
        """Plan a beat-up from the state the beater will have at the next sample."""
        p = self.params
        model = self._model
        y, w = self._y[-1] - self._fits['free'].offset, self._omega[-1]
        held = self._sent[-1] if self._sent else 0.0  # applied over the coming period
        p11, p12, p21, p22, g1, g2 = transition(*model, self.h)
        start = (p11 * y + p12 * w + g1 * held, p21 * y + p22 * w + g2 * held)
        cruise_to = max(self.prior.max_displacement, self.high + 1e-3)
        return _beatup(model, start, self.low, self.high, cruise_to, velocity,
                       p.torque_fraction * self.prior.torque_limit, p.beatup_rest, self.h,
                       p.max_velocity, p.max_jerk)

    def _finish(self, reasons: list[str]) -> None:
        """Fit the fell and the impact law, and set :attr:`result`."""
        self.stage = 'done'
        p = self.params
        fit = self._fits.get('free')
        refusals = list(reasons)
        notes: list[str] = []
        fell = law = None
        beater = None
        if fit is not None and not refusals:
            stamps, y, u, valid, stage = self._data()
            if p.beatups:
                fell = estimate_fell(fit.plant, fit.offset, self.h, stamps, y, u, valid,
                                     self.impacts)
                if fell is None or fell.impacts < p.min_impacts:
                    got = 0 if fell is None else fell.impacts
                    refusals.append(f'fell not found: {got} usable impact(s) < min_impacts '
                                    f'{p.min_impacts} (did the beat-ups reach the fell before '
                                    f'max_displacement {self.prior.max_displacement:g} rad?)')
            fell_position = fell.position if fell is not None else self.prior.fell_position
            if not refusals and not (self.high < fell_position
                                     <= self.prior.max_displacement):
                refusals.append(f'fell_position {fell_position:.5g} rad outside '
                                f'({self.high:.4g}, max_displacement '
                                f'{self.prior.max_displacement:g}] rad')
            if not refusals:
                J, c, K = fit.plant
                share = self.prior.shaft_inertia / self.prior.inertia
                try:
                    beater = dataclasses.replace(
                        self.prior, shaft_inertia=J * share, beater_inertia=J * (1 - share),
                        damping=c, shaft_stiffness=K, fell_position=fell_position)
                except ParameterError as err:
                    refusals.append(f'identified values out of range: {err}')
            if beater is not None and p.beatups:
                speed = float(np.median(self._shaft)) if self._shaft else 0.0
                law = fit_impact_law(self.impacts, beater, speed)
                if law is None:
                    refusals.append('no impacts for the impact law')
                elif law.relative[law.model] > p.law_tolerance:
                    refusals.append(
                        f'no impact law fits: best ({law.model}) leaves '
                        f'{100 * law.relative[law.model]:.3g} % RMS of the velocity after '
                        f'impact > law_tolerance {100 * p.law_tolerance:g} %')
                elif law.model == 'newton':
                    beater = dataclasses.replace(
                        beater, impact_model='newton',
                        restitution=min(max(law.restitution, 0.0), 1.0))
                else:
                    beater = dataclasses.replace(beater, impact_model='paper')
                    if law.model == 'paper' and abs(law.jump_ratio - 1.0) > 0.05:
                        notes.append(f'the measured jumps are {law.jump_ratio:.3g} x the paper '
                                     f'law for this geometry')
            if not p.beatups:
                notes.append('beatups = 0: fell_position and the impact law are the prior\'s')
        self.result = Result(fit, fell, law, None if refusals else beater, tuple(refusals),
                             tuple(notes))


def simulate(plant: BeaterParams, prior: BeaterParams, params: IdentifyParams,
             shaft: ShaftParams | None = None, *, state_rate: float = 1000.0,
             substeps: int = 2, encoder_counts: int = 0, velocity_noise: float = 0.0,
             seed: int = 0, report_effort: bool = True,
             max_periods: int = 10**6) -> Commissioning:
    """Run a commissioning against the model of ``plant``, as a lockstep loom would.

    Same timing as ``loom_sim`` in lockstep: state k is sensed (:class:`beatup_sim.sensor.
    Sensor`), answered, and the loom steps k -> k + 1 with the answer to state k - 1
    (``substeps`` model steps a period); ``report_effort=False`` reports the effort as NaN,
    as a drive without torque feedback does. Returns the finished run.
    """
    from beatup_sim.model import LoomModel
    from beatup_sim.sensor import Sensor

    shaft = shaft or ShaftParams()
    h = 1.0 / state_rate
    model = LoomModel(plant, shaft, h / substeps)
    sensor = Sensor(encoder_counts, velocity_noise, seed)
    run = Commissioning(prior, params, h)
    held = 0.0
    for k in range(max_periods):
        torque = run.update(k * round(h * 1e9), sensor.position(model.theta),
                            sensor.velocity(model.omega),
                            model.applied_torque if report_effort else math.nan,
                            model.shaft.speed)
        if run.done:
            break
        for _ in range(substeps):
            for rec in model.step(held):
                run.impact(rec)
        held = torque
    return run
