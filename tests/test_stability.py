"""The pick map and its multipliers against known answers, the offline loop and the batch."""

import json
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from beatup_control.offline import run
from beatup_control.params import FeedbackParams, LearningParams
from beatup_control.stability import (
    PickMap,
    batch_orbits,
    feedforward_batch_map,
    feedforward_torques,
    find_orbit,
    jacobian,
    newton,
    periods_per_pick,
    section_ppm,
    step_study,
)
from beatup_control.tools.stability_cli import main
from beatup_sim.model import BeaterParams, ShaftParams

FF = FeedbackParams(mode='feedforward_only')


# -- 1. an impact-free damped linear oscillator: multipliers exp(λ P) -------------------


@pytest.mark.parametrize('damping', [0.0, 0.03, 0.3, 2.0])  # 0, 2 %, 22 % critical, over
def test_unforced_loom_has_the_multipliers_of_its_linear_oscillator(damping):
    """Mode ``off``: the beater at rest is the orbit, no impact; μ = exp(λ P) analytically."""
    beater = BeaterParams(damping=damping)
    pm = PickMap(beater, feedback=FeedbackParams(mode='off'), periods=200)
    orbit = find_orbit(pm, transient=0)
    np.testing.assert_allclose(orbit.state, 0.0, atol=1e-12)
    assert orbit.pick.impacts == []
    J, c, K = beater.inertia, beater.damping, beater.shaft_stiffness
    lam = np.roots([J, c, K]).astype(complex)
    expected = np.exp(lam * 0.2)  # P = 200 periods of 1 ms
    got = orbit.multipliers
    for mu in expected:
        assert np.min(np.abs(got - mu)) < 1e-7 * max(1.0, abs(mu)), (got, expected)
    assert orbit.spectral_radius == pytest.approx(np.max(np.abs(expected)), rel=1e-7)
    if damping > 0.0:
        assert orbit.stable
    else:  # undamped: marginal, |μ| = 1 (the finite differences put it a hair either side)
        assert orbit.spectral_radius == pytest.approx(1.0, abs=1e-7)


# -- 2. a harmonically forced oscillator against a rigid stop (Newton restitution e) -----


