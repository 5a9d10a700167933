"""The pure core without ROS: real-time factor of one loom, and the batch mode against N.

1. ``beatup_control.offline.run`` (LoomModel + BeatupController in one Python loop, the code
   the nodes call), default parameters at 300 ppm: the real-time factor (loom seconds per
   wall second) of the loop, and of the whole call with the controller's construction (the
   python-control design); wall and CPU time. Baseline measured in the same run: the bare
   model loop (``LoomModel.step`` twice a period with a constant torque, no controller).
2. Where the loop's time goes: the top functions of a cProfile run (``--profile``).
3. ``beatup_control.batch.run_batch``: loom-seconds simulated per wall second for N looms
   stepped together as arrays (N = 1, 10, 100, 1000 by default; loom speeds spread over
   300-600 ppm: a speed sweep; looms share the design of their equal beater and feedback),
   with the real-time factor of ``offline.run`` as the reference.

The 1-minute load average is recorded beside each row.

    .venv/bin/python bench/offline_speed.py [--picks 200] [--batch-picks 10] [--looms ...]
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
from pathlib import Path
import pstats
import sys
import time

from benchlib import scrub
import numpy as np

from beatup_control.batch import run_batch
from beatup_control.controller import BeatupController
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_sim.model import BeaterParams, LoomModel, ShaftParams

REPO = Path(__file__).resolve().parent.parent


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def timed(fn):
    """Return (result, wall s, CPU s) of ``fn()``."""
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def model_loop(periods: int) -> None:
    """Run the bare model: two steps a period with a constant torque."""
    model = LoomModel(BeaterParams(), ShaftParams(), 0.0005)
    step = model.step
    for _ in range(periods):
        step(1.0)
        step(1.0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=200, help='picks of the one-loom run')
    parser.add_argument('--batch-picks', type=int, default=10)
    parser.add_argument('--looms', type=int, nargs='+', default=[1, 10, 100, 1000])
    parser.add_argument('--profile', action='store_true', help='print the cProfile top 15')
    parser.add_argument('--json', type=Path,
                        default=REPO / 'bench' / 'results' / 'offline_speed.json')
    args = parser.parse_args(argv)
    beater, shaft = BeaterParams(), ShaftParams()
    out: dict = {'loadavg_start': os.getloadavg()}

    log('construction of the controller (design) ...')
    _, build, build_cpu = timed(lambda: BeatupController(
        beater, ProfileParams(), FeedbackParams(), shaft_speed=shaft.speed))
    log(f'offline.run, {args.picks} picks at 300 ppm ...')
    r, wall, cpu = timed(lambda: run(beater, shaft, picks=args.picks))
    load_run = os.getloadavg()[0]
    periods = r.t.size
    sim = periods / 1000.0
    log(f'bare model loop, {periods} periods ...')
    _, m_wall, m_cpu = timed(lambda: model_loop(periods))
    loop = wall - build
    out['one_loom'] = {
        'periods': periods, 'sim_s': sim, 'wall_s': wall, 'cpu_s': cpu, 'construct_s': build,
        'rtf_call': sim / wall, 'rtf_loop': sim / loop,
        'rtf_loop_cpu': sim / (cpu - build_cpu),  # (the construction's own CPU time)
        'us_per_period': 1e6 * loop / periods, 'model_us_per_period': 1e6 * m_wall / periods,
        'model_rtf': sim / m_wall, 'load1': load_run}
    o = out['one_loom']
    print(f"One loom, offline.run, {args.picks} picks at 300 ppm ({sim:g} s of loom time), "
          f"load {load_run:.2f}:\n")
    print('| what | µs per period | real-time factor | x bare model |')
    print('|---|---|---|---|')
    print(f"| bare model loop (LoomModel.step x2) | {o['model_us_per_period']:.1f} | "
          f"{o['model_rtf']:.0f} | 1.00 |")
    print(f"| offline.run loop (construction excluded) | {o['us_per_period']:.1f} | "
          f"{o['rtf_loop']:.1f} (CPU time: {o['rtf_loop_cpu']:.1f}) | "
          f"{o['us_per_period'] / o['model_us_per_period']:.2f} |")
    print(f"| offline.run call (incl. {build:.2f} s construction) | "
          f"{1e6 * wall / periods:.1f} | {o['rtf_call']:.1f} | |\n")

    if args.profile:
        prof = cProfile.Profile()
        prof.enable()
        run(beater, shaft, picks=50)
        prof.disable()
        text = io.StringIO()
        pstats.Stats(prof, stream=text).sort_stats('tottime').print_stats(15)
        lines = [x for x in text.getvalue().splitlines() if x.strip()]
        start = next(i for i, x in enumerate(lines) if x.lstrip().startswith('ncalls'))
        print('cProfile of offline.run (50 picks), top 15 by own time:\n')
        print('```')
        print('\n'.join(scrub(x)[:140] for x in lines[start:start + 16]))
        print('```\n')

    rows = []
    rtf_one = o['rtf_loop']
    for n in args.looms:
        ppm = np.linspace(300.0, 600.0, n) if n > 1 else np.array([300.0])
        shafts = [ShaftParams(picks_per_minute=float(p)) for p in ppm]
        log(f'batch, {n} looms, {args.batch_picks} picks ...')
        res, b_wall, b_cpu = timed(lambda s=shafts: run_batch(
            [beater] * len(s), s, picks=args.batch_picks))
        rows.append({'looms': n, 'loom_s': res.simulated, 'wall_s': b_wall,
                     'construct_s': res.construct_seconds, 'loop_s': res.loop_seconds,
                     'loom_s_per_s': res.simulated / res.loop_seconds,
                     'loom_s_per_s_call': res.simulated / b_wall,
                     'x_offline': res.simulated / res.loop_seconds / rtf_one,
                     'load1': os.getloadavg()[0]})
        log(f'    {rows[-1]["loom_s_per_s"]:.0f} loom-s/s')
    out['batch'] = rows
    print(f'Batch mode, {args.batch_picks} picks per loom, looms spread over 300-600 ppm:\n')
    print('| looms | loom-seconds | wall s (construction) | loom-s per wall s, loop | '
          'incl. construction | x offline.run (one loom) | load1 |')
    print('|---|---|---|---|---|---|---|')
    for b in rows:
        print(f"| {b['looms']} | {b['loom_s']:.0f} | {b['wall_s']:.1f} ({b['construct_s']:.1f})"
              f" | {b['loom_s_per_s']:.0f} | {b['loom_s_per_s_call']:.0f} | "
              f"{b['x_offline']:.1f} | {b['load1']:.2f} |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
