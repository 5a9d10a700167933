"""Commissioning: the fit on synthetic data with known answers, and the run over ROS.

Pure-core tests first (no rclpy): the vectorised transition against the model's, the
excitation's limits, the output-error fit on data stepped by :class:`beatup_sim.model.
LoomModel` and read through :class:`beatup_sim.sensor.Sensor` (2^17 counts, 0.05 rad/s), the
refusals, the impact-law choice and the parameter file. Then the ROS test: ``beatup_identify``
as its own process against an in-process lockstep ``loom_sim`` on a plant far from the
defaults, and a controller started with the file it wrote, closing the loop.

The 2 % bound on J, c and K is the commissioning requirement, not a fit to a measurement; the
errors measured are far smaller (bench/results/identify.md).
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
import rosutil
from std_msgs.msg import Float64MultiArray
import yaml

from beatup_common.interfaces import IMPACT, QOS, decode_impact
from beatup_common.schema import ParameterError, specs
from beatup_control.identify import (
    Commissioning,
    IdentifyParams,
    Plant,
    design_excitation,
    estimate_fell,
    fit_impact_law,
    fit_plant,
    parameter_yaml,
    plant_refusals,
    segments,
    simulate,
    transition_at,
)
from beatup_control.ros.node import BeatupControllerNode, _groups
from beatup_sim.model import BeaterParams, ImpactRecord, LoomModel, ShaftParams, transition
from beatup_sim.sensor import Sensor

ROOT = Path(__file__).resolve().parents[1]
PRIOR = BeaterParams()
H = 1e-3
COUNTS = 2**17
NOISE = 0.05


def far(**changes) -> BeaterParams:
    return dataclasses.replace(PRIOR, **changes)


def scaled_inertia(factor: float) -> dict:
    return dict(shaft_inertia=PRIOR.shaft_inertia * factor,
                beater_inertia=PRIOR.beater_inertia * factor)


#: Plants far from the defaults (the prior every run starts from).
FAR_PLANTS = {
    'J x0.6': far(**scaled_inertia(0.6)),
    'J x1.5': far(**scaled_inertia(1.5)),
    'K x0.6': far(shaft_stiffness=18.0),
    'K x1.6': far(shaft_stiffness=48.0),
    'c x10': far(damping=0.3),
    'fell 0.22': far(fell_position=0.22),
    'newton e 0.3': far(impact_model='newton', restitution=0.3),
}


def record(plant: BeaterParams, torque: np.ndarray, counts: int = COUNTS,
           noise: float = NOISE, seed: int = 3, theta0: float = 0.0):
    """Step the loom model (2 steps a period) under ``torque``; return y and u per period."""
    model = LoomModel(plant, ShaftParams(), H / 2, theta=theta0)
    sensor = Sensor(counts, noise, seed)
    y = [sensor.position(model.theta)]
    for u in torque:
        model.step(u)
        model.step(u)
        y.append(sensor.position(model.theta))
    return np.array(y), np.asarray(torque, float)


# -- the exact discrete model -----------------------------------------------------------


@pytest.mark.parametrize('damping', [0.03, 1.0, 2 * math.sqrt(30.0 * 0.015), 5.0])
def test_transition_at_equals_the_model_transition(damping):
    # Under-, critically and over-damped, over short and long intervals.
    plant = Plant(0.015, damping, 30.0)
    t = np.array([1e-4, 1e-3, 0.05, 0.7, 3.0])
    mine = np.array(transition_at(plant, t))
    theirs = np.array([transition(*plant, ti) for ti in t]).T
    np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-15)


def test_excitation_stays_inside_travel_and_torque_and_is_jerk_limited():
    plant = Plant.of(PRIOR)
    exc = design_excitation(plant, 0.0, 0.14, 20.0, 3.0, H, j_max=2e5, seed=4)
    assert exc.torque.size >= 0.8 * 3000  # it ends with the first return to rest after 80 %
    assert np.abs(exc.torque).max() <= 20.0 + 1e-9
    assert exc.position.min() >= -1e-12 and exc.position.max() <= 0.14 + 1e-12
    assert exc.position[0] == 0.0 and abs(exc.position[-1]) < 1e-9  # rest at travel_min
    # The motion the model makes under it follows the reference (the torque is its
    # feedforward, held over each period: the staircase leaves a little ringing, within 1 %
    # of the travel), and its jerk stays within the limit: the torque's rate of change is
    # J j_max + c a + K v at most.
    y, _ = record(PRIOR, exc.torque, counts=0, noise=0.0)
    assert np.abs(y[:-1] - exc.position).max() < 0.01 * 0.14
    du = np.abs(np.diff(exc.torque)) / H
    assert du.max() <= plant.inertia * 2e5 * 1.05 + plant.stiffness * 10.0 + 1500.0


# -- the fit ----------------------------------------------------------------------------


def excitation_record(plant: BeaterParams, counts=COUNTS, noise=NOISE, seed=3):
    # Designed from the plant itself, as the excitation stage is from the pilot's model, so
    # that the motion stays inside the travel (the record has no impact).
    exc = design_excitation(Plant.of(plant), 0.0, 0.14, 20.0, 4.0, H, seed=seed)
    y, u = record(plant, exc.torque, counts, noise, seed)
    assert y.max() < 0.15
    valid = np.ones(y.size, bool)
    valid[-1] = False
    return y, np.concatenate([u, [0.0]]), valid


def test_fit_is_exact_without_noise():
    plant = FAR_PLANTS['c x10']
    y, u, valid = excitation_record(plant, counts=0, noise=0.0)
    fit = fit_plant(segments(y, u, valid), H, Plant.of(PRIOR))
    np.testing.assert_allclose(fit.plant, Plant.of(plant), rtol=1e-7)
    assert fit.residual_rms < 1e-9 and abs(fit.offset) < 1e-9


@pytest.mark.parametrize('name', ['J x0.6', 'J x1.5', 'K x0.6', 'K x1.6', 'c x10'])
def test_fit_with_encoder_and_noise_is_within_two_percent_and_its_interval(name):
    plant = FAR_PLANTS[name]
    y, u, valid = excitation_record(plant)
    fit = fit_plant(segments(y, u, valid), H, Plant.of(PRIOR))
    truth = np.array(Plant.of(plant))
    err = np.abs(np.array(fit.plant) / truth - 1.0)
    assert err.max() < 0.02, err
    # The residual is the encoder's quantisation (q/sqrt(12) = 1.4e-5 rad) and the offset
    # its half count (a floor-quantising encoder reads low by q/2 on average).
    q = 2 * math.pi / COUNTS
    assert fit.residual_rms == pytest.approx(q / math.sqrt(12), rel=0.1)
    assert fit.offset == pytest.approx(-q / 2, rel=0.1)
    # The true values lie within four half-widths of the 95 % intervals (a loose check
    # that the intervals are of the right size, not 10x too narrow).
    assert (np.abs(np.array(fit.plant) - truth) <= 4 * np.array(fit.interval)).all()
    assert not plant_refusals(fit, IdentifyParams())


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_intervals_hold_with_a_coarse_encoder(seed):
    # 4096 counts: the quantisation error is correlated while the beater creeps or rests,
    # which white-noise intervals ignore; the Newey-West intervals must contain the error
    # (with a 1.5 x allowance, three seeds).
    run = simulate(PRIOR, PRIOR, IdentifyParams(seed=seed + 1, beatups=0),
                   encoder_counts=4096, velocity_noise=NOISE, seed=seed)
    fit = run.result.plant
    err = np.abs(np.array(fit.plant) - np.array(Plant.of(PRIOR)))
    assert (err <= 1.5 * np.array(fit.interval)).all(), (err, fit.interval)
    # A residual at the encoder's own quantisation is no poor fit.
    assert fit.quantum == pytest.approx(2 * math.pi / 4096, rel=1e-9)
    assert not any(r.startswith('poor fit') for r in run.result.refusals)


def test_a_tiny_excitation_is_refused_as_too_small():
    exc = design_excitation(Plant.of(PRIOR), 0.0, 0.0005, 0.05, 0.3, H, v_max=0.05, seed=2)
    y, u = record(PRIOR, exc.torque)
    valid = np.ones(y.size, bool)
    valid[-1] = False
    fit = fit_plant(segments(y, np.concatenate([u, [0.0]]), valid), H, Plant.of(PRIOR))
    reasons = plant_refusals(fit, IdentifyParams())
    assert any('excitation too small' in r and 'spans' in r for r in reasons), reasons
    assert any('interval of c' in r for r in reasons), reasons


def test_a_loom_that_is_not_the_linear_model_is_refused_as_a_poor_fit():
    # Coulomb friction of 0.5 N*m the model does not have: the reported torque is not all
    # the torque that acts.
    exc = design_excitation(Plant.of(PRIOR), 0.0, 0.14, 20.0, 3.0, H, seed=5)
    model = LoomModel(PRIOR, ShaftParams(), H / 2)
    y = [model.theta]
    for u in exc.torque:
        for _ in range(2):
            model.step(u - 0.5 * math.copysign(1.0, model.omega) if model.omega else u)
        y.append(model.theta)
    y = np.array(y)
    valid = np.ones(y.size, bool)
    valid[-1] = False
    fit = fit_plant(segments(y, np.concatenate([exc.torque, [0.0]]), valid), H,
                    Plant.of(PRIOR))
    reasons = plant_refusals(fit, IdentifyParams())
    assert any(r.startswith('poor fit') for r in reasons), (fit, reasons)


def test_segments_split_at_invalid_periods_and_drop_short_runs():
    y = np.arange(30.0)
    u = np.ones(30)
    valid = np.ones(30, bool)
    valid[[12, 29]] = False
    valid[20] = False
    segs = segments(y, u, valid, min_length=8)
    # [0..12] (periods 0-11), [13..20] (13-19), [21..29] (21-28)
    assert [(s.first, s.y.size, s.u.size) for s in segs] == [(0, 13, 12), (13, 8, 7),
                                                             (21, 9, 8)]
    assert [s.first for s in segments(y, u, valid, min_length=10)] == [0]


# -- fell and impact law ----------------------------------------------------------------


def test_fell_from_the_state_before_each_impact():
    plant = far(fell_position=0.2)
    model = LoomModel(plant, ShaftParams(), H / 2, theta=0.05)
    sensor = Sensor(COUNTS, NOISE, 9)
    stamps, y, u, impacts = [], [], [], []
    for k in range(3000):  # a torque whose equilibrium swings past the fell: impacts
        torque = 5.0 + 4.0 * math.sin(2 * math.pi * 2.0 * k * H)
        stamps.append(k * 1_000_000)
        y.append(sensor.position(model.theta))
        u.append(torque)
        for _ in range(2):
            impacts += model.step(torque)
    assert len(impacts) > 5
    offset = -math.pi / COUNTS  # the encoder's half count
    fell = estimate_fell(Plant.of(plant), offset, H, np.array(stamps), np.array(y),
                         np.array(u), np.ones(len(y), bool), impacts)
    assert fell is not None and fell.impacts >= 5
    assert fell.position == pytest.approx(0.2, abs=2e-5)
    assert abs(fell.position - 0.2) <= 4 * fell.interval + 1e-6


def _impacts(law: str, e: float = 0.5) -> tuple[BeaterParams, list[ImpactRecord]]:
    beater = far(impact_model=law, restitution=e)
    model = LoomModel(beater, ShaftParams(), H / 2)
    out = []
    for vb in (0.3, 0.8, 1.5, 2.5, 4.0, 9.0):
        model.theta, model.omega = beater.fell_position - 1e-6, vb
        out += model.step(0.0)
    return beater, out


@pytest.mark.parametrize('law', ['paper', 'newton'])
def test_the_impact_law_that_made_the_jumps_is_chosen(law):
    beater, impacts = _impacts(law, 0.35)
    fit = fit_impact_law(impacts, beater, ShaftParams().speed)
    assert fit.model == law
    assert fit.relative[law] < 1e-6 and fit.relative[{'paper': 'newton',
                                                      'newton': 'paper'}[law]] > 0.1
    if law == 'newton':
        assert fit.restitution == pytest.approx(0.35, rel=1e-6)
    else:
        assert fit.jump_ratio == pytest.approx(1.0, rel=1e-6)


# -- whole runs against the model -------------------------------------------------------


@pytest.mark.parametrize('name', list(FAR_PLANTS))
def test_commissioning_of_far_plants(name):
    plant = FAR_PLANTS[name]
    run = simulate(plant, PRIOR, IdentifyParams(), encoder_counts=COUNTS,
                   velocity_noise=NOISE, seed=7)
    result = run.result
    assert result.accepted, result.summary()
    b = result.beater
    assert b.inertia == pytest.approx(plant.inertia, rel=0.02)
    assert b.damping == pytest.approx(plant.damping, rel=0.02)
    assert b.shaft_stiffness == pytest.approx(plant.shaft_stiffness, rel=0.02)
    assert b.fell_position == pytest.approx(plant.fell_position, abs=1e-4)
    assert b.impact_model == plant.impact_model
    if plant.impact_model == 'newton':
        assert b.restitution == pytest.approx(plant.restitution, rel=0.01)
    text = parameter_yaml(result, ShaftParams())
    values = yaml.safe_load(text)['/beatup_controller']['ros__parameters']
    assert BeaterParams(**{f.name: values[f.name]
                           for f in dataclasses.fields(BeaterParams)}) == b


def test_a_drive_without_effort_feedback_is_identified_from_the_commands():
    plant = FAR_PLANTS['K x1.6']
    run = simulate(plant, PRIOR, IdentifyParams(beatups=3), encoder_counts=COUNTS,
                   velocity_noise=NOISE, report_effort=False)
    assert run.result.accepted, run.result.summary()
    assert run.result.beater.shaft_stiffness == pytest.approx(48.0, rel=0.02)


def test_an_impact_during_the_impact_free_stage_is_refused():
    # The fell sits at 0.1 rad but the prior says 0.34: the excitation reaches it.
    plant = far(fell_position=0.1)
    prior = far(fell_position=0.34)
    run = simulate(plant, prior, IdentifyParams(), encoder_counts=COUNTS)
    assert not run.result.accepted and run.result.beater is None
    assert any('impact' in r and 'fell lies closer' in r for r in run.result.refusals)
    with pytest.raises(ValueError, match='refused'):
        parameter_yaml(run.result, ShaftParams())


def test_a_torque_budget_that_cannot_move_the_beater_is_refused():
    run = simulate(PRIOR, PRIOR, IdentifyParams(torque_fraction=0.001))
    assert not run.result.accepted
    assert any(r.startswith('excitation too small') for r in run.result.refusals)


def test_no_fell_within_max_displacement_is_refused():
    # Beat-ups that reach max_displacement without an impact: an open loom, no fell there.
    plant = far(fell_position=0.35, max_displacement=0.35)
    prior = far(fell_position=0.28, max_displacement=0.33)
    run = simulate(plant, prior, IdentifyParams(beatups=2), encoder_counts=COUNTS)
    assert any(r.startswith('fell not found') for r in run.result.refusals), (
        run.result.summary())


def test_the_parameter_file_names_only_parameters_the_controller_declares():
    declared = {s.name for g in _groups().values() for s in specs(g)}
    run = simulate(FAR_PLANTS['K x1.6'], PRIOR, IdentifyParams(beatups=3))
    values = yaml.safe_load(parameter_yaml(run.result, ShaftParams()))
    names = set(values['/beatup_controller']['ros__parameters'])
    assert names <= declared
    assert {'beater_inertia', 'shaft_stiffness', 'damping', 'fell_position',
            'impact_model'} <= names


def test_commissioning_refuses_a_travel_not_behind_the_fell():
    with pytest.raises(ParameterError, match='travel_min'):
        Commissioning(PRIOR, IdentifyParams(travel_min=0.3), H)


# -- over ROS ---------------------------------------------------------------------------

#: The plant of the ROS test: lighter, stiffer, ten times the damping, fell moved.
ROS_PLANT = dict(beater_inertia=0.006, shaft_inertia=0.003, shaft_stiffness=48.0,
                 damping=0.3, fell_position=0.25)
SENSOR = dict(encoder_counts=COUNTS, velocity_noise=NOISE)


def test_identify_over_ros_then_the_controller_runs_on_the_file(tmp_path):
    out = tmp_path / 'identified.yaml'
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(ROOT / 'src'), os.environ.get('PYTHONPATH', '')]))
    plant = far(**ROS_PLANT)
    # 1. beatup_identify, its own process, against a lockstep loom in this process.
    with rosutil.ros_session(executor='events') as ros:
        sim = ros.sim(mode='lockstep', lockstep_resend=0.05, **SENSOR, **ROS_PLANT)
        proc = subprocess.Popen(
            [sys.executable, '-m', 'beatup_control.tools.identify', '--ros-args',
             '--params-file', str(ROOT / 'config' / 'loom.yaml'), '-p',
             f'output:={out}'], env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        try:
            deadline = time.monotonic() + 300
            while proc.poll() is None and time.monotonic() < deadline:
                ros.executor.spin_once(timeout_sec=0.01)
            log = proc.communicate(timeout=10)[0] if proc.poll() is not None else ''
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 0, log
        assert sim.impacts_published > 0
    assert 'accepted' in log and f'wrote {out}' in log
    values = yaml.safe_load(out.read_text())['/beatup_controller']['ros__parameters']
    J = values['shaft_inertia'] + values['beater_inertia']
    assert J == pytest.approx(plant.inertia, rel=0.02)
    assert values['shaft_stiffness'] == pytest.approx(plant.shaft_stiffness, rel=0.02)
    assert values['damping'] == pytest.approx(plant.damping, rel=0.02)
    assert values['fell_position'] == pytest.approx(plant.fell_position, abs=1e-4)

    # 2. The controller started with the file closes the loop on the same loom. The file
    # holds every physical parameter; given after loom.yaml it wins over its /** block.
    args = ['--ros-args', '--params-file', str(ROOT / 'config' / 'controller.yaml'),
            '--params-file', str(ROOT / 'config' / 'loom.yaml'), '--params-file', str(out)]
    with rosutil.ros_session(args, executor='events') as ros:
        impacts = []
        probe = ros.add(rclpy.create_node('probe', context=ros.context))
        probe.create_subscription(Float64MultiArray, IMPACT,
                                  lambda m: impacts.append(decode_impact(m)), QOS[IMPACT])
        ctl = ros.add(BeatupControllerNode(
            context=ros.context, parameter_overrides=[Parameter('use_sim_time', value=True)]))
        assert ctl.controller is not None, 'the controller refused the identified file'
        beater = ctl.parameters['beater']
        assert beater.inertia == pytest.approx(J, rel=1e-12)
        assert beater.fell_position == values['fell_position']
        for name, value in values.items():  # the node declares and took every value
            assert ctl.get_parameter(name).value == value, name
        sim = ros.sim(mode='lockstep', lockstep_resend=0.05, **SENSOR, **ROS_PLANT)
        deadline = time.monotonic() + 10
        while sim.impact_publisher.get_subscription_count() < 2:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        picks = 20
        assert ros.spin_until(lambda: sim.model.shaft.pick >= picks, 240)
        ros.spin_until(lambda: len(impacts) == sim.impacts_published, 10)
    first: dict[int, float] = {}
    for r in impacts:
        first.setdefault(r.pick, r.velocity_before)
    v = np.array([first[p] for p in range(5, picks)])
    target = ctl.parameters['profile'].beat_up_velocity
    print(f'\nidentified controller on the far plant: impact velocity mean {v.mean():.4f} '
          f'rad/s (set {target}), per pick {v.min():.4f} to {v.max():.4f}')
    # Every pick is beaten up; the mean hits the set velocity. The spread is the 0.05 rad/s
    # velocity noise through the loop (regression guard: measured within 2 %).
    assert len(v) == picks - 5
    assert v.mean() == pytest.approx(target, rel=0.01)
    assert np.abs(v / target - 1).max() < 0.05


def test_the_user_doc_holds_the_rendered_parameter_table():
    from beatup_common.schema import markdown_table
    from beatup_control.tools.identify import IdentifyNodeParams

    text = (ROOT / 'docs' / 'identification.md').read_text()
    assert markdown_table(IdentifyParams(), IdentifyNodeParams()) in text
