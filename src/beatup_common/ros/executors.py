"""The executor every beatup executable spins, and the loop that spins it.

Measured on this stack (``bench/executors.py``, docs/performance.md): rclpy's
``EventsExecutor`` serves a two-node ping-pong about five times faster than the
``SingleThreadedExecutor``. Its ``spin()`` however ignores SIGINT and SIGTERM in these
wheels, so :func:`spin` never calls it: it keeps one persistent executor and calls its
``spin_once`` with a timeout until the context shuts down, which lets rclpy's signal handler
end the loop. Timers fire under this loop (tested in ``tests/test_executors.py``).

:func:`run_node` also sets the process up for real time, as ``controller_manager`` does: the
DDS transports are chosen before ``rclpy.init`` (:mod:`beatup_common.dds`: UDP, no shared
memory), and the node's ``thread_priority``, ``cpu_affinity`` and ``lock_memory`` parameters
(:mod:`beatup_common.realtime`) are applied once the node is built (docs/realtime.md).
"""

from __future__ import annotations

import gc
import os
import signal
import threading
import time
from typing import Callable

import rclpy
from rclpy.context import Context
from rclpy.executors import Executor, ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from beatup_common import dds, realtime
from beatup_common.schema import ParameterError

__all__ = ['EXECUTORS', 'make_executor', 'spin', 'run_node', 'apply_realtime']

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
         poll_sec: float = 0.1, stop: threading.Event | None = None) -> None:
    """Spin ``executor`` until its context shuts down (SIGINT, SIGTERM or shutdown()).

    With ``stop`` (an Event set by a signal handler, see :func:`run_node`) the loop also ends
    when it is set, within ``poll_sec``, with the context still valid.

    The objects made during set-up are moved out of the garbage collector's generations
    (``gc.freeze()``) so that collections in the control loop scan only what the loop makes.
    """
    context = context or rclpy.get_default_context()
    gc.freeze()
    try:
        while context.ok() and not (stop is not None and stop.is_set()):
            executor.spin_once(timeout_sec=poll_sec)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal can shut the context down while spin_once is inside rcl or a callback,
        # which then raises (RCLError 'context is not valid', a pybind conversion error):
        # a shutdown, not a failure. The signal handler may finish the shutdown a moment
        # after the error, so give it that moment before calling the error real.
        deadline = time.monotonic() + 0.5
        while context.ok() and time.monotonic() < deadline:
            time.sleep(0.01)
        if context.ok():
            raise


def apply_realtime(node: Node) -> list[realtime.Outcome]:
    """Apply the node's real-time parameters to its process; log each outcome.

    A node without the parameters (``thread_priority``, ``cpu_affinity``, ``lock_memory``,
    ``scheduler_slice``) changes nothing. Applied settings are logged at info level, refused
    ones as warnings (the node runs on without them).
    """
    names = ('thread_priority', 'cpu_affinity', 'lock_memory', 'scheduler_slice')
    if not all(node.has_parameter(n) for n in names):
        return []
    values = {n: node.get_parameter(n).value for n in names}
    request = realtime.RealtimeRequest(values['thread_priority'], values['cpu_affinity'],
                                       values['lock_memory'], values['scheduler_slice'])
    outcomes = realtime.apply(request)
    logger = node.get_logger()
    for outcome in outcomes:
        (logger.info if outcome.applied else logger.warning)(f'real time: {outcome.message}')
    return outcomes


def run_node(make_node: Callable[[], Node], args: list[str] | None = None, *,
             name: str) -> int:
    """Run a node as an executable's ``main()``: init, build the node, spin, clean up.

    ``make_node`` is called after ``rclpy.init(args=args)``; the DDS transports are chosen
    before it (:func:`beatup_common.dds.configure`) and the node's real-time parameters are
    applied after it (:func:`apply_realtime`). Returns the exit status: 0, or 1
    when the node refuses its parameters at start-up (the reason is logged as ``name``).
    Jazzy idiom: ``rclpy.init`` with try/finally and ``rclpy.try_shutdown`` (``with
    rclpy.init()`` is Rolling-only).
    """
    # Our own SIGINT/SIGTERM handler ends the loop between callbacks, so that no callback
    # ever runs against a context that rclpy's handler already shut down (which makes the
    # EventsExecutor log errors from publishers of a dead context at every Ctrl-C).
    transports = dds.configure()  # before the process's first DDS participant
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    rclpy.logging.get_logger(name).info(transports)
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set())
                for sig in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        executor = make_executor()  # EventsExecutor unless BEATUP_EXECUTOR=single
        node = make_node()
        apply_realtime(node)
        executor.add_node(node)
        spin(executor, stop=stop)
    except ParameterError as err:
        rclpy.logging.get_logger(name).error(f'bad parameter: {err}')
        return 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        node = None
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        # Let the collector free what spin() froze (Ruckig's nanobind objects among it), so
        # that nothing is reported leaked at interpreter exit.
        gc.unfreeze()
        gc.collect()
    return 0
