"""Commands late period after period: the beat-up with and without the controller told.

The offline loop (``beatup_control.offline.run`` with ``late``) delivers each command to
the drive some periods after the period it was for, as a realtime controller that has
fallen behind does; the drive starts it from its forecast entry for the period it arrives
in and holds the earlier commands' entries meanwhile (as ``loom_sim`` does). Patterns,
from the fifth pick on: ``const d`` (every command ``d`` periods late), ``rand d`` (each
0 to ``d``, uniform, seeded), ``burst d`` (``d`` late for 30 periods in every 97, on time
otherwise). With the controller told how late each command is
(``BeatupController.forecast(late=...)``, what ``beatup_controller`` estimates from its
clock with ``late_compensation``) and not told. Reported per speed and pattern: the worst
impact-velocity deviation from the set point over the picks after the third late one, the
picks more than 1 % off and those without an impact. Deterministic.

    .venv/bin/python bench/late_commands.py [--ppm 300 450 600] [--picks 40]

Writes ``bench/results/late_commands.{md,json}``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from benchlib import REPO, log
import numpy as np

from beatup_control.offline import run
from beatup_control.params import ProfileParams
from beatup_sim.model import ShaftParams

PATTERNS = (('const', 1), ('const', 2), ('const', 3), ('const', 5), ('const', 12),
            ('const', 18), ('rand', 10), ('burst', 6), ('burst', 15))
HORIZON = 20
START_PICK = 5  # the commands are late from this pick on
SKIP = 3  # late picks left out at the start (the first ones still partly on time)


def lateness(pattern: str, d: int, start: int, seed: int = 3):
    """Return ``late(k)`` for the pattern, 0 before period ``start``."""
    rng = np.random.default_rng(seed)
    if pattern == 'const':
        return lambda k: d if k >= start else 0
    if pattern == 'rand':
        return lambda k: int(rng.integers(0, d + 1)) if k >= start else 0
    if pattern == 'burst':
        return lambda k: (d if (k - start) % 97 < 30 else 0) if k >= start else 0
    raise ValueError(pattern)


def measure(ppm: float, pattern: str, d: int, tell: bool, picks: int) -> dict:
    """One run; the picks after the late ones began (+ SKIP) against the set point."""
    start = START_PICK * round(60.0 / ppm * 1000)
    r = run(shaft=ShaftParams(picks_per_minute=ppm), picks=picks, horizon=HORIZON,
            late=lateness(pattern, d, start), tell_late=tell)
    v = np.abs(r.metrics().impact_velocity[START_PICK + SKIP:])
    target = ProfileParams().beat_up_velocity
    dev = 100 * np.abs(v - target) / target
    return {'ppm': ppm, 'pattern': pattern, 'late': d, 'told': tell, 'picks': int(v.size),
            'worst_pct': float(np.nanmax(dev)) if np.isfinite(dev).any() else None,
            'off_1pct': int((dev > 1.0).sum() + np.isnan(v).sum()),
            'without_impact': int(np.isnan(v).sum())}


def main(argv: list[str] | None = None) -> int:
    """Run every speed, pattern and telling; print and write the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 450.0, 600.0])
    parser.add_argument('--picks', type=int, default=40)
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' / 'late_commands')
    args = parser.parse_args(argv)
    rows = []
    for ppm in args.ppm:
        for pattern, d in PATTERNS:
            pair = [measure(ppm, pattern, d, tell, args.picks) for tell in (True, False)]
            rows.extend(pair)
            log(f'{ppm:g} ppm {pattern} {d}: told {pair[0]["worst_pct"]:.2f} %, '
                f'not told {pair[1]["worst_pct"]:.2f} %')

    def cell(r: dict) -> str:
        worst = '-' if r['worst_pct'] is None else f'{r["worst_pct"]:.2f}'
        return f'{worst} | {r["off_1pct"]} ({r["without_impact"]})'

    lines = [f'Commands late from pick {START_PICK} on, the drive starting each from its entry '
             f'for the period it arrives in (forecast of {HORIZON}); the picks from pick '
             f'{START_PICK + SKIP} on, {args.picks} picks a run; deviation of the impact '
             'velocity from the set point. Offline loop, deterministic.',
             '`.venv/bin/python bench/late_commands.py --ppm '
             + ' '.join(f'{p:g}' for p in args.ppm) + f' --picks {args.picks}`', '',
             '| ppm | late (periods) | told: worst % | told: picks off > 1 % (no impact) | '
             'not told: worst % | not told: picks off > 1 % (no impact) |',
             '|---|---|---|---|---|---|']
    for told, untold in zip(rows[::2], rows[1::2]):
        lines.append(f'| {told["ppm"]:g} | {told["pattern"]} {told["late"]} | {cell(told)} | '
                     f'{cell(untold)} |')
    table = '\n'.join(lines) + '\n'
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(table)
    args.out.with_suffix('.json').write_text(json.dumps({'rows': rows}, indent=1))
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
