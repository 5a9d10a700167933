import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm

from beatup_common.schema import ParameterError, specs
from beatup_sim import paper
from beatup_sim.model import BeaterParams, LoomModel, ShaftParams, paper_velocity_jump, transition

FAR_FELL = BeaterParams(max_displacement=1.5, fell_position=1.5)  # no impact in reach


def analytic_free_response(p: BeaterParams, theta0, omega0, t):
    """Underdamped J th'' + c th' + K th = 0, closed form."""
    wn = math.sqrt(p.shaft_stiffness / p.inertia)
    zeta = p.damping / (2 * math.sqrt(p.shaft_stiffness * p.inertia))
    wd = wn * math.sqrt(1 - zeta**2)
    s = zeta * wn
    th = np.exp(-s * t) * (theta0 * np.cos(wd * t) + (omega0 + s * theta0) / wd * np.sin(wd * t))
    return th


@pytest.mark.parametrize('damping', [0.0, 0.03, 0.5])
def test_free_response_matches_analytic(damping):
    p = dataclasses.replace(FAR_FELL, damping=damping)
    dt = 5e-4
    model = LoomModel(p, ShaftParams(), dt, theta=0.1, omega=-0.7)
    n = 4000
    th = np.empty(n)
    for k in range(n):
        model.step(0.0)
        th[k] = model.theta
    t = dt * np.arange(1, n + 1)
    np.testing.assert_allclose(th, analytic_free_response(p, 0.1, -0.7, t), rtol=0, atol=1e-9)


@pytest.mark.parametrize('c', [0.0, 0.03, 1.2, 2 * math.sqrt(30 * 0.015), 5.0])
def test_transition_equals_matrix_exponential(c):
    J, K, h = 0.015, 30.0, 1e-3
    tr = transition(J, c, K, h)
    A = np.array([[0, 1], [-K / J, -c / J]])
    M = expm(np.block([[A, np.array([[0], [1 / J]])], [np.zeros((1, 3))]]) * h)
    np.testing.assert_allclose([[tr.p11, tr.p12], [tr.p21, tr.p22]], M[:2, :2], rtol=1e-12,
                               atol=1e-14)
    np.testing.assert_allclose([tr.g1, tr.g2], M[:2, 2], rtol=1e-10, atol=1e-16)


def test_constant_torque_settles_at_static_deflection():
    p = dataclasses.replace(FAR_FELL, damping=0.5)
    model = LoomModel(p, ShaftParams(), 1e-3)
    for _ in range(20000):
        model.step(3.0)
    assert model.theta == pytest.approx(3.0 / p.shaft_stiffness, abs=1e-9)


def drive_into_fell(p: BeaterParams, torque=20.0, dt=1e-3, steps=200, theta=0.0, omega=0.0):
    model = LoomModel(p, ShaftParams(), dt, theta=theta, omega=omega)
    records, max_theta = [], -math.inf
    for _ in range(steps):
        records += model.step(torque)
        max_theta = max(max_theta, model.theta)
        if records:
            break
    return model, records, max_theta


def test_impact_balance_paper_law():
    p = BeaterParams()
    model, records, max_theta = drive_into_fell(p, torque=8.4, theta=0.27, omega=2.0)
    assert len(records) == 1
    r = records[0]
    assert max_theta <= p.fell_position + p.fell_tolerance
    assert r.tau == pytest.approx(p.fell_position / p.max_displacement)
    # J dtheta' = l a Ho, in the non-dimensional form of Eq. 13 with velocity unit beta*Omega
    omega_shaft = ShaftParams().speed
    jump = (-p.max_displacement * omega_shaft * paper.velocity_law(r.tau)
            / abs(paper.phi(p.max_displacement, p.beater_length, p.shed_angle)))
    assert r.velocity_after - r.velocity_before == pytest.approx(jump, abs=1e-9)
    assert r.impulse == pytest.approx(p.inertia * jump, abs=1e-9)
    assert r.velocity_before > 0 > r.velocity_after
    assert paper_velocity_jump(p, r.tau, omega_shaft) == pytest.approx(jump, rel=1e-15)


def test_paper_jump_too_small_to_reverse_leaves_beater_on_the_fell():
    p = BeaterParams()
    _, records, max_theta = drive_into_fell(p, torque=20.0)
    r = records[0]
    assert r.velocity_before > -paper_velocity_jump(p, r.tau, ShaftParams().speed)
    assert r.velocity_after == 0.0
    assert r.impulse == pytest.approx(-p.inertia * r.velocity_before)
    assert max_theta <= p.fell_position + p.fell_tolerance


def test_impact_newton_restitution():
    p = BeaterParams(impact_model='newton', restitution=0.6)
    _, records, _ = drive_into_fell(p)
    r = records[0]
    assert r.velocity_after == pytest.approx(-0.6 * r.velocity_before, rel=1e-12)
    assert r.impulse == pytest.approx(p.inertia * (r.velocity_after - r.velocity_before))


@pytest.mark.parametrize('dt', [1e-3, 5e-3, 2e-2])
def test_crossing_time_found_inside_overshooting_step(dt):
    p = BeaterParams(impact_model='newton', restitution=0.5)
    # Reference: the same motion on a fine grid of sub-steps locates the crossing instant.
    model, records, max_theta = drive_into_fell(p, dt=dt, steps=int(1 / dt))
    fine = LoomModel(dataclasses.replace(FAR_FELL), ShaftParams(), 1e-6)
    while fine.theta < p.fell_position:
        fine.step(20.0)
    assert records[0].time == pytest.approx(fine.time, abs=2e-6)
    assert max_theta <= p.fell_position + p.fell_tolerance
    # the rest of the step after the impact is integrated from the post-impact state
    assert model.theta < p.fell_position


