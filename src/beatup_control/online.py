"""Online bookkeeping for the controller node: per-pick samples and loop timing.

The node appends one sample per control period into preallocated arrays (cheap, in the hot
path) and, from its diagnostics timer, hands the completed picks to
:func:`beatup_control.metrics.pick_metrics`, the same function the offline runs and the bag
reports use. Timing samples go into fixed ring buffers whose percentiles are read off-line.

This module imports nothing from ROS.
"""

from __future__ import annotations

import math

import numpy as np

from beatup_control.metrics import ImpactLike, PickMetrics, pick_metrics

__all__ = ['PickLog', 'RingStats', 'concat']

_FIELDS = ('t', 'theta', 'omega', 'theta_nom', 'omega_nom', 'torque', 'shaft')


class PickLog:
    """Samples of the picks in progress, turned into :class:`PickMetrics` once complete."""

    def __init__(self, capacity: int = 4096, settle_fraction: float = 0.05) -> None:
        self._data = np.empty((len(_FIELDS), capacity))
        self._n = 0
        self._impacts: list[ImpactLike] = []
        self._settle = settle_fraction
        self.picks_done = 0

    def append(self, t: float, theta: float, omega: float, theta_nom: float, omega_nom: float,
               torque: float, shaft: float) -> None:
        """Record one control period (amortised O(1); grows by doubling)."""
        n = self._n
        data = self._data
        if n == data.shape[1]:
            data = self._data = np.concatenate([data, np.empty_like(data)], axis=1)
        col = data[:, n]
        col[0] = t
        col[1] = theta
        col[2] = omega
        col[3] = theta_nom
        col[4] = omega_nom
        col[5] = torque
        col[6] = shaft
        self._n = n + 1

    def add_impact(self, record: ImpactLike) -> None:
        """Record an impact of the pick in progress."""
        self._impacts.append(record)

    def completed(self, max_picks: int | None = None) -> PickMetrics | None:
        """Return the metrics of the picks completed since the last call (None if none).

        Their samples and impacts are dropped; the pick in progress stays. With
        ``max_picks``, at most the oldest that many (the rest stay for the next call: work
        cut into steps).
        """
        n = self._n
        if n < 2:
            return None
        d = self._data[:, :n]
        picks = np.floor(d[6] / (2.0 * math.pi))
        last = picks[-1]
        if max_picks is not None:
            last = min(last, picks[0] + max_picks)
        keep = int(np.searchsorted(picks, last, side='left'))  # first sample of that pick
        if keep == 0:
            return None
        # One sample of the pick in progress closes the last complete pick.
        m = pick_metrics(d[0, :keep + 1], d[1, :keep + 1], d[2, :keep + 1], d[3, :keep + 1],
                         d[4, :keep + 1], d[5, :keep + 1], d[6, :keep + 1],
                         [r for r in self._impacts if r.time < d[0, keep]],
                         settle_fraction=self._settle)
        t_keep = d[0, keep]
        self._data[:, :n - keep] = d[:, keep:].copy()
        self._n = n - keep
        self._impacts = [r for r in self._impacts if r.time >= t_keep]
        self.picks_done += len(m)
        return m


def concat(parts: list[PickMetrics]) -> PickMetrics:
    """Return the picks of ``parts`` (in order) as one :class:`PickMetrics`."""
    if len(parts) == 1:
        return parts[0]
    return PickMetrics(*(np.concatenate(fields) for fields in zip(*parts)))


class RingStats:
    """The last ``size`` values of a quantity, for percentiles off the hot path."""

    def __init__(self, size: int) -> None:
        self._buf = np.full(size, np.nan)
        self._i = 0
        self.count = 0

    def add(self, value: float) -> None:
        """Record one value (O(1), no allocation)."""
        self._buf[self._i] = value
        self._i = (self._i + 1) % self._buf.size
        self.count += 1

    def percentile(self, q: float) -> float:
        """Return the q-th percentile of the values held (NaN when empty)."""
        return self.percentiles(q)[0]

    def percentiles(self, *qs: float) -> tuple[float, ...]:
        """Return the ``qs``-th percentiles (NaN when empty), as ``np.percentile`` has them.

        The linear interpolation between the two order statistics around each, found with
        one ``np.partition`` (a tenth of ``np.percentile``'s cost on the window's sizes).
        """
        values = self._buf if self.count >= self._buf.size else self._buf[:self._i]
        n = values.size
        if not n:
            return tuple(math.nan for _ in qs)
        pos = [(n - 1) * q / 100.0 for q in qs]
        lows = [min(int(math.floor(h)), n - 1) for h in pos]
        kth = sorted({k for lo in lows for k in (lo, min(lo + 1, n - 1))})
        part = np.partition(values, kth)
        out = []
        for h, lo in zip(pos, lows):
            a, b = float(part[lo]), float(part[min(lo + 1, n - 1)])
            out.append(a + (h - lo) * (b - a))
        return tuple(out)
