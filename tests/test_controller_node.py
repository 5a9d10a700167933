"""The controller node spun in-process with the simulated loom: the node tests of the goals.

Each test owns an ``rclpy.context.Context`` and one executor (the EventsExecutor the
executables spin, for the long lockstep runs) that spins ``loom_sim``, ``beatup_controller``
and a :class:`Recorder` probe in bounded ``spin_once`` loops (tests/rosutil.py). Everything
the metrics are computed from is what the recorder heard on the topics, never the nodes'
internals. Nothing asserts on wall-clock speed: the bounds only stop a test that would hang.
DDS is isolated per run by tests/conftest.py.

The closed-loop run (300 ppm, :data:`PICKS` picks, default parameters) is shared by several
tests through a module-scoped fixture; the goals' bounds are scaled to its length: the
growth windows are picks 11 to 10 + :data:`WINDOW` and the last :data:`WINDOW` picks.
"""

from __future__ import annotations

import dataclasses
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
from rcl_interfaces.msg import Log
import rclpy
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
import rosutil
from rosutil import levels_of, read_until, values_of
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory
import yaml

from beatup_common.interfaces import (
    BEATER_JOINT,
    DIAGNOSTICS,
    EFFORT_COMMANDS,
    IMPACT,
    JOINT_COMMANDS,
    JOINT_STATES,
    REFERENCE,
    SHAFT_JOINT,
    STATE_QOS,
    decode_impact,
)
from beatup_common.ros import messages as ros_io
from beatup_common.schema import markdown_table, specs
from beatup_control.metrics import pick_metrics, summarize
from beatup_control.offline import run as offline_run
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.model import TWO_PI, BeaterParams, ShaftParams

ROOT = Path(__file__).resolve().parents[1]
LOOM_YAML = ROOT / 'config' / 'loom.yaml'
CONTROLLER_YAML = ROOT / 'config' / 'controller.yaml'
#: The controller's file first: rcl applies the node blocks and the ``/**`` block in the order
#: it first met them, and ``-p name:=value`` joins ``/**``; with loom.yaml first, the
#: controller's own block would come after ``/**`` and override ``-p``.
PARAMS_FILES = ['--ros-args', '--params-file', str(CONTROLLER_YAML),
                '--params-file', str(LOOM_YAML)]
CONTROL_GROUPS = (ProfileParams, FeedbackParams, LearningParams, ControllerNodeParams)
YAML_GROUPS = CONTROL_GROUPS
T_NS = 1_000_000  # control period at the default 1 kHz [ns]
PICK_STEPS = 200  # periods a pick at the default 300 ppm and 1 kHz
PICKS = 100  # closed-loop run
SKIP = 10  # start-up picks the goals leave out
WINDOW = 40  # growth windows, scaled from the 100 picks of 1000 of the goals
BASELINE_PICKS = 30
#: Loom settings of every lockstep run here: resend quickly when the first state is lost.
LOCKSTEP = dict(mode='lockstep', lockstep_resend=0.05)
#: Subscriptions of the recorder: deep, so that a lagging probe loses nothing.
DEEP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100_000,
                  reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
ROSOUT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                    reliability=ReliabilityPolicy.RELIABLE,
                    durability=DurabilityPolicy.TRANSIENT_LOCAL)
SUCCESS = TransitionCallbackReturn.SUCCESS


# -- the probe --------------------------------------------------------------------------


