"""Late and lost commands without ROS: impact velocity and settling against the gap length.

The pure-core study of :func:`beatup_control.gaps.command_gaps`: the closed loop runs to a
steady pick (300 ppm, the defaults), then the commands answering 1, 2, 5 or 10 consecutive
states, starting at each phase of the pick, never reach the drive; the drive applies the
forecast entries of the last command it holds, then holds its last entry while
``command_timeout`` (3 ms) allows, then brakes. For each horizon (0: the plain command, the
controller's default, and 10) the worst impact-velocity error over every phase, against the
set point, and the worst settling time of the two picks measured. Deterministic: no timing
is measured.

Writes ``bench/results/command_gaps.json`` and ``.md`` (the table of docs/realtime.md).

    .venv/bin/python bench/command_gaps.py [--stride 1] [--horizons 0 5 10]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

from beatup_control.gaps import command_gaps
from beatup_control.ros.node_params import ControllerNodeParams

REPO = Path(__file__).resolve().parents[1]
GAPS = (1, 2, 5, 10)


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--stride', type=int, default=1, help='try every n-th phase')
    parser.add_argument('--horizons', type=int, nargs='+',
                        default=[0, ControllerNodeParams().command_horizon, 10])
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' /
                        'command_gaps')
    args = parser.parse_args(argv)
    rows = []
    for horizon in args.horizons:
        for gap in GAPS:
            t0 = time.perf_counter()
            r = command_gaps(gap, horizon, phases=slice(0, None, args.stride))
            rows.append(dict(gap=gap, horizon=horizon, braked=r.braked,
                             phases=int(r.phase.size),
                             worst_error=r.worst_error,
                             median_error=float(sorted(r.impact_error)[r.phase.size // 2]),
                             worst_settling=float(r.settling_time.max()),
                             nominal_settling=r.nominal_settling,
                             nominal_error=r.nominal_error,
                             within_1pct=int((r.impact_error <= 0.01).sum()),
                             phase=r.phase.tolist(), error=r.impact_error.tolist(),
                             settling=r.settling_time.tolist()))
            log(f'horizon {horizon:2d}, gap {gap:2d}: worst {100 * r.worst_error:.3f} %, '
                f'settling {1e3 * r.settling_time.max():.1f} ms '
                f'({time.perf_counter() - t0:.0f} s)')
    lines = [
        f'Command gaps at every {args.stride}. phase of a pick (300 ppm, command_timeout 3 ms, '
        'safe_damping 5 N*m*s/rad), worst of the two picks after the gap.',
        f'Command: `.venv/bin/python bench/command_gaps.py --stride {args.stride}`.',
        '',
        '| horizon | gap (periods) | drive | impact error worst / median % | phases within '
        '1 % | settling worst ms (no gap) |',
        '|---|---|---|---|---|---|']
    for r in rows:
        drive = 'brakes' if r['braked'] else ('forecast' if r['horizon'] else 'holds')
        lines.append(
            f"| {r['horizon']} | {r['gap']} | {drive} | {100 * r['worst_error']:.3f} / "
            f"{100 * r['median_error']:.3f} | {r['within_1pct']}/{r['phases']} | "
            f"{1e3 * r['worst_settling']:.1f} ({1e3 * r['nominal_settling']:.1f}) |")
    table = '\n'.join(lines) + '\n'
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(table)
    args.out.with_suffix('.json').write_text(json.dumps({'stride': args.stride,
                                                          'rows': rows}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
