"""Stability of the beat-up: the pick-to-pick (Poincaré) map, its periodic orbit and multipliers.

The loom is a periodically driven impact oscillator: the DRRD reference and the feedforward
are locked to the main shaft, so the closed loop repeats every pick. Its stroboscopic map
at a fixed shaft phase, the **pick map** ``z[n+1] = F(z[n])``, sends the state at the start
of pick n to the state at the start of pick n + 1. A 1-pick periodic orbit is a fixed point
``z* = F(z*)``; it is stable when every eigenvalue (Floquet **multiplier**) of the Jacobian
``DF(z*)`` lies inside the unit circle, and stability is lost when one leaves it: through
-1 (period doubling), through +1 (fold), as a complex pair (Neimark-Sacker), or at a
grazing impact, where the map itself stops being smooth.

The section and the map's state
-------------------------------
The section is shaft phase 0, the start of a pick: the control instant ``stamp = 0`` of a
pick that lasts exactly ``periods`` control periods (loom speed ``60 · control_rate /
periods`` ppm), so that the sampled-data loop is exactly periodic; at other speeds the
1 kHz sampling slides against the shaft and no exact pick map exists. Phase 0 lies in the
dwell: the reference is at rest at ``back_position``, no impact is pending, and the
generator's schedule is a function of the shaft phase only (it waits for the rise of the
pick that begins; a re-planned reference has rejoined the nominal or come to rest by the end
of the return window). The map's state is therefore

- ``feedforward_only`` and ``off``: the beater ``(θ, θ')`` (the torque is a function of
  time only);
- ``closed_loop``: ``(θ, θ', θ̂⁻, θ̂'⁻, I, v)``: the beater, the estimator's prior (its
  prediction of this state), the integral term and the delay state (the feedback part of the
  torque being applied); the torque being applied is ``u_ff + v`` with the dwell's
  feedforward ``u_ff = K · back_position``.

One discrete state remains: after an impact the re-plan searches for the earliest instant
at which it can rejoin the nominal, starting from the join found at the previous pick
(:meth:`beatup_control.profile.DrrdGenerator.replan`). That join is carried as the map's
``hint``; near an orbit it is constant, and the map is smooth within it.

The map is evaluated with the project's own objects, stepped exactly as
:func:`beatup_control.offline.run` steps them (:class:`PickMap`), and for many parameter sets
at once on numpy arrays: the open loop by :func:`feedforward_batch_map`, the closed loop by
:class:`beatup_control.batch.BatchPickMap` (the batch mode's loop re-armed at the section,
bit for bit :class:`PickMap`), with Newton for all cells together in :func:`batch_orbits`
and :func:`closed_loop_batch_orbits`.

This module imports nothing from ROS.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
import math

import numpy as np

from beatup_common.schema import replace
from beatup_control.batch import BatchPickMap
from beatup_control.controller import BeatupController
from beatup_control.law import held_feedforward
from beatup_control.offline import model_substeps
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_sim.model import BeaterParams, ImpactRecord, LoomModel, ShaftParams, transition

__all__ = [
    'PickMap', 'Pick', 'Orbit', 'periods_per_pick', 'section_ppm', 'jacobian', 'step_study',
    'newton', 'find_orbit', 'continuation', 'classify', 'feedforward_torques',
    'feedforward_batch_map', 'iterate_batch', 'batch_orbits', 'closed_loop_batch_orbits',
    'attractor', 'converges', 'branch_end', 'analyse', 'STATE_NAMES', 'STATE_SCALES',
    'GRAZING_VELOCITY', 'GRAZING_GAP',
]

#: Names of the map's state components, by mode.
STATE_NAMES = {
    'off': ('theta', 'omega'),
    'feedforward_only': ('theta', 'omega'),
    'closed_loop': ('theta', 'omega', 'prior_theta', 'prior_omega', 'integral', 'feedback'),
}
#: Typical size of each component (rad, rad/s, N·m): the finite-difference steps scale by it.
STATE_SCALES = {
    'off': (0.01, 0.1),
    'feedforward_only': (0.01, 0.1),
    'closed_loop': (0.01, 0.1, 0.01, 0.1, 0.1, 0.1),
}


def periods_per_pick(picks_per_minute: float, control_rate: float = 1000.0) -> int:
    """Return the control periods of one pick; raise ValueError unless it is a whole number."""
    m = round(60.0 * control_rate / picks_per_minute)
    if m < 1 or abs(m - 60.0 * control_rate / picks_per_minute) > 1e-9 * m:
        raise ValueError(
            f'{picks_per_minute!r} ppm is not a whole number of control periods a pick at '
            f'{control_rate!r} Hz; the pick map needs 60 * control_rate / ppm integer '
            f'(e.g. {60.0 * control_rate / max(1, m):.6g} ppm)')
    return m


def section_ppm(periods: int, control_rate: float = 1000.0) -> float:
    """Return the loom speed [ppm] of a pick ``periods`` control periods long."""
    return 60.0 * control_rate / periods


@dataclasses.dataclass(frozen=True)
class Pick:
    """One evaluation of the pick map."""

    state: np.ndarray
    """The state at the start of the next pick."""
    impacts: list[ImpactRecord]
    """The impacts of the pick (times from the start of the pick)."""
    hint: tuple[float, float]
    """The generator's join hint after the pick (the map's discrete state)."""
    clean: bool
    """False when an impact fell in the last period before the section (its record would be
    pending there: the section is not in the dwell for this state)."""
    peak_theta: float
    """Largest beater angle at the control instants of the pick [rad]."""
    min_gap: float = math.inf
    """Closest approach to the fell of a free flight (a local maximum of θ between model
    steps without impact) [rad]; inf when not traced (``trace=False``) or none."""

    @property
    def impact_velocity(self) -> float:
        """Approach velocity of the first impact of the pick [rad/s]; NaN if none."""
        return self.impacts[0].velocity_before if self.impacts else math.nan


class PickMap:
    """The pick map of one loom: ``F(z)`` from the start of one pick to the start of the next.

    Parameters
    ----------
    beater, profile, feedback : BeaterParams, ProfileParams, FeedbackParams
        The loom and its controller; ``feedback.mode`` is the mode of the map.
    periods : int
        Control periods a pick (the loom speed is ``60 · control_rate / periods`` ppm).
    sim_rate : float
        Model step rate [Hz], as in :func:`beatup_control.offline.run`.

    Notes
    -----
    One model and one controller are built once and re-armed for every evaluation: the
    model at time 0 with shaft angle 0, the controller running, its generator waiting for
    pick 0 from rest at ``back_position`` with the given join hint, its law holding the
    state ``z``. The loop is :func:`beatup_control.offline.run`'s (impact records before the
    state that follows them, one period of transport delay), so iterating the map from the
    zero state is the offline run pick by pick (tests/test_stability.py).

    """

    def __init__(self, beater: BeaterParams | None = None, profile: ProfileParams | None = None,
                 feedback: FeedbackParams | None = None, periods: int = 200,
                 sim_rate: float = 2000.0) -> None:
        self.beater = beater or BeaterParams()
        self.profile = profile or ProfileParams()
        self.feedback = feedback or FeedbackParams()
        self.periods = int(periods)
        self.mode = self.feedback.mode
        self.dim = len(STATE_NAMES[self.mode])
        self.scales = np.array(STATE_SCALES[self.mode])
        self.shaft = ShaftParams(picks_per_minute=section_ppm(self.periods,
                                                              self.feedback.control_rate))
        T = self.feedback.period
        self._substeps = model_substeps(sim_rate, self.feedback)
        self.model = LoomModel(self.beater, self.shaft, T / self._substeps)
        # The map of the controller as designed: the model learning (an adaptive state of its
        # own, outside the map's state) is off, as in the batch mode.
        self.controller = BeatupController(self.beater, self.profile, self.feedback,
                                           shaft_speed=self.shaft.speed,
                                           learning=LearningParams(learning=False))
        b = self.profile.back_position
        J, c, K = self.beater.inertia, self.beater.damping, self.beater.shaft_stiffness
        #: The feedforward of the dwell (the torque fed forward at the section).
        self.dwell_feedforward = held_feedforward(J, c, K, T, b, 0.0, b, b, 0.0)

    def _flight_top(self, theta: float, omega: float, torque: float) -> float:
        """Return the highest angle of a free flight from (θ, θ' > 0) within one model step."""
        b = self.beater
        u = max(-b.torque_limit, min(b.torque_limit, torque))
        lo, hi = 0.0, self.model.dt
        for _ in range(40):  # θ'(t) = 0 by bisection
            mid = 0.5 * (lo + hi)
            tr = transition(b.inertia, b.damping, b.shaft_stiffness, mid)
            if tr.p21 * theta + tr.p22 * omega + tr.g2 * u > 0.0:
                lo = mid
            else:
                hi = mid
        tr = transition(b.inertia, b.damping, b.shaft_stiffness, hi)
        return tr.p11 * theta + tr.p12 * omega + tr.g1 * u

    @property
    def picks_per_minute(self) -> float:
        """Loom speed [ppm]."""
        return self.shaft.picks_per_minute

    def zero_state(self) -> np.ndarray:
        """Return the state of a loom at rest at ``back_position`` as :func:`offline.run`."""
        z = np.zeros(self.dim)
        z[0] = self.profile.back_position
        if self.dim == 6:
            z[2] = z[0]
        return z

    def _arm(self, z: np.ndarray, hint: tuple[float, float]) -> float:
        m, ctrl = self.model, self.controller
        m.theta, m.omega = float(z[0]), float(z[1])
        m.time = 0.0
        m.shaft.angle = 0.0
        m.applied_torque = 0.0
        ctrl._impacts.clear()
        ctrl._last_replan = -math.inf
        ctrl._cache = (-1, math.nan, (0.0, 0.0, 0.0), math.nan, (0.0, 0.0, 0.0))
        ctrl._start_requested = ctrl._stop_requested = False
        ctrl._state = 'running'
        gen = ctrl.generator
        gen.start(self.profile.back_position)
        gen._join_hint = tuple(hint)
        law = ctrl._law
        law.mode = self.mode
        law._started = True
        law._old = law._pending = None
        if self.mode == 'closed_loop':
            law.prior_theta, law.prior_omega = float(z[2]), float(z[3])
            law.integral, law.feedback_prev = float(z[4]), float(z[5])
            law.applied = self.dwell_feedforward + float(z[5])
        else:
            # the prior is the model's prediction, without influence on the command
            law.prior_theta, law.prior_omega = float(z[0]), float(z[1])
            law.integral = law.feedback_prev = 0.0
            law.applied = self.dwell_feedforward if self.mode == 'feedforward_only' else 0.0
        law.innovation = 0.0
        return law.applied

    def __call__(self, z: Sequence[float], hint: tuple[float, float] = (0.0, 0.0),
                 torques: list[float] | None = None, trace: bool = False,
                 fell: float | None = None) -> Pick:
        """Return the pick from state ``z`` with the join hint ``hint``.

        ``torques``, when given, receives the torque applied over each period; ``trace``
        finds the closest approach of a free flight to the fell (:attr:`Pick.min_gap`);
        ``fell`` [rad] moves the cloth fell of the model for this pick only (a stochastic
        beat-up: the controller keeps the nominal one).
        """
        z = np.asarray(z, dtype=float)
        if z.shape != (self.dim,):
            raise ValueError(f'a {self.mode} state has {self.dim} components, not {z.shape}')
        held = self._arm(z, hint)
        want = self.beater.fell_position if fell is None else float(fell)
        if self.model._fell != want:
            self.model._set_beater(replace(self.beater, fell_position=want))
        model, ctrl = self.model, self.controller
        update, on_impact, step, shaft = ctrl.update, ctrl.on_impact, model.step, model.shaft
        rate = self.feedback.control_rate
        steps = range(self._substeps)
        pending: list[ImpactRecord] = []
        impacts: list[ImpactRecord] = []
        peak = -math.inf
        gap = math.inf
        fell = want
        th0, om0 = model.theta, model.omega
        for k in range(self.periods):
            stamp = k / rate
            if pending:
                for record in pending:
                    on_impact(record)
                pending = []
            theta = model.theta
            peak = theta if theta > peak else peak
            cmd = update(stamp, theta, model.omega, shaft.angle, shaft.speed)
            if torques is not None:
                torques.append(held)
            for _ in steps:
                records = step(held)
                if records:
                    pending.extend(records)
                    impacts.extend(records)
                if trace:
                    om1 = model.omega
                    if not records and om0 > 0.0 >= om1:
                        gap = min(gap, fell - self._flight_top(th0, om0, held))
                    th0, om0 = model.theta, om1
            held = cmd[0]
        law = ctrl._law
        if self.mode == 'closed_loop':
            out = (model.theta, model.omega, law.prior_theta, law.prior_omega, law.integral,
                   law.feedback_prev)
        else:
            out = (model.theta, model.omega)
        return Pick(np.array(out), impacts, tuple(ctrl.generator._join_hint), not pending,
                    peak, gap)

    def function(self, hint: tuple[float, float] = (0.0, 0.0)
                 ) -> Callable[[np.ndarray], np.ndarray]:
        """Return ``z -> F(z)`` at a fixed join hint (for :func:`jacobian`, :func:`newton`)."""
        return lambda z: self(z, hint).state


# -- generic fixed-point machinery ------------------------------------------------------


def jacobian(f: Callable[[np.ndarray], np.ndarray], z: np.ndarray, steps: np.ndarray,
             central: bool = True, fz: np.ndarray | None = None) -> np.ndarray:
    """Return the finite-difference Jacobian of ``f`` at ``z``, step ``steps[i]`` in ``z[i]``."""
    z = np.asarray(z, dtype=float)
    n = z.size
    if not central and fz is None:
        fz = f(z)
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = steps[i]
        if central:
            cols.append((f(z + e) - f(z - e)) / (2.0 * steps[i]))
        else:
            cols.append((f(z + e) - fz) / steps[i])
    return np.column_stack(cols)


def step_study(f: Callable[[np.ndarray], np.ndarray], z: np.ndarray, scales: np.ndarray,
               relative: Sequence[float] = (1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7)
               ) -> list[dict]:
    """Return, per relative step, the central-difference spectral radius and multipliers.

    Step ``h · scales[i]`` in component i. Where the map is smooth the multipliers agree over
    several decades of h (truncation error O(h²) above, rounding error O(ε/h) below); a map
    with a jump (an impact moving across a control instant, a re-plan choosing another join)
    shows it as a radius growing like 1/h.
    """
    out = []
    for h in relative:
        jac = jacobian(f, z, h * np.asarray(scales, dtype=float))
        mu = np.linalg.eigvals(jac)
        out.append({'step': h, 'spectral_radius': float(np.max(np.abs(mu))),
                    'multipliers': _pairs(mu)})
    return out


def _pairs(mu: np.ndarray) -> list[list[float]]:
    order = np.argsort(-np.abs(mu), kind='stable')
    return [[float(mu[i].real), float(mu[i].imag)] for i in order]


def newton(f: Callable[[np.ndarray], np.ndarray], z0: np.ndarray, steps: np.ndarray,
           tol: float = 1e-11, max_iter: int = 12) -> tuple[np.ndarray, np.ndarray, int]:
    """Return ``(z*, DF(z*), iterations)`` with ``f(z*) = z*`` by Newton's method.

    Each iteration solves ``(DF - I) δ = -(F(z) - z)`` with the central-difference Jacobian.
    Raises ValueError when it does not converge (no 1-pick orbit near ``z0``).
    """
    z = np.asarray(z0, dtype=float).copy()
    n = z.size
    scale = np.maximum(np.asarray(steps, dtype=float) * 1e4, 1e-12)
    for it in range(1, max_iter + 1):
        jac = jacobian(f, z, steps)
        r = f(z) - z
        try:
            dz = np.linalg.solve(jac - np.eye(n), -r)
        except np.linalg.LinAlgError as exc:
            raise ValueError(f'singular Newton step at iteration {it}') from exc
        z = z + dz
        if not np.all(np.isfinite(z)):
            raise ValueError('Newton diverged')
        if np.max(np.abs(dz) / scale) < tol * 1e4 and np.max(np.abs(r) / scale) < 1e-6:
            return z, jacobian(f, z, steps), it
    raise ValueError(f'Newton did not converge in {max_iter} iterations '
                     f'(last residual {np.max(np.abs(r)):.3g})')


# -- the loom's orbit --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Orbit:
    """A 1-pick periodic orbit of the loom and its stability."""

    picks_per_minute: float
    mode: str
    state: np.ndarray
    """The fixed point z* (see :data:`STATE_NAMES`)."""
    jacobian: np.ndarray
    multipliers: np.ndarray
    """Eigenvalues of the Jacobian, largest modulus first."""
    pick: Pick
    """The pick from z*."""
    hint: tuple[float, float]
    residual: float
    """``max |F(z*) - z*|``."""
    iterations: int

    @property
    def spectral_radius(self) -> float:
        """Largest modulus of the multipliers."""
        return float(np.max(np.abs(self.multipliers)))

    @property
    def stable(self) -> bool:
        """True when every multiplier lies inside the unit circle."""
        return self.spectral_radius < 1.0

    @property
    def impact_velocity(self) -> float:
        """Approach velocity of the orbit's impact [rad/s] (NaN: the orbit has none)."""
        return self.pick.impact_velocity

    def loss(self) -> str:
        """How stability is (or would be) lost, see :func:`classify`."""
        return classify(self.multipliers, self.pick)

    def as_dict(self) -> dict:
        """Return the JSON summary of ``beatup_stability``."""
        return {'picks_per_minute': self.picks_per_minute, 'mode': self.mode,
                'spectral_radius': self.spectral_radius,
                'multipliers': _pairs(self.multipliers), 'stable': self.stable,
                'orbit_impact_velocity': _finite(self.impact_velocity),
                'impacts_per_pick': len(self.pick.impacts), 'loss': self.loss(),
                'closest_free_approach': _finite(self.pick.min_gap),
                'state': dict(zip(STATE_NAMES[self.mode], map(float, self.state))),
                'residual': self.residual, 'newton_iterations': self.iterations}


def _finite(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


#: An impact slower than this [rad/s], or an approach closer than this to the fell without
#: impact [rad], counts as grazing.
GRAZING_VELOCITY = 0.05
GRAZING_GAP = 1e-3


def classify(multipliers: np.ndarray, pick: Pick | None = None) -> str:
    """Return how stability is lost (unstable orbit) or would be lost (stable orbit).

    The dominant multiplier decides: real beyond -1, period doubling; real beyond +1, a
    fold; a complex pair, Neimark-Sacker. A grazing orbit (an impact at less than
    :data:`GRAZING_VELOCITY` or a flight within :data:`GRAZING_GAP` of the fell) is named
    first: there the map is not smooth and the multipliers do not decide alone.
    """
    mu = np.asarray(multipliers)
    i = int(np.argmax(np.abs(mu)))
    d = mu[i]
    rho = abs(d)
    if abs(d.imag) > 1e-9 * max(1.0, rho):
        kind = f'complex pair |mu| = {rho:.4g} (Neimark-Sacker'
    elif d.real < 0:
        kind = f'real multiplier {d.real:.4g} (period doubling through -1'
    else:
        kind = f'real multiplier {d.real:.4g} (fold through +1'
    kind += ')' if rho >= 1.0 else ', if it reached the unit circle)'
    graze = ''
    if pick is not None:
        v = pick.impact_velocity
        if pick.impacts and abs(v) < GRAZING_VELOCITY:
            graze = f'grazing impact ({v:.3g} rad/s); '
        elif pick.min_gap < GRAZING_GAP:
            graze = (f'grazing: a free flight comes within {1e3 * pick.min_gap:.3g} mrad of the '
                     f'fell; ')
    if rho < 1.0:
        return f'none (stable; {graze}dominant {kind})'
    return f'{graze}{kind}'


def find_orbit(pick_map: PickMap, z0: np.ndarray | None = None, transient: int = 20,
               hint: tuple[float, float] = (0.0, 0.0), rel_step: float = 1e-5,
               max_iter: int = 12) -> Orbit:
    """Return the 1-pick orbit of ``pick_map`` near ``z0`` (default: ``transient`` picks on).

    The map is iterated ``transient`` times from ``z0`` (the zero state of
    :func:`beatup_control.offline.run` by default), then Newton's method is run at the join
    hint reached; the hint is updated after each Newton iteration until it is a fixed point
    too. Raises ValueError when Newton does not converge.
    """
    z = pick_map.zero_state() if z0 is None else np.asarray(z0, dtype=float)
    for _ in range(transient):
        p = pick_map(z, hint)
        z, hint = p.state, p.hint
    steps = rel_step * pick_map.scales
    total = 0
    for _ in range(4):
        zs, jac, it = newton(pick_map.function(hint), z, steps, max_iter=max_iter)
        total += it
        p = pick_map(zs, hint)
        z = zs
        if p.hint == hint:
            break
        hint = p.hint
    p = pick_map(zs, hint, trace=True)
    mu = np.linalg.eigvals(jac)
    mu = mu[np.argsort(-np.abs(mu), kind='stable')]
    return Orbit(pick_map.picks_per_minute, pick_map.mode, zs, jac, mu, p, hint,
                 float(np.max(np.abs(p.state - zs))), total)


def continuation(beater: BeaterParams, profile: ProfileParams, feedback: FeedbackParams,
                 periods: Sequence[int], transient: int = 20,
                 progress: Callable[[int, int], None] | None = None
                 ) -> list[Orbit | None]:
    """Follow the 1-pick orbit along ``periods`` (loom speeds), each started from the last.

    None where no orbit was found (Newton failed from the last orbit and from a fresh
    transient).
    """
    out: list[Orbit | None] = []
    last: Orbit | None = None
    for i, m in enumerate(periods):
        pm = PickMap(beater, profile, feedback, int(m))
        orbit = None
        if last is not None:
            try:
                orbit = find_orbit(pm, last.state, transient=0, hint=last.hint)
            except ValueError:
                orbit = None
        if orbit is None:
            try:
                orbit = find_orbit(pm, transient=transient)
            except ValueError:
                orbit = None
        out.append(orbit)
        last = orbit if orbit is not None else last
        if progress is not None:
            progress(i + 1, len(periods))
    return out


# -- the open loop on arrays -------------------------------------------------------------


def feedforward_torques(beater: BeaterParams, profile: ProfileParams,
                        feedback: FeedbackParams, periods: int) -> np.ndarray:
    """Return the torque applied over each period of a pick in ``feedforward_only``.

    The open-loop command is a function of time only (no re-plan, no feedback), so one pick
    of :class:`PickMap` from any state gives it for every state.
    """
    fb = replace(feedback, mode='feedforward_only')
    pm = PickMap(beater, profile, fb, periods)
    torques: list[float] = []
    pm(pm.zero_state(), torques=torques)
    return np.array(torques)


def feedforward_batch_map(beaters: Sequence[BeaterParams], periods: Sequence[int],
                          torques: Sequence[np.ndarray], theta: np.ndarray, omega: np.ndarray,
                          picks: int = 1, sim_rate: float = 2000.0,
                          control_rate: float = 1000.0, fells: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Apply the open-loop pick map ``picks`` times to N looms at once.

    Parameters
    ----------
    beaters, periods, torques
        Per loom: the beater, the control periods of its pick and the torque of each period
        (:func:`feedforward_torques`).
    theta, omega : ndarray
        (N,) initial states at the section.
    picks : int
        Picks to run.
    sim_rate, control_rate : float
        Model step rate and control rate [Hz] (the torques are held over control periods).
    fells : ndarray, optional
        (picks, N) fell position of each pick [rad] (a stochastic beat-up); default: each
        beater's own.

    Returns
    -------
    theta, omega : ndarray
        (picks + 1, N) the state at each section.
    impact_velocity : ndarray
        (picks, N) approach velocity of the first impact of each pick (NaN: none).

    The beater is stepped as in :class:`beatup_sim.model.LoomModel` (exact ZOH transition);
    a sub-step that would cross the fell is handed to the loom's own model, so the crossing
    and the impact law are the model's code (as :mod:`beatup_control.batch` does).

    """
    n = len(beaters)
    substeps = round(sim_rate / control_rate)
    dt = 1.0 / control_rate / substeps
    models = [LoomModel(b, ShaftParams(picks_per_minute=section_ppm(m, control_rate)), dt)
              for b, m in zip(beaters, periods)]
    tr = np.array([m._step for m in models]).T  # (6, N)
    p11, p12, p21, p22, g1, g2 = tr
    per = np.asarray(periods, dtype=np.int64)
    mmax = int(per.max())
    u = np.zeros((n, mmax))
    for i, t in enumerate(torques):
        u[i, :per[i]] = np.clip(t, -beaters[i].torque_limit, beaters[i].torque_limit)
    base_fell = np.array([b.fell_position for b in beaters])
    th = np.array(theta, dtype=float).copy()
    om = np.array(omega, dtype=float).copy()
    out_t = np.empty((picks + 1, n))
    out_w = np.empty((picks + 1, n))
    vel = np.full((picks, n), np.nan)
    out_t[0], out_w[0] = th, om
    for pick in range(picks):
        fell = base_fell if fells is None else np.asarray(fells[pick], dtype=float)
        if fells is not None:
            for i, m in enumerate(models):
                if m._fell != fell[i]:
                    m._set_beater(replace(m.beater, fell_position=float(fell[i])))
        for k in range(mmax):
            active = k < per
            uk = u[:, k]
            for _ in range(substeps):
                th1 = p11 * th + p12 * om + g1 * uk
                om1 = p21 * th + p22 * om + g2 * uk
                cross = (th1 > fell) & active
                if cross.any():
                    for i in np.nonzero(cross)[0]:
                        m = models[i]
                        m.theta, m.omega = float(th[i]), float(om[i])
                        records = m._advance_beater(float(uk[i]), dt)
                        th1[i], om1[i] = m.theta, m.omega
                        if records and math.isnan(vel[pick, i]):
                            vel[pick, i] = records[0].velocity_before
                th = np.where(active, th1, th)
                om = np.where(active, om1, om)
        out_t[pick + 1], out_w[pick + 1] = th, om
    return out_t, out_w, vel


def iterate_batch(beaters: Sequence[BeaterParams], periods: Sequence[int],
                  torques: Sequence[np.ndarray], z: np.ndarray, picks: int = 1
                  ) -> np.ndarray:
    """Return ``F^picks(z)`` of the open loop for N looms, ``z`` of shape (N, 2)."""
    t, w, _ = feedforward_batch_map(beaters, periods, torques, z[:, 0], z[:, 1], picks)
    return np.column_stack([t[-1], w[-1]])


def batch_orbits(beaters: Sequence[BeaterParams], periods: Sequence[int],
                 torques: Sequence[np.ndarray], z0: np.ndarray, rel_step: float = 1e-5,
                 iterations: int = 8) -> dict[str, np.ndarray]:
    """Newton for the open-loop 1-pick orbits of N looms at once (2-D state).

    Each iteration evaluates the map at ``z`` and at ``z ± h e_i`` for all looms in one
    batch (5 N looms). Returns the states, spectral radii, multipliers (N, 2) complex,
    impact velocities and residuals; a loom whose Newton did not converge has NaN radius.
    """
    n = len(beaters)
    scales = np.array(STATE_SCALES['feedforward_only'])
    h = rel_step * scales
    z = np.array(z0, dtype=float).copy()
    shifts = np.array([[0, 0], [h[0], 0], [-h[0], 0], [0, h[1]], [0, -h[1]]])
    rep_b = [b for b in beaters for _ in range(5)]
    rep_m = [m for m in periods for _ in range(5)]
    rep_u = [t for t in torques for _ in range(5)]
    jac = np.full((n, 2, 2), np.nan)
    for _ in range(iterations + 1):
        zz = (z[:, None, :] + shifts[None]).reshape(-1, 2)
        f = iterate_batch(rep_b, rep_m, rep_u, zz).reshape(n, 5, 2)
        jac[:, :, 0] = (f[:, 1] - f[:, 2]) / (2 * h[0])
        jac[:, :, 1] = (f[:, 3] - f[:, 4]) / (2 * h[1])
        r = f[:, 0] - z
        a = jac - np.eye(2)[None]
        det = a[:, 0, 0] * a[:, 1, 1] - a[:, 0, 1] * a[:, 1, 0]
        dz0 = -(a[:, 1, 1] * r[:, 0] - a[:, 0, 1] * r[:, 1]) / det
        dz1 = -(-a[:, 1, 0] * r[:, 0] + a[:, 0, 0] * r[:, 1]) / det
        z = z + np.column_stack([dz0, dz1])
    t, w, vel = feedforward_batch_map(beaters, periods, torques, z[:, 0], z[:, 1])
    residual = np.hypot(t[-1] - z[:, 0], (w[-1] - z[:, 1]) * scales[0] / scales[1])
    mu = np.linalg.eigvals(jac)
    rho = np.max(np.abs(mu), axis=1)
    ok = np.isfinite(residual) & (residual < 1e-8)
    rho = np.where(ok, rho, np.nan)
    return {'state': z, 'spectral_radius': rho, 'multipliers': mu,
            'impact_velocity': vel[0], 'residual': residual}


# -- the closed loop on arrays -----------------------------------------------------------


def closed_loop_batch_orbits(beaters: Sequence[BeaterParams], periods: Sequence[int],
                             profile: ProfileParams | None = None,
                             feedback: FeedbackParams | None = None, transient: int = 4,
                             rel_step: float = 1e-5, max_iter: int = 12, hint_rounds: int = 4,
                             sim_rate: float = 2000.0, check: bool = True,
                             progress: Callable[[str], None] | None = None
                             ) -> dict[str, np.ndarray]:
    """Newton for the closed-loop 1-pick orbits of N cells at once (6-D state).

    The steps of :func:`find_orbit` on :class:`PickMap`, for every cell together on the
    numpy batch (:class:`beatup_control.batch.BatchPickMap`, 13 looms a cell): ``transient``
    picks from the zero state, then Newton's method at the join hint reached, each iteration
    one batch of the state and its 12 central-difference neighbours (relative step
    ``rel_step`` of :data:`STATE_SCALES`) for every cell still iterating; once a cell has
    converged, the batch at its fixed point gives the Jacobian and the pick, and the hint
    is checked (a changed hint restarts Newton there, up to ``hint_rounds`` times).

    Returns arrays over the cells: ``state`` (N, 6), ``spectral_radius``, ``multipliers``
    (N, 6) complex (largest modulus first), ``jacobian`` (N, 6, 6), ``impact_velocity``,
    ``impacts`` (per pick), ``residual``, ``iterations``, ``hint`` (N, 2) and ``clean``; a
    cell whose Newton did not converge has NaN radius and state. ``check``: see
    :class:`~beatup_control.batch.BatchPickMap`; ``progress`` receives a line per batch.
    """
    profile = profile or ProfileParams()
    feedback = feedback or FeedbackParams()
    n = len(beaters)
    dim = 6
    scales = np.array(STATE_SCALES['closed_loop'])
    h = rel_step * scales
    shifts = np.zeros((2 * dim + 1, dim))
    for i in range(dim):
        shifts[2 * i + 1, i] = h[i]
        shifts[2 * i + 2, i] = -h[i]
    copies = shifts.shape[0]
    bm = BatchPickMap(beaters, periods, [profile] * n, [feedback] * n, copies=copies,
                      sim_rate=sim_rate, check=check)
    z = np.zeros((n, dim))
    z[:, 0] = z[:, 2] = profile.back_position  # PickMap.zero_state
    hint = [(0.0, 0.0)] * n
    centre = np.arange(n) * copies
    for _ in range(transient):
        r = bm(z, hint, centre)
        z, hint = r.state, list(r.hints)
    # Newton, all cells in step: 'iterating' (it: Newton iterations at this hint) or
    # 'final' (converged: the next batch is at the fixed point) until 'done' or failed.
    it = np.zeros(n, dtype=np.int64)
    total = np.zeros(n, dtype=np.int64)
    rounds = np.zeros(n, dtype=np.int64)
    final = np.zeros(n, bool)
    finished = np.zeros(n, bool)
    failed = np.zeros(n, bool)
    jac_out = np.full((n, dim, dim), np.nan)
    state = np.full((n, dim), np.nan)
    vel = np.full(n, np.nan)
    count = np.zeros(n, dtype=np.int64)
    residual = np.full(n, np.nan)
    clean = np.zeros(n, bool)
    hint_out = np.full((n, 2), np.nan)
    scale = np.maximum(h * 1e4, 1e-12)
    eye = np.eye(dim)
    while True:
        cells = np.nonzero(~finished & ~failed)[0]
        if cells.size == 0:
            break
        if progress is not None:
            progress(f'{cells.size} cells, {cells.size * copies} looms')
        looms = (cells[:, None] * copies + np.arange(copies)[None]).ravel()
        zz = (z[cells][:, None, :] + shifts[None]).reshape(-1, dim)
        r = bm(zz, [hint[i] for i in cells for _ in range(copies)], looms)
        f = r.state.reshape(cells.size, copies, dim)
        # jacobian(): column i is (F(z + h e_i) - F(z - h e_i)) / (2 h_i)
        jac = np.stack([(f[:, 2 * i + 1] - f[:, 2 * i + 2]) / (2.0 * h[i])
                        for i in range(dim)], axis=2)
        fz = f[:, 0]
        for a, i in enumerate(cells):
            if not final[i]:
                continue
            # the batch at the fixed point: its Jacobian and its pick; is the hint fixed too?
            p_hint = r.hints[a * copies]
            rounds[i] += 1
            if p_hint == hint[i] or rounds[i] >= hint_rounds:
                j = a * copies
                finished[i] = True
                state[i] = z[i]
                jac_out[i] = jac[a]
                residual[i] = float(np.max(np.abs(fz[a] - z[i])))
                imp = r.impacts[j]
                vel[i] = imp[0].velocity_before if imp else np.nan
                count[i] = len(imp)
                clean[i] = r.clean[j]
                hint_out[i] = hint[i]
            else:
                hint[i] = p_hint
                it[i] = 0
            final[i] = False
        # newton(): one iteration for the cells iterating
        for a, i in enumerate(cells):
            if finished[i]:
                continue
            it[i] += 1
            total[i] += 1
            res = fz[a] - z[i]
            try:
                dz = np.linalg.solve(jac[a] - eye, -res)
            except np.linalg.LinAlgError:
                failed[i] = True
                continue
            z[i] = z[i] + dz
            if not np.all(np.isfinite(z[i])):
                failed[i] = True
            elif np.max(np.abs(dz) / scale) < 1e-11 * 1e4 and np.max(np.abs(res) / scale) < 1e-6:
                final[i] = True
            elif it[i] >= max_iter:
                failed[i] = True
    mu = np.full((n, dim), np.nan, dtype=complex)
    ok = finished & np.all(np.isfinite(jac_out), axis=(1, 2))
    if ok.any():
        m = np.linalg.eigvals(jac_out[ok])
        order = np.argsort(-np.abs(m), axis=1, kind='stable')
        mu[ok] = np.take_along_axis(m, order, axis=1)
    rho = np.where(ok, np.max(np.abs(mu), axis=1), np.nan)
    return {'state': state, 'spectral_radius': rho, 'multipliers': mu, 'jacobian': jac_out,
            'impact_velocity': vel, 'impacts': count, 'residual': residual,
            'iterations': total, 'hint': hint_out, 'clean': clean}



# -- what beatup_stability reports --------------------------------------------------------


def attractor(pick_map: PickMap, picks: int = 400, last: int = 50, max_period: int = 16,
              tolerance: float = 1e-6) -> dict:
    """Return what the loom settles to from the zero state: its period and impact velocities.

    The map is iterated ``picks`` times from :meth:`PickMap.zero_state` (the start of
    :func:`beatup_control.offline.run`); over the last ``last`` picks, the period is the
    smallest p <= ``max_period`` with the impact velocity repeating every p picks within
    ``tolerance`` rad/s (a pick without impact repeats a pick without impact), else None.
    """
    z, hint = pick_map.zero_state(), (0.0, 0.0)
    vel = []
    for _ in range(picks):
        p = pick_map(z, hint)
        z, hint = p.state, p.hint
        vel.append(p.impact_velocity)
    v = np.array(vel[-last:])
    period = None
    for q in range(1, max_period + 1):
        a, b = v[:-q], v[q:]
        same = (np.isnan(a) & np.isnan(b)) | (np.abs(a - b) <= tolerance)
        if np.all(same):
            period = q
            break
    return {'period': period, 'picks_without_impact': int(np.isnan(v).sum()),
            'impact_velocity_min': _finite(float(np.nanmin(v))) if np.isfinite(v).any()
            else None,
            'impact_velocity_max': _finite(float(np.nanmax(v))) if np.isfinite(v).any()
            else None, 'last_state': [float(x) for x in z]}


def converges(pick_map: PickMap, orbit: Orbit, offset: float = 1e-3, picks: int = 200
              ) -> dict:
    """Iterate the map from the orbit moved by ``offset`` (relative to the state scales).

    Returns the scaled distance to the orbit at the start and after ``picks`` picks: the
    simulation's own answer to "stable or not", beside the multipliers'.
    """
    scales = pick_map.scales
    rng = np.random.default_rng(0)
    d0 = offset * scales * rng.choice([-1.0, 1.0], size=scales.size)
    z, hint = orbit.state + d0, orbit.hint
    for _ in range(picks):
        p = pick_map(z, hint)
        z, hint = p.state, p.hint
    dist = float(np.max(np.abs(z - orbit.state) / scales))
    return {'offset': offset, 'picks': picks, 'distance': dist,
            'converged': bool(dist < 1e-3 * offset)}


def branch_end(beater: BeaterParams, profile: ProfileParams, feedback: FeedbackParams,
               start: int, target: int) -> tuple[Orbit | None, int | None]:
    """Follow the orbit from ``start`` periods a pick towards ``target`` one period at a time.

    Returns the last orbit found and the periods at which Newton first failed (None: the
    branch reached ``target``).
    """
    step = -1 if target < start else 1
    last: Orbit | None = None
    for m in range(start, target + step, step):
        pm = PickMap(beater, profile, feedback, m)
        try:
            orbit = find_orbit(pm, None if last is None else last.state,
                               transient=20 if last is None else 0,
                               hint=(0.0, 0.0) if last is None else last.hint)
        except ValueError:
            return last, m
        last = orbit
    return last, None


def analyse(picks_per_minute: float, mode: str, beater: BeaterParams | None = None,
            profile: ProfileParams | None = None, feedback: FeedbackParams | None = None,
            low_ppm: float = 150.0) -> dict:
    """Return the stability summary of one mode at one loom speed (``beatup_stability``).

    The orbit is sought by Newton from a 20-pick transient and, failing that, from each of
    the last picks of a 400-pick run; when none converges, the orbit is followed from
    the nearest speed below with an orbit (down to ``low_ppm``) up towards this speed, and
    the report says where and how that branch ends.
    """
    beater = beater or BeaterParams()
    profile = profile or ProfileParams()
    feedback = replace(feedback or FeedbackParams(), mode=mode)
    m = periods_per_pick(picks_per_minute, feedback.control_rate)
    pm = PickMap(beater, profile, feedback, m)
    orbit = None
    try:
        orbit = find_orbit(pm)
    except ValueError:
        pass
    att = attractor(pm)
    if orbit is None:
        z, hint = np.array(att['last_state']), (0.0, 0.0)
        for _ in range(16):
            try:
                orbit = find_orbit(pm, z, transient=0)
                break
            except ValueError:
                p = pm(z, hint)
                z, hint = p.state, p.hint
    if orbit is not None:
        out = orbit.as_dict()
        out['steps'] = step_study(pm.function(orbit.hint), orbit.state, pm.scales)
        out['simulation'] = converges(pm, orbit)
    else:
        start = periods_per_pick(low_ppm, feedback.control_rate)
        # the nearest orbit at a lower speed, followed up towards this one
        last, failed = None, None
        for m2 in range(m + 1, start + 1):
            try:
                find_orbit(PickMap(beater, profile, feedback, m2))
            except ValueError:
                continue
            last, failed = branch_end(beater, profile, feedback, m2, m)
            break
        if last is not None and failed is not None:
            where = (f'the nearest orbit at a lower speed, followed up towards this one, ends '
                     f'between {last.picks_per_minute:.4g} and '
                     f'{section_ppm(failed, feedback.control_rate):.4g} ppm, where it has '
                     f'multipliers {", ".join(f"{x:.3g}" for x in last.multipliers)} and '
                     f'impact velocity {last.impact_velocity:.3g} rad/s and its closest free '
                     f'approach to the fell is {1e3 * last.pick.min_gap:.3g} mrad; ')
        else:
            where = ''
        out = {'picks_per_minute': pm.picks_per_minute, 'mode': mode,
               'spectral_radius': None, 'multipliers': [], 'stable': False,
               'orbit_impact_velocity': None,
               'loss': f'no 1-pick orbit found at this speed: {where}see docs/stability.md'}
    out['attractor'] = att
    return out
