"""One table from several ``bench/control_path.py`` runs: what a retune costs, run by run.

For each JSON file (one run of one tree, e.g. the alternating A/B runs of two trees), per
run: the retunes, their median duration, the periods in retunes and the share served there
and elsewhere, the periods a retune leaves unserved, the part of them beyond what the other
periods' rate would leave in as many periods (*excess*), and the p99 round trip of the
retune's periods and of the diagnostics tick's against the other periods' (and their
worst against the others' worst). The tree is
named by the file's stem before the first ``_`` after an optional ``r<N>_`` prefix
(``r2_A_1.json``: round set 2, tree A, round 1).

    .venv/bin/python bench/control_path_ab.py bench/results/control_path_paced_ab/*.json \
        --name A=unpaced --name B=paced
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import statistics
import sys


def row(path: Path, names: dict[str, str]) -> dict:
    data = json.loads(path.read_text())['rows'][0]
    retune, other = data['retune'], data['other']
    n = len(data['retunes'])
    unserved = retune['periods'] * (1.0 - retune['served'])
    expected = retune['periods'] * (1.0 - other['served'])
    parts = path.stem.split('_')
    tree = parts[1] if parts[0].startswith('r') and len(parts) > 2 else parts[0]
    return {'file': path.name, 'tree': names.get(tree, tree), 'retunes': n,
            'median ms': statistics.median(data['retune_ms']) if data['retune_ms'] else 0.0,
            'periods': retune['periods'], 'served %': 100.0 * retune['served'],
            'other served %': 100.0 * other['served'],
            'unserved per retune': unserved / max(n, 1),
            'excess per retune': (unserved - expected) / max(n, 1),
            'p99 x other': retune['rt_p99'] / other['rt_p99'],
            'diagnostics p99 x other': data['diagnostics']['rt_p99'] / other['rt_p99'],
            'max x other': retune['rt_max'] / other['rt_max'],
            'diagnostics max x other': data['diagnostics']['rt_max'] / other['rt_max']}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('files', type=Path, nargs='+')
    parser.add_argument('--name', action='append', default=[], metavar='TREE=LABEL')
    args = parser.parse_args(argv)
    names = dict(item.split('=', 1) for item in args.name)
    rows = [row(p, names) for p in args.files]
    print('| run | nodes | retunes | median ms | periods in retunes | served there % | '
          'served elsewhere % | unserved per retune | excess per retune | retune p99 / max x '
          'others | diagnostics p99 / max x others |')
    print('|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        print(f"| {r['file']} | {r['tree']} | {r['retunes']} | {r['median ms']:.0f} | "
              f"{r['periods']} | {r['served %']:.1f} | {r['other served %']:.1f} | "
              f"{r['unserved per retune']:.2f} | {r['excess per retune']:.2f} | "
              f"{r['p99 x other']:.2f} / {r['max x other']:.2f} | "
              f"{r['diagnostics p99 x other']:.2f} / {r['diagnostics max x other']:.2f} |")
    for tree in dict.fromkeys(r['tree'] for r in rows):
        mine = [r for r in rows if r['tree'] == tree]
        print(f"\n{tree}: median over {len(mine)} runs: excess per retune "
              f"{statistics.median(r['excess per retune'] for r in mine):.2f}, retune p99 x "
              f"others {statistics.median(r['p99 x other'] for r in mine):.2f}, diagnostics "
              f"p99 x others {statistics.median(r['diagnostics p99 x other'] for r in mine):.2f}; "
              f"worst retune / diagnostics period x the others' worst, largest of the runs "
              f"{max(r['max x other'] for r in mine):.2f} / "
              f"{max(r['diagnostics max x other'] for r in mine):.2f}", end='')
    print()
    return 0


if __name__ == '__main__':
    sys.exit(main())
