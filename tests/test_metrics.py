"""Per-pick metrics on a synthetic signal whose values are worked out by hand."""

import math
from typing import NamedTuple

import numpy as np
import pytest

from beatup_control.metrics import GOALS, PickMetrics, goals, pick_metrics, summarize

T = 1e-3
PICK = 0.1  # s: 600 ppm


class Rec(NamedTuple):
    time: float
    velocity_before: float
    velocity_after: float


def synthetic():
    """Three picks of 100 samples; the first two with an impact decaying as exp(-t/5 ms).

    Pick 0: impact at 50.5 ms, 3 -> -5 rad/s (jump -8). After it, ω - ω_nom = -8 e^{-(t-ti)/τ},
    τ = 5 ms. Samples at 51, 52, ... ms, so:
      peak error   = 8 e^{-0.5/5} = 8 e^{-0.1} = 7.238699...
      settling     : 8 e^{-Δ/τ} <= 0.05·8 when Δ >= τ ln 20 = 14.979 ms, i.e. t >= 65.479 ms;
                     the last sample outside is 65 ms, the first inside 66 ms,
                     settling = 66 - 50.5 = 15.5 ms
    Pick 1: the same at 150.5 ms but 3.12 -> -4.88, plus a second impact at 180.2 ms
            (secondary impacts 1; its decay is not added, so the metrics use the first).
    Pick 2: no impact.
    θ - θ_nom = 0.002 rad everywhere (tracking RMS 0.002); the torque peaks at 7 N*m in pick 0
    (sample 10) and -9 N*m in pick 1 (sample 120).
    """
    n = 301  # 0 .. 300 ms: the sample at 300 ms starts pick 3 and completes pick 2
    t = T * np.arange(n)
    shaft = 2 * math.pi * t / PICK
    nom_p = 0.1 * np.sin(t)
    nom_v = np.zeros(n)
    omega = np.zeros(n)
    impacts = [Rec(0.0505, 3.0, -5.0), Rec(0.1505, 3.12, -4.88), Rec(0.1802, -0.2, -0.1)]
    for rec in impacts[:2]:
        after = t > rec.time
        omega[after & (t < rec.time + 0.06)] = (
            (rec.velocity_after - rec.velocity_before)
            * np.exp(-(t[after & (t < rec.time + 0.06)] - rec.time) / 0.005))
    theta = nom_p + 0.002
    torque = np.zeros(n)
    torque[10] = 7.0
    torque[120] = -9.0
    return t, theta, omega, nom_p, nom_v, torque, shaft, impacts


def test_pick_metrics_hand_worked():
    m = pick_metrics(*synthetic())
    assert len(m) == 3
    np.testing.assert_array_equal(m.pick, [0, 1, 2])
    np.testing.assert_allclose(m.start, [0.0, 0.1, 0.2], atol=1e-12)
    np.testing.assert_allclose(m.period, [0.1, 0.1, 0.1], atol=1e-12)
    np.testing.assert_array_equal(m.impacts, [1, 2, 0])
    np.testing.assert_array_equal(m.secondary_impacts, [0, 1, 0])
    np.testing.assert_allclose(m.impact_velocity[:2], [3.0, 3.12])
    np.testing.assert_allclose(m.jump[:2], [-8.0, -8.0])
    assert m.peak_error[0] == pytest.approx(8 * math.exp(-0.1), rel=1e-12)  # 7.2387
    assert m.peak_error[1] == pytest.approx(8 * math.exp(-0.1), rel=1e-12)
    assert m.settling_time[0] == pytest.approx(0.0155, abs=1e-12)
    assert m.settling_time[1] == pytest.approx(0.0155, abs=1e-12)
    assert all(math.isnan(x) for x in (m.impact_velocity[2], m.jump[2], m.peak_error[2],
                                       m.settling_time[2]))
    np.testing.assert_allclose(m.tracking_rms, [0.002] * 3, rtol=1e-12)
    np.testing.assert_allclose(m.torque_peak, [7.0, 9.0, 0.0])


def test_not_settled_by_the_end_of_the_pick_is_inf():
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    omega[90:100] = -5.0  # still off at the end of pick 0
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts)
    assert math.isinf(m.settling_time[0])
    assert m.settling_time[1] == pytest.approx(0.0155, abs=1e-12)


