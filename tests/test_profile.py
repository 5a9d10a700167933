"""The DRRD reference: Ruckig limits, windows, beat-up velocity, re-plans, stop, run-up."""

import dataclasses
import math

import numpy as np
import pytest

from beatup_common.schema import ParameterError
from beatup_control.params import ProfileParams
from beatup_control.profile import (
    DrrdGenerator,
    InfeasibleProfile,
    RefPoint,
    feedforward,
    max_shaft_speed,
    nominal_drrd,
    plan,
    window_durations,
)
from beatup_sim.model import TWO_PI, BeaterParams

BEATER = BeaterParams()
PROFILE = ProfileParams()
PERIOD = 1e-3


def speed(ppm):
    return ppm * TWO_PI / 60.0


def sample(segment, n=4000):
    """Positions, velocities, accelerations on a fine grid, and the jerk by differences."""
    t = np.linspace(segment.t0, segment.t1, n)
    pts = np.array([segment.at(x) for x in t])
    jerk = np.diff(pts[:, 2]) / np.diff(t)
    return t, pts, jerk


@pytest.mark.parametrize('ppm', [300.0, 600.0])
def test_nominal_drrd_meets_windows_target_and_limits(ppm):
    p = PROFILE
    n = nominal_drrd(p, BEATER, speed(ppm))
    rise_w, ret_w = window_durations(p, speed(ppm))
    assert rise_w == pytest.approx(p.rise_fraction * 60.0 / ppm)
    # windows met exactly (Ruckig minimum_duration), within rounding
    assert n.rise.duration == pytest.approx(rise_w, abs=1e-9)
    assert n.ret.duration == pytest.approx(ret_w, abs=1e-9)
    # rise: from rest at the back position to the fell at the beat-up velocity
    assert n.rise.at(n.rise.t0) == RefPoint(p.back_position, 0.0, 0.0)
    end = n.rise.at(n.rise.t1 - 1e-12)
    assert end.position == pytest.approx(BEATER.fell_position, abs=1e-9)
    assert end.velocity == pytest.approx(p.beat_up_velocity, abs=1e-9)
    # constant-velocity approach on both sides of the nominal contact
    for dt in (-p.approach_time * 0.99, -1e-4, 1e-4, p.approach_time * 0.99):
        q = n.rise.at(n.rise.t1 + dt) if dt < 0 else n.ret.at(n.ret.t0 + dt)
        assert q.velocity == pytest.approx(p.beat_up_velocity, abs=1e-9)
        assert q.acceleration == 0.0
        assert q.position == pytest.approx(BEATER.fell_position + p.beat_up_velocity * dt,
                                           abs=1e-9)
    # return: to rest at the back position at the end of its window
    assert n.ret.at(n.ret.t1) == RefPoint(p.back_position, 0.0, 0.0)
    for seg in (n.rise, n.ret):
        _, pts, jerk = sample(seg)
        assert np.max(np.abs(pts[:, 1])) <= p.max_velocity * (1 + 1e-9)
        assert np.max(np.abs(pts[:, 2])) <= p.max_acceleration * (1 + 1e-9)
        assert np.max(np.abs(jerk)) <= p.max_jerk * (1 + 1e-6)
    # the feedforward stays inside the headroom
    assert n.peak_feedforward <= p.torque_headroom * BEATER.torque_limit
    assert n.peak_feedforward >= feedforward(BEATER, RefPoint(BEATER.fell_position, 0, 0))
    # phase lookup: the nominal contact is at the rise end phase
    contact = n.at_phase(p.rise_end)
    assert contact.position == pytest.approx(BEATER.fell_position, abs=1e-9)
    assert n.at_phase(0.0) == n.at_phase(1.0) == RefPoint(p.back_position, 0.0, 0.0)


def test_infeasible_profiles_are_refused_with_the_reason():
    top = max_shaft_speed(PROFILE, BEATER)
    assert 600 < top * 60 / TWO_PI < 900
    nominal_drrd(PROFILE, BEATER, 0.99 * top)
    with pytest.raises(InfeasibleProfile, match='window'):
        nominal_drrd(PROFILE, BEATER, 1.02 * top)
    with pytest.raises(InfeasibleProfile, match='rise window'):
        nominal_drrd(dataclasses.replace(PROFILE, rise_fraction=0.2), BEATER, speed(600))
    with pytest.raises(InfeasibleProfile, match='return window'):
        nominal_drrd(dataclasses.replace(PROFILE, return_fraction=0.2), BEATER, speed(600))
    with pytest.raises(InfeasibleProfile, match='behind the fell'):
        nominal_drrd(dataclasses.replace(PROFILE, back_position=0.3), BEATER, speed(300))
    with pytest.raises(InfeasibleProfile, match='feedforward'):
        nominal_drrd(dataclasses.replace(PROFILE, torque_headroom=0.3), BEATER, speed(300))
    with pytest.raises(InfeasibleProfile, match='stopped'):
        window_durations(PROFILE, 0.0)


