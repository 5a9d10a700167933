"""Read a beatup rosbag2 bag into numpy arrays, one small record per topic.

The bag is read with :class:`rosbags.rosbag2.Reader` and decoded with the rosbags typestore
of ROS 2 Jazzy (the impact message with :func:`beatup_common.interfaces.decode_impact`, which
reads the rosbags message as it reads an rclpy one). The topics are those of ``docs/CONTRACT.md``:

- ``joint_states`` -> :class:`JointStates` (``header.stamp``, beater θ/θ'/effort, shaft
  angle and speed, picked by joint name);
- ``joint_commands`` -> :class:`Commands` (``header.stamp``, torque);
- ``beater/reference`` -> :class:`Reference` (``points[0]``, the tracked reference, and
  ``points[1]``, the nominal DRRD reference);
- ``beater/impact`` -> a list of :class:`beatup_sim.model.ImpactRecord`;
- ``/diagnostics`` -> a list of :class:`DiagnosticRecord`, one per status.

Times are the message stamps in seconds (sim time in lockstep, the node clock in realtime),
not the bag's reception times, so that they line up with the impact records.

The loom's namespace is found from the bag (the prefix of its ``joint_states`` topic), or
given when a bag holds several looms.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
import dataclasses
import math
import os
from pathlib import Path
import pickle
import subprocess
import sys
import tempfile

import numpy as np
from rosbags.interfaces import Connection, Qos
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore

from beatup_common import interfaces as contract
from beatup_common.interfaces import BEATER_JOINT, SHAFT_JOINT, decode_impact
from beatup_sim.model import ImpactRecord

__all__ = [
    'BagData', 'Commands', 'DiagnosticRecord', 'JointStates', 'Reference', 'TopicSummary',
    'read_bag', 'read_bags',
]

#: Bags larger than this in total [bytes] are read in parallel by :func:`read_bags`.
PARALLEL_BYTES = 8 * 2**20

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def _stamp(header) -> float:
    return header.stamp.sec + 1e-9 * header.stamp.nanosec


@dataclasses.dataclass(frozen=True)
class JointStates:
    """``joint_states``: the loom's state at each control period."""

    t: np.ndarray
    """Stamp [s]."""
    theta: np.ndarray
    """Beater position [rad]."""
    omega: np.ndarray
    """Beater velocity [rad/s]."""
    effort: np.ndarray
    """Torque applied over the step [N·m]."""
    shaft_angle: np.ndarray
    """Unwrapped main-shaft angle [rad]; pick = floor(angle / 2π)."""
    shaft_speed: np.ndarray
    """Main-shaft speed Ω [rad/s]."""

    @property
    def pick(self) -> np.ndarray:
        """Pick number at each sample (completed shaft revolutions)."""
        return np.floor(self.shaft_angle / (2.0 * math.pi))


@dataclasses.dataclass(frozen=True)
class Commands:
    """``joint_commands``: the controller's torque answers."""

    t: np.ndarray
    """Stamp [s] (that of the state answered)."""
    torque: np.ndarray
    """Commanded torque [N·m] (before the drive's saturation)."""


@dataclasses.dataclass(frozen=True)
class Reference:
    """``beater/reference``: tracked reference (``points[0]``) and nominal (``points[1]``)."""

    t: np.ndarray
    """Stamp [s] (that of the state answered)."""
    position: np.ndarray
    """Tracked reference position [rad]."""
    velocity: np.ndarray
    """Tracked reference velocity [rad/s]."""
    acceleration: np.ndarray
    """Tracked reference acceleration [rad/s²]."""
    feedforward: np.ndarray
    """Feedforward torque [N·m]."""
    nominal_position: np.ndarray
    """Nominal DRRD position [rad] (no re-plan)."""
    nominal_velocity: np.ndarray
    """Nominal DRRD velocity [rad/s]."""
    nominal_acceleration: np.ndarray
    """Nominal DRRD acceleration [rad/s²]."""
    nominal_feedforward: np.ndarray
    """Feedforward of the nominal point [N·m] (NaN if not published)."""


@dataclasses.dataclass(frozen=True)
class DiagnosticRecord:
    """One ``DiagnosticStatus`` of a ``/diagnostics`` message."""

    t: float
    """Stamp of the array [s]."""
    name: str
    level: int
    """0 OK, 1 WARN, 2 ERROR, 3 STALE."""
    message: str
    values: dict[str, str]
    """KeyValues of the status."""


@dataclasses.dataclass(frozen=True)
class TopicSummary:
    """A topic of the bag: type, message count and the QoS its publishers offered."""

    name: str
    msgtype: str
    count: int
    qos: tuple[Qos, ...]


