"""Stamps on the node clock, periods on the steady clock.

A realtime node times its periods on the steady clock (``CLOCK_MONOTONIC``) and stamps its
messages on the node clock (the system clock, or ``/clock``) read once at start: stamp =
base + k T. When the node clock moves against the steady clock (a step of the system
clock, or its slewing, seen on virtual machines under load), every later stamp would stay
that far from the node clock, and a reader that compares stamps with its own clock refuses
them as stale for good. :class:`ClockFollower` watches the offset between the two clocks
and says how far the stamp base must move. This module imports nothing from ROS.
"""

from __future__ import annotations

__all__ = ['ClockFollower', 'CLOCK_TOLERANCE_NS', 'CLOCK_STEP_NS', 'CLOCK_READ_NS']

#: A move of the node clock against the steady clock the stamps ignore [ns].
CLOCK_TOLERANCE_NS = 100_000
#: A larger move is a step of the clock (counted) [ns].
CLOCK_STEP_NS = 1_000_000
#: Longest a read of the node clock may take between two steady-clock reads [ns].
CLOCK_READ_NS = 50_000


class ClockFollower:
    """The offset of the node clock from the steady clock, and its moves.

    ``offset_ns`` is the node clock minus the steady clock when the stamp base was taken.
    :meth:`move` takes a reading of the node clock bracketed by two steady-clock reads and
    returns how far the stamp base must move [ns]: 0 while the offset stays within
    ``tolerance_ns`` of the last one followed, or when the reading was too slow to trust
    (the thread preempted between the reads); otherwise the whole move, which becomes the
    new offset. A move beyond ``step_ns`` either way is counted in :attr:`steps`.
    """

    __slots__ = ('offset_ns', 'tolerance_ns', 'step_ns', 'read_ns', 'steps')

    def __init__(self, offset_ns: int, tolerance_ns: int = CLOCK_TOLERANCE_NS,
                 step_ns: int = CLOCK_STEP_NS, read_ns: int = CLOCK_READ_NS) -> None:
        self.offset_ns = offset_ns
        self.tolerance_ns = tolerance_ns
        self.step_ns = step_ns
        self.read_ns = read_ns
        self.steps = 0
        """Moves larger than ``step_ns`` so far."""

    def move(self, clock_ns: int, before_ns: int, after_ns: int) -> int:
        """Return how far the stamp base moves [ns] for a reading of the node clock."""
        if after_ns - before_ns >= self.read_ns:
            return 0
        moved = clock_ns - (before_ns + after_ns) // 2 - self.offset_ns
        if -self.tolerance_ns <= moved <= self.tolerance_ns:
            return 0
        self.offset_ns += moved
        if self.is_step(moved):
            self.steps += 1
        return moved

    def is_step(self, moved_ns: int) -> bool:
        """Whether a move returned by :meth:`move` was a step of the clock."""
        return not -self.step_ns <= moved_ns <= self.step_ns
