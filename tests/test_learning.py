"""Learning the loom: the least-squares model pick by pick, its freezes, and the goals it wins."""

import dataclasses
import json
import math

import numpy as np
import pytest

from beatup_control.controller import BeatupController
from beatup_control.learning import ModelLearner
from beatup_control.metrics import GOALS, goals
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.tools.offline_cli import main
from beatup_sim.faults import GapInjector
from beatup_sim.model import BeaterParams, LoomModel, ShaftParams

NOMINAL = BeaterParams()
J0 = NOMINAL.inertia
#: The loom 30 % heavier than the controller is told.
HEAVY = dataclasses.replace(NOMINAL, beater_inertia=NOMINAL.beater_inertia + 0.3 * J0)
OFF = LearningParams(learning=False)
T = 1e-3


def free_motion(beater, picks=3, samples=200, seed=0):
    """Free motion of the model under a torque rich in J, c and K terms, state per period."""
    model = LoomModel(dataclasses.replace(beater, fell_position=1.5, max_displacement=1.5),
                      ShaftParams(), T / 2)
    rng = np.random.default_rng(seed)
    u = 5.0 * np.sin(2 * np.pi * 7 * T * np.arange(picks * samples)) + rng.normal(
        0, 1.0, picks * samples)
    states = []
    for k in range(picks * samples):
        states.append((model.theta, model.omega, u[k]))
        model.step(u[k])
        model.step(u[k])
    return states


def feed(learner, states, samples=200, speed=31.4):
    """Hand the states to the learner as the controller does: torque held over the next."""
    for k, (th, om, u) in enumerate(states):
        learner.pick(k // samples, speed, True)
        learner.sample(th, om, u, True)
    learner.pick(len(states) // samples, speed, True)


def test_one_pick_of_exact_data_fits_the_truth():
    learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                           LearningParams(learning_gain=1.0))
    feed(learner, free_motion(HEAVY, picks=2))
    j, c, k = learner.last_fit
    # the regression is the physics: the trapezoid ∫θ dt holds K T²/12 of the J column
    # (2.5e-6 kg m², 1.3e-4 of this J), which the fit adds back; what is left is O(T⁴)
    assert j == pytest.approx(HEAVY.inertia, rel=1e-6)
    assert k == pytest.approx(HEAVY.shaft_stiffness, rel=1e-6)
    assert c == pytest.approx(HEAVY.damping, rel=1e-4)
    assert learner.estimate == pytest.approx(learner.last_fit)  # λ = 1: in one pick


def substituted(beater, picks=2, samples=200, every=17, seed=1):
    """Free motion where the drive applies 2 N·m more than commanded one period in ``every``.

    Returns (θ, θ', command, reported effort over the period that ended at the state).
    """
    model = LoomModel(dataclasses.replace(beater, fell_position=1.5, max_displacement=1.5),
                      ShaftParams(), T / 2)
    rng = np.random.default_rng(seed)
    n = picks * samples
    u = 5.0 * np.sin(2 * np.pi * 7 * T * np.arange(n)) + rng.normal(0, 1.0, n)
    states, effort = [], math.nan
    for k in range(n):
        states.append((model.theta, model.omega, u[k], effort))
        applied = u[k] + (2.0 if k % every == every - 1 else 0.0)
        model.step(applied)
        model.step(applied)
        effort = model.applied_torque
    return states


def test_periods_the_loom_did_not_apply_the_command_are_left_out():
    """The drive applies something else now and then: the reported effort tells."""
    fits = {}
    for reported in (False, True):
        learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                               LearningParams(learning_gain=1.0))
        for k, (th, om, u, effort) in enumerate(substituted(HEAVY)):
            learner.pick(k // 200, 31.4, True)
            learner.sample(th, om, u, True, effort if reported else math.nan)
        learner.pick(2, 31.4, True)
        fits[reported] = learner.last_fit, learner.periods_substituted
    (j_own, _, _), n_own = fits[False]
    (j_rep, c_rep, k_rep), n_rep = fits[True]
    # regressed on its own commands the fit is off by far more than the data's error ...
    assert abs(j_own / HEAVY.inertia - 1) > 1e-3 and n_own == 0
    # ... on the reported effort, the substituted periods are out and the fit is exact
    assert n_rep == 23  # periods 16, 33, ..., 390: one in 17 of the 399 the learner saw
    assert j_rep == pytest.approx(HEAVY.inertia, rel=1e-6)
    assert k_rep == pytest.approx(HEAVY.shaft_stiffness, rel=1e-6)


def test_a_reported_effort_equal_to_the_command_changes_nothing():
    """The topic_based_ros2_control convention (no effort) and an exact report: same bits."""
    states = free_motion(HEAVY, picks=2)
    out = []
    for reported in (False, True):
        learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                               LearningParams())
        previous = math.nan
        for k, (th, om, u) in enumerate(states):
            learner.pick(k // 200, 31.4, True)
            learner.sample(th, om, u, True, previous if reported else math.nan)
            previous = u
        learner.pick(2, 31.4, True)
        out.append((learner.last_fit, learner.estimate, learner.periods_substituted))
    assert out[0] == out[1] and out[0][2] == 0


@pytest.mark.parametrize('horizon', [0, 5])
def test_lost_commands_bias_the_regression_on_own_commands_not_on_the_reported(horizon):
    """Offline lockstep loop, 5 commands lost every 97: forecast entries, hold and brake.

    Horizon 0: the drive holds the last command, then brakes (command_timeout 3 ms).
    Regressed on its own commands the learned J is off by 5 % or more in the worst pick from
    pick 10 on (measured: 27 %); on the torque the loom reports, the substituted periods are
    left out and J is exact to 1e-6 in every pick (measured: 6e-9).

    Horizon 5: the drive applies the forecast entries, which go through the impact (the
    re-plan after it foreseen), so they are what the controller commanded to within
    ``EFFORT_TOLERANCE`` even where a gap holds an impact: no period is substituted and J is
    exact to 1e-6 on its own commands too (measured 6e-9; a forecast that foresees no impact
    left 0.025 % and 3 substituted periods).
    """
    shaft = ShaftParams(picks_per_minute=300.0, run_up_time=0.0)
    worst = {}
    for reported in (False, True):
        models = {}

        def hook(k, ctrl, model, models=models):
            models[model.shaft.pick] = ctrl.model[0]
        r = run(NOMINAL, shaft, picks=30, horizon=horizon, lose=GapInjector(5, 97, start=500),
                report_effort=reported, hook=hook)
        worst[reported] = max(abs(j / NOMINAL.inertia - 1) for n, j in models.items()
                              if n >= 10)
        assert r.learning['picks_learned'] >= 25
        if reported:
            assert (r.learning['periods_substituted'] > 0) == (horizon == 0)
    if horizon == 0:
        assert worst[False] > 0.05
    else:
        assert worst[False] < 1e-6
    assert worst[True] < 1e-6


def test_the_error_shrinks_by_one_minus_the_gain_each_pick():
    lam = 0.3
    learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                           LearningParams(learning_gain=lam))
    states = free_motion(HEAVY, picks=6)
    errors = []
    for n in range(6):
        feed(learner, states[n * 200:(n + 1) * 200])
        errors.append(learner.estimate[0] - HEAVY.inertia)
    # the first pick is the pick the learner first saw: 5 updates
    ratios = np.array(errors[1:]) / np.array(errors[:-1])
    np.testing.assert_allclose(ratios, 1 - lam, rtol=2e-2)