class StopOscillator:
    """``x'' + x = a cos(ω t + φ0)``, stop at ``x = d`` (``x <= d``), ``x'+ = -e x'-``.

    The exact map of one forcing period ``P = 2π/ω`` from the section ``t = P/2 (mod P)``;
    between impacts the motion is the closed-form solution, impacts are found by root
    bracketing on a fine grid.
    """

    def __init__(self, a: float, w: float, d: float, e: float) -> None:
        self.a, self.w, self.d, self.e = a, w, d, e
        self.P = 2 * math.pi / w
        self.G = a / (1 - w * w)  # amplitude of the particular solution

    def particular(self, t: float) -> tuple[float, float]:
        return (self.G * math.cos(self.w * t), -self.G * self.w * math.sin(self.w * t))

    def flight(self, t0: float, x0: float, v0: float, t: float) -> tuple[float, float]:
        px, pv = self.particular(t0)
        A, B = x0 - px, v0 - pv
        s = t - t0
        qx, qv = self.particular(t)
        return (A * math.cos(s) + B * math.sin(s) + qx, -A * math.sin(s) + B * math.cos(s) + qv)

    def __call__(self, z: np.ndarray, t0: float | None = None) -> np.ndarray:
        t = self.P / 2 if t0 is None else t0
        t_end = t + self.P
        x, v = float(z[0]), float(z[1])
        while True:
            grid = np.linspace(t, t_end, 1601)
            xs = np.array([self.flight(t, x, v, s)[0] for s in grid]) - self.d
            over = np.nonzero(xs[1:] > 0.0)[0]
            if over.size == 0:
                x, v = self.flight(t, x, v, t_end)
                return np.array([x, v])
            i = int(over[0]) + 1
            lo = grid[i - 1] if xs[i - 1] <= 0 else t
            def gap(s: float, t: float = t, x: float = x, v: float = v) -> float:
                return self.flight(t, x, v, s)[0] - self.d

            tc = brentq(gap, lo, grid[i], xtol=1e-15, rtol=1e-15) if xs[i - 1] < 0 else grid[
                i - 1]
            _, vc = self.flight(t, x, v, tc)
            t, x, v = tc, self.d, -self.e * vc

    def closed_form(self) -> list[dict]:
        """The period-1 orbits with one impact at t = 0 (mod P) and their multipliers.

        With τ = tan(P/2) and r = (1 - e)/(1 + e): x(0) = x(P) = d, x'(P-) = v,
        x'(0+) = -e v give ``G (ω sin φ + τ r cos φ) = d τ r`` for the forcing phase φ at
        impact (two roots), ``A = d - G cos φ``, ``v = -2 A τ / (1 + e)``. The monodromy
        over a period is ``S Φ(P)`` with ``Φ(P)`` the rotation by P and the saltation
        matrix ``S = [[-e, 0], [(1 + e)(a cos φ - d)/v, -e]]``: det = e², trace
        ``-2 e cos P + (1 + e)(a cos φ - d) sin P / v``.
        """
        e, w, d, G, P = self.e, self.w, self.d, self.G, self.P
        tau, r = math.tan(P / 2), (1 - e) / (1 + e)
        R, psi = math.hypot(w, tau * r), math.atan2(tau * r, w)
        out = []
        base = math.asin(d * tau * r / (G * R))
        for phi in (base - psi, math.pi - base - psi):
            A = d - G * math.cos(phi)
            v = -2 * A * tau / (1 + e)
            if v <= 0:
                continue
            trace = -2 * e * math.cos(P) + (1 + e) * (self.a * math.cos(phi) - d) * math.sin(P) / v
            mu = np.roots([1.0, -trace, e * e]).astype(complex)
            # the state at the section t = P/2 after the impact at t = 0
            B = A * tau
            x_half = A * math.cos(P / 2) + B * math.sin(P / 2) + G * math.cos(w * P / 2 + phi)
            v_half = (-A * math.sin(P / 2) + B * math.cos(P / 2)
                      - G * w * math.sin(w * P / 2 + phi))
            out.append({'phi': phi, 'v': v, 'mu': mu, 'section': np.array([x_half, v_half])})
        return out


#: (a, ω, d, e): a stable orbit near period doubling (real μ = -0.84), the same orbit past
#: it (e = 0.8: μ = -1.18), and a stable orbit (complex μ, |μ| = e) beside an unstable one
#: past a fold (real μ = 2.25).
CASES = [(1.0, 1.2, 0.1, 0.5), (1.0, 1.2, 0.1, 0.8), (1.0, 1.6, 1.0, 0.5)]


@pytest.mark.parametrize('a, w, d, e', CASES)
def test_newton_and_jacobian_find_the_closed_form_impact_orbit(a, w, d, e):
    osc = StopOscillator(a, w, d, e)
    orbits = osc.closed_form()
    assert orbits, 'the case has a period-1 orbit in closed form'
    checked = 0
    for expected in orbits:
        phi = expected['phi']
        # the map runs with the forcing phase shifted so that the impact is at t = 0
        shifted = StopOscillator(a, w, d, e)
        shifted.particular = (lambda t, p=phi, s=shifted: (
            s.G * math.cos(s.w * t + p), -s.G * s.w * math.sin(s.w * t + p)))
        z0 = expected['section']
        if np.max(np.abs(shifted(z0) - z0)) > 1e-8:
            continue  # a closed-form root whose motion crosses the stop elsewhere: not an orbit
        steps = np.array([1e-6, 1e-6])
        z, jac, _ = newton(shifted, z0 + np.array([1e-3, -2e-3]), steps)
        np.testing.assert_allclose(z, z0, atol=1e-8)
        mu = np.linalg.eigvals(jac)
        np.testing.assert_allclose(np.sort_complex(mu), np.sort_complex(expected['mu']),
                                   atol=1e-5)
        assert abs(np.prod(mu) - e * e) < 1e-6  # det S Φ = e², a check on the numerics
        # 3. the simulation agrees with the verdict: a stable orbit attracts a nearby state,
        # an unstable one repels it
        x = z0 + np.array([1e-4, 1e-4])
        for _ in range(60):
            x = shifted(x)
        rho = np.max(np.abs(expected['mu']))
        if rho < 0.95:
            assert np.max(np.abs(x - z0)) < 1e-6
        elif rho > 1.05:
            assert np.max(np.abs(x - z0)) > 1e-2
        checked += 1
    assert checked >= 1, 'no closed-form root is an orbit of the simulated oscillator'


