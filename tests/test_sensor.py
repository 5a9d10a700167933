"""Encoder quantisation and seeded velocity noise (beatup_sim.sensor, pure)."""

import math

import numpy as np
import pytest

from beatup_sim.sensor import Sensor, quantise


@pytest.mark.parametrize('angle', [0.0, 0.1234, -0.1234, 6.5, -7.0, 1e-9])
@pytest.mark.parametrize('counts', [1, 4096, 10000])
def test_quantise_floors_to_a_count(angle, counts):
    q = 2 * math.pi / counts
    value = quantise(angle, counts)
    assert value <= angle < value + q + 1e-15
    assert value / q == pytest.approx(round(value / q), abs=1e-9)


def test_quantise_off_and_invalid():
    assert quantise(0.123456789, 0) == 0.123456789
    with pytest.raises(ValueError):
        quantise(0.1, -1)


def test_encoder_resolution_example():
    # 4096 counts/rev: 1.534 mrad a count; 0.28 rad is between counts 182 and 183.
    assert quantise(0.28, 4096) == pytest.approx(182 * 2 * math.pi / 4096)


def test_noise_is_reproducible_from_the_seed_and_has_the_set_deviation():
    a = Sensor(velocity_noise=0.2, seed=3)
    b = Sensor(velocity_noise=0.2, seed=3)
    c = Sensor(velocity_noise=0.2, seed=4)
    xa = np.array([a.velocity(1.0) for _ in range(20000)])
    xb = np.array([b.velocity(1.0) for _ in range(20000)])
    xc = np.array([c.velocity(1.0) for _ in range(20000)])
    np.testing.assert_array_equal(xa, xb)
    assert not np.array_equal(xa, xc)
    assert xa.mean() == pytest.approx(1.0, abs=0.01)
    assert xa.std() == pytest.approx(0.2, rel=0.03)


def test_off_by_default_and_reconfigurable_without_restarting_the_stream():
    s = Sensor(seed=1)
    assert s.velocity(2.5) == 2.5 and s.position(0.3) == 0.3
    s.configure(4096, 0.1)
    assert s.position(0.28) == quantise(0.28, 4096) and s.velocity(2.5) != 2.5
    # One draw per noisy sample, none while the noise is off: the stream carries on.
    ref = Sensor(velocity_noise=0.1, seed=9)
    expected = [ref.velocity(0.0), ref.velocity(0.0)]
    s = Sensor(velocity_noise=0.1, seed=9)
    first = s.velocity(0.0)
    s.configure(0, 0.0)
    assert s.velocity(0.0) == 0.0
    s.configure(0, 0.1)
    assert [first, s.velocity(0.0)] == expected
    with pytest.raises(ValueError):
        s.configure(-1, 0.0)
    with pytest.raises(ValueError):
        s.configure(0, math.nan)