def test_profile_params_cross_checks():
    with pytest.raises(ParameterError, match='exceeds one pick'):
        ProfileParams(dwell_fraction=0.3, rise_fraction=0.4, return_fraction=0.4)
    with pytest.raises(ParameterError, match='beat_up_velocity'):
        ProfileParams(beat_up_velocity=30.0)
    with pytest.raises(ParameterError, match='rise_fraction'):
        ProfileParams(rise_fraction=0.0)
    p = ProfileParams()
    assert p.dwell_after_fraction == pytest.approx(1 - 0.15 - 0.35 - 0.40)
    assert p.rise_end == pytest.approx(0.5)


def test_initial_state_beyond_limits_is_brought_back():
    # after an impact at 600 ppm the velocity can exceed max_velocity: Ruckig copes
    p = dataclasses.replace(PROFILE, max_velocity=10.0)
    seg = plan(p, RefPoint(0.28, -13.0, 0.0), RefPoint(0.0, 0.0, 0.0))
    assert seg.at(seg.t1) == RefPoint(0.0, 0.0, 0.0)
    _, pts, _ = sample(seg)
    assert abs(pts[-500:, 1]).max() <= 10.0 + 1e-9


def drive(gen, ppm, t0, t1, angle0=0.0):
    """Advance a generator at constant shaft speed; return times and (tracked, nominal)."""
    w = speed(ppm)
    out = []
    k = 0
    while True:
        t = t0 + k * PERIOD
        if t > t1:
            break
        gen.advance(t, angle0 + w * t, w)
        out.append((t, gen.tracked(t), gen.nominal(t)))
        k += 1
    return out


@pytest.mark.parametrize('ppm', [300.0, 600.0])
def test_generator_is_phase_locked_and_deterministic(ppm):
    gen = DrrdGenerator(PROFILE, BEATER, PERIOD)
    gen.start()
    pick = 60.0 / ppm
    out = drive(gen, ppm, 0.0, 3 * pick)
    t = np.array([o[0] for o in out])
    v = np.array([o[1].velocity for o in out])
    assert all(o[1] == o[2] for o in out)  # no re-plan: tracked is the nominal
    # the rise of each pick starts at its phase, within one period
    starts = t[1:][(v[1:] > 0) & (v[:-1] == 0)]
    expected = (np.arange(3) + PROFILE.rise_start) * pick
    np.testing.assert_allclose(starts, expected, atol=PERIOD + 1e-9)
    # the reference reaches the fell at the beat-up velocity at the rise-end phase
    for n in range(3):
        contact = gen_nominal_at(ppm, (n + PROFILE.rise_end) * pick)
        assert contact.position == pytest.approx(BEATER.fell_position, abs=1e-9)
        assert contact.velocity == pytest.approx(PROFILE.beat_up_velocity, abs=1e-9)
    again = drive(DrrdGenerator(PROFILE, BEATER, PERIOD), ppm, 0.0, 0.0)  # not started
    assert again[0][1] == RefPoint(PROFILE.back_position, 0.0, 0.0)
    gen2 = DrrdGenerator(PROFILE, BEATER, PERIOD)
    gen2.start()
    assert drive(gen2, ppm, 0.0, 3 * pick) == out


def gen_nominal_at(ppm, t_query):
    gen = DrrdGenerator(PROFILE, BEATER, PERIOD)
    gen.start()
    drive(gen, ppm, 0.0, t_query - 2 * PERIOD)
    return gen.nominal(t_query)


def test_start_synchronises_to_the_next_pick():
    ppm = 300.0
    pick = 60.0 / ppm
    gen = DrrdGenerator(PROFILE, BEATER, PERIOD)
    gen.start()
    # started in the middle of pick 0's rise window: waits for pick 1
    t0 = 0.3 * pick
    drive(gen, ppm, t0, t0)
    assert gen.pick == 1 and gen.stage == 'wait'
    out = drive(gen, ppm, t0 + PERIOD, 1.0 * pick + PROFILE.rise_start * pick - 2 * PERIOD)
    assert all(o[1] == RefPoint(PROFILE.back_position, 0.0, 0.0) for o in out)


