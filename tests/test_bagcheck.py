"""beatup_control.tools.bagcheck: what a bag misses of its run, found from the bag alone.

Bags built as arrays (a loom at 1 kHz, 300 ppm: 200 states a pick) or written by
tests/synthetic_bag.py with parts left out; the truth is what was left out.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from synthetic_bag import write_synthetic_bag

from beatup_control.tools.bagcheck import TOLERANCE, check_bag, pick_ranges
from beatup_control.tools.bagdata import BagData, Commands, JointStates, Reference, read_bag
from beatup_control.tools.report import _on, bag_metrics

T = 1e-3
OMEGA = 2 * math.pi * 300 / 60  # rad/s
EPOCH = 1_797_457_957.8  # a realtime stamp [s]: float seconds resolve ~0.2 µs here


def array_bag(n=1400, t0=0.0, angle0=0.0, keep=None, stamp_jumps=(), refs=None, cmds=None):
    """``n`` states; ``keep`` selects those in the bag; ``stamp_jumps`` = {k: periods skipped}
    (a realtime overrun: stamps move on, the shaft does not)."""
    k = np.arange(n)
    offset = np.zeros(n)
    for at, skipped in dict(stamp_jumps).items():
        offset[at:] += skipped
    t = t0 + (k + offset) * T
    angle = angle0 + OMEGA * T * k
    keep = np.ones(n, dtype=bool) if keep is None else keep
    js = JointStates(t[keep], np.zeros(keep.sum()), np.zeros(keep.sum()), np.zeros(keep.sum()),
                     angle[keep], np.full(keep.sum(), OMEGA))
    tc = t[keep] if cmds is None else t[cmds]
    tr = t[keep] if refs is None else t[refs]
    commands = Commands(tc, np.zeros(tc.size))
    reference = Reference(tr, *(np.zeros(tr.size),) * 8)
    return BagData(Path('bag'), '', {}, js, commands, reference, [], [])


def picks_of(data):
    return bag_metrics(data).pick


def test_a_whole_bag_and_one_with_short_holes_are_complete():
    data = array_bag()
    c = check_bag(data, picks_of(data))
    assert not c.partial and c.complete.all() and c.run_start_whole and c.first_pick == 0
    # holes of up to TOLERANCE (10 periods): the first command of a realtime run comes one
    # state late, a controller lags a few states, a recorder joins a few states late
    n = 1400
    cmds = np.ones(n, dtype=bool)
    cmds[0] = False
    cmds[500:510] = False
    keep = np.arange(n) >= 9
    data = array_bag(keep=keep, cmds=cmds & keep)
    c = check_bag(data, picks_of(data))
    assert not c.partial, c.lines()
    assert c.first_pick == 0 and c.run_start_whole


def test_overrun_moves_stamps_not_the_shaft_and_is_not_a_gap():
    data = array_bag(t0=EPOCH, stamp_jumps={300: 46, 900: 202})
    c = check_bag(data, picks_of(data))
    assert not c.partial, c.lines()


@pytest.mark.parametrize('t0', [0.0, EPOCH])
def test_states_missing_inside_joint_states_are_a_gap(t0):
    n = 1400
    keep = np.ones(n, dtype=bool)
    keep[650:661] = False  # 11 states: 11 ms > 10 ms, in pick 3 (states 600-799)
    data = array_bag(t0=t0, keep=keep)
    c = check_bag(data, picks_of(data))
    (f,) = c.findings
    assert (f.topic, f.kind, f.missing, f.first_pick, f.picks) == (
        '/joint_states', 'gap', 11, 3, (3,))
    assert f.seconds == pytest.approx(0.011, rel=1e-3)
    assert c.incomplete_picks == (3,)
    keep[660] = True  # 10 states: within the tolerance
    data = array_bag(t0=t0, keep=keep)
    assert not check_bag(data, picks_of(data)).partial


def test_mid_run_start_from_the_shaft_angle():
    # the recorder joined at state 1050: pick 5, 50 states into it
    data = array_bag(n=2000, angle0=OMEGA * T * 1050, t0=EPOCH)
    c = check_bag(data, picks_of(data))
    (f,) = c.findings
    assert f.kind == 'mid-run start' and f.first_pick == 5 and f.seconds == pytest.approx(1.05)
    assert f.picks == (5,) and not c.run_start_whole
    assert 'first state is in pick 5, at least 1.050 s after' in f.describe(c.t0)
    # joined at a pick's first state: the run's start is missing, that pick is whole
    data = array_bag(n=2000, angle0=OMEGA * T * 1000)
    c = check_bag(data, picks_of(data))
    assert [f.kind for f in c.findings] == ['mid-run start'] and c.findings[0].picks == ()
    assert c.complete.all() and not c.run_start_whole


def test_late_start_gap_and_early_end_of_the_per_state_topics():
    n = 2000
    refs = np.ones(n, dtype=bool)
    refs[:250] = False       # starts late: picks 0-1
    refs[1210:1240] = False  # a gap in pick 6
    cmds = np.ones(n, dtype=bool)
    cmds[1900:] = False      # ends early in pick 9 (the last, incomplete pick)
    data = array_bag(n=n, t0=EPOCH, refs=refs, cmds=cmds)
    c = check_bag(data, picks_of(data))
    got = [(f.topic, f.kind, f.missing, f.first_pick, f.picks) for f in c.findings]
    assert got == [('/joint_commands', 'early end', 100, 9, ()),
                   ('/beater/reference', 'late start', 250, 0, (0, 1)),
                   ('/beater/reference', 'gap', 30, 6, (6,))]
    assert c.incomplete_picks == (0, 1, 6)
    assert check_bag(data, picks_of(data), tolerance=0.5).incomplete_picks == ()


def test_a_loom_standing_still_until_the_first_command_is_not_a_late_start():
    # loom_sim start_on_command: 3000 states at rest (shaft at 0, speed 0) before the
    # controller's first command, then the run; commands and references from the first
    # command on. A loom at rest that has moved before is not waiting: that stays a gap.
    wait, n = 3000, 1400
    t = EPOCH + np.arange(wait + n) * T
    angle = np.r_[np.zeros(wait), OMEGA * T * np.arange(n)]
    speed = np.r_[np.zeros(wait), np.full(n, OMEGA)]
    zeros = np.zeros(t.size)
    js = JointStates(t, zeros, zeros, zeros, angle, speed)
    answered = t[wait - 1:]  # the first command answers the last state at rest
    data = BagData(Path('bag'), '', {}, js, Commands(answered, np.zeros(answered.size)),
                   Reference(answered, *(np.zeros(answered.size),) * 8), [], [])
    c = check_bag(data, picks_of(data))
    assert not c.partial, c.lines()
    late = t[wait + 20:]  # ... but a controller 20 states late once the loom moves is late
    data = BagData(Path('bag'), '', {}, js, Commands(late, np.zeros(late.size)),
                   Reference(answered, *(np.zeros(answered.size),) * 8), [], [])
    (f,) = check_bag(data, picks_of(data)).findings
    assert (f.topic, f.kind, f.missing) == ('/joint_commands', 'late start', wait + 20)


def test_a_missing_reference_is_nan_not_the_next_one_at_epoch_stamps():
    refs = np.ones(1400, dtype=bool)
    refs[700:740] = False
    data = array_bag(t0=EPOCH, refs=refs)
    pm = bag_metrics(data)
    # pick 3 holds 160 references of 200: its RMS is over those (all zero here), not NaN
    assert np.isfinite(pm.tracking_rms).all() and pm.tracking_rms[3] == 0.0
    reference = data.reference
    nominal = _on(data.joint_states.t, reference.t, reference.nominal_position)
    assert np.isnan(nominal[700:740]).all() and np.isfinite(nominal[:700]).all()


def test_impacts_missing_from_the_loom_count(tmp_path):
    write_synthetic_bag(tmp_path / 'late', picks=8, feedback=False,
                        topic_start={'beater/impact': 400})
    data = read_bag(tmp_path / 'late')
    c = check_bag(data, picks_of(data))
    (f,) = c.findings
    assert f.topic == '/beater/impact' and f.kind == 'impacts missing'
    # the impacts of picks 0 and 1 are missing; the loom's status at pick 5 counts them
    assert f.missing >= 1 and f.picks == (0, 1)
    write_synthetic_bag(tmp_path / 'whole', picks=8, feedback=False)
    data = read_bag(tmp_path / 'whole')
    assert not check_bag(data, picks_of(data)).partial


def test_two_runs_in_one_bag_leave_no_pick_complete(tmp_path):
    one = array_bag(n=1000)
    js = one.joint_states
    # a second loom, 0.3 s further on, whose states arrive in between (another DDS domain's
    # loom on the same topic)
    order = np.argsort(np.concatenate([np.arange(1000), np.arange(1000) + 0.5]), kind='stable')
    fields = ('t', 'theta', 'omega', 'effort', 'shaft_angle', 'shaft_speed')
    other = {'t': js.t + 0.3, 'shaft_angle': js.shaft_angle + OMEGA * 0.3}
    both = JointStates(*(np.concatenate([getattr(js, f), other.get(f, getattr(js, f))])[order]
                         for f in fields))
    data = BagData(Path('bag'), '', {}, both, one.commands, one.reference, [], [])
    c = check_bag(data, picks_of(data))
    (f,) = c.findings
    assert f.kind == 'several runs' and f.missing == 999 and not c.complete.any()
    assert 'goes back in time 999 time(s)' in f.describe(c.t0)
    from beatup_control.tools.report import write_report
    result = write_report([data], tmp_path)
    assert result.table.value('picks', 'bag') == 0
    assert all(met == (None,) for _, met in result.table.goals)
    assert 'No complete pick: no goal is assessed' in result.report.read_text()


def test_pick_ranges():
    assert pick_ranges([5, 0, 1, 2, 7, 8]) == '0-2, 5, 7-8'
    assert pick_ranges([]) == '' and TOLERANCE == 0.01
