r"""``beatup_identify``: commission a loom over ROS and write the controller's parameter file.

Run it against a running loom (``loom_sim`` in ``lockstep`` or ``realtime``, or a drive that
honours docs/CONTRACT.md) with the loom's nominal parameters as the prior::

    ros2 run beatup beatup_identify --ros-args --params-file config/loom.yaml \\
        -p output:=identified.yaml

The node answers every ``joint_states`` message with a stamped ``joint_commands`` effort, as
the controller does, playing the open-loop commissioning run of
:class:`beatup_control.identify.Commissioning` (pilot, impact-free excitation, slow
beat-ups), and records the states and ``beater/impact``. At the end it fits J, c, K, the fell
and the impact law and writes ``output`` (a ``beatup_controller`` parameter file, every
physical parameter in it), or refuses with the reasons and writes nothing. Exit status: 0
written, 2 refused, 1 bad parameters. A thin translator: all the maths is in
:mod:`beatup_control.identify`.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
import sys
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
import rclpy
from rclpy.clock import Clock as RclpyClock
from rclpy.clock import ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from beatup_common.interfaces import (
    DIAGNOSTICS,
    IMPACT,
    JOINT_COMMANDS,
    JOINT_STATES,
    QOS,
    decode_impact,
)
from beatup_common.ros.executors import make_executor
from beatup_common.ros.messages import (
    STALE,
    Rejection,
    RejectionCounter,
    decode_state,
    diagnostic_status,
    new_command_message,
)
from beatup_common.ros.params import ParameterBinding
from beatup_common.schema import ParameterError, param, validate
from beatup_control.identify import (
    Commissioning,
    IdentifyParams,
    controller_notes,
    parameter_yaml,
)
from beatup_sim.model import BeaterParams, ShaftParams

__all__ = ['IdentifyNode', 'IdentifyNodeParams', 'main', 'NODE_NAME']

NODE_NAME = 'beatup_identify'
#: Exit status of a refused commissioning.
REFUSED = 2


@dataclasses.dataclass(frozen=True)
class IdentifyNodeParams:
    """Parameters of the ``beatup_identify`` node itself."""

    output: str = param(
        'identified.yaml', '', 'Parameter file written when the commissioning is accepted')
    settle_periods: int = param(
        20, 'periods', 'States answered with zero torque before the run, to learn the '
        'control period from the stamps', low=3, high=100_000)
    diagnostics_rate: float = param(1.0, 'Hz', 'Rate of /diagnostics', low=0.1, high=50.0)

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)


def _check(groups: dict[str, Any]) -> None:
    p: IdentifyParams = groups['identify']
    fell = groups['beater'].fell_position
    if not p.travel_min < fell:
        raise ParameterError('travel_min', f'{p.travel_min!r} rad is not behind the fell '
                             f'prior {fell!r} rad')


class IdentifyNode(Node):
    """The commissioning node (see the module docstring).

    Parameters
    ----------
    node_name : str
        ``beatup_identify`` by default.
    **kwargs
        Passed to :class:`rclpy.node.Node` (``context``, ``parameter_overrides``...).

    """

    def __init__(self, node_name: str = NODE_NAME, **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self._params = ParameterBinding(
            self, {'beater': BeaterParams(), 'shaft': ShaftParams(),
                   'identify': IdentifyParams(), 'node': IdentifyNodeParams()},
            validator=_check)
        self.run: Commissioning | None = None
        self.rejections = RejectionCounter()
        self.exit_code: int | None = None
        self.written: Path | None = None
        self._stamps: list[int] = []
        self._last_ns: int | None = None
        self._last_torque = 0.0
        self._early_impacts: list[Any] = []
        self._cmd = new_command_message()
        self.command_publisher = self.create_publisher(
            JointState, JOINT_COMMANDS, QOS[JOINT_COMMANDS])
        self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS, QOS[DIAGNOSTICS])
        self.state_subscription = self.create_subscription(
            JointState, JOINT_STATES, self._on_state, QOS[JOINT_STATES])
        self.impact_subscription = self.create_subscription(
            Float64MultiArray, IMPACT, self._on_impact, QOS[IMPACT])
        steady = RclpyClock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0 / self._params['node'].diagnostics_rate, self._on_diagnostics,
                          clock=steady)
        self.get_logger().info('waiting for joint_states')

    @property
    def done(self) -> bool:
        """True once the run has ended and the outcome has been reported."""
        return self.exit_code is not None

    # -- the loop -----------------------------------------------------------------------

    def _on_state(self, msg: JointState) -> None:
        state = decode_state(msg)
        if isinstance(state, Rejection):
            self.rejections.add(state)
            self.get_logger().warning(f'state refused: {state}', throttle_duration_sec=1.0)
            return
        stamp = state.stamp_ns
        if self._last_ns is not None and stamp <= self._last_ns:
            if stamp == self._last_ns:
                # The loom resent the state it waits on (lockstep): the same answer again.
                self._publish(msg, self._last_torque)
            else:
                self.rejections.add(Rejection(STALE, f'stamp {stamp} ns before the last '
                                              f'state {self._last_ns} ns (out of order)'))
            return
        self._last_ns = stamp
        run = self.run
        if run is None:
            torque = 0.0
            self._stamps.append(stamp)
            if len(self._stamps) >= self._params['node'].settle_periods:
                self._start()
        else:
            torque = run.update(stamp, state.beater_position, state.beater_velocity,
                                state.beater_effort, state.shaft_velocity)
            if run.done and self.exit_code is None:
                self._report()
        self._last_torque = torque
        self._publish(msg, torque)

    def _start(self) -> None:
        period_ns = int(np.median(np.diff(self._stamps)))
        g = self._params.groups
        self.run = Commissioning(g['beater'], g['identify'], period_ns * 1e-9)
        for record in self._early_impacts:
            self.run.impact(record)
        self.get_logger().info(f'control period {period_ns * 1e-6:g} ms; commissioning: pilot')

    def _publish(self, msg: JointState, torque: float) -> None:
        cmd = self._cmd
        cmd.header.stamp = msg.header.stamp
        cmd.effort[0] = torque
        self.command_publisher.publish(cmd)

    def _on_impact(self, msg: Float64MultiArray) -> None:
        try:
            record = decode_impact(msg)
        except ValueError as err:
            self.rejections.add(Rejection('malformed_impact', str(err)))
            return
        if self.run is None:
            self._early_impacts.append(record)
        elif not self.run.done:
            self.run.impact(record)

    # -- the outcome --------------------------------------------------------------------

    def _report(self) -> None:
        run = self.run
        assert run is not None and run.result is not None
        result = run.result
        log = self.get_logger()
        for line in run.log:
            log.info(line)
        for line in result.summary():
            (log.info if result.accepted else log.error)(line)
        if not result.accepted:
            log.error(f'commissioning refused; {self._params["node"].output} not written')
            self.exit_code = REFUSED
            return
        assert result.beater is not None
        notes = controller_notes(result.beater, self._params['shaft'])
        for line in notes:
            log.warning(line)
        path = Path(self._params['node'].output)
        header = ''.join(f'# {line}\n' for line in result.summary() + notes)
        path.write_text(header + parameter_yaml(result, self._params['shaft']))
        self.written = path
        log.info(f'wrote {path}')
        self.exit_code = 0

    def diagnostics(self) -> Any:
        """Return the node's DiagnosticStatus: the stage and the outcome."""
        run = self.run
        values: dict[str, Any] = {'stage': 'settle' if run is None else run.stage,
                                  'states': len(self._stamps) if run is None
                                  else run.samples, 'impacts': 0 if run is None
                                  else len(run.impacts)}
        values.update(self.rejections.key_values())
        level, message = 'OK', f'commissioning: {values["stage"]}'
        if run is not None and run.result is not None:
            if run.result.accepted:
                message = f'accepted, wrote {self.written}'
            else:
                level, message = 'ERROR', 'refused: ' + '; '.join(run.result.refusals)
        return diagnostic_status(self.get_fully_qualified_name(), level, message, values,
                                 hardware_id='beatup beatup_identify')

    def _on_diagnostics(self) -> None:
        array = DiagnosticArray(status=[self.diagnostics()])
        array.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(array)


def main(args: list[str] | None = None) -> int:
    """Run a commissioning and exit (``ros2 run beatup beatup_identify``)."""
    rclpy.init(args=args)
    node = None
    try:
        executor = make_executor()
        node = IdentifyNode()
        executor.add_node(node)
        while rclpy.ok() and not node.done:
            executor.spin_once(timeout_sec=0.1)
        # Answer a few more states, so that a lockstep loom is not left on an unanswered one.
        for _ in range(10):
            executor.spin_once(timeout_sec=0.01)
        return 1 if node.exit_code is None else node.exit_code
    except ParameterError as err:
        rclpy.logging.get_logger(NODE_NAME).error(f'bad parameter: {err}')
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        return 1
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    sys.exit(main(sys.argv))