@dataclasses.dataclass(frozen=True)
class BagData:
    """Everything a report needs from one bag."""

    path: Path
    namespace: str
    """Namespace of the loom read ('' for the root namespace)."""
    topics: dict[str, TopicSummary]
    """Every topic of the bag, by fully qualified name."""
    joint_states: JointStates
    commands: Commands
    reference: Reference
    impacts: list[ImpactRecord]
    diagnostics: list[DiagnosticRecord]

    @property
    def label(self) -> str:
        """Name of the bag folder (``runs/…/closed_loop`` -> ``closed_loop``)."""
        return self.path.name

    def diagnostic_value(self, key: str, name: str | None = None) -> str | None:
        """Latest value of KeyValue ``key`` in the diagnostics (of status ``name``, if given)."""
        for record in reversed(self.diagnostics):
            if (name is None or record.name == name) and key in record.values:
                return record.values[key]
        return None

    def diagnostic_float(self, key: str, name: str | None = None) -> float | None:
        """:meth:`diagnostic_value` as a float, ``None`` if absent or not a number."""
        value = self.diagnostic_value(key, name)
        try:
            return None if value is None else float(value)
        except ValueError:
            return None


def _find_namespace(connections: list[Connection], namespace: str | None) -> str:
    if namespace is not None:
        return '' if namespace in ('', '/') else '/' + namespace.strip('/')
    suffix = '/' + contract.JOINT_STATES
    found = sorted({c.topic[:-len(suffix)] for c in connections if c.topic.endswith(suffix)})
    if len(found) > 1:
        raise ValueError(f'the bag holds several looms {found}; choose one with namespace=')
    return found[0] if found else ''


def _joint_index(names: list[str], joint: str) -> int | None:
    try:
        return names.index(joint)
    except ValueError:
        return None


def _at(values, index: int | None) -> float:
    return float(values[index]) if index is not None and index < len(values) else math.nan


def _first(values) -> float:
    return float(values[0]) if len(values) else math.nan


def _decode_joint_states(msgs) -> JointStates:
    rows = []
    for msg in msgs:
        b = _joint_index(msg.name, BEATER_JOINT)
        s = _joint_index(msg.name, SHAFT_JOINT)
        rows.append((_stamp(msg.header), _at(msg.position, b), _at(msg.velocity, b),
                     _at(msg.effort, b), _at(msg.position, s), _at(msg.velocity, s)))
    cols = np.array(rows, dtype=float).reshape(-1, 6).T
    return JointStates(*cols)


def _decode_commands(msgs) -> Commands:
    rows = []
    for msg in msgs:
        b = _joint_index(msg.name, BEATER_JOINT)
        rows.append((_stamp(msg.header), _at(msg.effort, 0 if b is None else b)))
    cols = np.array(rows, dtype=float).reshape(-1, 2).T
    return Commands(*cols)


def _point(points, k: int) -> tuple[float, float, float, float]:
    if k >= len(points):
        return (math.nan,) * 4
    p = points[k]
    return (_first(p.positions), _first(p.velocities), _first(p.accelerations),
            _first(p.effort))


def _decode_reference(msgs) -> Reference:
    rows = [(_stamp(msg.header), *_point(msg.points, 0), *_point(msg.points, 1))
            for msg in msgs]
    cols = np.array(rows, dtype=float).reshape(-1, 9).T
    return Reference(*cols)


def _decode_impacts(msgs) -> list[ImpactRecord]:
    return [decode_impact(msg) for msg in msgs]


def _decode_diagnostics(msgs) -> list[DiagnosticRecord]:
    return [DiagnosticRecord(_stamp(msg.header), status.name, int(status.level),
                             status.message, {kv.key: kv.value for kv in status.values})
            for msg in msgs for status in msg.status]


#: Contract topic (relative to the loom namespace, or absolute) -> (type, decoder).
_DECODERS: dict[str, tuple[str, Callable]] = {
    contract.JOINT_STATES: ('sensor_msgs/msg/JointState', _decode_joint_states),
    contract.JOINT_COMMANDS: ('sensor_msgs/msg/JointState', _decode_commands),
    contract.REFERENCE: ('trajectory_msgs/msg/JointTrajectory', _decode_reference),
    contract.IMPACT: ('std_msgs/msg/Float64MultiArray', _decode_impacts),
    contract.DIAGNOSTICS: ('diagnostic_msgs/msg/DiagnosticArray', _decode_diagnostics),
}


