"""Work that must not run on a node's control path: its own thread, executor and helper node.

A node's control path (the loom's timer tick, the controller's ``joint_states`` callback) is
one callback of the executor the node is spun by; anything else that executor runs between
two such callbacks delays the next. :class:`OffPath` gives a node a second thread, spinning
its own executor (:func:`~beatup_common.ros.executors.make_executor`) over a hidden helper
node (``_<node>_offpath``, no rosout, no global remaps), that serves

- the node's **parameter services** (``<node>/set_parameters``, ``get_parameters``, ... under
  the node's own name, so ``ros2 param`` sees nothing different): a ``set_parameters``
  request is validated, and its cost (a feedback design, about 5 ms) paid, in this thread;
- **timers** for the node's slow work (diagnostics composition, draining the
  :class:`Handoff` of the control path);

lowers the interpreter's GIL switch interval to :data:`SWITCH_INTERVAL` (a thread that waits
for the GIL asks the holder to drop it after that long: 5 ms by default, longer than the
loom's watchdog), and hands work back to the control path with :meth:`OffPath.call_soon`:
the function runs in the node's own executor between two callbacks
(``Executor.create_task``, which both the EventsExecutor and the SingleThreadedExecutor take
from another thread), that is at a period boundary, never inside a period.

Python runs one thread at a time (the GIL), so a second thread alone does not keep its work
out of a period: a state that arrives while the off-path thread composes diagnostics waits
for the interpreter. :class:`PeriodGate` times the off-path work instead: the control path
calls :meth:`PeriodGate.period_done` when its period's work is done (the command or the state
is out), and every off-path callback (timers and parameter services) first waits for the
next such instant, :data:`GATE_TIMEOUT` at most (so nothing waits forever on a loop that is
not running). Its work then runs in the idle part of the period, while the next message is
still on its way; long work is cut into steps with :meth:`OffPath.yield_to_path` between
(a parameter set, through :attr:`ParameterBinding.pause
<beatup_common.ros.params.ParameterBinding.pause>`, between its check, rclpy's parameter
event and the change), and a parameter service's response is converted and sent in an idle
part of its own. Work that waits for another process (a feedback design in the worker) waits
with :meth:`OffPath.wait_for`, which lets what follows run at the next idle instant too.

With a :class:`~beatup_common.ros.trace.LoopTrace`, each piece of off-path work between two
waits is timed into the trace's channel ``offpath`` (its kind: the timer callback's or the
service's name, coded in the trace's meta as ``offpath_<name>``), so a trace shows which off-
path work overlapped a late period.

:class:`Handoff` is the control path's side: a bounded ``collections.deque``, appended by the
control path and drained by the off-path thread. ``append`` and ``popleft`` are atomic under
the GIL, so neither side ever waits on a lock held by the other (the pattern of
realtime_tools' ``RealtimePublisher``: the loop fills a slot, a non-real-time thread
publishes). Items beyond ``capacity`` that were not drained yet are dropped oldest first
(4096 items are 4 s at 1 kHz, the drains here run every few milliseconds).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterator
import contextlib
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

from beatup_common import pacing
from beatup_common.ros.executors import make_executor
from beatup_common.ros.trace import LoopTrace

__all__ = ['OffPath', 'Handoff', 'PeriodGate', 'SWITCH_INTERVAL', 'GATE_TIMEOUT']

#: GIL switch interval [s] a process with an off-path thread runs with (CPython's default is
#: 5 ms, longer than the loom's 3 ms watchdog): a control callback that needs the GIL while
#: the off-path thread composes diagnostics gets it within this.
SWITCH_INTERVAL = 5e-4
#: Longest an off-path callback waits for the end of a period before it runs anyway [s].
GATE_TIMEOUT = 0.005


class PeriodGate:
    """The instants the control path is idle: just after it has done a period's work.

    The control path calls :meth:`period_done` (one ``threading.Event.set``, no lock held
    by the other side); the off-path thread calls :meth:`wait` before each piece of work.
    """

    __slots__ = ('_event', 'period_done', 'timeout', 'waits', 'timeouts', 'running')

    def __init__(self, timeout: float = GATE_TIMEOUT) -> None:
        self._event = threading.Event()
        self.period_done = self._event.set
        """The control path's call: its period's work is done."""
        self.timeout = timeout
        self.waits = 0
        """Waits so far."""
        self.timeouts = 0
        """Waits that ended at the timeout (no period ended meanwhile)."""
        self.running = False
        """True when the last wait ended at the end of a period (the loop runs)."""

    def wait(self) -> bool:
        """Wait for the next end of a period (``timeout`` at most); False on the timeout."""
        event = self._event
        event.clear()
        self.waits += 1
        if event.wait(self.timeout):
            self.running = True
            return True
        self.timeouts += 1
        self.running = False
        return False


class _Spans:
    """The off-path thread's pieces of work, timed into a :class:`LoopTrace` (opt-in).

    Channel ``offpath``: one row per piece, from the end of the gate wait that let it run
    to the next wait or its end; the row's first field is the piece's kind, whose name the
    trace's meta keeps as ``offpath_<name>`` (its code).
    """

    __slots__ = ('_trace', '_codes', '_open')

    def __init__(self, trace: LoopTrace | None) -> None:
        self._trace = trace
        self._codes: dict[str, int] = {}
        self._open: tuple[int, int] | None = None

    def begin(self, name: str) -> None:
        trace = self._trace
        if trace is None:
            return
        code = self._codes.get(name)
        if code is None:
            code = self._codes[name] = len(self._codes) + 1
            trace.meta[f'offpath_{name}'] = code
        self._open = (code, time.monotonic_ns())

    def end(self) -> int:
        """Close the open piece; return its kind's code (0: none was open)."""
        piece, self._open = self._open, None
        if piece is None or self._trace is None:
            return 0
        self._trace.record('offpath', piece[0], piece[1], time.monotonic_ns())
        return piece[0]

    def reopen(self, code: int) -> None:
        """Open the next piece of kind ``code`` (after a yield; 0: nothing)."""
        if code:
            self._open = (code, time.monotonic_ns())


