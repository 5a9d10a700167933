"""Learning on against learning off: the controller at the nominal defaults on a loom that differs.

Offline lockstep loop (:func:`beatup_control.offline.run`, the loop a lockstep ROS run gives
bit for bit), 1000 picks at 300 and at 600 ppm, the controller always told the nominal
defaults (``BeaterParams()``, the paper's impact law) while the loom is:

J ±30 %, K ±30 %, c ×10, the fell ±5 mrad, a restitution impact (``newton``, e = 0.3 and 0.7),
a real sensor (encoder 2^17 counts with 0.05 rad/s velocity noise, and 2^12 counts with the
same noise: the controller not told, told the datasheet values ``encoder_counts`` and
``velocity_noise``, told them with a smaller ``process_noise``, and told them with the
time-varying Kalman gain (``kalman_gain: time_varying``), alone and with the process noise
taken from the learned model (``process_noise_estimate``); the sensor cases also over
``--seeds`` noise seeds, a second table), and the nominal loom for reference.

The scenario of every run:

1. start from rest (run-up 1 s) at pick 0;
2. at pick 400 a stop (the controller's jerk-limited stop); once the beater is at rest the
   shaft is at rest again and runs up from rest (1 s), the controller started again: the
   *restart*;
3. at 300 ppm only: at pick 700 a live speed change to 600 ppm (the shaft ramps up in 0.5 s);
4. to pick 1000.

Goals (``beatup_control.metrics.goals``) are checked on windows: "learned" = picks 50 to 399
(within 50 picks of learning), "restart" = the 100 picks from the restart (its starting mark
against the set velocity, the issue's bound 1 %), "speed" = from 20 picks after the speed
change to the end. The starting-mark goal counts in the windows that start from rest only.

Usage: ``python bench/learning.py [--picks 1000] [--seeds 10] [--jobs 2] [--cases ...]
[--out bench/results/learning.md]``
(writes the markdown table and a JSON with every number).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import multiprocessing
from pathlib import Path
import sys
import time
from typing import Any

import numpy as np

from beatup_control.metrics import GOALS, PickMetrics, goals, summarize
from beatup_control.offline import format_value, run
from beatup_control.params import FeedbackParams, LearningParams
from beatup_sim.model import BeaterParams, ShaftParams
from beatup_sim.sensor import Sensor

NOMINAL = BeaterParams()
J0 = NOMINAL.inertia
R = dataclasses.replace


def _datasheet(counts: int, process_noise: float | None = None, **extra: Any
               ) -> FeedbackParams:
    """Return the feedback told the sensor's datasheet values (counts, 0.05 rad/s) only.

    ``process_noise`` None: the default (1 N*m); a value: the model trusted more. ``extra``:
    the estimator's settings (``kalman_gain``, ``process_noise_estimate``).
    """
    if process_noise is not None:
        extra['process_noise'] = process_noise
    return FeedbackParams(encoder_counts=counts, velocity_noise=0.05, **extra)


#: The time-varying Kalman gain with the process noise taken from the learned model.
_TV = {'kalman_gain': 'time_varying'}
_EST = {'kalman_gain': 'time_varying', 'process_noise_estimate': True}


#: name -> (the loom's truth, sensor settings or None[, the controller's feedback])
CASES: dict[str, tuple[Any, ...]] = {
    'nominal': (NOMINAL, None),
    'J +30 %': (R(NOMINAL, beater_inertia=NOMINAL.beater_inertia + 0.3 * J0), None),
    'J -30 %': (R(NOMINAL, beater_inertia=NOMINAL.beater_inertia - 0.3 * J0), None),
    'K +30 %': (R(NOMINAL, shaft_stiffness=1.3 * NOMINAL.shaft_stiffness), None),
    'K -30 %': (R(NOMINAL, shaft_stiffness=0.7 * NOMINAL.shaft_stiffness), None),
    'c x10': (R(NOMINAL, damping=10 * NOMINAL.damping), None),
    'fell +5 mrad': (R(NOMINAL, fell_position=NOMINAL.fell_position + 0.005), None),
    'fell -5 mrad': (R(NOMINAL, fell_position=NOMINAL.fell_position - 0.005), None),
    'newton e=0.3': (R(NOMINAL, impact_model='newton', restitution=0.3), None),
    'newton e=0.7': (R(NOMINAL, impact_model='newton', restitution=0.7), None),
    'encoder 2^17, 0.05 rad/s; controller not told': (NOMINAL, (2**17, 0.05)),
    'encoder 2^12, 0.05 rad/s; controller not told': (NOMINAL, (2**12, 0.05)),
    'encoder 2^17, 0.05 rad/s; datasheet': (NOMINAL, (2**17, 0.05), _datasheet(2**17)),
    'encoder 2^12, 0.05 rad/s; datasheet': (NOMINAL, (2**12, 0.05), _datasheet(2**12)),
    'encoder 2^17, 0.05 rad/s; datasheet, process_noise 0.1': (
        NOMINAL, (2**17, 0.05), _datasheet(2**17, 0.1)),
    'encoder 2^12, 0.05 rad/s; datasheet, process_noise 0.1': (
        NOMINAL, (2**12, 0.05), _datasheet(2**12, 0.1)),
    'encoder 2^12, 0.05 rad/s; datasheet, process_noise 0.03': (
        NOMINAL, (2**12, 0.05), _datasheet(2**12, 0.03)),
    'J +30 %, encoder 2^12; datasheet, process_noise 0.1': (
        R(NOMINAL, beater_inertia=NOMINAL.beater_inertia + 0.3 * J0), (2**12, 0.05),
        _datasheet(2**12, 0.1)),
    'J -30 %, encoder 2^12; datasheet, process_noise 0.1': (
        R(NOMINAL, beater_inertia=NOMINAL.beater_inertia - 0.3 * J0), (2**12, 0.05),
        _datasheet(2**12, 0.1)),
    'encoder 2^12, 0.05 rad/s; datasheet, time_varying': (
        NOMINAL, (2**12, 0.05), _datasheet(2**12, **_TV)),
    'encoder 2^17, 0.05 rad/s; datasheet, time_varying, process_noise_estimate': (
        NOMINAL, (2**17, 0.05), _datasheet(2**17, **_EST)),
    'encoder 2^12, 0.05 rad/s; datasheet, time_varying, process_noise_estimate': (
        NOMINAL, (2**12, 0.05), _datasheet(2**12, **_EST)),
    'J +30 %, encoder 2^12; datasheet, time_varying, process_noise_estimate': (
        R(NOMINAL, beater_inertia=NOMINAL.beater_inertia + 0.3 * J0), (2**12, 0.05),
        _datasheet(2**12, **_EST)),
    'J -30 %, encoder 2^12; datasheet, time_varying, process_noise_estimate': (
        R(NOMINAL, beater_inertia=NOMINAL.beater_inertia - 0.3 * J0), (2**12, 0.05),
        _datasheet(2**12, **_EST)),
}
STOP_PICK, SPEED_PICK, LEARNED_FROM, SPEED_GRACE, RESTART_WINDOW = 400, 700, 50, 20, 100
RUN_UP = 1.0
SHORT = ('2nd', 'settle', 'CV', 'growth', 'torque', 'mark')


class Scenario:
    """The hook of :func:`beatup_control.offline.run`: stop, restart from rest, speed change."""

    def __init__(self, ppm: float, stop_pick: int, speed_pick: int | None) -> None:
        self.ppm, self.stop_pick, self.speed_pick = ppm, stop_pick, speed_pick
        self.stage = 'first'
        self.restart_pick: int | None = None
        self.speed_changed: int | None = None

    def __call__(self, k: int, ctrl: Any, model: Any) -> None:  # noqa: D102
        pick = model.shaft.pick
        if self.stage == 'first' and pick >= self.stop_pick:
            ctrl.stop()
            self.stage = 'stopping'
        elif self.stage == 'stopping' and ctrl.stopped:
            model.shaft.speed = 0.0  # the loom at rest: it runs up again (run_up_time)
            ctrl.start()
            self.restart_pick = pick + 1  # the first whole pick after the restart
            self.stage = 'restarted'
        elif (self.stage == 'restarted' and self.speed_pick is not None
              and pick >= self.speed_pick):
            model.shaft.params = ShaftParams(picks_per_minute=600.0, run_up_time=RUN_UP / 2)
            self.speed_changed = pick
            self.stage = 'speed'


def window(m: PickMetrics, lo: int, hi: int) -> PickMetrics:
    """Return picks ``lo`` to ``hi - 1`` of the per-pick metrics."""
    return PickMetrics(*(x[lo:hi] for x in m))


def check(m: PickMetrics, v_set: float, from_rest: bool, limit: float) -> dict[str, Any]:
    """Summary numbers and the goals of one window (the starting mark only from rest)."""
    s = summarize(m, set_velocity=v_set, from_rest=from_rest)
    met = goals(s, limit)
    if not from_rest:
        met.pop(GOALS[5])
    return {'summary': s.as_dict(), 'goals': met,
            'failed': [SHORT[GOALS.index(g)] for g, ok in met.items() if not ok]}


def one(case: str, ppm: float, learning: bool, picks: int, seed: int = 0) -> dict[str, Any]:
    """Run one case at one speed, learning on or off; return the windows' numbers."""
    truth, sensor, *rest = CASES[case]
    feedback = rest[0] if rest else FeedbackParams()
    scen = Scenario(ppm, STOP_PICK, SPEED_PICK if ppm == 300.0 else None)
    t0 = time.perf_counter()
    r = run(truth, ShaftParams(picks_per_minute=ppm, run_up_time=RUN_UP), picks=picks,
            sensor=None if sensor is None else Sensor(sensor[0], sensor[1], seed),
            controller_beater=NOMINAL, learning=LearningParams(learning=learning),
            feedback=feedback, hook=scen)
    wall = time.perf_counter() - t0
    m = r.metrics()
    v_set, limit = r.profile.beat_up_velocity, truth.torque_limit
    out: dict[str, Any] = {'case': case, 'ppm': ppm, 'learning': learning, 'seconds': wall,
                           'seed': seed,
                           'model_end': list(r.learning['model']) if r.learning else None}
    out['first'] = check(window(m, 0, LEARNED_FROM), v_set, True, limit)
    out['learned'] = check(window(m, LEARNED_FROM, STOP_PICK), v_set, False, limit)
    rp = scen.restart_pick
    end = scen.speed_changed if scen.speed_changed is not None else len(m)
    out['restart_pick'] = rp
    out['restart'] = check(window(m, rp, min(rp + RESTART_WINDOW, end)), v_set, True, limit)
    out['restart_first_deviation'] = float(abs(m.impact_velocity[rp] - v_set) / v_set)
    if scen.speed_changed is not None:
        s = scen.speed_changed
        out['speed_pick'] = s
        out['speed'] = check(window(m, s + SPEED_GRACE, len(m)), v_set, False, limit)
        dev = np.abs(m.impact_velocity[s:s + SPEED_GRACE] - v_set) / v_set
        out['speed_transient_max_dev'] = float(np.nanmax(dev))
    return out


