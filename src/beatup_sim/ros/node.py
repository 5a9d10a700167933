"""The simulated loom: ``ros2 run beatup loom_sim``.

:class:`LoomSimNode` is a translator around :class:`beatup_sim.model.LoomModel`: it decodes
``joint_commands`` (:mod:`beatup_common.ros.messages`), steps the model, and publishes
``joint_states``, ``beater/impact``, ``/diagnostics`` and, in lockstep, ``/clock``
(names and QoS from :mod:`beatup_common.interfaces`, timing as in docs/CONTRACT.md). No physics
is computed here.

Two clock modes (parameter ``mode``):

``realtime``
    A steady-clock timer at ``state_rate`` advances the model by every control period that
    is due (``sim_rate / state_rate`` model steps each), publishing each state. When the
    loom is late by more than ``max_catch_up`` periods (a stall of the process), the whole
    elapsed time is still integrated, period by period, with what the drive applies, and
    only the state where the loom really is now is published: the stamps jump, the physics
    does not stand still (the unpublished states are counted as ``skipped_periods``, the
    stall as an overrun). ``header.stamp`` = start stamp (node clock) + k T, the base moved
    with the node clock when that moves against the steady clock (``clock_steps``). The
    torque over the period that starts at state s is taken from the latest good command
    received by the end of the period before (one-period delay): its own torque when it
    answers state s - 1; when it answers an earlier state L (the next commands are late
    or lost), its forecast entry ``s - 1 - L`` (``beater_joint/+i``, docs/CONTRACT.md),
    past its forecast the last entry; or the drive's brake while the watchdog is tripped:
    before the first command, and while the last good command is older than the state
    being produced by more than ``command_timeout`` and than its forecast covers. The brake
    is ``safe_torque - safe_damping θ'`` clipped to the torque limit, recomputed at every
    model step (:func:`beatup_sim.faults.brake_torque`).
``lockstep``
    State k is published with ``/clock`` = k T (sim time from 0); the node then waits for
    the command stamped k and steps k -> k+1 with the command answering state k-1 (for
    k = 0, ``safe_torque``), keeping command k for the next period. Nothing steps while
    it waits; the awaited state is published again every ``lockstep_resend`` seconds, and
    ``/diagnostics`` says that it waits.

The control path (the timer tick in realtime, the command callback in lockstep) does only
the period's work: step the model, publish the state and the impacts, take the commands.
Diagnostics composition and the parameter services run in the node's off-path thread
(:class:`beatup_common.ros.offpath.OffPath`); an accepted parameter change is applied by
the node's executor between two callbacks, at a period boundary.

Fault injection: ``drop_states`` > 0 leaves that share of the ``joint_states`` messages
unpublished (seeded, :class:`beatup_sim.faults.DropInjector`; the first state is always sent).
In realtime the period then passes with the command held; in lockstep the loom steps past
a dropped state at once with the command held, which is what the realtime loom does at the
deadline, so a lockstep run with losses is deterministic. ``drop_commands`` > 0 loses runs
of that many consecutive commands, one run every ``drop_commands_every`` periods
(:class:`beatup_sim.faults.GapInjector`, counted as ``commands_dropped``): the drive goes on
with what it holds, as with a late command; in lockstep the lost command is awaited as usual
and then ignored, so such a run equals ``beatup_control.offline.run(lose=...)``.

Live parameters (loom speed, fell position, impact law, encoder, noise) take effect at the
start of the next pick (:meth:`LoomModel.schedule`), with no jump in θ or θ'; the watchdog's
``command_timeout`` and ``safe_torque`` take effect at once.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
import dataclasses
import sys
import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.clock import Clock as RclpyClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from beatup_common.interfaces import (
    CLOCK,
    DIAGNOSTICS,
    IMPACT,
    JOINT_COMMANDS,
    JOINT_STATES,
    QOS,
    encode_impact,
)
from beatup_common.ros.executors import run_node
from beatup_common.ros.fastlog import FastLogger
from beatup_common.ros.messages import (
    Command,
    Rejection,
    RejectionCounter,
    Watchdog,
    check_stamp,
    decode_command,
    diagnostic_status,
    fill_state,
    new_state_message,
    ns_to_stamp,
)
from beatup_common.ros.offpath import OffPath
from beatup_common.ros.params import ParameterBinding
from beatup_common.ros.trace import LoopTrace
from beatup_common.stamps import ClockFollower
from beatup_sim.faults import DropInjector, GapInjector, brake_torque, hold_limit
from beatup_sim.model import BeaterParams, ImpactRecord, LoomModel, ShaftParams
from beatup_sim.ros.node_params import LoomNodeParams, check_groups, offset_ns, period_ns
from beatup_sim.sensor import Sensor

__all__ = ['LoomSimNode', 'main', 'NODE_NAME']

NODE_NAME = 'loom_sim'
#: Below this window real-time factor, realtime mode reports WARN.
RTF_WARN = 0.9
_HARDWARE_ID = 'beatup loom_sim'
#: Realtime: ticks between two looks at the node clock against the steady clock.
_CLOCK_CHECK_TICKS = 100


class LoomSimNode(Node):
    """The simulated loom node (see the module docstring for the timing).

    Parameters
    ----------
    node_name : str
        Node name, ``loom_sim`` by default.
    qos : mapping, optional
        Topic name to QoS profile, replacing entries of :data:`beatup_common.interfaces.QOS`
        (the contract's profiles) for tests or other mains.
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context``, ``namespace``,
        ``parameter_overrides``, ``cli_args``...).

    """

    def __init__(self, node_name: str = NODE_NAME, *,
                 qos: Mapping[str, QoSProfile] | None = None, **kwargs: Any) -> None:
        kwargs.setdefault('start_parameter_services', False)  # served off the path
        super().__init__(node_name, **kwargs)
        # Logging from the running loop: rclpy's logger inspects the caller's frame at every
        # call (0.4 ms, throttled or not; beatup_common.ros.fastlog).
        self._rt_log = FastLogger(self.get_logger())
        profiles = {**QOS, **(qos or {})}
        self._params = ParameterBinding(
            self, {'beater': BeaterParams(), 'shaft': ShaftParams(), 'node': LoomNodeParams()},
            validator=check_groups, on_change=self._on_parameters)
        p: LoomNodeParams = self._params['node']
        self.mode = p.mode
        self._lockstep = p.mode == 'lockstep'
        self._substeps = p.substeps
        self._period = period_ns(p.state_rate)  # control period T [ns], exact
        self._model = LoomModel(self._params['beater'], self._params['shaft'], 1.0 / p.sim_rate)
        self._sensor = Sensor(p.encoder_counts, p.velocity_noise, p.seed)
        self._pending_sensor: tuple[int, float] | None = None
        self._safe_torque = p.safe_torque
        self._safe_damping = p.safe_damping
        self._drop = DropInjector(p.drop_states, p.drop_seed) if p.drop_states > 0 else None
        self.states_dropped = 0
        self._gaps = (GapInjector(p.drop_commands, p.drop_commands_every)
                      if p.drop_commands > 0 else None)
        self.commands_dropped = 0
        self.forecast_periods = 0
        self._max_command = p.max_command
        self._max_catch_up = p.max_catch_up
        self._start_on_command = p.start_on_command

        # Control-period bookkeeping: k counts stepped periods; j indexes the stamp
        # timeline (j = k + periods skipped after overruns; always j = k in lockstep).
        self._k = 0
        self._j = 0
        self._held_for_good = False
        self._stamp_base_ns = 0 if self._lockstep else self.get_clock().now().nanoseconds
        self._wall_base_ns = time.monotonic_ns()
        self._held = p.safe_torque  # lockstep: torque before the first command
        self._held_cmd: Command | None = None  # command in force for the next period
        self._hold = hold_limit(round(p.command_timeout * 1e9), round(float(self._period)))
        self._latest: Command | None = None  # realtime: latest good command
        self._previous_ns: int | None = None  # lockstep: stamp of the state stepped last
        self.state_stamp_ns = self._stamp_ns()
        self._last_step_wall_ns = self._wall_base_ns
        self._last_command_wall_ns: int | None = None

        self.watchdog = Watchdog(round(p.command_timeout * 1e9))
        self.rejections = RejectionCounter()
        self.commands_accepted = 0
        self.commands_clamped = 0
        self.impacts_published = 0
        self.overruns = 0
        self.skipped_periods = 0
        self._clock_check = 0  # ticks since the last look at the node clock
        self._clock_follower = ClockFollower(self._stamp_base_ns - self._wall_base_ns)
        self.real_time_factor = float('nan')
        self._rtf_mark = (self._wall_base_ns, 0)
        self._reported_rejections = 0

        # Messages reused on the hot path.
        self._state_msg = new_state_message()
        self._clock_msg = Clock()
        self._impact_msg = encode_impact(ImpactRecord(0.0, 0, 0.0, 0.0, 0.0, 0.0))

        self.state_publisher = self.create_publisher(
            JointState, JOINT_STATES, profiles[JOINT_STATES])
        self.impact_publisher = self.create_publisher(
            type(self._impact_msg), IMPACT, profiles[IMPACT])
        self.diagnostics_publisher = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS, profiles[DIAGNOSTICS])
        self.clock_publisher = (
            self.create_publisher(Clock, CLOCK, profiles[CLOCK]) if self._lockstep else None)
        # Opt-in timing (BEATUP_TRACE, bench/loop_latency.py): state sends and command
        # arrivals kept in preallocated arrays; nothing is wrapped when it is off.
        self._trace = LoopTrace.from_env(self.get_fully_qualified_name())
        self._send_state = self.state_publisher.publish
        on_command = self._on_command
        if self._trace is not None:
            self._trace.meta.update(stamp_base_ns=self._stamp_base_ns,
                                    wall_base_ns=self._wall_base_ns)
            self._send_state = self._trace.wrap('state', self._send_state)
            on_command = self._trace.wrap('command', on_command)
        self.command_subscription = self.create_subscription(
            JointState, JOINT_COMMANDS, on_command, profiles[JOINT_COMMANDS])
        steady = RclpyClock(clock_type=ClockType.STEADY_TIME)
        # Changes accepted off the path, applied by the control path (append / popleft:
        # atomic, so neither thread waits for the other).
        self._changes: deque[tuple[dict[str, Any], dict[str, Any]]] = deque()
        self.offpath = OffPath(self, self._trace)
        self._params.pause = self.offpath.yield_to_path  # a set in steps, off the path
        # The end of each period's work: the off-path thread's diagnostics and parameter
        # services run then, in the idle part of the period.
        self._period_done = self.offpath.gate.period_done
        self._diagnostics_timer = self.offpath.create_timer(
            1.0 / p.diagnostics_rate, self._on_diagnostics)
        if self._lockstep:
            self._resend_timer = self.create_timer(
                p.lockstep_resend, self._on_resend, clock=steady)
            self._resend_mark = -1
        else:
            self._tick_timer = self.create_timer(1.0 / p.state_rate, self._on_tick, clock=steady)
        self._publish_state()
        self.get_logger().info(
            f'{p.mode}: state {p.state_rate:g} Hz, model {p.sim_rate:g} Hz '
            f'({self._substeps} step(s) a period), {self._params["shaft"].picks_per_minute:g} '
            f'ppm, command_timeout {p.command_timeout:g} s')

    # -- read-only views for tools and tests ----------------------------------------------

    @property
    def model(self) -> LoomModel:
        """The model being stepped (read it, do not step it)."""
        return self._model

    @property
    def step_index(self) -> int:
        """Control periods stepped so far (k of the last published state)."""
        return self._k

    @property
    def parameters(self) -> dict[str, Any]:
        """The parameter groups in force (``beater``, ``shaft``, ``node``)."""
        return dict(self._params.groups)

    def hold(self) -> None:
        """Stop stepping for good (the model keeps its state): a run ends at this period.

        Commands are still received (and counted) but never applied; no state is published
        any more. Used by ``beatup_demo`` to end a run on an exact pick and let the recorder
        drain a quiet graph.
        """
        self._held_for_good = True

    def destroy_node(self) -> None:
        """Stop the off-path thread, then destroy the node."""
        offpath = getattr(self, 'offpath', None)
        if offpath is not None:
            offpath.close()
            self.offpath = None
        super().destroy_node()

    # -- stepping -------------------------------------------------------------------------

    def _stamp_ns(self) -> int:
        """Stamp of the current state: base + j T, rounded to whole ns."""
        return self._stamp_base_ns + offset_ns(self._j, self._period)

    def _advance(self, torque: float, brake: bool = False) -> None:
        """Step the model over one control period with ``torque`` held (or the brake)."""
        model = self._model
        pick = model.shaft.pick
        for _ in range(self._substeps):
            if brake:
                torque = brake_torque(model.omega, self._safe_torque, self._safe_damping,
                                      model.beater.torque_limit)
            impacts = model.step(torque)
            if impacts:
                for record in impacts:
                    self._publish_impact(record)
        self._k += 1
        self._j += 1
        if self._pending_sensor is not None and model.shaft.pick != pick:
            self._sensor.configure(*self._pending_sensor)
            self._pending_sensor = None

    def _drive(self, start_ns: int) -> float:
        """Torque over the period starting at the state stamped ``start_ns`` (not tripped).

        The held command's own torque when it answers the state before; its forecast entry
        for the period when it answers an earlier one; past its forecast, the last entry.
        """
        cmd = self._held_cmd
        if cmd is None:
            return self._safe_torque
        horizon = cmd.horizon
        if not horizon:
            return cmd.torque
        offset = round((start_ns - cmd.stamp_ns) / self._period) - 1
        if offset <= 0:
            return cmd.torque
        self.forecast_periods += 1
        return horizon[offset - 1] if offset <= len(horizon) else horizon[-1]

    def _publish_state(self) -> bool:
        """Publish the state (and /clock); False when drop_states dropped it."""
        stamp = self._stamp_ns()
        self.state_stamp_ns = stamp
        if self._drop is not None and self._k > 0 and self._drop():
            self.states_dropped += 1
            return False
        model, sensor = self._model, self._sensor
        if self.clock_publisher is not None:
            ns_to_stamp(stamp, self._clock_msg.clock)
            self.clock_publisher.publish(self._clock_msg)
        fill_state(self._state_msg, stamp, sensor.position(model.theta),
                   sensor.velocity(model.omega), model.applied_torque, model.shaft.angle,
                   model.shaft.speed)
        self._send_state(self._state_msg)
        return True

    def _publish_impact(self, record: ImpactRecord) -> None:
        # Realtime: the start stamp, plus the periods skipped after overruns.
        offset = self._stamp_base_ns + offset_ns(self._j - self._k, self._period)
        encode_impact(record, self._impact_msg, time_offset=offset * 1e-9)
        self.impact_publisher.publish(self._impact_msg)
        self.impacts_published += 1

    def _on_tick(self) -> None:
        """Realtime: step every control period that is due on the steady clock."""
        if self._held_for_good:
            return
        if self._changes:
            self._apply_changes()
        elapsed = time.monotonic_ns() - self._wall_base_ns
        due = elapsed * self._period.denominator // self._period.numerator
        lag = due - self._j
        if lag <= 0:
            return
        if self._start_on_command and not self.watchdog.fed:
            # Not yet enabled: the loom stands still; time passes, no step (nor watchdog).
            self._j += lag
            self._publish_state()
            self._last_step_wall_ns = time.monotonic_ns()
            self._period_done()
            return
        if self._k == 0 and lag > 1:
            # First tick: the executor started spinning after construction. Start the
            # timeline now instead of catching up on periods no one was spinning for.
            self._j += lag - 1
            lag = 1
        quiet = 0
        if lag > self._max_catch_up:
            # A stall: the beater kept moving. Integrate every period, publish the last.
            self.overruns += 1
            quiet = lag - 1
            self.skipped_periods += quiet
        watchdog = self.watchdog
        for n in range(lag):
            start_ns = self._stamp_ns()
            now = self._stamp_base_ns + offset_ns(self._j + 1, self._period)
            if watchdog.update(now):
                self._advance(self._safe_torque, brake=True)
            else:
                self._advance(self._drive(start_ns))
            if n >= quiet:
                self._publish_state()
            else:
                self.state_stamp_ns = self._stamp_ns()
            self._held_cmd = self._latest
        self._last_step_wall_ns = time.monotonic_ns()
        self._clock_check += 1
        if self._clock_check >= _CLOCK_CHECK_TICKS:
            self._clock_check = 0
            before = time.monotonic_ns()
            clock_ns = self.get_clock().now().nanoseconds
            self._follow_clock(clock_ns, before, time.monotonic_ns())
        self._period_done()

    @property
    def clock_steps(self) -> int:
        """Steps of the node clock against the steady clock the stamps followed so far."""
        return self._clock_follower.steps

    def _follow_clock(self, clock_ns: int, before_ns: int, after_ns: int) -> int:
        """Keep the stamps on the node clock when it moves against the steady clock [ns].

        ``clock_ns`` is the node clock read between the steady-clock reads ``before_ns`` and
        ``after_ns``. The stamp base moves by what :class:`ClockFollower` finds: a few
        tenths of a millisecond at a time as the clocks drift apart, or at once after a step
        of the clock (counted in ``clock_steps``, logged). Returns the move [ns].
        """
        moved = self._clock_follower.move(clock_ns, before_ns, after_ns)
        if moved == 0:
            return 0
        self._stamp_base_ns += moved
        # What was stamped on the old base moves with it: the drive's commands keep their
        # place in the period sequence (and their forecast entries), the watchdog its age.
        for name in ('_held_cmd', '_latest'):
            cmd = getattr(self, name)
            if cmd is not None:
                setattr(self, name, cmd._replace(stamp_ns=cmd.stamp_ns + moved))
        if self.watchdog.last_ns is not None:
            self.watchdog.last_ns += moved
        if self._clock_follower.is_step(moved):
            self._rt_log.warning(f'realtime: the node clock moved {moved / 1e6:+.3f} ms against '
                                 f'the steady clock; the stamps follow it', 1.0)
        return moved

    def _on_command(self, msg: JointState) -> None:
        if self._held_for_good:
            return
        if self._lockstep:
            result = decode_command(
                msg, torque_limit=self._model.beater.torque_limit, max_effort=self._max_command,
                awaited_ns=self.state_stamp_ns, previous_ns=self._previous_ns)
        else:
            result = decode_command(
                msg, torque_limit=self._model.beater.torque_limit, max_effort=self._max_command,
                now_ns=self.state_stamp_ns, max_age_ns=None,
                max_ahead_ns=0, not_before_ns=self.watchdog.last_ns)
            if not isinstance(result, Rejection):
                # Stale when older than command_timeout and than its forecast covers: a late
                # command with a forecast is still applied from the entry of the period.
                covered = round((len(result.horizon) + 2) * self._period)
                limit = self.watchdog.timeout_ns if not result.horizon else max(
                    self.watchdog.timeout_ns, covered)
                result = check_stamp(result.stamp_ns, self.state_stamp_ns,
                                     max_age_ns=limit) or result
        if isinstance(result, Rejection):
            self.rejections.add(result)
            self._rt_log.warning(f'command refused: {result}', 1.0)
            return
        gaps = self._gaps
        if gaps is not None and gaps(round((result.stamp_ns - self._stamp_base_ns)
                                           / self._period)):
            self.commands_dropped += 1  # fault injection: as if it never arrived
            if not self._lockstep:
                return
            result = None
        else:
            self.commands_accepted += 1
            self.commands_clamped += result.clamped
            covered = round((len(result.horizon) + 2) * self._period)
            self.watchdog.feed(result.stamp_ns, covered if result.horizon else 0)
        self._last_command_wall_ns = time.monotonic_ns()
        if not self._lockstep:
            self._latest = result
            return
        # Lockstep: step k -> k+1 with the command answering k-1; keep this one for next.
        if self._changes:
            self._apply_changes()
        self._previous_ns = self.state_stamp_ns
        if result is not None:
            self.watchdog.update(result.stamp_ns)
        self._step_lockstep()
        if result is not None:
            self._held_cmd = result
        while not self._publish_state():
            # A dropped state gets no answer: its period passes with the command held.
            self._step_lockstep()
        self._last_step_wall_ns = self._last_command_wall_ns
        self._period_done()

    def _step_lockstep(self) -> None:
        """Lockstep: step one period with what the drive holds (or its brake)."""
        cmd = self._held_cmd
        if cmd is None:
            self._advance(self._held)
            return
        start_ns = self.state_stamp_ns
        offset = round((start_ns - cmd.stamp_ns) / self._period) - 1
        # The realtime watchdog's rule, for a command with a forecast or under drop_commands
        # (a plain command is held over dropped states, as the lockstep loom always did).
        if ((cmd.horizon or self._gaps is not None)
                and offset > max(len(cmd.horizon), self._hold)):
            self._advance(self._safe_torque, brake=True)
        else:
            self._advance(self._drive(start_ns))

    def _on_resend(self) -> None:
        """Lockstep: publish the awaited state again when nothing stepped for a while."""
        if self._held_for_good:
            return
        if self._changes:
            self._apply_changes()  # one accepted while nothing stepped
        if self._k == self._resend_mark:
            if self.clock_publisher is not None:
                self.clock_publisher.publish(self._clock_msg)
            self.state_publisher.publish(self._state_msg)  # same values: no new noise draw
        self._resend_mark = self._k

    # -- parameters -----------------------------------------------------------------------

    def _on_parameters(self, old: dict[str, Any], new: dict[str, Any]) -> None:
        """Take an accepted change: applied now, or at the next period when set off the path.

        A change through the parameter services (the off-path thread) is queued and applied
        by the control path at its next period (or by the node's executor between two
        callbacks, when no period comes), so that it never lands inside a period; a change
        made from the thread that spins the node applies at once.
        """
        offpath = getattr(self, 'offpath', None)
        if offpath is None or not offpath.in_thread():
            self._apply(old, new)
            return
        self._changes.append((old, new))
        offpath.call_soon(self._apply_changes, unless_running=True)

    def _apply_changes(self) -> None:
        changes = self._changes
        while changes:
            self._apply(*changes.popleft())

    def _apply(self, old: dict[str, Any], new: dict[str, Any]) -> None:
        """Apply an accepted change: physics and sensor at the next pick, watchdog at once."""
        beater = new['beater'] if new['beater'] != old['beater'] else None
        shaft = new['shaft'] if new['shaft'] != old['shaft'] else None
        if beater is not None or shaft is not None:
            self._model.schedule(beater=beater, shaft=shaft)
        p: LoomNodeParams = new['node']
        q: LoomNodeParams = old['node']
        if (p.encoder_counts, p.velocity_noise) != (q.encoder_counts, q.velocity_noise):
            self._pending_sensor = (p.encoder_counts, p.velocity_noise)
        self.watchdog.timeout_ns = round(p.command_timeout * 1e9)
        self._hold = hold_limit(self.watchdog.timeout_ns, round(float(self._period)))
        self._safe_torque = p.safe_torque
        self._safe_damping = p.safe_damping
        if (p.drop_states, p.drop_seed) != (q.drop_states, q.drop_seed):
            self._drop = (DropInjector(p.drop_states, p.drop_seed) if p.drop_states > 0
                          else None)
        if (p.drop_commands, p.drop_commands_every) != (q.drop_commands,
                                                         q.drop_commands_every):
            self._gaps = (GapInjector(p.drop_commands, p.drop_commands_every)
                          if p.drop_commands > 0 else None)
        if not self.watchdog.fed and self._k == 0:
            self._held = p.safe_torque
        changed = [f.name for g in new for f in dataclasses.fields(new[g])
                   if getattr(new[g], f.name) != getattr(old[g], f.name)]
        self._rt_log.info(f'parameters changed: {", ".join(changed)}')

    # -- diagnostics ----------------------------------------------------------------------

    def diagnostics(self) -> DiagnosticStatus:
        """Return the node's current DiagnosticStatus (what ``/diagnostics`` carries)."""
        p: LoomNodeParams = self._params['node']
        model = self._model
        wall = time.monotonic_ns()
        wd = self.watchdog
        values: dict[str, Any] = {'mode': self.mode}
        if self._lockstep:
            age = None if self._last_command_wall_ns is None else (
                (wall - self._last_command_wall_ns) * 1e-9)
        else:
            age_ns = wd.age_ns(self.state_stamp_ns)
            age = None if age_ns is None else age_ns * 1e-9
        waited = (wall - self._last_step_wall_ns) * 1e-9
        waiting = self._lockstep and waited > p.command_timeout
        new_rejections = self.rejections.total - self._reported_rejections
        level, message = 'OK', f'{self.mode}: running, commands fresh'
        if self._lockstep:
            message = f'lockstep: stepping (state {self._k})'
            if waiting:
                first = '' if wd.fed else 'the first command, '
                level, message = 'WARN', (
                    f'lockstep: waiting for {first}the command stamped '
                    f'{self.state_stamp_ns * 1e-9:.6f} s (state {self._k}) for {waited:.3f} s')
        elif not wd.fed:
            level, message = 'WARN', (
                f'realtime: no command yet; braking (safe torque {self._safe_torque:g} N*m, '
                f'safe damping {self._safe_damping:g} N*m*s/rad)')
        elif wd.tripped:
            level, message = 'ERROR', (
                f'realtime: watchdog tripped, last good command {age:.3f} s old > '
                f'command_timeout {p.command_timeout:g} s; braking (safe torque '
                f'{self._safe_torque:g} N*m, safe damping {self._safe_damping:g} N*m*s/rad)')
        elif self.real_time_factor < RTF_WARN:
            level, message = 'WARN', (
                f'realtime: running slower than real time (factor '
                f'{self.real_time_factor:.3f})')
        if level == 'OK' and new_rejections > 0:
            level, message = 'WARN', (
                f'{new_rejections} command(s) refused since the last report; last: '
                f'{self.rejections.last}')
        values.update({
            'step': self._k, 'sim_time': model.time, 'pick': model.shaft.pick,
            'picks_per_minute': model.shaft.params.picks_per_minute,
            'fell_position': model.beater.fell_position,
            'applied_torque': model.applied_torque,
            'command_age': 'none' if age is None else age,
            'command_timeout': p.command_timeout,
            'watchdog_tripped': wd.tripped, 'watchdog_trips': wd.trips,
            'safe_torque': self._safe_torque, 'safe_damping': self._safe_damping,
            'waiting': waiting, 'wait_time': waited if self._lockstep else 0.0,
            'commands_accepted': self.commands_accepted,
            'commands_clamped': self.commands_clamped,
        })
        values.update(self.rejections.key_values())
        values.update({
            'last_rejection': str(self.rejections.last) if self.rejections.last else 'none',
            'impacts': model.impact_count, 'impacts_published': self.impacts_published,
            'real_time_factor': self.real_time_factor,
            'overruns': self.overruns, 'skipped_periods': self.skipped_periods,
            'clock_steps': self.clock_steps,
            'states_dropped': self.states_dropped, 'commands_dropped': self.commands_dropped,
            'forecast_periods': self.forecast_periods,
        })
        return diagnostic_status(self.get_fully_qualified_name(), level, message, values,
                                 hardware_id=_HARDWARE_ID)

    def _on_diagnostics(self) -> None:
        wall = time.monotonic_ns()
        wall0, k0 = self._rtf_mark
        if wall > wall0:
            sim = float((self._k - k0) * self._period)
            self.real_time_factor = sim / (wall - wall0)
        self._rtf_mark = (wall, self._k)
        status = self.diagnostics()
        self._reported_rejections = self.rejections.total
        offpath = self.offpath
        if offpath is not None:
            offpath.yield_to_path()  # composed in one idle part of a period, sent in the next
        array = DiagnosticArray(status=[status])
        array.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics_publisher.publish(array)
        if self._trace is not None:  # (the tick's work, from its start to the publish)
            self._trace.record('diagnostics', 0, wall, time.monotonic_ns())


def main(args: list[str] | None = None) -> int:
    """Run the loom node until Ctrl-C or shutdown (``ros2 run beatup loom_sim``).

    One persistent executor (:func:`beatup_common.ros.executors.make_executor`, the EventsExecutor
    unless ``BEATUP_EXECUTOR=single``) spun by :func:`beatup_common.ros.executors.spin`. Returns
    the exit status: 0, or 1 when the parameters are refused at start-up.
    """
    return run_node(LoomSimNode, args, name=NODE_NAME)


if __name__ == '__main__':
    sys.exit(main())
