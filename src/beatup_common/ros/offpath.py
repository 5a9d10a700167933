"""Work that must not run on a node's control path: its own thread, executor and helper node.

A node's control path (the loom's timer tick, the controller's ``joint_states`` callback) is
one callback of the executor the node is spun by; anything else that executor runs between
two such callbacks delays the next. :class:`OffPath` gives a node a second thread, spinning
its own executor (:func:`~beatup_common.ros.executors.make_executor`) over a hidden helper
node (``_<node>_offpath``, no rosout, no global remaps), that serves

- the node's **parameter services** (``<node>/set_parameters``, ``get_parameters``, ... under
  the node's own name, so ``ros2 param`` sees nothing different): a ``set_parameters``
  request is validated, and its cost (a feedback design, 50 to 70 ms) paid, in this thread;
- **timers** for the node's slow work (diagnostics composition, draining the
  :class:`Handoff` of the control path);

lowers the interpreter's GIL switch interval to :data:`SWITCH_INTERVAL` (a thread that waits
for the GIL asks the holder to drop it after that long: 5 ms by default, longer than the
loom's watchdog), and hands work back to the control path with :meth:`OffPath.call_soon`:
the function runs in the node's own executor between two callbacks
(``Executor.create_task``, which both the EventsExecutor and the SingleThreadedExecutor take
from another thread), that is at a period boundary, never inside a period.

:class:`Handoff` is the control path's side: a bounded ``collections.deque``, appended by the
control path and drained by the off-path thread. ``append`` and ``popleft`` are atomic under
the GIL, so neither side ever waits on a lock held by the other (the pattern of
realtime_tools' ``RealtimePublisher``: the loop fills a slot, a non-real-time thread
publishes). Items beyond ``capacity`` that were not drained yet are dropped oldest first
(4096 items are 4 s at 1 kHz, the drains here run every few milliseconds).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
import sys
import threading
import time
from typing import Any
import weakref

from rcl_interfaces.srv import (
    DescribeParameters,
    GetParameters,
    GetParameterTypes,
    ListParameters,
    SetParameters,
    SetParametersAtomically,
)
import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter_service import ParameterService
from rclpy.qos import qos_profile_parameters

from beatup_common.ros.executors import make_executor

__all__ = ['OffPath', 'Handoff', 'SWITCH_INTERVAL']

#: GIL switch interval [s] a process with an off-path thread runs with (CPython's default is
#: 5 ms, longer than the loom's 3 ms watchdog): a control callback that needs the GIL while
#: the off-path thread composes diagnostics gets it within this.
SWITCH_INTERVAL = 5e-4


class _RemoteParameterService(ParameterService):
    """rclpy's parameter service for ``target``, its services created on ``host``."""

    def __init__(self, target: Node, host: Node) -> None:  # noqa: D107
        self._node_weak_ref = weakref.ref(target)
        base = target.get_fully_qualified_name()
        for srv, name, cb in (
                (DescribeParameters, 'describe_parameters', self._describe_parameters_callback),
                (GetParameters, 'get_parameters', self._get_parameters_callback),
                (GetParameterTypes, 'get_parameter_types',
                 self._get_parameter_types_callback),
                (ListParameters, 'list_parameters', self._list_parameters_callback),
                (SetParameters, 'set_parameters', self._set_parameters_callback),
                (SetParametersAtomically, 'set_parameters_atomically',
                 self._set_parameters_atomically_callback)):
            host.create_service(srv, f'{base}/{name}', cb, qos_profile=qos_profile_parameters)


class Handoff:
    """A bounded FIFO from the control path to the off-path thread (see the module docstring).

    Parameters
    ----------
    capacity : int
        Items kept undrained at most; older ones are dropped when the off-path thread falls
        that far behind.

    """

    __slots__ = ('_items', 'append', 'capacity', 'drained')

    def __init__(self, capacity: int = 4096) -> None:
        self._items: deque[Any] = deque(maxlen=capacity)
        self.append = self._items.append
        """Hand one item over (the control path's only call: never blocks)."""
        self.capacity = capacity
        self.drained = 0
        """Items drained so far."""

    def drain(self) -> list[Any]:
        """Return every item handed over since the last drain, oldest first."""
        items = self._items
        out = []
        pop = items.popleft
        while items:
            try:
                out.append(pop())
            except IndexError:  # pragma: no cover - only this thread pops
                break
        self.drained += len(out)
        return out


class OffPath:
    """A node's off-path thread: parameter services, slow timers, calls back to the node.

    Parameters
    ----------
    node : Node
        The node, created with ``start_parameter_services=False``.

    """

    def __init__(self, node: Node) -> None:
        # Weak: a node dropped without destroy_node must not be kept alive (and publishing)
        # by its own off-path thread; the thread ends when the node is gone.
        self._node = weakref.ref(node)
        self._context = node.context
        self.helper = rclpy.create_node(
            f'_{node.get_name()}_offpath', namespace=node.get_namespace(),
            context=node.context, start_parameter_services=False, enable_rosout=False,
            use_global_arguments=False)
        self._parameters = _RemoteParameterService(node, self.helper)
        self.executor = make_executor(node.context)  # the EventsExecutor: light to wake
        self.executor.add_node(self.helper)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True,
                                        name=f'{node.get_name()}-offpath')
        self._steady = Clock(clock_type=ClockType.STEADY_TIME)
        if sys.getswitchinterval() > SWITCH_INTERVAL:
            sys.setswitchinterval(SWITCH_INTERVAL)
        self._thread.start()

    def in_thread(self) -> bool:
        """Return True when called from the off-path thread."""
        return threading.get_ident() == self._thread.ident

    def create_timer(self, period: float, callback: Callable[[], None]) -> Any:
        """Return a steady-clock timer running ``callback`` (a node's method) off the path."""
        method = weakref.WeakMethod(callback)  # type: ignore[arg-type]
        stop = self._stop

        def tick() -> None:
            fn = method()
            if fn is None:
                stop.set()
                return
            fn()

        return self.helper.create_timer(period, tick, clock=self._steady)

    def destroy_timer(self, timer: Any) -> None:
        """Destroy a timer made by :meth:`create_timer`."""
        self.helper.destroy_timer(timer)

    def call_soon(self, fn: Callable[[], None]) -> None:
        """Run ``fn`` in the node's executor between two callbacks (at once without one)."""
        node = self._node()
        executor = None if node is None else node.executor
        if executor is None:
            fn()
            return
        executor.create_task(fn)

    def _spin(self) -> None:
        context = self._context
        while not self._stop.is_set() and context.ok() and self._node() is not None:
            try:
                self.executor.spin_once(timeout_sec=0.05)
            except Exception:  # noqa: BLE001 - shutdown races, as beatup_common.ros.executors
                if not context.ok() or self._stop.is_set():
                    break
                time.sleep(0.05)
                if not context.ok():
                    break
                raise

    def close(self) -> None:
        """Stop the thread and destroy the helper node (call before destroying the node)."""
        self._stop.set()
        if self._thread.is_alive() and not self.in_thread():
            self._thread.join(timeout=5.0)
        try:
            self.executor.shutdown(timeout_sec=1.0)
        except Exception:  # noqa: BLE001 - a context already shut down
            pass
        self.helper.destroy_node()
