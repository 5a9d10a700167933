"""The pure checks of beatup_common.ros.messages (no node, no spinning)."""

import math

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
import pytest

from beatup_common.interfaces import BEATER_JOINT, SHAFT_JOINT
from beatup_common.ros import messages as ros_io
from beatup_common.ros.messages import (
    REASONS,
    Command,
    LoomState,
    Rejection,
    RejectionCounter,
    Watchdog,
    check_awaited_stamp,
    check_stamp,
    command_from_arrays,
    diagnostic_status,
    limit_effort,
    state_from_arrays,
)

MS = 1_000_000
LIMITS = dict(torque_limit=40.0, max_effort=1000.0)


def reason(result):
    assert isinstance(result, Rejection), result
    return result.reason


@pytest.mark.parametrize('names, position, velocity, effort, expected', [
    ([], [], [], [1.0], ros_io.MISSING_JOINT),
    (['elbow'], [], [], [1.0], ros_io.UNKNOWN_JOINT),
    ([SHAFT_JOINT], [], [], [1.0], ros_io.UNKNOWN_JOINT),
    ([BEATER_JOINT, 'elbow'], [], [], [1.0, 2.0], ros_io.UNKNOWN_JOINT),
    ([BEATER_JOINT, BEATER_JOINT], [], [], [1.0, 1.0], ros_io.DUPLICATE_JOINT),
    # the table's order: an unknown name wins over a duplicate named before it
    ([BEATER_JOINT, BEATER_JOINT, 'elbow'], [], [], [1.0, 1.0, 1.0], ros_io.UNKNOWN_JOINT),
    ([BEATER_JOINT], [], [], [], ros_io.LENGTH_MISMATCH),
    ([BEATER_JOINT], [], [], [1.0, 2.0], ros_io.LENGTH_MISMATCH),
    ([BEATER_JOINT], [0.0, 0.0], [], [1.0], ros_io.LENGTH_MISMATCH),
    ([BEATER_JOINT], [], [0.0, 1.0], [1.0], ros_io.LENGTH_MISMATCH),
    ([BEATER_JOINT], [], [], [math.nan], ros_io.NON_FINITE),
    ([BEATER_JOINT], [], [], [math.inf], ros_io.NON_FINITE),
    ([BEATER_JOINT], [], [], [-math.inf], ros_io.NON_FINITE),
    ([BEATER_JOINT], [], [], [1e12], ros_io.HUGE),
    ([BEATER_JOINT], [], [], [-1000.5], ros_io.HUGE),
])
def test_bad_command_is_refused_with_its_reason(names, position, velocity, effort, expected):
    result = command_from_arrays(names, position, velocity, effort, 0, **LIMITS)
    assert reason(result) == expected
    assert result.detail and expected in str(result)


def test_good_command_passes_and_ignores_position_and_velocity():
    result = command_from_arrays([BEATER_JOINT], [math.nan], [2.0], [3.5], 7 * MS, **LIMITS)
    assert result == Command(torque=3.5, requested=3.5, stamp_ns=7 * MS, clamped=False)


@pytest.mark.parametrize('effort, torque, clamped', [
    (40.0, 40.0, False), (-40.0, -40.0, False), (40.5, 40.0, True), (-999.0, -40.0, True),
    (1000.0, 40.0, True), (0.0, 0.0, False)])
def test_effort_between_limit_and_max_is_saturated(effort, torque, clamped):
    assert limit_effort(effort, **dict(torque_limit=40.0, max_effort=1000.0)) == (
        torque, clamped)
    result = command_from_arrays([BEATER_JOINT], [], [], [effort], 0, **LIMITS)
    assert (result.torque, result.requested, result.clamped) == (torque, effort, clamped)


def test_structure_is_checked_before_the_stamp():
    # A NaN command that is also from the future counts as non_finite: one reason each.
    result = command_from_arrays([BEATER_JOINT], [], [], [math.nan], 10 * MS, now_ns=0,
                                 max_age_ns=MS, **LIMITS)
    assert reason(result) == ros_io.NON_FINITE


