"""The loom node spun in-process: rates, lockstep, watchdog, bad input, parameters, impacts.

Each test owns an ``rclpy.context.Context`` and one ``SingleThreadedExecutor`` that spins the
loom node and a probe node (the stand-in controller) in bounded ``spin_once`` loops
(tests/rosutil.py); nothing asserts on wall-clock speed (the bounds only stop a test that
would hang). DDS is isolated per run by tests/conftest.py.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import GetParameters, SetParameters
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rosgraph_msgs.msg import Clock
import rosutil
from rosutil import levels_of, read_until, values_of
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from beatup_common.interfaces import (
    BEATER_JOINT,
    CLOCK,
    CLOCK_QOS,
    COMMAND_QOS,
    DIAGNOSTICS,
    DIAGNOSTICS_QOS,
    IMPACT,
    IMPACT_QOS,
    JOINT_COMMANDS,
    JOINT_STATES,
    SHAFT_JOINT,
    STATE_QOS,
    decode_impact,
)
from beatup_common.ros import messages as ros_io
from beatup_common.ros.messages import LoomState
from beatup_common.schema import ParameterError, specs
from beatup_sim.model import TWO_PI, BeaterParams, LoomModel, ShaftParams
from beatup_sim.ros.node import LoomSimNode
from beatup_sim.ros.node_params import LoomNodeParams

ROOT = Path(__file__).resolve().parents[1]
YAML = ROOT / 'config' / 'loom.yaml'
MS = 1_000_000
T = MS  # default control period [ns]


class Probe:
    """A test node: records what the loom publishes and answers states with ``law``."""

    def __init__(self, context: Context, law=None, use_sim_time: bool = False,
                 name: str = 'probe') -> None:
        self.node = rclpy.create_node(
            name, context=context,
            parameter_overrides=[Parameter('use_sim_time', value=use_sim_time)])
        self.law = law
        self.states: list[LoomState] = []  # one per stamp, in arrival order
        self.received = 0
        self.clock: list[int] = []
        self.impacts = []
        self.diagnostics: list[dict[str, str]] = []
        self.levels: list[bytes] = []
        self.sent: list[tuple[int, float]] = []
        self._cmd = ros_io.new_command_message()
        self.publisher = self.node.create_publisher(JointState, JOINT_COMMANDS, COMMAND_QOS)
        self.node.create_subscription(JointState, JOINT_STATES, self._on_state, STATE_QOS)
        self.node.create_subscription(
            Clock, CLOCK, lambda m: self.clock.append(ros_io.stamp_to_ns(m.clock)), CLOCK_QOS)
        self.node.create_subscription(
            Float64MultiArray, IMPACT, lambda m: self.impacts.append(decode_impact(m)),
            IMPACT_QOS)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diagnostics,
                                      DIAGNOSTICS_QOS)

    def _on_state(self, msg: JointState) -> None:
        state = ros_io.decode_state(msg)
        assert isinstance(state, LoomState), state
        self.received += 1
        if self.states and state.stamp_ns == self.states[-1].stamp_ns:
            return  # a lockstep resend of the state already answered
        self.states.append(state)
        if self.law is not None:
            torque = self.law(state)
            if torque is not None:
                self.send(state.stamp_ns, torque)

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == '/loom_sim':
                self.levels.append(status.level)
                self.diagnostics.append({kv.key: kv.value for kv in status.values})

    def send(self, stamp_ns: int, torque: float) -> None:
        self.publisher.publish(ros_io.fill_command(self._cmd, stamp_ns, torque))
        self.sent.append((stamp_ns, torque))

    def send_raw(self, stamp_ns: int, names, effort, position=(), velocity=()) -> None:
        msg = JointState(name=list(names), effort=list(effort), position=list(position),
                         velocity=list(velocity))
        ros_io.ns_to_stamp(stamp_ns, msg.header.stamp)
        self.publisher.publish(msg)


class Ros(rosutil.Ros):
    """A session (tests/rosutil.py) that also makes the loom's stand-in controller."""

    def probe(self, law=None, use_sim_time: bool = False, name: str = 'probe') -> Probe:
        probe = Probe(self.context, law, use_sim_time, name)
        self.add(probe.node)
        return probe


