"""beatup_record writes a valid rosbag2 bag holding every message it received.

In-process: a publisher node and the recorder share one context and one executor; the bag
reads back with rosbags with every message, byte for byte, under the contract's types and
the QoS the publishers offered. As a process: the CLI is stopped with SIGINT and with SIGTERM
right after a burst of messages, and every message published must be in the closed bag;
stopped while the publisher goes on, it must exit promptly with every message published
before the signal and none published (or stamped) later than a margin after it; it
is killed with SIGKILL mid-run, and ``reindex`` must recover every message published more
than the chunk interval (plus a slack) before the kill, each equal to the one published.
``beatup_control.tools.bagrepair`` alone: bags written with rosbags and cut at many places give
back every complete chunk, and the complete messages of a chunk cut short, and nothing else.
"""

from __future__ import annotations

from collections import Counter
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import pytest
import rclpy
from rclpy.context import Context
from rclpy.duration import Duration
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
import yaml

from beatup_common.ros.executors import EXECUTORS, make_executor
from beatup_control.tools import bagrepair
from beatup_control.tools.record import CHUNK_INTERVAL, CONTRACT_TYPES, DEFAULT_TOPICS, BagRecorder
from beatup_control.tools.record import main as record_main

TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


@pytest.fixture
def context():
    ctx = Context()
    rclpy.init(context=ctx)
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


def joint_state(k: int) -> JointState:
    msg = JointState()
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 1_000_000, 1_000_000_000)
    msg.name = ['beater_joint', 'main_shaft_joint']
    msg.position, msg.velocity, msg.effort = [1e-3 * k, 0.0314 * k], [0.5, 31.4], [0.1 * k, 0.0]
    return msg


def command(k: int) -> JointState:
    msg = JointState()
    msg.header.stamp = joint_state(k).header.stamp
    msg.name, msg.effort = ['beater_joint'], [0.2 * k]
    return msg


def impact(k: int) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(
        label='time,pick,tau,velocity_before,velocity_after,impulse', size=6, stride=6)]
    msg.data = [0.2 * k, float(k), 0.8, 1.0 + k, -2.0, -0.045]
    return msg


def reference(k: int) -> JointTrajectory:
    msg = JointTrajectory()
    msg.header.stamp = joint_state(k).header.stamp
    msg.joint_names = ['beater_joint']
    msg.points = [JointTrajectoryPoint(positions=[0.01 * k], velocities=[0.1],
                                       accelerations=[1.0], effort=[2.0]),
                  JointTrajectoryPoint(positions=[0.01 * k + 1e-3], velocities=[0.2],
                                       accelerations=[3.0], effort=[4.0])]
    return msg


def diagnostics(k: int) -> DiagnosticArray:
    msg = DiagnosticArray()
    msg.header.stamp = joint_state(k).header.stamp
    msg.status = [DiagnosticStatus(level=DiagnosticStatus.OK, name='/loom_sim', message='ok',
                                   values=[KeyValue(key='picks', value=str(k))])]
    return msg


#: topic -> (message class, factory); every contract type the recorder records by default.
MESSAGES = {
    'joint_states': (JointState, joint_state),
    'joint_commands': (JointState, command),
    'beater/impact': (Float64MultiArray, impact),
    'beater/reference': (JointTrajectory, reference),
    '/diagnostics': (DiagnosticArray, diagnostics),
}
assert set(MESSAGES) == set(DEFAULT_TOPICS)


