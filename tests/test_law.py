"""The runtime law: observer, anti-windup under saturation, bumpless re-design, modes."""

import dataclasses
import math

import numpy as np
import pytest

from beatup_control.controller import BeatupController, Flags
from beatup_control.design import DesignRefused, design
from beatup_control.law import ControlLaw
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_sim.model import BeaterParams, LoomModel, ShaftParams, transition

BEATER = BeaterParams()
FEEDBACK = FeedbackParams()


@pytest.fixture(scope='module')
def designs():
    return (design(BEATER, FEEDBACK),
            design(BEATER, dataclasses.replace(FEEDBACK, weight_torque=4.0,
                                               weight_integral=3e8, process_noise=0.5)))


def test_observer_converges_and_predicts_with_the_model(designs):
    d, _ = designs
    law = ControlLaw(d, BEATER.torque_limit, 10.0, 'feedforward_only')
    law.reset(0.05, 2.0)  # wrong start: the beater is at rest at 0
    tr = transition(BEATER.inertia, BEATER.damping, BEATER.shaft_stiffness, d.period)
    theta = omega = 0.0
    for _ in range(100):
        law.observe(theta, omega)
        u = law.command(0.0, 0.0, 1.5)
        applied = law.applied  # what the next period applies: this command
        assert applied == u == 1.5
        # the plant applies the previous command over this period (one-period delay)
        prev = 1.5 if _ else 0.0
        theta, omega = (tr.p11 * theta + tr.p12 * omega + tr.g1 * prev,
                        tr.p21 * theta + tr.p22 * omega + tr.g2 * prev)
    law.observe(theta, omega)
    assert law.theta_hat == pytest.approx(theta, abs=1e-9)
    assert law.omega_hat == pytest.approx(omega, abs=1e-7)
    pt, pw = law.predict()
    assert pt == pytest.approx(tr.p11 * theta + tr.p12 * omega + tr.g1 * 1.5, abs=1e-9)
    assert pw == pytest.approx(tr.p21 * theta + tr.p22 * omega + tr.g2 * 1.5, abs=1e-7)



def test_the_prior_takes_the_torque_the_drive_reports_applied(designs):
    """A period driven by something else than the command: the prediction follows the drive.

    The law believes it held its 1.5 N*m command over the period; the drive applied
    ``truth`` (a forecast entry, the brake). Reported, the prior is the exact prediction under
    what was applied (zero innovation); not reported (NaN) the innovation is ``Γ`` times the
    difference; a report within EFFORT_TOLERANCE of the command counts as the command.
    """
    d, _ = designs
    tr = transition(BEATER.inertia, BEATER.damping, BEATER.shaft_stiffness, d.period)

    def period(truth, effort):
        law = ControlLaw(d, BEATER.torque_limit, 10.0, 'feedforward_only')
        law.reset(0.01, 0.2, applied=1.5)
        law.command(0.0, 0.0, 1.5)  # the prior of the next state: under 1.5 N*m held
        assert law.prior_torque == 1.5
        law.take_applied(effort)
        law.observe(tr.p11 * 0.01 + tr.p12 * 0.2 + tr.g1 * truth,
                    tr.p21 * 0.01 + tr.p22 * 0.2 + tr.g2 * truth)
        return law.innovation, law.substituted

    innovation, count = period(5.0, 5.0)
    assert innovation == pytest.approx(0.0, abs=1e-12) and count == 1
    innovation, count = period(5.0, math.nan)
    assert count == 0 and innovation == pytest.approx(tr.g2 * 3.5, rel=1e-9)
    innovation, count = period(1.5 + 5e-5, 1.5 + 5e-5)
    assert count == 0 and innovation == pytest.approx(tr.g2 * 5e-5, rel=1e-6)


def test_modes(designs):
    d, _ = designs
    law = ControlLaw(d, 40.0, 10.0, 'off')
    law.observe(0.0, 0.0)
    assert law.command(0.1, 0.0, 12.0) == 0.0
    law.mode = 'feedforward_only'
    assert law.command(0.1, 0.0, 12.0) == 12.0
    assert law.command(0.1, 0.0, 90.0) == 40.0 and law.saturated
    with pytest.raises(ValueError, match='mode'):
        law.mode = 'open'


