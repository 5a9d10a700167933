"""The time-varying Kalman gain and the process noise taken from the learned model (no rclpy).

``FeedbackParams.kalman_gain = 'time_varying'`` propagates the filter's covariance every
period and forms the gain from it; after an impact the estimate restarts from the measurement
with the measurement's covariance. ``process_noise_estimate`` takes the unmodelled torque of
each period from the variances of the learned J, c, K (``ModelLearner.variance``), and the
learner weighs each pick's fit by its variance (``LearningParams.learning_drift``).
docs/control.md, "The sensor".
"""

import dataclasses
import math

import control
import numpy as np
import pytest

from beatup_common.schema import ParameterError
from beatup_control.design import DesignRefused, design, measurement_noise, plant
from beatup_control.law import ControlLaw
from beatup_control.learning import ModelLearner
from beatup_control.metrics import summarize
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, LearningParams
from beatup_sim.model import BeaterParams, ShaftParams
from beatup_sim.sensor import Sensor

BEATER = BeaterParams()
COARSE, FINE = 2**12, 2**17


def _feedback(counts: int = COARSE, **kw) -> FeedbackParams:
    return FeedbackParams(encoder_counts=counts, velocity_noise=0.05, **kw)


def _law(fb: FeedbackParams) -> ControlLaw:
    return ControlLaw(design(BEATER, fb), BEATER.torque_limit, 10.0, 'off')


def _run(law: ControlLaw, periods: int) -> list[tuple[float, float, float, float]]:
    """Observe a beater at rest for ``periods`` periods; return the gains M of each."""
    gains = []
    for _ in range(periods):
        law.observe(0.0, 0.0)
        gains.append((law._m11, law._m12, law._m21, law._m22))
        law.command(0.0, 0.0, 0.0)
    return gains


@pytest.mark.parametrize('counts, process_noise', [(COARSE, 0.1), (FINE, 1.0), (0, 1.0),
                                                   (COARSE, 0.01)])
def test_the_time_varying_gain_converges_to_the_dlqe_gain(counts, process_noise):
    fb = _feedback(counts, process_noise=process_noise, kalman_gain='time_varying')
    law = _law(fb)
    law.reset(0.0, 0.0)  # from a measurement: P = R
    assert law.covariance == (fb.position_variance, 0.0, fb.velocity_noise**2)
    gains = _run(law, 3000)
    np.testing.assert_allclose(gains[-1], law.design.observer_gain, rtol=1e-7, atol=1e-12)
    # and its covariance is the steady-state a-posteriori one of control.dlqe
    p = plant(BEATER, fb.period)
    g = np.asarray(p.B)
    rn = measurement_noise(fb)
    qn = g @ g.T * process_noise**2
    _, prior, _ = control.dlqe(np.asarray(p.A), np.eye(2), np.eye(2), (qn + qn.T) / 2, rn)
    np.testing.assert_allclose(law.prior_covariance, np.asarray(prior).ravel()[[0, 1, 3]],
                               rtol=1e-6)


def test_after_an_impact_the_gain_starts_from_the_measurement_and_falls_to_the_steady_one():
    fb = _feedback(COARSE, process_noise=0.03, kalman_gain='time_varying')
    law = _law(fb)
    law.reset(0.0, 0.0)
    _run(law, 3000)
    steady = law.design.observer_gain
    law.observe(0.0, 0.0)
    law.restart_estimate(0.01, -1.0)  # the post-impact state, measured
    assert (law.theta_hat, law.omega_hat) == (0.01, -1.0)
    assert law.covariance == (fb.position_variance, 0.0, 0.05**2)
    law.command(0.0, 0.0, 0.0)
    m22 = [g[3] for g in _run(law, 400)]
    # The first gain weighs the new measurement as much as the restarted estimate (about
    # one half), the steady one 14 times less; in between the gain falls monotonically.
    assert m22[0] == pytest.approx(0.5, abs=0.02)
    assert steady[3] < m22[0] / 10.0
    assert all(b <= a * (1 + 1e-12) for a, b in zip(m22, m22[1:]))
    assert m22[-1] == pytest.approx(steady[3], rel=0.05)


