"""A feedback re-design beside a 1 kHz Python loop, in a thread or in a worker process.

The GIL question of the controller node (docs/realtime.md, "The control path"): the node's
off-path thread waits for a live re-design (``beatup_control.design.design``, python-control,
about 5 ms; 50 to 70 ms when this benchmark was recorded). Done in that thread, the design
holds the GIL in chunks; done in a worker process (``concurrent.futures.ProcessPoolExecutor``,
the design's inputs pickled), the thread only waits.

In one process, the main thread runs a stand-in control loop: it sleeps until each 1 ms
deadline, then does about 100 µs of Python work (the controller callback's order of cost).
The loop records how late each period's work ended after its deadline. Three conditions, in
one run, each for ``--seconds``:

- ``idle``: nothing else;
- ``thread``: a second thread re-designs back to back (``design`` called in the thread);
- ``process``: a second thread submits the re-designs to a one-worker process pool and waits
  for each result (what the node's off-path thread does with ``design_worker: process``).

Reported per condition: the designs done, the lateness p50 / p99 / p99.9 / max, and the
periods whose work ended more than 1 ms and 3 ms (the loom's watchdog) after their deadline.

    .venv/bin/python bench/design_worker.py [--seconds 10]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import multiprocessing
import os
from pathlib import Path
import sys
import threading
import time

from benchlib import REPO, write_results
import numpy as np


def _work(n: int = 300) -> float:
    x = 0.0
    for i in range(n):
        x += (i * 0.5) ** 0.5
    return x


def loop(seconds: float) -> np.ndarray:
    """Run the stand-in 1 kHz loop; return the lateness of each period's end [µs]."""
    period = 1_000_000
    n = int(seconds * 1000)
    late = np.zeros(n)
    t0 = time.monotonic_ns() + period
    for k in range(n):
        deadline = t0 + k * period
        now = time.monotonic_ns()
        if deadline > now:
            time.sleep((deadline - now) * 1e-9)
        _work()
        late[k] = (time.monotonic_ns() - deadline) * 1e-3
    return late


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=10.0)
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' /
                        'design_worker')
    parser.add_argument('--switch-interval', type=float, default=None,
                        help='sys.setswitchinterval for the run [s] (default: as imported, '
                        'which the off-path thread lowers to 0.5 ms)')
    args = parser.parse_args(argv)
    if args.switch_interval is not None:
        sys.setswitchinterval(args.switch_interval)
    from beatup_control.design import design
    from beatup_control.params import FeedbackParams
    from beatup_control.ros.node import _design_in_worker
    from beatup_sim.model import BeaterParams

    beater = BeaterParams()
    weights = [FeedbackParams(weight_position=w) for w in (2e6, 4e6)]
    t = time.perf_counter()
    design(beater, weights[0])
    one = time.perf_counter() - t
    pool = concurrent.futures.ProcessPoolExecutor(
        max_workers=1, mp_context=multiprocessing.get_context('forkserver'))
    pool.submit(_design_in_worker, beater, weights[0]).result()  # warm
    rows = {}
    for cond in ('idle', 'thread', 'process'):
        stop = threading.Event()
        done = [0]

        def redesign(cond: str = cond, stop: threading.Event = stop,
                     done: list[int] = done) -> None:
            i = 0
            while not stop.is_set():
                fb = weights[i % 2]
                if cond == 'thread':
                    design(beater, fb)
                else:
                    pool.submit(_design_in_worker, beater, fb).result()
                done[0] += 1
                i += 1

        worker = threading.Thread(target=redesign) if cond != 'idle' else None
        if worker is not None:
            worker.start()
        late = loop(args.seconds)
        stop.set()
        if worker is not None:
            worker.join()
        q = np.percentile(late, [50, 99, 99.9, 100])
        rows[cond] = {'designs': done[0], 'p50': q[0], 'p99': q[1], 'p99.9': q[2],
                      'max': q[3], 'over_1ms': int((late > 1000).sum()),
                      'over_3ms': int((late > 3000).sum()), 'periods': int(late.size)}
        print(f'{cond}: {done[0]} designs, lateness p99 {q[1]:.0f} max {q[3]:.0f} us',
              file=sys.stderr, flush=True)
    pool.shutdown()
    lines = [f'A 1 kHz Python loop (~100 µs of work a period) beside back-to-back feedback '
             f're-designs ({1e3 * one:.0f} ms each here), {args.seconds:g} s per condition; '
             f'load1 {os.getloadavg()[0]:.2f} at the end; GIL switch interval '
             f'{1e3 * sys.getswitchinterval():g} ms.',
             f'Command: `.venv/bin/python bench/design_worker.py --seconds {args.seconds:g}`.',
             '', '| re-design | designs | lateness p50 / p99 / p99.9 / max µs | x idle p99.9 | '
             'periods > 1 ms | periods > 3 ms |', '|---|---|---|---|---|---|']
    base = rows['idle']['p99.9']
    for cond, r in rows.items():
        lines.append(f"| {cond} | {r['designs']} | {r['p50']:.0f} / {r['p99']:.0f} / "
                     f"{r['p99.9']:.0f} / {r['max']:.0f} | {r['p99.9'] / base:.1f} | "
                     f"{r['over_1ms']} | {r['over_3ms']} |")
    write_results(args.out, '\n'.join(lines) + '\n', rows)
    return 0


if __name__ == '__main__':
    sys.exit(main())