@pytest.mark.parametrize('ppm', [300.0, 600.0])
def test_replan_from_a_jumped_state_rejoins_and_reaches_rest_in_the_window(ppm):
    p = PROFILE
    gen = DrrdGenerator(p, BEATER, PERIOD)
    gen.start()
    pick = 60.0 / ppm
    t_contact = p.rise_end * pick
    t = math.floor(t_contact / PERIOD) * PERIOD + PERIOD  # first state after the contact
    drive(gen, ppm, 0.0, t)
    assert gen.stage == 'return'
    jump = -7.9 * ppm / 300.0
    start = RefPoint(BEATER.fell_position - 0.002, p.beat_up_velocity + jump, 150.0)
    late = gen.replan(t + PERIOD, *start, speed(ppm))
    assert not late
    assert not gen.rejoined
    seg = gen._override
    assert seg.at(t + PERIOD) == start
    # meets the nominal's own state (position, velocity, acceleration) at the join
    join = seg.t1
    assert join - (t + PERIOD) >= p.rejoin_fraction * pick - 1e-9
    assert join <= (p.return_end * pick) + 1e-9  # within the return window
    a, b = seg.at(join - 1e-9), gen.nominal(join)
    assert a.position == pytest.approx(b.position, abs=1e-6)
    assert a.velocity == pytest.approx(b.velocity, abs=1e-4)
    assert a.acceleration == pytest.approx(b.acceleration, abs=0.5)
    # never back at the fell, within the limits once inside them
    _, pts, jerk = sample(seg)
    assert pts[:, 0].max() <= BEATER.fell_position
    assert np.abs(pts[:, 2]).max() <= p.max_acceleration * (1 + 1e-9)
    assert np.abs(jerk).max() <= p.max_jerk * (1 + 1e-6)
    # after the join the tracked reference is the nominal: rest at the back at window end
    out = drive(gen, ppm, t + PERIOD, p.return_end * pick + 2 * PERIOD)
    assert gen.rejoined
    assert out[-1][1] == RefPoint(p.back_position, 0.0, 0.0)
    tracked_end = [o for o in out if o[0] >= p.return_end * pick]
    assert all(o[1] == RefPoint(p.back_position, 0.0, 0.0) for o in tracked_end)


@pytest.mark.parametrize('rejoin', [None, 1.0])
def test_preview_replan_is_the_replan_and_changes_nothing(rejoin):
    """The segment a re-plan would install, from the same join hint; nothing moves.

    ``rejoin`` 1.0: no join can be met, the fallback to rest at the end of the return.
    """
    p = PROFILE if rejoin is None else dataclasses.replace(PROFILE, rejoin_fraction=rejoin)
    ppm = 600.0
    pick = 60.0 / ppm
    gen = DrrdGenerator(p, BEATER, PERIOD)
    gen.start()
    t = math.floor(p.rise_end * pick / PERIOD) * PERIOD + PERIOD
    drive(gen, ppm, 0.0, t)
    start = (BEATER.fell_position - 3e-4, -12.8, 150.0)
    for _ in range(2):  # the second time from the join hint the first re-plan left
        state = (gen.version, gen.replans, gen.late, gen._join_hint, gen._override)
        preview = gen.preview_replan(t + PERIOD, *start, speed(ppm))
        assert (gen.version, gen.replans, gen.late, gen._join_hint, gen._override) == state
        gen.replan(t + PERIOD, *start, speed(ppm))
        seg = gen._override
        assert preview is not seg and (preview.t0, preview.t1) == (seg.t0, seg.t1)
        grid = np.linspace(seg.t0, seg.t1, 50)
        assert [preview.at(x) for x in grid] == [seg.at(x) for x in grid]
    idle = DrrdGenerator(p, BEATER, PERIOD)
    assert idle.preview_replan(0.0, *start, speed(ppm)) is None  # replan() does nothing


@pytest.mark.parametrize('ppm, before, stage', [(300.0, 40, 'wait'), (600.0, 20, 'wait'),
                                               (600.0, 30, 'return')])
def test_preview_rise_is_the_rise_planned_later_and_changes_nothing(ppm, before, stage):
    """``before`` periods before the second pick's rise: the segments planned later."""
    p = PROFILE
    pick = 60.0 / ppm
    gen = DrrdGenerator(p, BEATER, PERIOD)
    gen.start()
    t_rise = (1.0 + p.rise_start) * pick
    t = math.floor(t_rise / PERIOD - before) * PERIOD
    drive(gen, ppm, 0.0, t)
    assert gen.stage == stage and gen.pick == (1 if stage == 'wait' else 0)
    state = (gen.version, gen._rise, gen._ret, gen.stage)
    assert gen.preview_rise(t_rise - 1e-3) is None  # starts after that
    preview = gen.preview_rise()
    assert gen.preview_rise(t_rise + 1e-3) is preview  # kept for the pick
    assert (gen.version, gen._rise, gen._ret, gen.stage) == state
    drive(gen, ppm, t + PERIOD, t_rise)
    assert gen.stage == 'rise' and gen.preview_rise() is None
    for previewed, planned in zip(preview, (gen._rise, gen._ret)):
        assert previewed.t0 == pytest.approx(planned.t0, abs=1e-9)
        assert previewed.t1 == pytest.approx(planned.t1, abs=1e-9)
        grid = np.linspace(planned.t0, planned.t1, 50)
        np.testing.assert_allclose([previewed.at(x) for x in grid],
                                   [planned.at(x) for x in grid], atol=1e-6)
    assert DrrdGenerator(p, BEATER, PERIOD).preview_rise() is None  # not started


