"""The beat-up controller node: ``ros2 run beatup beatup_controller``.

A managed (lifecycle) node, as ros2_control controllers are. It translates between ROS and
:class:`beatup_control.controller.BeatupController` and does nothing else:

- **configure** declares nothing new (parameters are declared at construction), builds the
  controller (designs the feedback with python-control and checks the DRRD's feasibility at
  the loom speed; a refusal fails the transition with the reason), creates the publishers,
  subscriptions and the diagnostics timer, and logs the design report;
- **activate** arms the controller: the DRRD starts with the next pick;
- **deactivate** starts a jerk-limited Ruckig stop to rest; the node keeps answering each state
  (the stop, then zero torque), so that a lockstep loom keeps stepping;
- **cleanup** / **shutdown** destroy what configure made.

With ``autostart`` (default) the node configures and activates itself at start.

Every ``joint_states`` message read is answered on arrival with one ``joint_commands`` message
stamped with the state's stamp (the topic_based_ros2_control convention), optionally mirrored
to ``effort_controller/commands``; with ``command_horizon`` > 0 it also carries the torques
the controller predicts for the next periods (entries ``beater_joint/+1`` ...,
:meth:`BeatupController.forecast`, docs/CONTRACT.md), which the loom applies when the next
commands are late or lost. The tracked and nominal references go to ``beater/reference``.
The node reads ``joint_states`` with depth 1 (``CONTROL_STATE_QOS``): when it falls behind it
answers the newest state, and the states it never read are bridged by prediction
(:meth:`BeatupController.skip`), as lost ones are; a queue of old states, each answered by a
command that reaches the loom ten periods late, is what made picks go off in realtime.

The control path (the ``joint_states`` callback) does only the period's work: decode the
state, update the controller, publish the command. Everything else runs in the node's
off-path thread (:class:`beatup_common.ros.offpath.OffPath`), handed values through a
lock-free :class:`~beatup_common.ros.offpath.Handoff`: the reference publication, the
per-pick log and metrics, the timing statistics, the diagnostics composition, the parameter
services and their validation. A live feedback re-design (about 5 ms of python-control)
runs in a worker process (``design_worker``), paced to the idle part of each period
(:mod:`beatup_common.pacing`), while the parameter service waits for it; the
accepted change is then swapped in by the node's executor between two callbacks, at a period
boundary (bumplessly, :meth:`ControlLaw.swap`), so ``ros2 param set`` never holds up a
period. A change made from the thread that spins the node applies at once.

A state sent again with the stamp of the state answered last (the lockstep loom resends
the state it waits on) is answered again with the same command and is not handed to the
controller a second time. Impacts from ``beater/impact`` trigger the re-plan. Malformed,
non-finite, implausible or stale states are refused and counted; on a stale state the node
answers with the safe torque and reports ERROR. Per-pick metrics and loop timing are
published on ``/diagnostics``.

Faults (docs/faults.md):

- **no state for** ``state_timeout`` (the loom died, the link is down): a steady-clock
  supervision timer marks the state stale, reports ERROR and, with the wall clock
  (``use_sim_time`` false), publishes the safe torque once, stamped with the node's clock,
  for a drive that latches its last command;
- **lost states** (a gap of up to ``resync_gap`` in the stamps): the estimate is carried over
  the missing periods (:meth:`BeatupController.skip`) and counted as ``missed_periods``;
- **a new time line**: a state stamped more than ``resync_gap`` after the last one (a clock
  jump forwards, a restarted realtime loom), or stamped before it once the state has been
  stale (a restarted lockstep loom, sim time jumping backwards), restarts the controller
  (:meth:`BeatupController.restart`): new time base, fresh estimate, the DRRD from the next
  pick; counted as ``resyncs``. Only an active controller restarts the DRRD and logs so (a
  warning); an inactive one (configured, or deactivated and stopping) gets the new time base
  and stays at zero torque, and says so at debug level only. An earlier stamp while the
  state is fresh is refused as ``stale`` (out of order), so an old message never rewinds the
  loop.

Time: the controller's clock is ``(stamp - first stamp) / 1e9`` seconds, the correctly rounded
value of the integer-nanosecond stamps, and impact times are put on the same base.
"""

from __future__ import annotations