def test_the_cases_include_a_stable_and_an_unstable_orbit():
    mus = [o['mu'] for case in CASES for o in StopOscillator(*case).closed_form()]
    radii = [np.max(np.abs(mu)) for mu in mus]
    assert min(radii) < 0.95 and max(radii) > 1.05, radii
    assert any(np.all(mu.real < 0) and np.min(mu.real) < -1 for mu in mus)  # flip
    assert any(np.all(mu.imag == 0) and np.max(mu.real) > 1 for mu in mus)  # fold


# -- 3. the loom: the map is the offline loop, and its verdict is the simulation's -------


@pytest.mark.parametrize('mode', ['closed_loop', 'feedforward_only'])
def test_iterating_the_map_is_the_offline_run(mode):
    feedback = FeedbackParams(mode=mode)
    pm = PickMap(feedback=feedback, periods=200)
    r = run(shaft=ShaftParams(picks_per_minute=300.0), feedback=feedback, picks=5,
            learning=LearningParams(learning=False))
    z, hint = pm.zero_state(), (0.0, 0.0)
    for n in range(1, 6):
        torques: list[float] = []
        p = pm(z, hint, torques=torques)
        z, hint = p.state, p.hint
        k = 200 * n
        np.testing.assert_allclose(z[:2], [r.theta[k], r.omega[k]], rtol=0, atol=1e-10)
        np.testing.assert_allclose(torques, r.torque[k - 200:k], rtol=0, atol=1e-8)
        assert len(p.impacts) == sum(1 for x in r.impacts if k - 200 <= 1000 * x.time < k)


def test_closed_loop_orbit_is_stable_and_attracts_a_nearby_state():
    pm = PickMap(periods=200)
    orbit = find_orbit(pm)
    assert orbit.residual < 1e-10 and orbit.stable
    assert orbit.impact_velocity == pytest.approx(3.0, rel=0.01)  # the beat-up velocity
    steps = step_study(pm.function(orbit.hint), orbit.state, pm.scales)
    radii = [s['spectral_radius'] for s in steps[1:5]]  # relative steps 1e-3 .. 1e-6
    assert max(radii) - min(radii) < 1e-6 * max(radii)  # the map is smooth there
    z, hint = orbit.state + 1e-3 * pm.scales, orbit.hint
    d0 = np.max(np.abs(z - orbit.state) / pm.scales)
    for _ in range(10):
        p = pm(z, hint)
        z, hint = p.state, p.hint
    # contracts at least as fast as the spectral radius says (plus rounding)
    assert np.max(np.abs(z - orbit.state) / pm.scales) < d0 * orbit.spectral_radius ** 8


def test_open_loop_orbit_at_150_ppm_is_stable_and_the_simulation_agrees():
    pm = PickMap(feedback=FF, periods=periods_per_pick(150.0))
    orbit = find_orbit(pm)
    assert orbit.stable and len(orbit.pick.impacts) == 1
    z = orbit.state + np.array([2e-3, -2e-2])
    for _ in range(60):
        z = pm(z).state
    assert np.max(np.abs(z - orbit.state) / pm.scales) < 1e-6
    # one multiplier of the map is the contraction seen along its eigenvector
    mu, vec = np.linalg.eig(orbit.jacobian)
    i = int(np.argmax(np.abs(mu)))
    v = vec[:, i].real * 1e-6 / np.max(np.abs(vec[:, i].real))
    ratio = (pm(orbit.state + v).state - orbit.state) / v
    np.testing.assert_allclose(ratio, mu[i].real, rtol=1e-3)