def ros_session(args=None):
    return rosutil.ros_session(args, cls=Ros)


@pytest.fixture
def ros():
    with ros_session() as session:
        yield session


def beat(state: LoomState) -> float:
    """A deterministic closed-loop law that drives the beater into the fell now and then."""
    k = state.stamp_ns // T
    push = 12.0 if (k // 60) % 2 == 0 else -6.0  # 12 N*m deflects 0.4 rad > fell 0.28 rad
    return push - 0.3 * state.beater_velocity


def offline(law, n: int, beater=None, shaft=None, substeps: int = 2, period_ns: int = T,
            schedule_at: int | None = None, schedule=None):
    """The same loop without ROS: command k is applied over the period after state k."""
    model = LoomModel(beater or BeaterParams(), shaft or ShaftParams(),
                      period_ns * 1e-9 / substeps)
    states, impacts, held = [], [], 0.0
    for k in range(n + 1):
        if k == schedule_at:
            model.schedule(**schedule)
        states.append(LoomState(model.theta, model.omega, model.applied_torque,
                                model.shaft.angle, model.shaft.speed, k * period_ns))
        if k == n:
            break
        torque = law(states[-1])
        for _ in range(substeps):
            impacts += model.step(held)
        held = torque
    return states, impacts


def run_lockstep(law, n: int, **params):
    """Close the loop over ROS in lockstep for ``n`` periods; return what the probe saw."""
    with ros_session() as session:
        sim = session.sim(mode='lockstep', lockstep_resend=0.05, **params)
        probe = session.probe(lambda s: law(s) if len(probe.states) <= n else None)
        assert session.spin_until(lambda: len(probe.states) > n, 30.0)
        assert session.spin_until(lambda: len(probe.impacts) == sim.impacts_published, 5.0)
        session.spin_for(0.02)
        assert sim.step_index == n  # nothing stepped without the command answering it
        diagnostics = values_of(sim.diagnostics())
        return probe.states[:n + 1], list(probe.impacts), sim.model.impact_count, diagnostics


# -- start-up, rates, namespaces --------------------------------------------------------


@pytest.mark.parametrize('overrides, substeps', [({}, 2), ({'state_rate': 250.0,
                                                           'sim_rate': 1000.0}, 4)])
def test_starts_with_the_yaml_and_publishes_at_state_rate(overrides, substeps):
    args = ['--ros-args', '--params-file', str(YAML)]
    for name, value in overrides.items():
        args += ['-p', f'{name}:={value}']
    with ros_session(args) as session:
        sim = session.add(LoomSimNode(context=session.context))
        # The stamp grid alone: the base does not follow the node clock here (a VM's clock
        # moving against the steady clock would move it off whole periods; test_realtime).
        sim._clock_check = -10**9
        expected = {s.name: s.default for g in (BeaterParams, ShaftParams, LoomNodeParams)
                    for s in specs(g)} | overrides
        assert {n: sim.get_parameter(n).value for n in expected} == expected
        probe = session.probe()
        assert session.spin_until(lambda: len(probe.states) >= 150, 20.0)
    period = round(1e9 / expected['state_rate'])
    stamps = np.array([s.stamp_ns for s in probe.states])
    diffs = np.diff(stamps)
    assert (diffs > 0).all(), 'stamps must increase'
    assert (diffs % period == 0).all(), 'stamps are whole control periods apart'
    assert np.median(diffs) == period
    # Each state is one control period of sim time later than the one before it.
    omega = ShaftParams().speed
    shaft = np.diff([s.shaft_position for s in probe.states])
    one = diffs == period
    np.testing.assert_allclose(shaft[one], omega * period * 1e-9, rtol=1e-9)
    assert sim.parameters['node'].substeps == substeps
    assert all(s.beater_effort == 0.0 for s in probe.states)  # no command: safe torque


def test_namespace_moves_every_relative_topic():
    with ros_session() as session:
        sim = session.add(LoomSimNode(context=session.context, namespace='loom2',
                                      parameter_overrides=[Parameter('mode', value='lockstep')]))
        assert sim.get_fully_qualified_name() == '/loom2/loom_sim'
        assert sim.state_publisher.topic_name == '/loom2/joint_states'
        assert sim.impact_publisher.topic_name == '/loom2/beater/impact'
        assert sim.command_subscription.topic_name == '/loom2/joint_commands'
        assert sim.clock_publisher.topic_name == '/clock'
        assert sim.diagnostics_publisher.topic_name == '/diagnostics'
        assert sim.diagnostics().name == '/loom2/loom_sim'


# -- lockstep ---------------------------------------------------------------------------


def test_lockstep_advances_one_period_per_command_and_publishes_clock(ros):
    sim = ros.sim(mode='lockstep', lockstep_resend=0.05, command_timeout=0.05,
                  diagnostics_rate=20.0)
    probe = ros.probe()
    timed = ros.probe(use_sim_time=True, name='timed_probe')
    assert ros.spin_until(lambda: probe.states and probe.clock)
    ros.spin_for(0.15)  # no command: nothing steps, the awaited state is resent
    assert sim.step_index == 0 and len(probe.states) == 1 and probe.received >= 2
    assert set(probe.clock) == {0}
    status = sim.diagnostics()
    assert levels_of(status) == 1 and 'waiting for the first command' in status.message
    assert values_of(status)['waiting'] == 'true'
    assert ros.spin_until(lambda: probe.diagnostics and probe.diagnostics[-1]['waiting']
                          == 'true')
    assert probe.levels[-1] == b'\x01'
    assert float(probe.diagnostics[-1]['real_time_factor']) == 0.0  # waiting: no sim time
    for k in range(1, 6):
        probe.send((k - 1) * T, 1.0)
        assert ros.spin_until(lambda k=k: len(probe.states) == k + 1)
        ros.spin_for(0.01)
        assert sim.step_index == k and len(probe.states) == k + 1  # exactly one period
        assert probe.states[-1].stamp_ns == k * T
        assert ros.spin_until(lambda k=k: probe.clock[-1] == k * T)
        assert ros.spin_until(
            lambda k=k: timed.node.get_clock().now().nanoseconds == k * T)
    # Effort = the torque applied over the step: command k-1 over period k -> k+1.
    assert [s.beater_effort for s in probe.states] == [0.0, 0.0, 1.0, 1.0, 1.0, 1.0]
    assert sim.model.time == pytest.approx(5e-3, abs=1e-15)
    assert sim.rejections.total == 0


def test_lockstep_matches_the_offline_loop_and_impacts_come_one_for_one():
    n = 400
    states, impacts, model_count, diagnostics = run_lockstep(beat, n)
    expected_states, expected_impacts = offline(beat, n)
    assert states == expected_states  # exactly: same model, same one-period delay
    assert model_count == len(expected_impacts) >= 3
    assert impacts == expected_impacts  # one message per impact, none dropped
    assert diagnostics['impacts'] == diagnostics['impacts_published'] == str(model_count)


def test_lockstep_runs_with_the_same_seed_give_identical_streams():
    noisy = dict(seed=7, velocity_noise=0.05, encoder_counts=4096)
    first, impacts1, _, _ = run_lockstep(beat, 300, **noisy)
    second, impacts2, _, _ = run_lockstep(beat, 300, **noisy)
    assert first == second and impacts1 == impacts2
    clean, _ = offline(beat, 300)
    assert first != clean  # the noise and the encoder did act
    q = TWO_PI / 4096
    assert all(abs(s.beater_position / q - round(s.beater_position / q)) < 1e-6
               for s in first)


# -- realtime watchdog ------------------------------------------------------------------


def test_watchdog_trips_within_timeout_plus_one_period_and_recovers(ros):
    period, timeout, safe = 5 * MS, 100 * MS, -0.5
    sim = ros.sim(state_rate=200.0, sim_rate=1000.0, command_timeout=0.1, safe_torque=safe,
                  safe_damping=0.0)  # torque off: the brake has its own test
    answering = [True]
    probe = ros.probe(lambda s: 1.0 if answering[0] else None)
    assert ros.spin_until(lambda: len(probe.sent) >= 30)
    assert sim.watchdog.trips == 0 and not sim.watchdog.tripped
    assert levels_of(sim.diagnostics()) in (0, 1)
    answering[0] = False
    last = probe.sent[-1][0]
    assert ros.spin_until(lambda: probe.states[-1].stamp_ns > last + timeout + 3 * period)
    status = sim.diagnostics()
    assert levels_of(status) == 2 and 'watchdog tripped' in status.message
    assert values_of(status)['watchdog_tripped'] == 'true'
    # Commands older than command_timeout, or from the future, are refused.
    probe.send(last, 1.0)
    probe.send(sim.state_stamp_ns + 10 * period, 1.0)
    assert ros.spin_until(lambda: sim.rejections.total == 2)
    assert sim.rejections[ros_io.STALE] == 1 and sim.rejections[ros_io.FUTURE_STAMP] == 1
    assert sim.watchdog.tripped
    answering[0] = True
    resumed = len(probe.sent)
    assert ros.spin_until(lambda: len(probe.sent) >= resumed + 30)
    assert not sim.watchdog.tripped and sim.watchdog.trips >= 1
    assert values_of(sim.diagnostics())['watchdog_trips'] == str(sim.watchdog.trips)

    after = [s for s in probe.states if s.stamp_ns > last]
    first_safe = next(i for i, s in enumerate(after) if s.beater_effort == safe)
    before = after[first_safe - 1] if first_safe else None
    tripped_at = after[first_safe].stamp_ns
    assert tripped_at - last > timeout
    assert before is not None and before.beater_effort == 1.0
    assert before.stamp_ns - last <= timeout
    if sim.skipped_periods == 0 and tripped_at - before.stamp_ns == period:
        assert tripped_at - last <= timeout + period
    # Recovery: good commands are applied again as soon as they return.
    back = probe.sent[resumed][0]
    recovered = next(s for s in probe.states if s.stamp_ns > back and s.beater_effort == 1.0)
    assert recovered.stamp_ns - back <= timeout
    assert all(s.beater_effort == 1.0 for s in probe.states[-10:])


def test_start_on_command_stands_still_until_the_first_command(ros):
    # A drive enabled by its controller: time passes (stamps advance), nothing moves, and
    # the run-up from rest starts with the first good command; no watchdog trip meanwhile.
    sim = ros.sim(state_rate=200.0, sim_rate=1000.0, start_on_command=True, run_up_time=1.0)
    answering = [False]
    probe = ros.probe(lambda s: 0.0 if answering[0] else None)
    assert ros.spin_until(lambda: len(probe.states) >= 20)
    waiting = list(probe.states)
    assert all(s.shaft_position == 0.0 and s.shaft_velocity == 0.0 for s in waiting)
    assert all(s.beater_position == 0.0 and s.beater_velocity == 0.0 for s in waiting)
    assert waiting[-1].stamp_ns - waiting[0].stamp_ns >= 19 * 5 * MS
    assert sim.watchdog.trips == 0 and sim.model.shaft.speed == 0.0
    answering[0] = True
    first = len(probe.states)
    assert ros.spin_until(lambda: len(probe.states) >= first + 40)
    moving = probe.states[first:]
    assert moving[-1].shaft_position > 0.0 and moving[-1].shaft_velocity > 0.0
    # ... from rest: the 1 s run-up has only begun.
    assert moving[-1].shaft_velocity < ShaftParams().speed
    assert sim.watchdog.trips == 0


# -- bad input --------------------------------------------------------------------------


def test_every_bad_command_is_refused_and_counted_by_reason(ros):
    sim = ros.sim(mode='lockstep', lockstep_resend=0.05)
    probe = ros.probe()
    assert ros.spin_until(lambda: probe.states)
    for k in (1, 2):
        probe.send((k - 1) * T, 0.0)
        assert ros.spin_until(lambda k=k: sim.step_index == k)
    awaited = 2 * T
    cases = [
        (ros_io.NON_FINITE, dict(names=[BEATER_JOINT], effort=[math.nan])),
        (ros_io.NON_FINITE, dict(names=[BEATER_JOINT], effort=[math.inf])),
        (ros_io.MISSING_JOINT, dict(names=[], effort=[1.0])),
        (ros_io.UNKNOWN_JOINT, dict(names=['elbow'], effort=[1.0])),
        (ros_io.UNKNOWN_JOINT, dict(names=[SHAFT_JOINT], effort=[1.0])),
        (ros_io.DUPLICATE_JOINT, dict(names=[BEATER_JOINT] * 2, effort=[1.0, 1.0])),
        (ros_io.LENGTH_MISMATCH, dict(names=[BEATER_JOINT], effort=[])),
        (ros_io.LENGTH_MISMATCH, dict(names=[BEATER_JOINT], effort=[1.0, 2.0])),
        (ros_io.LENGTH_MISMATCH, dict(names=[BEATER_JOINT], effort=[1.0],
                                      position=[0.0, 0.0])),
        (ros_io.HUGE, dict(names=[BEATER_JOINT], effort=[1e12])),
        (ros_io.FUTURE_STAMP, dict(names=[BEATER_JOINT], effort=[1.0], stamp=awaited + T)),
        (ros_io.STALE, dict(names=[BEATER_JOINT], effort=[1.0], stamp=0)),
        (ros_io.DUPLICATE, dict(names=[BEATER_JOINT], effort=[1.0], stamp=T)),
    ]
    theta, omega = sim.model.theta, sim.model.omega
    for i, (reason, case) in enumerate(cases, start=1):
        before = sim.rejections[reason]
        probe.send_raw(case.pop('stamp', awaited), **case)
        assert ros.spin_until(lambda i=i: sim.rejections.total == i), reason
        assert sim.rejections[reason] == before + 1, reason
    assert sim.step_index == 2 and (sim.model.theta, sim.model.omega) == (theta, omega)
    values = values_of(sim.diagnostics())
    for reason, _ in cases:
        assert values[f'rejected_{reason}'] == str(sim.rejections[reason])
    assert values['rejected_total'] == str(len(cases)) and values['commands_accepted'] == '2'
    # Over the limit but plausible: saturated to torque_limit, applied one period later.
    probe.send(awaited, 100.0)
    assert ros.spin_until(lambda: sim.step_index == 3)
    probe.send(3 * T, 0.0)
    assert ros.spin_until(lambda: len(probe.states) == 5)
    assert probe.states[-1].beater_effort == BeaterParams().torque_limit
    assert sim.commands_clamped == 1 and sim.rejections.total == len(cases)


# -- parameters -------------------------------------------------------------------------


def test_out_of_range_parameters_are_refused_and_live_ones_wait_for_the_next_pick(ros):
    ppm = 1500.0  # 40 control periods a pick
    sim = ros.sim(mode='lockstep', lockstep_resend=0.05, picks_per_minute=ppm)
    stop = [10]
    probe = ros.probe(lambda s: 0.5 if len(probe.states) <= stop[0] else None)
    assert ros.spin_until(lambda: sim.step_index == 10)
    ros.spin_for(0.01)
    model = sim.model
    snapshot = (model.theta, model.omega, model.time, model.shaft.angle, model.shaft.speed)
    groups = sim.parameters
    refused = [
        ('fell_position', 2.0, 'Max: 1.5'),
        ('fell_position', 0.4, 'max_displacement'),
        ('picks_per_minute', 0.5, 'Min: 1.0'),
        ('safe_torque', 100.0, 'torque_limit'),
        ('impact_model', 'elastic', "one of 'paper', 'newton'"),
        ('encoder_counts', -5, 'Min: 0'),
        ('velocity_noise', -0.1, 'Min: 0.0'),
        ('sim_rate', 4000.0, 'read-only'),
        ('mode', 'realtime', 'read-only'),
    ]
    for name, value, reason in refused:
        (result,) = sim.set_parameters([Parameter(name, value=value)])
        assert not result.successful and reason in result.reason, (name, result.reason)
        assert sim.get_parameter(name).value == groups_value(groups, name)
    assert (model.theta, model.omega, model.time, model.shaft.angle,
            model.shaft.speed) == snapshot
    assert sim.parameters == groups

    # Live changes take effect at the start of the next pick, with no jump in state.
    (result,) = sim.set_parameters([Parameter('picks_per_minute', value=3000.0)])
    assert result.successful
    (result,) = sim.set_parameters([Parameter('fell_position', value=0.25)])
    assert result.successful
    assert model.shaft.params.picks_per_minute == ppm and model.beater.fell_position == 0.28
    stop[0] = 60
    probe.send(probe.states[-1].stamp_ns, 0.5)  # answer state 10, left unanswered above
    assert ros.spin_until(lambda: len(probe.states) == 61)
    assert model.shaft.params.picks_per_minute == 3000.0 and model.beater.fell_position == 0.25
    shaft = ShaftParams(picks_per_minute=ppm)
    expected, _ = offline(lambda s: 0.5, 60, shaft=shaft, schedule_at=10, schedule=dict(
        shaft=ShaftParams(picks_per_minute=3000.0),
        beater=BeaterParams(fell_position=0.25)))
    assert probe.states[:61] == expected
    boundary = next(i for i, s in enumerate(expected) if s.shaft_position >= TWO_PI)
    assert all(s.shaft_velocity == shaft.speed for s in expected[:boundary])
    assert expected[boundary + 1].shaft_velocity == ShaftParams(
        picks_per_minute=3000.0).speed


def call_service(ros, client, request):
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(request)
    assert ros.spin_until(future.done, 10.0)
    return future.result()


def test_an_integer_for_a_float_parameter_is_taken_as_a_float_through_the_service(ros):
    """``ros2 param set /loom_sim picks_per_minute 450``: an INTEGER, set as DOUBLE 450.0."""
    sim = ros.sim(mode='lockstep', lockstep_resend=0.05, picks_per_minute=1500.0)
    # The probe leaves state 10 unanswered: the lockstep loom waits while the set is served
    # (a lockstep loop runs on by wall time, so without the wait the change could miss the
    # pick boundary at period 40 on a fast machine).
    held = [True]
    probe = ros.probe(lambda s: 0.5 if len(probe.states) <= 60
                      and (len(probe.states) <= 10 or not held[0]) else None)
    client_node = ros.add(rclpy.create_node('param_client', context=ros.context))
    set_client = client_node.create_client(SetParameters, '/loom_sim/set_parameters')
    get_client = client_node.create_client(GetParameters, '/loom_sim/get_parameters')

    def integer(name: str, value: int) -> ParameterMsg:
        return ParameterMsg(name=name, value=ParameterValue(
            type=ParameterType.PARAMETER_INTEGER, integer_value=value))

    def boolean(name: str, value: bool) -> ParameterMsg:
        return ParameterMsg(name=name, value=ParameterValue(
            type=ParameterType.PARAMETER_BOOL, bool_value=value))

    assert ros.spin_until(lambda: len(probe.states) == 11)
    results = call_service(ros, set_client, SetParameters.Request(parameters=[
        integer('picks_per_minute', 0),  # out of range: refused with the float range
        boolean('picks_per_minute', True),  # a bool is not a number here
        integer('safe_torque', 100),  # converted, then refused across groups
        ParameterMsg(name='encoder_counts', value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=3.0)),  # no float for an int
        integer('picks_per_minute', 450),
        integer('encoder_counts', 3),
    ])).results
    reasons = [(r.successful, r.reason) for r in results]
    assert not reasons[0][0] and 'Min: 1.0' in reasons[0][1], reasons[0]
    assert not reasons[1][0] and 'Wrong parameter type' in reasons[1][1], reasons[1]
    assert reasons[2] == (False, 'safe_torque: 100.0 N*m exceeds torque_limit 40.0 N*m; '
                                 'allowed [-torque_limit, torque_limit] N*m')
    assert not reasons[3][0] and 'Wrong parameter type' in reasons[3][1], reasons[3]
    assert reasons[4:] == [(True, ''), (True, '')]
    values = call_service(ros, get_client, GetParameters.Request(
        names=['picks_per_minute', 'encoder_counts'])).values
    assert [(v.type, v.double_value, v.integer_value) for v in values] == [
        (ParameterType.PARAMETER_DOUBLE, 450.0, 0), (ParameterType.PARAMETER_INTEGER, 0.0, 3)]
    assert sim.parameters['shaft'].picks_per_minute == 450.0
    assert isinstance(sim.parameters['shaft'].picks_per_minute, float)
    assert sim.step_index == 10 and len(probe.states) == 11  # the loom waited meanwhile
    held[0] = False
    probe.send(probe.states[-1].stamp_ns, 0.5)
    # In force from the next pick (40 periods at 1500 ppm): the shaft turns at 450 ppm.
    assert ros.spin_until(lambda: len(probe.states) == 61)
    assert sim.model.shaft.params.picks_per_minute == 450.0
    assert probe.states[-1].shaft_velocity == 450.0 / 60.0 * TWO_PI


