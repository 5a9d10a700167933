"""The stamp base on the node clock: how far it moves when the clocks drift apart or step."""

from beatup_common.stamps import CLOCK_READ_NS, CLOCK_STEP_NS, CLOCK_TOLERANCE_NS, ClockFollower

MS = 1_000_000
OFFSET = 1_700_000_000 * 10**9  # the node clock (epoch) minus the steady clock at start


def test_a_drift_within_the_tolerance_moves_nothing_and_a_larger_one_moves_it_all():
    clock = ClockFollower(OFFSET)
    mono = 5 * 10**9
    assert clock.move(mono + OFFSET + CLOCK_TOLERANCE_NS, mono, mono) == 0
    assert clock.move(mono + OFFSET - CLOCK_TOLERANCE_NS, mono, mono) == 0
    moved = clock.move(mono + OFFSET + 300_000, mono, mono)  # a slewing clock, 0.3 ms on
    assert moved == 300_000 and clock.offset_ns == OFFSET + 300_000
    assert clock.steps == 0 and not clock.is_step(moved)
    # The next reading on the new offset moves nothing; the drift is measured from there.
    assert clock.move(mono + 10 * MS + OFFSET + 300_000, mono + 10 * MS, mono + 10 * MS) == 0
    assert clock.move(mono + OFFSET + 300_000 - 150_000, mono, mono) == -150_000


def test_a_step_of_the_clock_is_followed_and_counted_either_way():
    clock = ClockFollower(OFFSET)
    mono = 7 * 10**9
    assert clock.move(mono + OFFSET + 72 * MS, mono, mono) == 72 * MS
    assert clock.steps == 1 and clock.is_step(72 * MS)
    assert clock.move(mono + OFFSET + 72 * MS, mono, mono) == 0  # still there: nothing more
    assert clock.move(mono + OFFSET - 3 * MS, mono, mono) == -75 * MS
    assert clock.steps == 2
    assert clock.move(mono + OFFSET - 3 * MS + CLOCK_STEP_NS, mono, mono) == CLOCK_STEP_NS
    assert clock.steps == 2  # exactly the step bound is a drift


def test_a_reading_taken_too_slowly_is_not_trusted():
    clock = ClockFollower(OFFSET)
    before = 9 * 10**9
    after = before + CLOCK_READ_NS  # preempted between the two steady reads
    assert clock.move(before + OFFSET + 72 * MS, before, after) == 0
    assert clock.offset_ns == OFFSET and clock.steps == 0
    # Read quickly, the midpoint of the two steady reads is the instant of the reading.
    after = before + 10_000
    assert clock.move(before + 5_000 + OFFSET + 72 * MS, before, after) == 72 * MS
