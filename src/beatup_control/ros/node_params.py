"""Parameters of the ``beatup_controller`` node itself: start-up, supervision, outputs.

The control parameters are :class:`~beatup_control.params.ProfileParams` and
:class:`~beatup_control.params.FeedbackParams`; the physics (J, c, K, fell, torque limit) and
the loom speed are :class:`beatup_sim.model.BeaterParams` and
:class:`beatup_sim.model.ShaftParams`, declared by this node too and loaded from the same
``config/loom.yaml`` block (``/**``) as the simulated loom, so both read one set of values.

This module imports nothing from ROS.
"""

from __future__ import annotations

import dataclasses

from beatup_common.realtime import (
    check_slice,
    cpu_affinity_param,
    lock_memory_param,
    scheduler_slice_param,
    thread_priority_param,
)
from beatup_common.schema import param, validate

__all__ = ['ControllerNodeParams']


@dataclasses.dataclass(frozen=True)
class ControllerNodeParams:
    """Parameters of the controller node (lifecycle, supervision, optional outputs)."""

    autostart: bool = param(
        True, '', 'Configure and activate at start, so that ros2 run alone is enough')
    state_timeout: float = param(
        0.05, 's', 'A joint_states message older than this is refused as stale; with no '
        'fresh state for this long the controller reports ERROR and holds a safe command',
        low=0.001, high=10.0, live=True)
    safe_torque: float = param(
        0.0, 'N*m', 'Torque commanded when the state is stale', low=-1e4, high=1e4, live=True)
    plausible_position: float = param(
        10.0, 'rad', 'A joint_states message with |beater position| above this is refused as '
        'huge (implausible)', low=0.01, high=1e6, live=True)
    plausible_velocity: float = param(
        1e4, 'rad/s', 'A joint_states message with a beater or shaft |velocity| above this is '
        'refused as huge (implausible)', low=1.0, high=1e9, live=True)
    resync_gap: float = param(
        0.05, 's', 'A state stamped more than this after the last one, or stamped before it '
        'once the state has been stale, starts a new timeline: the controller restarts and '
        'the DRRD begins with the next pick (shorter gaps are bridged by prediction)',
        low=0.002, high=60.0, live=True)
    mirror_effort_commands: bool = param(
        False, '', 'Also publish each command on effort_controller/commands '
        '(std_msgs/Float64MultiArray) for a ros2_control forward command controller')
    publish_reference: bool = param(
        True, '', 'Publish the tracked and nominal reference on beater/reference', live=True)
    diagnostics_rate: float = param(
        1.0, 'Hz', 'Rate of /diagnostics', low=0.1, high=50.0)
    command_horizon: int = param(
        20, 'periods', 'Forecast entries each joint_commands message carries (beater_joint/+1 '
        '...): the torques the controller predicts for the next periods, which the loom '
        'applies in turn when the next commands are late or lost (0: a plain command; a rise '
        'not planned yet is previewed)',
        low=0, high=100)
    late_compensation: bool = param(
        True, '', 'Realtime, with a forecast: a state answered one period or more after its '
        'stamp gets a command whose entries for the periods it misses are the torques the '
        'loom holds meanwhile, the feedback starting where the command takes effect (a '
        'controller that answers late does not act on a state the beater has left)',
        live=True)
    design_worker: str = param(
        'process', '', 'Where a live feedback re-design runs: process (a worker process at '
        'SCHED_IDLE, computing only in the idle part of each period; the GIL stays free for '
        'the control path) or thread (the parameter-service thread)',
        choices=('process', 'thread'))
    timing_window: int = param(
        2000, 'periods', 'Number of recent control periods the latency percentiles cover',
        low=10, high=1_000_000)
    thread_priority: int = thread_priority_param()
    cpu_affinity: int = cpu_affinity_param()
    lock_memory: bool = lock_memory_param()
    scheduler_slice: int = scheduler_slice_param()

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    def _check(self) -> None:
        check_slice(self.scheduler_slice)
