"""Topic names, joint names, QoS profiles and the impact message of docs/CONTRACT.md.

Every node and tool of the project takes its names and QoS from here, so that a publisher
and its subscribers cannot disagree. All topic names are relative (``-r __ns:=/loom2`` moves
a whole loom) except ``/clock`` and ``/diagnostics``, which are global by ROS convention.

The impact message is a ``std_msgs/Float64MultiArray`` (no custom interface to build):
``data = [time, pick, tau, velocity_before, velocity_after, impulse]`` in s, -, -, rad/s,
rad/s and N*m*s, with ``layout.dim[0]`` labelled ``IMPACT_LABEL``, size 6, stride 6.
"""

from __future__ import annotations

import math

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from beatup_common.records import ImpactRecord

__all__ = [
    'BEATER_JOINT', 'SHAFT_JOINT', 'STATE_JOINTS', 'COMMAND_JOINTS',
    'JOINT_STATES', 'JOINT_COMMANDS', 'EFFORT_COMMANDS', 'IMPACT', 'REFERENCE', 'CLOCK',
    'DIAGNOSTICS', 'STATE_QOS', 'CONTROL_STATE_QOS', 'COMMAND_QOS', 'EFFORT_COMMAND_QOS',
    'IMPACT_QOS', 'REFERENCE_QOS', 'CLOCK_QOS', 'DIAGNOSTICS_QOS', 'QOS', 'IMPACT_FIELDS',
    'IMPACT_LABEL', 'encode_impact', 'decode_impact',
]

#: The beater's joint: position [rad], velocity [rad/s], effort = applied torque [N*m].
BEATER_JOINT = 'beater_joint'
#: The loom's main shaft: unwrapped angle [rad] (one revolution a pick), speed [rad/s].
SHAFT_JOINT = 'main_shaft_joint'
#: Joint order of ``joint_states`` as the loom node publishes it.
STATE_JOINTS = (BEATER_JOINT, SHAFT_JOINT)
#: The joints a ``joint_commands`` message may name.
COMMAND_JOINTS = (BEATER_JOINT,)

JOINT_STATES = 'joint_states'
JOINT_COMMANDS = 'joint_commands'
EFFORT_COMMANDS = 'effort_controller/commands'
IMPACT = 'beater/impact'
REFERENCE = 'beater/reference'
CLOCK = '/clock'
DIAGNOSTICS = '/diagnostics'


def _reliable(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


#: State for a fast control loop: reliable (lockstep must not lose a step), shallow.
STATE_QOS = _reliable(10)
#: The controller's reader of the state: reliable, depth 1. A controller that falls behind
#: (its process starved while a participant joins) takes the newest state and bridges the
#: ones it never read by prediction, instead of answering a queue of old states whose
#: commands reach the loom too late (``STATE_QOS`` is the topic's profile for every other
#: reader and the loom's writer; a reader's depth is not matched against the writer's).
CONTROL_STATE_QOS = _reliable(1)
#: Commands: reliable and shallow, like the state they answer.
COMMAND_QOS = _reliable(10)
#: Mirror for a ros2_control forward command controller.
EFFORT_COMMAND_QOS = _reliable(10)
#: Impacts: reliable with a deep history, so a slow subscriber loses none.
IMPACT_QOS = _reliable(1000)
#: The controller's reference trajectory: one per state, published in bursts by the drain of
#: its off-path thread (every 5 ms; a lockstep loop runs many periods in 5 ms), so deep
#: enough that a burst does not overwrite samples a reader has not acknowledged yet.
REFERENCE_QOS = _reliable(200)
#: Sim time. Reliable, depth 1; rclpy's TimeSource subscribes best effort, which matches it.
CLOCK_QOS = _reliable(1)
#: Diagnostics at about 1 Hz.
DIAGNOSTICS_QOS = _reliable(10)
#: Topic name to QoS profile, for tools that open every topic.
QOS = {JOINT_STATES: STATE_QOS, JOINT_COMMANDS: COMMAND_QOS,
       EFFORT_COMMANDS: EFFORT_COMMAND_QOS, IMPACT: IMPACT_QOS, REFERENCE: REFERENCE_QOS,
       CLOCK: CLOCK_QOS, DIAGNOSTICS: DIAGNOSTICS_QOS}

#: Field order of ``beater/impact``, matching :class:`beatup_common.records.ImpactRecord`.
IMPACT_FIELDS = ImpactRecord._fields
IMPACT_LABEL = ','.join(IMPACT_FIELDS)


def encode_impact(record: ImpactRecord, msg: Float64MultiArray | None = None, *,
                  time_offset: float = 0.0) -> Float64MultiArray:
    """Return ``record`` as a ``beater/impact`` message.

    Parameters
    ----------
    record : ImpactRecord
        The impact as the model returns it (``time`` in model seconds since the start).
    msg : Float64MultiArray, optional
        A message to fill in place (the node reuses one); a new one when omitted.
    time_offset : float
        Added to ``record.time`` [s] to put the impact on the time base of the
        ``joint_states`` stamps (0 in lockstep, the start stamp in realtime).

    """
    if msg is None or len(msg.data) != len(IMPACT_FIELDS) or not msg.layout.dim:
        msg = Float64MultiArray()
        msg.layout.dim = [MultiArrayDimension(
            label=IMPACT_LABEL, size=len(IMPACT_FIELDS), stride=len(IMPACT_FIELDS))]
        msg.data = [0.0] * len(IMPACT_FIELDS)
    data = msg.data
    data[0] = record.time + time_offset
    data[1] = float(record.pick)
    data[2] = record.tau
    data[3] = record.velocity_before
    data[4] = record.velocity_after
    data[5] = record.impulse
    return msg


def decode_impact(msg: Float64MultiArray) -> ImpactRecord:
    """Return the :class:`ImpactRecord` carried by a ``beater/impact`` message.

    Raises ValueError when the message does not have the six fields of ``IMPACT_LABEL`` or a
    value is not finite.
    """
    data = list(msg.data)
    if len(data) != len(IMPACT_FIELDS):
        raise ValueError(f'beater/impact carries {len(data)} values, expected '
                         f'{len(IMPACT_FIELDS)} ({IMPACT_LABEL})')
    if msg.layout.dim and msg.layout.dim[0].label != IMPACT_LABEL:
        raise ValueError(f'beater/impact layout label {msg.layout.dim[0].label!r}, expected '
                         f'{IMPACT_LABEL!r}')
    if not all(math.isfinite(v) for v in data):
        raise ValueError(f'beater/impact carries a non-finite value: {data!r}')
    return ImpactRecord(time=data[0], pick=int(round(data[1])), tau=data[2],
                        velocity_before=data[3], velocity_after=data[4], impulse=data[5])