def _one(task: tuple[str, float, bool, int, int]) -> dict[str, Any]:
    return one(*task)


class _Serial:
    """A stand-in for the pool with ``--jobs 1``: the runs in this process, in turn."""

    def __enter__(self) -> '_Serial':
        return self

    def __exit__(self, *exc: object) -> None:
        return None

    def imap(self, fn: Any, tasks: list[Any]) -> Any:  # noqa: D102
        return map(fn, tasks)


def table(results: list[dict[str, Any]]) -> str:
    """Return the markdown table: one row per case, speed and learning setting."""
    head = ('| loom (controller at the nominal defaults) | ppm | learning | picks 50-399: '
            'settling max [pick] | CV [%] | growth | failed | first start: mark [%] | '
            'restart: mark [%] (bound 1 %) | restart: failed | speed change 300->600: '
            'failed (from 20 picks on) |')
    lines = [head, '|---|---:|---|---:|---:|---:|---|---:|---:|---|---|']
    for r in results:
        ls = r['learned']['summary']
        speed = r.get('speed')
        lines.append(
            f"| {r['case']} | {r['ppm']:g} | {'on' if r['learning'] else 'off'} | "
            f"{format_value(ls['settling_max'], '.3f')} | "
            f"{format_value(100 * ls['impact_velocity_cv'], '.3f')}"
            f" | {format_value(ls['growth_factor'], '.2f')} | "
            f"{', '.join(r['learned']['failed']) or '-'}"
            f" | {format_value(100 * r['first']['summary']['starting_mark'], '.2f')} | "
            f"{format_value(100 * r['restart']['summary']['starting_mark'], '.2f')} | "
            f"{', '.join(r['restart']['failed']) or '-'} | "
            f"{'' if speed is None else (', '.join(speed['failed']) or '-')} |")
    return '\n'.join(lines) + '\n'