def test_anti_windup_stops_the_integral_under_saturation(designs):
    d, _ = designs
    limit, int_limit = 40.0, 10.0
    law = ControlLaw(d, limit, int_limit, 'closed_loop')
    law.reset(0.0, 0.0)
    # a reference far ahead that the (held) beater cannot follow: the command saturates
    integrals, clamped = [], []
    for _ in range(400):
        law.observe(0.0, 0.0)
        u = law.command(0.5, 0.0, 30.0)
        assert abs(u) <= limit
        integrals.append(law.integral)
        clamped.append(law.clamped)
    assert law.saturated
    assert all(clamped[1:])
    # first step integrates (the command was not yet saturated by it), then it freezes
    assert integrals[-1] == integrals[1]
    assert abs(integrals[-1]) <= int_limit
    # without saturation the integral is clamped to its limit
    law2 = ControlLaw(d, 1e6, int_limit, 'closed_loop')
    law2.reset(0.0, 0.0)
    for _ in range(4000):
        law2.observe(0.0, 0.0)
        law2.command(-0.01, 0.0, 0.0)
    assert law2.integral == pytest.approx(-int_limit)
    assert law2.clamped
    # recovery: once the error goes, the command leaves saturation at once (the frozen
    # integral is small: no wound-up torque to unwind)
    law.observe(0.0, 0.0)
    assert abs(law.command(law.theta_hat, law.omega_hat, 0.0)) < 0.5 * limit


def test_swap_is_bumpless_and_then_uses_the_new_gains(designs):
    d1, d2 = designs
    a = ControlLaw(d1, 40.0, 10.0, 'closed_loop')
    b = ControlLaw(d1, 40.0, 10.0, 'closed_loop')
    naive = None
    rng = np.random.default_rng(3)
    ua, ub, un = [], [], []
    for k in range(60):
        y = (0.01 * math.sin(0.2 * k) + 1e-4 * rng.standard_normal(),
             0.2 * math.cos(0.2 * k))
        ref = (0.01 * math.sin(0.2 * k + 0.3), 0.2 * math.cos(0.2 * k + 0.3))
        if k == 30:
            b.swap(d2)
            naive = ControlLaw(d2, 40.0, 10.0, 'closed_loop')
            naive.reset(0.0, 0.0)
            for name in ('prior_theta', 'prior_omega', 'applied', 'feedback_prev', 'integral'):
                setattr(naive, name, getattr(a, name))
        for law, out in ((a, ua), (b, ub)):
            law.observe(*y)
            out.append(law.command(*ref, 1.0))
        if naive is not None:
            naive.observe(*y)
            un.append(naive.command(*ref, 1.0))
    assert ub[:31] == pytest.approx(ua[:31], abs=1e-12)  # identical up to and at the swap
    assert b.design is d2
    assert max(abs(x - y) for x, y in zip(ua[31:], ub[31:])) > 1e-3  # new gains act
    step_b = abs(ub[30] - ub[29])
    step_naive = abs(un[0] - ub[29])
    assert step_naive > 10 * step_b  # a plain gain swap would have jumped (17x here)


def run_loop(ctrl, model, periods, at=None):
    """The lockstep loop of docs/CONTRACT.md, continuing from the model's time."""
    held = getattr(model, 'held', 0.0)
    pending = getattr(model, 'pending', [])
    k0 = round(model.time / 1e-3)
    out = []
    for i in range(periods):
        k = k0 + i
        if at is not None and i in at:
            at[i]()
        for rec in pending:
            ctrl.on_impact(rec)
        cmd = ctrl.update(k * 1e-3, model.theta, model.omega, model.shaft.angle,
                          model.shaft.speed)
        out.append(cmd)
        pending = []
        for _ in range(2):
            pending.extend(model.step(held))
        held = cmd.torque
    model.held, model.pending = held, pending
    return out


def test_controller_redesign_is_bumpless_and_refusal_keeps_the_old_design():
    shaft = ShaftParams(picks_per_minute=300)
    profile = ProfileParams()
    ctrl = BeatupController(BEATER, profile, FEEDBACK, shaft_speed=shaft.speed)
    ctrl.start()
    model = LoomModel(BEATER, shaft, 5e-4)
    old_report = ctrl.report
    refused = []

    def bad():
        with pytest.raises(DesignRefused):
            ctrl.redesign(dataclasses.replace(FEEDBACK, min_phase_margin=85.0))
        refused.append(ctrl.report)

    def good():
        ctrl.redesign(dataclasses.replace(FEEDBACK, weight_torque=4.0, weight_integral=3e8))

    swap = 262  # mid-rise of pick 1 (rise 230..300 ms): the feedback is working
    out = run_loop(ctrl, model, 400, at={150: bad, swap: good})
    assert refused[0] is old_report
    assert ctrl.report is not old_report and ctrl.report.accepted
    u = np.array([c.torque for c in out])
    flags = np.array([c.flags for c in out])
    assert flags[swap] & Flags.REDESIGNED
    steps = np.abs(np.diff(u))
    # the step at the swap is no larger than the steps around it
    assert steps[swap - 1] <= 1.5 * max(steps[swap - 6:swap - 1].max(), 1e-3)


