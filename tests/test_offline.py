"""The offline closed loop meets the goals (on shorter runs than the bench)."""

import dataclasses
import math

import numpy as np
import pytest

from beatup_control.controller import Flags
from beatup_control.metrics import GOALS, goals
from beatup_control.offline import markdown_table, run
from beatup_control.params import FeedbackParams, LearningParams
from beatup_control.tools.offline_cli import main
from beatup_sim.model import BeaterParams, ShaftParams

BEATER = BeaterParams()
PICKS = 120


@pytest.fixture(scope='module', params=[300.0, 600.0])
def closed(request):
    """Closed loop, default parameters, the loom running up from rest in 1 s."""
    shaft = ShaftParams(picks_per_minute=request.param, run_up_time=1.0)
    return run(BEATER, shaft, picks=PICKS)


def test_closed_loop_meets_the_bounds(closed):
    s = closed.summary()
    assert s.picks == PICKS and s.picks_without_impact == 0
    assert s.secondary_impacts_after_skip == 0
    assert s.settling_max <= 0.25  # of the pick period, every pick
    assert s.impact_velocity_cv <= 0.01
    assert abs(s.growth_factor) <= 0.95
    assert s.torque_peak <= BEATER.torque_limit and s.saturated_share == 0.0
    assert s.demand_peak <= BEATER.torque_limit
    assert s.from_rest
    assert s.starting_mark <= 0.02  # every pick from the first, during the run-up too
    assert all(goals(s, BEATER.torque_limit).values())
    # the beat-up velocity is the one asked for (within 1 %)
    assert s.impact_velocity_mean == pytest.approx(closed.profile.beat_up_velocity, rel=0.01)
    # one re-plan per impact, no saturation; a window may be missed (flagged late) only
    # while the shaft is still accelerating (a return window shrinking under a relock)
    assert closed.counters['replans'] == len(closed.impacts)
    late = closed.t[(closed.flags & Flags.LATE) != 0]
    assert np.all(late < closed.shaft.run_up_time)
    assert not np.any(closed.flags & Flags.SATURATED)


def test_lockstep_delay_of_one_period(closed):
    # the torque applied over the period after state k is the command answering state k-1
    np.testing.assert_array_equal(closed.torque[1:], closed.command[:-1])
    assert closed.torque[0] == 0.0
    np.testing.assert_allclose(np.diff(closed.t), closed.feedback.period, rtol=1e-9)


def test_impact_seen_in_the_state_before_its_record():
    """Record after the post-impact state (other message order): inferred, same bounds."""
    shaft = ShaftParams(picks_per_minute=600.0, run_up_time=1.0)
    r = run(BEATER, shaft, picks=40, impacts_first=False)
    s = r.summary()
    assert r.counters['detected'] == len(r.impacts)
    assert r.counters['duplicates'] == len(r.impacts)  # the records came after: not re-used
    assert all(goals(s, BEATER.torque_limit).values())
    # either order gives the same commands, bit for bit
    usual = run(BEATER, shaft, picks=40)
    assert usual.counters['detected'] == 0
    np.testing.assert_array_equal(r.command, usual.command)


def test_baseline_runs_open_loop_on_the_same_scenario():
    shaft = ShaftParams(picks_per_minute=300.0, run_up_time=1.0)
    base = run(BEATER, shaft, feedback=FeedbackParams(mode='feedforward_only'), picks=30)
    assert base.counters['replans'] == 0
    # the torque is the nominal feedforward only (the same reference, no feedback)
    s = base.summary()
    assert s.picks == 30
    assert math.isfinite(s.impact_velocity_mean)
    assert np.all(np.abs(base.command) <= BEATER.torque_limit)
    np.testing.assert_array_equal(base.reference_position, base.nominal_position)


def test_runs_are_deterministic():
    shaft = ShaftParams(picks_per_minute=600.0)
    a = run(BEATER, shaft, picks=8)
    b = run(BEATER, shaft, picks=8)
    np.testing.assert_array_equal(a.command, b.command)
    assert a.impacts == b.impacts