def test_replan_falls_back_to_rest_by_the_end_of_the_return_window():
    # a join the limits cannot meet (rejoin at the very end): rest at window end instead
    p = dataclasses.replace(PROFILE, rejoin_fraction=1.0)
    ppm = 600.0
    pick = 60.0 / ppm
    gen = DrrdGenerator(p, BEATER, PERIOD)
    gen.start()
    t = p.rise_end * pick + 2 * PERIOD
    drive(gen, ppm, 0.0, t)
    late = gen.replan(t + PERIOD, BEATER.fell_position - 0.003, -12.8, 0.0, speed(ppm))
    assert not late
    seg = gen._override
    assert seg.t1 == pytest.approx(p.return_end * pick, abs=1e-9)
    assert seg.end == RefPoint(p.back_position, 0.0, 0.0)


def test_stop_is_jerk_limited_to_rest_at_the_back():
    ppm = 300.0
    pick = 60.0 / ppm
    gen = DrrdGenerator(PROFILE, BEATER, PERIOD)
    gen.start()
    t = (PROFILE.rise_start + 0.5 * PROFILE.rise_fraction) * pick  # mid-rise
    out = drive(gen, ppm, 0.0, t)
    state = out[-1][1]
    duration = gen.stop(t + PERIOD, *state)
    assert duration > 0 and gen.stage == 'stop' and not gen.stopped
    seg = gen._override
    _, pts, jerk = sample(seg)
    assert np.abs(jerk).max() <= PROFILE.max_jerk * (1 + 1e-6)
    assert np.abs(pts[:, 2]).max() <= PROFILE.max_acceleration * (1 + 1e-9)
    drive(gen, ppm, t + PERIOD, t + PERIOD + duration + 2 * PERIOD)
    assert gen.stopped
    assert gen.tracked(t + 10.0) == RefPoint(PROFILE.back_position, 0.0, 0.0)


def test_run_up_relocks_the_windows_to_the_shaft_phase():
    """The shaft accelerates through the pick: the rise still ends at its phase."""
    alpha = 31.4  # rad/s^2
    w0 = 12.0
    gen = DrrdGenerator(PROFILE, BEATER, PERIOD)
    gen.start()
    contact_time = None
    k = 0
    while contact_time is None and k < 2000:
        t = k * PERIOD
        w = w0 + alpha * t
        angle = w0 * t + 0.5 * alpha * t * t
        gen.advance(t, angle, w)
        if gen.stage == 'return':
            contact_time = gen._rise.t1
        k += 1
    assert gen.relocks > 3
    a_r1 = PROFILE.rise_end * TWO_PI
    true_time = (-w0 + math.sqrt(w0 * w0 + 2 * alpha * a_r1)) / alpha
    assert contact_time == pytest.approx(true_time, abs=2 * PROFILE.relock_tolerance + PERIOD)
    end = gen.nominal(contact_time)
    assert end.position == pytest.approx(BEATER.fell_position, abs=1e-9)
    assert end.velocity == pytest.approx(PROFILE.beat_up_velocity, abs=1e-9)


def test_tracked_source_answers_as_tracked_over_its_interval():
    # What tracked_source returns for [ta, tb] gives tracked(t) at both ends (a segment's
    # at, or the point held), through rises, returns, re-plans and a stop; None only when
    # the answer changes inside.
    gen = DrrdGenerator(PROFILE, BEATER, PERIOD)
    w = speed(300.0)
    gen.start()
    kinds = set()
    for k in range(1500):
        t = k * PERIOD
        gen.advance(t, w * t, w)
        if k in (300, 700):
            gen.replan(t + PERIOD, BEATER.fell_position - 0.002, -1.5, 0.0, w)
        if k == 1200:
            gen.stop(t + PERIOD, *gen.tracked(t + PERIOD))
        ta, tb = t + 1.5 * PERIOD, t + 2.0 * PERIOD
        src = gen.tracked_source(ta, tb)
        kinds.add(type(src).__name__)
        if src is None:
            continue
        for x in (ta, tb):
            assert (src.at(x) if hasattr(src, 'at') else src) == gen.tracked(x), (k, x)
        if hasattr(src, 'at_two'):  # both instants in one call: the same numbers
            pa, rb = src.at_two(ta, tb)
            assert (pa, tuple(rb)) == (src.at(ta)[0], tuple(src.at(tb))), k
    assert {'Segment', 'RefPoint'} <= kinds
