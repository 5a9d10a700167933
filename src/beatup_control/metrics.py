"""Per-pick metrics of the beat-up from plain arrays, and their summary over a run.

The same functions serve the controller node's diagnostics, the offline runs and reports
from bags, so the inputs are plain sequences: sample times, the beater's angle and velocity,
the *nominal* DRRD reference (no re-plan) at the same samples, the torque, the unwrapped
main-shaft angle, and the impact records (anything with ``time``, ``velocity_before`` and
``velocity_after``, e.g. :class:`beatup_sim.model.ImpactRecord`).

Definitions, per pick (one main-shaft revolution; the samples with
``floor(shaft_angle / 2π) = n`` make pick n; only picks followed by a later sample, i.e.
complete picks, are reported; an impact belongs to the pick of the last sample at or before
its time):

- **impact velocity**: ``velocity_before`` of the pick's first impact [rad/s];
- **jump**: ``velocity_after - velocity_before`` of that impact [rad/s];
- **peak post-impact velocity error**: ``max |ω - ω_nominal|`` over the samples after the
  first impact, to the end of the pick [rad/s];
- **settling time**: from the first impact until ``|ω - ω_nominal|`` stays within
  ``settle_fraction`` (5 %) of ``|jump|`` up to the end of the pick [s]: the time of the first
  sample after the last one outside the band (0 if none is outside; ``inf`` if the last sample
  of the pick is still outside);
- **secondary impacts**: impacts in the pick after the first;
- **tracking RMS error**: RMS of ``θ - θ_nominal`` over the whole pick [rad];
- **torque peak**: ``max |torque|`` in the pick [N·m];
- **saturated periods**: samples of the pick whose torque is at the limit (``|torque| >=
  torque_limit``: the drive gave less than was asked), 0 without a limit;
- **demand peak**: ``max |demand|`` of the unsaturated command in the pick [N·m] (NaN when
  the demand is not known, as in a bag: the drive only sees the saturated command).

A pick without an impact has NaN in the impact columns. Samples whose nominal reference or
torque is NaN (missing) are left out of the pick's peak, RMS and torque peak (NaN if none is
left). :func:`summarize` reduces a run to means, standard deviations, coefficients of
variation, the pick-to-pick growth factor, the saturated share and the starting mark, over
the picks marked complete (all by default: a report leaves out the picks a partial bag does
not hold whole), and :func:`goals` checks them against the goals (:data:`GOALS`);
:func:`mask_picks` blanks the incomplete picks. Each goal can fail:

- the **starting mark** is the largest deviation of the impact velocity from the *set*
  beat-up velocity (not from the run's own mean) over every pick from the first, and counts
  only for a run that starts from rest (a run already at speed shows no start);
- **growth** is the least-squares pick-to-pick factor ρ of the impact-velocity deviation
  ``d[n] = v[n] - v_ss`` (``d[n+1] ≈ ρ d[n]``, v_ss the mean of the last ``window`` picks,
  over the picks whose deviation exceeds :data:`GROWTH_FLOOR` of v_ss):
  a perturbation of the pick-to-pick state (the start from rest is the largest) decays by
  ``|ρ|`` a pick; ``|ρ| >= 1`` is growth. The goal asks ``|ρ| <= 0.95``;
- **torque within its limit**: no saturated period and, when the demand is known, its peak
  within the limit: the applied torque is saturated by construction, so its peak alone says
  nothing.

This module imports nothing from ROS.
"""

from __future__ import annotations

from collections.abc import Iterable
import dataclasses
import math
from typing import Any, NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike

__all__ = ['PickMetrics', 'Summary', 'ImpactLike', 'pick_metrics', 'mask_picks', 'summarize',
           'goals', 'GOALS']

TWO_PI = 2.0 * math.pi


class ImpactLike(Protocol):
    """What the metrics need from an impact record."""

    time: float
    velocity_before: float
    velocity_after: float