def seeds_table(results: list[dict[str, Any]]) -> str:
    """Return the table over the sensor's noise seeds: the restart mark's mean and max."""
    lines = ['| loom | ppm | learning | seeds | picks 50-399: CV [%] mean / max | restart: mark '
             '[%] over its 100 picks, mean / max (bound 1 %) | restart: first pick, abs. dev. [%] '
             'mean / max | seeds failing a goal (learned; restart) |',
             '|---|---:|---|---:|---:|---:|---:|---|']
    for r in results:
        runs = [r] + r.get('seeds', [])
        if len(runs) < 2:
            continue
        cv = np.array([100 * x['learned']['summary']['impact_velocity_cv'] for x in runs])
        mark = np.array([100 * x['restart']['summary']['starting_mark'] for x in runs])
        first = np.array([100 * x['restart_first_deviation'] for x in runs])
        bad_l = sum(1 for x in runs if x['learned']['failed'])
        bad_r = sum(1 for x in runs if x['restart']['failed'] or
                    x['restart']['summary']['starting_mark'] > 0.01)
        lines.append(
            f"| {r['case']} | {r['ppm']:g} | {'on' if r['learning'] else 'off'} | {len(runs)} | "
            f"{cv.mean():.3f} / {cv.max():.3f} | {mark.mean():.2f} / {mark.max():.2f} | "
            f"{first.mean():.2f} / {first.max():.2f} | {bad_l}; {bad_r} |")
    return '\n'.join(lines) + '\n'


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_jsonable(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None if math.isnan(x) else str(x)
    return x


def main(argv: list[str] | None = None) -> int:
    """Run every case at 300 and 600 ppm, learning off and on; write the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--picks', type=int, default=1000)
    p.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0])
    p.add_argument('--cases', nargs='+', default=list(CASES), choices=list(CASES),
                   metavar='CASE')
    p.add_argument('--out', type=Path, default=Path(__file__).parent / 'results'
                   / 'learning.md')
    p.add_argument('--seeds', type=int, default=10,
                   help='noise seeds for the sensor cases the controller is told of, learning '
                   'on, to the end of the restart window (seed 0 is the first table)')
    p.add_argument('--jobs', type=int, default=2, help='runs in parallel (processes; 1: none)')
    p.add_argument('--merge', action='store_true',
                   help='keep the other runs of the existing JSON next to --out')
    args = p.parse_args(argv)
    kept = []
    if args.merge and args.out.with_suffix('.json').exists():
        kept = [r for r in json.loads(args.out.with_suffix('.json').read_text())
                if (r['case'] not in args.cases or r['ppm'] not in args.ppm)
                and r['case'] in CASES]
    # Seeds after the first: learning on (the default) and up to the end of the restart window
    # only (what the second table reads), for the sensor cases the controller is told of.
    short = STOP_PICK + RESTART_WINDOW + 20
    tasks = [(case, ppm, learning, args.picks if seed == 0 else min(short, args.picks), seed)
             for case in args.cases for ppm in args.ppm for learning in (False, True)
             for seed in range(args.seeds if len(CASES[case]) > 2 and learning else 1)]
    t0 = time.perf_counter()
    done: dict[tuple[str, float, bool], dict[str, Any]] = {}
    with multiprocessing.Pool(args.jobs) if args.jobs > 1 else _Serial() as pool:
        for i, r in enumerate(pool.imap(_one, tasks)):
            key = (r['case'], r['ppm'], r['learning'])
            if r['seed'] == 0:
                done[key] = r
            else:
                done[key].setdefault('seeds', []).append(r)
            print(f'[{i + 1}/{len(tasks)}] {r["case"]} {r["ppm"]:g} ppm learning '
                  f'{"on " if r["learning"] else "off"} seed {r["seed"]}: learned-window '
                  f'failed {r["learned"]["failed"] or "-"}, restart mark '
                  f'{100 * r["restart"]["summary"]["starting_mark"]:.2f} % '
                  f'({r["seconds"]:.1f} s; {time.perf_counter() - t0:.0f} s so far)',
                  file=sys.stderr, flush=True)
    results = list(done.values())
    order = {c: i for i, c in enumerate(CASES)}
    results = sorted(kept + results, key=lambda r: (order[r['case']], r['ppm'], r['learning']))
    text = table(results)
    over = seeds_table(results)
    if over.count('\n') > 2:
        text += ('\nThe sensor cases over the noise seeds 0 to n - 1 of the sensor (the table '
                 'above is seed 0); the restart mark is, as above, the largest deviation over '
                 'the 100 picks from the restart, the first pick its first:\n\n' + over)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    cmd = 'python bench/learning.py' + ('' if not args.merge else
                                        ' (then --merge --cases for the added cases)')
    args.out.write_text(f'<!-- produced by: {cmd} -->\n\n{text}')
    args.out.with_suffix('.json').write_text(json.dumps(_jsonable(results), indent=1) + '\n')
    print(text, end='')
    return 0


if __name__ == '__main__':
    sys.exit(main())
