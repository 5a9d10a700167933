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
- **torque peak**: ``max |torque|`` in the pick [N·m].

A pick without an impact has NaN in the impact columns. Samples whose nominal reference or
torque is NaN (missing) are left out of the pick's peak, RMS and torque peak (NaN if none is
left). :func:`summarize` reduces a run to means, standard deviations, coefficients of
variation, the growth ratio (mean peak error over the last 100 picks over that of picks 11 to
110) and the starting-mark deviation, over the picks marked complete (all by default: a
report leaves out the picks a partial bag does not hold whole), and :func:`goals` checks them
against the bounds of issue 4; :func:`mask_picks` blanks the incomplete picks.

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

    def __len__(self) -> int:  # noqa: D105
        return int(self.pick.size)


def pick_metrics(t: ArrayLike, theta: ArrayLike, omega: ArrayLike,
                 nominal_position: ArrayLike, nominal_velocity: ArrayLike, torque: ArrayLike,
                 shaft_angle: ArrayLike, impacts: Iterable[ImpactLike],
                 settle_fraction: float = 0.05) -> PickMetrics:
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

    """
    t = np.asarray(t, dtype=float)
    err_w = np.abs(np.asarray(omega, dtype=float) - np.asarray(nominal_velocity, dtype=float))
    err_p = np.asarray(theta, dtype=float) - np.asarray(nominal_position, dtype=float)
    tq = np.abs(np.asarray(torque, dtype=float))
    picks_of = np.floor(np.asarray(shaft_angle, dtype=float) / TWO_PI).astype(np.int64)
    if t.size == 0:
        empty = np.zeros(0)
        return PickMetrics(*(empty,) * 11)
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
    for s in range(n):
        a, b = int(starts_idx[s]), int(ends_idx[s])
        rms[s] = _rms(err_p[a:b])
        tpk[s] = _max(tq[a:b])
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
                       tpk)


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
    """A run reduced to the numbers issue 4 asks for (see :func:`summarize`)."""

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
    """Largest |v - v_ss| / |v_ss| over all picks from the first, v_ss the mean impact velocity
    of the last 100 picks."""
    secondary_impacts: int
    """Secondary impacts, all picks."""
    secondary_impacts_after_skip: int
    """Secondary impacts after the first ``skip`` picks."""
    peak_error_mean: float
    """Mean peak post-impact velocity error [rad/s]."""
    peak_error_max: float
    """Largest peak post-impact velocity error [rad/s]."""
    growth_ratio: float
    """Mean peak error over the last 100 picks / mean over picks 11 to 110."""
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
    skip: int
    """Picks counted as the start-up for the "after skip" figures."""

    def as_dict(self) -> dict[str, Any]:
        """Return the fields as a dict."""
        return dataclasses.asdict(self)


def mask_picks(metrics: PickMetrics, complete: ArrayLike) -> PickMetrics:
    """Return ``metrics`` with the measured values of the picks not ``complete`` set to NaN.

    ``pick``, ``start`` and ``period`` are kept, and so are the counts ``impacts`` and
    ``secondary_impacts`` (integers: they hold what the bag holds; read them with
    ``complete``).
    """
    keep = np.asarray(complete, dtype=bool)
    if keep.shape != metrics.pick.shape:
        raise ValueError(f'complete has shape {keep.shape}, the metrics {metrics.pick.shape}')
    kept = ('pick', 'start', 'period', 'impacts', 'secondary_impacts')
    # PickMetrics(*...) rather than _replace: its __len__ counts picks, not fields
    return PickMetrics(*(getattr(metrics, name) if name in kept
                         else np.where(keep, getattr(metrics, name), np.nan)
                         for name in PickMetrics._fields))


def summarize(metrics: PickMetrics, skip: int = 10, window: int = 100,
              complete: ArrayLike | None = None) -> Summary:
    """Reduce per-pick metrics to a :class:`Summary`.

    ``skip`` picks are the start-up (issue 4: "after the first 10 picks"); the growth ratio
    compares the mean peak error of the last ``window`` picks with that of picks
    ``skip + 1`` to ``skip + window`` (1-based: 11 to 110); the steady-state impact velocity
    for the starting mark is the mean over the last ``window`` picks. With fewer picks the
    windows shrink to what there is. The windows count entries of ``metrics`` (pick 0 first,
    for a run recorded from its start).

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
    tail = v[max(0, n - window):]
    v_ss = float(np.nanmean(tail)) if np.any(np.isfinite(tail)) else math.nan
    finite = v[np.isfinite(v)]
    mark = float(np.max(np.abs(finite - v_ss)) / abs(v_ss)) if finite.size and v_ss else math.nan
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
    return Summary(
        picks=int(keep.sum()), picks_without_impact=int(np.sum((m.impacts == 0) & keep)),
        impact_velocity_mean=mean, impact_velocity_std=std, impact_velocity_cv=cv,
        starting_mark=mark,
        secondary_impacts=int(np.sum(secondary)),
        secondary_impacts_after_skip=int(np.sum(secondary[skip:])),
        peak_error_mean=_stats(peak)[0],
        peak_error_max=float(np.nanmax(peak)) if np.any(np.isfinite(peak)) else math.nan,
        growth_ratio=growth, settling_max=settle_all, settling_max_after_skip=settle_skip,
        settling_mean=float(np.mean(st[np.isfinite(st)])) if np.any(np.isfinite(st))
        else math.nan,
        tracking_rms_mean=_mean(m.tracking_rms), torque_peak=_max(m.torque_peak), skip=skip)


def _mean(x: np.ndarray) -> float:
    """Mean of the finite values of ``x``, else NaN."""
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if x.size else math.nan


#: The bounds of issue 4 (closed loop, 1000 picks, 300 and 600 ppm), as checked by :func:`goals`.
GOALS = (
    'no secondary impacts after pick 10',
    'settled within 1/4 pick',
    'impact velocity CV <= 1 %',
    'no growth (ratio <= 1.05)',
    'torque within its limit',
    'no starting mark (<= 2 %)',
)


def goals(summary: Summary, torque_limit: float) -> dict[str, bool]:
    """Return, for each bound of :data:`GOALS`, whether ``summary`` meets it."""
    s = summary
    return dict(zip(GOALS, (
        s.secondary_impacts_after_skip == 0,
        bool(s.settling_max <= 0.25),
        bool(s.impact_velocity_cv <= 0.01),
        bool(s.growth_ratio <= 1.05),
        bool(s.torque_peak <= torque_limit * (1.0 + 1e-12)),
        bool(s.starting_mark <= 0.02) and s.picks_without_impact == 0,
    )))
