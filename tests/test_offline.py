"""The offline closed loop meets the goals (on shorter runs than the bench)."""

import math

import numpy as np
import pytest

from beatup_control.controller import Flags
from beatup_control.metrics import goals
from beatup_control.offline import markdown_table, run
from beatup_control.params import FeedbackParams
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
