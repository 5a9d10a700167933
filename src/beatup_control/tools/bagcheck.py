"""What a bag misses of its run: a recording started mid-run, a topic that starts late, gaps.

A run of the loom starts with the main shaft at angle 0 (docs/CONTRACT.md: the shaft joint of
``joint_states`` is the unwrapped angle, one revolution a pick), and every state has one
``joint_commands`` and one ``beater/reference`` message stamped with the state's stamp. So a
bag tells, from itself alone:

- **mid-run start**: the first state's shaft angle is not 0; the run had been going for at
  least ``angle / Ω`` seconds (Ω the shaft speed there) and its picks before are not in the
  bag;
- **states missing** inside ``joint_states``: the shaft angle advances by more than one
  control period between two states (``Ω T``, T the median stamp step; a realtime loom that
  skips periods after an overrun moves its stamps, not its shaft, and is not a gap);
- **a topic that starts late, has gaps or ends early** (``joint_commands``,
  ``beater/reference``): states with no message of their stamp (not the states of a loom
  that stands still, shaft at angle 0 and at rest, until the controller's first command:
  ``loom_sim``'s ``start_on_command``);
- **several runs**: ``joint_states`` stamps that go back in the order of arrival (a bag
  holding two runs, or two looms publishing on one topic): no pick is taken as complete;
- **impacts missing** (``beater/impact``): fewer records up to a pick than the loom's
  ``/diagnostics`` say it published by then (``impacts_published`` and ``pick``; without those
  KeyValues the impacts are not checked).

A stretch of missing messages no longer than ``tolerance`` (default 10 ms; counted in
states, ``round(tolerance / T)``: ten at 1 kHz) is not a finding: a realtime loom's first
state, published before the controller's first command, or a controller that answers a few
states late. Each finding names the picks
it leaves incomplete; :func:`check_bag` returns them with one ``complete`` flag per pick of
the per-pick metrics, which the report uses to compute its figures over the complete picks
only (docs/recording.md, "Partial recordings").

This module reads :class:`beatup_control.tools.bagdata.BagData` and imports nothing from ROS.
"""

from __future__ import annotations

from collections.abc import Sequence
import dataclasses
import math

import numpy as np

from beatup_common import interfaces as contract
from beatup_control.tools.bagdata import BagData

__all__ = ['TOLERANCE', 'STAMP_TOLERANCE', 'Finding', 'Coverage', 'check_bag', 'matched',
           'pick_ranges']

#: Longest stretch of missing messages [s] that is not reported.
TOLERANCE = 0.01
#: Two stamps closer than this [s] are the same (float seconds of epoch stamps: ~0.4 µs).
STAMP_TOLERANCE = 1e-6

TWO_PI = 2.0 * math.pi