def test_the_steady_gain_restarts_by_the_estimate_alone():
    law = _law(_feedback(COARSE))
    law.reset(0.0, 0.0)
    gains = _run(law, 5)
    before = law.covariance
    law.restart_estimate(0.01, -1.0)
    assert (law.theta_hat, law.omega_hat) == (0.01, -1.0)
    assert not law.time_varying and law.covariance == before
    assert gains[-1] == gains[0] == law.design.observer_gain


def test_switching_to_the_time_varying_gain_is_bumpless():
    steady = _feedback(COARSE, process_noise=0.1)
    a, b = _law(steady), _law(steady)
    for law in (a, b):
        law.reset(0.0, 0.0)
        _run(law, 50)
    b.swap(design(BEATER, dataclasses.replace(steady, kalman_gain='time_varying')))
    a.observe(1e-3, 0.02)
    b.observe(1e-3, 0.02)
    # The time-varying filter starts from the covariance the steady gain stands for: the
    # same gain, the same estimate.
    assert b.time_varying
    assert b.omega_hat == pytest.approx(a.omega_hat, rel=1e-9)
    assert b.theta_hat == pytest.approx(a.theta_hat, rel=1e-12)


def test_the_parameters_are_checked_together():
    with pytest.raises(ParameterError, match='process_noise_estimate'):
        FeedbackParams(process_noise_estimate=True)
    with pytest.raises(ParameterError, match='process_noise_min'):
        FeedbackParams(kalman_gain='time_varying', process_noise_estimate=True,
                       process_noise=0.1, process_noise_min=0.2)
    with pytest.raises(ParameterError, match='kalman_gain'):
        FeedbackParams(kalman_gain='adaptive')


def test_the_margins_are_checked_at_process_noise_min_too():
    # 2^17 and 0.05 rad/s: 46.1 deg at process_noise 1, 38.0 deg at 0.1 (sensor_design.md)
    fb = _feedback(FINE, kalman_gain='time_varying', min_phase_margin=42.0)
    assert design(BEATER, fb).report.phase_margin > 42.0
    with pytest.raises(DesignRefused, match='at process_noise_min: phase margin'):
        design(BEATER, dataclasses.replace(fb, process_noise_estimate=True,
                                           process_noise_min=0.1))


def test_the_torque_variance_is_that_of_the_learned_parameters_errors():
    learner = ModelLearner(BEATER.inertia, BEATER.damping, BEATER.shaft_stiffness, 1e-3,
                           LearningParams())
    r = 0.5  # learning_range: uniform over +-50 % of the given values
    assert learner.variance[0] == pytest.approx((r * BEATER.inertia) ** 2 / 3.0)
    learner.variance = (1e-10, 4e-6, 0.09)
    # delta_J 1e-5 at 1500 rad/s^2, delta_c 2e-3 at 3 rad/s, delta_K 0.3 at 0.2 rad
    assert learner.torque_variance(1500.0, 3.0, 0.2) == pytest.approx(
        1e-10 * 1500.0**2 + 4e-6 * 9.0 + 0.09 * 0.04, rel=1e-14)


def _cv(feedback: FeedbackParams, learning: LearningParams | None = None,
        picks: int = 120) -> tuple[float, list[tuple[float, float, float]]]:
    """Impact-velocity CV of picks 40 to the end, 600 ppm, 2^12 and 0.05 rad/s; the models."""
    models = []

    def hook(k, ctrl, model):  # noqa: ANN001, ANN202
        if k % 100 == 0:
            models.append(ctrl.model)
    r = run(BEATER, ShaftParams(picks_per_minute=600.0, run_up_time=0.0), picks=picks,
            sensor=Sensor(COARSE, 0.05, 1), feedback=feedback,
            learning=learning or LearningParams(), hook=hook)
    m = r.metrics()
    s = summarize(type(m)(*(x[40:] for x in m)), set_velocity=r.profile.beat_up_velocity,
                  from_rest=False)
    return s.impact_velocity_cv, models


