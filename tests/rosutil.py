"""Helpers shared by the in-process node tests (tests/test_loom_node.py, test_controller_node.py).

A :class:`Ros` session owns a private ``rclpy.context.Context``, one executor and the nodes to
tear down; it is driven by bounded ``spin_once`` loops (the bounds only stop a test that would
hang, nothing asserts on wall-clock speed). DDS is isolated per pytest run by
tests/conftest.py.
"""

from __future__ import annotations

import contextlib
import selectors
import time

import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from beatup_common.ros.executors import make_executor
from beatup_sim.ros.node import LoomSimNode


class Ros:
    """A private context, its executor and the nodes to tear down.

    ``executor`` is ``'single'`` (the SingleThreadedExecutor) or ``'events'`` (the
    EventsExecutor the executables spin, faster for long closed-loop runs).
    """

    def __init__(self, args=None, executor: str = 'single') -> None:
        self.context = Context()
        rclpy.init(args=args, context=self.context)
        self.executor = make_executor(self.context, executor)
        self.nodes = []

    def add(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def sim(self, **params) -> LoomSimNode:
        overrides = [Parameter(k, value=v) for k, v in params.items()]
        return self.add(LoomSimNode(context=self.context, parameter_overrides=overrides))

    def spin_until(self, predicate, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() > deadline:
                return False
            self.executor.spin_once(timeout_sec=0.01)
        return True

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.005)

    def close(self) -> None:
        self.executor.shutdown()
        for node in self.nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@contextlib.contextmanager
def ros_session(args=None, *, executor: str | None = None, cls: type[Ros] = Ros):
    """Yield a :class:`Ros` session (of ``cls``, with its default executor unless given)."""
    session = cls(args) if executor is None else cls(args, executor)
    try:
        yield session
    finally:
        session.close()


def levels_of(status):
    return status.level[0]


def values_of(status) -> dict[str, str]:
    return {kv.key: kv.value for kv in status.values}


def read_until(proc, text: str, timeout: float) -> str:
    """Read a subprocess's stdout line by line until ``text`` shows up or ``timeout`` passes."""
    seen, deadline = '', time.monotonic() + timeout
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        while text not in seen and time.monotonic() < deadline:
            if sel.select(timeout=0.1):
                line = proc.stdout.readline()
                if not line:
                    break
                seen += line
    return seen


class DomainRos(Ros):
    """A :class:`Ros` session on DDS domain ``domain_id`` instead of the run's ROS_DOMAIN_ID."""

    def __init__(self, domain_id: int, executor: str = 'single') -> None:
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.executor = make_executor(self.context, executor)
        self.nodes = []


def on_graph(node, topic: str, node_name: str, kind: str) -> bool:
    """Whether ``node`` sees a ``kind`` ('publisher' or 'subscription') of ``node_name``."""
    infos = (node.get_publishers_info_by_topic(topic) if kind == 'publisher'
             else node.get_subscriptions_info_by_topic(topic))
    return any(info.node_name == node_name for info in infos)


def probe_main(argv: list[str]) -> int:
    """Watch a loom from a process of its own; tests/test_deployment.py runs it in a netns.

    ``argv`` is ``PICKS [KIND:TOPIC:NODE ...]`` (KIND ``pub`` or ``sub``). It prints, one line
    each: ``ready`` once every listed endpoint is on its graph (and half a second more, for
    the matching behind the graph), ``stepping T`` at the first state after state 0 and
    ``pick N T`` at the first state of each pick (T: CLOCK_MONOTONIC, the same in every
    network namespace), and exits after pick PICKS. Run it with ``tests`` on PYTHONPATH:
    ``python -c 'import sys, rosutil; sys.exit(rosutil.probe_main(sys.argv[1:]))' ...``.
    """
    from sensor_msgs.msg import JointState

    from beatup_common.interfaces import JOINT_STATES, QOS, SHAFT_JOINT
    from beatup_sim.model import TWO_PI

    picks, wanted = int(argv[0]), [spec.split(':') for spec in argv[1:]]
    rclpy.init()
    node = rclpy.create_node('deployment_probe')
    seen = {'pick': -1, 'stepping': False}

    def on_state(msg: JointState) -> None:
        now = time.monotonic()
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec
        if stamp > 0 and not seen['stepping']:
            seen['stepping'] = True
            print(f'stepping {now:.6f}', flush=True)
        pick = int(msg.position[list(msg.name).index(SHAFT_JOINT)] // TWO_PI)
        if pick > seen['pick']:
            seen['pick'] = pick
            print(f'pick {pick} {now:.6f}', flush=True)

    node.create_subscription(JointState, JOINT_STATES, on_state, QOS[JOINT_STATES])
    kinds = {'pub': 'publisher', 'sub': 'subscription'}
    try:
        while not all(on_graph(node, topic, name, kinds[kind]) for kind, topic, name in wanted):
            rclpy.spin_once(node, timeout_sec=0.05)
        deadline = time.monotonic() + 0.5
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
        print('ready', flush=True)
        while seen['pick'] < picks:
            rclpy.spin_once(node, timeout_sec=0.1)
    except KeyboardInterrupt:
        return 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    return 0