class _RemoteParameterService(ParameterService):
    """rclpy's parameter service for ``target``, its services created on ``host``.

    Each request is served at the end of a period of ``target``'s control path (``gate``).
    """

    def __init__(self, target: Node, host: Node, gate: PeriodGate,  # noqa: D107
                 spans: _Spans) -> None:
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
            host.create_service(srv, f'{base}/{name}', _gated(gate, cb, spans, name),
                                qos_profile=qos_profile_parameters)


def _gated(gate: PeriodGate, callback: Callable[..., Any], spans: _Spans,
           name: str) -> Callable[..., Any]:
    def serve(*args: Any) -> Any:
        gate.wait()
        spans.begin(name)
        try:
            response = callback(*args)
        finally:
            spans.end()
        gate.wait()  # its conversion and send (when the callback returns) in the next idle part
        return response
    return serve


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

    Its timers and services run at the control path's idle instants (:attr:`gate`, see the
    module docstring): the node calls ``offpath.gate.period_done()`` after each period.

    Parameters
    ----------
    node : Node
        The node, created with ``start_parameter_services=False``.
    trace : LoopTrace, optional
        The node's opt-in trace: every piece of off-path work is timed into its channel
        ``offpath`` (:class:`_Spans`).

    """

    def __init__(self, node: Node, trace: LoopTrace | None = None) -> None:
        # Weak: a node dropped without destroy_node must not be kept alive (and publishing)
        # by its own off-path thread; the thread ends when the node is gone.
        self._node = weakref.ref(node)
        self._context = node.context
        self.helper = rclpy.create_node(
            f'_{node.get_name()}_offpath', namespace=node.get_namespace(),
            context=node.context, start_parameter_services=False, enable_rosout=False,
            use_global_arguments=False)
        self.gate = PeriodGate()
        """The control path's idle instants; the node calls ``gate.period_done()``."""
        self._spans = _Spans(trace)
        self._parameters = _RemoteParameterService(node, self.helper, self.gate, self._spans)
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
        stop, gate, spans = self._stop, self.gate, self._spans
        name = callback.__name__.lstrip('_')

        def tick() -> None:
            if method() is None:
                stop.set()
                return
            gate.wait()
            fn = method()
            if fn is not None:
                spans.begin(name)
                try:
                    fn()
                finally:
                    spans.end()

        return self.helper.create_timer(period, tick, clock=self._steady)

    def destroy_timer(self, timer: Any) -> None:
        """Destroy a timer made by :meth:`create_timer`."""
        self.helper.destroy_timer(timer)

    def yield_to_path(self) -> None:
        """From the off-path thread: wait for the next end of a period (a no-op elsewhere).

        Work longer than a period's idle part calls this between its steps.
        """
        if self.in_thread():
            with self._waiting():
                pass

    def wait_for(self, future: Any, pace: Callable[[bytes], None] | None = None,
                 period: float = 1e-3) -> Any:
        """Return ``future.result()``, then wait for the next end of a period (off the path).

        What follows the wait (the result's use) runs in an idle part of a period, and the
        wait itself is not counted as the thread's work in the trace. With ``pace`` (a
        job paced by :mod:`beatup_common.pacing`), it is called with a token at each idle
        instant until the future is done, and with :data:`~beatup_common.pacing.FREE` when
        no period ends within the gate's timeout (a loop that is not running waits for
        nothing): :func:`~beatup_common.pacing.pace_until`, for a loop of ``period`` [s].
        """
        if not self.in_thread():
            return future.result()
        with self._waiting():
            if pace is not None:
                pacing.pace_until(future, self.gate.wait, pace, period)
            return future.result()

    @contextlib.contextmanager
    def _waiting(self) -> Iterator[None]:
        """Close the open piece of work, run the body, wait for an idle instant, reopen it."""
        code = self._spans.end()
        try:
            yield
        finally:
            self.gate.wait()
            self._spans.reopen(code)

    def call_soon(self, fn: Callable[[], None], *, unless_running: bool = False) -> None:
        """Run ``fn`` in the node's executor between two callbacks (at once without one).

        ``unless_running``: nothing is scheduled while the control path runs (the last gate
        wait ended at the end of a period): the caller's control path runs ``fn``'s work
        itself at its next period (a queue it checks), without an executor task.
        """
        if unless_running and self.gate.running:
            return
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
