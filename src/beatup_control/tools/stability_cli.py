"""``beatup_stability``: the pick map's 1-pick orbit, its multipliers and stability.

Usage::

    beatup_stability --ppm 300 [--modes feedforward_only closed_loop] [--damping C]
                     [--json OUT]

For each mode, the 1-pick periodic orbit of the pick-to-pick map at the start of a pick
(:mod:`beatup_control.stability`), its multipliers and spectral radius, whether it is
stable and how stability is (or would be) lost; a finite-difference step study of the
Jacobian; a 200-pick run from a nearby state (does it come back?); and what a 400-pick run
from rest settles to. ``--json`` writes, per mode, ``{"spectral_radius", "multipliers":
[[re, im], ...], "stable", "orbit_impact_velocity", "loss", ...}``. The loom speed must be a
whole number of control periods a pick (``60 * control_rate / ppm`` integer).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import json
from pathlib import Path
import sys

from beatup_control.stability import analyse
from beatup_sim.model import BeaterParams


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``beatup_stability``."""
    parser = argparse.ArgumentParser(prog='beatup_stability', description=__doc__.split(
        '\n')[0].split(': ', 1)[1])
    parser.add_argument('--ppm', type=float, default=300.0, help='loom speed (300)')
    parser.add_argument('--modes', nargs='+', default=['feedforward_only', 'closed_loop'],
                        choices=['off', 'feedforward_only', 'closed_loop'])
    parser.add_argument('--damping', type=float, default=None,
                        help='viscous damping c [N*m*s/rad] (default: BeaterParams)')
    parser.add_argument('--json', type=Path, default=None, help='write the results here')
    args = parser.parse_args(argv)
    beater = BeaterParams() if args.damping is None else BeaterParams(damping=args.damping)
    results = {}
    for mode in args.modes:
        try:
            r = analyse(args.ppm, mode, beater)
        except ValueError as exc:
            print(f'beatup_stability: {exc}', file=sys.stderr)
            return 2
        results[mode] = r
        rho = r['spectral_radius']
        print(f'{mode} at {r["picks_per_minute"]:g} ppm: '
              + (f'spectral radius {rho:.4g}, {"stable" if r["stable"] else "UNSTABLE"}, '
                 f'impact velocity {r["orbit_impact_velocity"]:.4g} rad/s'
                 if rho is not None else 'no 1-pick orbit'))
        print(f'  loss: {r["loss"]}')
        if 'simulation' in r:
            s = r['simulation']
            print(f'  200 picks from the orbit moved by {s["offset"]:g}: distance '
                  f'{s["distance"]:.3g} ({"back on the orbit" if s["converged"] else "away"})')
        a = r['attractor']
        print(f'  from rest, last 50 of 400 picks: period {a["period"]}, '
              f'{a["picks_without_impact"]} picks without impact')
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + '\n')
    return 0


if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
