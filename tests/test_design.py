"""Feedback design: ZOH + delay model, margins against a direct frequency-response check."""

import dataclasses
import math

import control
import numpy as np
import pytest

from beatup_control.design import (
    DesignRefused,
    design,
    frequency_grid,
    frequency_response,
    loop_transfer,
    plant,
    stability_margins,
)
from beatup_control.law import ControlLaw
from beatup_control.params import FeedbackParams
from beatup_sim.model import BeaterParams, transition

BEATER = BeaterParams()
FEEDBACK = FeedbackParams()


@pytest.fixture(scope='module')
def default_design():
    return design(BEATER, FEEDBACK)


def test_plant_is_the_sims_exact_zoh_step():
    T = FEEDBACK.period
    p = plant(BEATER, T)
    tr = transition(BEATER.inertia, BEATER.damping, BEATER.shaft_stiffness, T)
    np.testing.assert_allclose(p.A, [[tr.p11, tr.p12], [tr.p21, tr.p22]], rtol=1e-10,
                               atol=1e-12)
    np.testing.assert_allclose(p.B.ravel(), [tr.g1, tr.g2], rtol=1e-8, atol=1e-14)


def runtime_loop_matrices(d, beater):
    """The runtime ControlLaw and the sim's exact ZOH step as one linear loop, by probing.

    The law (zero reference and feedforward, no saturation) is linear in its state
    (prior θ, prior ω, applied torque, delay state, integral) and the measurement; its
    matrices are read off by feeding unit vectors, so the margins below are those of the
    code that runs, not of the model design.py builds.
    """
    def step(state, y):
        law = ControlLaw(d, 1e12, 1e12, 'closed_loop')
        law.reset(0.0, 0.0)
        (law.prior_theta, law.prior_omega, law.applied, law.feedback_prev,
         law.integral) = state
        law.observe(*y)
        u = law.command(0.0, 0.0, 0.0)
        return np.array([law.prior_theta, law.prior_omega, law.applied, law.feedback_prev,
                         law.integral]), u

    n = 5
    a = np.zeros((n, n))
    b = np.zeros((n, 2))
    c = np.zeros(n)
    dd = np.zeros(2)
    for i in range(n):
        e = np.zeros(n)
        e[i] = 1.0
        a[:, i], c[i] = step(e, (0.0, 0.0))
    for j in range(2):
        y = [0.0, 0.0]
        y[j] = 1.0
        b[:, j], dd[j] = step(np.zeros(n), y)
    tr = transition(beater.inertia, beater.damping, beater.shaft_stiffness, d.period)
    phi = np.array([[tr.p11, tr.p12], [tr.p21, tr.p22]])
    gamma = np.array([tr.g1, tr.g2])
    return a, b, c, dd, phi, gamma


def loop_on_grid(d, beater, omega):
    """L(e^{jωT}) = -K(z) z^-1 (zI - Φ)^-1 Γ, evaluated directly with numpy."""
    a, b, c, dd, phi, gamma = runtime_loop_matrices(d, beater)
    z = np.exp(1j * omega * d.period)
    eye5, eye2 = np.eye(5), np.eye(2)
    ctrl = c @ np.linalg.solve(z[:, None, None] * eye5 - a, b) + dd  # (N, 2)
    plant_ = np.linalg.solve(z[:, None, None] * eye2 - phi,
                             np.broadcast_to(gamma[:, None], (z.size, 2, 1)))[..., 0] / z[:, None]
    return -np.sum(ctrl * plant_, axis=1)


def margins_from_grid(omega, loop):
    """Gain/phase margins by sign changes on the grid, refined by linear interpolation."""
    mag = np.abs(loop)
    i = np.flatnonzero((mag[:-1] - 1) * (mag[1:] - 1) <= 0)
    pms, wcs = [], []
    for k in i:
        f = (1 - mag[k]) / (mag[k + 1] - mag[k])
        wc = omega[k] + f * (omega[k + 1] - omega[k])
        lc = loop[k] + f * (loop[k + 1] - loop[k])
        pms.append(180.0 + math.degrees(np.angle(lc)))
        wcs.append(wc)
    j = np.flatnonzero((loop.imag[:-1] * loop.imag[1:] <= 0) & (loop.real[:-1] < 0))
    gms, wps = [], []
    for k in j:
        f = loop.imag[k] / (loop.imag[k] - loop.imag[k + 1])
        re = loop.real[k] + f * (loop.real[k + 1] - loop.real[k])
        gms.append(-20 * math.log10(-re))
        wps.append(omega[k] + f * (omega[k + 1] - omega[k]))
    kp = int(np.argmin(pms))
    kg = int(np.argmin(gms)) if gms else None
    return (pms[kp], wcs[kp], gms[kg] if kg is not None else math.inf,
            wps[kg] if kg is not None else math.nan, float(np.min(np.abs(1 + loop))))