def test_bounds_hold_the_estimate():
    p = LearningParams(learning_range=0.1)
    learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T, p)
    feed(learner, free_motion(HEAVY, picks=4))
    assert learner.estimate[0] == pytest.approx(1.1 * NOMINAL.inertia)  # J 30 % off: clamped


def test_frozen_while_the_speed_changes_and_after_lost_states():
    learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                           LearningParams())
    states = free_motion(HEAVY, picks=2)
    for k, (th, om, u) in enumerate(states):
        learner.pick(k // 200, 31.4 + 0.01 * k, True)  # a run-up
        learner.sample(th, om, u, True)
    learner.pick(2, 31.4, True)
    assert learner.picks_learned == 0 and learner.estimate == learner.given
    learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                           LearningParams())
    for k, (th, om, u) in enumerate(states[:200]):
        learner.pick(0, 31.4, True)
        learner.sample(th, om, u, True)
        if k == 100:
            learner.lost()
    learner.pick(1, 31.4, True)
    assert learner.picks_learned == 0 and learner.picks_frozen == 1
    # not running: nothing learned either
    feed(learner, states, speed=31.4)
    assert learner.picks_learned > 0
    learner.reset()
    assert learner.estimate == learner.given


@pytest.fixture(scope='module')
def heavy_runs():
    """600 ppm, the loom 30 % heavier than the controller is told: off and on."""
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=1.0)
    return {on: run(HEAVY, shaft, picks=80, controller_beater=NOMINAL,
                    learning=LearningParams(learning=on)) for on in (False, True)}


