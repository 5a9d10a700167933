"""The machine's own floor: how late a 1 kHz sleeper wakes while other processes want a core.

No ROS here. A thread sleeps to the next 1 ms boundary (``time.sleep`` to an absolute
target, as a timer does) for ``--seconds`` and records how late each wake-up is. It runs

- with the default scheduler (SCHED_OTHER, nice 0, the kernel's default time slice),
- with a short time slice (``sched_setattr`` ``sched_runtime`` = ``--slice-us``; Linux 6.12
  and later let a SCHED_OTHER task ask for a slice of 0.1 to 100 ms without privileges, and
  a task with a shorter slice may preempt the running one when it wakes), and
- at SCHED_FIFO 50 where the process may (``thread_priority`` 50 of the nodes),

each beside: nothing (``idle``); two busy loops at nice 19 (``nice19``: background work, a
build, a helper); two busy loops at nice 0 (``busy``: any other user's work); a Python
process that imports rclpy and starts a participant, again and again (``joiner``: what a
``ros2`` command costs the machine). The variants alternate within each condition, so a
change of the machine's load hits them alike.

The loop's period has about four such wake-ups in a row (the loom's timer, the
controller's DDS receive thread and executor, the loom's receive thread): a late wake-up
here is a late command there.

    .venv/bin/python bench/sched_latency.py [--seconds 5] [--repeats 3]
        [--out bench/results/sched_latency]

Output: a table on stdout and ``<out>.md`` / ``<out>.json``.
"""

from __future__ import annotations

import argparse
import ctypes
import os
from pathlib import Path
import subprocess
import sys
import threading
import time
from typing import Any

from benchlib import REPO, log, machine, random_domain, ros_env, write_results
import numpy as np

CONDITIONS = ('idle', 'nice19', 'busy', 'joiner')
BURN = 'while True: pass'
JOINER = ('import rclpy, time\nrclpy.init()\nn = rclpy.create_node("bench_joiner")\n'
          'time.sleep(0.3)\nn.destroy_node()\nrclpy.shutdown()\n')


class _SchedAttr(ctypes.Structure):
    _fields_ = [('size', ctypes.c_uint32), ('sched_policy', ctypes.c_uint32),
                ('sched_flags', ctypes.c_uint64), ('sched_nice', ctypes.c_int32),
                ('sched_priority', ctypes.c_uint32), ('sched_runtime', ctypes.c_uint64),
                ('sched_deadline', ctypes.c_uint64), ('sched_period', ctypes.c_uint64),
                ('sched_util_min', ctypes.c_uint32), ('sched_util_max', ctypes.c_uint32)]


_SYS_SCHED_SETATTR = {'x86_64': 314, 'aarch64': 274}.get(os.uname().machine)


def set_slice(us: float) -> str | None:
    """Ask for a SCHED_OTHER time slice of ``us`` µs for this thread; the refusal or None."""
    if _SYS_SCHED_SETATTR is None:
        return f'sched_setattr: unknown syscall number on {os.uname().machine}'
    libc = ctypes.CDLL(None, use_errno=True)
    attr = _SchedAttr(size=ctypes.sizeof(_SchedAttr), sched_policy=0,
                      sched_runtime=int(us * 1000))
    if libc.syscall(_SYS_SCHED_SETATTR, 0, ctypes.byref(attr), 0) != 0:
        err = ctypes.get_errno()
        return f'sched_setattr: {os.strerror(err)}'
    return None


