"""Fault handling and fault injection of the simulated loom: the drive's brake, lost messages.

- :func:`brake_torque`: what the drive applies while the watchdog is tripped, a viscous brake
  around ``safe_torque`` clipped to the torque limit, recomputed at every model step (the
  drive's own loop, not the controller's period). With zero damping it is ``safe_torque``
  alone (torque off). docs/faults.md gives the measured worst case that chose the defaults.
- :func:`drive_torque`: what the drive applies over a period from the last command it holds,
  its forecast entries included (docs/CONTRACT.md, "Late commands"): the entry for the
  period, then the last entry held while the watchdog allows, then the brake;
- :class:`GapInjector`: deterministic runs of lost commands (parameters ``drop_commands``,
  ``drop_commands_every``), the same in the node and in the offline loop;
- :class:`DropInjector`: seeded Bernoulli losses of a share of the ``joint_states`` messages
  (parameter ``drop_states``), the same sequence for a given seed in the node and in the
  offline loop, so a lockstep run with losses is reproducible and comparable.

This module imports nothing from ROS.
"""

from __future__ import annotations

import random

__all__ = ['brake_torque', 'drive_torque', 'hold_limit', 'DropInjector', 'GapInjector']


def brake_torque(omega: float, safe_torque: float, damping: float, limit: float) -> float:
    """Return ``safe_torque - damping * omega`` [N·m] clipped to ``±limit``."""
    u = safe_torque - damping * omega
    return limit if u > limit else -limit if u < -limit else u


def hold_limit(command_timeout_ns: int, period_ns: int) -> int:
    """Return the largest period offset at which the watchdog still holds a plain command.

    The period ``i`` periods after a command's own (``i = 0``: its own) ends ``(i + 2)``
    periods after the command's stamp; the watchdog trips once that exceeds
    ``command_timeout``: offsets up to ``command_timeout // period - 2`` are held (1 at
    3 ms and 1 kHz: the command is applied for its own period and one more).
    """
    return command_timeout_ns // period_ns - 2


def drive_torque(entries: tuple[float, ...], offset: int, held: int) -> float | None:
    """Return the torque over the period ``offset`` periods after the command's own.

    ``entries`` = the command's torque, then its forecast entries; ``held`` =
    :func:`hold_limit`. Within the forecast, the entry for the period; past it, the last
    entry while ``offset <= held``; else None: the watchdog has tripped, the drive brakes.
    """
    if offset < len(entries):
        return entries[offset]
    if offset <= held:
        return entries[-1]
    return None


class GapInjector:
    """Lose runs of consecutive commands: ``length`` of every ``every`` (fault injection).

    The commands answering states ``start + n every`` ... ``start + n every + length - 1``
    (n = 0, 1, ...) are lost. With ``every`` not a multiple of the pick's periods the runs
    start at a different phase of each pick, so a long run tries them all.
    """

    __slots__ = ('length', 'every', 'start', 'lost')

    def __init__(self, length: int, every: int, start: int = 0) -> None:
        if length < 0 or every < 1 or length >= every:
            raise ValueError(f'gap length {length!r} must be in [0, every = {every!r})')
        self.length = int(length)
        self.every = int(every)
        self.start = int(start)
        self.lost = 0
        """Commands lost so far."""

    def __call__(self, k: int) -> bool:
        """Return True when the command answering state ``k`` is to be lost."""
        if self.length == 0 or k < self.start or (k - self.start) % self.every >= self.length:
            return False
        self.lost += 1
        return True


class DropInjector:
    """Decide, message by message, whether a message is lost.

    Parameters
    ----------
    fraction : float
        Probability that a message is dropped, in ``[0, 1)``.
    seed : int
        Seed of the generator (:class:`random.Random`, the same sequence on every platform).

    """

    __slots__ = ('fraction', '_draw', 'drawn', 'dropped')

    def __init__(self, fraction: float, seed: int) -> None:
        if not 0.0 <= fraction < 1.0:
            raise ValueError(f'drop fraction {fraction!r} outside [0, 1)')
        self.fraction = fraction
        self._draw = random.Random(seed).random
        self.drawn = 0
        """Decisions taken."""
        self.dropped = 0
        """Messages dropped."""

    def __call__(self) -> bool:
        """Return True when the next message is to be dropped."""
        self.drawn += 1
        if self._draw() < self.fraction:
            self.dropped += 1
            return True
        return False
