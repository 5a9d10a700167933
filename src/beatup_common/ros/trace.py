"""Opt-in loop timing for the nodes: time stamps kept in preallocated arrays, dumped at exit.

Off unless the environment variable ``BEATUP_TRACE`` names a directory. Then a node that
asks for a :class:`LoopTrace` (:meth:`LoopTrace.from_env`) gets one, wraps the callbacks and
publish calls it wants timed (:meth:`LoopTrace.wrap`), and at interpreter exit writes
``<dir>/<node name>-<pid>.npz`` with one ``(n, 3)`` int64 array per channel: the message's
``header.stamp`` [ns], and the monotonic clock [ns] just before and just after the call.
When the variable is not set nothing is wrapped, so tracing costs nothing when off.

The benchmarks under ``bench/`` (``loop_latency.py``, ``scale.py``) read these files; the
monotonic clock is system-wide, so times from two processes can be subtracted.

This module imports nothing from ROS.
"""

from __future__ import annotations

import atexit
from collections.abc import Callable
import os
from pathlib import Path
import time
from typing import Any

import numpy as np

__all__ = ['ENV', 'CAPACITY_ENV', 'LoopTrace']

#: Directory the traces are written to; tracing is off when unset or empty.
ENV = 'BEATUP_TRACE'
#: Rows kept per channel (default 2**20, about 17 min at 1 kHz; later calls are not kept).
CAPACITY_ENV = 'BEATUP_TRACE_CAPACITY'


class LoopTrace:
    """Channels of ``(stamp_ns, before_ns, after_ns)`` rows in preallocated arrays.

    Parameters
    ----------
    path : Path
        File written by :meth:`dump` (``.npz``).
    capacity : int
        Rows per channel; rows past it are counted but not kept.

    """

    def __init__(self, path: Path, capacity: int = 1 << 20) -> None:
        self.path = Path(path)
        self.capacity = int(capacity)
        self.meta: dict[str, int | float] = {}
        """Numbers written beside the channels (e.g. the node's clock bases)."""
        self._rows: dict[str, np.ndarray] = {}
        self._count: dict[str, list[int]] = {}

    @classmethod
    def from_env(cls, node_name: str) -> LoopTrace | None:
        """Return a trace for ``node_name`` (dumped at exit) if ``BEATUP_TRACE`` is set."""
        folder = os.environ.get(ENV, '')
        if not folder:
            return None
        name = node_name.strip('/').replace('/', '.') or 'node'
        capacity = int(os.environ.get(CAPACITY_ENV, 1 << 20))
        trace = cls(Path(folder) / f'{name}-{os.getpid()}.npz', capacity)
        atexit.register(trace.dump)
        return trace

    def wrap(self, channel: str, fn: Callable[[Any], Any]) -> Callable[[Any], Any]:
        """Return ``fn`` timed into ``channel``: ``fn(msg)`` with ``msg.header.stamp`` kept."""
        rows = self._rows[channel] = np.zeros((self.capacity, 3), dtype=np.int64)
        count = self._count[channel] = [0]
        capacity = self.capacity
        clock = time.monotonic_ns

        def timed(msg: Any) -> Any:
            t0 = clock()
            out = fn(msg)
            t1 = clock()
            i = count[0]
            count[0] = i + 1
            if i < capacity:
                stamp = msg.header.stamp
                row = rows[i]
                row[0] = stamp.sec * 1_000_000_000 + stamp.nanosec
                row[1] = t0
                row[2] = t1
            return out

        return timed

    def record(self, channel: str, stamp_ns: int, before_ns: int, after_ns: int) -> None:
        """Keep one row in ``channel`` (created at its first row): work timed by the caller."""
        rows = self._rows.get(channel)
        if rows is None:
            rows = self._rows[channel] = np.zeros((self.capacity, 3), dtype=np.int64)
            self._count[channel] = [0]
        count = self._count[channel]
        i = count[0]
        count[0] = i + 1
        if i < self.capacity:
            rows[i] = (stamp_ns, before_ns, after_ns)

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the rows kept per channel (views), plus ``<channel>_calls`` counts."""
        out: dict[str, np.ndarray] = {}
        for name, rows in self._rows.items():
            n = self._count[name][0]
            out[name] = rows[:min(n, self.capacity)]
            out[f'{name}_calls'] = np.array(n)
        for key, value in self.meta.items():
            out[f'meta_{key}'] = np.array(value)
        return out

    def dump(self) -> None:
        """Write the arrays to :attr:`path` (called at exit)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(self.path, **self.arrays())
