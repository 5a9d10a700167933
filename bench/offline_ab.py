"""Before/after of the pure core: ``offline.run`` of a git revision against the working tree.

Extracts ``src/`` of ``--rev`` (default ``HEAD``) with ``git archive`` into a temporary
directory (read-only on the repository) and runs, alternately and each in a fresh process,
``beatup_control.offline.run`` (default parameters, 300 ppm, ``--picks`` picks) from that
tree ("before") and from the working tree ("after"), ``--repeats`` times each. Reports the
real-time factor of the loop in wall time and in CPU time (best and median of the repeats;
the loop's clock starts at the first ``progress`` call, after period 0, so the controller's
construction is not in it) and checks that both trees give the same run bit for bit (every
array of :class:`beatup_control.offline.Run`, every impact record, the counters).

    .venv/bin/python bench/offline_ab.py [--rev HEAD] [--picks 200] [--repeats 5]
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

REPO = Path(__file__).resolve().parent.parent

CHILD = r'''
import json, pickle, sys, time
import numpy as np
import beatup_control.offline as off
from beatup_control.controller import BeatupController
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_sim.model import BeaterParams, ShaftParams
picks, dump = int(sys.argv[1]), sys.argv[2]
beater, shaft = BeaterParams(), ShaftParams()
w0, c0 = time.perf_counter(), time.process_time()
BeatupController(beater, ProfileParams(), FeedbackParams(), shaft_speed=shaft.speed)
bw, bc = time.perf_counter() - w0, time.process_time() - c0
mark = []
def first_period(pick, picks):  # called after period 0: the loop's clock starts here
    if not mark:
        mark.append((time.perf_counter(), time.process_time()))
w0, c0 = time.perf_counter(), time.process_time()
r = off.run(beater, shaft, picks=picks, progress=first_period)
w1, c1 = time.perf_counter(), time.process_time()
w, c = w1 - w0, c1 - c0
lw, lc = w1 - mark[0][0], c1 - mark[0][1]
arrays = {k: getattr(r, k) for k in ('t', 'theta', 'omega', 'reference_position',
          'reference_velocity', 'nominal_position', 'nominal_velocity', 'torque', 'command',
          'shaft_angle', 'shaft_speed', 'flags')}
with open(dump, 'wb') as f:
    pickle.dump({'arrays': arrays, 'impacts': [tuple(x) for x in r.impacts],
                 'counters': r.counters}, f)
print(json.dumps({'file': off.__file__, 'periods': int(r.t.size), 'wall': w, 'cpu': c,
                  'build_wall': bw, 'build_cpu': bc, 'loop_wall': lw, 'loop_cpu': lc}))
'''


def measure(src: Path, picks: int, dump: Path) -> dict:
    """Run the child in a fresh process with ``src`` first on the path."""
    env = dict(os.environ, PYTHONPATH=str(src))
    out = subprocess.run([sys.executable, '-c', CHILD, str(picks), str(dump)], env=env,
                         check=True, capture_output=True, text=True).stdout
    r = json.loads(out)
    assert Path(r['file']).resolve().is_relative_to(src.resolve()), r['file']
    r['file'] = str(Path(r['file']).resolve().relative_to(src.resolve()))  # no machine path
    n = r['periods'] - 1  # the loop's clock starts after period 0
    r['rtf_wall'] = n / 1000.0 / r['loop_wall']
    r['rtf_cpu'] = n / 1000.0 / r['loop_cpu']
    r['us_wall'] = 1e6 * r['loop_wall'] / n
    r['us_cpu'] = 1e6 * r['loop_cpu'] / n
    r['rtf_call'] = r['periods'] / 1000.0 / r['wall']
    return r


def identical(a: Path, b: Path) -> bool:
    """Return True when the two dumped runs are equal bit for bit."""
    import pickle

    import numpy as np
    x, y = pickle.loads(a.read_bytes()), pickle.loads(b.read_bytes())
    same = all(np.array_equal(x['arrays'][k].view(np.uint8), y['arrays'][k].view(np.uint8))
               for k in x['arrays'])
    return same and x['impacts'] == y['impacts'] and x['counters'] == y['counters']


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--rev', default='HEAD', help='git revision of "before"')
    parser.add_argument('--picks', type=int, default=200)
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--json', type=Path,
                        default=REPO / 'bench' / 'results' / 'offline_ab.json')
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        before = Path(tmp) / 'before'
        before.mkdir()
        archive = subprocess.run(['git', '-C', str(REPO), 'archive', args.rev, 'src'],
                                 check=True, capture_output=True).stdout
        subprocess.run(['tar', '-x', '-C', str(before)], input=archive, check=True)
        trees = {'before': before / 'src', 'after': REPO / 'src'}
        runs: dict[str, list[dict]] = {'before': [], 'after': []}
        load = []
        for i in range(args.repeats):
            for name, src in trees.items():
                r = measure(src, args.picks, Path(tmp) / f'{name}.pkl')
                r['load1'] = os.getloadavg()[0]
                load.append(r['load1'])
                runs[name].append(r)
                print(f'[{i + 1}/{args.repeats}] {name}: {r["us_wall"]:.2f} us/period wall, '
                      f'{r["us_cpu"]:.2f} CPU, RTF {r["rtf_wall"]:.1f} wall / '
                      f'{r["rtf_cpu"]:.1f} CPU, load {r["load1"]:.2f}', file=sys.stderr,
                      flush=True)
        same = identical(Path(tmp) / 'before.pkl', Path(tmp) / 'after.pkl')
    rows = {}
    for name, rs in runs.items():
        rows[name] = {key: {'best': max(x[key] for x in rs) if key.startswith('rtf')
                            else min(x[key] for x in rs),
                            'median': statistics.median(x[key] for x in rs)}
                      for key in ('rtf_wall', 'rtf_cpu', 'us_wall', 'us_cpu')}
        rows[name]['build_wall'] = statistics.median(x['build_wall'] for x in rs)
        rows[name]['rtf_call'] = statistics.median(x['rtf_call'] for x in rs)
    periods = runs['after'][0]['periods']
    print(f'offline.run, {args.picks} picks at 300 ppm ({periods} periods), {args.rev} '
          f'against the working tree, {args.repeats} alternating runs each, load '
          f'{min(load):.2f}-{max(load):.2f}; bit-identical: {"yes" if same else "**NO**"}\n')
    print('| code | µs/period wall (best / median) | CPU | RTF wall (best / median) | '
          'RTF CPU (best / median) | construction s | RTF of the whole call (median) |')
    print('|---|---|---|---|---|---|---|')
    for name, r in rows.items():
        label = f'before ({args.rev})' if name == 'before' else 'after (working tree)'
        print(f"| {label} | {r['us_wall']['best']:.2f} / {r['us_wall']['median']:.2f} | "
              f"{r['us_cpu']['best']:.2f} / {r['us_cpu']['median']:.2f} | "
              f"{r['rtf_wall']['best']:.1f} / {r['rtf_wall']['median']:.1f} | "
              f"{r['rtf_cpu']['best']:.1f} / {r['rtf_cpu']['median']:.1f} | "
              f"{r['build_wall']:.2f} | {r['rtf_call']:.1f} |")
    b, a = rows['before']['rtf_wall']['median'], rows['after']['rtf_wall']['median']
    print(f'\nspeed-up (median wall RTF): {a / b:.2f} x')
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'rev': args.rev, 'picks': args.picks,
                                     'identical': same, 'summary': rows, 'runs': runs},
                                    indent=1))
    return 0 if same else 1


if __name__ == '__main__':
    sys.exit(main())
