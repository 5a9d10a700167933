"""Real-time settings of a node's process: priority, CPU affinity, memory locking, time slice.

The settings a ros2_control user expects from ``controller_manager`` (``thread_priority`` 50,
``cpu_affinity``, ``lock_memory``), as parameters of ``loom_sim`` and ``beatup_controller``,
and one that needs no privileges: ``scheduler_slice``, the time slice the kernel's fair
scheduler (EEVDF, Linux 6.12 and later) gives each thread (``sched_setattr`` with
``sched_runtime``). A thread that asks for a slice shorter than the other threads' gets an
earlier virtual deadline and pre-empts them when it wakes, within its fair share of the CPU.
:func:`apply` applies a :class:`RealtimeRequest` to every thread the process has at that
moment (the executor's thread and the DDS threads that receive and send its messages: all of
them are on the path of one control period); threads started later inherit the scheduling
policy and the affinity of the thread that starts them, and ``mlockall(MCL_CURRENT |
MCL_FUTURE)`` covers the whole process. Each setting the system refuses (EPERM without
``CAP_SYS_NICE``/``CAP_IPC_LOCK`` or an rtprio/memlock limit) is reported with what to
change, and the process goes on without it. Everything that needs a privilege is off by
default.

The system calls are passed in (:class:`Syscalls`), so the logic is tested without
privileges. This module imports nothing from ROS.
"""

from __future__ import annotations

import ctypes
import dataclasses
import errno
import os
import struct
import threading
from typing import Any, Callable, Iterable, Iterator

from beatup_common.schema import ParameterError, param

__all__ = ['MCL_CURRENT', 'MCL_FUTURE', 'MAX_PRIORITY', 'MAX_CPU', 'RealtimeRequest', 'Outcome',
           'Syscalls', 'thread_priority_param', 'cpu_affinity_param', 'lock_memory_param',
           'threads', 'apply', 'fifo_permitted', 'current', 'TOOL_NICE', 'add_nice_argument',
           'yield_cpu', 'idle_thread', 'idle_process', 'MIN_SLICE_US', 'MAX_SLICE_US',
           'DEFAULT_SLICE_US', 'RELIST_ROUNDS', 'scheduler_slice_param', 'check_slice',
           'thread_slice_ns', 'set_thread_slice']

MCL_CURRENT, MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux

#: Highest SCHED_FIFO priority on Linux (``sched_get_priority_max(SCHED_FIFO)``).
MAX_PRIORITY = 99
#: Highest CPU number accepted for ``cpu_affinity`` (glibc's default cpu_set_t holds 1024).
MAX_CPU = 1023
#: The slices the kernel grants a fair thread [µs] (it clamps ``sched_runtime`` to them).
MIN_SLICE_US, MAX_SLICE_US = 100, 100_000
#: ``scheduler_slice`` of both nodes [µs]: about the longest run of a node's thread in one
#: period (the controller's callback is 0.2 ms at the median), well below the kernel's
#: default (1.4 ms on 2 CPUs, more on more), so that a node's thread pre-empts a busy process
#: when its period's work arrives and is not cut off in the middle of it (docs/realtime.md).
DEFAULT_SLICE_US = 300

_SYS_SCHED_SETATTR = {'x86_64': 314, 'aarch64': 274}
_SYS_SCHED_GETATTR = {'x86_64': 315, 'aarch64': 275}
_SCHED_ATTR = 'IIQiIQQQII'  # struct sched_attr of <linux/sched/types.h>, 56 bytes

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


def scheduler_slice_param() -> Any:
    """Return the dataclass field ``scheduler_slice`` (declare it in a node's parameters)."""
    return param(
        DEFAULT_SLICE_US, 'us', f'Time slice of every thread of the process under the fair '
        f'scheduler (sched_setattr sched_runtime, Linux 6.12 and later, no privileges '
        f'needed): a shorter slice than the other processes\' lets the node\'s threads '
        f'pre-empt them when they wake; {MIN_SLICE_US}..{MAX_SLICE_US}, 0 keeps the '
        f'kernel\'s default. Not applied at SCHED_FIFO (thread_priority > 0); an older kernel '
        f'ignores it (logged)', low=0, high=MAX_SLICE_US)


