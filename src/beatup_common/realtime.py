"""Real-time settings of a node's process: SCHED_FIFO priority, CPU affinity, memory locking.

The settings a ros2_control user expects from ``controller_manager`` (``thread_priority`` 50,
``cpu_affinity``, ``lock_memory``), as parameters of ``loom_sim`` and ``beatup_controller``.
:func:`apply` applies a :class:`RealtimeRequest` to every thread the process has at that
moment (the executor's thread and the DDS threads that receive and send its messages: all of
them are on the path of one control period); threads started later inherit the scheduling
policy and the affinity of the thread that starts them, and ``mlockall(MCL_CURRENT |
MCL_FUTURE)`` covers the whole process. Each setting the system refuses (EPERM without
``CAP_SYS_NICE``/``CAP_IPC_LOCK`` or an rtprio/memlock limit) is reported with what to
change, and the process goes on without it. Everything is off by default.

The system calls are passed in (:class:`Syscalls`), so the logic is tested without
privileges. This module imports nothing from ROS.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import os
import threading
from typing import Any, Callable

from beatup_common.schema import param

__all__ = ['MCL_CURRENT', 'MCL_FUTURE', 'MAX_PRIORITY', 'MAX_CPU', 'RealtimeRequest', 'Outcome',
           'Syscalls', 'thread_priority_param', 'cpu_affinity_param', 'lock_memory_param',
           'threads', 'apply', 'fifo_permitted', 'current', 'TOOL_NICE', 'add_nice_argument',
           'yield_cpu', 'idle_thread', 'idle_process']

MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux

#: Highest SCHED_FIFO priority on Linux (``sched_get_priority_max(SCHED_FIFO)``).
MAX_PRIORITY = 99
#: Highest CPU number accepted for ``cpu_affinity`` (glibc's default cpu_set_t holds 1024).
MAX_CPU = 1023

_PRIORITY_HINT = ('needs root, CAP_SYS_NICE (setcap cap_sys_nice+ep on the interpreter) or '
                  'an rtprio limit (limits.conf: @realtime - rtprio 99)')
_LOCK_HINT = ('needs root, CAP_IPC_LOCK or a memlock limit large enough for the process '
              '(limits.conf: @realtime - memlock unlimited)')


def thread_priority_param() -> Any:
    """Return the dataclass field ``thread_priority`` (declare it in a node's parameters)."""
    return param(
        0, '', 'SCHED_FIFO priority of every thread of the process, 1..99 (controller_manager '
        'uses 50); 0 keeps the default scheduler. Needs CAP_SYS_NICE or an rtprio limit; '
        'refused: logged, the node runs on', low=0, high=MAX_PRIORITY)


def cpu_affinity_param() -> Any:
    """Return the dataclass field ``cpu_affinity`` (declare it in a node's parameters)."""
    return param(
        -1, '', "CPU every thread of the process is pinned to (sched_setaffinity); -1 keeps "
        "every CPU. For a set of CPUs start the node under taskset -c", low=-1, high=MAX_CPU)


def lock_memory_param() -> Any:
    """Return the dataclass field ``lock_memory`` (declare it in a node's parameters)."""
    return param(
        False, '', 'Lock every page of the process in RAM (mlockall MCL_CURRENT | '
        'MCL_FUTURE), so no page fault waits for the disk. Needs CAP_IPC_LOCK or a memlock '
        'limit; refused: logged, the node runs on')


@dataclasses.dataclass(frozen=True)
class RealtimeRequest:
    """What a node asks of its process; the defaults change nothing."""

    thread_priority: int = 0
    cpu_affinity: int = -1
    lock_memory: bool = False

    @classmethod
    def of(cls, params: Any) -> RealtimeRequest:
        """Return the request held by an object with the three fields (a parameter set)."""
        return cls(params.thread_priority, params.cpu_affinity, params.lock_memory)

    @property
    def empty(self) -> bool:
        """True when the request changes nothing."""
        return self == RealtimeRequest()


@dataclasses.dataclass(frozen=True)
class Outcome:
    """The result of one setting: applied or not, and a sentence for the log."""

    setting: str
    applied: bool
    message: str


@dataclasses.dataclass(frozen=True)
class Syscalls:
    """The system calls :func:`apply` makes (swapped for fakes in tests)."""

    set_fifo: Callable[[int, int], None]
    set_affinity: Callable[[int, tuple[int, ...]], None]
    mlockall: Callable[[int], None]

    @classmethod
    def linux(cls) -> Syscalls:
        """Return the real calls: os.sched_setscheduler, os.sched_setaffinity, mlockall."""
        def set_fifo(tid: int, priority: int) -> None:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))

        def set_affinity(tid: int, cpus: tuple[int, ...]) -> None:
            os.sched_setaffinity(tid, cpus)

        def mlockall(flags: int) -> None:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(flags) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))

        return cls(set_fifo, set_affinity, mlockall)


def threads(pid: int | str = 'self') -> list[int]:
    """Return the thread ids of process ``pid`` (from /proc/<pid>/task)."""
    return sorted(int(t) for t in os.listdir(f'/proc/{pid}/task'))


def _refused(err: OSError) -> str:
    return errno.errorcode.get(err.errno or 0, str(err.errno)) + f' ({err.strerror})'


