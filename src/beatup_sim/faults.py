"""Fault handling and fault injection of the simulated loom: the drive's brake, lost messages.

- :func:`brake_torque`: what the drive applies while the watchdog is tripped, a viscous brake
  around ``safe_torque`` clipped to the torque limit, recomputed at every model step (the
  drive's own loop, not the controller's period). With zero damping it is ``safe_torque``
  alone (torque off). docs/faults.md gives the measured worst case that chose the defaults.
- :class:`DropInjector`: seeded Bernoulli losses of a share of the ``joint_states`` messages
  (parameter ``drop_states``), the same sequence for a given seed in the node and in the
  offline loop, so a lockstep run with losses is reproducible and comparable.

This module imports nothing from ROS.
"""

from __future__ import annotations

import random

__all__ = ['brake_torque', 'DropInjector']


def brake_torque(omega: float, safe_torque: float, damping: float, limit: float) -> float:
    """Return ``safe_torque - damping * omega`` [N·m] clipped to ``±limit``."""
    u = safe_torque - damping * omega
    return limit if u > limit else -limit if u < -limit else u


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