@pytest.mark.parametrize('stamp, now, max_age, ahead, not_before, expected', [
    (10, 10, 5, 0, None, None),
    (5, 10, 5, 0, None, None),           # exactly at the timeout: still fresh
    (4, 10, 5, 0, None, ros_io.STALE),
    (11, 10, 5, 0, None, ros_io.FUTURE_STAMP),
    (11, 10, 5, 1, None, None),          # within the allowed lead
    (7, 10, 5, 0, 8, ros_io.STALE),      # older than the last accepted
    (8, 10, 5, 0, 8, None),
    (-10**12, 10, None, 0, None, None),  # no age limit
])
def test_check_stamp(stamp, now, max_age, ahead, not_before, expected):
    result = check_stamp(stamp, now, max_age_ns=max_age, max_ahead_ns=ahead,
                         not_before_ns=not_before)
    assert (None if result is None else result.reason) == expected


@pytest.mark.parametrize('stamp, expected', [
    (3 * MS, None), (2 * MS, ros_io.DUPLICATE), (1 * MS, ros_io.STALE),
    (4 * MS, ros_io.FUTURE_STAMP)])
def test_lockstep_accepts_only_the_awaited_stamp(stamp, expected):
    result = check_awaited_stamp(stamp, 3 * MS, 2 * MS)
    assert (None if result is None else result.reason) == expected
    via_command = command_from_arrays([BEATER_JOINT], [], [], [1.0], stamp, awaited_ns=3 * MS,
                                      previous_ns=2 * MS, **LIMITS)
    assert (via_command.reason if isinstance(via_command, Rejection) else None) == expected


def test_realtime_age_and_order_through_command_from_arrays():
    ok = command_from_arrays([BEATER_JOINT], [], [], [1.0], 95 * MS, now_ns=100 * MS,
                             max_age_ns=50 * MS, not_before_ns=90 * MS, **LIMITS)
    assert isinstance(ok, Command)
    stale = command_from_arrays([BEATER_JOINT], [], [], [1.0], 40 * MS, now_ns=100 * MS,
                                max_age_ns=50 * MS, **LIMITS)
    assert reason(stale) == ros_io.STALE
    future = command_from_arrays([BEATER_JOINT], [], [], [1.0], 101 * MS, now_ns=100 * MS,
                                 max_age_ns=50 * MS, **LIMITS)
    assert reason(future) == ros_io.FUTURE_STAMP


def test_state_decode_any_joint_order_and_extra_joints():
    names = ['elbow', SHAFT_JOINT, BEATER_JOINT]
    result = state_from_arrays(names, [9.0, 6.5, 0.1], [math.nan, 31.4, -2.0],
                               [0.0, 0.0, 3.0], 5 * MS)
    assert result == LoomState(0.1, -2.0, 3.0, 6.5, 31.4, 5 * MS)


def test_state_decode_without_effort_gives_nan_effort():
    result = state_from_arrays([BEATER_JOINT, SHAFT_JOINT], [0.1, 0.2], [0.3, 0.4], [], 0)
    assert math.isnan(result.beater_effort) and result.shaft_velocity == 0.4