class PickMetrics(NamedTuple):
    """Metrics of each complete pick, one array entry per pick (see the module docstring)."""

    pick: np.ndarray
    """Pick number."""
    start: np.ndarray
    """Time of the pick's first sample [s]."""
    period: np.ndarray
    """Duration of the pick [s] (to the first sample of the next)."""
    impacts: np.ndarray
    """Number of impacts in the pick."""
    impact_velocity: np.ndarray
    """Velocity before the first impact [rad/s]."""
    jump: np.ndarray
    """Velocity jump of the first impact [rad/s]."""
    peak_error: np.ndarray
    """Peak post-impact velocity error ``max |ω - ω_nominal|`` [rad/s]."""
    settling_time: np.ndarray
    """Settling time of that error to ``settle_fraction |jump|`` [s]."""
    secondary_impacts: np.ndarray
    """Impacts after the first in the pick."""
    tracking_rms: np.ndarray
    """RMS of ``θ - θ_nominal`` over the pick [rad]."""
    torque_peak: np.ndarray
    """Largest |torque| in the pick [N·m]."""
    saturated_periods: np.ndarray
    """Samples of the pick with the torque at its limit."""
    demand_peak: np.ndarray
    """Largest |unsaturated command| in the pick [N·m] (NaN: not known)."""
    samples: np.ndarray
    """Samples in the pick."""

    def __len__(self) -> int:  # noqa: D105
        return int(self.pick.size)


def pick_metrics(t: ArrayLike, theta: ArrayLike, omega: ArrayLike,
                 nominal_position: ArrayLike, nominal_velocity: ArrayLike, torque: ArrayLike,
                 shaft_angle: ArrayLike, impacts: Iterable[ImpactLike],
                 settle_fraction: float = 0.05, torque_limit: float = math.inf,
                 demand: ArrayLike | None = None) -> PickMetrics:
    """Return the metrics of every complete pick in the samples.

    Parameters
    ----------
    t : array_like
        Sample times [s], increasing.
    theta, omega : array_like
        Beater angle [rad] and velocity [rad/s] at the samples.
    nominal_position, nominal_velocity : array_like
        The nominal DRRD reference at the samples [rad, rad/s].
    torque : array_like
        Torque at the samples [N·m] (applied or commanded; the peak is taken of it).
    shaft_angle : array_like
        Unwrapped main-shaft angle [rad], non-decreasing; one revolution a pick.
    impacts : iterable
        Impact records with ``time``, ``velocity_before``, ``velocity_after``.
    settle_fraction : float
        Settling band as a fraction of the jump.
    torque_limit : float
        The drive's limit [N·m]: a sample with ``|torque| >= torque_limit`` is saturated.
    demand : array_like, optional
        The unsaturated command at the samples [N·m].

    """
    t = np.asarray(t, dtype=float)
    err_w = np.abs(np.asarray(omega, dtype=float) - np.asarray(nominal_velocity, dtype=float))
    err_p = np.asarray(theta, dtype=float) - np.asarray(nominal_position, dtype=float)
    tq = np.abs(np.asarray(torque, dtype=float))
    picks_of = np.floor(np.asarray(shaft_angle, dtype=float) / TWO_PI).astype(np.int64)
    if t.size == 0:
        empty = np.zeros(0)
        return PickMetrics(*(empty,) * 14)
    changes = np.flatnonzero(np.diff(picks_of)) + 1
    bounds = np.concatenate([[0], changes, [t.size]])
    # complete picks: every segment but the last
    n = bounds.size - 2
    starts_idx = bounds[:-2]
    ends_idx = bounds[1:-1]
    pick = picks_of[starts_idx]
    start = t[starts_idx]
    period = t[ends_idx] - start
    records = sorted(impacts, key=lambda r: r.time)
    rec_times = np.array([r.time for r in records], dtype=float)
    # pick segment of each impact: the segment holding the last sample at or before it
    sample_of = np.searchsorted(t, rec_times, side='right') - 1
    segment_of = np.searchsorted(bounds, sample_of, side='right') - 1
    count = np.zeros(n, dtype=np.int64)
    first: list[int | None] = [None] * n
    for i, seg in enumerate(segment_of):
        if 0 <= seg < n and sample_of[i] >= 0:
            count[seg] += 1
            if first[seg] is None:
                first[seg] = i
    v_imp = np.full(n, np.nan)
    jump = np.full(n, np.nan)
    peak = np.full(n, np.nan)
    settle = np.full(n, np.nan)
    rms = np.empty(n)
    tpk = np.empty(n)
    nsat = np.zeros(n, dtype=np.int64)
    dpk = np.full(n, np.nan)
    at_limit = tq >= torque_limit
    dem = None if demand is None else np.abs(np.asarray(demand, dtype=float))
    for s in range(n):
        a, b = int(starts_idx[s]), int(ends_idx[s])
        rms[s] = _rms(err_p[a:b])
        tpk[s] = _max(tq[a:b])
        nsat[s] = int(np.count_nonzero(at_limit[a:b]))
        if dem is not None:
            dpk[s] = _max(dem[a:b])
        i = first[s]
        if i is None:
            continue
        rec = records[i]
        v_imp[s] = rec.velocity_before
        jump[s] = rec.velocity_after - rec.velocity_before
        after = int(np.searchsorted(t, rec.time, side='right'))
        after = max(after, a)
        if after >= b:
            continue
        e = err_w[after:b]
        peak[s] = _max(e)
        with np.errstate(invalid='ignore'):
            outside = np.flatnonzero(e > settle_fraction * abs(jump[s]))
        if outside.size == 0:
            settle[s] = 0.0
        elif outside[-1] == e.size - 1:
            settle[s] = math.inf
        else:
            settle[s] = float(t[after + outside[-1] + 1] - rec.time)
    secondary = np.maximum(count - 1, 0)
    return PickMetrics(pick, start, period, count, v_imp, jump, peak, settle, secondary, rms,
                       tpk, nsat, dpk, (ends_idx - starts_idx).astype(np.int64))


