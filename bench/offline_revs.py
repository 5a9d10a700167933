"""The pure core at several git revisions: ``offline.run`` of each, alternating, in one run.

``bench/offline_ab.py`` compares one revision with the working tree; this runs a list of
revisions (``--revs``, the first the baseline), each extracted with ``git archive`` into a
temporary directory and run in a fresh process, the revisions taken in turn in every repeat,
so that a chain of commits gets each commit's gain measured beside the others in the same
conditions. The same child and timings as ``offline_ab.py`` (the loop's clock starts after
period 0; wall and CPU time of the process); each run is checked bit for bit against the
baseline's.

    .venv/bin/python bench/offline_revs.py --revs main abc1234 def5678 [--picks 200]
        [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import statistics
import subprocess
import sys
import tempfile

from offline_ab import REPO, identical, measure


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--revs', nargs='+', required=True,
                        help='git revisions, the first the baseline')
    parser.add_argument('--picks', type=int, default=200)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--json', type=Path,
                        default=REPO / 'bench' / 'results' / 'offline_revs.json')
    args = parser.parse_args(argv)
    revs = args.revs
    subjects = {r: subprocess.run(['git', '-C', str(REPO), 'log', '-1',
                                   '--format=%h %<(60,trunc)%s', r], check=True,
                                  capture_output=True, text=True).stdout.strip()
                for r in revs}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for i, rev in enumerate(revs):
            root = Path(tmp) / f'rev{i}'
            root.mkdir()
            archive = subprocess.run(['git', '-C', str(REPO), 'archive', rev, 'src'],
                                     check=True, capture_output=True).stdout
            subprocess.run(['tar', '-x', '-C', str(root)], input=archive, check=True)
            trees[rev] = root / 'src'
        runs: dict[str, list[dict]] = {r: [] for r in revs}
        load = []
        for k in range(args.repeats):
            for i, (rev, src) in enumerate(trees.items()):
                r = measure(src, args.picks, Path(tmp) / f'rev{i}.pkl')
                r['load1'] = os.getloadavg()[0]
                load.append(r['load1'])
                runs[rev].append(r)
                print(f'[{k + 1}/{args.repeats}] {rev}: {r["us_wall"]:.2f} us/period wall, '
                      f'{r["us_cpu"]:.2f} CPU, load {r["load1"]:.2f}', file=sys.stderr,
                      flush=True)
        same = {rev: identical(Path(tmp) / 'rev0.pkl', Path(tmp) / f'rev{i}.pkl')
                for i, rev in enumerate(revs)}
    rows = {}
    for rev, rs in runs.items():
        rows[rev] = {key: {'best': min(x[key] for x in rs),
                           'median': statistics.median(x[key] for x in rs)}
                     for key in ('us_wall', 'us_cpu')}
    base = rows[revs[0]]
    print(f'offline.run, {args.picks} picks at 300 ppm, {len(revs)} revisions, '
          f'{args.repeats} alternating runs each, load {min(load):.2f}-{max(load):.2f}\n')
    print('| revision | µs/period wall (best / median) | CPU (best / median) | '
          'x baseline, median wall / CPU | x previous, median CPU | bit-identical to the '
          'baseline |')
    print('|---|---|---|---|---|---|')
    previous = None
    for rev in revs:
        r = rows[rev]
        w, c = r['us_wall'], r['us_cpu']
        step = '' if previous is None else f"{previous['median'] / c['median']:.3f}"
        print(f"| {subjects[rev]} | {w['best']:.2f} / {w['median']:.2f} | "
              f"{c['best']:.2f} / {c['median']:.2f} | "
              f"{base['us_wall']['median'] / w['median']:.3f} / "
              f"{base['us_cpu']['median'] / c['median']:.3f} | {step} | "
              f"{'yes' if same[rev] else '**NO**'} |")
        previous = c
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'revs': revs, 'subjects': subjects, 'picks': args.picks,
                                     'identical': same, 'summary': rows, 'runs': runs},
                                    indent=1))
    return 0 if all(same.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
