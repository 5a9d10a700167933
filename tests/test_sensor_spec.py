"""The controller told its sensor's datasheet: derived Kalman noise, the count read as an interval.

``FeedbackParams.encoder_counts`` and ``velocity_noise`` are the sensor as a datasheet gives it;
the design derives the measurement noise from them (:func:`beatup_control.design.
measurement_noise`), the controller reads an angle at the middle of its count and the law
takes the count as the interval the angle lies in (docs/control.md, "The sensor"). No rclpy.
"""

import dataclasses
import math

import numpy as np
import pytest

from beatup_control.design import design, measurement_noise
from beatup_control.law import ControlLaw
from beatup_control.params import FeedbackParams
from beatup_sim.model import BeaterParams, ShaftParams, transition
from beatup_sim.sensor import quantise

BEATER = BeaterParams()
COARSE, FINE = 2**12, 2**17


def test_measurement_noise_is_derived_from_the_datasheet_values():
    fb = FeedbackParams(encoder_counts=COARSE, position_noise=2e-5, velocity_noise=0.05)
    q = 2.0 * math.pi / COARSE
    assert fb.position_resolution == pytest.approx(q, rel=1e-15)
    assert fb.position_offset == pytest.approx(q / 2.0, rel=1e-15)
    r = measurement_noise(fb)
    np.testing.assert_allclose(r, [[2e-5**2 + q * q / 12.0, 0.0], [0.0, 0.05**2]],
                               rtol=1e-14)
    ideal = FeedbackParams(encoder_counts=0, position_noise=2e-5)
    assert ideal.position_offset == 0.0
    assert measurement_noise(ideal)[0, 0] == pytest.approx(4e-10, rel=1e-14)


@pytest.mark.parametrize('counts', [COARSE, 5000, FINE])
def test_the_offset_and_the_variance_are_those_of_the_sims_encoder(counts):
    # The sim's encoder reports the last count passed; half a count added makes its error
    # zero-mean, within half a count, with the variance q^2/12 the design assumes.
    fb = FeedbackParams(encoder_counts=counts)
    angles = np.random.default_rng(3).uniform(-1.0, 1.0, 20000)
    err = np.array([quantise(a, counts) for a in angles]) + fb.position_offset - angles
    q = fb.position_resolution
    assert np.max(np.abs(err)) <= q / 2.0 * (1.0 + 1e-9)
    assert abs(np.mean(err)) < 0.01 * q
    assert np.var(err) == pytest.approx(fb.position_variance - fb.position_noise**2, rel=0.03)


def test_a_coarser_encoder_makes_the_filter_trust_the_angle_less():
    gains = [design(BEATER, FeedbackParams(encoder_counts=c, position_noise=1e-6,
                                           velocity_noise=0.05)).observer_gain[0]
             for c in (0, FINE, COARSE)]
    assert gains[0] > gains[1] > gains[2] > 0.0


def _law(counts: int, process_noise: float = 0.1) -> ControlLaw:
    fb = FeedbackParams(encoder_counts=counts, position_noise=1e-6, velocity_noise=0.05,
                        process_noise=process_noise)
    return ControlLaw(design(BEATER, fb), BEATER.torque_limit, 10.0, 'off')


def test_a_prior_inside_the_count_is_not_corrected_by_the_angle():
    law = _law(COARSE)
    q = 2.0 * math.pi / COARSE
    m11, m12 = law.design.observer_gain[:2]
    for offset, innovation in ((0.4 * q, 0.0), (-0.4 * q, 0.0), (0.7 * q, 0.2 * q),
                               (-1.2 * q, -0.7 * q)):
        law.reset(0.1, 0.0)
        law.command(0.0, 0.0, 0.0)  # mode off: zero torque; the prior stays at rest at 0.1
        prior = law.prior_theta
        theta, _ = law.observe(prior + offset, law.prior_omega)
        assert theta == pytest.approx(prior + m11 * innovation, abs=1e-15)
    assert m12 == pytest.approx(law.design.observer_gain[1])


def _error_at_rest(law: ControlLaw, start: float) -> float:
    """Mean angle error of the estimate [rad] once the beater has come to rest in a count.

    The beater moves at 0.3 rad/s past a 2^12 encoder for 100 periods (crossing some 20
    counts), is braked to rest and held there for 400 periods; the true motion is the design
    model's own under the torque the law is told of, and the velocity is measured exactly, so
    any error is the count's.
    """
    J, c, K = BEATER.inertia, BEATER.damping, BEATER.shaft_stiffness
    tr = transition(J, c, K, law.design.period)
    half = math.pi / COARSE
    theta, omega = start, 0.3
    law.reset(quantise(theta, COARSE) + half, omega)
    errors = []
    for k in range(500):
        u = c * omega + K * theta - (J * omega / 0.02 if k >= 100 else 0.0)
        th_hat, _ = law.observe(quantise(theta, COARSE) + half, omega)
        law.applied = u  # the torque over this period, which the law is told of
        law.prior_theta, law.prior_omega = law.predict()
        theta, omega = (tr.p11 * theta + tr.p12 * omega + tr.g1 * u,
                        tr.p21 * theta + tr.p22 * omega + tr.g2 * u)
        if k >= 400:
            errors.append(th_hat - theta)
    return abs(float(np.mean(errors)))


def test_the_count_interval_keeps_what_the_edges_told_at_rest():
    # A beater at rest stays in one count: fused as a point (the middle of the count) the
    # angle pulls the estimate to the middle, a constant error of up to half a count that the
    # next rise only reveals once it moves (the restart's first pick). Read as the interval
    # the angle lies in, the estimate keeps where the count edges passed on the way in put it.
    q = 2.0 * math.pi / COARSE
    told = _law(COARSE)
    # Same gains, the angle fused as a point:
    point = ControlLaw(dataclasses.replace(told.design, feedback=FeedbackParams(
        position_noise=math.sqrt(told.design.feedback.position_variance),
        velocity_noise=0.05, process_noise=0.1)), BEATER.torque_limit, 10.0, 'off')
    assert point.design.observer_gain == told.design.observer_gain
    starts = [0.01 + i * q / 7.3 for i in range(8)]  # rests all over the count
    as_interval = [_error_at_rest(told, s) / q for s in starts]
    as_point = [_error_at_rest(point, s) / q for s in starts]
    # measured: interval 0.001 count at most, point 0.21 count on average (0.40 at most)
    assert max(as_interval) < 0.02
    assert np.mean(as_point) > 0.1 and max(as_point) > 0.3


def test_the_batch_loop_refuses_a_sensor_it_does_not_model():
    from beatup_control.batch import run_batch
    with pytest.raises(ValueError, match='encoder_counts'):
        run_batch([BEATER], [ShaftParams()], feedbacks=[FeedbackParams(encoder_counts=COARSE)])
