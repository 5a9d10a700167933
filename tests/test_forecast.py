"""The controller's forecast through a predicted impact (pure core, no ROS).

``BeatupController.forecast`` foresees the impact its propagated estimate reaches (once an
impact has been seen) and previews the re-plan after it: the entries past the impact are
what the controller then commands, so that a gap of commands over the impact leaves the
drive on the right torques. The offline lockstep loop (``beatup_control.offline.run``) is
replayed through a fresh controller that forecasts after every update.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from beatup_control.controller import BeatupController
from beatup_control.gaps import command_gaps
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.model import BeaterParams, ShaftParams

T = 1e-3
H = ControllerNodeParams().command_horizon
FAST = ShaftParams(picks_per_minute=600.0)


def _replay(shaft, picks, horizons, learning=None, preview=True):
    """Replay an offline run through a fresh controller; forecast ``horizons`` after each.

    Returns the run, the controller's update values, and per horizon the forecasts (rows).
    ``preview`` False: the generator previews no rise (as before it could).
    """
    ref = run(shaft=shaft, picks=picks, learning=learning)
    ctl = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                           shaft_speed=shaft.speed, learning=learning)
    if not preview:
        ctl.generator.preview_rise = lambda until=None: None
    ctl.start()
    impacts = {}
    for rec in ref.impacts:
        impacts.setdefault(math.ceil(rec.time / T - 1e-9), []).append(rec)
    values, forecasts, jumps = [], {h: [] for h in horizons}, []
    for k in range(ref.t.size - 1):
        for rec in impacts.get(k, ()):
            ctl.on_impact(rec)
        values.append(ctl.update_values(ref.t[k], ref.theta[k], ref.omega[k],
                                        ref.shaft_angle[k], ref.shaft_speed[k]))
        for h, rows in forecasts.items():
            rows.append(ctl.forecast(abs(h), impacts=h > 0))
        jumps.append(ctl.impact_jump)
    return ref, ctl, values, {h: np.array(r) for h, r in forecasts.items()}, jumps


def _first_after(ref):
    """States that are the first after an impact."""
    return sorted({math.ceil(rec.time / T - 1e-9) for rec in ref.impacts})


@pytest.mark.parametrize('ppm', [300.0, 600.0])
def test_entries_past_the_impact_are_the_commands_after_it(ppm):
    """Every forecast whose horizon holds an impact against the commands that followed.

    Entry ``i`` of state ``k`` is command ``k + 1 + i``. Model learning is on (the
    default): its model changes at a pick's start, far from the impact. Measured: 6e-4 N*m
    at most at 600 ppm (the first post-impact state predicted a period early or late by
    rounding moves it); the forecast that foresees no impact (``impacts=False``) is off by
    some 40 N*m there. The bound is a regression guard.
    """
    shaft = ShaftParams(picks_per_minute=ppm)
    ref, _, values, fc, _ = _replay(shaft, 4, (H, -H))
    commands = np.array([v[0] for v in values])
    np.testing.assert_array_equal(commands, ref.command[:commands.size])
    worst_new = worst_old = 0.0
    checked = 0
    for kimp in _first_after(ref)[1:]:  # the first impact is the one seen first
        for k in range(kimp - H, kimp):
            n = min(H, commands.size - 1 - k)
            later = commands[k + 1:k + 1 + n]
            worst_new = max(worst_new, np.abs(fc[H][k, :n] - later).max())
            worst_old = max(worst_old, np.abs(fc[-H][k, :n] - later).max())
            checked += 1
    assert checked >= 2 * H
    assert worst_new < 5e-3, worst_new
    assert worst_old > 1.0, worst_old


@pytest.mark.parametrize('ppm', [300.0, 600.0])
def test_a_long_horizon_sees_the_next_rise_before_it_is_planned(ppm):
    """30 entries from the dwell: the rise they reach is the one planned 12 periods ahead.

    From the states whose horizon reaches a rise not yet planned, entry ``i`` against the
    command that followed (at 600 ppm some of them from the return before). Measured:
    8e-8 N*m at 300 ppm, 1.2e-7 at 600 ppm; without the previewed rise the entries hold the
    dwell, 22-24 N*m off. The bound is a regression guard.
    """
    horizon = 30
    shaft = ShaftParams(picks_per_minute=ppm)
    p = ProfileParams()
    pick = 60.0 / ppm
    worst = {}
    for preview in (True, False):
        ref, _, values, fc, _ = _replay(shaft, 4, (horizon,), preview=preview)
        commands = np.array([v[0] for v in values])
        np.testing.assert_array_equal(commands, ref.command[:commands.size])
        worst[preview], checked = 0.0, 0
        for n_pick in (1, 2, 3):
            k_rise = round((n_pick + p.rise_start) * pick / T)
            for k in range(k_rise - horizon - 1, k_rise - 12):
                later = commands[k + 1:k + 1 + horizon]
                worst[preview] = max(worst[preview], np.abs(fc[horizon][k] - later).max())
                checked += 1
        assert checked == 3 * (horizon + 1 - 12)
    assert worst[True] < 1e-4, worst
    assert worst[False] > 1.0, worst


def test_no_impact_foreseen_before_one_is_seen():
    """Before the first impact the forecast is the one that foresees none, bit for bit."""
    ref, _, _, fc, jumps = _replay(FAST, 3, (H, -H))
    first = _first_after(ref)[0]
    assert jumps[first - 1] is None and jumps[first] is not None
    assert jumps[first] < -10.0  # the paper's law at 600 ppm: 3 rad/s in, -12.8 out
    np.testing.assert_array_equal(fc[H][:first], fc[-H][:first])
    assert not np.array_equal(fc[H][first:], fc[-H][first:])


def test_no_jump_is_learned_over_bridged_states():
    """The state before an impact's first one never arrives: the jump seen before is kept.

    The prior of the state after the gap spans a period no state was seen in (``skip``);
    its error is not the impact's. Without the gap the same impact changes the jump.
    """
    ref = run(shaft=FAST, picks=4)
    impacts = {}
    for rec in ref.impacts:
        impacts.setdefault(math.ceil(rec.time / T - 1e-9), []).append(rec)
    second = _first_after(ref)[1]

    def replay(gap):
        ctl = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                               shaft_speed=FAST.speed)
        ctl.start()
        jumps = {}
        for k in range(ref.t.size - 1):
            for rec in impacts.get(k, ()):
                ctl.on_impact(rec)
            if gap and k == second - 1:
                continue  # lost
            if gap and k == second:
                ctl.skip(1)
            ctl.update_values(ref.t[k], ref.theta[k], ref.omega[k], ref.shaft_angle[k],
                              ref.shaft_speed[k])
            jumps[k] = ctl.impact_jump
        return jumps

    plain, gapped = replay(False), replay(True)
    before = plain[second - 2]
    assert before is not None and plain[second] != before  # the impact re-learns it
    assert gapped[second] == before and gapped[second - 2] == before


def test_forecasting_changes_nothing():
    """Updates with forecasts (20 entries, through impacts) equal those without, bit for bit."""
    shaft = FAST
    ref, ctl, values, _, _ = _replay(shaft, 4, (20, 10))
    plain = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                             shaft_speed=shaft.speed)
    plain.start()
    impacts = {}
    for rec in ref.impacts:
        impacts.setdefault(math.ceil(rec.time / T - 1e-9), []).append(rec)
    for k in range(ref.t.size - 1):
        for rec in impacts.get(k, ()):
            plain.on_impact(rec)
        assert plain.update_values(ref.t[k], ref.theta[k], ref.omega[k], ref.shaft_angle[k],
                                   ref.shaft_speed[k]) == values[k], k
    a, b = ctl.generator, plain.generator
    assert (a.version, a.replans, a.relocks, a.late, a._join_hint) == (
        b.version, b.replans, b.relocks, b.late, b._join_hint)
    assert ctl.counters == plain.counters
    la, lb = ctl._law, plain._law
    assert (la.theta_hat, la.omega_hat, la.prior_theta, la.prior_omega, la.integral,
            la.feedback_prev, la.applied) == (lb.theta_hat, lb.omega_hat, lb.prior_theta,
                                              lb.prior_omega, lb.integral, lb.feedback_prev,
                                              lb.applied)
    # The offline loop forecasting (no command lost) is the plain loop, bit for bit.
    forecasting = run(shaft=shaft, picks=4, horizon=H)
    np.testing.assert_array_equal(forecasting.command, ref.command)
    assert forecasting.counters == ref.counters


@pytest.mark.parametrize('ppm,horizon', [(300.0, 20), (600.0, 30)])
def test_the_reused_entries_are_the_fresh_ones(ppm, horizon):
    """The references of the last forecast, reused shifted, against a fresh forecast.

    Every period, lost states now and then (1 to 3 in a row, bridged by ``skip``), through
    the impacts, the re-plans and (horizon over 10) the previewed rise: the forecast that
    reuses the last one's references and evaluates only the new entries equals the one
    that evaluates them all, to rounding (measured: 2e-12 N*m; the bound is a regression
    guard), while evaluating less than a tenth of the references (measured: 7-8 %).
    """
    shaft = ShaftParams(picks_per_minute=ppm)
    ref = run(shaft=shaft, picks=4)
    ctl = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                           shaft_speed=shaft.speed)
    ctl.start()
    gen = ctl.generator
    calls = [0]
    tracked = gen.tracked

    def counted(t):
        calls[0] += 1
        return tracked(t)

    gen.tracked = counted
    impacts = {}
    for rec in ref.impacts:
        impacts.setdefault(math.ceil(rec.time / T - 1e-9), []).append(rec)
    worst, reused, fresh, k = 0.0, 0, 0, 0
    while k < ref.t.size - 1:
        for rec in impacts.get(k, ()):
            ctl.on_impact(rec)
        ctl.update_values(ref.t[k], ref.theta[k], ref.omega[k], ref.shaft_angle[k],
                          ref.shaft_speed[k])
        calls[0] = 0
        cached = ctl.forecast(horizon)
        reused += calls[0]
        base, ctl._fc_base, calls[0] = ctl._fc_base, None, 0
        worst = max(worst, max(abs(a - b) for a, b in zip(cached, ctl.forecast(horizon))))
        fresh += calls[0]
        ctl._fc_base, ctl._forecast = base, cached
        lost = (k % 97 == 50) * (1 + k % 3)
        if lost:
            for j in range(k + 1, k + 1 + lost):
                for rec in impacts.pop(j, ()):
                    impacts.setdefault(k + lost + 1, []).append(rec)
            ctl.skip(lost)
        k += 1 + lost
    assert worst < 1e-9, worst
    assert fresh > 0 and reused < 0.1 * fresh, (reused, fresh)


def test_a_10_period_gap_from_2_periods_before_the_impact_at_600_ppm():
    """Within 1 % with the forecast through the impact (learning on, the default).

    At 600 ppm the first state after the impact is phase 50 of the pick; the commands
    answering phases 48 to 57 are lost. A forecast that foresees no impact left 1.07-1.45 %
    for the gaps from phases 47-50 (bench/results/command_gaps_trials.md); measured now:
    0.055 %, the error without a gap.
    """
    r = command_gaps(10, H, shaft=FAST, phases=slice(47, 51))
    assert not r.braked
    assert r.worst_error <= 0.01, r.impact_error
    assert r.impact_error[1] <= r.nominal_error + 1e-4  # phase 48: as if nothing was lost
