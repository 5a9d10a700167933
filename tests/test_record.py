"""beatup_record writes a valid rosbag2 bag holding every message it received.

In-process: a publisher node and the recorder share one context and one executor; the bag
reads back with rosbags with every message, byte for byte, under the contract's types and
the QoS the publishers offered. As a process: the CLI is stopped with SIGINT and with SIGTERM
right after the publisher's messages were acknowledged by the recorder's reader (reliable
QoS: the acknowledgement means the sample sits in the recorder's subscription queue), and
every one of them must be in the closed bag.
"""

from __future__ import annotations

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
from rclpy.serialization import deserialize_message
from rosbags.interfaces import QosDurability, QosReliability
from rosbags.rosbag2 import Reader
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
import yaml

from beatup_control.record import CONTRACT_TYPES, DEFAULT_TOPICS, BagRecorder
from beatup_sim.executors import EXECUTORS, make_executor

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
        recorder.drain(executor)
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
def test_cli_closes_the_bag_on_signal_with_every_acknowledged_message(context, tmp_path,
                                                                      signum):
    acked, burst = 1500, 1500
    bag = tmp_path / 'bag'
    proc = subprocess.Popen(
        [sys.executable, '-m', 'beatup_control.record', '-o', str(bag), 'joint_states',
         'beater/impact', '--ros-args', '-r', '__ns:=/loom7'],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path,
        env=dict(os.environ, PYTHONUNBUFFERED='1'))
    node = rclpy.create_node('fake_loom', namespace='/loom7', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        assert proc.stdout.readline().startswith(f'Recording to {bag}')
        states = node.create_publisher(JointState, 'joint_states',
                                       QoSProfile(depth=acked + burst))
        impacts = node.create_publisher(Float64MultiArray, 'beater/impact', 1000)
        assert spin_until(executor, lambda: states.get_subscription_count() > 0
                          and impacts.get_subscription_count() > 0, 15.0)
        sent = []
        for k in range(acked):
            sent.append(joint_state(k))
            states.publish(sent[-1])
            if k % 100 == 0:
                impacts.publish(impact(k))
        # Acknowledged by the recorder's reader (reliable QoS): these must all be in the bag.
        assert states.wait_for_all_acked(Duration(seconds=10))  # ~3 s: DDS heartbeat period
        assert impacts.wait_for_all_acked(Duration(seconds=10))
        # A second burst, signalled at once: what the recorder took of it is in the queue
        # or on the wire when the signal lands, so the drain on shutdown brings it in.
        for k in range(acked, acked + burst):
            sent.append(joint_state(k))
            states.publish(sent[-1])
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
    # Every acknowledged message, and of the rest a gapless prefix: nothing received lost.
    assert len(recorded) >= acked
    assert recorded == sent[:len(recorded)]
    assert len(got['/loom7/beater/impact']) == acked // 100
    assert re.search(rf'Topic: /loom7/joint_states +\| Type: sensor_msgs/msg/JointState \| '
                     rf'Count: {len(recorded)} ', out), out
    assert re.search(rf'Topic: /loom7/beater/impact +\| .* Count: {acked // 100} ', out), out
    assert (bag / 'metadata.yaml').is_file() and (bag / 'bag.mcap').is_file()


def test_cli_help_and_refuses_an_existing_folder(tmp_path):
    run = subprocess.run([sys.executable, '-m', 'beatup_control.record', '--help'],
                         capture_output=True, text=True, check=True)
    assert 'joint_states' in run.stdout and '__ns' in run.stdout
    run = subprocess.run([sys.executable, '-m', 'beatup_control.record', '-o', str(tmp_path)],
                         capture_output=True, text=True)
    assert run.returncode == 2 and 'exists already' in run.stderr
