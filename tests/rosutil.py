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

from beatup_sim.executors import make_executor
from beatup_sim.node import LoomSimNode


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