def matched(t: np.ndarray, t_src: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each stamp of ``t``: whether ``t_src`` holds it, and its index there (sorted order).

    Returns ``(hit, order_idx)``: ``t_src[order][order_idx[hit]]`` are the matches, where
    ``order = argsort(t_src)``; stamps are the same within :data:`STAMP_TOLERANCE`.
    """
    t = np.asarray(t, dtype=float)
    t_src = np.asarray(t_src, dtype=float)
    if t_src.size == 0 or t.size == 0:
        return np.zeros(t.size, dtype=bool), np.zeros(t.size, dtype=np.int64)
    ts = np.sort(t_src, kind='stable')
    right = np.clip(np.searchsorted(ts, t), 0, ts.size - 1)
    left = np.clip(right - 1, 0, ts.size - 1)
    idx = np.where(np.abs(ts[left] - t) < np.abs(ts[right] - t), left, right)
    return np.abs(ts[idx] - t) <= STAMP_TOLERANCE, idx


def pick_ranges(picks: Sequence[int]) -> str:
    """``[0, 1, 2, 5]`` -> ``'0-2, 5'``."""
    out: list[str] = []
    values = sorted(set(int(p) for p in picks))
    i = 0
    while i < len(values):
        j = i
        while j + 1 < len(values) and values[j + 1] == values[j] + 1:
            j += 1
        out.append(str(values[i]) if i == j else f'{values[i]}-{values[j]}')
        i = j + 1
    return ', '.join(out)


@dataclasses.dataclass(frozen=True)
class Finding:
    """One thing the bag misses."""

    topic: str
    """Fully qualified topic name."""
    kind: str
    """``'mid-run start'``, ``'late start'``, ``'gap'``, ``'early end'``,
    ``'impacts missing'`` or ``'several runs'``."""
    start: float
    """Stamp of the first state concerned [s] (for a mid-run start: the bag's first state)."""
    end: float
    """Stamp of the last state concerned [s]."""
    first_pick: int
    """Pick of the first state concerned."""
    missing: int
    """States (impacts for ``'impacts missing'``) the bag lacks."""
    seconds: float
    """Their duration [s] (NaN for impacts)."""
    picks: tuple[int, ...]
    """Picks of the per-pick metrics it leaves incomplete."""

    def describe(self, t0: float) -> str:
        """One sentence; times from ``t0`` (the bag's first state)."""
        at = f'{self.start - t0:.3f} s'
        if self.kind == 'mid-run start':
            text = (f'the recording starts mid-run: the first state is in pick '
                    f'{self.first_pick}, at least {self.seconds:.3f} s after the run\'s start '
                    f'(shaft angle not 0); picks 0-{self.first_pick - 1} are not in the bag'
                    if self.first_pick > 0 else
                    f'the recording starts mid-run: the first state is {self.seconds:.3f} s '
                    'into pick 0 (shaft angle not 0)')
        elif self.kind == 'several runs':
            text = (f'`{self.topic}` goes back in time {self.missing} time(s) (first from '
                    f'{self.start - t0:.3f} s to {self.end - t0:.3f} s): the bag holds more '
                    'than one run, or two looms on one topic; no pick is taken as complete')
        elif self.kind == 'impacts missing':
            text = (f'`{self.topic}`: at least {self.missing} impact(s) the loom published '
                    f'(its /diagnostics count them) are not in the bag, from pick '
                    f'{self.first_pick} on')
        else:
            what = {'late start': 'starts late', 'gap': 'has a gap',
                    'early end': 'ends early'}[self.kind]
            text = (f'`{self.topic}` {what}: {self.missing} state(s) '
                    f'({self.seconds:.3f} s) without it from {at} (pick {self.first_pick})')
        if self.picks:
            text += f'; incomplete pick(s): {pick_ranges(self.picks)}'
        return text


@dataclasses.dataclass(frozen=True)
class Coverage:
    """What :func:`check_bag` found, and which picks the bag holds whole."""

    findings: tuple[Finding, ...]
    picks: np.ndarray
    """Pick numbers of the per-pick metrics."""
    complete: np.ndarray
    """One bool per entry of ``picks``: no finding concerns it."""
    first_pick: int | None
    """Pick of the bag's first state (None: no state)."""
    t0: float
    """Stamp of the bag's first state [s] (NaN: none)."""
    tolerance: float

    @property
    def partial(self) -> bool:
        """True when anything was found."""
        return bool(self.findings)

    @property
    def run_start_whole(self) -> bool:
        """The bag holds pick 0 of the run, complete."""
        at0 = self.picks == 0
        return bool(at0.any() and self.complete[at0].all())

    @property
    def incomplete_picks(self) -> tuple[int, ...]:
        """Picks of the metrics left incomplete by the findings."""
        return tuple(int(p) for p in self.picks[~self.complete])

    def lines(self) -> list[str]:
        """One sentence per finding."""
        return [f.describe(self.t0) for f in self.findings]


def _stretches(missing: np.ndarray) -> list[tuple[int, int]]:
    """``[(first, last), ...]`` of the runs of True in ``missing`` (inclusive)."""
    edges = np.diff(np.concatenate([[0], missing.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(),
                    (np.flatnonzero(edges == -1) - 1).tolist()))


def check_bag(data: BagData, picks: Sequence[int] | np.ndarray,
              tolerance: float = TOLERANCE) -> Coverage:
    """Check ``data`` for a mid-run start, late topics, gaps and missing impacts.

    Parameters
    ----------
    data : BagData
        The bag.
    picks : sequence of int
        The pick numbers of its per-pick metrics (``PickMetrics.pick``).
    tolerance : float
        Stretches of missing messages up to this long [s] are not reported.

    Returns
    -------
    Coverage
        The findings and the ``complete`` flag of each pick.

    """
    picks = np.asarray(picks, dtype=np.int64)
    js = data.joint_states
    t_all = np.asarray(js.t, dtype=float)
    if t_all.size == 0:
        return Coverage((), picks, np.ones(picks.size, dtype=bool), None, math.nan, tolerance)
    back = np.flatnonzero(np.diff(t_all) < -STAMP_TOLERANCE)
    if back.size:
        # stamps that go back in the order of arrival: two runs in one bag, or two looms on
        # one topic (another DDS domain's loom on the same domain): nothing is one run
        i = int(back[0])
        return Coverage((Finding(
            f'{data.namespace}/{contract.JOINT_STATES}', 'several runs', float(t_all[i]),
            float(t_all[i + 1]), int(np.floor(js.shaft_angle[i + 1] / TWO_PI)),
            int(back.size), math.nan, tuple(int(p) for p in picks)),), picks,
            np.zeros(picks.size, dtype=bool), int(np.floor(js.shaft_angle[0] / TWO_PI)),
            float(t_all[0]), tolerance)
    # one entry per state (a waiting lockstep loom publishes a state again)
    t, first_idx = np.unique(t_all, return_index=True)
    angle = js.shaft_angle[first_idx]
    speed = js.shaft_speed[first_idx]
    pick_of = np.floor(angle / TWO_PI).astype(np.int64)
    period = float(np.median(np.diff(t))) if t.size > 1 else math.nan
    # missing states allowed in a row (counted in states: epoch stamps carry float noise)
    allowed = int(round(tolerance / period)) if math.isfinite(period) and period > 0 else 0
    ns = data.namespace
    findings: list[Finding] = []

    def span(a: int, b: int) -> tuple[int, ...]:
        """Return the picks of states a..b (inclusive) that the metrics hold."""
        inside = (picks >= pick_of[a]) & (picks <= pick_of[b])
        return tuple(int(p) for p in picks[inside])

    # (a) the run's start: shaft angle 0 at the first state
    lead = angle[0] / speed[0] if speed[0] > 0 else (math.inf if angle[0] > 0 else 0.0)
    if lead > tolerance:
        into = (angle[0] - TWO_PI * pick_of[0]) / speed[0] if speed[0] > 0 else math.inf
        findings.append(Finding(
            f'{ns}/{contract.JOINT_STATES}', 'mid-run start', float(t[0]), float(t[0]),
            int(pick_of[0]), 0, float(lead), span(0, 0) if into > tolerance else ()))

    # (c) states missing inside joint_states: the shaft moved more than one period
    if t.size > 1 and math.isfinite(period) and period > 0:
        step = 0.5 * (speed[:-1] + speed[1:]) * period
        with np.errstate(divide='ignore', invalid='ignore'):
            lost = np.where(step > 0, np.rint(np.diff(angle) / step) - 1, 0)
        for i in np.flatnonzero(lost > allowed).tolist():
            findings.append(Finding(
                f'{ns}/{contract.JOINT_STATES}', 'gap', float(t[i]), float(t[i + 1]),
                int(pick_of[i]), int(lost[i]), float(lost[i] * period), span(i, i + 1)))

    # (b, c) per-state topics: one message stamped with each state's stamp. The states before
    # the shaft first moves are a loom standing still until the controller's first command
    # (``start_on_command``): nothing to answer yet, so no late start.
    moving = np.flatnonzero((angle != 0.0) | (speed != 0.0))
    waiting = int(moving[0]) if moving.size else t.size
    for key, stamps in ((contract.JOINT_COMMANDS, data.commands.t),
                        (contract.REFERENCE, data.reference.t)):
        if len(stamps) == 0:
            continue  # not recorded at all: a choice of topics, not a partial recording
        hit, _ = matched(t, np.asarray(stamps, dtype=float))
        for a, b in _stretches(~hit):
            count = b - a + 1
            seconds = count * period if math.isfinite(period) else 0.0
            if count <= allowed or (a == 0 and b < waiting):
                continue
            kind = 'late start' if a == 0 else 'early end' if b == t.size - 1 else 'gap'
            findings.append(Finding(f'{ns}/{key}', kind, float(t[a]), float(t[b]),
                                    int(pick_of[a]), count, seconds, span(a, b)))

    findings += _impact_findings(data, t, pick_of, picks, mid_run=lead > tolerance)
    incomplete = {p for f in findings for p in f.picks}
    complete = ~np.isin(picks, list(incomplete))
    return Coverage(tuple(findings), picks, complete, int(pick_of[0]), float(t[0]),
                    tolerance)


def _impact_findings(data: BagData, t: np.ndarray, pick_of: np.ndarray,
                     picks: np.ndarray, mid_run: bool) -> list[Finding]:
    """Impacts the loom's diagnostics counted but the bag lacks (see the module docstring).

    At a loom status of pick P with N impacts published, the bag should hold N records of
    picks up to P. It may hold more (records of pick P published after the status), so the
    shortfall counted is a lower bound: never a false finding. A shortfall that grows between
    two statuses concerns the picks from the first one's (still open then) to the second's;
    the first shortfall, before the first record, is a late start and concerns the picks
    before that record's pick (or that pick, if none is before it). In a bag recorded from
    mid-run the loom's count includes the impacts before the bag: its first status is the
    baseline, and only a shortfall that grows after it is found.
    """
    counts = []
    for record in data.diagnostics:
        try:
            counts.append((int(record.values['pick']),
                           int(float(record.values['impacts_published']))))
        except (KeyError, ValueError):
            continue
    if not counts:
        return []
    rec_picks = np.sort(np.array([r.pick for r in data.impacts], dtype=np.int64))
    findings: list[Finding] = []
    deficit_before: int | None = None if mid_run else 0
    since = int(pick_of[0])  # the first pick whose impacts no status has counted whole
    topic = f'{data.namespace}/{contract.IMPACT}'
    for pick, published in sorted(counts):
        if pick < pick_of[0]:
            continue
        deficit = published - int(np.searchsorted(rec_picks, pick, side='right'))
        if deficit_before is None:
            deficit_before = deficit
        elif deficit > deficit_before:
            late = deficit_before == 0 and (rec_picks.size == 0 or rec_picks[0] >= since)
            last = max(since, int(rec_picks[0]) - 1) if late and rec_picks.size else pick
            a = min(int(np.searchsorted(pick_of, since)), t.size - 1)
            b = min(int(np.searchsorted(pick_of, last, side='right')), t.size) - 1
            inside = (picks >= since) & (picks <= last)
            findings.append(Finding(
                topic, 'impacts missing', float(t[a]), float(t[max(a, b)]), since,
                deficit - deficit_before, math.nan, tuple(int(p) for p in picks[inside])))
            deficit_before = deficit
        since = max(since, pick)
    return findings