def _rms(x: np.ndarray) -> float:
    """RMS of the finite values of ``x`` (NaN where the reference is missing), else NaN."""
    x = x[np.isfinite(x)]
    return math.sqrt(float(np.mean(x ** 2))) if x.size else math.nan


def _max(x: np.ndarray) -> float:
    """Largest finite value of ``x``, else NaN."""
    x = x[np.isfinite(x)]
    return float(np.max(x)) if x.size else math.nan


def _stats(x: np.ndarray) -> tuple[float, float, float]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(np.mean(x))
    std = float(np.std(x))
    return mean, std, (std / abs(mean) if mean != 0.0 else math.inf)


@dataclasses.dataclass(frozen=True)
class Summary:
    """A run reduced to the numbers its goals are judged by (see :func:`summarize`)."""

    picks: int
    """Complete picks."""
    picks_without_impact: int
    """Picks in which the beater never reached the fell."""
    impact_velocity_mean: float
    """[rad/s], over all picks with an impact."""
    impact_velocity_std: float
    """[rad/s]"""
    impact_velocity_cv: float
    """Coefficient of variation std/|mean| of the impact velocity, all picks."""
    starting_mark: float
    """Largest |v - v_set| / v_set over all picks from the first, v_set the set beat-up
    velocity (NaN when it is not given)."""
    set_velocity: float
    """The set beat-up velocity v_set [rad/s] (NaN: not given)."""
    from_rest: bool
    """The run started from rest (the loom ran up): only then does the starting mark count."""
    growth_factor: float
    """Least-squares pick-to-pick factor ρ of the impact-velocity deviation from the last
    ``window`` picks' mean (``d[n+1] ≈ ρ d[n]``); 0 when there is no deviation at all."""
    secondary_impacts: int
    """Secondary impacts, all picks."""
    secondary_impacts_after_skip: int
    """Secondary impacts after the first ``skip`` picks."""
    peak_error_mean: float
    """Mean peak post-impact velocity error [rad/s]."""
    peak_error_max: float
    """Largest peak post-impact velocity error [rad/s]."""
    growth_ratio: float
    """Mean peak error over the last 100 picks / mean over picks 11 to 110 (descriptive, not a
    goal: with the paper's law the post-impact peak is the impact's own jump)."""
    settling_max: float
    """Largest settling time as a fraction of its pick's period, all picks (inf: one never
    settled in its pick)."""
    settling_max_after_skip: float
    """The same after the first ``skip`` picks."""
    settling_mean: float
    """Mean settling time [s]."""
    tracking_rms_mean: float
    """Mean per-pick tracking RMS error [rad]."""
    torque_peak: float
    """Largest |torque| of the run [N·m]."""
    saturated_share: float
    """Share of the samples with the torque at its limit."""
    demand_peak: float
    """Largest |unsaturated command| of the run [N·m] (NaN: not known)."""
    skip: int
    """Picks counted as the start-up for the "after skip" figures."""

    def as_dict(self) -> dict[str, Any]:
        """Return the fields as a dict."""
        return dataclasses.asdict(self)