def check_slice(value: int) -> None:
    """Refuse a ``scheduler_slice`` the kernel would not grant as asked (call from ``_check``)."""
    if 0 < value < MIN_SLICE_US:
        raise ParameterError('scheduler_slice', f'{value!r} us is below the kernel\'s least '
                             f'slice; allowed 0 (the default slice) or [{MIN_SLICE_US}, '
                             f'{MAX_SLICE_US}] us')


@dataclasses.dataclass(frozen=True)
class RealtimeRequest:
    """What a node asks of its process; the defaults change nothing."""

    thread_priority: int = 0
    cpu_affinity: int = -1
    lock_memory: bool = False
    scheduler_slice: int = 0

    @classmethod
    def of(cls, params: Any) -> RealtimeRequest:
        """Return the request held by an object with the four fields (a parameter set)."""
        return cls(params.thread_priority, params.cpu_affinity, params.lock_memory,
                   params.scheduler_slice)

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
    set_slice: Callable[[int, int], int | None] = lambda tid, ns: None
    """Give a thread a slice [ns]; return the slice it then has, None for a thread left as
    it is (not SCHED_OTHER or SCHED_BATCH)."""

    @classmethod
    def linux(cls) -> Syscalls:
        """Return the real calls (os.sched_setscheduler, mlockall, sched_setattr, ...)."""
        def set_fifo(tid: int, priority: int) -> None:
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))

        def set_affinity(tid: int, cpus: tuple[int, ...]) -> None:
            os.sched_setaffinity(tid, cpus)

        def mlockall(flags: int) -> None:
            libc = ctypes.CDLL(None, use_errno=True)
            if libc.mlockall(flags) != 0:
                err = ctypes.get_errno()
                raise OSError(err, os.strerror(err))

        return cls(set_fifo, set_affinity, mlockall, set_thread_slice)


def _sched_attr_call(table: dict[str, int]) -> tuple[Any, int]:
    number = table.get(os.uname().machine)
    if number is None:
        raise OSError(errno.ENOSYS, f'sched_setattr: no system call number for '
                      f'{os.uname().machine}')
    return ctypes.CDLL(None, use_errno=True), number


def thread_slice_ns(tid: int = 0) -> int:
    """Return the time slice of thread ``tid`` [ns] (``sched_getattr``'s ``sched_runtime``).

    0 on a kernel that does not report one (before Linux 6.12 for a fair thread).
    """
    libc, number = _sched_attr_call(_SYS_SCHED_GETATTR)
    buf = ctypes.create_string_buffer(struct.calcsize(_SCHED_ATTR))
    if libc.syscall(number, tid, buf, len(buf), 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return struct.unpack(_SCHED_ATTR, buf.raw)[5]


def set_thread_slice(tid: int, ns: int) -> int | None:
    """Give thread ``tid`` a fair time slice of ``ns``; return the slice it then has [ns].

    The thread keeps its policy and niceness; a thread that is not SCHED_OTHER or
    SCHED_BATCH (a SCHED_IDLE helper, a SCHED_FIFO thread) is left as it is (None).
    """
    policy = os.sched_getscheduler(tid)
    if policy not in (os.SCHED_OTHER, os.SCHED_BATCH):
        return None
    nice = os.getpriority(os.PRIO_PROCESS, tid)
    libc, number = _sched_attr_call(_SYS_SCHED_SETATTR)
    attr = struct.pack(_SCHED_ATTR, struct.calcsize(_SCHED_ATTR), policy, 0, nice, 0, ns,
                       0, 0, 0, 0)
    buf = ctypes.create_string_buffer(attr, len(attr))
    if libc.syscall(number, tid, buf, 0) != 0:
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))
    return thread_slice_ns(tid)


