"""What the forecast through the impact costs the control callback: update + forecast, A/B.

Two controllers are fed the same states, those of an offline lockstep run (``--ppm``, default
300 and 600, ``--picks`` picks), each state to both in turn (the order swapped every pick),
impact records first as the loom sends them:

- **A**: ``update`` then ``forecast(H, impacts=False)``, the forecast that foresees no impact
  (what the controller forecast before);
- **B**: ``update`` then ``forecast(H)``, through the predicted impact (the re-plan there
  previewed: one Ruckig search per forecast whose horizon holds an impact).

With ``--compare reuse`` the two controllers both forecast through the impact, and **A**
clears the last forecast's references before each call (every entry evaluated, as the
controller did before it reused them) while **B** reuses them shifted (only the new entries
evaluated). With ``--compare horizon`` both forecast as the node does (through the impact,
reused) and **A** forecasts the first of ``--horizons`` entries, **B** each of the others
(what a longer ``command_horizon`` costs).

Timed per call with ``time.perf_counter``: the update, the forecast and their sum, for each.
Reported: the ratio B/A of the mean sum over all periods (what the loop pays on average),
the ratios of the 99th percentile and of the worst period, and the same over the periods
whose forecast foresaw an impact (B's preview ran). The two controllers interleave in one
run, so the ratios hold under the same machine load. The states are fed as Python floats,
as the node decodes them (numpy scalars, as fed before, made the law's arithmetic several
times slower and the times of the results kept from then too long). Writes
``bench/results/forecast_cost.{md,json}``.

    .venv/bin/python bench/forecast_cost.py [--picks 40] [--horizons 10 20] [--compare reuse]
    .venv/bin/python bench/forecast_cost.py --compare horizon --horizons 20 40
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import time

from benchlib import REPO, log, machine
import numpy as np

from beatup_control.controller import BeatupController
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_sim.model import BeaterParams, ShaftParams


def measure(ppm: float, picks: int, horizon: int, compare: str = 'impacts',
            horizon_b: int | None = None) -> dict:
    """Time A and B over one run's states; return the per-period arrays' summary.

    ``horizon_b``: B's horizon with ``compare='horizon'`` (A's is ``horizon``).
    """
    h_b = horizon if horizon_b is None else horizon_b
    shaft = ShaftParams(picks_per_minute=ppm)
    ref = run(shaft=shaft, picks=picks)
    T = FeedbackParams().period
    impacts: dict[int, list] = {}
    for rec in ref.impacts:
        impacts.setdefault(math.ceil(rec.time / T - 1e-9), []).append(rec)
    ctls = [BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                             shaft_speed=shaft.speed) for _ in range(2)]
    for c in ctls:
        c.start()
    n = ref.t.size - 1
    # Python floats, as the node's decoded states are: numpy scalars would make every
    # operation of the law's arithmetic several times slower.
    states = np.column_stack((ref.t, ref.theta, ref.omega, ref.shaft_angle,
                              ref.shaft_speed)).tolist()
    upd = np.zeros((2, n))
    fc = np.zeros((2, n))
    foreseen = np.zeros(n, bool)
    clock = time.perf_counter
    per_pick = round(60.0 / ppm / T)
    for k in range(n):
        args = states[k]
        order = (0, 1) if (k // per_pick) % 2 == 0 else (1, 0)
        for which in order:
            ctl = ctls[which]
            for rec in impacts.get(k, ()):
                ctl.on_impact(rec)
            t0 = clock()
            ctl.update_values(*args)
            t1 = clock()
            if compare == 'impacts':
                ctl.forecast(horizon, impacts=which == 1)
            elif compare == 'horizon':
                ctl.forecast(h_b if which else horizon)
            else:
                if which == 0:
                    ctl._fc_base = None  # (every entry evaluated)
                ctl.forecast(horizon)
            t2 = clock()
            upd[which, k] = t1 - t0
            fc[which, k] = t2 - t1
    # The periods whose forecast (B's) foresaw an impact: B's entries differ from A's there.
    check = BeatupController(BeaterParams(), ProfileParams(), FeedbackParams(),
                             shaft_speed=shaft.speed)
    check.start()
    for k in range(n):
        for rec in impacts.get(k, ()):
            check.on_impact(rec)
        check.update_values(*states[k])
        foreseen[k] = check.forecast(h_b) != check.forecast(h_b, impacts=False)
    skip = 2 * per_pick  # the first picks: start-up
    total = upd + fc
    sel_all = np.arange(n) >= skip
    sel_imp = sel_all & foreseen

    def stats(sel: np.ndarray) -> dict:
        a, b = total[0, sel], total[1, sel]
        return dict(periods=int(sel.sum()),
                    mean_us=[1e6 * a.mean(), 1e6 * b.mean()],
                    p99_us=[1e6 * np.percentile(a, 99), 1e6 * np.percentile(b, 99)],
                    max_us=[1e6 * a.max(), 1e6 * b.max()],
                    forecast_mean_us=[1e6 * fc[0, sel].mean(), 1e6 * fc[1, sel].mean()],
                    ratio_mean=float(b.mean() / a.mean()),
                    ratio_p99=float(np.percentile(b, 99) / np.percentile(a, 99)),
                    ratio_max=float(b.max() / a.max()))

    return dict(ppm=ppm, picks=picks, horizon=horizon, horizon_b=h_b, compare=compare,
                all=stats(sel_all), impact=stats(sel_imp))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=40)
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0])
    parser.add_argument('--horizons', type=int, nargs='+', default=[10, 20])
    parser.add_argument('--compare', choices=('impacts', 'reuse', 'horizon'),
                        default='impacts',
                        help='A/B: the forecast without / through the impact, or (both '
                        'through it) every entry evaluated / the last references reused, or '
                        '(both as the node forecasts) the first horizon / each other one')
    parser.add_argument('--out', type=Path, default=None,
                        help='default: bench/results/forecast_cost (_reuse, _horizon with '
                        'the other comparisons)')
    args = parser.parse_args(argv)
    if args.compare == 'horizon' and len(args.horizons) < 2:
        parser.error('--compare horizon needs two horizons or more: A, then each B')
    if args.out is None:
        args.out = REPO / 'bench' / 'results' / ('forecast_cost' if args.compare == 'impacts'
                                                 else f'forecast_cost_{args.compare}')
    pairs = ([(args.horizons[0], h) for h in args.horizons[1:]] if args.compare == 'horizon'
             else [(h, h) for h in args.horizons])
    rows = []
    for ppm in args.ppm:
        for horizon, horizon_b in pairs:
            log(f'{ppm:g} ppm, horizon {horizon} / {horizon_b}: {args.picks} picks')
            rows.append(measure(ppm, args.picks, horizon, args.compare, horizon_b))
    what = {'impacts': 'A = the forecast that foresees no impact (`impacts=False`), B = '
            'through the predicted impact (the re-plan previewed)',
            'reuse': 'both through the predicted impact, A = every entry evaluated (the last '
            'forecast\'s references cleared before each call), B = the last references '
            'reused, shifted (only the new entries evaluated)',
            'horizon': 'both as the node forecasts (through the predicted impact, the last '
            'references reused), A = H entries, B = H_B entries'}[args.compare]
    lines = [
        'The control callback\'s core per period: `update` + `forecast(H)`, ' + what + '. '
        'Both controllers fed the same states in one run, the order '
        'swapped every pick; the first two picks left out. Times in microseconds '
        '(`perf_counter`), A / B; ratio B/A.',
        f'Command: `.venv/bin/python bench/forecast_cost.py --picks {args.picks} --ppm '
        + ' '.join(f'{p:g}' for p in args.ppm) + ' --horizons '
        + ' '.join(str(h) for h in args.horizons)
        + ('' if args.compare == 'impacts' else f' --compare {args.compare}') + '`.',
        '',
        '| ppm | H (H_B) | periods | mean A / B | ratio | p99 A / B | ratio | worst A / B | ratio '
        '| forecast alone mean A / B |',
        '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        for name in ('all', 'impact'):
            s = r[name]
            label = 'all' if name == 'all' else 'impact in horizon'
            hb = f" ({r['horizon_b']})" if r['horizon_b'] != r['horizon'] else ''
            lines.append(
                f"| {r['ppm']:g} | {r['horizon']}{hb} | {label}: {s['periods']} | "
                f"{s['mean_us'][0]:.1f} / {s['mean_us'][1]:.1f} | {s['ratio_mean']:.2f} | "
                f"{s['p99_us'][0]:.1f} / {s['p99_us'][1]:.1f} | {s['ratio_p99']:.2f} | "
                f"{s['max_us'][0]:.0f} / {s['max_us'][1]:.0f} | {s['ratio_max']:.2f} | "
                f"{s['forecast_mean_us'][0]:.1f} / {s['forecast_mean_us'][1]:.1f} |")
    table = '\n'.join(lines) + '\n'
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(table)
    args.out.with_suffix('.json').write_text(json.dumps(
        {'machine': machine(), 'rows': rows}, indent=1))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