def apply(request: RealtimeRequest, tids: list[int] | None = None,
          calls: Syscalls | None = None) -> list[Outcome]:
    """Apply ``request`` to the threads ``tids`` (default: every thread of this process).

    Returns one :class:`Outcome` per setting asked for (none for a default request). A refusal
    never raises: its outcome says which errno and what would allow it. A thread that ends
    while the settings are applied (ESRCH) is skipped.
    """
    calls = calls or Syscalls.linux()
    outcomes: list[Outcome] = []
    if request.empty:
        return outcomes
    tids = threads() if tids is None else tids

    def each_thread(setting: str, call: Callable[[int], None], done: str,
                    hint: str) -> None:
        applied = 0
        for tid in tids:
            try:
                call(tid)
                applied += 1
            except OSError as err:
                if err.errno == errno.ESRCH:
                    continue
                outcomes.append(Outcome(setting, False, f'{setting}: refused, '
                                        f'{_refused(err)}; {hint}'))
                return
        outcomes.append(Outcome(setting, True, f'{setting}: {done} on {applied} thread(s)'))

    if request.cpu_affinity >= 0:
        cpus = (request.cpu_affinity,)
        each_thread('cpu_affinity', lambda tid: calls.set_affinity(tid, cpus),
                    f'pinned to CPU {request.cpu_affinity}',
                    f'CPUs this machine offers: {_cpus_text(os.sched_getaffinity(0))}')
    if request.thread_priority:
        prio = request.thread_priority
        each_thread('thread_priority', lambda tid: calls.set_fifo(tid, prio),
                    f'SCHED_FIFO priority {prio}', _PRIORITY_HINT)
    if request.lock_memory:
        try:
            calls.mlockall(MCL_CURRENT | MCL_FUTURE)
            outcomes.append(Outcome('lock_memory', True,
                                    'lock_memory: mlockall(MCL_CURRENT | MCL_FUTURE) done'))
        except OSError as err:
            outcomes.append(Outcome('lock_memory', False, f'lock_memory: refused, '
                                    f'{_refused(err)}; {_LOCK_HINT}'))
    return outcomes


def _cpus_text(cpus: Any) -> str:
    return ','.join(map(str, sorted(cpus)))


#: Niceness the beside-the-loop tools (``beatup_record``, ``beatup_monitor``) run at by
#: default: on a machine with few cores their work waits for the loom's and the
#: controller's, which are at 0. A recorder loses nothing by waiting: the kernel's socket
#: buffers and its reader's history (``--depth``) hold what arrives meanwhile.
TOOL_NICE = 10


def add_nice_argument(parser: Any) -> None:
    """Add ``--nice N`` (default :data:`TOOL_NICE`) to a tool's argparse parser."""
    parser.add_argument('--nice', type=int, default=TOOL_NICE, metavar='N',
                        help='raise this process\'s niceness by N (0 to 19), so that the loom '
                             'and the controller get the CPU first (default: %(default)s; 0: '
                             'as started)')


def yield_cpu(increment: int) -> str | None:
    """Raise this process's niceness by ``increment`` (0 to 19); the refusal, or None.

    Any process may lower its own priority; nothing needs privileges here.
    """
    if not 0 <= increment <= 19:
        return f'--nice {increment!r} is not in [0, 19]'
    if increment:
        try:
            os.nice(increment)
        except OSError as err:  # pragma: no cover - not seen on Linux for an increase
            return f'niceness not raised: {err.strerror}'
    return None


def idle_thread() -> None:
    """Put the calling thread at SCHED_IDLE (else at nice 19); what it starts inherits it.

    SCHED_IDLE is below every nice level: such a thread runs only on a core no other thread
    wants. Any process may lower itself so; nothing needs privileges here.
    """
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))  # this thread only
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        os.nice(19)


def idle_process() -> int:
    """Put every thread of this process at SCHED_IDLE (:func:`idle_thread`); return how many.

    For a helper process whose imports started threads of their own before it could lower
    itself (OpenBLAS starts its pool when numpy is imported, at the normal policy): threads
    started later inherit the policy of their starter.
    """
    done = 0
    for tid in threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_IDLE, os.sched_param(0))
            done += 1
        except ProcessLookupError:  # ended meanwhile
            continue
        except (AttributeError, OSError):  # pragma: no cover - not Linux
            os.nice(19)
            return 0
    return done


def fifo_permitted(priority: int = 1) -> bool:
    """Return whether this process may use SCHED_FIFO ``priority`` (tried on a new thread)."""
    result: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            result.append(True)
        except OSError:
            result.append(False)

    thread = threading.Thread(target=probe, daemon=True)
    thread.start()
    thread.join()
    return result == [True]


def current(tid: int = 0) -> dict[str, Any]:
    """Return the scheduler, priority and CPUs of thread ``tid`` and the locked memory [kB].

    ``locked_kb`` is the process's ``VmLck`` (/proc/self/status).
    """
    policy = os.sched_getscheduler(tid)
    names = {os.SCHED_OTHER: 'SCHED_OTHER', os.SCHED_FIFO: 'SCHED_FIFO',
             os.SCHED_RR: 'SCHED_RR'}
    locked = 0
    with open('/proc/self/status') as status:
        for line in status:
            if line.startswith('VmLck:'):
                locked = int(line.split()[1])
    return {'policy': names.get(policy, str(policy)),
            'priority': os.sched_getparam(tid).sched_priority,
            'cpus': _cpus_text(os.sched_getaffinity(tid)), 'locked_kb': locked}