import atexit
from collections import deque
import contextlib
import math
import os
import select
import sys
import threading
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
from rclpy.clock import Clock as RclpyClock
from rclpy.clock import ClockType
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from beatup_common import pacing
from beatup_common.interfaces import (
    CONTROL_STATE_QOS,
    DIAGNOSTICS,
    EFFORT_COMMANDS,
    IMPACT,
    JOINT_COMMANDS,
    JOINT_STATES,
    QOS,
    REFERENCE,
    decode_impact,
)
from beatup_common.realtime import idle_process
from beatup_common.ros.executors import run_node
from beatup_common.ros.fastlog import FastLogger
from beatup_common.ros.messages import (
    STALE,
    Rejection,
    RejectionCounter,
    decode_state,
    diagnostic_status,
    fill_reference,
    new_command_message,
    new_reference_message,
    ns_to_stamp,
)
from beatup_common.ros.offpath import Handoff, OffPath
from beatup_common.ros.params import ParameterBinding
from beatup_common.ros.trace import LoopTrace
from beatup_common.schema import ParameterError
from beatup_control.controller import BeatupController, Flags
from beatup_control.design import DesignRefused, design
from beatup_control.online import PickLog, RingStats, concat
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.profile import InfeasibleProfile, nominal_drrd
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.model import BeaterParams, ShaftParams

__all__ = ['BeatupControllerNode', 'main', 'NODE_NAME']

NODE_NAME = 'beatup_controller'
_HARDWARE_ID = 'beatup beatup_controller'
_SUCCESS = TransitionCallbackReturn.SUCCESS
_FAILURE = TransitionCallbackReturn.FAILURE
_RUNNING = int(Flags.RUNNING)
#: Handoff markers: forget the per-pick log (a new time line), or the log and the timing.
_RESET_LOG, _RESET_ALL = 'reset_log', 'reset_all'
#: How often the off-path thread drains the handoff [s].
_DRAIN_PERIOD = 0.005
#: Items drained between two yields to the control path (about 60 µs each).
_DRAIN_STEP = 5
#: How long configuring waits for the design worker to start [s].
_WORKER_START = 30.0
_POOL: Any = None
_PACE_LINE: Any = None  # the node's end of the pacing pipe
_PACER: Any = None  # in the worker: its pacing.Pacer


def _design_pool() -> Any:
    """Return the worker process live re-designs run in (one per process), or None.

    None where this process may not start one (a daemonic multiprocessing child): the
    design then runs in the off-path thread. The node starts the worker when it configures
    (:meth:`BeatupControllerNode._start_design_worker`), before its loop runs.
    """
    global _POOL
    if _POOL is None:
        import concurrent.futures
        import multiprocessing
        if multiprocessing.current_process().daemon:
            return None
        # forkserver: the worker never inherits the DDS threads of this process; SCHED_IDLE
        # once started: on a machine with few cores its work only takes what the loop's
        # processes leave.
        # The pacing pipe (beatup_common.pacing): the node's end non-blocking.
        context = multiprocessing.get_context('forkserver')
        reader, writer = context.Pipe(duplex=False)
        os.set_blocking(writer.fileno(), False)
        global _PACE_LINE
        _PACE_LINE = writer
        _POOL = concurrent.futures.ProcessPoolExecutor(
            max_workers=1, mp_context=context,
            initializer=_worker_start, initargs=(os.getpid(), reader))
        atexit.register(_POOL.shutdown, wait=True, cancel_futures=True)
    return _POOL


def _pace(token: bytes) -> None:
    """Send ``token`` to the design worker's pacer (the node's side)."""
    if _PACE_LINE is not None:
        pacing.send(_PACE_LINE.fileno(), token)


def _worker_start(node_pid: int, pace_line: Any = None) -> None:
    """Start a design worker: at SCHED_IDLE, paced, and gone when the node's process is.

    Every thread of the worker is put at SCHED_IDLE, the math library's too: numpy, imported
    to unpickle this initializer, has started OpenBLAS's threads at the normal policy. A
    live re-design runs paced (:mod:`beatup_common.pacing`): only in the idle part of the
    loop's periods, by the tokens of the node's off-path thread on ``pace_line``.

    A worker of ``ProcessPoolExecutor`` waits on its call queue, whose write end it holds
    itself, and it holds the fork server's liveness pipe: a node killed outright (SIGKILL,
    no ``atexit``) would leave both processes behind for good. A thread waits on a pidfd of
    the node's process and ends the worker with it; the fork server then sees its pipe close
    and exits too.
    """
    global _PACER
    if pace_line is not None:
        _PACER = pacing.Pacer(pace_line.fileno())
    idle_process()
    try:
        fd = os.pidfd_open(node_pid)
    except ProcessLookupError:
        os._exit(0)  # already gone
    except (AttributeError, OSError):  # no pidfd here (not Linux 5.3+): as before
        return

    def watch() -> None:
        select.select([fd], [], [])
        os._exit(0)

    threading.Thread(target=watch, name='node-watch', daemon=True).start()