def threads(pid: int | str = 'self') -> list[int]:
    """Return the thread ids of process ``pid`` (from /proc/<pid>/task)."""
    return sorted(int(t) for t in os.listdir(f'/proc/{pid}/task'))


def _refused(err: OSError) -> str:
    return errno.errorcode.get(err.errno or 0, str(err.errno)) + f' ({err.strerror})'


#: Listings of the process's threads :func:`apply` makes at most, for threads started while
#: it applies the settings.
RELIST_ROUNDS = 3


def _every_thread(first: list[int], relist: Callable[[], list[int]] | None) -> Iterator[int]:
    """Yield ``first``, then (with ``relist``) the threads started meanwhile, until none is new.

    A thread started by one that does not have the setting yet inherits the old one; it shows
    up in the next listing.
    """
    seen: set[int] = set()
    batch = list(first)
    for _ in range(RELIST_ROUNDS):
        for tid in batch:
            seen.add(tid)
            yield tid
        if relist is None:
            return
        batch = [tid for tid in relist() if tid not in seen]
        if not batch:
            return


def apply(request: RealtimeRequest, tids: list[int] | None = None,
          calls: Syscalls | None = None,
          list_threads: Callable[[], list[int]] = threads) -> list[Outcome]:
    """Apply ``request`` to the threads ``tids`` (default: every thread of this process).

    Returns one :class:`Outcome` per setting asked for (none for a default request). A refusal
    never raises: its outcome says which errno and what would allow it. A thread that ends
    while the settings are applied (ESRCH) is skipped. Without ``tids`` the threads are
    listed with ``list_threads`` and listed again after each pass, so that a thread started
    meanwhile gets the setting too (up to :data:`RELIST_ROUNDS` listings).
    """
    calls = calls or Syscalls.linux()
    outcomes: list[Outcome] = []
    if request.empty:
        return outcomes
    relist = list_threads if tids is None else None
    first = list_threads() if tids is None else tids

    def each_thread(setting: str, call: Callable[[int], None], done: str,
                    hint: str) -> None:
        applied = 0
        for tid in _every_thread(first, relist):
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
    if request.scheduler_slice and not request.thread_priority:
        # (At SCHED_FIFO a thread runs until it blocks: there is no slice to set.)
        _apply_slice(request.scheduler_slice, _every_thread(first, relist), calls, outcomes)
    if request.lock_memory:
        try:
            calls.mlockall(MCL_CURRENT | MCL_FUTURE)
            outcomes.append(Outcome('lock_memory', True,
                                    'lock_memory: mlockall(MCL_CURRENT | MCL_FUTURE) done'))
        except OSError as err:
            outcomes.append(Outcome('lock_memory', False, f'lock_memory: refused, '
                                    f'{_refused(err)}; {_LOCK_HINT}'))
    return outcomes


def _apply_slice(us: int, tids: Iterable[int], calls: Syscalls,
                 outcomes: list[Outcome]) -> None:
    ns = us * 1000
    applied = left = 0
    for tid in tids:
        try:
            got = calls.set_slice(tid, ns)
        except OSError as err:
            if err.errno == errno.ESRCH:
                continue
            outcomes.append(Outcome('scheduler_slice', False, f'scheduler_slice: refused, '
                                    f'{_refused(err)}; custom slices need Linux 6.12 or later'))
            return
        if got is None:
            left += 1
        elif got != ns:
            # An older kernel takes sched_runtime of a fair thread and ignores it.
            outcomes.append(Outcome('scheduler_slice', False, f'scheduler_slice: not taken '
                                    f'by this kernel (the thread\'s slice is {got / 1000:g} '
                                    f'us; custom slices need Linux 6.12 or later)'))
            return
        else:
            applied += 1
    also = f' ({left} thread(s) at another policy left as they are)' if left else ''
    outcomes.append(Outcome('scheduler_slice', True, f'scheduler_slice: {us} us on '
                            f'{applied} thread(s){also}'))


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