def test_no_step_ends_past_the_fell_under_pressing_torque():
    p = BeaterParams(impact_model='newton', restitution=0.0)
    model = LoomModel(p, ShaftParams(), 1e-3)
    for _ in range(2000):
        model.step(p.torque_limit)
        assert model.theta <= p.fell_position + p.fell_tolerance
    assert model.theta == pytest.approx(p.fell_position, abs=p.fell_tolerance)
    assert model.omega == 0.0


@pytest.mark.parametrize('bad', [math.nan, math.inf, -math.inf])
def test_non_finite_torque_raises_and_never_enters_state(bad):
    model = LoomModel(BeaterParams(), ShaftParams(), 1e-3, theta=0.01, omega=0.2)
    model.step(1.0)
    before = (model.theta, model.omega, model.time, model.applied_torque)
    with pytest.raises(ValueError, match='not finite'):
        model.step(bad)
    assert (model.theta, model.omega, model.time, model.applied_torque) == before


def test_torque_is_saturated():
    model = LoomModel(BeaterParams(torque_limit=5.0), ShaftParams(), 1e-3)
    model.step(1e6)
    assert model.applied_torque == 5.0
    model.step(-1e6)
    assert model.applied_torque == -5.0


@pytest.mark.parametrize('spec', specs(BeaterParams) + specs(ShaftParams),
                         ids=lambda s: s.name)
def test_every_bad_parameter_raises_with_its_name(spec):
    cls = BeaterParams if spec.name in {s.name for s in specs(BeaterParams)} else ShaftParams
    bad_values = []
    if spec.choices:
        bad_values.append('no-such-choice')
    else:
        if spec.low is not None:
            bad_values.append(spec.low - max(abs(spec.low), 1.0))
        if spec.high is not None:
            bad_values.append(spec.high + max(abs(spec.high), 1.0))
        bad_values += [math.nan, 'text']
    for value in bad_values:
        with pytest.raises(ParameterError, match=spec.name) as err:
            cls(**{spec.name: value})
        assert err.value.name == spec.name


def test_fell_beyond_max_displacement_is_refused():
    with pytest.raises(ParameterError, match='fell_position'):
        BeaterParams(fell_position=0.4, max_displacement=0.35)


def test_shaft_runs_up_and_counts_picks():
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=0.5)
    model = LoomModel(FAR_FELL, shaft, 1e-3)
    for _ in range(500):
        model.step(0.0)
    assert model.shaft.speed == pytest.approx(shaft.speed)
    # Angle of a linear ramp over 0.5 s: 0.5 * Omega * 0.5
    assert model.shaft.angle == pytest.approx(0.25 * shaft.speed, rel=1e-9)
    for _ in range(1000):
        model.step(0.0)
    # 1 s at full speed = 10 picks, plus the run-up's 2.5 revolutions
    assert model.shaft.pick == 12
    assert model.shaft.phase == pytest.approx(0.5, abs=1e-9)


def test_live_change_takes_effect_at_next_pick_without_state_jump():
    model = LoomModel(FAR_FELL, ShaftParams(picks_per_minute=600.0), 1e-3, theta=0.05)
    model.step(0.0)
    theta, omega = model.theta, model.omega
    model.schedule(shaft=ShaftParams(picks_per_minute=300.0),
                   beater=dataclasses.replace(FAR_FELL, fell_position=1.2))
    assert model.shaft.params.picks_per_minute == 600.0
    assert abs(model.theta - theta) < 1e-12 and abs(model.omega - omega) < 1e-12
    while model.shaft.pick == 0:
        model.step(0.0)
    assert model.shaft.params.picks_per_minute == 300.0
    assert model.beater.fell_position == 1.2


@pytest.mark.parametrize('run_up', [0.0, 0.3])
def test_steps_is_n_calls_of_step_bit_for_bit(run_up):
    # LoomModel.steps(torque, n) (the offline loop's period) against n calls of step(): the
    # same state, shaft, time and impact records, through impacts (the torque drives the
    # beater into the fell), a run-up and a parameter change scheduled at a pick boundary.
    shaft = ShaftParams(run_up_time=run_up)
    one = LoomModel(BeaterParams(), shaft, 5e-4)
    many = LoomModel(BeaterParams(), shaft, 5e-4)
    new = dataclasses.replace(BeaterParams(), fell_position=BeaterParams().fell_position - 0.01)
    got, want = [], []
    for k in range(3000):
        u = 6.0 * math.sin(k * 0.013) + (20.0 if k % 400 < 60 else 0.0)
        if k == 1000:
            one.schedule(beater=new)
            many.schedule(beater=new)
        for _ in range(2):
            want += one.step(u)
        got += many.steps(u, 2)
        assert (many.theta, many.omega, many.time, many.shaft.angle, many.shaft.speed) == (
            one.theta, one.omega, one.time, one.shaft.angle, one.shaft.speed), k
    assert got == want and len(want) > 5  # impacts were taken, the same records
    assert many.beater == one.beater == new