@pytest.mark.parametrize('ppm, run_up', [(300.0, 0.0), (600.0, 1.0)])
def test_the_plain_loop_is_the_general_loop_without_its_branches(ppm, run_up):
    # run() takes a copy of its loop without hook, sensor, losses, forecast and timing (the
    # speed of the common case); a hook that does nothing sends the same run down the
    # general loop, which must give the same run bit for bit.
    shaft = ShaftParams(picks_per_minute=ppm, run_up_time=run_up)
    plain = run(shaft=shaft, picks=8)
    general = run(shaft=shaft, picks=8, hook=lambda k, ctrl, model: None)
    for field in ('t', 'theta', 'omega', 'reference_position', 'reference_velocity',
                  'nominal_position', 'nominal_velocity', 'torque', 'command', 'shaft_angle',
                  'shaft_speed', 'flags', 'demand'):
        np.testing.assert_array_equal(getattr(plain, field), getattr(general, field), field)
    assert plain.impacts == general.impacts and plain.counters == general.counters
    assert plain.learning == general.learning


def test_table_and_cli(capsys):
    shaft = ShaftParams(picks_per_minute=600.0)
    runs = {'600 ppm': {'closed_loop': run(BEATER, shaft, picks=12)}}
    table = markdown_table(runs, BEATER.torque_limit)
    assert table.startswith('| metric | unit | 600 ppm closed_loop |')
    assert '| goal: no growth (pick-to-pick factor <= 0.95) | | yes |' in table
    # at speed from the first state: no start from rest, so no starting mark shown
    assert '| goal: no starting mark (<= 2 % of the set velocity, from rest) | | **no** |' in table
    assert main(['--ppm', '600', '--picks', '6', '--quiet']) == 0
    out = capsys.readouterr().out
    assert '600 ppm closed_loop' in out and '600 ppm feedforward_only' in out


#: goal -> (the loom's truth, shaft, feedback, what the controller is told, picks): a run
#: built to fail that goal (the nominal closed loop meets every goal, tests above).
_FEEDFORWARD = FeedbackParams(mode='feedforward_only')
FAILING_RUNS = {
    # the cloth 50 mrad nearer than the controller believes: the beater chatters on it
    GOALS[0]: (dataclasses.replace(BEATER, fell_position=BEATER.fell_position - 0.05),
               ShaftParams(run_up_time=0.0), FeedbackParams(), BEATER, 20),
    # no feedback: the rebound is never brought back onto the reference
    GOALS[1]: (BEATER, ShaftParams(run_up_time=0.0), _FEEDFORWARD, BEATER, 20),
    GOALS[2]: (BEATER, ShaftParams(run_up_time=0.0), _FEEDFORWARD, BEATER, 20),
    # no feedback, a lively rebound (e = 0.9) at 200 ppm: a pick-to-pick oscillation
    GOALS[3]: (dataclasses.replace(BEATER, impact_model='newton', restitution=0.9),
               ShaftParams(picks_per_minute=200.0, run_up_time=0.0), _FEEDFORWARD, BEATER,
               40),
    # a drive limited to 20 N*m, below the 22.7 N*m peak of the nominal feedforward, behind a
    # controller told 40 N*m
    GOALS[4]: (dataclasses.replace(BEATER, torque_limit=20.0), ShaftParams(run_up_time=0.0),
               FeedbackParams(), BEATER, 20),
    # the beater 30 % heavier than the controller is told, learning off, from rest
    GOALS[5]: (dataclasses.replace(BEATER, beater_inertia=BEATER.beater_inertia
                                   + 0.3 * BEATER.inertia),
               ShaftParams(run_up_time=1.0), FeedbackParams(), BEATER, 20),
}


@pytest.mark.parametrize('goal', GOALS)
def test_each_goal_fails_on_a_run_built_to_fail_it(goal):
    truth, shaft, feedback, told, picks = FAILING_RUNS[goal]
    r = run(truth, shaft, feedback=feedback, picks=picks, controller_beater=told,
            learning=LearningParams(learning=False))
    s = r.summary()
    met = goals(s, truth.torque_limit)
    print(f'\n{goal}: {s}')
    assert not met[goal]
    if goal == GOALS[5]:
        assert s.from_rest and s.starting_mark > 0.02  # measured, not "no start shown"
    if goal == GOALS[4]:
        assert s.saturated_share > 0.0  # applied at the limit, not only asked for