def test_a_wrong_model_fails_the_goals_and_learning_wins_them_within_50_picks(heavy_runs):
    off, on = heavy_runs[False], heavy_runs[True]
    m_off, m_on = off.metrics(), on.metrics()
    from beatup_control.metrics import PickMetrics, summarize
    late = slice(50, None)

    def last(m):
        return summarize(PickMetrics(*(x[late] for x in m)), set_velocity=3.0)
    s_off, s_on = last(m_off), last(m_on)
    g_off, g_on = goals(s_off, 40.0), goals(s_on, 40.0)
    # learning off: the impact is 25 % fast and the re-plan never settles within 1/4 pick
    assert s_off.impact_velocity_mean > 3.6 and s_off.settling_max > 0.4
    assert not g_off[GOALS[1]]
    # learning on: every goal but the starting mark (this window starts at speed) holds
    assert all(g_on[g] for g in GOALS[:5]), g_on
    assert s_on.impact_velocity_mean == pytest.approx(3.0, rel=0.01)
    assert on.learning['model'][0] == pytest.approx(HEAVY.inertia, rel=0.01)
    assert off.learning['model'][0] == NOMINAL.inertia
    # a start from rest with the wrong model leaves a mark the learning takes away later
    assert off.summary().starting_mark > 0.02


def test_the_demand_fails_the_torque_goal_when_the_limit_is_tight(heavy_runs):
    """The same wrong model, the drive limited to 35 N·m: the feedback asks for more."""
    tight = dataclasses.replace(HEAVY, torque_limit=35.0)
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=1.0)
    r = run(tight, shaft, picks=30, controller_beater=dataclasses.replace(
        NOMINAL, torque_limit=35.0), learning=OFF)
    s = r.summary()
    assert s.saturated_share > 0.0 and s.torque_peak == pytest.approx(35.0)
    assert not goals(s, 35.0)[GOALS[4]]


def test_learning_switches_on_and_off_from_the_given_model():
    ctrl = BeatupController(NOMINAL, ProfileParams(), FeedbackParams(), learning=OFF)
    assert ctrl.learner is None
    ctrl.set_learning(LearningParams())
    assert ctrl.learner is not None and ctrl.model == (NOMINAL.inertia, NOMINAL.damping,
                                                       NOMINAL.shaft_stiffness)
    ctrl.set_learning(OFF)
    assert ctrl.learner is None


def test_restart_forgets_what_was_learned(heavy_runs):
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=1.0)
    restarted = {}

    def hook(k, ctrl, model):
        if model.shaft.pick == 40 and not restarted:
            restarted['before'] = ctrl.model
            ctrl.restart()
            restarted['after'] = ctrl.model
    run(HEAVY, shaft, picks=41, controller_beater=NOMINAL, hook=hook)
    assert restarted['before'][0] == pytest.approx(HEAVY.inertia, rel=0.01)
    assert restarted['after'][0] == NOMINAL.inertia


def test_offline_cli_plant_set_and_json(tmp_path, capsys):
    path = tmp_path / 'out.json'
    assert main(['--ppm', '600', '--picks', '12', '--quiet', '--plant',
                 f'beater_inertia={HEAVY.beater_inertia}', '--set', 'learning=false',
                 '--json', str(path)]) == 0
    doc = json.loads(path.read_text())
    closed = doc['runs']['600 ppm']['closed_loop']
    assert set(closed) >= {'summary', 'goals', 'per_pick'}
    per = closed['per_pick']
    for name in ('impact_velocity', 'settling_time', 'period', 'secondary_impacts',
                 'torque_peak'):
        assert len(per[name]) == 12
    assert closed['learning']['model'][0] == NOMINAL.inertia  # not told the truth
    assert closed['summary']['impact_velocity_mean'] > 3.3  # the heavy loom, unlearned
    base = doc['runs']['600 ppm']['feedforward_only']
    assert None in base['per_pick']['settling_time'] or 'inf' in base['per_pick'][
        'settling_time']
    assert math.isfinite(closed['summary']['torque_peak'])
    with pytest.raises(SystemExit):
        main(['--picks', '2', '--plant', 'weight_position=1'])  # not the loom's


def test_without_faults_the_reported_effort_leaves_the_run_bit_for_bit():
    """Where the loom applied every command, reporting it changes nothing (offline loop)."""
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=1.0)
    runs = [run(HEAVY, shaft, picks=25, controller_beater=NOMINAL, report_effort=reported)
            for reported in (False, True)]
    np.testing.assert_array_equal(runs[0].theta, runs[1].theta)
    np.testing.assert_array_equal(runs[0].torque, runs[1].torque)
    assert runs[0].learning == runs[1].learning
    assert runs[1].learning['periods_substituted'] == 0 and runs[1].learning['picks_learned']


