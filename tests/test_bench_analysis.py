"""The realtime benchmark's analysis: which state gaps the machine itself stalled through.

A loom whose process stalls sends the states it owes in a burst, late, and the gap in the
stamps comes after the burst; the stall must be looked for from the instant the state
before the gap was due, not between the two sends around the gap.
"""

from __future__ import annotations

from pathlib import Path
import sys

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / 'bench'))
import realtime_quality  # noqa: E402 - from bench/, on the path above

MS = 1_000_000


def _loom(stall_at: int, stall_ms: int, burst: int, periods: int = 400,
          t0: int = 5_000 * MS, latency: int = 50_000) -> np.ndarray:
    """State trace rows (stamp, send start, send end) of a 1 kHz loom that stalls once.

    Its timer stops at period ``stall_at`` for ``stall_ms``; on waking it sends the
    ``burst`` states it still catches up at once and skips to the present (a stamp gap).
    """
    rows, k = [], 0
    while k < periods:
        due = t0 + k * MS
        if k == stall_at:
            wake = due + stall_ms * MS
            for j in range(burst):
                send = wake + j * 20_000
                rows.append((1_000 * MS + (k + j) * MS, send, send + 10_000))
            k = stall_at + stall_ms  # the periods the timer skipped: no state
            continue
        rows.append((1_000 * MS + k * MS, due + latency, due + latency + 10_000))
        k += 1
    return np.array(rows, np.int64)


def test_the_gap_interval_starts_when_the_state_before_the_gap_was_due():
    states = _loom(stall_at=250, stall_ms=12, burst=3)
    gaps = np.diff(states[:, 0])
    (i,) = np.nonzero(gaps > 5 * MS)[0]
    assert gaps[i] == 10 * MS  # 12 ms stalled, 2 of them caught up after the first state
    assert states[i + 1, 1] - states[i, 1] < MS  # the sends around the gap back to back
    start, end = realtime_quality.gap_interval(states, int(i))
    due = 5_000 * MS + (250 + 2) * MS  # the third state of the burst, the one before the gap
    assert start == due + 50_000  # its stamp on the steady clock, with the send latency
    assert end == states[i + 1, 1]


@pytest.mark.parametrize(('probe_at_ms', 'machine'), [(3.0, 1), (8.0, 1), (30.0, 0)])
def test_a_gap_counts_as_the_machine_s_only_with_a_late_probe_inside_it(probe_at_ms, machine):
    states = _loom(stall_at=250, stall_ms=12, burst=3)
    stall_start = 5_000 * MS + 250 * MS
    # The probe woke 4 ms late, ``probe_at_ms`` into the loom's stall (30: after it).
    woke = stall_start + round(probe_at_ms * MS) + 4 * MS
    probe = np.array([[woke, 4 * MS]], np.int64)
    out = realtime_quality.machine_gaps(states, probe)
    assert out['state_gaps_over_limit'] == 1
    assert out['state_gaps_machine'] == machine
    assert out['probe_worst_ms'] == pytest.approx(4.0)


def test_a_probe_late_by_less_than_the_machine_stall_does_not_count():
    states = _loom(stall_at=250, stall_ms=12, burst=3)
    woke = 5_000 * MS + 256 * MS
    probe = np.array([[woke, realtime_quality.MACHINE_STALL_NS - 1]], np.int64)
    assert realtime_quality.machine_gaps(states, probe)['state_gaps_machine'] == 0


def test_the_probe_s_lost_time_adds_up_a_brown_out_inside_the_interval():
    # Four wake-ups late by 3, 4, 2 and 5 ms across [100, 120] ms: the first began 1 ms
    # before the interval and the last ends 2 ms after it, so only their parts inside count.
    probe = np.array([[102 * MS, 3 * MS], [108 * MS, 4 * MS], [113 * MS, 2 * MS],
                      [122 * MS, 5 * MS], [140 * MS, 9 * MS]], np.int64)
    lost = realtime_quality.lost_within(probe, 100 * MS, 120 * MS)
    assert lost == (2 + 4 + 2 + 3) * MS
    assert realtime_quality.lost_within(probe, 50 * MS, 90 * MS) == 0
    assert realtime_quality.lost_within(probe, 0, 200 * MS) == 23 * MS


def test_the_picks_a_longer_forecast_bridged_are_counted_with_their_worst():
    import pick_stalls  # noqa: PLC0415 - from bench/, on the path above
    # Ages 5, 25, 30, 41 and 42 periods: with a 40-period forecast the watchdog brakes at
    # 42, so 25, 30 and 41 outlasted a 20-period forecast (22) and were bridged.
    p = {'dev_pct': np.array([0.05, 0.10, 0.30, 0.20, 7.0]),
         'stall_ms': np.array([0.0, 12.0, 15.0, 20.0, 30.0]),
         'age': np.array([5, 25, 30, 41, 42]),
         'gap_ms': np.zeros(5)}
    row = pick_stalls.summary('600-quiet', p, horizon=40, beyond=20)
    assert row['all_age_over_watchdog'] == 1
    assert row['off_age_over_watchdog'] == 1
    assert row['bridged'] == 3
    assert row['worst_pct_bridged'] == pytest.approx(0.30)
    assert row['worst_pct_within_forecast'] == pytest.approx(0.30)
    # Judged against the 20-period forecast, four picks used it up.
    assert pick_stalls.summary('600-quiet', p)['all_age_over_watchdog'] == 4
