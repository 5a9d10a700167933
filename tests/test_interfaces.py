"""Names, QoS and the impact message of beatup_common.interfaces match docs/CONTRACT.md."""

import math

import pytest
from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
from std_msgs.msg import Float64MultiArray

from beatup_common import interfaces as itf
from beatup_sim.model import ImpactRecord

RECORD = ImpactRecord(time=1.2345, pick=6, tau=0.8, velocity_before=3.1,
                      velocity_after=-4.8, impulse=-0.1185)


def test_names_are_relative_except_clock_and_diagnostics():
    assert itf.STATE_JOINTS == ('beater_joint', 'main_shaft_joint')
    assert itf.COMMAND_JOINTS == ('beater_joint',)
    for name in (itf.JOINT_STATES, itf.JOINT_COMMANDS, itf.EFFORT_COMMANDS, itf.IMPACT,
                 itf.REFERENCE):
        assert not name.startswith('/'), name
    assert (itf.CLOCK, itf.DIAGNOSTICS) == ('/clock', '/diagnostics')


@pytest.mark.parametrize('topic, depth', [
    ('joint_states', 10), ('joint_commands', 10), ('effort_controller/commands', 10),
    ('beater/impact', 1000), ('beater/reference', 200), ('/clock', 1), ('/diagnostics', 10)])
def test_qos_as_in_the_contract(topic, depth):
    qos = itf.QOS[topic]
    assert qos.reliability == ReliabilityPolicy.RELIABLE
    assert qos.history == HistoryPolicy.KEEP_LAST and qos.depth == depth
    assert qos.durability == DurabilityPolicy.VOLATILE


def test_impact_message_layout_and_round_trip():
    msg = itf.encode_impact(RECORD)
    assert list(msg.data) == [1.2345, 6.0, 0.8, 3.1, -4.8, -0.1185]
    (dim,) = msg.layout.dim
    assert (dim.label, dim.size, dim.stride) == (
        'time,pick,tau,velocity_before,velocity_after,impulse', 6, 6)
    assert itf.decode_impact(msg) == RECORD


def test_impact_message_reused_in_place_with_a_time_offset():
    msg = itf.encode_impact(RECORD)
    again = itf.encode_impact(RECORD._replace(pick=7), msg, time_offset=100.0)
    assert again is msg
    decoded = itf.decode_impact(msg)
    assert decoded.pick == 7 and decoded.time == pytest.approx(101.2345)


@pytest.mark.parametrize('data, label, match', [
    ([1.0] * 5, None, 'carries 5 values'),
    ([1.0] * 6, 'a,b', 'layout label'),
    ([1.0, math.nan, 0.8, 1.0, 1.0, 1.0], None, 'non-finite'),
])
def test_decode_impact_refuses_malformed_messages(data, label, match):
    msg = itf.encode_impact(RECORD)
    bad = Float64MultiArray(layout=msg.layout, data=data)
    if label is not None:
        bad.layout.dim[0].label = label
    with pytest.raises(ValueError, match=match):
        itf.decode_impact(bad)