class Recorder:
    """A test node recording every topic of the loop, as plain tuples (cheap callbacks)."""

    def __init__(self, context, name: str = 'recorder') -> None:
        self.node = rclpy.create_node(name, context=context)
        self.states: list[tuple] = []  # (stamp, θ, θ', effort, shaft angle, shaft speed)
        self.commands: list[tuple[int, float]] = []
        self.entries: dict[int, tuple[float, ...]] = {}  # stamp: the command and its forecast
        self.references: list[tuple] = []  # (stamp, tracked p v a ff, nominal p v a ff)
        self.impacts = []
        self.mirror: list[list[float]] = []
        self.diagnostics: list[tuple[int, str, dict[str, str]]] = []
        self.logs: list[str] = []
        self._last_state = None
        sub = self.node.create_subscription
        sub(JointState, JOINT_STATES, self._on_state, DEEP)
        sub(JointState, JOINT_COMMANDS, self._on_command, DEEP)
        sub(JointTrajectory, REFERENCE, self._on_reference, DEEP)
        sub(Float64MultiArray, IMPACT, lambda m: self.impacts.append(decode_impact(m)), DEEP)
        sub(Float64MultiArray, EFFORT_COMMANDS, lambda m: self.mirror.append(list(m.data)),
            DEEP)
        sub(DiagnosticArray, DIAGNOSTICS, self._on_diagnostics, DEEP)
        self.rosout = sub(Log, '/rosout', self._on_log, ROSOUT)

    def _on_state(self, m: JointState) -> None:
        s = ros_io.decode_state(m)
        if isinstance(s, ros_io.Rejection) or s.stamp_ns == self._last_state:
            return  # a test's bad state, or a lockstep resend of the state recorded last
        self._last_state = s.stamp_ns
        self.states.append((s.stamp_ns, s.beater_position, s.beater_velocity, s.beater_effort,
                            s.shaft_position, s.shaft_velocity))

    def _on_command(self, m: JointState) -> None:
        # The command, then its forecast entries beater_joint/+1 ... (docs/CONTRACT.md).
        horizon = [ros_io.horizon_joint(BEATER_JOINT, i)
                   for i in range(1, ControllerNodeParams().command_horizon + 1)]
        assert list(m.name) == [BEATER_JOINT, *horizon] and not m.position and not m.velocity
        assert len(m.effort) == len(m.name)
        self.commands.append((ros_io.stamp_to_ns(m.header.stamp), m.effort[0]))
        self.entries[self.commands[-1][0]] = tuple(m.effort)

    def _on_reference(self, m: JointTrajectory) -> None:
        assert list(m.joint_names) == [BEATER_JOINT] and len(m.points) == 2
        values = [ros_io.stamp_to_ns(m.header.stamp)]
        for p in m.points:
            values += [p.positions[0], p.velocities[0], p.accelerations[0], p.effort[0]]
        self.references.append(tuple(values))

    def _on_diagnostics(self, m: DiagnosticArray) -> None:
        for status in m.status:
            if status.name.endswith('beatup_controller'):
                self.diagnostics.append((levels_of(status), status.message,
                                         values_of(status)))

    def _on_log(self, m: Log) -> None:
        if m.name.endswith('beatup_controller'):
            self.logs.append(m.msg)

    def picks_recorded(self) -> int:
        """Complete picks whose states, commands and references have all arrived."""
        n = min(len(self.states), len(self.commands), len(self.references))
        return int(self.states[n - 1][4] // TWO_PI) if n else 0


@dataclasses.dataclass
class Loop:
    """What the recorder heard, one entry per control period k (stamps k T from 0)."""

    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    shaft: np.ndarray
    command: np.ndarray
    """Command answering state k [N*m]."""
    applied: np.ndarray
    """Torque applied over the period starting at state k: command k-1 (0 for k = 0)."""
    tracked: np.ndarray
    """beater/reference points[0] at state k: position, velocity, acceleration, feedforward."""
    nominal: np.ndarray
    """beater/reference points[1]: the same for the nominal DRRD."""
    impacts: list

    def __len__(self) -> int:
        return self.t.size

    def until_pick(self, pick: int) -> int:
        """Number of periods up to the first of ``pick``, which closes pick - 1."""
        started = np.floor(self.shaft / TWO_PI) >= pick
        assert started.any(), f'the recording ends before pick {pick}'
        return int(np.argmax(started)) + 1

    def metrics(self, n: int | None = None):
        """Per-pick metrics of the first ``n`` periods (all by default)."""
        k = slice(0, n)
        impacts = [r for r in self.impacts if n is None or r.time < self.t[n - 1]]
        return pick_metrics(self.t[k], self.theta[k], self.omega[k], self.nominal[k, 0],
                            self.nominal[k, 1], self.applied[k], self.shaft[k], impacts)


def loop_of(rec: Recorder) -> Loop:
    """Line up the recorded states, commands and references by stamp (no gaps allowed)."""
    states = np.array(rec.states)
    answers = {}
    for stamp, torque in rec.commands:
        assert answers.setdefault(stamp, torque) == torque, 'two answers to one state differ'
    refs = {r[0]: r[1:] for r in rec.references}
    n = 0
    while n < len(states) and states[n, 0] in answers and states[n, 0] in refs:
        n += 1
    stamps = states[:n, 0].astype(np.int64)
    assert (stamps == np.arange(n) * T_NS).all(), 'the states must be periods 0, 1, 2, ...'
    command = np.array([answers[s] for s in stamps])
    ref = np.array([refs[s] for s in stamps])
    return Loop(t=stamps / 1e9, theta=states[:n, 1], omega=states[:n, 2], shaft=states[:n, 4],
                command=command, applied=np.concatenate([[0.0], command[:-1]]),
                tracked=ref[:, :4], nominal=ref[:, 4:], impacts=list(rec.impacts))


# -- sessions ---------------------------------------------------------------------------


class Session(rosutil.Ros):
    """A session with the two parameter files, the EventsExecutor and node factories."""

    def __init__(self, args=None, executor: str = 'events') -> None:
        super().__init__(PARAMS_FILES + list(args or ()), executor)

    def controller(self, use_sim_time: bool = True, **params) -> BeatupControllerNode:
        overrides = [Parameter('use_sim_time', value=use_sim_time)]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        return self.add(BeatupControllerNode(context=self.context,
                                             parameter_overrides=overrides))

    def recorder(self) -> Recorder:
        rec = Recorder(self.context)
        self.add(rec.node)
        return rec


def session():
    return rosutil.ros_session(cls=Session)


def _matched(entity) -> int:
    count = getattr(entity, 'get_subscription_count', None)  # a publisher
    return count() if count is not None else entity.get_publisher_count()


def wait_matched(*pairs, timeout: float = 10.0) -> None:
    """Wait, without spinning, until each (publisher or subscription, n) has n matches.

    Not spinning keeps the lockstep loom from resending its first state before every
    subscriber can hear it.
    """
    deadline = time.monotonic() + timeout
    while any(_matched(entity) < n for entity, n in pairs):
        assert time.monotonic() < deadline, 'discovery did not complete'
        time.sleep(0.01)


def start_loop(ros: Session, sim_params=None, **ctl_params):
    """Recorder, controller (sim time) and lockstep loom, matched before the first spin."""
    rec = ros.recorder()
    ctl = ros.controller(**ctl_params)
    sim = ros.sim(**LOCKSTEP, **(sim_params or {}))
    listeners = 1 if ctl.controller is None else 2  # unconfigured: the recorder only
    wait_matched((sim.state_publisher, listeners), (sim.impact_publisher, listeners))
    if ctl.controller is not None:
        wait_matched((ctl._cmd_pub, 2), (ctl._ref_pub, 1))
    return rec, ctl, sim


def drain(ros: Session, rec: Recorder, sim, ctl) -> None:
    """Spin until every impact the loom counted reached the recorder and the controller.

    And until the references reach the last command recorded so far: the controller
    publishes them from its off-path thread, a few periods behind its commands.
    """
    assert ros.spin_until(lambda: len(rec.impacts) == sim.impacts_published
                          == ctl.impacts_received, 10.0)
    if rec.commands:
        last = rec.commands[-1][0]
        assert ros.spin_until(lambda: bool(rec.references)
                              and rec.references[-1][0] >= last, 10.0)


@dataclasses.dataclass
class Finished:
    """A finished closed-loop run: the recording and the nodes' own counts."""

    loop: Loop
    rec: Recorder
    groups: dict
    sim_counts: dict
    ctl_counters: dict
    impacts_received: int
    rejections: tuple[int, int]
    diagnostics: dict[str, str]


def run_loop(picks: int, sim_params=None, **ctl_params) -> Finished:
    """Close the loop over ROS in lockstep until the recorder has ``picks`` complete picks."""
    with session() as ros:
        rec, ctl, sim = start_loop(ros, sim_params, **ctl_params)
        assert ros.spin_until(lambda: rec.picks_recorded() >= picks, 240.0)
        drain(ros, rec, sim, ctl)
        return Finished(
            loop=loop_of(rec), rec=rec, groups=ctl.parameters,
            sim_counts=dict(impacts=sim.model.impact_count, published=sim.impacts_published,
                            steps=sim.step_index),
            ctl_counters=dict(ctl.controller.counters), impacts_received=ctl.impacts_received,
            rejections=(sim.rejections.total, ctl.rejections.total),
            diagnostics=values_of(ctl.diagnostics()))


def offline_of(run: Finished, picks: int):
    g = run.groups
    # the same learning setting as the node (on by default): the same code, the same bits
    return offline_run(g['beater'], g['shaft'], g['profile'], g['feedback'], picks=picks,
                       learning=g['learning'])


def assert_same_metrics(mine, theirs) -> None:
    for field in mine._fields:
        if field == 'demand_peak':
            continue  # the unsaturated command is not on a topic; the offline run has it
        np.testing.assert_array_equal(getattr(mine, field), getattr(theirs, field),
                                      err_msg=field)


def default_groups() -> dict:
    return {'beater': BeaterParams(), 'shaft': ShaftParams(), 'profile': ProfileParams(),
            'feedback': FeedbackParams(), 'learning': LearningParams(),
            'node': ControllerNodeParams()}


# -- 1. the closed loop -----------------------------------------------------------------


@pytest.fixture(scope='module')
def closed_loop() -> Finished:
    return run_loop(PICKS)


def test_closed_loop_meets_the_goals(closed_loop):
    run = closed_loop
    assert run.groups == default_groups()  # the two files give every dataclass default
    m = run.loop.metrics(run.loop.until_pick(PICKS))
    s = summarize(m, skip=SKIP, window=WINDOW)
    limit = run.groups['beater'].torque_limit
    assert s.picks == PICKS and s.picks_without_impact == 0
    assert s.secondary_impacts_after_skip == 0
    assert s.settling_max <= 0.25  # post-impact error settled within a quarter pick
    assert s.impact_velocity_cv <= 0.01
    assert s.growth_ratio <= 1.05  # picks 11-50 against 61-100
    assert np.max(np.abs(run.loop.command)) <= limit
    assert s.torque_peak <= limit
    # The beater meets the fell at the beat-up velocity of the profile.
    assert s.impact_velocity_mean == pytest.approx(
        run.groups['profile'].beat_up_velocity, rel=0.01)
    print(f'\nclosed loop 300 ppm, {PICKS} picks: {s}')


def test_every_impact_reaches_the_topic_and_the_controller(closed_loop):
    run = closed_loop
    counted = run.sim_counts['impacts']
    assert counted >= PICKS
    assert run.sim_counts['published'] == counted == len(run.rec.impacts)
    assert run.impacts_received == counted == run.ctl_counters['impacts']
    assert run.ctl_counters['replans'] == counted  # one re-plan per impact
    assert run.ctl_counters['detected'] == 0  # every record came before its state
    assert run.rejections == (0, 0)
    # one update per state: the loom may already have published the next one
    assert run.ctl_counters['updates'] - run.sim_counts['steps'] in (0, 1)
    d = run.diagnostics
    assert d['impacts_received'] == str(counted) and d['rejected_total'] == '0'
    assert int(d['picks_measured']) >= PICKS - 5
    assert d['missed_periods'] == '0' and d['state'] == 'running'


def test_lockstep_ros_run_equals_the_offline_loop(closed_loop):
    """Bit for bit: the node translates, the contract's one-period delay is the same."""
    run = closed_loop
    off = offline_of(run, PICKS)
    n = off.t.size
    ros = run.loop
    assert len(ros) >= n
    np.testing.assert_array_equal(ros.t[:n], off.t)
    np.testing.assert_array_equal(ros.command[:n], off.command)
    np.testing.assert_array_equal(ros.applied[:n], off.torque)
    np.testing.assert_array_equal(ros.theta[:n], off.theta)
    np.testing.assert_array_equal(ros.omega[:n], off.omega)
    np.testing.assert_array_equal(ros.shaft[:n], off.shaft_angle)
    np.testing.assert_array_equal(ros.tracked[:n, :2],
                                  np.c_[off.reference_position, off.reference_velocity])
    np.testing.assert_array_equal(ros.nominal[:n, :2],
                                  np.c_[off.nominal_position, off.nominal_velocity])
    assert [r for r in ros.impacts if r.time <= off.t[-1]] == off.impacts
    mine = ros.metrics(n)
    assert len(mine) == PICKS
    assert_same_metrics(mine, off.metrics())


# -- 2. the feedforward-only baseline ---------------------------------------------------


def test_feedforward_only_baseline_runs_and_measures():
    run = run_loop(BASELINE_PICKS, mode='feedforward_only')
    loop = run.loop
    limit = run.groups['beater'].torque_limit
    # The baseline is the nominal feedforward alone: no feedback, no re-plan, so the
    # command is the (saturated) feedforward of the reference and the reference the nominal.
    np.testing.assert_array_equal(loop.command, np.clip(loop.tracked[:, 3], -limit, limit))
    np.testing.assert_array_equal(loop.tracked[:, :3], loop.nominal[:, :3])
    assert run.ctl_counters['replans'] == 0
    assert run.ctl_counters['impacts'] == run.sim_counts['impacts'] == len(loop.impacts) > 0
    off = offline_of(run, BASELINE_PICKS)
    m = loop.metrics(off.t.size)
    s = summarize(m, skip=SKIP, window=10)
    assert s.picks == BASELINE_PICKS == len(m)
    assert np.isfinite(m.tracking_rms).all() and np.isfinite(m.torque_peak).all()
    assert s.torque_peak <= limit
    assert_same_metrics(m, off.metrics())  # the same scenario offline: the same baseline
    print(f'\nfeedforward_only 300 ppm, {BASELINE_PICKS} picks: {s}')


# -- 3. run-up from rest ----------------------------------------------------------------


def test_run_up_from_rest_leaves_no_starting_mark():
    picks, run_up = 12, 1.0  # the shaft reaches speed in pick 2
    run = run_loop(picks, sim_params={'run_up_time': run_up}, run_up_time=run_up)
    assert run.groups['shaft'].run_up_time == run_up
    off = offline_of(run, picks)
    m = run.loop.metrics(off.t.size)
    assert_same_metrics(m, off.metrics())
    assert len(m) == picks and (m.impacts == 1).all()
    steady = float(np.mean(m.impact_velocity[-5:]))  # picks 8-12, at full speed
    deviation = np.abs(m.impact_velocity / steady - 1.0)
    assert deviation.max() <= 0.02, m.impact_velocity
    print(f'\nrun-up: impact velocity {m.impact_velocity.round(4)}, largest deviation '
          f'{100 * deviation.max():.3f} %')
    assert steady == pytest.approx(run.groups['profile'].beat_up_velocity, rel=0.01)
    # The first picks are longer: the loom was running up.
    assert m.period[0] > 1.5 * m.period[-1]


# -- 4. lifecycle -----------------------------------------------------------------------


def spin_to_step(ros: Session, sim, step: int) -> None:
    assert ros.spin_until(lambda: sim.step_index >= step, 60.0), sim.step_index


def test_lifecycle_configure_activate_deactivate_cleanup():
    profile = ProfileParams()
    with session() as ros:
        rec, ctl, sim = start_loop(ros, autostart=False, diagnostics_rate=20.0)
        # autostart:=false: unconfigured, it answers nothing and the lockstep loom waits.
        assert ctl.lifecycle_state == 'unconfigured' and ctl.controller is None
        ros.spin_for(0.3)
        assert sim.step_index == 0 and not rec.commands and not rec.diagnostics
        assert sim.state_publisher.get_subscription_count() == 1  # the recorder only

        # configure: the feedback is designed, the report logged and on /diagnostics.
        wait_matched((rec.rosout, 3))  # the rosout of the recorder, the loom, the controller
        assert ctl.trigger_configure() == SUCCESS
        assert ctl.lifecycle_state == 'inactive' and ctl.controller.state == 'idle'
        assert ros.spin_until(lambda: any('feedback designed' in m for m in rec.logs))
        log = next(m for m in rec.logs if 'feedback designed' in m)
        assert 'gain margin [dB] 9.92' in log and 'phase margin [deg] 46.1' in log
        assert ros.spin_until(lambda: rec.diagnostics)
        level, message, values = rec.diagnostics[-1]
        assert values['lifecycle'] == 'inactive' and values['design accepted'] == 'True'
        feedback = ctl.parameters['feedback']
        assert float(values['gain margin [dB]']) >= feedback.min_gain_margin
        assert float(values['phase margin [deg]']) >= feedback.min_phase_margin
        assert 'closed-loop poles (z)' in values and 'bandwidth [rad/s]' in values
        # Inactive, it answers every state with zero torque, so the loom steps.
        spin_to_step(ros, sim, 60)  # shaft phase 0.3 of pick 0: past the rise start
        assert rec.commands and all(torque == 0.0 for _, torque in rec.commands)

        # activate: the DRRD starts with the next pick whose rise has not begun (the waits
        # above let the loom run on for a while: pick 1 or 2 on this speed of machine).
        assert ctl.trigger_activate() == SUCCESS
        activated = ctl.controller.counters['updates']  # the first update it acts on
        assert ctl.lifecycle_state == 'active'
        assert ros.spin_until(lambda: len(rec.states) > activated)
        shaft = rec.states[activated][4] / TWO_PI  # in picks
        first = math.floor(shaft) + (shaft % 1.0 >= profile.rise_start)
        assert first >= 1
        stop_step = (first + 1) * PICK_STEPS + 60  # the pick after it, phase 0.3: mid-rise
        spin_to_step(ros, sim, stop_step)
        assert ros.spin_until(lambda: ctl.controller.counters['updates'] > stop_step)
        assert ctl.trigger_deactivate() == SUCCESS
        stop_at = ctl.controller.counters['updates']
        assert ctl.lifecycle_state == 'inactive'
        assert ros.spin_until(lambda: ctl.controller.stopped, 10.0)
        stopped_at = ctl.controller.counters['updates']
        spin_to_step(ros, sim, stopped_at + 100)
        drain(ros, rec, sim, ctl)
        loop = loop_of(rec)

        # cleanup: subscriptions, publishers and the timer are gone; the loom waits.
        assert ctl.trigger_cleanup() == SUCCESS
        assert ctl.lifecycle_state == 'unconfigured' and ctl.controller is None
        assert ros.spin_until(lambda: sim.state_publisher.get_subscription_count() == 1
                              and rec.node.count_publishers(JOINT_COMMANDS) == 0
                              and rec.node.count_publishers(REFERENCE) == 0)
        assert not ctl._subs and not ctl._pubs and ctl._timer is None
        step = sim.step_index
        ros.spin_for(0.2)
        assert sim.step_index == step

    k = np.arange(len(loop))
    rise1 = int(np.argmax(loop.shaft >= (first + profile.rise_start) * TWO_PI))
    # Before activation: zero torque; after it, the reference holds the beater at rest
    # until the first pick's rise.
    assert (loop.command[:activated] == 0.0).all()
    held = (k >= activated) & (k < rise1 - 2)
    assert (loop.tracked[held, 1] == 0.0).all() and (loop.nominal[held, 1] == 0.0).all()
    assert np.abs(loop.command[held]).max() < 1e-6
    assert loop.nominal[rise1 + 1, 1] > 0.0
    assert [r.pick for r in loop.impacts] == [first]  # the picks before were not commanded
    # deactivate: a jerk-limited Ruckig stop to rest at back_position, then zero torque.
    # Update number stop_at (index stop_at) begins the stop; index stopped_at - 1 is the
    # first update that finds it at rest.
    T = FeedbackParams().period
    stop = loop.tracked[stop_at - 1:stopped_at - 1]  # from the last DRRD point on
    assert stop[1, 1] > 0.0  # it began while the beater moved to the fell ...
    assert np.abs(np.diff(stop[:, 2]) / T).max() <= profile.max_jerk * (1 + 1e-9)
    assert np.abs(stop[:, 2]).max() <= profile.max_acceleration * (1 + 1e-9)
    assert np.abs(stop[:, 1]).max() <= profile.max_velocity
    # ... and ended within a period of rest at back_position.
    assert abs(stop[-1, 0] - profile.back_position) <= profile.max_velocity * T
    assert abs(stop[-1, 1]) <= profile.max_acceleration * T
    assert not any(r.pick == first + 1 for r in loop.impacts)  # the stop came before the fell
    rest = slice(stopped_at - 1, None)
    assert (loop.command[rest] == 0.0).all() and loop.command[stopped_at - 2] != 0.0
    assert np.abs(loop.theta[rest] - profile.back_position).max() < 1e-3
    assert np.abs(loop.omega[rest]).max() < 0.1


# -- 5. bad input -----------------------------------------------------------------------


class Feeder:
    """Stands in for the loom: publishes joint_states (node clock stamps) and impacts."""

    def __init__(self, ros: Session) -> None:
        self.node = ros.add(rclpy.create_node('feeder', context=ros.context))
        self.states = self.node.create_publisher(JointState, JOINT_STATES, STATE_QOS)
        self.impacts = self.node.create_publisher(Float64MultiArray, IMPACT, DEEP)

    def now(self) -> int:
        return self.node.get_clock().now().nanoseconds

    def send(self, stamp_ns: int | None = None, names=(BEATER_JOINT, SHAFT_JOINT),
             position=(0.0, 0.0), velocity=(0.0, 0.0), effort=()) -> int:
        stamp_ns = self.now() if stamp_ns is None else stamp_ns
        msg = JointState(name=list(names), position=list(position), velocity=list(velocity),
                         effort=list(effort))
        ros_io.ns_to_stamp(stamp_ns, msg.header.stamp)
        self.states.publish(msg)
        return stamp_ns


def test_bad_states_are_refused_counted_and_never_reach_the_controller():
    safe = 0.5
    with session() as ros:
        rec = ros.recorder()
        # A long state_timeout: the supervision (tested below) must not answer the pauses.
        ctl = ros.controller(use_sim_time=False, safe_torque=safe, diagnostics_rate=20.0,
                             state_timeout=1.0)
        feeder = Feeder(ros)
        wait_matched((feeder.states, 2), (ctl._cmd_pub, 1), (feeder.impacts, 2))
        controller = ctl.controller
        updates = controller.counters

        def answers(stamp):
            return [torque for s, torque in rec.commands if s == stamp]

        good = feeder.send(position=(0.01, 1.0), velocity=(0.0, 31.4))
        assert ros.spin_until(lambda: answers(good))
        assert updates['updates'] == 1
        # The same state again (a lockstep resend): the same answer, no second update.
        feeder.send(good, position=(0.01, 1.0), velocity=(0.0, 31.4))
        assert ros.spin_until(lambda: len(answers(good)) == 2)
        assert answers(good)[0] == answers(good)[1] and updates['updates'] == 1
        assert ctl.resent_states == 1
        nan, inf = math.nan, math.inf
        bad = [
            (ros_io.NON_FINITE, dict(position=(nan, 0.0))),
            (ros_io.NON_FINITE, dict(velocity=(0.0, inf))),
            (ros_io.NON_FINITE, dict(position=(0.0, -inf))),
            (ros_io.NON_FINITE, dict(effort=(nan, 0.0))),
            (ros_io.MISSING_JOINT, dict(names=(BEATER_JOINT,), position=(0.0,),
                                        velocity=(0.0,))),
            (ros_io.MISSING_JOINT, dict(names=('elbow', SHAFT_JOINT))),
            (ros_io.MISSING_JOINT, dict(names=(), position=(), velocity=())),
            (ros_io.DUPLICATE_JOINT, dict(names=(BEATER_JOINT, BEATER_JOINT))),
            (ros_io.LENGTH_MISMATCH, dict(position=(0.0,))),
            (ros_io.LENGTH_MISMATCH, dict(velocity=())),
            (ros_io.LENGTH_MISMATCH, dict(effort=(0.0, 0.0, 0.0))),
            (ros_io.FUTURE_STAMP, dict(stamp_ns=feeder.now() + 10 * 10**9)),
        ]
        for i, (reason, fields) in enumerate(bad, start=1):
            before = ctl.rejections[reason]
            feeder.send(**fields)
            assert ros.spin_until(lambda i=i: ctl.rejections.total == i), reason
            assert ctl.rejections[reason] == before + 1, reason
        ros.spin_for(0.05)
        assert updates['updates'] == 1 and len(rec.commands) == 2  # no answer to any
        # An unknown joint beside the two the controller needs is ignored, not refused.
        extra = feeder.send(names=(BEATER_JOINT, SHAFT_JOINT, 'elbow'),
                            position=(0.01, 1.01, 9.0), velocity=(0.0, 31.4, 9.0))
        assert ros.spin_until(lambda: answers(extra)) and updates['updates'] == 2

        # Stale: older than state_timeout. Refused, answered with the safe torque, ERROR.
        timeout_ns = round(ctl.parameters['node'].state_timeout * 1e9)
        stale = feeder.send(stamp_ns=feeder.now() - 2 * timeout_ns)
        assert ros.spin_until(lambda: answers(stale))
        assert answers(stale) == [safe] and updates['updates'] == 2
        assert ctl.rejections[ros_io.STALE] == 1 and ctl.stale_states == 1
        status = ctl.diagnostics()
        assert levels_of(status) == 2 and 'stale' in status.message
        assert ros.spin_until(lambda: rec.diagnostics and rec.diagnostics[-1][0] == 2)
        values = rec.diagnostics[-1][2]
        assert values['stale_states'] == '1' and values['rejected_stale'] == '1'
        for reason in ros_io.REASONS:
            assert values[f'rejected_{reason}'] == str(ctl.rejections[reason])
        assert values['rejected_total'] == str(len(bad) + 1)
        # Older than the state accepted last: stale too.
        assert feeder.send(stamp_ns=extra - 1) and ros.spin_until(
            lambda: ctl.rejections[ros_io.STALE] == 2)
        # A fresh state clears the ERROR.
        fresh = feeder.send(position=(0.01, 1.02), velocity=(0.0, 31.4))
        assert ros.spin_until(lambda: answers(fresh)) and updates['updates'] == 3
        assert levels_of(ctl.diagnostics()) == 0

        # A malformed impact is refused and counted; the controller never sees it.
        impact = Float64MultiArray(data=[0.0, 1.0, 2.0])
        impact.layout.dim = [MultiArrayDimension(label='time,pick,tau', size=3, stride=3)]
        feeder.impacts.publish(impact)
        assert ros.spin_until(lambda: ctl.rejections['malformed_impact'] == 1)
        assert ctl.impacts_received == 0 and updates['impacts'] == 0


def test_a_controller_that_falls_behind_answers_the_newest_state():
    """States queued while the controller could not run: it answers the newest only.

    With the topic's depth of 10 it would answer every queued state, the first one the
    queue's length of periods late, each command reaching the loom that late (fails so).
    """
    with session() as ros:
        rec = ros.recorder()
        ctl = ros.controller(use_sim_time=False, state_timeout=1.0)
        feeder = Feeder(ros)
        wait_matched((feeder.states, 2), (ctl._cmd_pub, 1))
        first = feeder.send(position=(0.01, 1.0), velocity=(0.0, 31.4))
        assert ros.spin_until(lambda: any(s == first for s, _ in rec.commands))
        # Eight more states, one period apart, while nothing spins.
        period_ns = round(1e9 / ctl.controller.feedback.control_rate)
        stamps = [feeder.send(first + i * period_ns, position=(0.01, 1.0 + 0.0314 * i),
                              velocity=(0.0, 31.4)) for i in range(1, 9)]
        time.sleep(0.3)  # all of them delivered to the controller's reader
        assert ros.spin_until(lambda: any(s == stamps[-1] for s, _ in rec.commands))
        ros.spin_for(0.1)
        answered = [s for s, _ in rec.commands]
        assert answered == [first, stamps[-1]]
        assert ctl.controller.counters['updates'] == 2
        assert ctl.missed_periods == 7 and ctl.controller.counters['skipped'] == 7
        assert ctl.resyncs == 0


def _answered_late(compensate: bool, late: int):
    """A state, then one 3 periods on answered ``late`` periods after its stamp.

    Returns both commands (torque and forecast entries), the periods the controller took the
    second for late (0 when it does not compensate), what it added to ``late_answers``, and
    the periods the first was late for.
    """
    with session() as ros:
        rec = ros.recorder()
        ctl = ros.controller(use_sim_time=False, state_timeout=1.0,
                             late_compensation=compensate)
        feeder = Feeder(ros)
        wait_matched((feeder.states, 2), (ctl._cmd_pub, 1))
        rate = ctl.controller.feedback.control_rate
        period_ns = round(1e9 / rate)
        warm = feeder.send(position=(0.02, 1.0), velocity=(0.5, 31.4))  # (a cold start)
        assert ros.spin_until(lambda: warm in rec.entries)
        first = feeder.send(position=(0.02, 1.0), velocity=(0.5, 31.4))
        assert ros.spin_until(lambda: first in rec.entries)
        stamp, due, _ = ctl.controller._sent[-1]
        first_late = round((due - stamp) * rate) - 1
        before = ctl.late_answers
        second_ns = first + 3 * period_ns
        while feeder.now() < second_ns + late * period_ns:
            time.sleep(0.0005)
        second = feeder.send(second_ns, position=(0.0215, 1.0942), velocity=(0.5, 31.4))
        assert ros.spin_until(lambda: second in rec.entries)
        stamp, due, _ = ctl.controller._sent[-1]
        taken = round((due - stamp) * rate) - 1
        return (rec.entries[first], rec.entries[second], taken, ctl.late_answers - before,
                first_late)


@pytest.mark.parametrize('compensate', [True, False])
def test_a_state_answered_late_gets_the_held_torques_for_the_periods_it_misses(compensate):
    """A state answered 4 periods or more after its stamp: the loom takes its entry 4 on.

    Its entries +1 ... +(d-1) are the torques the loom holds over those periods anyway:
    those of the command before (which answered the state 3 periods earlier, in time for
    the loom by then), its entries +4 ... +(d+2); the feedback of this one starts at +d.
    With ``late_compensation`` off they are the command's own prediction.
    """
    a, b, taken, count, first_late = _answered_late(compensate, 4)
    assert first_late <= 3  # the first command reached the loom in time for those periods
    if compensate:
        assert taken >= 4 and count == 1
        assert list(b[1:taken]) == [a[3 + j] for j in range(1, taken)]
        assert b[taken] != a[3 + taken]  # this command's own feedback from there on
    else:
        assert taken == 0 and count == 0
        assert list(b[1:4]) != [a[3 + j] for j in range(1, 4)]

# -- 6. parameters ----------------------------------------------------------------------


def set_one(node, name, value):
    (result,) = node.set_parameters([Parameter(name, value=value)])
    return result


def test_parameters_refused_kept_retuned_live_and_mode_switched(closed_loop):
    limit = BeaterParams().torque_limit
    with session() as ros:
        rec, ctl, sim = start_loop(ros)
        spin_to_step(ros, sim, 250)  # pick 1, in the rise
        groups, report = ctl.parameters, ctl.controller.report
        refused = [
            ('weight_position', -1.0, 'out of range Min: 1e-06'),
            ('beat_up_velocity', 200.0, 'Max: 100.0'),
            ('rise_fraction', 0.7, 'exceeds one pick; allowed sum <= 1'),
            ('beat_up_velocity', 30.0, 'exceeds max_velocity 25.0 rad/s'),
            ('mode', 'fast', "one of 'closed_loop', 'feedforward_only', 'off'"),
            ('control_rate', 500.0, 'read-only'),
            ('safe_torque', 50.0, 'exceeds torque_limit 40.0 N*m'),
            # The margins of this design fall below the (raised) threshold ...
            ('min_gain_margin', 30.0, 'gain margin 9.92 dB < min_gain_margin 30 dB'),
            # ... and this profile cannot be met at 300 ppm within the limits.
            ('max_acceleration', 50.0, 'rise window'),
        ]
        for name, value, reason in refused:
            result = set_one(ctl, name, value)
            assert not result.successful and reason in result.reason, (name, result.reason)
            group = next(g for g in groups.values() if hasattr(g, name))
            assert ctl.get_parameter(name).value == getattr(group, name)
        assert ctl.parameters == groups and ctl.controller.report is report
        assert ctl.controller.feedback == groups['feedback']

        # A live retune 14 ms after the impact of pick 3 (state 700), while the feedback
        # works on the re-planned reference (it rejoins the nominal at state 727).
        spin_to_step(ros, sim, 714)
        assert set_one(ctl, 'weight_position', 4e6).successful
        k0 = ctl.controller.counters['updates']  # the first command of the new design
        assert ctl.controller.report.gain != report.gain
        assert ctl.controller.feedback.weight_position == 4e6

        # A live switch to the open-loop baseline at the start of pick 5.
        spin_to_step(ros, sim, 1010)
        assert set_one(ctl, 'mode', 'feedforward_only').successful
        k1 = ctl.controller.counters['updates']
        replans = ctl.controller.counters['replans']
        assert ros.spin_until(lambda: rec.picks_recorded() >= 7, 60.0)
        drain(ros, rec, sim, ctl)
        loop = loop_of(rec)
        counters = dict(ctl.controller.counters)
        assert counters['updates'] - sim.step_index in (0, 1)  # each state updated once
        assert sim.rejections.total == sim.rejections[ros_io.DUPLICATE] <= ctl.resent_states

    u, before = loop.command, closed_loop.loop.command
    # Nothing the refused changes did reached the loop: the commands are those of the
    # default run, bit for bit, up to the retune; after it the new gains act.
    np.testing.assert_array_equal(u[:k0], before[:k0])
    assert np.abs(u[k0:k0 + 30] - before[k0:k0 + 30]).max() > 1e-3
    # Bumpless: the command steps at the switch are no larger than those around it.
    du = np.abs(np.diff(u))
    at = du[k0 - 1:k0 + 2]  # into the first new command, and the two after it
    around = np.concatenate([du[k0 - 11:k0 - 1], du[k0 + 2:k0 + 12]])
    print(f'\nretune at {k0}: |du| at the switch {at.max():.4f}, around {around.max():.4f} N*m')
    assert at.max() <= 1.5 * around.max()
    # feedforward_only from k1: the command is the saturated feedforward, no more re-plans
    # although the beater still meets the fell.
    np.testing.assert_array_equal(u[k1:], np.clip(loop.tracked[k1:, 3], -limit, limit))
    assert counters['replans'] == replans
    assert {r.pick for r in loop.impacts if r.time > k1 / 1000.0} >= {5, 6}


#: A loom whose beater is 30 % heavier than the controller is told (its own block only).
HEAVY = BeaterParams().beater_inertia + 0.3 * BeaterParams().inertia
PICK = 200  # periods of a pick at 300 ppm; the dwell is its first 30


@dataclasses.dataclass
class Switched:
    """A lockstep run with learning switched off in one dwell and on again in a later one."""

    loop: Loop
    k_off: int
    k_on: int
    on: dict
    """What the controller held just before the switch off: model, learner counts."""
    off: dict
    again: dict
    diagnostics: list


@pytest.fixture(scope='module')
def learning_switched() -> Switched:
    given = BeaterParams()
    with session() as ros:
        rec, ctl, sim = start_loop(ros, sim_params={'beater_inertia': HEAVY},
                                   diagnostics_rate=50.0)
        c = ctl.controller

        def held() -> dict:
            learner = c.learner
            return {'model': c.model, 'learned': c.counters['learned'],
                    'picks learned': None if learner is None else learner.picks_learned,
                    'diagnostics': values_of(ctl.diagnostics())}
        spin_to_step(ros, sim, 12 * PICK + 10)  # the dwell of pick 12
        on = held()
        assert set_one(ctl, 'learning', False).successful
        k_off = c.counters['updates']  # the first command with learning off
        off = held()
        spin_to_step(ros, sim, 16 * PICK + 10)
        assert set_one(ctl, 'learning', True).successful
        k_on = c.counters['updates']
        assert ros.spin_until(lambda: rec.picks_recorded() >= 24, 120.0)
        drain(ros, rec, sim, ctl)
        again = held()
        assert given.inertia != HEAVY + given.shaft_inertia
        return Switched(loop_of(rec), k_off, k_on, on, off, again, list(rec.diagnostics))


def _deviation(loop: Loop, picks: range) -> float:
    m = loop.metrics()
    v = ProfileParams().beat_up_velocity
    return float(np.max(np.abs(m.impact_velocity[picks.start:picks.stop] / v - 1.0)))


def test_learning_switched_live_is_bumpless_and_takes_effect(learning_switched):
    run, given = learning_switched, BeaterParams()
    truth = HEAVY + given.shaft_inertia
    J_on, _, _ = run.on['model']
    assert J_on == pytest.approx(truth, rel=1e-3)  # learned in 12 picks
    # Off: the given model at once, no learner; on again: a fresh learner from the given
    # model, which learns the heavy beater again within the 8 picks to the end.
    assert run.off['model'] == (given.inertia, given.damping, given.shaft_stiffness)
    assert run.off['picks learned'] is None
    assert run.again['picks learned'] >= 5
    assert run.again['model'][0] == pytest.approx(truth, rel=1e-2)
    # Bumpless: in the dwell the beater is at rest and the feedforward K theta_back is the
    # same for either model; the command steps at the switches are those of the dwell.
    du = np.abs(np.diff(run.loop.command))
    for k in (run.k_off, run.k_on):
        at = du[k - 1:k + 2]
        around = np.concatenate([du[k - 11:k - 1], du[k + 2:k + 12]])
        print(f'\nlearning switched at {k}: |du| {at.max():.3g}, around {around.max():.3g} N*m')
        assert at.max() <= 1.5 * around.max() + 1e-9
    # It takes effect: with the given (wrong) model the picks miss the beat-up velocity by
    # percent (3.9 % at 300 ppm, bench/results/learning.md); learned, by hundredths of it.
    learned, wrong = _deviation(run.loop, range(8, 12)), _deviation(run.loop, range(14, 17))
    print(f'impact velocity off by {100 * learned:.3f} % learned, {100 * wrong:.3f} % not')
    assert wrong > 0.01 and learned < 0.002


def test_diagnostics_carry_the_learning_and_its_values_move(learning_switched):
    run = learning_switched
    names = ('learning', 'model inertia [kg*m^2]', 'model damping [N*m*s/rad]',
             'model stiffness [N*m/rad]', 'learning last fit (J c K)',
             'learning picks learned', 'learning picks frozen', 'learning periods substituted',
             'learning changes', 'learning sd (J c K)', 'process noise [N*m]',
             'count_learned')
    on, off, again = (x['diagnostics'] for x in (run.on, run.off, run.again))
    for key in names:
        assert key in on and key in again, key
    assert on['learning'] == again['learning'] == 'True' and off['learning'] == 'False'
    assert 'learning picks learned' not in off  # no learner with learning off
    given = BeaterParams()
    assert float(off['model inertia [kg*m^2]']) == pytest.approx(given.inertia, rel=1e-6)
    assert float(on['model inertia [kg*m^2]']) == pytest.approx(
        HEAVY + given.shaft_inertia, rel=1e-3)
    fit = [float(v) for v in on['learning last fit (J c K)'].split()]
    assert fit[0] == pytest.approx(HEAVY + given.shaft_inertia, rel=1e-3)
    sd = [float(v) for v in on['learning sd (J c K)'].split()]
    assert sd[0] < 0.05 * given.inertia  # from the bounds' 29 % to what the fits told
    # On the topic: the count of picks learned grows while learning runs, and the model moves
    # from the given J to the loom's.
    topic = [v for _, _, v in run.diagnostics if v.get('learning') == 'True'
             and 'learning picks learned' in v]
    learned = [int(v['learning picks learned']) for v in topic]
    inertia = [float(v['model inertia [kg*m^2]']) for v in topic]
    assert max(learned) >= 5 and learned != sorted(set(learned))[:1] * len(learned)
    assert min(inertia) == pytest.approx(given.inertia, rel=1e-6)
    assert max(inertia) == pytest.approx(HEAVY + given.shaft_inertia, rel=1e-2)


# -- 7. the ros2_control mirror ---------------------------------------------------------


def test_mirror_effort_commands_carries_every_command():
    with session() as ros:
        rec, ctl, sim = start_loop(ros, mirror_effort_commands=True)
        wait_matched((ctl._effort_pub, 1))
        assert ctl._effort_pub.topic_name == '/' + EFFORT_COMMANDS
        spin_to_step(ros, sim, 300)  # through the first impact
        assert ros.spin_until(lambda: len(rec.mirror) >= len(rec.commands) >= 300)
    # The commands and the mirror come out of one callback, in the same order.
    assert rec.mirror[:len(rec.commands)] == [[torque] for _, torque in rec.commands]
    assert len({round(t, 6) for _, t in rec.commands}) > 100  # real commands, not zeros


def test_mirror_is_off_by_default(closed_loop):
    assert closed_loop.rec.mirror == []


# -- 8. parameter files, docs/nodes.md, the executable ----------------------------------------


def _controller_yaml() -> dict:
    data = yaml.safe_load(CONTROLLER_YAML.read_text())
    assert list(data) == ['beatup_controller']
    return data['beatup_controller']['ros__parameters']


def test_yaml_holds_every_controller_parameter_at_its_dataclass_default():
    params = _controller_yaml()
    expected = {s.name: s.default for g in YAML_GROUPS for s in specs(g)}
    assert params == expected
    for name, value in params.items():
        assert type(value) is type(expected[name]), name  # 1000.0, not 1000


def test_nodes_doc_holds_the_rendered_controller_parameter_table():
    table = markdown_table(*CONTROL_GROUPS)
    assert table.count('\n') == 2 + sum(len(specs(g)) for g in CONTROL_GROUPS)
    readme = (ROOT / 'docs' / 'nodes.md').read_text()
    assert table in readme, ('docs/nodes.md controller parameter table is out of date: paste '
                             'markdown_table(ProfileParams, FeedbackParams, '
                             'LearningParams, ControllerNodeParams)')
    section = readme[readme.index('\n## beatup_controller'):]
    # the learning's keys are documented with the learning, in docs/control.md
    control = (ROOT / 'docs' / 'control.md').read_text()
    learning = control[control.index('\n## Learning the loom'):]
    status = values_of(_status_of_a_configured_node())
    for key in status:
        assert f'`{key}`' in section or f'`{key}`' in learning, (
            f'/diagnostics key {key!r} is neither in docs/nodes.md nor in docs/control.md')


def _status_of_a_configured_node():
    """The DiagnosticStatus of a configured controller that has seen no state yet."""
    with session() as ros:
        ctl = ros.controller(use_sim_time=False)
        return ctl.diagnostics()



def test_executable_configures_activates_and_exits_cleanly_on_sigint():
    exe = Path(sys.executable).parent / 'beatup_controller'
    proc = subprocess.Popen(
        [str(exe), *PARAMS_FILES, '-p', 'diagnostics_rate:=10.0', '-p', 'mode:=feedforward_only',
         '-r', '__ns:=/ctl_exe'],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env=dict(os.environ, PYTHONUNBUFFERED='1'))
    try:
        seen = read_until(proc, 'DRRD starts with the next pick', timeout=30.0)
        assert 'feedback designed' in seen and 'DRRD starts' in seen, seen
        with session() as ros:
            rec = ros.recorder()
            assert ros.spin_until(lambda: rec.diagnostics, 20.0)
        level, message, values = rec.diagnostics[-1]
        assert values['lifecycle'] == 'active' and values['state'] == 'idle'
        assert values['mode'] == 'feedforward_only'  # -p wins over both files
        assert level == 1 and 'waiting for joint_states' in message  # no loom here
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    finally:
        proc.kill()
    assert proc.returncode == 0, seen + out
    assert 'Traceback' not in seen + out


def test_a_live_feedback_retune_designs_once(monkeypatch):
    """The change is designed when it is validated, and that design is the one installed."""
    import beatup_control.controller as controller_module
    from beatup_control.design import design as real_design
    import beatup_control.ros.node as node_module

    calls = []

    def counting(beater, feedback):
        calls.append(feedback.weight_position)
        return real_design(beater, feedback)

    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = BeatupControllerNode(context=ctx)
        monkeypatch.setattr(node_module, 'design', counting)
        monkeypatch.setattr(controller_module, 'design', counting)
        old = node.controller.report.gain
        result = node.set_parameters([Parameter('weight_position', value=4.0e6)])[0]
        assert result.successful, result.reason
        assert calls == [4.0e6]
        assert node.controller.feedback.weight_position == 4.0e6
        assert node.controller.report.gain != old
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def test_integers_for_float_parameters_are_taken_from_yaml_and_at_run_time(tmp_path):
    """An integer where a float is declared: the float, the parameter stays DOUBLE."""
    params = tmp_path / 'controller.yaml'
    params.write_text('beatup_controller:\n  ros__parameters:\n    max_velocity: 30\n'
                      '    picks_per_minute: 450\n')
    with rosutil.ros_session(['--ros-args', '--params-file', str(params)]) as ros:
        ctl = ros.add(BeatupControllerNode(context=ros.context))
        assert ctl.lifecycle_state == 'active'
        for name, value in (('max_velocity', 30.0), ('picks_per_minute', 450.0)):
            param = ctl.get_parameter(name)
            assert (param.type_, param.value) == (Parameter.Type.DOUBLE, value), name
        assert ctl.controller.profile.max_velocity == 30.0
        assert ctl.parameters['shaft'].picks_per_minute == 450.0
        (result,) = ctl.set_parameters([Parameter('beat_up_velocity', value=2)])
        assert result.successful, result.reason
        param = ctl.get_parameter('beat_up_velocity')
        assert (param.type_, param.value) == (Parameter.Type.DOUBLE, 2.0)
        assert ctl.controller.profile.beat_up_velocity == 2.0
        (result,) = ctl.set_parameters([Parameter('beat_up_velocity', value=True)])
        assert not result.successful and 'Wrong parameter type' in result.reason