def test_integers_in_a_yaml_file_are_taken_for_float_parameters(tmp_path):
    params = tmp_path / 'loom.yaml'
    params.write_text('loom_sim:\n  ros__parameters:\n    picks_per_minute: 450\n'
                      '    safe_damping: 5\n    encoder_counts: 4096\n')
    with ros_session(['--ros-args', '--params-file', str(params)]) as session:
        sim = session.add(LoomSimNode(context=session.context))
        got = {n: sim.get_parameter(n) for n in ('picks_per_minute', 'safe_damping',
                                                 'encoder_counts')}
        assert {n: (p.type_, p.value) for n, p in got.items()} == {
            'picks_per_minute': (Parameter.Type.DOUBLE, 450.0),
            'safe_damping': (Parameter.Type.DOUBLE, 5.0),
            'encoder_counts': (Parameter.Type.INTEGER, 4096)}
        assert sim.model.shaft.speed == 450.0 / 60.0 * TWO_PI
        assert type(sim.parameters['node'].safe_damping) is float
    # Out of range or a bool: refused at start, the range or the type named.
    for line, reason in (('picks_per_minute: 0', 'Min: 1.0'),
                         ('picks_per_minute: true', "expecting type 'DOUBLE'")):
        params.write_text(f'loom_sim:\n  ros__parameters:\n    {line}\n')
        with ros_session(['--ros-args', '--params-file', str(params)]) as session:
            with pytest.raises(ParameterError, match='picks_per_minute') as err:
                LoomSimNode(context=session.context)
            assert reason in str(err.value), err.value