def mask_picks(metrics: PickMetrics, complete: ArrayLike) -> PickMetrics:
    """Return ``metrics`` with the measured values of the picks not ``complete`` set to NaN.

    ``pick``, ``start`` and ``period`` are kept, and so are the counts ``impacts``,
    ``secondary_impacts``, ``saturated_periods`` and ``samples`` (integers: they hold what the
    bag holds; read them with ``complete``).
    """
    keep = np.asarray(complete, dtype=bool)
    if keep.shape != metrics.pick.shape:
        raise ValueError(f'complete has shape {keep.shape}, the metrics {metrics.pick.shape}')
    kept = ('pick', 'start', 'period', 'impacts', 'secondary_impacts', 'saturated_periods',
            'samples')
    # PickMetrics(*...) rather than _replace: its __len__ counts picks, not fields
    return PickMetrics(*(getattr(metrics, name) if name in kept
                         else np.where(keep, getattr(metrics, name), np.nan)
                         for name in PickMetrics._fields))


#: Deviations of the impact velocity below this fraction of it are no perturbation: they
#: are left out of the growth factor (a drift of 1e-5 rad/s converging over hundreds of picks
#: would otherwise read as a factor near 1).
GROWTH_FLOOR = 1e-3


def growth_factor(v: np.ndarray, window: int = 100, floor: float = GROWTH_FLOOR) -> float:
    """Return the least-squares pick-to-pick factor ρ of ``v`` about its tail mean.

    ``d[n] = v[n] - mean(v[-window:])`` and ``ρ = Σ d[n+1] d[n] / Σ d[n]²`` over the
    consecutive pairs with both values finite and ``|d[n]| >= floor |mean|`` (NaN: no finite
    pair; 0: no perturbation above the floor, nothing to grow).
    """
    v = np.asarray(v, dtype=float)
    tail = v[max(0, v.size - window):]
    if v.size < 2 or not np.any(np.isfinite(tail)):
        return math.nan
    v_ss = float(np.nanmean(tail))
    d = v - v_ss
    d0, d1 = d[:-1], d[1:]
    ok = np.isfinite(d0) & np.isfinite(d1)
    if not np.any(ok):
        return math.nan
    with np.errstate(invalid='ignore'):
        ok &= np.abs(d0) >= floor * abs(v_ss)
    den = float(np.sum(d0[ok] ** 2))
    return float(np.sum(d1[ok] * d0[ok])) / den if den > 0.0 else 0.0


