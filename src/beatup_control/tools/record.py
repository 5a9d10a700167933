"""``beatup_record``: record topics into a rosbag2 bag (MCAP storage), written by rosbags.

Usage::

    ros2 run beatup beatup_record -o DIR [TOPIC ...] [--ros-args -r __ns:=/loom2]

The bag is a folder holding ``metadata.yaml`` and ``DIR.mcap``, written with
:class:`rosbags.rosbag2.Writer` (rosbag2 format version 9, the one ROS 2 Jazzy writes), so
it opens with ``ros2 bag info`` / ``ros2 bag play``, in Foxglove and with the rosbags reader.

What is stored is exactly what arrived: the subscriptions are ``raw=True``, so each callback
gets the serialized CDR bytes and hands them to the writer; nothing is decoded or encoded.
Each message is stamped with the system time at which the callback takes it (nanoseconds
since the epoch), as ``ros2 bag record`` does without ``--use-sim-time``; the message-info
callback form, which would give the DDS reception time, is not used because rclpy's
``EventsExecutor`` (which the CLI spins,
:func:`beatup_common.ros.executors.make_executor`) fails on it in these wheels. The analysis
uses the header stamps anyway. The QoS each publisher offers is
read from the ROS graph (:meth:`rclpy.node.Node.get_publishers_info_by_topic`) when the
topic's connection is added to the bag: at start if the publishers are already up, else at
the first message. DDS discovery does not carry history and depth, so those are recorded as
``UNKNOWN``/0, like ``ros2 bag record`` records them.

Relative topic names resolve in the recorder node's namespace, so
``--ros-args -r __ns:=/loom2`` records the loom in ``/loom2``; the bag holds the fully
qualified names. Message types are known up-front for the topics of ``docs/CONTRACT.md``;
any other topic is subscribed once a publisher shows its type on the graph.

The subscriptions are reliable with a deep history (:data:`SUBSCRIPTION_DEPTH` messages,
ten seconds at 1 kHz), so nothing is lost while the executor is busy; a topic whose
publishers are all best-effort (a reliable reader would not match them) is read best-effort,
one whose publishers are all transient-local is read transient-local.

On SIGINT or SIGTERM the CLI stops spinning and takes no new message: it notes the time of
the signal, takes from the subscriptions what was published up to it (what is queued, and
what is still on the wire: :meth:`BagRecorder.stop`), leaves out what was published later,
closes the bag (MCAP summary and ``metadata.yaml``) and prints the message count of each
topic, within a fraction of a second even while the loom keeps publishing. The messages
taken after the signal are stamped with their DDS reception time (never before the stamp of
the message written before them, so that the bag keeps the order of arrival).

SIGKILL cannot be caught: the bag is left without ``metadata.yaml`` and its MCAP file without
summary and footer, which the rosbags reader refuses. What reached the file is kept:
rosbags fills one MCAP chunk in memory and writes it once it holds 1 MiB, so the recorder
also closes the open chunk every ``chunk_interval`` seconds (:data:`CHUNK_INTERVAL`, 1 s)
and flushes the file after each chunk. A SIGKILL then loses the messages taken in the last
``chunk_interval`` seconds (plus the timer's latency), and those not taken yet.
``beatup_record --reindex BAG``
(:func:`beatup_control.tools.bagrepair.reindex`) makes such a folder a whole bag again.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
import dataclasses
import datetime
import gc
import importlib
from pathlib import Path
import signal
import sys
import threading
import time

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.context import Context
from rclpy.executors import Executor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from rclpy.subscription import Subscription
from rclpy.timer import Timer
from rclpy.utilities import remove_ros_args
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from beatup_common import dds
from beatup_common import interfaces as contract
from beatup_common.realtime import add_nice_argument, yield_cpu
from beatup_common.ros.executors import make_executor
from beatup_control.tools.bagrepair import BagRepairError, ReindexResult, lock_recording, reindex

__all__ = [
    'BagRecorder', 'CHUNK_INTERVAL', 'CONTRACT_TYPES', 'DEFAULT_TOPICS', 'STOP_QUIET',
    'STOP_TIMEOUT', 'SUBSCRIPTION_DEPTH', 'bag_qos', 'format_counts', 'main',
]

#: Topics recorded when none are given (relative names resolve in the node's namespace).
DEFAULT_TOPICS = (contract.JOINT_STATES, contract.IMPACT, contract.REFERENCE,
                  contract.JOINT_COMMANDS, contract.DIAGNOSTICS)

#: Message types of the topics of docs/CONTRACT.md (names of beatup_common.interfaces).
CONTRACT_TYPES = {
    contract.JOINT_STATES: 'sensor_msgs/msg/JointState',
    contract.JOINT_COMMANDS: 'sensor_msgs/msg/JointState',
    contract.EFFORT_COMMANDS: 'std_msgs/msg/Float64MultiArray',
    contract.IMPACT: 'std_msgs/msg/Float64MultiArray',
    contract.REFERENCE: 'trajectory_msgs/msg/JointTrajectory',
    contract.CLOCK: 'rosgraph_msgs/msg/Clock',
    contract.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
}

#: History depth of the recording subscriptions: 10 s of a 1 kHz topic.
SUBSCRIPTION_DEPTH = 10_000
#: rosbag2 metadata version written; 9 is what ROS 2 Jazzy's rosbag2 writes and reads.
BAG_VERSION = 9
#: How often topics of still unknown type are looked up on the graph [s].
DISCOVERY_PERIOD = 0.5
#: Longest a taken message stays in the open MCAP chunk, in memory, before the chunk is
#: written to the file [s] (steady clock); what a SIGKILL can lose.
CHUNK_INTERVAL = 1.0
#: After a stop, the messages published before the signal still to come (queued in the
#: publisher, on the wire, a reliable resend) are waited for until none came for this long
#: [s] (and as many 20 ms polls: a descheduled process would take its own absence for
#: silence), ...
STOP_QUIET = 0.2
#: ... but never longer than this after the signal [s]: the bound of a stop.
STOP_TIMEOUT = 1.0

_TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def bag_qos(profile: QoSProfile) -> Qos:
    """Convert an rclpy QoS profile (as discovered on the graph) to the rosbags record.

    Policies map by name (rclpy and rosbags use the rmw enumerations); durations become
    ``(sec, nsec)``, the rmw "infinite" duration giving ``(9223372036, 854775807)`` as in the
    metadata ``ros2 bag record`` writes.
    """
    def policy(enum, value):
        return enum.__members__.get(value.name, enum.UNKNOWN)

    def duration(value) -> QosTime:
        return QosTime(*divmod(int(value.nanoseconds), 1_000_000_000))

    return Qos(
        history=policy(QosHistory, profile.history),
        depth=int(profile.depth),
        reliability=policy(QosReliability, profile.reliability),
        durability=policy(QosDurability, profile.durability),
        deadline=duration(profile.deadline),
        lifespan=duration(profile.lifespan),
        liveliness=policy(QosLiveliness, profile.liveliness),
        liveliness_lease_duration=duration(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def _message_class(msgtype: str) -> type:
    """Import the Python class of ``pkg/msg/Name`` (what rosidl_runtime_py.get_message does)."""
    package, kind, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


class _ChunkFlusher:
    """Puts the open MCAP chunk of a rosbags writer into the file (rosbags 0.11 ``McapWriter``).

    The rosbags MCAP writer builds each chunk in memory (``chunk``, holding the schema,
    channel and message records since the last one) and writes it through a buffered file
    (``bio``) once it exceeds 1 MiB; ``close_chunk()`` writes it at once. These are that
    class's attributes, not the ``Writer`` API: rosbags is pinned in requirements/base.txt
    and the constructor refuses a writer without them rather than lose the bound silently.
    """

    def __init__(self, storage: object) -> None:
        missing = [name for name in ('chunk', 'bio', 'close_chunk') if not hasattr(storage, name)]
        if missing:
            raise RuntimeError(f'rosbags MCAP writer without {missing}: cannot bound the '
                               'loss on SIGKILL with this rosbags version')
        self._storage = storage

    def after_write(self) -> None:
        """Flush the file if the write just made rosbags write a full chunk."""
        if self._storage.chunk.bio.tell() == 0:  # a fresh chunk: the last one was written
            self._storage.bio.flush()

    def flush(self) -> None:
        """Write the open chunk to the file if it holds messages; flush the file."""
        if self._storage.chunk.msgs:
            self._storage.close_chunk()
        self._storage.bio.flush()


@dataclasses.dataclass
class _Topic:
    """One recorded topic: its subscription, its bag connection and its count."""

    name: str
    """Fully qualified (resolved and remapped) topic name, as stored in the bag."""
    msgtype: str | None = None
    subscription: Subscription | None = None
    connection: Connection | None = None
    count: int = 0


class BagRecorder:
    """Record topics from a node's graph into a rosbag2 bag with the rosbags writer.

    Parameters
    ----------
    node_or_context : Node or Context
        A node to create the subscriptions on, or an initialised context in which the
        recorder creates its own node ``node_name`` (add :attr:`node` to your executor).
    path : Path or str
        Bag folder to create; it must not exist.
    topics : iterable of str
        Topic names; relative ones resolve in the node's namespace.
    types : mapping, optional
        Extra ``topic -> 'pkg/msg/Type'`` entries, on top of :data:`CONTRACT_TYPES`.
    depth : int
        History depth of the (reliable) subscriptions.
    storage : StoragePlugin
        Bag storage, MCAP by default.
    node_name, namespace : str
        Name and namespace of the node created from a context.
    chunk_interval : float or None
        MCAP storage: the open chunk is written to the file at this period [s] (a steady
        timer on the node), besides whenever it reaches 1 MiB, so that a process killed
        without a chance to close the bag loses at most that much recording. ``None``: only
        at 1 MiB, as the rosbags writer alone does.

    Notes
    -----
    Callbacks may run on any executor thread; the writer is guarded by one lock. Call
    :meth:`start` once, spin the node, then :meth:`drain` (optional) and :meth:`close`.
    In-process, beside other nodes in one executor::

        recorder = BagRecorder(context, 'runs/x/closed_loop', namespace='/loom2')
        recorder.start()
        executor.add_node(recorder.node)
        ...                         # spin the loom, the controller and the recorder
        recorder.drain(executor)    # after the publishers stopped
        counts = recorder.close()   # {'/loom2/joint_states': 40000, ...}

    """

    def __init__(self, node_or_context: Node | Context, path: Path | str,
                 topics: Iterable[str] = DEFAULT_TOPICS, *,
                 types: dict[str, str] | None = None, depth: int = SUBSCRIPTION_DEPTH,
                 storage: StoragePlugin = StoragePlugin.MCAP,
                 node_name: str = 'beatup_record', namespace: str | None = None,
                 chunk_interval: float | None = CHUNK_INTERVAL) -> None:
        if chunk_interval is not None and not chunk_interval > 0.0:
            raise ValueError(f'chunk_interval must be positive or None, not {chunk_interval}')
        if isinstance(node_or_context, Node):
            self.node = node_or_context
            self._own_node = False
        else:
            self.node = rclpy.create_node(node_name, namespace=namespace,
                                          context=node_or_context)
            self._own_node = True
        self.path = Path(path)
        self.depth = int(depth)
        self._types = {**CONTRACT_TYPES, **(types or {})}
        self._topics: dict[str, _Topic] = {}
        for topic in topics:
            name = self.node.resolve_topic_name(topic)
            if name not in self._topics:
                self._topics[name] = _Topic(name, self._known_type(topic, name))
        self._writer = Writer(self.path, version=BAG_VERSION, storage_plugin=storage)
        self._storage = storage
        self.chunk_interval = chunk_interval
        self._flusher: _ChunkFlusher | None = None
        self._lock = threading.Lock()
        self._timer: Timer | None = None
        self._chunk_timer: Timer | None = None
        self._started = False
        self._stopped = False
        self._closed = False
        self._last_stamp = 0  # of the message written last [ns]

    # -- public API ------------------------------------------------------------------

    @property
    def topics(self) -> list[str]:
        """The fully qualified names of the recorded topics."""
        return list(self._topics)

    @property
    def counts(self) -> dict[str, int]:
        """Messages written so far, per fully qualified topic name."""
        return {name: rec.count for name, rec in self._topics.items()}

    @property
    def types(self) -> dict[str, str | None]:
        """Message type of each topic (``None`` while still unknown)."""
        return {name: rec.msgtype for name, rec in self._topics.items()}

    def matched(self, topic: str) -> int:
        """Return how many publishers the subscription of ``topic`` is matched with.

        Matched, not merely seen on the graph: from then on it receives what they publish.
        """
        rec = self._topics.get(self.node.resolve_topic_name(topic))
        if rec is None or rec.subscription is None:
            return 0
        return rec.subscription.get_publisher_count()

    def start(self) -> None:
        """Create the bag and subscribe to every topic of known type."""
        if self._started:
            raise RuntimeError('BagRecorder.start() called twice')
        self._started = True
        self._writer.open()
        if self._storage == StoragePlugin.MCAP:
            self._flusher = _ChunkFlusher(self._writer.storage)
            self._flusher.flush()  # the MCAP magic and header: a file to reindex from now on
            lock_recording(self._writer.storage.bio)  # --reindex refuses a live recording
            if self.chunk_interval is not None:
                self._chunk_timer = self.node.create_timer(
                    self.chunk_interval, self._flush_chunk,
                    clock=Clock(clock_type=ClockType.STEADY_TIME))
        for rec in list(self._topics.values()):
            self._subscribe(rec)
        if any(rec.subscription is None for rec in self._topics.values()):
            self._timer = self.node.create_timer(DISCOVERY_PERIOD, self._discover)

    def drain(self, executor: Executor, *, quiet: float = 0.2, timeout: float = 3.0) -> int:
        """Spin ``executor`` until no message has arrived for ``quiet`` seconds.

        Call it after the publishers stopped (or after a signal) and before :meth:`close`, so
        that the messages already queued in the subscriptions reach the bag. Returns the
        number of messages taken while draining. Quiet means both ``quiet`` seconds and as
        many spins of 20 ms without a message (ten by default): on a loaded machine the
        process can be descheduled for longer than ``quiet`` with messages still queued,
        which the clock alone would take for silence (seen in-process on 2 cores at a load
        of 8). If the publishers keep publishing, it stops after ``timeout`` seconds (3 s:
        below the 5 s after which ``ros2 launch`` escalates SIGINT to SIGTERM); the
        EventsExecutor takes some 40 000 queued messages a second (measured), so a full
        10 000-message queue drains in a quarter of a second.
        """
        period = min(0.02, quiet)
        spins = max(1, round(quiet / period))
        total = sum(self.counts.values())
        taken = 0
        deadline = time.monotonic() + timeout
        idle_since = time.monotonic()
        empty = 0
        while time.monotonic() < deadline and (
                empty < spins or time.monotonic() - idle_since < quiet):
            executor.spin_once(timeout_sec=period)
            now_total = sum(self.counts.values())
            if now_total != total:
                taken += now_total - total
                total = now_total
                idle_since = time.monotonic()
                empty = 0
            else:
                empty += 1
        return taken

    def stop(self, signal_ns: int | None = None, *, quiet: float = STOP_QUIET,
             timeout: float = STOP_TIMEOUT) -> tuple[int, int]:
        """Take what was published up to ``signal_ns``, leave out the rest; spin no more.

        For the end of a recording while the publishers go on (a signal): from now on no
        callback writes, and the subscriptions are read directly (rcl's take, which gives
        each message's source and reception timestamps; no executor is spun, so call it
        after the last ``spin_once`` and before :meth:`close`). A message is written if it
        was published (source timestamp, the publisher's system clock) at or before
        ``signal_ns`` (``time.time_ns()`` by default), stamped with its reception time (or the
        stamp written last, if later: the order of arrival is kept); later ones are taken and
        dropped. It keeps taking until no message published before the signal came for
        ``quiet`` seconds (and as many polls of 20 ms), ``timeout`` seconds after
        ``signal_ns`` at the most. Returns ``(written, left_out)``.
        """
        cut = time.time_ns() if signal_ns is None else int(signal_ns)
        with self._lock:
            self._stopped = True  # a callback of an executor spun after this writes nothing
        # The signal time on the monotonic clock (the deadline), from the system-clock stamp.
        deadline = time.monotonic() - (time.time_ns() - cut) * 1e-9 + timeout
        period = min(0.02, quiet)
        polls = max(1, round(quiet / period))
        written = left_out = empty = 0
        last_kept = time.monotonic()
        subs = [(rec, rec.subscription) for rec in self._topics.values()
                if rec.subscription is not None]
        while True:
            kept = 0
            for rec, sub in subs:
                while True:
                    with sub.handle:
                        taken = sub.handle.take_message(sub.msg_type, True)
                    if taken is None:
                        break
                    data, info = taken
                    received = info.get('received_timestamp') or time.time_ns()
                    sent = info.get('source_timestamp') or received
                    if sent > cut:
                        left_out += 1
                        continue
                    self._write(rec, received, data)
                    kept += 1
            written += kept
            now = time.monotonic()
            if kept:
                last_kept, empty = now, 0
            else:
                empty += 1
            if now >= deadline or (empty >= polls and now - last_kept >= quiet):
                return written, left_out
            time.sleep(period)

    def close(self) -> dict[str, int]:
        """Stop the subscriptions and close the bag; return the count per topic.

        Topics that never received a message are still listed in the bag (count 0), with
        the QoS their publishers offer now, if any. Safe to call more than once.
        """
        with self._lock:
            if self._closed:
                return self.counts
            self._closed = True
        for timer in (self._timer, self._chunk_timer):
            if timer is not None:
                self.node.destroy_timer(timer)
        self._timer = self._chunk_timer = None
        for rec in self._topics.values():
            if rec.subscription is not None:
                self.node.destroy_subscription(rec.subscription)
                rec.subscription = None
        if self._started:
            with self._lock:
                for rec in self._topics.values():
                    if rec.connection is None and rec.msgtype is not None:
                        rec.connection = self._add_connection(rec)
                self._writer.close()
        if self._own_node:
            self.node.destroy_node()
        return self.counts

    def __enter__(self) -> BagRecorder:
        """Start recording (``with BagRecorder(...) as recorder:``)."""
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the bag, also when the block raised: what was received is kept."""
        self.close()

    # -- internals -------------------------------------------------------------------

    def _known_type(self, given: str, resolved: str) -> str | None:
        """Type of ``given`` from the contract table, matching relative names by suffix."""
        if given in self._types:
            return self._types[given]
        if resolved in self._types:
            return self._types[resolved]
        namespace = self.node.get_namespace().rstrip('/')
        if resolved.startswith(namespace + '/'):
            return self._types.get(resolved[len(namespace) + 1:])
        return None

    def _publishers(self, rec: _Topic):
        return self.node.get_publishers_info_by_topic(rec.name)

    def _subscription_qos(self, rec: _Topic) -> QoSProfile:
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        offered = [info.qos_profile for info in self._publishers(rec)]
        if offered and all(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in offered):
            qos.reliability = ReliabilityPolicy.BEST_EFFORT
        if offered and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered):
            qos.durability = DurabilityPolicy.TRANSIENT_LOCAL
        return qos

    def _subscribe(self, rec: _Topic) -> bool:
        if rec.msgtype is None:
            types = {info.topic_type for info in self._publishers(rec)}
            if not types:
                return False
            rec.msgtype = sorted(types)[0]
            if len(types) > 1:
                self.node.get_logger().warning(
                    f'{rec.name} is published with several types {sorted(types)}; '
                    f'recording {rec.msgtype}')
        if rec.msgtype not in _TYPESTORE.types:
            self.node.get_logger().error(
                f'{rec.name}: type {rec.msgtype} is not in the rosbags Jazzy typestore; '
                'not recorded')
            rec.msgtype = None
            rec.subscription = None
            self._topics.pop(rec.name)
            return False
        qos = self._subscription_qos(rec)
        with self._lock:
            if self._publishers(rec):
                rec.connection = self._add_connection(rec)
        rec.subscription = self.node.create_subscription(
            _message_class(rec.msgtype), rec.name, self._callback(rec), qos, raw=True)
        self.node.get_logger().info(f"Subscribed to topic '{rec.name}' ({rec.msgtype})")
        return True

    def _discover(self) -> None:
        pending = [rec for rec in self._topics.values() if rec.subscription is None]
        for rec in pending:
            self._subscribe(rec)
        if self._timer is not None and all(
                rec.subscription is not None for rec in self._topics.values()):
            self.node.destroy_timer(self._timer)
            self._timer = None

    def _flush_chunk(self) -> None:
        with self._lock:
            if not self._closed:
                self._flusher.flush()

    def _add_connection(self, rec: _Topic) -> Connection:
        """Add the topic to the bag with the QoS its publishers offer (lock held)."""
        offered = [bag_qos(info.qos_profile) for info in self._publishers(rec)]
        return self._writer.add_connection(
            rec.name, rec.msgtype, typestore=_TYPESTORE, serialization_format='cdr',
            offered_qos_profiles=offered)

    def _callback(self, rec: _Topic):
        lock = self._lock
        writer = self._writer
        flusher = self._flusher

        def on_message(data: bytes) -> None:
            stamp = time.time_ns()
            with lock:
                if self._closed or self._stopped:
                    return
                if rec.connection is None:
                    rec.connection = self._add_connection(rec)
                self._last_stamp = stamp
                writer.write(rec.connection, stamp, data)
                rec.count += 1
                if flusher is not None:
                    flusher.after_write()

        return on_message

    def _write(self, rec: _Topic, received: int, data: bytes) -> None:
        """Write one message taken by :meth:`stop`, stamped with its reception time.

        Never before the stamp written last (a callback's, taken later than the message was
        received): the bag, read in stamp order, keeps the order the messages arrived in.
        """
        with self._lock:
            if self._closed:
                return
            if rec.connection is None:
                rec.connection = self._add_connection(rec)
            stamp = self._last_stamp = max(received, self._last_stamp)
            self._writer.write(rec.connection, stamp, data)
            rec.count += 1
            if self._flusher is not None:
                self._flusher.after_write()