def test_a_2_12_encoder_meets_a_third_of_a_percent_with_the_learned_process_noise():
    # Regression guard (bounds set from this measurement): the steady gain at the default
    # process_noise gives CV 1.11 %; the time-varying gain with the process noise of the
    # learned model 0.23 % (seed 1, picks 40-119).
    steady, _ = _cv(_feedback(COARSE))
    learned, _ = _cv(_feedback(COARSE, kalman_gain='time_varying', process_noise_estimate=True))
    assert steady > 0.007
    assert learned < 0.0035
    assert learned < steady / 2.5


def test_noisy_fits_are_averaged_over_more_picks():
    # learning_drift 1 (the old learner: every pick's fit weighed by learning_gain) against
    # the default 1e-4: the learned J scatters over the picks by the fits' noise times
    # sqrt(lambda / (2 - lambda)) in the first, several times less in the second (measured:
    # 0.065 % and 0.009 % of J over picks 50-149).
    fb = _feedback(COARSE, process_noise=0.1)
    _, old = _cv(fb, LearningParams(learning_drift=1.0), picks=150)
    _, new = _cv(fb, picks=150)
    sd_old = np.std([m[0] for m in old[50:]])
    sd_new = np.std([m[0] for m in new[50:]])
    assert sd_new < sd_old / 3.0
    assert abs(np.mean([m[0] for m in new[50:]]) / BEATER.inertia - 1.0) < 1e-3
    assert math.isfinite(sd_new)


def test_a_loom_that_changes_is_caught():
    # The beater's inertia steps by 5 % (4 % of J) at pick 100: the next pick's fit is many
    # standard deviations from the estimate, the learner resets its variance and learns at
    # learning_gain again; meanwhile the innovations, far above their predicted variance,
    # make the filter fall back to process_noise. Measured (seed 0): the pick of the change
    # 1.65 % off, J within 0.07 % 10 picks later (regression guards).
    dev, log = _changed(_feedback(COARSE, kalman_gain='time_varying',
                                  process_noise_estimate=True))
    truth = log['truth']
    assert log[99][1:] == (0, 0)  # no change taken, no alarm, before it
    assert log[99][0] == pytest.approx(BEATER.inertia, rel=1e-3)
    assert log[102][1] == 1 and log[102][2] > 0
    assert log[110][0] == pytest.approx(truth, rel=2e-3)
    assert dev[100] < 0.03
    assert dev[90:100].max() < 0.01 and dev[103:111].max() < 0.015
    # The default filter (steady gain, process_noise 1) follows the measurement: 0.42 %.
    default, _ = _changed(_feedback(COARSE))
    assert default[100] < 0.015


def _changed(fb: FeedbackParams) -> tuple[np.ndarray, dict]:
    """Run 112 picks at 600 ppm, the beater 5 % heavier from pick 100; |deviation|, log."""
    log = {}

    def hook(k, ctrl, model):  # noqa: ANN001, ANN202
        pick = model.shaft.pick
        if pick == 100 and 'truth' not in log:
            b = model.beater
            model._set_beater(dataclasses.replace(b, beater_inertia=1.05 * b.beater_inertia))
            log['truth'] = model.beater.inertia
        if pick not in log:
            log[pick] = (ctrl.learner.estimate[0], ctrl.learner.changes, ctrl._law.alarms)
    r = run(BEATER, ShaftParams(picks_per_minute=600.0, run_up_time=0.0), picks=112,
            sensor=Sensor(COARSE, 0.05, 0), feedback=fb, hook=hook)
    m = r.metrics()
    return np.abs(m.impact_velocity / r.profile.beat_up_velocity - 1.0), log


def test_the_batch_loop_refuses_the_time_varying_gain():
    from beatup_control.batch import run_batch
    with pytest.raises(ValueError, match='kalman_gain'):
        run_batch([BEATER], [ShaftParams()],
                  feedbacks=[FeedbackParams(kalman_gain='time_varying')])