def test_summary_hand_worked():
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts, torque_limit=8.0)
    s = summarize(m, skip=1, window=1)
    # impact velocities 3.00 and 3.12: mean 3.06, std 0.06, CV 0.06 / 3.06 = 1.96 %
    assert s.impact_velocity_mean == pytest.approx(3.06)
    assert s.impact_velocity_std == pytest.approx(0.06)
    assert s.impact_velocity_cv == pytest.approx(0.06 / 3.06)
    # no set velocity given: no starting mark can be measured
    assert math.isnan(s.starting_mark)
    s2 = summarize(m, skip=0, window=2, set_velocity=3.0, from_rest=True)
    # against the set velocity 3.0: worst deviation |3.12 - 3| / 3
    assert s2.starting_mark == pytest.approx(0.12 / 3.0)
    assert s2.growth_ratio == pytest.approx(1.0)  # same peaks in both windows (descriptive)
    assert s.picks == 3 and s.picks_without_impact == 1
    assert s.secondary_impacts == 1 and s.secondary_impacts_after_skip == 1
    assert s.settling_max == pytest.approx(0.155)  # 15.5 ms of a 100 ms pick
    assert s.torque_peak == 9.0
    # one sample of 300 at |torque| >= 8: the -9 N*m of pick 1
    np.testing.assert_array_equal(m.saturated_periods, [0, 1, 0])
    assert s.saturated_share == pytest.approx(1 / 300)
    assert math.isnan(s.demand_peak)  # no demand given
    assert s.tracking_rms_mean == pytest.approx(0.002)
    ok = goals(s2, torque_limit=8.0)
    assert set(ok) == set(GOALS)
    assert ok['settled within 1/4 pick']
    assert not ok['torque within its limit (no saturated period)']
    assert not ok['impact velocity CV <= 1 %']
    assert not ok['no starting mark (<= 2 % of the set velocity, from rest)']
    assert not ok['no secondary impacts after pick 10']


def _velocities(v):
    """Per-pick metrics with impact velocities ``v`` (everything else harmless)."""
    n = len(v)
    z = np.zeros(n)
    return PickMetrics(np.arange(n), z, z + 0.1, z + 1, np.asarray(v, float), z - 8.0,
                       z + 1.0, z + 0.01, z, z, z, z.astype(int), z + np.nan,
                       (z + 100).astype(int))


def test_growth_factor_is_the_pick_to_pick_decay():
    n = 300
    d = 0.1 * 0.5 ** np.arange(n)  # a perturbation halved every pick
    assert summarize(_velocities(3.0 + d)).growth_factor == pytest.approx(0.5, abs=1e-6)
    # a pick-to-pick oscillation that grows 2 % a pick: factor -1.02, the goal fails
    grow = 3.0 + 1e-3 * (-1.02) ** np.arange(n)
    s = summarize(_velocities(grow), set_velocity=3.0, from_rest=True)
    assert s.growth_factor == pytest.approx(-1.02, rel=1e-3)
    assert not goals(s, 40.0)['no growth (pick-to-pick factor <= 0.95)']
    # a perturbation that decays slowly (3 % a pick) is not counted as decaying
    slow = summarize(_velocities(3.0 + 0.1 * 0.97 ** np.arange(n)))
    assert not goals(slow, 40.0)['no growth (pick-to-pick factor <= 0.95)']
    # no deviation at all, or none above 0.1 % of the velocity: nothing to grow
    assert summarize(_velocities(np.full(n, 3.0))).growth_factor == 0.0
    drift = 3.0 + 1e-5 * 0.999 ** np.arange(n)
    assert summarize(_velocities(drift)).growth_factor == 0.0


def test_starting_mark_needs_a_start_from_rest():
    v = np.full(50, 3.0)
    v[0] = 3.03  # 1 % off the set velocity in the first pick
    at_speed = summarize(_velocities(v), set_velocity=3.0, from_rest=False)
    assert at_speed.starting_mark == pytest.approx(0.01)
    goal = 'no starting mark (<= 2 % of the set velocity, from rest)'
    assert not goals(at_speed, 40.0)[goal]  # no start from rest shown
    assert goals(summarize(_velocities(v), set_velocity=3.0, from_rest=True), 40.0)[goal]
    # a run at a steady 3 % offset has a mark although its own mean has none
    off = summarize(_velocities(np.full(50, 3.09)), set_velocity=3.0, from_rest=True)
    assert off.starting_mark == pytest.approx(0.03)
    assert not goals(off, 40.0)[goal]