def format_counts(recorder: BagRecorder) -> str:
    """Summary of a closed recording, one line per topic, like ``ros2 bag info`` lists it."""
    counts = recorder.counts
    lines = [f'Bag {recorder.path}: {sum(counts.values())} messages, {len(counts)} topics']
    width = max((len(name) for name in counts), default=0)
    for name, msgtype in recorder.types.items():
        lines.append(f'  Topic: {name:<{width}} | Type: {msgtype or "(never seen)"} | '
                     f'Count: {counts[name]} | Serialization Format: cdr')
    return '\n'.join(lines)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog='beatup_record',
        description='Record topics into a rosbag2 bag (MCAP storage) from the serialized '
                    'messages, with the QoS each publisher offers. Stop with Ctrl-C (SIGINT) '
                    'or SIGTERM: the bag is closed and the count per topic printed.',
        epilog='Relative topic names resolve in the node namespace: '
               '--ros-args -r __ns:=/loom2 records the loom in /loom2. After a SIGKILL '
               '(no metadata.yaml, MCAP file not closed), beatup_record --reindex BAG '
               'recovers every message written to the file: all but those of the last '
               '--chunk-interval seconds.')
    parser.add_argument('-o', '--output', type=Path, default=None,
                        help='bag folder to create (must not exist); default '
                             'rosbag2_YYYY_MM_DD-HH_MM_SS as ros2 bag record names it')
    parser.add_argument('topics', nargs='*', default=list(DEFAULT_TOPICS),
                        help=f'topics to record (default: {" ".join(DEFAULT_TOPICS)})')
    parser.add_argument('-s', '--storage', choices=('mcap', 'sqlite3'), default='mcap',
                        help='storage plugin (default: mcap)')
    parser.add_argument('--chunk-interval', type=_positive, default=CHUNK_INTERVAL,
                        metavar='SECONDS',
                        help='mcap: write the open chunk to the file at least this often, '
                             'which bounds what a SIGKILL loses (default: '
                             f'{CHUNK_INTERVAL:g}; chunks are also written at 1 MiB)')
    add_nice_argument(parser)
    parser.add_argument('--reindex', type=Path, metavar='BAG', default=None,
                        help='do not record: make the MCAP bag folder BAG, left unclosed by '
                             'a killed recorder, a whole bag again (the equivalent of ros2 '
                             'bag reindex plus mcap recover); the original file is kept as '
                             '<name>.mcap.truncated')
    return parser


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f'must be positive, not {text}')
    return value