# -- the batch -------------------------------------------------------------------------


def test_the_batch_open_loop_map_is_the_pick_map():
    beaters = [BeaterParams(), BeaterParams(damping=0.0), BeaterParams(fell_position=0.25)]
    periods = [200, 150, 400]
    torques = [feedforward_torques(b, PickMap().profile, FF, m) for b, m in zip(beaters, periods)]
    theta, omega = np.array([0.0, 0.05, -0.02]), np.array([0.0, 1.0, -0.5])
    t, w, vel = feedforward_batch_map(beaters, periods, torques, theta, omega, picks=3)
    for i in range(3):
        pm = PickMap(beaters[i], feedback=FF, periods=periods[i])
        z = np.array([theta[i], omega[i]])
        for n in range(3):
            p = pm(z)
            z = p.state
            np.testing.assert_allclose(z, [t[n + 1, i], w[n + 1, i]], rtol=0, atol=1e-12)
            assert (math.isnan(vel[n, i]) and math.isnan(p.impact_velocity)
                    or vel[n, i] == p.impact_velocity)
    # Newton for all looms at once finds the orbit of the single-loom Newton
    pm = PickMap(feedback=FF, periods=400)
    orbit = find_orbit(pm)
    tq = feedforward_torques(pm.beater, pm.profile, FF, 400)
    got = batch_orbits([pm.beater] * 2, [400] * 2, [tq] * 2,
                       np.array([orbit.state + [1e-3, 1e-2], orbit.state - [1e-3, 0.0]]))
    np.testing.assert_allclose(got['state'], [orbit.state] * 2, atol=1e-9)
    np.testing.assert_allclose(got['spectral_radius'], orbit.spectral_radius, rtol=1e-5)


# -- the generic pieces and the command line ---------------------------------------------


def test_jacobian_of_a_linear_map_is_its_matrix():
    a = np.array([[0.3, -1.2], [0.5, 0.1]])
    np.testing.assert_allclose(jacobian(lambda z: a @ z + 1.0, np.ones(2), [1e-3, 1e-3]), a,
                               rtol=1e-12)
    np.testing.assert_allclose(jacobian(lambda z: a @ z, np.ones(2), [1e-3, 1e-3],
                                        central=False), a, rtol=1e-10)


def test_a_map_without_fixed_point_is_refused():
    with pytest.raises(ValueError, match='Newton'):
        newton(lambda z: z + 1.0, np.zeros(2), np.array([1e-6, 1e-6]))


def test_speeds_must_be_whole_periods_a_pick():
    assert periods_per_pick(300.0) == 200 and section_ppm(200) == 300.0
    with pytest.raises(ValueError, match='whole number'):
        periods_per_pick(310.0)


def test_cli_writes_the_json(tmp_path, capsys):
    out = tmp_path / 's.json'
    assert main(['--ppm', '600', '--modes', 'closed_loop', 'feedforward_only',
                 '--json', str(out)]) == 0
    data = json.loads(out.read_text())
    for mode in ('closed_loop', 'feedforward_only'):
        r = data[mode]
        assert set(r) >= {'spectral_radius', 'multipliers', 'stable', 'orbit_impact_velocity',
                          'loss'}
        assert r['stable'] is True and 0.0 < r['spectral_radius'] < 1.0
        assert r['simulation']['converged'] is True  # the simulation agrees
        assert max(math.hypot(*m) for m in r['multipliers']) == pytest.approx(
            r['spectral_radius'])
    assert data['closed_loop']['orbit_impact_velocity'] == pytest.approx(3.0, rel=0.01)
    assert main(['--ppm', '310']) == 2
    assert 'whole number' in capsys.readouterr().err
