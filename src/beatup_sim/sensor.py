"""Sensor realism for the reported beater state: encoder quantisation and velocity noise.

The model's state is exact; what the loom node reports can be made to look like a real
drive's feedback. The angle is quantised as an incremental encoder with ``counts`` lines per
revolution reports it (the angle of the last count passed, ``floor(θ / q) · q`` with
``q = 2π / counts``, so the reading lies within one count below the true angle), and the
velocity gets zero-mean Gaussian noise of standard deviation ``velocity_noise`` rad/s from a
seeded :func:`numpy.random.default_rng`, so two runs with the same seed report the same
numbers.

This module imports nothing from ROS; the noise never feeds back into the model.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ['quantise', 'Sensor']

TWO_PI = 2.0 * math.pi
#: Normal deviates drawn from the generator at a time (one draw per reported sample).
_BLOCK = 4096


def quantise(angle: float, counts: int) -> float:
    """Return ``angle`` [rad] as an encoder of ``counts`` counts per revolution reads it.

    ``counts = 0`` switches quantisation off and returns ``angle`` unchanged. Otherwise the
    result is ``floor(angle / q) * q`` with ``q = 2π / counts``: the angle of the last count
    passed, within one count below the true angle (negative angles included).
    """
    if counts == 0:
        return angle
    if counts < 0:
        raise ValueError(f'counts {counts!r} must be >= 0 (0: off)')
    q = TWO_PI / counts
    return math.floor(angle / q) * q


class Sensor:
    """Quantised angle and noisy velocity of the beater, reproducible from a seed.

    Parameters
    ----------
    encoder_counts : int
        Counts per revolution; 0 reports the exact angle.
    velocity_noise : float
        Standard deviation of the velocity noise [rad/s]; 0 reports the exact velocity.
    seed : int
        Seed of the noise generator.

    Notes
    -----
    One normal deviate is used per sample while the noise is on and none while it is off, so
    the reported stream depends only on the seed and on the sequence of samples and settings,
    never on timing.

    """

    def __init__(self, encoder_counts: int = 0, velocity_noise: float = 0.0,
                 seed: int = 0) -> None:
        self._rng = np.random.default_rng(seed)
        self._block = np.empty(0)
        self._next = 0
        self.encoder_counts = 0
        self.velocity_noise = 0.0
        self.configure(encoder_counts, velocity_noise)

    def configure(self, encoder_counts: int, velocity_noise: float) -> None:
        """Change the resolution and the noise level; the random stream carries on."""
        if encoder_counts < 0:
            raise ValueError(f'encoder_counts {encoder_counts!r} must be >= 0 (0: off)')
        if not (math.isfinite(velocity_noise) and velocity_noise >= 0.0):
            raise ValueError(f'velocity_noise {velocity_noise!r} rad/s must be finite, >= 0')
        self.encoder_counts = int(encoder_counts)
        self.velocity_noise = float(velocity_noise)

    def _normal(self) -> float:
        if self._next >= self._block.size:
            self._block = self._rng.standard_normal(_BLOCK)
            self._next = 0
        value = float(self._block[self._next])
        self._next += 1
        return value

    def position(self, angle: float) -> float:
        """Return the reported angle [rad] for the true ``angle`` [rad]."""
        return quantise(angle, self.encoder_counts)

    def velocity(self, velocity: float) -> float:
        """Return the reported velocity [rad/s] for the true ``velocity`` [rad/s]."""
        if self.velocity_noise == 0.0:
            return velocity
        return velocity + self.velocity_noise * self._normal()