def _design_in_worker(beater: BeaterParams, feedback: FeedbackParams,
                      paced: bool = False) -> tuple[bool, Any]:
    """Run in the worker: ``(True, design)`` or ``(False, report)`` (a refusal, picklable).

    With ``paced``, in the slices the node's tokens give (:func:`_pace`).
    """
    pacer = _PACER if paced else None
    with pacer.paced() if pacer is not None else contextlib.nullcontext():
        try:
            return True, design(beater, feedback)
        except DesignRefused as err:
            return False, err.report


def _pacer_counts() -> tuple[int, int]:
    """Run in the worker: its pacer's slices and jobs run free so far (tests, benchmarks)."""
    return (0, 0) if _PACER is None else (_PACER.slices, _PACER.freed)


def _groups() -> dict[str, Any]:
    return {'beater': BeaterParams(), 'shaft': ShaftParams(), 'profile': ProfileParams(),
            'feedback': FeedbackParams(), 'learning': LearningParams(),
            'node': ControllerNodeParams()}


class BeatupControllerNode(LifecycleNode):
    """The controller node; see the module docstring.

    Parameters
    ----------
    node_name : str
        ``beatup_controller`` by default.
    **kwargs
        Passed to :class:`rclpy.lifecycle.LifecycleNode` (``context``, ``namespace``,
        ``parameter_overrides``...).

    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        kwargs.setdefault('start_parameter_services', False)  # served off the path
        super().__init__(node_name, **kwargs)
        self.controller: BeatupController | None = None
        self.rejections = RejectionCounter()
        self.commands_published = 0
        self.impacts_received = 0
        self.stale_states = 0
        self.resent_states = 0
        self.late_answers = 0
        """States answered a period or more after their stamp (late_compensation)."""
        self.missed_periods = 0
        self.resyncs = 0
        self.stale_events = 0
        self.last_metrics = None
        self.lifecycle_state = 'unconfigured'
        """Label of the lifecycle state (unconfigured, inactive, active, finalized)."""
        self._active = False
        self._shaft_speed = math.nan
        self._t0_ns: int | None = None
        self._last_state_ns: int | None = None
        self._last_torque = 0.0
        self._last_state_wall = math.nan
        self._stale = False
        self._quiet = False
        self._effort_pub = None
        self._pubs: list[Any] = []
        self._subs: list[Any] = []
        self._timer = None
        self._drain_timer = None
        self._watch = None
        self._ref_pub = None
        self._diag_pub = None
        # Changes accepted off the path, applied by the control path (append / popleft:
        # atomic, so neither thread waits for the other).
        self._changes: deque[tuple[dict[str, Any], dict[str, Any], Any]] = deque()
        self._handoff = Handoff()
        self._horizon = 0
        self._last_horizon: tuple[float, ...] = ()
        # Opt-in timing (BEATUP_TRACE, bench/loop_latency.py); nothing is wrapped when off.
        self._trace = LoopTrace.from_env(self.get_fully_qualified_name())
        # Logging from the running loop and the off-path thread: rclpy's logger inspects the
        # caller's frame at every call (0.4 ms, throttled or not; beatup_common.ros.fastlog).
        self._rt_log = FastLogger(self.get_logger())
        self._designed: tuple[Any, Any, Any] | None = None
        self.offpath: OffPath | None = None
        self._params = ParameterBinding(self, _groups(), validator=self._validate,
                                        on_change=self._on_parameters)
        self.offpath = OffPath(self, self._trace)
        self._params.pause = self.offpath.yield_to_path  # a set in steps, off the path
        p: ControllerNodeParams = self._params['node']
        self._compute = RingStats(p.timing_window)
        self._latency = RingStats(p.timing_window)
        self._log = PickLog()
        self._cmd = new_command_message()
        self._effort = Float64MultiArray(data=[0.0])
        self._ref = new_reference_message()
        if p.autostart:
            if self.trigger_configure() == _SUCCESS:
                self.trigger_activate()

    # -- parameters ---------------------------------------------------------------------

    def _check_speed(self, shaft: ShaftParams) -> float:
        """Loom speed [rad/s] a profile must be feasible at: the set one or the measured."""
        measured = self._shaft_speed
        return shaft.speed if math.isnan(measured) else max(shaft.speed, measured)

    def _validate(self, groups: dict[str, Any]) -> None:
        """Refuse a parameter set whose design or profile would be refused (no side effects).

        The feedback is designed only when the beater or feedback group differs from the one
        in force (a design takes about 5 ms of python-control), the profile checked only
        when the beater, profile or shaft group does.
        """
        beater, profile, feedback = groups['beater'], groups['profile'], groups['feedback']
        safe = groups['node'].safe_torque
        if abs(safe) > beater.torque_limit:
            raise ParameterError('safe_torque', f'|{safe!r}| N*m exceeds torque_limit '
                                 f'{beater.torque_limit!r} N*m; allowed [-torque_limit, '
                                 f'torque_limit]')
        current = getattr(self, '_params', None)
        unchanged = current is not None and (beater, feedback) == (
            current['beater'], current['feedback'])
        try:
            if not unchanged:
                # Kept for _on_parameters, so an accepted change is designed only once.
                self._designed = (beater, feedback, self._design(beater, feedback))
        except DesignRefused as err:
            raise ParameterError('feedback', str(err)) from None
        if current is not None and (beater, profile, groups['shaft']) == (
                current['beater'], current['profile'], current['shaft']):
            return  # the profile in force, checked when it was set (1 ms of Ruckig saved)
        try:
            nominal_drrd(profile, beater, self._check_speed(groups['shaft']))
        except InfeasibleProfile as err:
            raise ParameterError('profile', str(err)) from None

    def _design(self, beater: BeaterParams, feedback: FeedbackParams) -> Any:
        """Design the feedback: in the worker process when asked off the control path."""
        offpath = self.offpath
        pool = (_design_pool() if offpath is not None and offpath.in_thread()
                and self._params['node'].design_worker == 'process' else None)
        if pool is not None:
            # What follows (install, log) in an idle part of a period.
            ok, result = offpath.wait_for(pool.submit(_design_in_worker, beater, feedback,
                                                      True), pace=_pace,
                                          period=self._params['feedback'].period)
            if not ok:
                raise DesignRefused(result)
            return result
        return design(beater, feedback)

    def _start_design_worker(self, beater: BeaterParams, feedback: FeedbackParams) -> None:
        """Start the design worker now, before the loop runs, with one design to warm it.

        A worker's start (the fork, then the imports of this process's main module: rclpy,
        numpy, python-control) takes about a second of a core. Paid at the first retune, it
        ran beside the loop, and on a machine with few cores any work on another core slows
        the control path, whatever its priority (docs/realtime.md). Here it is paid while the
        node configures, at the node's priority; the worker then puts itself at SCHED_IDLE
        (its initializer), where the re-designs run.
        """
        pool = _design_pool()
        if pool is None:
            return
        t0 = time.monotonic()
        try:
            pool.submit(_design_in_worker, beater, feedback).result(timeout=_WORKER_START)
        except Exception as err:  # noqa: BLE001 - a retune then starts it, as before
            self.get_logger().warning(f'the design worker did not start in {_WORKER_START} s '
                                      f'({err!r}); the first retune will start it')
            return
        self.get_logger().debug(f'design worker ready in {time.monotonic() - t0:.2f} s')

    def _on_parameters(self, old: dict[str, Any], new: dict[str, Any]) -> None:
        """Take an accepted change: at once, or at a period boundary when set off the path."""
        cached = self._designed
        self._designed = None
        offpath = self.offpath
        if offpath is None or not offpath.in_thread():
            self._apply(old, new, cached)
            return
        self._changes.append((old, new, cached))
        offpath.call_soon(self._apply_changes, unless_running=True)
        if (self.controller is not None and new['feedback'] != old['feedback']
                and cached is not None):
            offpath.yield_to_path()  # the report's text in an idle part of its own
            self._log_report(cached[2].report, 're-designed')  # here, not on the path

    def _apply_changes(self) -> None:
        changes = self._changes
        while changes:
            self._apply(*changes.popleft(), log=False)

    def _apply(self, old: dict[str, Any], new: dict[str, Any], cached: Any,
               log: bool = True) -> None:
        """Install a validated change (no design or check repeated: it was validated whole)."""
        ctl = self.controller
        if ctl is None:
            return
        beater, feedback = new['beater'], new['feedback']
        designed = cached[2] if cached is not None and cached[:2] == (beater, feedback) else None
        beater_changed = beater != old['beater']
        feedback_changed = feedback != old['feedback']
        # Install the set that was validated as a whole (_validate designed the new beater
        # with the new feedback and checked the new profile with both): the beater without a
        # profile check of its own (the old profile may not suit the new fell), then the
        # profile, then the feedback, each with the validated design.
        if beater_changed:
            ctl.set_beater(beater, None, designed)
        if new['profile'] != old['profile']:
            ctl.set_profile(new['profile'], None)  # checked at speed by _validate
        if feedback_changed:
            report = ctl.redesign(feedback, designed)
            if log:
                self._log_report(report, 're-designed')
        if new['learning'] != old['learning']:
            ctl.set_learning(new['learning'])

    @property
    def parameters(self) -> dict[str, Any]:
        """The parameter groups in force."""
        return dict(self._params.groups)

    # -- lifecycle ----------------------------------------------------------------------

    def _reset_run(self) -> None:
        """Forget the time base and the loop bookkeeping of a previous configuration."""
        self._t0_ns = self._last_state_ns = None
        self._last_torque = 0.0
        self._shaft_speed = self._last_state_wall = math.nan
        self._stale = self._quiet = False
        self._handoff.append(_RESET_ALL)  # the log and the timing, in the off-path thread

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Design the feedback, check the profile, create the ROS interfaces."""
        self._reset_run()
        g = self._params.groups
        try:
            self.controller = BeatupController(g['beater'], g['profile'], g['feedback'],
                                               shaft_speed=self._check_speed(g['shaft']),
                                               learning=g['learning'])
        except (DesignRefused, InfeasibleProfile) as err:
            self.get_logger().error(f'configure refused: {err}')
            return _FAILURE
        self._log_report(self.controller.report, 'designed')
        p: ControllerNodeParams = g['node']
        if p.design_worker == 'process':
            self._start_design_worker(g['beater'], g['feedback'])
        self._horizon = p.command_horizon
        self._cmd = new_command_message(horizon=p.command_horizon)
        self._cmd_pub = self.create_publisher(JointState, JOINT_COMMANDS, QOS[JOINT_COMMANDS])
        self._send_command = self._cmd_pub.publish
        on_state = self._on_state
        if self._trace is not None:
            self._send_command = self._trace.wrap('command', self._send_command)
            on_state = self._trace.wrap('state', on_state)
        self._effort_pub = (self.create_publisher(
            Float64MultiArray, EFFORT_COMMANDS, QOS[EFFORT_COMMANDS])
            if p.mirror_effort_commands else None)
        self._ref_pub = self.create_publisher(JointTrajectory, REFERENCE, QOS[REFERENCE])
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, QOS[DIAGNOSTICS])
        self._pubs = [x for x in (self._cmd_pub, self._effort_pub, self._ref_pub,
                                  self._diag_pub) if x is not None]
        self._subs = [
            self.create_subscription(JointState, JOINT_STATES, on_state, CONTROL_STATE_QOS),
            self.create_subscription(Float64MultiArray, IMPACT, self._on_impact,
                                     QOS[IMPACT])]
        steady = RclpyClock(clock_type=ClockType.STEADY_TIME)
        assert self.offpath is not None
        self._timer = self.offpath.create_timer(1.0 / p.diagnostics_rate, self._on_diagnostics)
        self._drain_timer = self.offpath.create_timer(_DRAIN_PERIOD, self._drain)
        self._watch = self.create_timer(min(max(p.state_timeout / 2, 0.005), 0.5),
                                        self._on_supervise, clock=steady)
        self.lifecycle_state = 'inactive'
        return _SUCCESS

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Arm the controller: the DRRD begins with the next pick."""
        assert self.controller is not None
        self.controller.start()
        self._active = True
        self.lifecycle_state = 'active'
        self.get_logger().info('active: DRRD starts with the next pick')
        return _SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start a jerk-limited stop to rest; zero torque once at rest."""
        if self.controller is not None:
            self.controller.stop()
        self._active = False
        self.lifecycle_state = 'inactive'
        self.get_logger().info('inactive: jerk-limited stop to rest, then zero torque')
        return _SUCCESS

    def _destroy_interfaces(self) -> None:
        for sub in self._subs:
            self.destroy_subscription(sub)
        for timer in (self._timer, self._drain_timer):
            if timer is not None and self.offpath is not None:
                self.offpath.destroy_timer(timer)
        self._timer = self._drain_timer = None
        self._ref_pub = self._diag_pub = None
        for pub in self._pubs:
            self.destroy_publisher(pub)
        if self._watch is not None:
            self.destroy_timer(self._watch)
        self._subs, self._pubs, self._watch = [], [], None
        self._effort_pub = None
        self.controller = None
        self._active = False

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy what configure made."""
        self._destroy_interfaces()
        self.lifecycle_state = 'unconfigured'
        return _SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Destroy what configure made."""
        self._destroy_interfaces()
        self.lifecycle_state = 'finalized'
        return _SUCCESS

    def destroy_node(self) -> None:
        """Stop the off-path thread, then destroy the node."""
        offpath = self.offpath
        if offpath is not None:
            self._timer = self._drain_timer = None
            self._ref_pub = self._diag_pub = None
            offpath.close()
            self.offpath = None
        super().destroy_node()

    # -- the control loop ---------------------------------------------------------------

    def _on_state(self, msg: JointState) -> None:
        t_in = time.perf_counter()
        ctl = self.controller
        if ctl is None:
            return
        if self._changes:
            self._apply_changes()  # a change set off the path, at this period boundary
        p: ControllerNodeParams = self._params['node']
        clock = self.get_clock()
        now_ns = clock.now().nanoseconds
        timeout_ns = round(p.state_timeout * 1e9)
        last = self._last_state_ns
        # After state_timeout without a state an earlier stamp is a new time line (a restarted
        # loom), not an old message.
        state = decode_state(msg, now_ns=now_ns, max_age_ns=timeout_ns,
                             max_ahead_ns=timeout_ns,
                             not_before_ns=None if self._quiet else last,
                             max_position=p.plausible_position,
                             max_velocity=p.plausible_velocity)
        if isinstance(state, Rejection):
            self.rejections.add(state)
            self._rt_log.warning(f'state refused: {state}', 1.0)
            if state.reason == STALE:
                # Answer a stale state with the safe torque, so the drive is never left
                # holding an old command.
                self._stale = True
                self.stale_states += 1
                self._publish_command(msg.header.stamp, p.safe_torque)
            return
        stamp_ns = state.stamp_ns
        if stamp_ns == last:
            # The state answered last, sent again (lockstep resend): answer it again with the
            # same command; the controller must see each state once.
            self.resent_states += 1
            self._publish_command(msg.header.stamp, self._last_torque, self._last_horizon)
            return
        self._stale = self._quiet = False
        if last is not None:
            gap = stamp_ns - last
            period_ns = 1e9 / ctl.feedback.control_rate
            if gap < 0 or gap > p.resync_gap * 1e9:
                self._resync(last, stamp_ns)
            elif gap > 1.5 * period_ns:
                missed = round(gap / period_ns) - 1
                self.missed_periods += missed
                ctl.skip(missed)
        if self._t0_ns is None:
            self._t0_ns = stamp_ns
        self._last_state_ns = stamp_ns
        self._last_state_wall = time.monotonic()
        self._shaft_speed = state.shaft_velocity
        t = (stamp_ns - self._t0_ns) / 1e9
        cmd = ctl.update(t, state.beater_position, state.beater_velocity,
                         state.shaft_position, state.shaft_velocity, state.beater_effort)
        late = 0
        if self._horizon and p.late_compensation and not clock.ros_time_is_active:
            # Periods past the one this command is for: the loom starts it from that entry
            # (the clock read at the callback's start, moved on by the time spent since).
            now = now_ns + (time.perf_counter() - t_in) * 1e9
            late = int((now - stamp_ns) * 1e-9 * ctl.feedback.control_rate)
        horizon = ctl.forecast(self._horizon, late=late) if self._horizon else ()
        self.late_answers += late > 0
        self._last_torque = cmd.torque
        self._last_horizon = horizon
        # Everything else off the path: reference, per-pick log, timing (RealtimePublisher).
        self._handoff.append((stamp_ns, t, state.beater_position, state.beater_velocity,
                              state.shaft_position, cmd, t_in, time.perf_counter(),
                              0 if clock.ros_time_is_active else time.time_ns()))
        self._publish_command(msg.header.stamp, cmd.torque, horizon)

    def _drain(self) -> None:
        """Off the path: publish the references, keep the log and the timing statistics."""
        items = self._handoff.drain()
        if not items:
            return
        p: ControllerNodeParams = self._params['node']
        pub = self._ref_pub if p.publish_reference else None
        ref, stamp = self._ref, self._ref.header.stamp
        # A backlog (the thread was serving a retune) in steps: 1.5-2 ms at once held the
        # interpreter past a period. Not with sim time: there the loom waits for each
        # command, no period has a deadline, and a lockstep loop outruns a stepped drain.
        offpath = None if self.get_clock().ros_time_is_active else self.offpath
        for i, item in enumerate(items):
            if i and not i % _DRAIN_STEP and offpath is not None:
                offpath.yield_to_path()
            if isinstance(item, str):
                if item == _RESET_ALL:
                    self._compute = RingStats(p.timing_window)
                    self._latency = RingStats(p.timing_window)
                self._log = PickLog()
                self.last_metrics = None if item == _RESET_ALL else self.last_metrics
                continue
            if isinstance(item, tuple) and len(item) == 1:
                self._log.add_impact(item[0])
                continue
            stamp_ns, t, theta, omega, shaft, cmd, t_in, t_out, wall_ns = item
            if pub is not None:
                ns_to_stamp(stamp_ns, stamp)
                try:
                    pub.publish(fill_reference(ref, stamp, cmd.reference, cmd.nominal))
                except Exception:  # noqa: BLE001 - destroyed by a cleanup meanwhile
                    pub = None
            if cmd.flags & _RUNNING:
                self._log.append(t, theta, omega, cmd.nominal.position, cmd.nominal.velocity,
                                 cmd.torque, shaft)
            self._compute.add((t_out - t_in) * 1e6)
            if wall_ns:
                self._latency.add((wall_ns - stamp_ns) * 1e-3)

    def _resync(self, last_ns: int, stamp_ns: int) -> None:
        """Restart the controller on a new time line, with a new time base."""
        assert self.controller is not None
        self.resyncs += 1
        jump = f'new time line: state stamped {stamp_ns * 1e-9:.6f} s after {last_ns * 1e-9:.6f} s'
        if self.controller.restart():
            self._rt_log.warning(f'{jump}; controller restarted, DRRD from the next pick')
        else:
            # Not active (or stopping): nothing restarts; the time base is all that changes.
            self._rt_log.debug(f'{jump}; new time base ({self.lifecycle_state}, no DRRD)')
        self._t0_ns = None
        self._handoff.append(_RESET_LOG)

    def _on_supervise(self) -> None:
        """Mark the state stale when none was accepted for state_timeout (steady clock).

        With sim time a pause is no fault: the flag only lets the next state start a new
        time line (a restarted lockstep loom); nothing is counted, logged or published.
        """
        if self._changes:
            self._apply_changes()  # one accepted while the loop stopped (no period took it)
        if self._watch is None or self.controller is None or self._quiet:
            return
        p: ControllerNodeParams = self._params['node']
        last = self._last_state_wall
        if math.isnan(last) or time.monotonic() - last <= p.state_timeout:
            return
        self._quiet = True
        if self._use_sim_time():
            return  # sim time may pause: only the next stamp may start a new time line
        self._stale = True
        self.stale_events += 1
        self.get_logger().error(
            f'no joint_states for {time.monotonic() - last:.3f} s > state_timeout '
            f'{p.state_timeout:g} s: state stale, holding safe torque {p.safe_torque:g} N*m')
        self._publish_command(self.get_clock().now().to_msg(), p.safe_torque)

    def _use_sim_time(self) -> bool:
        return bool(self.get_parameter('use_sim_time').value)

    def _publish_command(self, stamp: Any, torque: float,
                         horizon: tuple[float, ...] | None = None) -> None:
        """Publish one command; its forecast entries are ``horizon`` (the torque if None)."""
        cmd = self._cmd
        cmd.header.stamp = stamp
        if self._horizon:
            # A safe or stale answer forecasts its own torque: the drive holds it.
            cmd.effort = [torque, *(horizon if horizon else (torque,) * self._horizon)]
        else:
            cmd.effort[0] = torque
        self._send_command(cmd)
        if self._effort_pub is not None:
            self._effort.data[0] = torque
            self._effort_pub.publish(self._effort)
        self.commands_published += 1
        offpath = self.offpath
        if offpath is not None:
            offpath.gate.period_done()  # the off-path work may run now, until the next state

    def _on_impact(self, msg: Float64MultiArray) -> None:
        ctl = self.controller
        if ctl is None:
            return
        try:
            record = decode_impact(msg)
        except ValueError as err:
            self.rejections.add(Rejection('malformed_impact', str(err)))
            return
        self.impacts_received += 1
        if self._t0_ns is None:
            return  # before the first state: no time base yet, nothing to re-plan
        record = record._replace(time=record.time - self._t0_ns / 1e9)
        ctl.on_impact(record)
        self._handoff.append((record,))

    # -- diagnostics --------------------------------------------------------------------

    def _log_report(self, report: Any, what: str) -> None:
        text = ', '.join(f'{k} {v}' for k, v in report.summary().items())
        self._rt_log.info(f'feedback {what}: {text}')

    def diagnostics(self) -> Any:
        """Return the node's DiagnosticStatus: level, design report, metrics, timing."""
        return self._status(*self._diagnostic_values())

    def _status(self, level: str, message: str, values: dict[str, Any]) -> Any:
        return diagnostic_status(self.get_fully_qualified_name(), level, message, values,
                                 hardware_id=_HARDWARE_ID)

    def _diagnostic_values(self) -> tuple[str, str, dict[str, Any]]:
        ctl = self.controller
        p: ControllerNodeParams = self._params['node']
        values: dict[str, Any] = {'lifecycle': self.lifecycle_state}
        level, message = 'OK', 'controlling'
        age = time.monotonic() - self._last_state_wall
        if ctl is None:
            level, message = 'WARN', 'not configured'
        elif self._stale and not self._use_sim_time():
            level, message = 'ERROR', 'state stale: holding safe torque'
        elif not math.isnan(age) and age > max(p.state_timeout, 1.0):
            # With sim time a quiet loom may just be paused: a warning, not an error.
            level, message = ('WARN', f'no joint_states for {age:.2f} s (sim time: the loom '
                              f'is paused or gone)') if self._use_sim_time() else (
                'ERROR', f'no joint_states for {age:.2f} s')
        elif math.isnan(age):
            level, message = 'WARN', 'waiting for joint_states'
        elif not self._active:
            level, message = 'OK', f'inactive ({ctl.state})'
        if ctl is not None:
            values['state'] = ctl.state
            values['mode'] = ctl.feedback.mode
            values['beat_up_velocity [rad/s]'] = ctl.profile.beat_up_velocity
            values['learning'] = str(ctl.learning.learning)
            J, c, K = ctl.model
            values.update({'model inertia [kg*m^2]': J, 'model damping [N*m*s/rad]': c,
                           'model stiffness [N*m/rad]': K})
            if ctl.learner is not None:
                values.update(ctl.learner.summary())
            values['process noise [N*m]'] = ctl.process_noise
            values.update(ctl.report.summary())
            values.update({f'count_{k}': v for k, v in ctl.counters.items()})
        self._take_metrics()
        last = self.last_metrics
        if last is not None and len(last):
            values.update({
                'pick': int(last.pick[-1]),
                'impact_velocity [rad/s]': float(last.impact_velocity[-1]),
                'peak_post_impact_error [rad/s]': float(last.peak_error[-1]),
                'settling_time [s]': float(last.settling_time[-1]),
                'secondary_impacts': int(last.secondary_impacts[-1]),
                'tracking_rms [rad]': float(last.tracking_rms[-1]),
                'torque_peak [N*m]': float(last.torque_peak[-1]),
            })
        c50, c99 = self._compute.percentiles(50, 99)
        l50, l99 = self._latency.percentiles(50, 99)
        values.update({
            'picks_measured': self._log.picks_done,
            'commands_published': self.commands_published,
            'impacts_received': self.impacts_received,
            'stale_states': self.stale_states,
            'resent_states': self.resent_states,
            'late_answers': self.late_answers,
            'missed_periods': self.missed_periods,
            'resyncs': self.resyncs,
            'stale_events': self.stale_events,
            'compute_p50 [us]': c50,
            'compute_p99 [us]': c99,
            'latency_p50 [us]': l50,
            'latency_p99 [us]': l99,
        })
        values.update(self.rejections.key_values())
        if level == 'OK' and self.rejections.total:
            values['last_rejection'] = str(self.rejections.last)
        return level, message, values

    def _take_metrics(self) -> None:
        """Compute the metrics of the picks completed since the last call: ``last_metrics``.

        Off the path one pick at a time (about 0.2 ms each), with a yield to the control
        path between two.
        """
        parts = []
        offpath = self.offpath
        while (m := self._log.completed(max_picks=1)) is not None:
            if len(m):
                parts.append(m)
            if offpath is not None:
                offpath.yield_to_path()
        if parts:
            self.last_metrics = concat(parts)

    def _on_diagnostics(self) -> None:
        """Off the path: compose and publish the status, in idle parts of periods."""
        pub, offpath = self._diag_pub, self.offpath
        if self._timer is None or pub is None or offpath is None:
            return  # a tick queued before cleanup destroyed the timer
        start = time.monotonic_ns()
        self._drain()  # the log and timing up to now
        offpath.yield_to_path()
        try:
            composed = self._diagnostic_values()
        except RuntimeError:  # a dict resized by the control path meanwhile: next tick
            return
        offpath.yield_to_path()
        array = DiagnosticArray(status=[self._status(*composed)])
        array.header.stamp = self.get_clock().now().to_msg()
        offpath.yield_to_path()  # the message's conversion in an idle part of its own
        try:
            pub.publish(array)
        except Exception:  # noqa: BLE001 - destroyed by a cleanup meanwhile
            return
        if self._trace is not None:  # (the tick's work, from its start to the publish)
            self._trace.record('diagnostics', 0, start, time.monotonic_ns())


def main(args: list[str] | None = None) -> int:
    """Run the controller until Ctrl-C (``ros2 run beatup beatup_controller``)."""
    return run_node(BeatupControllerNode, args, name=NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
