"""Records shared by the loom, the contract and the tools: what one impact was.

:class:`ImpactRecord` is produced by the beater model (:mod:`beatup_sim.model`), carried on the
``impact`` topic (:mod:`beatup_common.interfaces`) and read back from bags; it lives here so that
none of them has to import another to share it. Pure Python.
"""

from __future__ import annotations

from typing import NamedTuple

__all__ = ['ImpactRecord']


class ImpactRecord(NamedTuple):
    """One impact of the beater on the cloth fell."""

    time: float
    """Instant of impact [s] (sim time)."""
    pick: int
    """Pick number (completed main-shaft revolutions) at the impact."""
    tau: float
    """Non-dimensional displacement at impact, ``θ/β``."""
    velocity_before: float
    """Beater velocity just before [rad/s]."""
    velocity_after: float
    """Beater velocity just after [rad/s]."""
    impulse: float
    """Angular impulse ``J Δθ'`` [N·m·s] (negative: it pushes the beater back)."""
