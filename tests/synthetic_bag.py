"""A small synthetic beatup bag: the beater model under a simple PD law, written by rosbags.

Used by the report tests. The run is short (a few picks at 1 kHz) and deterministic; the
arrays it was written from are returned, so that a test can compare what a reader gets back,
and the numbers computed from it, with the truth.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from rclpy.qos import QoSProfile
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from beatup_common.interfaces import encode_impact
from beatup_control.tools.record import bag_qos
from beatup_sim.model import TWO_PI, BeaterParams, LoomModel, ShaftParams

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


@dataclasses.dataclass
class Truth:
    """The arrays the bag was written from (stamps in ns and s)."""

    stamp_ns: np.ndarray
    t: np.ndarray
    theta: np.ndarray
    omega: np.ndarray
    effort: np.ndarray
    shaft_angle: np.ndarray
    shaft_speed: np.ndarray
    torque: np.ndarray
    ref_position: np.ndarray
    ref_velocity: np.ndarray
    ref_acceleration: np.ndarray
    feedforward: np.ndarray
    nominal_position: np.ndarray
    nominal_velocity: np.ndarray
    nominal_acceleration: np.ndarray
    impacts: list
    beater: BeaterParams


def _reference(phase: float, fell: float, overshoot: float) -> tuple[float, float, float]:
    """A smooth per-pick reference (position, d/dphase, d2/dphase2) reaching past the fell."""
    amp = fell + overshoot
    s = math.sin(math.pi * phase)
    c = math.cos(math.pi * phase)
    return amp * s * s, amp * 2 * math.pi * s * c, amp * 2 * math.pi ** 2 * (c * c - s * s)


_T = TYPESTORE.types


def _header(ns: int):
    sec, nanosec = divmod(ns, 1_000_000_000)
    return _T['std_msgs/msg/Header'](
        stamp=_T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id='')


def _cdr(msg) -> bytes:
    return bytes(TYPESTORE.serialize_cdr(msg, msg.__msgtype__))


def _point(pos: float, vel: float, acc: float, effort: list[float]):
    return _T['trajectory_msgs/msg/JointTrajectoryPoint'](
        positions=np.array([pos]), velocities=np.array([vel]), accelerations=np.array([acc]),
        effort=np.array(effort, dtype=float),
        time_from_start=_T['builtin_interfaces/msg/Duration'](sec=0, nanosec=0))


def _impact(record):
    msg = encode_impact(record)  # the contract's encoder (an rclpy message)
    dim = msg.layout.dim[0]
    return _T['std_msgs/msg/Float64MultiArray'](
        layout=_T['std_msgs/msg/MultiArrayLayout'](
            dim=[_T['std_msgs/msg/MultiArrayDimension'](label=dim.label, size=dim.size,
                                                        stride=dim.stride)],
            data_offset=0),
        data=np.array(msg.data, dtype=float))


def write_synthetic_bag(path: Path, *, picks: int = 6, feedback: bool = True,
                        rate: float = 1000.0, ppm: float = 300.0,
                        torque_limit: float = 40.0, namespace: str = '',
                        first_state: int = 0, topic_start: dict[str, int] | None = None,
                        topic_gaps: dict[str, tuple[int, int]] | None = None) -> Truth:
    """Simulate ``picks`` picks and write the contract topics to a new bag at ``path``.

    A partial recording of the same run: ``first_state`` > 0 leaves out everything before
    that state (a recorder started mid-run); ``topic_start`` maps a topic (``'joint_commands'``,
    ``'beater/reference'``, ``'beater/impact'``) to the first state from which its messages are
    written (a publisher matched late; impacts from that state's stamp on); ``topic_gaps``
    maps a topic (those, or ``'joint_states'``) to states ``[a, b)`` whose messages are left
    out. The truth returned is the whole run.
    """
    beater = BeaterParams(torque_limit=torque_limit)
    shaft = ShaftParams(picks_per_minute=ppm)
    dt = 1.0 / rate
    model = LoomModel(beater, shaft, dt)
    omega_shaft = shaft.speed
    J, K = beater.inertia, beater.shaft_stiffness
    kp, kd = (400.0, 8.0) if feedback else (0.0, 0.0)
    steps = int(round(picks * 60.0 / ppm * rate))
    rows, impacts = [], []
    torque_prev = 0.0
    for k in range(steps):
        ns = k * 1_000_000_000 // int(rate)
        phase = (model.shaft.angle % TWO_PI) / TWO_PI
        p, dp, ddp = _reference(phase, beater.fell_position, 0.03)
        w = omega_shaft / TWO_PI
        pos, vel, acc = p, dp * w, ddp * w * w
        ff = J * acc + K * pos
        u = ff + kp * (pos - model.theta) + kd * (vel - model.omega)
        rows.append((ns, model.theta, model.omega, torque_prev, model.shaft.angle,
                     model.shaft.speed, u, pos, vel, acc, ff))
        impacts.extend(model.step(u))
        torque_prev = model.applied_torque
    arr = np.array(rows, dtype=float)
    stamp_ns = arr[:, 0].astype(np.int64)
    t = np.array([ns // 1_000_000_000 + 1e-9 * (ns % 1_000_000_000) for ns in stamp_ns])
    truth = Truth(stamp_ns=stamp_ns, t=t, theta=arr[:, 1], omega=arr[:, 2], effort=arr[:, 3],
                  shaft_angle=arr[:, 4], shaft_speed=arr[:, 5], torque=arr[:, 6],
                  ref_position=arr[:, 7], ref_velocity=arr[:, 8], ref_acceleration=arr[:, 9],
                  feedforward=arr[:, 10], nominal_position=arr[:, 7] - 1e-4,
                  nominal_velocity=arr[:, 8], nominal_acceleration=arr[:, 9],
                  impacts=impacts, beater=beater)
    _write(path, truth, namespace, first_state, topic_start or {}, topic_gaps or {})
    return truth


def _write(path: Path, truth: Truth, namespace: str, first_state: int,
           topic_start: dict[str, int], topic_gaps: dict[str, tuple[int, int]]) -> None:
    def written(topic: str, k: int) -> bool:
        a, b = topic_gaps.get(topic, (0, 0))
        return k >= max(first_state, topic_start.get(topic, 0)) and not a <= k < b

    ns_prefix = namespace.rstrip('/')
    qos = [bag_qos(QoSProfile(depth=10))]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        def conn(topic, msgtype):
            name = topic if topic.startswith('/') else f'{ns_prefix}/{topic}'
            return writer.add_connection(name, msgtype, typestore=TYPESTORE,
                                         offered_qos_profiles=qos)
        c_js = conn('joint_states', 'sensor_msgs/msg/JointState')
        c_cmd = conn('joint_commands', 'sensor_msgs/msg/JointState')
        c_ref = conn('beater/reference', 'trajectory_msgs/msg/JointTrajectory')
        c_imp = conn('beater/impact', 'std_msgs/msg/Float64MultiArray')
        c_diag = conn('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray')
        impacts = list(truth.impacts)
        published = 0  # impacts the loom has published (its diagnostics count them)
        JointState = _T['sensor_msgs/msg/JointState']
        for k, ns in enumerate(truth.stamp_ns.tolist()):
            js = JointState(header=_header(ns), name=['beater_joint', 'main_shaft_joint'],
                            position=np.array([truth.theta[k], truth.shaft_angle[k]]),
                            velocity=np.array([truth.omega[k], truth.shaft_speed[k]]),
                            effort=np.array([truth.effort[k], 0.0]))
            if written('joint_states', k):
                writer.write(c_js, ns, _cdr(js))
            while impacts and impacts[0].time * 1e9 <= ns:
                record = impacts.pop(0)
                published += 1
                if written('beater/impact', k):
                    writer.write(c_imp, ns, _cdr(_impact(record)))
            cmd = JointState(header=_header(ns), name=['beater_joint'], position=np.zeros(0),
                             velocity=np.zeros(0), effort=np.array([truth.torque[k]]))
            if written('joint_commands', k):
                writer.write(c_cmd, ns + 1000, _cdr(cmd))
            ref = _T['trajectory_msgs/msg/JointTrajectory'](
                header=_header(ns), joint_names=['beater_joint'], points=[
                    _point(truth.ref_position[k], truth.ref_velocity[k],
                           truth.ref_acceleration[k], [truth.feedforward[k]]),
                    _point(truth.nominal_position[k], truth.nominal_velocity[k],
                           truth.nominal_acceleration[k], [])])
            if written('beater/reference', k):
                writer.write(c_ref, ns + 2000, _cdr(ref))
            if k % 1000 == 0 and k >= first_state:
                values = {'torque_limit': f'{truth.beater.torque_limit:g}',
                          'pick': str(int(truth.shaft_angle[k] // TWO_PI)),
                          'impacts_published': str(published)}
                status = _T['diagnostic_msgs/msg/DiagnosticStatus'](
                    level=0, name='/loom_sim', message='running', hardware_id='synthetic',
                    values=[_T['diagnostic_msgs/msg/KeyValue'](key=key, value=value)
                            for key, value in values.items()])
                diag = _T['diagnostic_msgs/msg/DiagnosticArray'](header=_header(ns),
                                                                   status=[status])
                writer.write(c_diag, ns + 3000, _cdr(diag))
        for rec in impacts:
            writer.write(c_imp, int(truth.stamp_ns[-1]), _cdr(_impact(rec)))
