"""The executor every beatup executable spins, and the loop that spins it.

Measured on this stack (``bench/executors.py``, docs/performance.md): rclpy's
``EventsExecutor`` serves a two-node ping-pong about five times faster than the
``SingleThreadedExecutor``. Its ``spin()`` however ignores SIGINT and SIGTERM in these
wheels, so :func:`spin` never calls it: it keeps one persistent executor and calls its
``spin_once`` with a timeout until the context shuts down, which lets rclpy's signal handler
end the loop. Timers fire under this loop (tested in ``tests/test_executors.py``).
"""

from __future__ import annotations

import gc
import os
from typing import Callable

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node

from beatup_sim.schema import ParameterError

__all__ = ['EXECUTORS', 'make_executor', 'spin', 'run_node']

#: Executor kinds a user can choose with ``BEATUP_EXECUTOR`` (default: events).
EXECUTORS = ('events', 'single')


def make_executor(context: Context | None = None, kind: str | None = None) -> Executor:
    """Return a new executor of ``kind`` ('events' or 'single'; env ``BEATUP_EXECUTOR``)."""
    kind = kind or os.environ.get('BEATUP_EXECUTOR', 'events')
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor {kind!r} is not one of {", ".join(EXECUTORS)}')


def spin(executor: Executor, context: Context | None = None, *,
         poll_sec: float = 0.1) -> None:
    """Spin ``executor`` until its context shuts down (SIGINT, SIGTERM or shutdown()).

    The objects made during set-up are moved out of the garbage collector's generations
    (``gc.freeze()``) so that collections in the control loop scan only what the loop makes.
    """
    context = context or rclpy.get_default_context()
    gc.freeze()
    try:
        while context.ok():
            executor.spin_once(timeout_sec=poll_sec)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal can shut the context down while spin_once is inside rcl, which then
        # raises RCLError('context is not valid'): a shutdown, not a failure.
        if context.ok():
            raise


def run_node(make_node: Callable[[], Node], args: list[str] | None = None, *,
             name: str) -> int:
    """Run a node as an executable's ``main()``: init, build the node, spin, clean up.

    ``make_node`` is called after ``rclpy.init(args=args)``. Returns the exit status: 0, or 1
    when the node refuses its parameters at start-up (the reason is logged as ``name``).
    Jazzy idiom: ``rclpy.init`` with try/finally and ``rclpy.try_shutdown`` (``with
    rclpy.init()`` is Rolling-only).
    """
    rclpy.init(args=args)
    node = None
    try:
        executor = make_executor()  # EventsExecutor unless BEATUP_EXECUTOR=single
        node = make_node()
        executor.add_node(node)
        spin(executor)
    except ParameterError as err:
        rclpy.logging.get_logger(name).error(f'bad parameter: {err}')
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        if rclpy.ok():
            raise
        # Ctrl-C while starting: the signal handler shut the context down under us.
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