def _format_reindex(result: ReindexResult) -> str:
    """Summary of a :func:`~beatup_control.tools.bagrepair.reindex`, counted as ros2 bag info."""
    counts = result.counts
    scan = result.scan
    if scan is None:
        head = f'{result.bag} opens as a bag already: left as it is'
    else:
        head = (f'Reindexed {result.bag}: {sum(counts.values())} messages recovered from '
                f'{scan.chunks} complete chunks'
                + (f' and {scan.partial} from a chunk cut short' if scan.partial else '')
                + f'; complete records up to byte {scan.kept} of {scan.size} ({scan.stop}); '
                  f'original kept as {result.original.name}')
    width = max((len(name) for name in counts), default=0)
    lines = [head] + [f'  Topic: {name:<{width}} | Type: {result.types[name]} | '
                      f'Count: {count} | Serialization Format: cdr'
                      for name, count in counts.items()]
    return '\n'.join(lines)


def _reindex_main(bag: Path) -> int:
    try:
        result = reindex(bag)
    except BagRepairError as exc:
        print(f'beatup_record --reindex: {exc}', file=sys.stderr)
        return 1
    print(_format_reindex(result), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``beatup_record``."""
    argv = list(sys.argv if argv is None else argv)
    args = _parser().parse_args(remove_ros_args(argv)[1:])
    if args.reindex is not None:
        return _reindex_main(args.reindex)
    refused = yield_cpu(args.nice)
    if refused:
        print(f'beatup_record: {refused}', file=sys.stderr)
        return 2
    output = args.output or Path(
        datetime.datetime.now().strftime('rosbag2_%Y_%m_%d-%H_%M_%S'))
    if output.exists():
        print(f'beatup_record: {output} exists already, not overwriting', file=sys.stderr)
        return 2

    stop = threading.Event()
    signalled: list[int] = []  # time.time_ns() of the first signal

    def on_signal(_signum, _frame) -> None:
        if not signalled:
            signalled.append(time.time_ns())
        stop.set()  # further signals change nothing: the bag is being closed

    # rclpy's own handlers would shut the context down at once, before the queued messages
    # are taken: install ours instead and keep the context alive until the bag is closed.
    context = Context()
    dds.configure()  # the transports of every beatup executable (docs/realtime.md)
    rclpy.init(args=argv, context=context, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = rclpy.create_node('beatup_record', context=context)
    executor = make_executor(context)
    executor.add_node(node)
    recorder = BagRecorder(node, output, args.topics,
                           storage=StoragePlugin[args.storage.upper()],
                           chunk_interval=args.chunk_interval)
    try:
        recorder.start()
        # The set-up (rclpy, rosbags and its typestore: some 10^5 objects) out of the
        # collector's generations: collections while recording, and the final one at exit
        # (a quarter of a second, measured), scan only what the recording makes.
        gc.freeze()
        print(f'Recording to {output}: {" ".join(recorder.topics)}', flush=True)
        # A short timeout: the signal handler runs once spin_once returns, and notes the
        # time of the signal then (what was published until then counts as before it).
        while not stop.is_set() and context.ok():
            executor.spin_once(timeout_sec=0.01)
        t0 = time.monotonic()
        written, left_out = recorder.stop(signalled[0] if signalled else None)
        print(f'Stopping: {written} messages published before the signal taken after it, '
              f'{left_out} published later left out, in {time.monotonic() - t0:.2f} s',
              flush=True)
    finally:
        recorder.close()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(format_counts(recorder), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
