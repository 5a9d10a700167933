"""Closed loop against the feedforward-only baseline, 1000 picks at 300 and 600 ppm.

Runs :func:`beatup_control.offline.run` (``LoomModel`` + ``BeatupController`` in lockstep,
the one-period delay of docs/CONTRACT.md, default parameters) for each loom speed in each
mode, with the loom running up from rest, prints progress on stderr and the comparison table
(markdown) on stdout, followed by the controller's update timing (each
``BeatupController.update`` call, in wall time over the 1000-pick runs and in CPU time over a
shorter run; all updates, and the updates that re-plan after an impact apart).

    .venv/bin/python bench/closed_loop.py                  # 300 and 600 ppm, 1000 picks
    .venv/bin/python bench/closed_loop.py --picks 200 --ppm 450
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from beatup_control.controller import Flags
from beatup_control.offline import markdown_table, run
from beatup_control.params import FeedbackParams
from beatup_sim.model import BeaterParams, ShaftParams


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0])
    parser.add_argument('--picks', type=int, default=1000)
    parser.add_argument('--run-up', type=float, nargs='+', default=[1.0, 0.0],
                        help='run-up times from rest [s]: the first is the main table, the '
                        'others add starting-mark rows (default: 1.0 0.0)')
    args = parser.parse_args(argv)
    beater = BeaterParams()
    results: dict[str, dict] = {}
    timing = []
    marks = []
    for ppm in args.ppm:
        for k, run_up in enumerate(args.run_up):
            shaft = ShaftParams(picks_per_minute=ppm, run_up_time=run_up)
            modes = ('closed_loop', 'feedforward_only') if k == 0 else ('closed_loop',)
            runs = {}
            for mode in modes:
                t0 = time.perf_counter()

                def progress(pick: int, picks: int, mode: str = mode, ppm: float = ppm,
                             run_up: float = run_up) -> None:
                    if pick % 100 == 0:
                        print(f'  {ppm:g} ppm run-up {run_up:g} s {mode}: pick {pick}/{picks}',
                              file=sys.stderr, flush=True)

                r = run(beater, shaft, feedback=FeedbackParams(mode=mode), picks=args.picks,
                        time_updates=(k == 0 and mode == 'closed_loop'), progress=progress)
                print(f'  done in {time.perf_counter() - t0:.1f} s', file=sys.stderr,
                      flush=True)
                runs[mode] = r
                if r.update_time is not None:
                    replan = (r.flags & Flags.REPLANNED) != 0
                    timing.append((f'{ppm:g} (wall time)', r.update_time, replan))
            if k == 0:
                results[f'{ppm:g} ppm'] = runs
            else:
                marks.append((ppm, run_up, runs['closed_loop'].summary()))
    print(f'Lockstep offline loop, default parameters, {args.picks} picks per run, loom '
          f'running up from rest in {args.run_up[0]:g} s.\n')
    print(markdown_table(results, beater.torque_limit))
    if marks:
        print('\nStarting mark (closed loop) for other run-up times:\n')
        print('| ppm | run-up [s] | impact velocity CV [%] | '
              'starting mark: max dev. from the set velocity [%] |')
        print('|---|---|---|---|')
        for ppm, run_up, s in marks:
            print(f'| {ppm:g} | {run_up:g} | {100 * s.impact_velocity_cv:.3f} | '
                  f'{100 * s.starting_mark:.3f} |')
    for ppm in args.ppm:
        # the same closed loop again, timing each update in CPU time (thread_time), which
        # other processes on a shared machine do not inflate
        r = run(beater, ShaftParams(picks_per_minute=ppm, run_up_time=args.run_up[0]),
                picks=min(args.picks, 300), time_updates=True, update_clock=time.thread_time)
        timing.append((f'{ppm:g} (CPU time, {min(args.picks, 300)} picks)', r.update_time,
                       (r.flags & Flags.REPLANNED) != 0))
    print('\nController update time (closed loop, this machine), microseconds:\n')
    print('| ppm | updates | p50 | p99 | p99.9 | max | re-plan updates | their p50 | p99 | '
          'max |')
    print('|---|---|---|---|---|---|---|---|---|---|')
    for ppm, ut, replan in timing:
        us = 1e6 * ut
        q = np.percentile(us, [50, 99, 99.9, 100])
        r = us[replan]
        rq = np.percentile(r, [50, 99, 100]) if r.size else [np.nan] * 3
        print(f'| {ppm} | {us.size} | {q[0]:.1f} | {q[1]:.1f} | {q[2]:.1f} | {q[3]:.0f} | '
              f'{r.size} | {rq[0]:.1f} | {rq[1]:.1f} | {rq[2]:.0f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