def spin_until(executor, predicate, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        executor.spin_once(timeout_sec=0.01)
    return predicate()


def read_back(bag: Path) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    with Reader(bag) as reader:
        for conn, _stamp, raw in reader.messages():
            TYPESTORE.deserialize_cdr(raw, conn.msgtype)  # every message decodes with rosbags
            out.setdefault(conn.topic, []).append(bytes(raw))
        out['_types'] = {c.topic: c.msgtype for c in reader.connections}
        out['_qos'] = {c.topic: c.ext.offered_qos_profiles for c in reader.connections}
    return out


def recorder_process(bag: Path, namespace: str, *args: str) -> subprocess.Popen:
    """Start ``beatup_record`` on joint_states and beater/impact in ``namespace``."""
    return subprocess.Popen(
        [sys.executable, '-m', 'beatup_control.tools.record', '-o', str(bag), 'joint_states',
         'beater/impact', *args, '--ros-args', '-r', f'__ns:={namespace}'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=bag.parent,
        env=dict(os.environ, PYTHONUNBUFFERED='1'))


def publish_paced(pub, make, n: int, rate: float, also=None) -> tuple[list, list[float]]:
    """Publish ``make(k)`` for k < n at ``rate`` [Hz]; return the messages and their times.

    ``also(k)`` runs after each publish (the impacts). Times are ``time.monotonic()``.
    """
    sent, times = [], []
    t0 = time.monotonic()
    for k in range(n):
        delay = t0 + k / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        sent.append(make(k))
        pub.publish(sent[-1])
        times.append(time.monotonic())
        if also is not None:
            also(k)
    return sent, times


@pytest.mark.parametrize('kind', EXECUTORS)
def test_in_process_recording_holds_every_message_with_types_and_qos(context, tmp_path, kind):
    n = 1000
    pub_node = rclpy.create_node('fake_loom', namespace='/loom2', context=context)
    executor = make_executor(context, kind)
    # A distinctive offered QoS on joint_states, to see it is discovered, not assumed.
    offered = {topic: QoSProfile(depth=n) for topic in MESSAGES}
    offered['joint_states'] = QoSProfile(depth=n, durability=DurabilityPolicy.TRANSIENT_LOCAL)
    pubs = {topic: pub_node.create_publisher(cls, topic, offered[topic])
            for topic, (cls, _) in MESSAGES.items()}
    recorder = BagRecorder(context, tmp_path / 'bag', namespace='/loom2')
    try:
        recorder.start()
        executor.add_node(pub_node)
        executor.add_node(recorder.node)
        assert spin_until(executor, lambda: all(p.get_subscription_count() for p in
                                                pubs.values()), 10.0)
        sent: dict[str, list] = {}
        for k in range(n):  # 1000 periods as fast as rclpy publishes: well above 1 kHz
            for topic, (_, make) in MESSAGES.items():
                if topic in ('joint_states', 'joint_commands', 'beater/reference') or k % 50 == 0:
                    msg = make(k)
                    pubs[topic].publish(msg)
                    sent.setdefault(topic, []).append(msg)
            executor.spin_once(timeout_sec=0)
        for pub in pubs.values():
            assert pub.wait_for_all_acked(Duration(seconds=5))
        # About 2300 messages are queued here; the SingleThreadedExecutor takes one a spin,
        # which on a loaded 2-core machine can take longer than the CLI's 3 s (seen: 917).
        recorder.drain(executor, timeout=30.0)
        expected = {pub_node.resolve_topic_name(t): m for t, m in sent.items()}
        assert recorder.counts == {t: len(m) for t, m in expected.items()}
    finally:
        recorder.close()
        executor.shutdown()
        pub_node.destroy_node()

    bag = read_back(tmp_path / 'bag')
    for topic, msgs in expected.items():
        relative = topic.removeprefix('/loom2/')
        cls = MESSAGES[relative][0]
        # Every message, in order, as published (CDR padding bytes may differ, so compare
        # the decoded messages).
        assert [deserialize_message(raw, cls) for raw in bag[topic]] == msgs, topic
        assert bag['_types'][topic] == CONTRACT_TYPES[relative]
        (qos,) = bag['_qos'][topic]
        assert qos.reliability == QosReliability.RELIABLE
        want = (QosDurability.TRANSIENT_LOCAL if relative == 'joint_states'
                else QosDurability.VOLATILE)
        assert qos.durability == want, topic
    meta = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['storage_identifier'] == 'mcap' and info['version'] == 9
    assert info['relative_file_paths'] == ['bag.mcap']
    by_name = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert {name: t['message_count'] for name, t in by_name.items()} == recorder.counts
    for name, t in by_name.items():
        assert t['topic_metadata']['type'] == bag['_types'][name]
        assert t['topic_metadata']['serialization_format'] == 'cdr'
        assert t['topic_metadata']['type_description_hash'].startswith('RIHS01_')
        (q,) = t['topic_metadata']['offered_qos_profiles']
        assert q['reliability'] == 'reliable'


def test_topics_of_unknown_type_are_recorded_once_discovered(context, tmp_path):
    node = rclpy.create_node('other', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    recorder = BagRecorder(context, tmp_path / 'bag', ['/chatter_state'])
    try:
        recorder.start()
        executor.add_node(recorder.node)
        assert recorder.types == {'/chatter_state': None}
        best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
        pub = node.create_publisher(JointState, '/chatter_state', best_effort)
        assert spin_until(executor, lambda: pub.get_subscription_count() > 0, 10.0)
        pub.publish(joint_state(1))
        assert spin_until(executor, lambda: recorder.counts['/chatter_state'] == 1, 5.0)
    finally:
        recorder.close()
        executor.shutdown()
        node.destroy_node()
    bag = read_back(tmp_path / 'bag')
    assert bag['_types'] == {'/chatter_state': 'sensor_msgs/msg/JointState'}
    assert bag['_qos']['/chatter_state'][0].reliability == QosReliability.BEST_EFFORT


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_cli_closes_the_bag_on_signal_with_every_published_message(context, tmp_path, signum):
    rate, paced, burst = 500.0, 500, 1500
    bag = tmp_path / 'bag'
    node = rclpy.create_node('fake_loom', namespace='/loom7', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    states = node.create_publisher(JointState, 'joint_states', QoSProfile(depth=paced + burst))
    impacts = node.create_publisher(Float64MultiArray, 'beater/impact', 100)
    proc = recorder_process(bag, '/loom7')  # after the publishers: discovery overlaps start-up
    try:
        assert proc.stdout.readline().startswith(f'Recording to {bag}')
        assert spin_until(executor, lambda: states.get_subscription_count() > 0
                          and impacts.get_subscription_count() > 0, 15.0)
        sent_impacts = []

        def impact_every_50(k: int) -> None:
            if k % 50 == 0:
                sent_impacts.append(impact(k))
                impacts.publish(sent_impacts[-1])

        # One second at the loom's pace, then a burst as fast as rclpy publishes, signalled
        # once the recorder's reader has acknowledged it: what the recorder has not taken
        # yet is in its queue. (Signalled at once, the burst was partly still on the wire,
        # and on a slow machine its tail came after the stop's bound of STOP_TIMEOUT: the
        # bounded stop is the next test's.)
        sent, _ = publish_paced(states, joint_state, paced, rate, impact_every_50)
        for k in range(paced, paced + burst):
            sent.append(joint_state(k))
            states.publish(sent[-1])
        assert states.wait_for_all_acked(Duration(seconds=15))
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, err
    got = read_back(bag)
    recorded = [deserialize_message(raw, JointState) for raw in got['/loom7/joint_states']]
    # Every message published, in order, as published: the drain took what was queued.
    assert recorded == sent[:len(recorded)]
    assert len(recorded) == paced + burst
    assert [deserialize_message(raw, Float64MultiArray)
            for raw in got['/loom7/beater/impact']] == sent_impacts
    assert re.search(rf'Topic: /loom7/joint_states +\| Type: sensor_msgs/msg/JointState \| '
                     rf'Count: {len(recorded)} ', out), out
    assert re.search(rf'Topic: /loom7/beater/impact +\| .* Count: {len(sent_impacts)} ', out), out
    assert sorted(p.name for p in bag.iterdir()) == ['bag.mcap', 'metadata.yaml']


#: Regression guards of a stop while the publisher goes on. Measured on this 2-core machine at
#: a load of 9 to 13 (10 runs, ``pytest -s tests/test_record.py -k stops_at_the``, which
#: prints them): the recorder exits 0.35 to 0.57 s after the signal; it holds nothing
#: published later than 1 ms after it, nothing stamped later than 3 ms after it. Before the
#: bounded stop it took 3 s and recorded all along.
STOP_EXIT_BOUND = 1.5  # [s] from the signal to the recorder's exit
STOP_MARGIN = 0.25  # [s] after the signal: nothing published or stamped later is in the bag


@pytest.mark.parametrize('signum', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_cli_stops_at_the_signal_while_the_publisher_goes_on(context, tmp_path, signum):
    rate = 1000.0  # [Hz], the loom's
    bag = tmp_path / 'bag'
    node = rclpy.create_node('fake_loom', namespace='/loom8', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    states = node.create_publisher(JointState, 'joint_states', QoSProfile(depth=1000))
    proc = recorder_process(bag, '/loom8')
    sent, published = [], []  # the messages, and time.time_ns() once each was published
    try:
        assert proc.stdout.readline().startswith(f'Recording to {bag}')
        assert spin_until(executor, lambda: states.get_subscription_count() > 0, 15.0)
        # One second at the loom's pace, the signal, and on at that pace until the recorder
        # has exited (5 s at most).
        t0 = time.monotonic()
        signal_ns = signal_at = exited_at = None
        k = 0
        while exited_at is None and (signal_at is None or time.monotonic() < signal_at + 5.0):
            delay = t0 + k / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            sent.append(joint_state(k))
            states.publish(sent[-1])
            published.append(time.time_ns())
            k += 1
            if k == round(rate) and signal_at is None:
                signal_ns, signal_at = time.time_ns(), time.monotonic()
                proc.send_signal(signum)
            if signal_at is not None and proc.poll() is not None:
                exited_at = time.monotonic()
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
    assert proc.returncode == 0, err
    assert exited_at is not None and exited_at - signal_at < STOP_EXIT_BOUND, (
        exited_at and exited_at - signal_at)
    recorded, stamps = [], []
    with Reader(bag) as reader:
        for _, stamp, raw in reader.messages():
            recorded.append(deserialize_message(bytes(raw), JointState))
            stamps.append(stamp)
    before = sum(t <= signal_ns for t in published)  # published before the signal was sent
    # Every message published before the signal, in order, and nothing published after the
    # margin (the publisher went on: messages after the signal exist).
    assert len(sent) > len(recorded) >= before >= round(rate)
    assert recorded == sent[:len(recorded)]
    late = [t for t in published[:len(recorded)] if t > signal_ns + STOP_MARGIN * 1e9]
    assert not late, (len(late), (late[0] - signal_ns) * 1e-9)
    assert max(stamps) <= signal_ns + STOP_MARGIN * 1e9, (max(stamps) - signal_ns) * 1e-9
    assert stamps == sorted(stamps)
    m = re.search(r'Stopping: (\d+) messages published before the signal taken after it, '
                  r'(\d+) published later left out', out)
    assert m, out
    assert re.search(rf'Topic: /loom8/joint_states +\| .* Count: {len(recorded)} ', out), out
    last_published = (published[len(recorded) - 1] - signal_ns) * 1e-6
    print(f'\nexit {exited_at - signal_at:.3f} s after the signal; {len(recorded) - before} '
          f'messages after it, the last published {last_published:.1f} ms and stamped '
          f'{(max(stamps) - signal_ns) * 1e-6:.1f} ms after it; {m.group(1)} taken by the '
          f'stop, {m.group(2)} left out')


def test_cli_help_and_refuses_an_existing_folder(tmp_path):
    run = subprocess.run([sys.executable, '-m', 'beatup_control.tools.record', '--help'],
                         capture_output=True, text=True, check=True)
    assert 'joint_states' in run.stdout and '__ns' in run.stdout
    run = subprocess.run(
        [sys.executable, '-m', 'beatup_control.tools.record', '-o', str(tmp_path)],
        capture_output=True, text=True)
    assert run.returncode == 2 and 'exists already' in run.stderr


#: Allowance on top of the chunk interval for what a SIGKILL loses [s]: the recorder's timer
#: latency and its lag behind the publisher, milliseconds on a quiet machine, up to 0.35 s
#: seen on this 2-core machine at a load of 9 (docs/recording.md, "Signals, and recovery
#: after SIGKILL").
KILL_SLACK = 0.5


@pytest.mark.parametrize('interval', [None, 0.25], ids=['default_1s', '0.25s'])
def test_cli_after_sigkill_reindex_recovers_all_but_the_last_chunk_interval(
        context, tmp_path, interval):
    rate, n = 500.0, 1000  # 2 s of joint_states at 500 Hz, an impact every 50th
    chunk_interval = CHUNK_INTERVAL if interval is None else interval
    bag = tmp_path / 'bag'
    node = rclpy.create_node('fake_loom', namespace='/loom8', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    states = node.create_publisher(JointState, 'joint_states', QoSProfile(depth=n))
    impacts = node.create_publisher(Float64MultiArray, 'beater/impact', 100)
    proc = recorder_process(bag, '/loom8',
                            *([] if interval is None else ['--chunk-interval', str(interval)]))
    try:
        assert proc.stdout.readline().startswith(f'Recording to {bag}')
        assert spin_until(executor, lambda: states.get_subscription_count() > 0
                          and impacts.get_subscription_count() > 0, 15.0)
        sent_impacts = []

        def impact_every_50(k: int) -> None:
            if k % 50 == 0:
                sent_impacts.append(impact(k))
                impacts.publish(sent_impacts[-1])

        sent, times = publish_paced(states, joint_state, n, rate, impact_every_50)
        proc.kill()
        killed_at, killed_ns = time.monotonic(), time.time_ns()
        proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
    assert proc.returncode == -signal.SIGKILL
    # What the kill leaves: an MCAP file, no metadata.yaml; not a bag for rosbags.
    assert [p.name for p in bag.iterdir()] == ['bag.mcap']
    assert not bagrepair.bag_opens(bag)
    with pytest.raises(FileNotFoundError, match='metadata'):
        Reader(bag)

    result = bagrepair.reindex(bag)
    assert result.scan is not None and not result.scan.closed
    assert sorted(p.name for p in bag.iterdir()) == ['bag.mcap', 'bag.mcap.truncated',
                                                     'metadata.yaml']
    got = read_back(bag)
    recorded = [deserialize_message(raw, JointState)
                for raw in got.get('/loom8/joint_states', [])]
    impacts_back = [deserialize_message(raw, Float64MultiArray)
                    for raw in got.get('/loom8/beater/impact', [])]
    # Every recovered message is the published one at its index: in order, none corrupt.
    assert recorded == sent[:len(recorded)]
    assert impacts_back == sent_impacts[:len(impacts_back)]
    # The bound: every message published more than chunk_interval + slack before the kill
    # (of 1000: at least 250 with the default 1 s, 625 with 0.25 s; none without the timer).
    window = chunk_interval + KILL_SLACK
    due = sum(t < killed_at - window for t in times)
    assert due >= n - rate * (window + 0.25)  # the publisher kept its pace: a real bound
    lost_window = killed_at - times[len(recorded)] if len(recorded) < n else 0.0
    assert len(recorded) >= due, f'{n - len(recorded)} lost: the last {lost_window:.3f} s'
    assert len(impacts_back) >= sum(t < killed_at - window for t in times[::50])
    assert result.counts == {'/loom8/joint_states': len(recorded),
                             '/loom8/beater/impact': len(impacts_back)}
    # On the recorder's own clock: the newest message on file was taken (receive stamp) at
    # most chunk_interval + slack before the kill, whatever the publisher's pace.
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    newest_ns = meta['starting_time']['nanoseconds_since_epoch'] + meta['duration']['nanoseconds']
    assert (killed_ns - newest_ns) * 1e-9 <= window
    # The rewritten bag keeps types, type hashes and QoS as a closed recording has them.
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in meta['topics_with_message_count']}
    assert topics['/loom8/joint_states']['type_description_hash'] == TYPESTORE.hash_rihs01(
        'sensor_msgs/msg/JointState')
    assert got['_types'] == {'/loom8/joint_states': 'sensor_msgs/msg/JointState',
                             '/loom8/beater/impact': 'std_msgs/msg/Float64MultiArray'}
    assert got['_qos']['/loom8/joint_states'][0].reliability == QosReliability.RELIABLE
    # metadata.yaml alone (what ros2 bag reindex writes) does not make the old file readable.
    alone = tmp_path / 'metadata_only'
    alone.mkdir()
    (bag / 'bag.mcap.truncated').rename(alone / 'bag.mcap')
    (alone / 'metadata.yaml').write_text((bag / 'metadata.yaml').read_text())
    with pytest.raises(ReaderError, match='magic'):
        Reader(alone).open()


# -- bagrepair alone: bags written with rosbags, truncated at known places --------------------

def closed_bag(path: Path, per_chunk: int = 40, n: int = 200):
    """Write a closed bag of ``n`` joint_states (an impact every 10th), a chunk per 40.

    Returns the messages as ``(topic, bytes)`` in write order, the number of messages
    written before each chunk boundary, and the file offset of each boundary (after the
    chunk's message index), the way BagRecorder's chunk interval closes them.
    """
    written, counts, ends = [], [], []
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
        states = writer.add_connection('/joint_states', 'sensor_msgs/msg/JointState',
                                       typestore=TYPESTORE)
        impacts = writer.add_connection('/beater/impact', 'std_msgs/msg/Float64MultiArray',
                                        typestore=TYPESTORE)
        for k in range(n):
            written.append(('/joint_states', serialize_message(joint_state(k))))
            writer.write(states, 1_000_000 * k, written[-1][1])
            if k % 10 == 0:
                written.append(('/beater/impact', serialize_message(impact(k))))
                writer.write(impacts, 1_000_000 * k + 1, written[-1][1])
            if (k + 1) % per_chunk == 0:
                writer.storage.close_chunk()
                counts.append(len(written))
                ends.append(writer.storage.bio.tell())
    return written, counts, ends


def bag_messages(bag: Path) -> list[tuple[str, bytes]]:
    with Reader(bag) as reader:
        return [(conn.topic, bytes(raw)) for conn, _, raw in reader.messages()]


def truncated_copy(source: Path, folder: Path, size: int, tail: bytes = b'') -> Path:
    folder.mkdir()
    data = source.read_bytes()[:size] + tail
    (folder / f'{folder.name}.mcap').write_bytes(data)
    return folder


def test_reindex_keeps_every_complete_chunk_and_message_at_any_truncation(tmp_path):
    written, counts, ends = closed_bag(tmp_path / 'whole')
    source = tmp_path / 'whole' / 'whole.mcap'
    data = source.read_bytes()
    header_end = 8 + 9 + int.from_bytes(data[9:17], 'little')  # magic, then the header record
    cuts = sorted({*ends, *(e + 1 for e in ends), *range(header_end, len(data), len(data) // 20),
                   len(data)})
    recovered_before = 0
    partial_seen = 0
    for cut in cuts:
        bag = truncated_copy(source, tmp_path / f'cut{cut}', cut)
        result = bagrepair.reindex(bag)
        got = bag_messages(bag)
        # What comes back is what was written, in order, from the start: nothing altered.
        assert got == written[:len(got)], cut
        complete = max([c for c, e in zip(counts, ends) if e <= cut], default=0)
        started = min([c for c, e in zip(counts, ends) if e > cut], default=len(written))
        assert complete <= len(got) <= started, cut  # every complete chunk, no invention
        if cut in ends or cut >= ends[-1]:
            assert len(got) == complete, cut
        assert len(got) >= recovered_before, cut  # a longer file never gives less
        recovered_before = len(got)
        partial_seen += result.scan.partial
        assert {t: c for t, c in result.counts.items() if c} == Counter(t for t, _ in got)
    assert recovered_before == len(written) == counts[-1]
    assert partial_seen > 0  # cuts inside a chunk gave its complete leading messages


def test_reindex_stops_at_a_zero_filled_tail_and_keeps_types_and_qos(tmp_path):
    written, counts, ends = closed_bag(tmp_path / 'whole')
    source = tmp_path / 'whole' / 'whole.mcap'
    bag = truncated_copy(source, tmp_path / 'zeros', ends[1], tail=bytes(4096))
    result = bagrepair.reindex(bag)
    assert bag_messages(bag) == written[:counts[1]]
    assert result.scan.chunks == 2 and 'opcode 0' in result.scan.stop
    assert result.scan.size - result.scan.kept == 4096
    assert result.original == bag / 'zeros.mcap.truncated'
    assert result.original.read_bytes() == source.read_bytes()[:ends[1]] + bytes(4096)
    with Reader(tmp_path / 'whole') as whole, Reader(bag) as repaired:
        def info(reader):
            return [(c.topic, c.msgtype, c.digest, c.msgdef, c.ext.offered_qos_profiles)
                    for c in reader.connections]
        assert info(repaired) == info(whole)


def test_reindex_leaves_a_whole_bag_and_refuses_what_is_not_one(tmp_path):
    written, _, _ = closed_bag(tmp_path / 'whole')
    before = sorted(p.name for p in (tmp_path / 'whole').iterdir())
    result = bagrepair.reindex(tmp_path / 'whole')
    assert result.scan is None and result.original is None
    assert result.counts == {'/joint_states': 200, '/beater/impact': 20}
    assert sorted(p.name for p in (tmp_path / 'whole').iterdir()) == before
    for name, content, match in [('empty', b'', 'empty'), ('text', b'hello world', 'magic'),
                                 ('header_cut', bagrepair.MAGIC + b'\x01\x1a', 'header')]:
        folder = tmp_path / name
        folder.mkdir()
        (folder / f'{name}.mcap').write_bytes(content)
        with pytest.raises(bagrepair.BagRepairError, match=match):
            bagrepair.reindex(folder)
        assert sorted(p.name for p in folder.iterdir()) == [f'{name}.mcap']  # untouched
    (tmp_path / 'two').mkdir()
    for name in ('a.mcap', 'b.mcap'):
        (tmp_path / 'two' / name).write_bytes(bagrepair.MAGIC)
    with pytest.raises(bagrepair.BagRepairError, match='2 .mcap files'):
        bagrepair.reindex(tmp_path / 'two')


def test_cli_reindex_prints_what_it_recovered(tmp_path, capsys):
    written, counts, ends = closed_bag(tmp_path / 'whole')
    bag = truncated_copy(tmp_path / 'whole' / 'whole.mcap', tmp_path / 'run', ends[2] + 100)
    assert record_main(['beatup_record', '--reindex', str(bag)]) == 0
    out = capsys.readouterr().out
    assert f'Reindexed {bag}: {counts[2]} messages recovered from 3 complete chunks' in out
    assert re.search(rf'Topic: /joint_states +\| Type: sensor_msgs/msg/JointState \| '
                     rf'Count: {sum(t == "/joint_states" for t, _ in written[:counts[2]])} ',
                     out), out
    assert record_main(['beatup_record', '--reindex', str(bag)]) == 0
    assert 'opens as a bag already' in capsys.readouterr().out
    assert record_main(['beatup_record', '--reindex', str(tmp_path / 'nothing')]) == 1
    assert 'not a bag folder' in capsys.readouterr().err


def test_reindex_refuses_a_bag_that_is_still_being_recorded(context, tmp_path):
    recorder = BagRecorder(context, tmp_path / 'live', ['joint_states'])
    recorder.start()
    try:
        with pytest.raises(bagrepair.BagRepairError, match='still being recorded'):
            bagrepair.reindex(tmp_path / 'live')
        assert [p.name for p in (tmp_path / 'live').iterdir()] == ['live.mcap']
    finally:
        recorder.close()
    assert bagrepair.reindex(tmp_path / 'live').scan is None  # closed: a bag, left alone