def sleeper(seconds: float, variant: str, slice_us: float) -> dict[str, Any]:
    """Run the 1 kHz sleeper on a new thread under ``variant``; its lateness [µs]."""
    out: dict[str, Any] = {}

    def run() -> None:
        if variant == 'slice':
            out['refused'] = set_slice(slice_us)
        elif variant == 'fifo':
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
            except OSError as err:
                out['refused'] = f'SCHED_FIFO: {err.strerror}'
        late = np.empty(int(seconds * 1000) + 10)
        n = 0
        target = time.monotonic_ns() // 1_000_000 * 1_000_000 + 1_000_000
        end = target + int(seconds * 1e9)
        while target < end and n < late.size:
            delay = (target - time.monotonic_ns()) * 1e-9
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic_ns()
            late[n] = (now - target) * 1e-3
            n += 1
            target = max(target + 1_000_000, now // 1_000_000 * 1_000_000 + 1_000_000)
        out['late_us'] = late[:n]

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return out


class Load:
    """The other processes of a condition, started on entry and stopped on exit."""

    def __init__(self, condition: str) -> None:
        self.condition = condition
        self.procs: list[subprocess.Popen] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> Load:
        """Start the condition's processes."""
        c = self.condition
        if c in ('nice19', 'busy'):
            pre = ['nice', '-n', '19'] if c == 'nice19' else []
            self.procs = [subprocess.Popen(pre + [sys.executable, '-c', BURN])
                          for _ in range(2)]
        elif c == 'joiner':
            env = ros_env(random_domain())
            self._thread = threading.Thread(target=self._join, args=(env,), daemon=True)
            self._thread.start()
        time.sleep(0.3)
        return self

    def _join(self, env: dict[str, str]) -> None:
        while not self._stop.is_set():
            subprocess.run([sys.executable, '-c', JOINER], env=env, stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL, timeout=60)

    def __exit__(self, *exc: Any) -> None:
        """Stop them."""
        self._stop.set()
        for p in self.procs:
            p.kill()
            p.wait()
        if self._thread is not None:
            self._thread.join()


def kernel() -> str:
    """Return the kernel release and its timer tick (CONFIG_HZ, where /proc/config.gz says)."""
    import gzip
    text = os.uname().release
    try:
        with gzip.open('/proc/config.gz', 'rt') as f:
            hz = next((ln.split('=')[1].strip() for ln in f if ln.startswith('CONFIG_HZ=')),
                      None)
        if hz:
            text += f', CONFIG_HZ={hz} (a tick every {1000 / int(hz):g} ms)'
    except OSError:
        pass
    return text


def summary(late: np.ndarray) -> dict[str, float]:
    """Percentiles of the lateness [µs] and the share of wake-ups more than 1 and 4 ms late."""
    p50, p99, p999, worst = np.percentile(late, [50, 99, 99.9, 100])
    return {'n': int(late.size), 'p50_us': float(p50), 'p99_us': float(p99),
            'p999_us': float(p999), 'max_us': float(worst),
            'over_1ms_pct': float(100 * (late > 1000).mean()),
            'over_4ms_pct': float(100 * (late > 4000).mean())}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--seconds', type=float, default=5.0, help='per variant and repeat')
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--slice-us', type=float, default=100.0)
    ap.add_argument('--conditions', nargs='+', choices=CONDITIONS, default=list(CONDITIONS))
    ap.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' / 'sched_latency')
    args = ap.parse_args(argv)
    variants = ['default', 'slice', 'fifo']
    rows, refusals = [], {}
    for condition in args.conditions:
        late: dict[str, list[np.ndarray]] = {v: [] for v in variants}
        with Load(condition):
            for rep in range(args.repeats):
                for v in variants:
                    r = sleeper(args.seconds, v, args.slice_us)
                    if r.get('refused'):
                        refusals[v] = r['refused']
                    late[v].append(r['late_us'])
                    log(f'  {condition} {v} {rep + 1}/{args.repeats}: max '
                        f'{r["late_us"].max() / 1e3:.2f} ms')
        for v in variants:
            rows.append({'condition': condition, 'variant': v,
                         'refused': refusals.get(v), **summary(np.concatenate(late[v]))})
    lines = [f'1 kHz sleeper, {args.seconds:g} s x {args.repeats} per variant, alternating; '
             f'slice {args.slice_us:g} µs; kernel {kernel()}; '
             + ', '.join(f'{k} {v}' for k, v in machine().items()) + '.',
             f'Command: `.venv/bin/python bench/sched_latency.py --seconds {args.seconds:g} '
             f'--repeats {args.repeats}`', '',
             '| beside | scheduler | wake-ups | late p50 / p99 / p99.9 / max µs | > 1 ms % | '
             '> 4 ms % |', '|---|---|---|---|---|---|']
    names = {'default': 'default (SCHED_OTHER)', 'slice': f'{args.slice_us:g} µs slice',
             'fifo': 'SCHED_FIFO 50'}
    for r in rows:
        name = names[r['variant']] + (f' (refused: {r["refused"]})' if r['refused'] else '')
        lines.append(f"| {r['condition']} | {name} | {r['n']} | {r['p50_us']:.0f} / "
                     f"{r['p99_us']:.0f} / {r['p999_us']:.0f} / {r['max_us']:.0f} | "
                     f"{r['over_1ms_pct']:.2f} | {r['over_4ms_pct']:.3f} |")
    write_results(args.out, '\n'.join(lines) + '\n', {
        'argv': sys.argv[1:] if argv is None else argv, 'machine': machine(), 'kernel': kernel(),
        'rows': rows})
    return 0


if __name__ == '__main__':
    sys.exit(main())
