"""The realtime loop: forecast entries for late commands, stalls, work off the control path.

Pure part: the controller's forecast, the drive's rule, the horizon in ``joint_commands``
and the gap study (``beatup_control.gaps``) on a sample of phases. ROS part: a lockstep loom
with ``drop_commands`` equals the offline loop with the same losses bit for bit; a realtime
loom bridges lost commands with the forecast and integrates a stall in full; the
controller's parameter services run off the control path and the change is swapped in by the
thread that spins the node.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
import rclpy
from rclpy.parameter import Parameter
import rosutil
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from beatup_common.interfaces import BEATER_JOINT, IMPACT, JOINT_COMMANDS, JOINT_STATES
from beatup_common.ros import messages as ros_io
from beatup_control.controller import BeatupController
from beatup_control.gaps import command_gaps
from beatup_control.offline import run as offline_run
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
import beatup_control.ros.node as node_module
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.faults import GapInjector, drive_torque, hold_limit
from beatup_sim.model import BeaterParams, ShaftParams
from beatup_sim.ros.node import LoomSimNode

ROOT = Path(__file__).resolve().parents[1]
PARAMS_FILES = ['--ros-args', '--params-file', str(ROOT / 'config' / 'controller.yaml'),
                '--params-file', str(ROOT / 'config' / 'loom.yaml')]
T = 1e-3
MS = 1_000_000
H = ControllerNodeParams().command_horizon


# -- the forecast -------------------------------------------------------------------------


def _steady_loop(periods: int):
    """The offline loop replayed through a fresh controller, forecasting after each update.

    Model learning is off: it changes the model at the start of a pick, which no forecast
    made in the pick before can know (a surprise like an impact's).
    """
    fixed = LearningParams(learning=False)
    ref = offline_run(picks=4, learning=fixed)
    ctl = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                           shaft_speed=ShaftParams().speed, learning=fixed)
    ctl.start()
    impacts = {}
    for rec in ref.impacts:
        impacts.setdefault(math.ceil(rec.time / T - 1e-9), []).append(rec)
    commands, forecasts = [], []
    for k in range(periods):
        for rec in impacts.get(k, ()):
            ctl.on_impact(rec)
        cmd = ctl.update(ref.t[k], ref.theta[k], ref.omega[k], ref.shaft_angle[k],
                         ref.shaft_speed[k])
        law = ctl._law
        before = (law.theta_hat, law.prior_theta, law.integral, law.applied)
        forecasts.append(ctl.forecast(10))
        assert (law.theta_hat, law.prior_theta, law.integral, law.applied) == before
        commands.append(cmd.torque)
    return ref, np.array(commands), np.array(forecasts)


def test_forecast_predicts_the_next_commands_and_changes_nothing():
    ref, commands, forecasts = _steady_loop(800)
    # The forecast leaves the loop's commands as they were: the offline loop's, bit for bit.
    np.testing.assert_array_equal(commands, ref.command[:800])
    # Entry 0 is the next command exactly, but where the next state surprises the model: the
    # periods of an impact (100 ms into each pick: the forecast through it agrees to 1e-3 N*m,
    # tests/test_forecast.py, not to rounding) and of a rise's start (26 ms). Elsewhere it
    # agrees to rounding.
    k = np.arange(799)
    phase = k % 200
    surprise = ((phase >= 95) & (phase <= 100)) | ((phase >= 20) & (phase <= 28))
    err = np.abs(forecasts[:-1, 0] - commands[1:])
    assert err[~surprise & (k > 250)].max() < 1e-9
    # Deeper entries drift from the commands only by what the model cannot know: entry i
    # of state k is command k + 1 + i to rounding when no surprise lies in between.
    for i in range(1, 10):
        e = np.abs(forecasts[:-1 - i, i] - commands[1 + i:])
        quiet = np.array([j > 250 and not surprise[j:j + i + 2].any() for j in range(e.size)])
        assert e[quiet].max() < 1e-9, i


def test_drive_rule_forecast_then_hold_then_brake():
    entries = (1.0, 2.0, 3.0)
    assert hold_limit(3 * MS, MS) == 1 and hold_limit(5 * MS, MS) == 3
    assert [drive_torque(entries, i, 1) for i in range(5)] == [1.0, 2.0, 3.0, None, None]
    # A plain command: held for its own period and one more at 3 ms, then the brake.
    assert [drive_torque((5.0,), i, 1) for i in range(3)] == [5.0, 5.0, None]
    # Past the forecast the last entry is held while command_timeout still allows.
    assert [drive_torque(entries, i, 4) for i in range(6)] == [1, 2, 3, 3, 3, None]
    gaps = GapInjector(2, 7, start=3)
    assert [k for k in range(20) if gaps(k)] == [3, 4, 10, 11, 17, 18] and gaps.lost == 6
    with pytest.raises(ValueError):
        GapInjector(7, 7)


def test_horizon_entries_decode_in_order_saturated_and_refused_when_broken():
    limits = dict(torque_limit=40.0, max_effort=1000.0)
    plus = [ros_io.horizon_joint(BEATER_JOINT, i) for i in (1, 2, 3)]
    cmd = ros_io.command_from_arrays([BEATER_JOINT, plus[1], plus[0], plus[2]], [], [],
                                     [1.0, 3.0, 2.0, 50.0], 7 * MS, **limits)
    assert cmd.torque == 1.0 and cmd.horizon == (2.0, 3.0, 40.0) and cmd.clamped
    msg = ros_io.new_command_message(horizon=3)
    assert list(msg.name) == [BEATER_JOINT, *plus] and len(msg.effort) == 4
    gap = ros_io.command_from_arrays([BEATER_JOINT, plus[1]], [], [], [1.0, 2.0], 0, **limits)
    assert gap.reason == ros_io.MISSING_JOINT and 'without the entries before' in gap.detail
    nan = ros_io.command_from_arrays([BEATER_JOINT, plus[0]], [], [], [1.0, math.nan], 0,
                                     **limits)
    assert nan.reason == ros_io.NON_FINITE
    huge = ros_io.command_from_arrays([BEATER_JOINT, plus[0]], [], [], [1.0, 2e3], 0, **limits)
    assert huge.reason == ros_io.HUGE
    alone = ros_io.command_from_arrays([plus[0]], [], [], [1.0], 0, **limits)
    assert alone.reason == ros_io.MISSING_JOINT
    other = ros_io.command_from_arrays(['beater_joint/+x'], [], [], [1.0], 0, **limits)
    assert other.reason == ros_io.UNKNOWN_JOINT
    # A plain command is what it always was.
    assert ros_io.command_from_arrays([BEATER_JOINT], [], [], [1.0], 0, **limits) == \
        ros_io.Command(1.0, 1.0, 0, False)


@pytest.mark.parametrize('gap', [1, 2, 5, 10])
def test_gaps_inside_the_horizon_keep_the_pick_on_target(gap):
    """Every 20th phase of a pick (bench/command_gaps.py tries them all)."""
    with_forecast = command_gaps(gap, H, phases=slice(0, None, 20))
    plain = command_gaps(gap, 0, phases=slice(0, None, 20))
    if gap <= H:
        assert not with_forecast.braked
        assert with_forecast.worst_error <= 0.01, with_forecast.impact_error
    else:
        assert with_forecast.braked  # beyond the forecast and the timeout: the brake
    if gap >= 2:
        # The plain command is braked after two periods; the forecast does better (the
        # plain command's worst at these phases: 4.5 % for a gap of 2, more for longer ones).
        assert plain.braked and plain.worst_error > 0.02
        assert with_forecast.worst_error < plain.worst_error
    assert np.isfinite(with_forecast.settling_time).all()


FAST = ShaftParams(picks_per_minute=600.0)


@pytest.mark.parametrize('gap', [2, 5])
def test_gaps_inside_the_horizon_at_600_ppm_without_learning(gap):
    """Every 10th phase of a 100-period pick, the impact (phase 50) among them.

    The forecast goes through the impact (the jump of the last one seen, the re-plan
    previewed), so a gap from it leaves the drive on the torques the controller commands
    after it (tests/test_forecast.py).
    """
    fixed = LearningParams(learning=False)
    r = command_gaps(gap, H, shaft=FAST, phases=slice(0, None, 10), learning=fixed)
    assert not r.braked and r.phase.size == 10
    assert r.worst_error <= 0.01, r.impact_error
    assert command_gaps(gap, 0, shaft=FAST, phases=slice(50, 51), learning=fixed).braked


def test_a_gap_at_the_impact_at_600_ppm_with_learning():
    """Within 1 % inside the horizon with the learning on, for a gap that holds the impact.

    The learner leaves out the periods the drive did not apply its command (it reads the
    reported effort) and the estimator predicts under what was applied: a gap of 5 from the
    periods just before the impact stays within 1 % (measured 0.055 %, the error without a
    gap; 0.60 % at phase 50 with a forecast that foresaw no impact). A gap of 10 from there:
    tests/test_forecast.py.
    """
    r = command_gaps(5, H, shaft=FAST, phases=slice(44, 51))
    assert not r.braked
    assert r.worst_error <= 0.01, r.impact_error


# -- ROS ----------------------------------------------------------------------------------


class Listener:
    def __init__(self, ros: rosutil.Ros, sim_time: bool = False) -> None:
        self.node = ros.add(rclpy.create_node('listener', context=ros.context,
                                              parameter_overrides=[
                                                  Parameter('use_sim_time', value=sim_time)]))
        self.states: list[tuple[int, float, float, float]] = []
        self.commands: list[tuple[int, tuple[float, ...]]] = []
        self.impacts: list[float] = []
        deep = rclpy.qos.QoSProfile(depth=100_000)
        self.node.create_subscription(JointState, JOINT_STATES, self._on_state, deep)
        self.node.create_subscription(JointState, JOINT_COMMANDS, self._on_command, deep)
        self.node.create_subscription(Float64MultiArray, IMPACT, self._on_impact, deep)

    def _on_state(self, m: JointState) -> None:
        self.states.append((ros_io.stamp_to_ns(m.header.stamp), m.position[0], m.velocity[0],
                            m.effort[0]))

    def _on_command(self, m: JointState) -> None:
        self.commands.append((ros_io.stamp_to_ns(m.header.stamp), tuple(m.effort)))

    def _on_impact(self, m: Float64MultiArray) -> None:
        self.impacts.append(abs(m.data[3]))


def session():
    return rosutil.ros_session(PARAMS_FILES, executor='events')


@pytest.mark.parametrize('gap, horizon', [(3, H), (5, 0)])
def test_lockstep_loom_with_lost_commands_equals_the_offline_loop(gap, horizon):
    """drop_commands over ROS: the drive's forecast, hold and brake, bit for bit.

    With the forecast (3 lost, horizon 5) the drive bridges the gaps; with plain commands
    (5 lost, horizon 0) it holds the last one, then brakes, and the learning leaves those
    periods out (it reads the effort the loom reports), as offline.
    """
    every, picks = 97, 5
    with session() as ros:
        rec = Listener(ros, sim_time=True)
        ctl = ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=[
            Parameter('use_sim_time', value=True),
            Parameter('command_horizon', value=horizon)]))
        sim = ros.add(LoomSimNode(context=ros.context, parameter_overrides=[
            Parameter('mode', value='lockstep'), Parameter('lockstep_resend', value=0.05),
            Parameter('drop_commands', value=gap),
            Parameter('drop_commands_every', value=every)]))
        period = round(60.0 / ShaftParams().picks_per_minute / T)
        assert ros.spin_until(lambda: sim.step_index >= picks * period + 5, 120.0)
        sim.hold()
        ros.spin_for(0.2)
        dropped = sim.commands_dropped
        assert ctl.missed_periods == 0  # the controller saw every state
        substituted = ctl.controller.learner.periods_substituted
    off = offline_run(picks=picks, horizon=horizon, lose=GapInjector(gap, every))
    assert substituted == off.learning['periods_substituted']
    if not horizon:
        assert substituted > 0
    states = {s[0]: s for s in rec.states}
    n = min(off.t.size, len(states))
    for k in range(n):
        stamp, theta, omega, effort = states[k * MS]
        assert (theta, omega) == (off.theta[k], off.omega[k]), k
        if k and horizon:  # the torque the drive applied over the period that ended in k
            # (under the brake the loom reports the period's last model step, the offline
            # torque row its first: horizon 0 brakes)
            assert effort == off.torque[k - 1], k
    assert dropped >= gap * (n // every)
    if not horizon:
        return
    # Three lost commands sit inside the forecast: every pick on target.
    v = np.array(rec.impacts[1:])
    assert np.abs(v / ProfileParams().beat_up_velocity - 1).max() < 0.01, v


@pytest.fixture
def frozen_heap():
    """Freeze the heap, as every executable does before it spins (see tests/test_faults.py)."""
    import gc
    gc.collect()
    gc.freeze()
    yield
    gc.unfreeze()


def test_realtime_loom_bridges_lost_commands_with_the_forecast(frozen_heap):
    with session() as ros:
        rec = Listener(ros)
        ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=[
            Parameter('use_sim_time', value=False)]))
        sim = ros.add(LoomSimNode(context=ros.context, parameter_overrides=[
            Parameter('drop_commands', value=3), Parameter('drop_commands_every', value=97)]))
        # Counted from the first impact on: a loss among the very first commands, before
        # the loom held any command, is braked, not bridged (there is no forecast yet).
        assert ros.spin_until(lambda: len(rec.impacts) >= 1, 180.0)
        dropped0, bridged0 = sim.commands_dropped, sim.forecast_periods
        assert ros.spin_until(lambda: len(rec.impacts) >= 8, 180.0)
        dropped = sim.commands_dropped
        status = rosutil.values_of(sim.diagnostics())
        # A command is counted lost when it arrives and bridged at the period it would have
        # been applied in: let the periods of the losses counted so far be stepped.
        step = sim.step_index
        assert ros.spin_until(lambda: sim.step_index >= step + 10, 10.0)
        bridged = sim.forecast_periods
    # Every lost command was bridged by a forecast entry (late ones from ordinary jitter
    # too); the diagnostics count both.
    assert dropped - dropped0 >= 3 * 10 and bridged - bridged0 >= dropped - dropped0
    assert status['commands_dropped'] == str(dropped)
    # The picks stay served. (A loaded machine delays commands past the whole forecast now
    # and then, and the brake spreads those picks, as tests/test_faults.py describes: the
    # bound catches a pick that is not served at all. The 1 % of lost commands inside the
    # forecast is held in lockstep above, where no timing noise enters.)
    v = np.array(rec.impacts[2:])
    assert np.all(np.abs(v / ProfileParams().beat_up_velocity - 1) < 0.5), v


def test_a_stall_is_integrated_in_full_and_published_where_the_loom_is(frozen_heap):
    with session() as ros:
        rec = Listener(ros)
        sim = ros.add(LoomSimNode(context=ros.context))
        assert ros.spin_until(lambda: len(rec.states) > 50, 10.0)
        k0, overruns, skipped = sim.step_index, sim.overruns, sim.skipped_periods
        time.sleep(0.3)  # nothing spins: the loom's process stalls for 300 ms
        ros.spin_for(0.05)
        k1 = sim.step_index
        stall = sim.skipped_periods - skipped
        assert sim.overruns >= overruns + 1 and stall >= 290
        # Every period of the stall was stepped: the model's time is the stamps' time.
        assert k1 - k0 >= 340
        assert sim.model.time == pytest.approx(k1 * T, abs=1e-9)
        # ... and the stamps are the model's time: base + k T, no period left out.
        assert sim.state_stamp_ns - sim._stamp_base_ns == (sim._j) * MS
        assert sim._j == k1 + (sim._j - sim._k) and sim._j - sim._k == sim._j - k1
        stamps = [s[0] for s in rec.states]
        jump = max(np.diff(stamps))
        assert jump >= 290 * MS  # the state published after the stall, where the loom is
        assert rosutil.values_of(sim.diagnostics())['skipped_periods'] == \
            str(sim.skipped_periods)


def test_the_stamps_follow_a_step_of_the_node_clock(frozen_heap):
    """The node clock moves 72 ms against the steady clock (seen on a VM under load).

    Before, every later stamp stayed 72 ms behind the node clock, and the controller refused
    each state as stale for good. Now the stamp base moves with it: the states published
    after it are on the node clock again, the held command keeps its place in the period
    sequence, a drift of 0.05 ms is left alone.
    """
    with session() as ros:
        rec = Listener(ros)
        sim = ros.add(LoomSimNode(context=ros.context))
        assert ros.spin_until(lambda: len(rec.states) > 20, 10.0)
        sim._clock_check = -10**9  # the test looks at the clock itself
        base, steps = sim._stamp_base_ns, sim.clock_steps
        mono = time.monotonic_ns()
        offset = sim._clock_follower.offset_ns
        assert sim._follow_clock(mono + offset + 50_000, mono, mono) == 0  # within the tolerance
        assert sim._stamp_base_ns == base and sim.clock_steps == steps
        moved = sim._follow_clock(mono + offset + 72 * MS, mono, mono)
        assert moved == 72 * MS and sim.clock_steps == steps + 1
        assert sim._stamp_base_ns == base + 72 * MS
        n = len(rec.states)
        assert ros.spin_until(lambda: len(rec.states) > n + 5, 5.0)
        stamps = [s[0] for s in rec.states]
        assert max(np.diff(stamps)) >= 72 * MS  # the stamps jumped with the clock
        # A look that finds the node clock still 72 ms on moves nothing more.
        mono = time.monotonic_ns()
        clock = sim.get_clock().now().nanoseconds
        assert sim._follow_clock(clock + 72 * MS, mono, mono) == 0
        assert rosutil.values_of(sim.diagnostics())['clock_steps'] == str(steps + 1)


def test_parameter_services_run_off_the_path_and_swap_in_at_a_period_boundary(monkeypatch):
    threads: dict[str, int] = {}
    real_apply = BeatupControllerNode._apply

    def apply(self, *args, **kwargs):
        threads['apply'] = threading.get_ident()
        return real_apply(self, *args, **kwargs)

    monkeypatch.setattr(BeatupControllerNode, '_apply', apply)
    with session() as ros:
        ctl = ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=[
            Parameter('use_sim_time', value=False), Parameter('design_worker',
                                                              value='process')]))
        real_validate = ctl._validate

        def validate(groups):
            threads['validate'] = threading.get_ident()
            return real_validate(groups)

        ctl._params._validator = validate
        client_node = ros.add(rclpy.create_node('client', context=ros.context))
        client = client_node.create_client(SetParameters, '/beatup_controller/set_parameters')
        assert client.wait_for_service(timeout_sec=10.0)
        gain = ctl.controller.report.gain

        def call(name: str, value: float):
            req = SetParameters.Request(parameters=[ParameterMsg(
                name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                double_value=value))])
            future = client.call_async(req)
            assert ros.spin_until(future.done, 60.0)
            return future.result().results[0]

        result = call('weight_position', 4e6)
        assert result.successful, result.reason
        assert ros.spin_until(lambda: ctl.controller.report.gain != gain, 5.0)
        # Validated (and designed, in the worker process) in the off-path thread; swapped
        # in by the thread that spins the node, between two callbacks.
        assert threads['validate'] == ctl.offpath._thread.ident
        assert threads['apply'] == threading.get_ident()
        assert ctl.controller.feedback.weight_position == 4e6
        # A design refused in the worker is refused with its reason, nothing changes.
        refused = call('min_gain_margin', 30.0)
        assert not refused.successful and 'dB < min_gain_margin 30 dB' in refused.reason
        assert ctl.get_parameter('min_gain_margin').value == 6.0


def test_a_live_redesign_runs_paced_while_the_loop_runs():
    # While periods end (here a thread stands in for the loop: the gate's period_done every
    # millisecond) the design computes in the worker one slice per token; with no loop
    # running it is let run free at once.
    with session() as ros:
        ctl = ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=[
            Parameter('use_sim_time', value=False), Parameter('design_worker',
                                                              value='process')]))
        pool = node_module._design_pool()
        client_node = ros.add(rclpy.create_node('client', context=ros.context))
        client = client_node.create_client(SetParameters, '/beatup_controller/set_parameters')
        assert client.wait_for_service(timeout_sec=10.0)

        def call(value: float) -> None:
            req = SetParameters.Request(parameters=[ParameterMsg(
                name='weight_position', value=ParameterValue(
                    type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
            future = client.call_async(req)
            assert ros.spin_until(future.done, 60.0)
            assert future.result().results[0].successful

        stop = threading.Event()

        def loop() -> None:
            while not stop.wait(0.001):
                ctl.offpath.gate.period_done()

        ticker = threading.Thread(target=loop)
        slices0, freed0 = pool.submit(node_module._pacer_counts).result()
        ticker.start()
        try:
            call(4e6)
        finally:
            stop.set()
            ticker.join()
        slices1, freed1 = pool.submit(node_module._pacer_counts).result()
        assert slices1 > slices0  # paced: at least a slice per token
        call(2e6)  # no period ends: free after the gate's timeout, no slice
        slices2, freed2 = pool.submit(node_module._pacer_counts).result()
        assert (slices2, freed2) == (slices1, freed1 + 1)
        assert ctl.controller.feedback.weight_position == 2e6


def test_the_design_worker_starts_when_the_node_configures(monkeypatch):
    # Started at the first retune, the worker's start (a second of a core) ran beside the
    # running loop; the node pays it while it configures, before the loop runs.
    monkeypatch.setattr(node_module, '_POOL', None)  # as in a fresh process
    with session() as ros:
        ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=[
            Parameter('use_sim_time', value=False), Parameter('design_worker',
                                                              value='process')]))
        pool = node_module._POOL
        try:
            assert pool is not None and len(pool._processes) == 1
            assert all(p.is_alive() for p in pool._processes.values())
        finally:
            if pool is not None:
                pool.shutdown(wait=True)


def test_a_thread_design_worker_starts_no_process(monkeypatch):
    monkeypatch.setattr(node_module, '_POOL', None)
    with session() as ros:
        ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=[
            Parameter('use_sim_time', value=False), Parameter('design_worker',
                                                              value='thread')]))
        assert node_module._POOL is None


_POOL_HOLDER = '''
import os, sys
from beatup_control.ros import node
import multiprocessing.forkserver as fs
pool = node._design_pool()
print(pool.submit(os.getpid).result(), fs._forkserver._forkserver_pid, flush=True)
sys.stdin.read()
'''


def _alive(pid: int) -> bool:
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not hasattr(os, 'pidfd_open'), reason='pidfd (Linux 5.3+)')
def test_the_design_worker_goes_with_a_killed_node():
    # SIGKILL runs no atexit: the worker (waiting on a queue it holds both ends of) and
    # the fork server (whose liveness pipe the worker holds) stayed behind for good.
    proc = subprocess.Popen([sys.executable, '-c', _POOL_HOLDER], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONPATH=os.pathsep.join(sys.path)))
    try:
        worker, server = (int(x) for x in proc.stdout.readline().split())
        assert _alive(worker) and _alive(server)
        proc.kill()
        proc.wait()
        deadline = time.monotonic() + 10.0
        while (_alive(worker) or _alive(server)) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _alive(worker) and not _alive(server)
    finally:
        if proc.poll() is None:
            proc.kill()


def test_design_in_the_worker_equals_the_design_in_process():
    from beatup_control.design import design
    beater, feedback = BeaterParams(), FeedbackParams(weight_position=4e6)
    ok, remote = node_module._design_pool().submit(node_module._design_in_worker, beater,
                                                   feedback).result()
    assert ok and remote == design(beater, feedback)


def _policy(pid: int | str) -> int:
    """Return the scheduling policy of ``pid`` (field 41 of /proc/<pid>/stat; pid/task/tid)."""
    with open(f'/proc/{pid}/stat') as f:
        return int(f.read().rsplit(')', 1)[1].split()[38])


@pytest.mark.skipif(not hasattr(os, 'SCHED_IDLE'), reason='Linux scheduling policies')
def test_the_design_worker_runs_at_sched_idle():
    # Started (imports and all) when the node configures, before the loop runs; from then on
    # at SCHED_IDLE, where the re-designs run: every thread of it, the math library's pool
    # too (numpy's import started OpenBLAS's threads at the normal policy before the
    # worker's initializer ran).
    pool = node_module._design_pool()
    pool.submit(os.getpid).result()
    tids = [(pid, tid) for pid in pool._processes for tid in os.listdir(f'/proc/{pid}/task')]
    assert len(tids) > len(pool._processes)  # the worker has threads beside its main one
    assert pool._processes and all(_policy(f'{pid}/task/{tid}') == os.SCHED_IDLE
                                   for pid, tid in tids)
    assert _policy(os.getpid()) != os.SCHED_IDLE  # this process and its threads are not