def summarize(metrics: PickMetrics, skip: int = 10, window: int = 100,
              set_velocity: float | None = None, from_rest: bool = False,
              complete: ArrayLike | None = None) -> Summary:
    """Reduce per-pick metrics to a :class:`Summary`.

    ``skip`` picks are the start-up (the goals count "after the first 10 picks"); the growth ratio
    compares the mean peak error of the last ``window`` picks with that of picks
    ``skip + 1`` to ``skip + window`` (1-based: 11 to 110); the growth factor takes the
    deviation from the mean impact velocity of the last ``window`` picks. With fewer picks
    the windows shrink to what there is. The windows count entries of ``metrics`` (pick 0
    first, for a run recorded from its start). ``set_velocity`` is the set beat-up velocity
    the starting mark is measured against; ``from_rest`` says the run started from rest.

    ``complete`` (one bool per pick, default all) leaves the other picks out of every figure:
    they are not counted in ``picks``, and the windows keep their places (an incomplete pick
    inside a window is left out of its mean).
    """
    n = len(metrics)
    keep = (np.ones(n, dtype=bool) if complete is None
            else np.asarray(complete, dtype=bool))
    if keep.shape != (n,):
        raise ValueError(f'complete has shape {keep.shape} for {n} picks')
    m = mask_picks(metrics, keep)
    v = m.impact_velocity
    mean, std, cv = _stats(v)
    finite = v[np.isfinite(v)]
    v_set = math.nan if set_velocity is None else abs(float(set_velocity))
    mark = (float(np.max(np.abs(finite - v_set)) / v_set) if finite.size and v_set > 0.0
            else math.nan)
    peak = m.peak_error
    early = peak[skip:skip + window]
    late = peak[max(0, n - window):]
    growth = (float(np.nanmean(late)) / float(np.nanmean(early))
              if np.any(np.isfinite(early)) and np.any(np.isfinite(late)) else math.nan)
    ratio = m.settling_time / m.period
    with np.errstate(invalid='ignore'):
        settle_all = float(np.nanmax(ratio)) if np.any(~np.isnan(ratio)) else math.nan
        tail_ratio = ratio[skip:]
        settle_skip = (float(np.nanmax(tail_ratio)) if np.any(~np.isnan(tail_ratio))
                       else math.nan)
    st = m.settling_time
    secondary = np.where(keep, m.secondary_impacts, 0)
    dpk = m.demand_peak
    return Summary(
        picks=int(keep.sum()), picks_without_impact=int(np.sum((m.impacts == 0) & keep)),
        impact_velocity_mean=mean, impact_velocity_std=std, impact_velocity_cv=cv,
        starting_mark=mark, set_velocity=v_set, from_rest=bool(from_rest),
        growth_factor=growth_factor(v, window),
        secondary_impacts=int(np.sum(secondary)),
        secondary_impacts_after_skip=int(np.sum(secondary[skip:])),
        peak_error_mean=_stats(peak)[0],
        peak_error_max=float(np.nanmax(peak)) if np.any(np.isfinite(peak)) else math.nan,
        growth_ratio=growth, settling_max=settle_all, settling_max_after_skip=settle_skip,
        settling_mean=float(np.mean(st[np.isfinite(st)])) if np.any(np.isfinite(st))
        else math.nan,
        tracking_rms_mean=_mean(m.tracking_rms), torque_peak=_max(m.torque_peak),
        saturated_share=(float(np.sum(np.where(keep, metrics.saturated_periods, 0)))
                         / float(np.sum(np.where(keep, metrics.samples, 0)))
                         if keep.any() else math.nan),
        demand_peak=float(np.nanmax(dpk)) if np.any(np.isfinite(dpk)) else math.nan,
        skip=skip)


def _mean(x: np.ndarray) -> float:
    """Mean of the finite values of ``x``, else NaN."""
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else math.nan


#: The goals (closed loop, 1000 picks, 300 and 600 ppm), as checked by :func:`goals`.
GOALS = (
    'no secondary impacts after pick 10',
    'settled within 1/4 pick',
    'impact velocity CV <= 1 %',
    'no growth (pick-to-pick factor <= 0.95)',
    'torque within its limit (no saturated period)',
    'no starting mark (<= 2 % of the set velocity, from rest)',
)


def goals(summary: Summary, torque_limit: float) -> dict[str, bool]:
    """Return, for each goal of :data:`GOALS`, whether ``summary`` meets it.

    A NaN fails its goal (no starting mark without a set velocity or a start from rest).
    """
    s = summary
    demand_ok = math.isnan(s.demand_peak) or s.demand_peak <= torque_limit * (1.0 + 1e-12)
    return dict(zip(GOALS, (
        s.secondary_impacts_after_skip == 0,
        bool(s.settling_max <= 0.25),
        bool(s.impact_velocity_cv <= 0.01),
        bool(abs(s.growth_factor) <= 0.95),
        bool(s.saturated_share == 0.0 and demand_ok
             and s.torque_peak <= torque_limit * (1.0 + 1e-12)),
        bool(s.starting_mark <= 0.02) and s.from_rest and s.picks_without_impact == 0,
    )))
