"""Per-pick metrics on a synthetic signal whose values are worked out by hand."""

import math
from typing import NamedTuple

import numpy as np
import pytest

from beatup_control.metrics import GOALS, goals, pick_metrics, summarize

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
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts)
    s = summarize(m, skip=1, window=1)
    # impact velocities 3.00 and 3.12: mean 3.06, std 0.06, CV 0.06 / 3.06 = 1.96 %
    assert s.impact_velocity_mean == pytest.approx(3.06)
    assert s.impact_velocity_std == pytest.approx(0.06)
    assert s.impact_velocity_cv == pytest.approx(0.06 / 3.06)
    # steady state = mean of the last 1 pick with an impact... the last pick has none, so
    # the window holds no impact: nan
    assert math.isnan(s.starting_mark)
    s2 = summarize(m, skip=0, window=2)
    # steady state = 3.12 (last two picks: 3.12 and none), worst deviation |3 - 3.12| / 3.12
    assert s2.starting_mark == pytest.approx(0.12 / 3.12)
    assert s2.growth_ratio == pytest.approx(1.0)  # same peaks in both windows
    assert s.picks == 3 and s.picks_without_impact == 1
    assert s.secondary_impacts == 1 and s.secondary_impacts_after_skip == 1
    assert s.settling_max == pytest.approx(0.155)  # 15.5 ms of a 100 ms pick
    assert s.torque_peak == 9.0
    assert s.tracking_rms_mean == pytest.approx(0.002)
    ok = goals(s2, torque_limit=8.0)
    assert set(ok) == set(GOALS)
    assert ok['settled within 1/4 pick']
    assert not ok['torque within its limit']
    assert not ok['impact velocity CV <= 1 %']
    assert not ok['no starting mark (<= 2 %)']
    assert not ok['no secondary impacts after pick 10']


def test_growth_ratio_windows():
    # 300 picks whose peak error grows linearly: picks 11..110 vs the last 100
    n = 300
    peaks = 1.0 + 0.01 * np.arange(n)
    from beatup_control.metrics import PickMetrics
    z = np.zeros(n)
    m = PickMetrics(np.arange(n), z, z + 0.1, z + 1, z + 3.0, z - 8.0, peaks, z + 0.01, z, z, z)
    s = summarize(m)
    early = peaks[10:110].mean()
    late = peaks[200:300].mean()
    assert s.growth_ratio == pytest.approx(late / early)
    assert s.growth_ratio == pytest.approx((1 + 0.01 * 249.5) / (1 + 0.01 * 59.5))


def test_empty_input():
    m = pick_metrics([], [], [], [], [], [], [], [])
    assert len(m) == 0


def test_summary_over_the_complete_picks_only():
    t, theta, omega, nom_p, nom_v, torque, shaft, impacts = synthetic()
    m = pick_metrics(t, theta, omega, nom_p, nom_v, torque, shaft, impacts)
    # pick 0 incomplete (e.g. a partial bag): only pick 1 (3.12 rad/s, torque 9, one
    # secondary impact) and pick 2 (no impact) are counted
    s = summarize(m, skip=0, window=2, complete=[False, True, True])
    assert s.picks == 2 and s.picks_without_impact == 1
    assert s.impact_velocity_mean == pytest.approx(3.12) and s.impact_velocity_std == 0.0
    assert s.starting_mark == 0.0  # v_ss = 3.12 over the window, pick 0's 3.00 left out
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