def test_an_effort_that_is_not_the_applied_torque_stops_the_learning():
    """A drive that fills effort with zeros: every period is left out, nothing is learned."""
    learner = ModelLearner(NOMINAL.inertia, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                           LearningParams())
    for k, (th, om, u) in enumerate(free_motion(HEAVY, picks=2)):
        learner.pick(k // 200, 31.4, True)
        learner.sample(th, om, u, True, 0.0)
    learner.pick(2, 31.4, True)
    assert learner.picks_learned == 0 and learner.picks_frozen == 2
    assert learner.estimate == learner.given and learner.periods_substituted > 390


def test_switching_learning_off_is_bumpless():
    """Learning switched off in the dwell of pick 30: no step in the command at the switch.

    The gains and the estimate stay; only the model moves back to the given one, and in the
    dwell the feedforward is ``K θback`` with K learned equal to K given (J is what is off), so
    the command answering the state of the switch is that of the run that goes on learning.
    From there the observer predicts with the given J and the runs part.
    """
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=1.0)
    switched = {}

    def hook(k, ctrl, model):
        if model.shaft.pick == 30 and not switched:
            switched['k'] = k
            assert ctrl.model[0] == pytest.approx(HEAVY.inertia, rel=1e-6)  # learned
            ctrl.set_learning(OFF)
    on = run(HEAVY, shaft, picks=32, controller_beater=NOMINAL)
    off = run(HEAVY, shaft, picks=32, controller_beater=NOMINAL, hook=hook)
    k = switched['k']
    assert off.learning['model'][0] == NOMINAL.inertia
    assert off.command[k] == pytest.approx(on.command[k], abs=1e-9)
    step = abs(off.command[k] - off.command[k - 1])
    assert step == pytest.approx(abs(on.command[k] - on.command[k - 1]), abs=1e-9)
    # (not a run that never differs: the rise after the switch is driven on the given J)
    assert np.abs(off.command[k:] - on.command[k:]).max() > 0.1


def test_the_rows_made_by_columns_are_the_row_by_row_sums_bit_for_bit():
    """The window's rows, made at its end by numpy columns, equal a row a sample by deques.

    The reference is the definition in the module docstring taken one sample at a time (the
    learner before its rows were made by columns): ``m`` periods a row, each sum added from
    its oldest term, the windows broken by invalid samples and by a reported torque that is
    not the command; the normal equations summed row by row in their order. Exact equality.
    """
    from collections import deque

    from beatup_control.learning import EFFORT_TOLERANCE

    m = 10
    learner = ModelLearner(J0, NOMINAL.damping, NOMINAL.shaft_stiffness, T,
                           LearningParams(learning_window=m))
    learner.pick(0, 31.4, True)
    rows, th, om = [], deque(maxlen=m + 1), deque(maxlen=m + 1)
    area, imp = deque(maxlen=m), deque(maxlen=m)
    u_last = theta_last = math.nan
    for k, (theta, omega, applied) in enumerate(free_motion(NOMINAL, picks=2)):
        valid = k % 97 not in (40, 41)  # two windows broken twice
        effort = math.nan
        if k % 5 == 0:
            effort = u_last + (0.5 if k % 145 == 0 else 1e-6)  # reported: as sent, or not
        learner.sample(theta, omega, applied, valid, effort)
        if not valid:
            th.clear(), om.clear(), area.clear(), imp.clear()
            continue
        u = u_last
        if th and effort == effort:
            if abs(effort - u) > EFFORT_TOLERANCE:
                th.clear(), om.clear(), area.clear(), imp.clear()
            else:
                u = effort
        if th:
            area.append(0.5 * T * (theta_last + theta))
            imp.append(T * u)
        th.append(theta)
        om.append(omega)
        theta_last, u_last = theta, applied
        if len(area) == m:
            rows.append((omega - om[0], theta - th[0], sum(area), sum(imp)))
    learner._end_window()
    assert learner._row_count == len(rows) > 300
    assert learner.periods_substituted > 0
    s = [0.0] * 10
    for a, b, c, y in rows:
        for i, (p, q) in enumerate(((a, a), (a, b), (a, c), (b, b), (b, c), (c, c), (a, y),
                                    (b, y), (c, y), (y, y))):
            s[i] += p * q
    assert learner._normal_equations() == s