def read_bag(path: Path | str, namespace: str | None = None) -> BagData:
    """Read the contract topics of one loom from a rosbag2 bag (folder or ``.mcap`` file).

    Parameters
    ----------
    path : Path or str
        The bag folder (with ``metadata.yaml``).
    namespace : str, optional
        Namespace of the loom to read (``'/loom2'``); found from the bag if it holds one.

    Returns
    -------
    BagData
        Arrays per topic, in stamp order of arrival; a topic absent from the bag gives
        empty arrays (or an empty list).

    """
    path = Path(path)
    with Reader(path) as reader:
        connections = list(reader.connections)
        ns = _find_namespace(connections, namespace)
        topics = {}
        for c in connections:
            old = topics.get(c.topic)
            qos = tuple(getattr(c.ext, 'offered_qos_profiles', ()))
            topics[c.topic] = TopicSummary(
                c.topic, c.msgtype, c.msgcount + (old.count if old else 0),
                (old.qos if old else ()) + qos)
        wanted: dict[str, list[Connection]] = {}
        for key, (msgtype, _) in _DECODERS.items():
            full = key if key.startswith('/') else f'{ns}/{key}'
            wanted[key] = [c for c in connections if c.topic == full and c.msgtype == msgtype]
        by_id = {c.id: key for key, conns in wanted.items() for c in conns}
        decoded: dict[str, list] = {key: [] for key in _DECODERS}
        selected = [c for conns in wanted.values() for c in conns]
        if selected:
            for conn, _stamp_ns, raw in reader.messages(connections=selected):
                decoded[by_id[conn.id]].append(_TYPESTORE.deserialize_cdr(raw, conn.msgtype))
    parts = {key: decoder(decoded[key]) for key, (_, decoder) in _DECODERS.items()}
    return BagData(
        path=path, namespace=ns, topics=topics,
        joint_states=parts[contract.JOINT_STATES], commands=parts[contract.JOINT_COMMANDS],
        reference=parts[contract.REFERENCE], impacts=parts[contract.IMPACT],
        diagnostics=parts[contract.DIAGNOSTICS])


def _bag_bytes(path: Path) -> int:
    return sum(f.stat().st_size for f in path.iterdir()) if path.is_dir() else 0


def _read_to_pickle(argv: list[str]) -> None:
    """Worker of :func:`read_bags`: ``OUT NAMESPACE BAG...`` -> pickled list of BagData."""
    out, namespace, *bags = argv
    data = [read_bag(b, namespace or None) for b in bags]
    Path(out).write_bytes(pickle.dumps(data, protocol=pickle.HIGHEST_PROTOCOL))


_WORKER = ('import sys; from beatup_control.tools.bagdata import _read_to_pickle; '
           '_read_to_pickle(sys.argv[1:])')


def read_bags(paths: Sequence[Path | str], namespace: str | None = None,
              jobs: int | None = None) -> list[BagData]:
    """Read several bags, side by side in worker processes when that pays.

    Decoding is pure Python (about 13 µs a message with the rosbags typestore; a 200-pick run
    holds some 120 000 messages), so large bags are shared between this process and
    ``jobs - 1`` fresh interpreters (plain subprocesses: no fork beside a live rclpy context,
    no re-import of the caller's ``__main__``), which hand back pickles. ``jobs`` forces the
    number of processes (1: all here); by default bags totalling more than
    :data:`PARALLEL_BYTES` use up to one process per CPU.
    """
    paths = [Path(p) for p in paths]
    if jobs is None:
        big = sum(_bag_bytes(p) for p in paths) > PARALLEL_BYTES
        jobs = min(len(paths), os.cpu_count() or 1) if big else 1
    jobs = max(1, min(jobs, len(paths)))
    shares = [list(range(i, len(paths), jobs)) for i in range(jobs)]
    results: dict[int, BagData] = {}
    with tempfile.TemporaryDirectory(prefix='beatup-bags-') as tmp:
        workers = []
        for w, share in enumerate(shares[1:], start=1):
            out = Path(tmp) / f'{w}.pickle'
            cmd = [sys.executable, '-c', _WORKER, str(out), namespace or '',
                   *(str(paths[i]) for i in share)]
            workers.append((share, out, subprocess.Popen(
                cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)))
        try:
            for i in shares[0]:
                results[i] = read_bag(paths[i], namespace)
        finally:
            for share, out, proc in workers:
                _, err = proc.communicate()
                if proc.returncode != 0:
                    raise RuntimeError(f'reading {[str(paths[i]) for i in share]} failed:\n'
                                       f'{err}')
                results.update(zip(share, pickle.loads(out.read_bytes())))
    return [results[i] for i in range(len(paths))]