def test_demand_above_the_limit_fails_the_torque_goal():
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    demand = torque.copy()
    demand[150] = 12.0  # asked for more than the limit of 10, never applied
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts, torque_limit=10.0,
                     demand=demand)
    s = summarize(m)
    assert s.saturated_share == 0.0 and s.demand_peak == 12.0
    assert not goals(s, 10.0)['torque within its limit (no saturated period)']
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts, torque_limit=10.0,
                     demand=torque)
    assert goals(summarize(m), 10.0)['torque within its limit (no saturated period)']


def test_empty_input():
    m = pick_metrics([], [], [], [], [], [], [], [])
    assert len(m) == 0


def test_summary_over_the_complete_picks_only():
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts)
    # pick 0 incomplete (e.g. a partial bag): only pick 1 (3.12 rad/s, torque 9, one
    # secondary impact) and pick 2 (no impact) are counted
    s = summarize(m, skip=0, window=2, set_velocity=3.12, complete=[False, True, True])
    assert s.picks == 2 and s.picks_without_impact == 1
    assert s.impact_velocity_mean == pytest.approx(3.12) and s.impact_velocity_std == 0.0
    assert s.starting_mark == 0.0  # against the set 3.12: pick 0's 3.00 is left out
    assert s.secondary_impacts == 1 and s.torque_peak == 9.0
    s = summarize(m, skip=0, window=2, complete=[True, False, True])
    assert s.secondary_impacts == 0 and s.torque_peak == 7.0
    assert s.impact_velocity_mean == pytest.approx(3.0)
    # windows keep their places: skip=1 leaves pick 0 out of "after skip" whatever its flag
    s = summarize(m, skip=1, window=1, complete=[False, True, True])
    assert s.secondary_impacts_after_skip == 1
    assert s.settling_max == pytest.approx(0.155)  # pick 1's 15.5 ms
    with pytest.raises(ValueError, match='shape'):
        summarize(m, complete=[True, False])


def test_mask_picks_blanks_the_measured_values_and_keeps_the_counts():
    from beatup_control.metrics import mask_picks

    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts)
    b = mask_picks(m, [True, False, True])
    assert math.isnan(b.peak_error[1]) and math.isnan(b.torque_peak[1])
    assert math.isnan(b.impact_velocity[1]) and math.isnan(b.tracking_rms[1])
    assert b.peak_error[0] == m.peak_error[0] and b.torque_peak[0] == 7.0
    np.testing.assert_array_equal(b.impacts, m.impacts)
    np.testing.assert_array_equal(b.pick, m.pick)


def test_missing_reference_samples_are_left_out_of_the_pick():
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    nom_p = nom_p.copy()
    nom_v = nom_v.copy()
    nom_p[20:40] = np.nan  # pick 0: 20 of 100 references missing
    nom_v[20:40] = np.nan
    nom_p[100:200] = np.nan  # pick 1: none
    nom_v[100:200] = np.nan
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts)
    assert m.tracking_rms[0] == pytest.approx(0.002)
    assert m.peak_error[0] == pytest.approx(8 * math.exp(-0.1))
    assert math.isnan(m.tracking_rms[1]) and math.isnan(m.peak_error[1])
    assert m.torque_peak[1] == 9.0  # the torque is there


def _fed_log():
    from beatup_control.online import PickLog
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    log = PickLog()
    for k in range(t.size):
        log.append(t[k], theta[k], omega[k], nom_p[k], nom_v[k], torque[k], shaft[k])
    for rec in impacts:
        log.add_impact(rec)
    return log


def test_pick_log_in_steps_gives_the_picks_it_gives_at_once():
    # The node's diagnostics take the completed picks one at a time (a yield to the control
    # path between two): the same metrics, in order, as one call.
    from beatup_control.online import concat
    whole = _fed_log().completed()
    log = _fed_log()
    parts = []
    while (m := log.completed(max_picks=1)) is not None:
        assert len(m) == 1
        parts.append(m)
    assert len(parts) == 3 and log.picks_done == 3 and log.completed() is None
    stepped = concat(parts)
    assert list(stepped.pick) == [0, 1, 2]
    for name, a, b in zip(PickMetrics._fields, whole, stepped):
        np.testing.assert_array_equal(a, b, err_msg=name)
    assert stepped.impacts.tolist() == [1, 2, 0]
