"""Commands that reach the drive late, period after period (pure core, no ROS).

A controller that falls behind answers every state some periods late: the drive starts each
command from its entry for the period it arrives in (the forecast), and meanwhile applies
the earlier commands' entries. The offline loop simulates that (``run(late=...)``). Told how
late it is (``BeatupController.forecast(late=...)``), the controller makes the entries for
those periods the torques the drive holds and starts its feedback where the command takes
effect; not told, its feedback acts on a state the drive has already left behind.
"""

from __future__ import annotations

import numpy as np
import pytest

from beatup_control.controller import BeatupController
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_sim.model import BeaterParams, ShaftParams

H = 20
SET = ProfileParams().beat_up_velocity


def _late_run(ppm: float, late: int, tell: bool, picks: int = 30):
    """Commands ``late`` periods late from the fifth pick on; the picks after it [% off]."""
    per_pick = round(60.0 / ppm * 1000)
    start = 5 * per_pick
    r = run(shaft=ShaftParams(picks_per_minute=ppm), picks=picks, horizon=H,
            late=lambda k: late if k >= start else 0, tell_late=tell,
            learning=LearningParams(learning=False))
    v = np.abs(r.metrics().impact_velocity[6:])
    return r, 100 * np.abs(v - SET) / SET


@pytest.mark.parametrize(('ppm', 'late'), [(600.0, 3), (600.0, 5), (600.0, 8), (300.0, 5)])
def test_told_how_late_every_pick_lands_on_target(ppm, late):
    _, on_time = _late_run(ppm, 0, tell=False)
    _, dev = _late_run(ppm, late, tell=True)
    assert np.isfinite(dev).all()
    assert dev.max() < 0.1  # the requirement is 1 %; on time the worst is 0.05 %
    assert dev.max() <= on_time.max() + 0.01


@pytest.mark.parametrize('ppm', [600.0, 300.0])
def test_not_told_a_loop_three_periods_late_goes_unstable(ppm):
    _, dev = _late_run(ppm, 3, tell=False)
    assert (dev > 10.0).sum() > len(dev) // 2


def test_a_command_on_time_is_the_same_told_or_not():
    a, _ = _late_run(600.0, 0, tell=True, picks=10)
    b, _ = _late_run(600.0, 0, tell=False, picks=10)
    assert np.array_equal(a.torque, b.torque)
    assert np.array_equal(a.theta, b.theta)


def test_the_held_entries_are_what_the_drive_applies_meanwhile():
    ref = run(shaft=ShaftParams(picks_per_minute=600.0), picks=8,
              learning=LearningParams(learning=False))
    ctl = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                           shaft_speed=ref.shaft.speed, learning=LearningParams(learning=False))
    ctl.start()
    sent = {}
    for k in range(450):
        ctl.update_values(float(ref.t[k]), float(ref.theta[k]), float(ref.omega[k]),
                          float(ref.shaft_angle[k]), float(ref.shaft_speed[k]))
        late = 4 if k >= 400 else 0
        entries = ctl.forecast(H, late=late)
        sent[k] = (ctl._torque, *entries)
    # State 449's command is 4 late: for period 450 + j the drive holds the newest command
    # that reached it, the one answering state 445 + j (as late, from its entry 4). The
    # command's own torque stays the law's (what a drive without the forecast applies).
    k = 449
    for j in range(1, 4):
        m = k - 4 + j
        assert sent[k][j] == sent[m][4]
    assert sent[k][0] != sent[k - 4][4]
    assert sent[k][4] != sent[k - 4 + 4 - 1][5]  # from entry 4 on: this command's feedback


def test_late_and_lost_commands_are_not_combined():
    with pytest.raises(ValueError, match='late and lose'):
        run(picks=1, horizon=H, late=lambda k: 0, lose=lambda k: False)
