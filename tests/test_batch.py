"""The batch mode is the offline loop on arrays: each loom of a batch equals offline.run."""

import numpy as np
import pytest

from beatup_control.batch import PieceTable, run_batch, segment_pieces
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.profile import RefPoint, nominal_drrd, plan
from beatup_sim.model import BeaterParams, ShaftParams

PICKS = 12
#: The batch reproduces the loop with learning off (its scope): so is the offline run here.
OFF = LearningParams(learning=False)


def test_pieces_evaluate_as_the_segment():
    """The piece table gives Segment.at to the last bit, head, tail, brake and ends included."""
    profile, beater = ProfileParams(), BeaterParams()
    nominal = nominal_drrd(profile, beater, ShaftParams().speed)
    # a start far outside the limits makes Ruckig brake first
    braking = plan(profile, RefPoint(0.28, -30.0, 0.0), RefPoint(0.0, 0.0, 0.0), None, 0.1)
    assert braking.trajectory.profiles[0][0].brake.duration > 0.0
    # a re-plan from a moving state, as after an impact
    replanned = plan(profile, RefPoint(0.2640896185, -2.2493380418, -1126.3), RefPoint(
        0.0, 0.0, 0.0), 0.0225, t0=0.076)
    for segment in (nominal.rise, nominal.ret, braking, replanned):
        table = PieceTable(1)
        table.set(0, segment_pieces(segment))
        # ... and at every piece's start and one ulp either side, where a phase boundary
        # by absolute time and Ruckig's own (time since the start) can round apart
        starts = [p[0] for p in segment_pieces(segment) if np.isfinite(p[0])]
        times = np.concatenate([
            np.linspace(segment.t0 - 0.01, segment.t1 + 0.01, 3001),
            [segment.t0, segment._rk_t0, segment._rk_t1, segment.t1], starts,
            np.nextafter(starts, -np.inf), np.nextafter(starts, np.inf)])
        for t in times:
            p, v, a = table.at(float(t))
            assert (p[0], v[0], a[0]) == tuple(segment.at(float(t)))


@pytest.mark.parametrize('ppm', [300.0, 600.0])
def test_one_loom_of_a_batch_is_the_offline_run(ppm):
    """Bit for bit: state, command, applied torque, reference and every impact."""
    beater, shaft = BeaterParams(), ShaftParams(picks_per_minute=ppm)
    expected = run(beater, shaft, picks=PICKS, learning=OFF)
    # the loom of interest among others with other parameters, which must not disturb it
    beaters = [BeaterParams(fell_position=0.25), beater, BeaterParams(damping=0.1)]
    shafts = [ShaftParams(picks_per_minute=450.0), shaft, shaft]
    feedbacks = [FeedbackParams(weight_velocity=50.0), FeedbackParams(), FeedbackParams()]
    got = run_batch(beaters, shafts, feedbacks=feedbacks, picks=PICKS, record=True)
    n = expected.t.size
    assert got.periods[1] == n
    np.testing.assert_array_equal(got.theta[1, :n], expected.theta)
    np.testing.assert_array_equal(got.omega[1, :n], expected.omega)
    np.testing.assert_array_equal(got.command[1, :n], expected.command)
    np.testing.assert_array_equal(got.torque[1, :n], expected.torque)
    np.testing.assert_array_equal(got.reference_position[1, :n], expected.reference_position)
    assert got.impacts[1] == expected.impacts
    assert len(got.impacts[1]) >= PICKS
    # and each other loom is its own offline run too
    for i in (0, 2):
        other = run(beaters[i], shafts[i], feedback=feedbacks[i], picks=PICKS, learning=OFF)
        m = other.t.size
        assert got.periods[i] == m
        np.testing.assert_array_equal(got.command[i, :m], other.command)
        assert got.impacts[i] == other.impacts


def test_out_of_scope_runs_are_refused():
    with pytest.raises(ValueError, match='constant speed'):
        run_batch([BeaterParams()], [ShaftParams(run_up_time=1.0)])
    with pytest.raises(ValueError, match='closed loop'):
        run_batch([BeaterParams()], [ShaftParams()],
                  feedbacks=[FeedbackParams(mode='feedforward_only')])
    with pytest.raises(ValueError, match='one ShaftParams'):
        run_batch([BeaterParams()] * 2, [ShaftParams()])
