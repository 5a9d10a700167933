"""A helper process whose work runs only when the loop is idle: paced by tokens.

On a machine with few cores any work on another core slows the control path, whatever its
scheduling policy (docs/realtime.md): a feedback design at ``SCHED_IDLE`` beside the loop
still took one period in ten. A paced job runs in slices instead, one slice per token,
and the node sends a token at the idle instant of each period (just after its command is
out), so the helper computes while the loop waits for its next message, not while it
works.

The helper side (:class:`Pacer`, started in the worker process) holds the job's interpreter
lock while it waits for a token: a thread that waits in ``poll(2)`` through
:class:`ctypes.PyDLL` (which keeps the GIL) stops every other Python thread of its process,
the job's too, without a signal, and the process uses no CPU meanwhile. For each token it
lets go for the token's slice (:func:`token`: :data:`SLICE` of the loop's period, sent
:data:`DELAY` of a period after the idle instant). It stops pacing, and the job runs free, on
:data:`FREE`, when the node sends no token for :data:`PATIENCE` seconds (a loop that does
not run) or when the node's end of the pipe closes: a stuck or vanished node never leaves
the job waiting. A job not asked to be paced is never held.

The node side is one non-blocking ``os.write`` of a byte a period (:func:`send`), at the
idle instants :func:`pace_until` waits for.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import select
import sys
import threading
import time
from typing import Any, Callable, Iterator

__all__ = ['SLICE', 'DELAY', 'PATIENCE', 'SWITCH_INTERVAL', 'UNIT', 'GO', 'FREE', 'Pacer',
           'send', 'token', 'pace_until']

#: How long the job runs for one token, as a share of the loop's period (0.2 ms at 1 kHz).
SLICE = 0.2
#: How long after the idle instant the node sends the token, as a share of the period: the
#: command's way to the loom (about 0.15 ms at 1 kHz here), during which the job waits.
DELAY = 0.15
#: A token's byte is its slice in these units [s] (1 to 255: 10 µs to 2.55 ms).
UNIT = 1e-5
#: A paced job runs free when no token came for this long [s].
PATIENCE = 0.02
#: The helper's GIL switch interval [s]: how soon the pacer takes the lock back after a
#: slice (CPython's default, 5 ms, would let a slice run on that long).
SWITCH_INTERVAL = 1e-4
#: Run free until the job ends (a token of no slice).
FREE = b'\x00'


def token(slice_s: float) -> bytes:
    """Return the token for a slice of ``slice_s`` seconds (10 µs to 2.55 ms)."""
    return bytes([min(255, max(1, round(slice_s / UNIT)))])


#: The token of a 1 kHz loop: a slice of 0.2 ms.
GO = token(SLICE * 1e-3)

_POLLIN = 0x001


class _PollFd(ctypes.Structure):
    _fields_ = [('fd', ctypes.c_int), ('events', ctypes.c_short), ('revents', ctypes.c_short)]


def send(fd: int, token: bytes = GO) -> None:
    """Send ``token`` on the pacing pipe ``fd`` (non-blocking; a full pipe drops it)."""
    with contextlib.suppress(BlockingIOError, BrokenPipeError):
        os.write(fd, token)


def pace_until(future: Any, wait: Callable[[], bool], pace: Callable[[bytes], None],
               period: float = 1e-3) -> None:
    """Pace a helper's job until ``future`` is done (the node's side).

    ``wait`` returns at the loop's next idle instant (True) or at its timeout (False: no
    period ended, the loop is not running). After each idle instant, ``DELAY`` of the
    loop's ``period`` [s] later, ``pace`` gets the token of a slice of ``SLICE`` of the
    period; on a timeout it gets :data:`FREE`, and this returns.
    """
    delay, go = DELAY * period, token(SLICE * period)
    while not future.done():
        if not wait():
            pace(FREE)
            return
        time.sleep(delay)
        pace(go)


class Pacer:
    """The helper's side: holds a paced job between tokens read from ``fd``.

    Create it in the helper process (a worker's initializer); run each job to be paced in
    :meth:`paced`. ``patience``: how long a paced job waits for a token before it runs
    free [s].
    """

    def __init__(self, fd: int, patience: float = PATIENCE) -> None:
        self._fd = fd
        self._patience = max(1, round(patience * 1000))  # poll(2) takes milliseconds
        libc = ctypes.PyDLL(None)  # PyDLL: the calls keep the GIL (the point of the pacer)
        self._poll = libc.poll
        self._poll.argtypes = [ctypes.POINTER(_PollFd), ctypes.c_ulong, ctypes.c_int]
        self._read = libc.read
        self._read.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_size_t]
        self._read.restype = ctypes.c_ssize_t
        self._pfd = _PollFd(fd, _POLLIN, 0)
        self._buf = ctypes.create_string_buffer(1)
        self._start = threading.Event()
        self._idle = threading.Event()
        self._idle.set()
        self._done = True
        self.slices = 0
        """Slices run so far (all jobs)."""
        self.freed = 0
        """Jobs that ended up running free (FREE, no token for PATIENCE, or the node gone)."""
        sys.setswitchinterval(SWITCH_INTERVAL)
        threading.Thread(target=self._run, name='pacer', daemon=True).start()

    @contextlib.contextmanager
    def paced(self) -> Iterator[None]:
        """Run the body of the ``with`` block paced by the tokens."""
        self._drain()
        self._done = False
        self._idle.clear()
        self._start.set()
        try:
            yield
        finally:
            self._done = True
            self._idle.wait()  # the pacer has let go (a slice at most): its counts are final

    def _drain(self) -> None:
        # Tokens sent for an earlier job after it ended.
        while select.select([self._fd], [], [], 0)[0]:
            if not os.read(self._fd, 4096):
                return  # the node's end is closed

    def _run(self) -> None:
        patience = self._patience
        while True:
            self._start.wait()
            self._start.clear()
            freed = False
            while not self._done:
                # Here the GIL is held: the job waits until a token comes.
                if self._poll(ctypes.byref(self._pfd), 1, patience) <= 0:
                    freed = True  # no token: the node is not pacing (its loop stopped)
                    break
                if self._read(self._fd, self._buf, 1) != 1 or self._buf.raw == FREE:
                    freed = True  # the node's end closed, or run free
                    break
                self.slices += 1
                time.sleep(self._buf.raw[0] * UNIT)  # the job's slice (the GIL let go)
            self.freed += freed
            self._idle.set()