def test_controller_stop_comes_to_rest_then_zero_torque():
    shaft = ShaftParams(picks_per_minute=300)
    ctrl = BeatupController(BEATER, ProfileParams(), FEEDBACK)
    model = LoomModel(BEATER, shaft, 5e-4)
    idle = run_loop(ctrl, model, 5)
    assert all(c.torque == 0.0 and c.flags & Flags.IDLE for c in idle)
    ctrl.start()
    run_loop(ctrl, model, 260)  # into the rise of pick 1
    ctrl.stop()
    out = run_loop(ctrl, model, 300)
    assert out[0].flags & Flags.STOPPING and out[0].flags & Flags.REPLANNED
    assert ctrl.stopped
    assert out[-1].torque == 0.0 and out[-1].flags & Flags.STOPPED
    assert abs(model.theta - ProfileParams().back_position) < 1e-3
    assert abs(model.omega) < 0.05
    assert max(abs(c.torque) for c in out) <= BEATER.torque_limit


def test_controller_start_stop_sequences():
    shaft = ShaftParams(picks_per_minute=600)
    ctrl = BeatupController(BEATER, ProfileParams(), FEEDBACK)
    model = LoomModel(BEATER, shaft, 5e-4)
    ctrl.start()
    ctrl.stop()  # cancels the start not yet taken up
    assert all(c.flags & Flags.IDLE for c in run_loop(ctrl, model, 3))
    ctrl.start()
    run_loop(ctrl, model, 150)  # 3..153 ms: contacts at 50 and 150 ms (picks 0 and 1)
    assert ctrl.state == 'running' and model.impact_count == 2
    ctrl.stop()
    ctrl.start()  # cancels the stop not yet taken up
    run_loop(ctrl, model, 100)  # contact at 250 ms
    assert ctrl.state == 'running' and model.impact_count == 3
    ctrl.stop()  # at 253 ms, in the return
    run_loop(ctrl, model, 200)
    assert ctrl.stopped and model.impact_count == 3
    ctrl.start()  # at 453 ms: waits for pick 5, whose rise has not begun
    out = run_loop(ctrl, model, 300)  # contacts at 550, 650 and 750 ms
    assert ctrl.state == 'running'
    assert model.impact_count == 6
    assert max(abs(c.torque) for c in out) < BEATER.torque_limit


def test_profile_change_takes_effect_at_the_next_pick_and_infeasible_is_refused():
    from beatup_control.profile import InfeasibleProfile
    shaft = ShaftParams(picks_per_minute=600)
    profile = ProfileParams()
    ctrl = BeatupController(BEATER, profile, FEEDBACK, shaft_speed=shaft.speed)
    model = LoomModel(BEATER, shaft, 5e-4)
    records = []
    model_step = model.step

    def step(torque):
        out = model_step(torque)
        records.extend(out)
        return out

    model.step = step
    ctrl.start()
    run_loop(ctrl, model, 160)  # contacts at 50, 150 ms; now in pick 1's return
    with pytest.raises(InfeasibleProfile, match='rise window'):
        ctrl.set_profile(dataclasses.replace(profile, rise_fraction=0.2), shaft.speed)
    assert ctrl.profile is profile
    faster = dataclasses.replace(profile, beat_up_velocity=4.0)
    ctrl.set_profile(faster, shaft.speed)
    run_loop(ctrl, model, 200)  # contacts at 250, 350 ms
    v = [r.velocity_before for r in records]
    assert v[1] == pytest.approx(3.0, rel=0.01)  # pick 1 unchanged
    assert v[2] == pytest.approx(4.0, rel=0.01) and v[3] == pytest.approx(4.0, rel=0.01)
    assert ctrl.generator.profile is faster