@pytest.mark.parametrize('observer', ['kalman', 'none'])
def test_margins_agree_with_a_direct_frequency_response(observer):
    d = design(BEATER, dataclasses.replace(FEEDBACK, observer=observer))
    r = d.report
    omega = np.linspace(0.5, math.pi / d.period * (1 - 1e-9), 60000)
    loop = loop_on_grid(d, BEATER, omega)
    pm, wc, gm, wp, sm = margins_from_grid(omega, loop)
    assert r.accepted
    assert r.phase_margin == pytest.approx(pm, abs=0.05)
    assert r.gain_crossover == pytest.approx(wc, rel=2e-3)
    assert r.gain_margin == pytest.approx(gm, abs=0.02)
    assert r.phase_crossover == pytest.approx(wp, rel=2e-3)
    assert r.stability_margin == pytest.approx(sm, rel=1e-2)
    # and python-control's own loop object is the same transfer function
    lt = loop_transfer(BEATER, d)
    check = np.asarray(lt.frequency_response(omega[::500]).complex).ravel()
    np.testing.assert_allclose(check, loop[::500], rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize(('inertia_scale', 'weight_position', 'observer'), [
    (1.0, None, 'kalman'), (1.0, None, 'none'), (0.7, 1e5, 'kalman'), (1.3, 2e6, 'kalman'),
    (1.0, 3e5, 'none')])
def test_margins_are_python_controls_on_the_exact_loop(inertia_scale, weight_position,
                                                       observer):
    # The refinement evaluates the loop itself where python-control's frd method
    # evaluates a spline through the grid: the same crossings, found on the same grid.
    beater = dataclasses.replace(BEATER, shaft_inertia=BEATER.shaft_inertia * inertia_scale,
                                 beater_inertia=BEATER.beater_inertia * inertia_scale)
    fb = dataclasses.replace(FEEDBACK, observer=observer, **(
        {} if weight_position is None else {'weight_position': weight_position}))
    d = design(beater, fb)
    loop = loop_transfer(beater, d)
    omega = frequency_grid(d.period)
    response = frequency_response(loop, omega)
    ours = stability_margins(loop, omega, response)
    gm, pm, sm, wpc, wgc, _ = control.stability_margins(control.frd(response, omega))
    np.testing.assert_allclose(ours, (gm, pm, sm, wpc, wgc), rtol=1e-5)
    r = d.report
    assert (r.gain_margin, r.phase_margin) == (20 * math.log10(ours[0]), ours[1])


def test_default_design_report(default_design):
    r = default_design.report
    assert r.accepted and r.reason == ''
    assert r.gain_margin >= FEEDBACK.min_gain_margin
    assert r.phase_margin >= FEEDBACK.min_phase_margin
    assert r.max_pole_radius < 1.0
    # separation: closed-loop poles = regulator and observer poles (and one more at z = 0:
    # the plant's delay state and the controller's memory of its command are the same signal)
    both = sorted(np.abs(list(r.regulator_poles) + list(r.observer_poles) + [0.0]))
    np.testing.assert_allclose(sorted(np.abs(r.poles)), both, atol=1e-6)
    # the bandwidth is where |L/(1+L)| is 3 dB below its low-frequency value
    lt = loop_transfer(BEATER, default_design)
    omega = frequency_grid(default_design.period, 20000)
    lw = np.asarray(lt.frequency_response(omega).complex).ravel()
    t = np.abs(lw / (1 + lw))
    first = omega[np.argmax(20 * np.log10(t) < 20 * np.log10(t[0]) - 3)]
    assert r.bandwidth == pytest.approx(first, rel=2e-3)
    assert r.gain_crossover < r.bandwidth < math.pi / default_design.period
    # report text for diagnostics
    summary = r.summary()
    assert summary['design accepted'] == 'True'
    assert float(summary['phase margin [deg]']) == pytest.approx(r.phase_margin, rel=1e-2)
    cont = r.continuous_poles()
    assert all(p.real < 0 for p in cont)


def test_observer_none_uses_the_measurement():
    d = design(BEATER, dataclasses.replace(FEEDBACK, observer='none'))
    assert d.observer_gain == (1.0, 0.0, 0.0, 1.0)


def test_designs_below_the_thresholds_are_refused():
    with pytest.raises(DesignRefused, match='phase margin') as exc:
        design(BEATER, dataclasses.replace(FEEDBACK, min_phase_margin=80.0))
    r = exc.value.report
    assert not r.accepted
    assert r.phase_margin < 80.0
    # an aggressive design (cheap torque) loses gain margin on the delayed plant
    with pytest.raises(DesignRefused, match='gain margin'):
        design(BEATER, dataclasses.replace(FEEDBACK, weight_torque=1e-4, weight_position=1e8))


def test_weights_move_the_crossover(default_design):
    gentle = design(BEATER, dataclasses.replace(FEEDBACK, weight_torque=10.0))
    assert gentle.report.gain_crossover < default_design.report.gain_crossover
    assert gentle.report.phase_margin > 0