@pytest.mark.parametrize('names, position, velocity, effort, expected', [
    ([BEATER_JOINT], [0.0], [0.0], [0.0], ros_io.MISSING_JOINT),
    ([BEATER_JOINT, SHAFT_JOINT], [0.0], [0.0, 0.0], [], ros_io.LENGTH_MISMATCH),
    ([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [], [], ros_io.LENGTH_MISMATCH),
    ([BEATER_JOINT, SHAFT_JOINT], [math.nan, 0.0], [0.0, 0.0], [], ros_io.NON_FINITE),
    ([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, math.inf], [], ros_io.NON_FINITE),
    ([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 0.0], [math.nan, 0.0],
     ros_io.NON_FINITE),
    ([BEATER_JOINT, SHAFT_JOINT, SHAFT_JOINT], [0.0] * 3, [0.0] * 3, [],
     ros_io.DUPLICATE_JOINT),
])
def test_bad_state_is_refused(names, position, velocity, effort, expected):
    assert reason(state_from_arrays(names, position, velocity, effort, 0)) == expected


def test_state_stamp_checked_when_a_clock_is_given():
    args = ([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 0.0], [0.0, 0.0])
    assert reason(state_from_arrays(*args, 0, now_ns=100 * MS, max_age_ns=10 * MS)) == (
        ros_io.STALE)
    assert isinstance(state_from_arrays(*args, 95 * MS, now_ns=100 * MS, max_age_ns=10 * MS),
                      LoomState)


def test_messages_round_trip_through_the_decoders():
    msg = ros_io.fill_state(ros_io.new_state_message(), 1_500_000_123, 0.1, -2.0, 3.0, 7.5,
                            31.4)
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_123)
    assert ros_io.decode_state(msg) == LoomState(0.1, -2.0, 3.0, 7.5, 31.4, 1_500_000_123)
    cmd = ros_io.fill_command(ros_io.new_command_message(), 42, -5.0)
    assert list(cmd.position) == [] and list(cmd.velocity) == []
    assert ros_io.decode_command(cmd, **LIMITS) == Command(-5.0, -5.0, 42, False)


@pytest.mark.parametrize('ns', [0, 1, 999_999_999, 1_000_000_000, 1_797_000_000_123_456_789])
def test_stamp_conversion_round_trips(ns):
    assert ros_io.stamp_to_ns(ros_io.ns_to_stamp(ns)) == ns
    out = Time()
    assert ros_io.ns_to_stamp(ns, out) is out


def test_rejection_counter_counts_by_reason():
    counter = RejectionCounter()
    assert counter.as_dict() == {r: 0 for r in REASONS} and counter.total == 0
    counter.add(Rejection(ros_io.STALE, 'old'))
    counter.add(ros_io.STALE)
    counter.add(Rejection(ros_io.HUGE, 'big'))
    assert counter[ros_io.STALE] == 2 and counter[ros_io.HUGE] == 1 and counter.total == 3
    assert counter.last == Rejection(ros_io.HUGE, 'big')
    kv = counter.key_values()
    assert kv['rejected_stale'] == 2 and kv['rejected_total'] == 3
    assert set(kv) == {f'rejected_{r}' for r in REASONS} | {'rejected_total'}


def test_watchdog_trips_after_timeout_and_recovers():
    wd = Watchdog(timeout_ns=50)
    assert wd.update(0) and not wd.fed and wd.trips == 0  # nothing yet: tripped, no trip
    wd.feed(10)
    assert not wd.update(60) and wd.age_ns(60) == 50      # exactly at the timeout
    assert wd.update(61) and wd.trips == 1
    assert wd.update(70) and wd.trips == 1                # still the same trip
    wd.feed(65)
    wd.feed(20)                                           # an older stamp never rewinds
    assert wd.last_ns == 65 and not wd.update(70)
    assert wd.update(200) and wd.trips == 2


@pytest.mark.parametrize('level, expected', [
    (0, b'\x00'), ('WARN', b'\x01'), ('error', b'\x02'), (DiagnosticStatus.STALE, b'\x03')])
def test_diagnostic_status(level, expected):
    status = diagnostic_status('/loom_sim', level, 'msg', {'a': 1.23456789, 'b': True,
                                                           'c': 'x', 'd': 3},
                               hardware_id='hw')
    assert status.level == expected and status.name == '/loom_sim'
    assert status.message == 'msg' and status.hardware_id == 'hw'
    assert [(kv.key, kv.value) for kv in status.values] == [
        ('a', '1.23457'), ('b', 'true'), ('c', 'x'), ('d', '3')]


def test_diagnostic_status_refuses_a_bad_level():
    with pytest.raises(ValueError, match='not 0..3'):
        diagnostic_status('/x', 7, 'bad')
