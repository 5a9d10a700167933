"""Live parameter changes in LoomModel.schedule never make the state jump (regression)."""

import dataclasses

from beatup_sim.model import TWO_PI, BeaterParams, LoomModel, ShaftParams


def resting_on_fell_before_a_pick_boundary():
    model = LoomModel(BeaterParams(), ShaftParams(), 5e-4, theta=0.28)
    for _ in range(5):
        model.step(12.0)  # 12 N*m presses the beater on the fell (static 0.4 rad > 0.28)
    assert (model.theta, model.omega) == (0.28, 0.0)
    model.shaft.angle = TWO_PI - 1e-6  # the next step crosses into pick 1
    return model


def test_fell_moved_behind_a_resting_beater_waits_until_the_beater_is_clear():
    model = resting_on_fell_before_a_pick_boundary()
    model.schedule(beater=dataclasses.replace(model.beater, fell_position=0.25))
    thetas = []
    for _ in range(4):
        model.step(12.0)
        thetas.append(model.theta)
    assert thetas == [0.28] * 4 and model.beater.fell_position == 0.28  # no jump to 0.25
    while model.theta > 0.2:  # pull back: the new fell applies at the first step behind it
        before = model.theta
        model.step(-12.0)
        assert model.beater.fell_position == (0.25 if model.theta <= 0.25 else 0.28)
        assert abs(model.theta - before) < 0.01  # continuous: no jump to the new fell
    assert model.beater.fell_position == 0.25 and model.shaft.pick == 1


def test_fell_moved_forward_applies_at_the_pick_boundary():
    model = resting_on_fell_before_a_pick_boundary()
    model.schedule(beater=dataclasses.replace(model.beater, fell_position=0.3),
                   shaft=ShaftParams(picks_per_minute=600.0))
    model.step(12.0)
    assert model.beater.fell_position == 0.3 and model.shaft.params.picks_per_minute == 600.0
    assert model.theta == 0.28  # θ continuous; the beater then moves on towards the new fell
