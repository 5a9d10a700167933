"""FastLogger: the record rclpy's logger writes, without its per-call frame inspection."""

from __future__ import annotations

import inspect
import os

from rcl_interfaces.msg import Log
import rclpy
from rclpy.logging import LoggingSeverity
from rclpy.qos import DurabilityPolicy, QoSProfile
from rosutil import ros_session

from beatup_common.ros.fastlog import FastLogger


def test_the_record_on_rosout_names_the_caller_and_the_throttle_holds():
    with ros_session() as ros:
        node = ros.add(rclpy.create_node('fastlog_talker', context=ros.context))
        listener = ros.add(rclpy.create_node('fastlog_listener', context=ros.context))
        got: list[Log] = []
        listener.create_subscription(
            Log, '/rosout', lambda m: got.append(m) if m.name == node.get_logger().name
            else None, QoSProfile(depth=100, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        assert ros.spin_until(lambda: listener.count_publishers('/rosout') >= 2, 10.0)
        log = FastLogger(node.get_logger())
        node.get_logger().set_level(LoggingSeverity.INFO)
        assert log.info('plain')
        line_info = inspect.currentframe().f_lineno - 1
        assert not log.debug('below the level')
        results = []
        for _ in range(3):
            results.append(log.warning('throttled', 60.0))
            line_warn = inspect.currentframe().f_lineno - 1
        assert results == [True, False, False]
        assert log.error('after')
        assert ros.spin_until(lambda: len(got) >= 3, 10.0)
        ros.spin_for(0.2)
    assert [(m.msg, m.level) for m in got] == [('plain', Log.INFO), ('throttled', Log.WARN),
                                               ('after', Log.ERROR)]
    here = os.path.abspath(__file__)
    fn = 'test_the_record_on_rosout_names_the_caller_and_the_throttle_holds'
    assert {(m.file, m.function) for m in got} == {(here, fn)}
    assert (got[0].line, got[1].line) == (line_info, line_warn)


def test_it_agrees_with_rclpy_on_what_is_enabled():
    with ros_session() as ros:
        node = ros.add(rclpy.create_node('fastlog_levels', context=ros.context))
        logger = node.get_logger()
        log = FastLogger(logger)
        logger.set_level(LoggingSeverity.ERROR)
        assert not log.warning('hidden') and not log.info('hidden')
        assert log.error('shown')