def groups_value(groups, name):
    for group in groups.values():
        if hasattr(group, name):
            return getattr(group, name)
    raise KeyError(name)


# -- the executable ---------------------------------------------------------------------


def _loom_sim(*ros_args, executor: str = 'events'):
    exe = Path(sys.executable).parent / 'loom_sim'
    return subprocess.Popen([str(exe), '--ros-args', '--params-file', str(YAML), *ros_args],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED='1',
                                     BEATUP_EXECUTOR=executor))



@pytest.mark.parametrize('executor', ['events', 'single'])
def test_executable_runs_until_sigint_and_exits_cleanly(executor):
    proc = _loom_sim('-p', 'mode:=lockstep', '-r', '__ns:=/loom_exe', executor=executor)
    try:
        seen = read_until(proc, 'lockstep: state 1000 Hz', timeout=20.0)
        assert 'lockstep: state 1000 Hz' in seen, seen
        time.sleep(0.3)  # let it reach the executor's spin
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=10)
    finally:
        proc.kill()
    assert proc.returncode == 0, out
    assert 'Traceback' not in out


def test_executable_refuses_an_inconsistent_parameter_file():
    proc = _loom_sim('-p', 'sim_rate:=2500.0')
    out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 1
    assert 'integer multiple of state_rate' in out and 'Traceback' not in out
