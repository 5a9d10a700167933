"""Which off-path work overlapped the periods a run left unserved, and when in a retune.

Reads the traces ``bench/control_path.py --keep DIR`` kept (``DIR/<label>/``: the loom's and
the controller's ``BEATUP_TRACE`` files and the client's request and response times) and
reports, for the retune periods and the others (3 s after the start on):

- each period's three legs (the loom's state send to the controller callback's entry, the
  callback, its end to the command's arrival at the loom), for all periods and for those
  not served (the command came after the next state);
- the off-path pieces of work (channel ``offpath`` of both traces: drain, diagnostics,
  parameter services) that overlapped each unserved period, against how often they
  overlap any period;
- the controller's off-path pieces by kind: how soon after a state callback each began,
  how long it ran, and how many were still running when the next state callback was
  entered (the only way they can delay the control path in their own process);
- the share of periods not served in each millisecond from a retune's request, and the
  p90 of the two message legs there (the retune's profile).

    .venv/bin/python bench/offpath_spans.py DIR/<label> [--out bench/results/NAME]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys

from benchlib import load_traces, match
import numpy as np

_NEVER = np.iinfo(np.int64).max


def _kinds(trace: dict[str, np.ndarray], node: str) -> dict[int, str]:
    return {int(v): f'{node}:{k[len("meta_offpath_"):]}' for k, v in trace.items()
            if k.startswith('meta_offpath_')}


def analyse(folder: Path, skip: float = 3.0, profile_ms: int = 40) -> dict:
    traces = load_traces(folder)
    loom, ctl = traces['loom_sim'], traces['beatup_controller']
    client = json.loads((folder / 'client.json').read_text())
    states = loom['state'][np.argsort(loom['state'][:, 0], kind='stable')]
    idx, found = match(states[:, 0], loom['command'][:, 0])
    arrival = np.where(found, loom['command'][idx, 2], _NEVER)
    following = np.r_[states[1:, 1], _NEVER]
    served = arrival < following
    ci, cf = match(states[:, 0], ctl['state'][:, 0])
    entry, leave = ctl['state'][ci, 1], ctl['state'][ci, 2]
    sent = states[:, 1]
    in_retune = np.zeros(len(states), bool)
    for request, response, _ in client['retunes']:
        in_retune |= (sent >= request) & (sent <= response + 5_000_000)
    window = sent > sent[0] + skip * 1e9
    spans = [(t['offpath'], _kinds(t, name)) for name, t in (('ctl', ctl), ('loom', loom))
             if 'offpath' in t and len(t['offpath'])]

    def overlapping(start: int, end: int) -> str:
        kinds = sorted({names.get(int(row[0]), str(row[0]))
                        for rows, names in spans
                        for row in rows[(rows[:, 1] < end) & (rows[:, 2] > start)]})
        return ','.join(kinds) or 'none'

    def tally(rows: np.ndarray) -> dict[str, int]:
        out: dict[str, int] = {}
        for k in rows:
            end = following[k] if following[k] != _NEVER else sent[k] + 1_000_000
            key = overlapping(int(sent[k]), int(end))
            out[key] = out.get(key, 0) + 1
        return dict(sorted(out.items(), key=lambda kv: -kv[1]))

    legs = {'state to callback': (entry - states[:, 2]) / 1e3,
            'callback': (leave - entry) / 1e3,
            'callback to command arrival': (arrival - leave) / 1e3}
    classes = {}
    for label, sel in (('retune', in_retune & window), ('other', ~in_retune & window)):
        missed = sel & ~served
        row = {'periods': int(sel.sum()), 'not served': int(missed.sum()),
               'not served %': 100.0 * missed.sum() / max(sel.sum(), 1), 'legs': {}}
        for name, values in legs.items():
            ok = values[sel & cf & found]
            bad = values[missed & cf & found]
            row['legs'][name] = {
                'p50 all': float(np.median(ok)) if ok.size else float('nan'),
                'p90 all': float(np.percentile(ok, 90)) if ok.size else float('nan'),
                'p99 all': float(np.percentile(ok, 99)) if ok.size else float('nan'),
                'p50 not served': float(np.median(bad)) if bad.size else float('nan'),
                'max not served': float(bad.max()) if bad.size else float('nan')}
        row['not served, overlapping'] = tally(np.flatnonzero(missed))
        row['all, overlapping'] = tally(np.flatnonzero(sel))
        classes[label] = row
    counts, misses = np.zeros(profile_ms + 2), np.zeros(profile_ms + 2)
    where = np.full(len(states), -1)
    for request, response, _ in client['retunes']:
        sel = window & (sent >= request - 2_000_000) & (sent <= response + 8_000_000)
        bins = np.clip(((sent[sel] - request) // 1_000_000).astype(int) + 2, 0, profile_ms + 1)
        np.add.at(counts, bins, 1)
        np.add.at(misses, bins, ~served[sel])
        where[np.flatnonzero(sel)] = bins
    timed = cf & found

    def p90(name: str, b: int) -> float:
        values = legs[name][timed & (where == b)]
        return float(np.percentile(values, 90)) if values.size else float('nan')

    profile = [{'ms from request': b - 2, 'periods': int(counts[b]),
                'not served %': 100.0 * misses[b] / counts[b],
                'state to callback p90 µs': p90('state to callback', b),
                'callback to command arrival p90 µs': p90('callback to command arrival', b)}
               for b in range(profile_ms + 2) if counts[b]]
    durations = [(response - request) / 1e6 for request, response, _ in client['retunes']]
    return {'folder': str(folder), 'classes': classes, 'retune profile': profile,
            'retune ms median': float(np.median(durations)) if durations else float('nan'),
            'pieces': pieces(ctl)}


def pieces(ctl: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """Time the controller's off-path pieces against its control path, by kind.

    How long after the end of the state callback before it each piece started, how long it
    ran, and the share of pieces still running when the next state callback was entered
    (the only way a piece can delay the control path in its own process).
    """
    rows, names = ctl.get('offpath'), _kinds(ctl, 'ctl')
    if rows is None or not len(rows):
        return {}
    callbacks = ctl['state']
    ends, entries = np.sort(callbacks[:, 2]), np.sort(callbacks[:, 1])
    before = ends[np.clip(np.searchsorted(ends, rows[:, 1]) - 1, 0, None)]
    following = entries[np.clip(np.searchsorted(entries, rows[:, 1]), 0, len(entries) - 1)]
    lag, run = (rows[:, 1] - before) / 1e3, (rows[:, 2] - rows[:, 1]) / 1e3
    out = {}
    for code, name in sorted(names.items()):
        m = rows[:, 0] == code
        if m.any():
            out[name] = {'pieces': int(m.sum()),
                         'start after callback p50 µs': float(np.median(lag[m])),
                         'start after callback p99 µs': float(np.percentile(lag[m], 99)),
                         'run p50 µs': float(np.median(run[m])),
                         'run p99 µs': float(np.percentile(run[m], 99)),
                         'past next callback %': 100.0 * float(
                             (rows[m, 2] > following[m]).mean())}
    return out


def markdown(result: dict) -> str:
    lines = [f'Retune duration (request to response), median: '
             f'{result["retune ms median"]:.1f} ms.', '',
             '| class | periods | not served % | leg | p50 / p90 / p99 all µs '
             '| p50 / max not served µs |',
             '|---|---|---|---|---|---|']
    for label, row in result['classes'].items():
        for name, leg in row['legs'].items():
            lines.append(f'| {label} | {row["periods"]} | {row["not served %"]:.2f} | {name} | '
                         f'{leg["p50 all"]:.0f} / {leg["p90 all"]:.0f} / {leg["p99 all"]:.0f} | '
                         f'{leg["p50 not served"]:.0f} / {leg["max not served"]:.0f} |')
    lines += ['', '| class | off-path work overlapping | periods not served | all periods |',
              '|---|---|---|---|']
    for label, row in result['classes'].items():
        for kind, n in row['not served, overlapping'].items():
            lines.append(f'| {label} | {kind} | {n} | {row["all, overlapping"].get(kind, 0)} |')
    lines += ['', '| piece | pieces | start after the callback p50 / p99 µs | runs p50 / p99 µs '
              '| still running at the next callback % |', '|---|---|---|---|---|']
    for name, p in result['pieces'].items():
        lines.append(f'| {name} | {p["pieces"]} | {p["start after callback p50 µs"]:.0f} / '
                     f'{p["start after callback p99 µs"]:.0f} | {p["run p50 µs"]:.0f} / '
                     f'{p["run p99 µs"]:.0f} | {p["past next callback %"]:.1f} |')
    lines += ['', '| ms from the request | periods | not served % | state to callback p90 µs '
              '| callback to command arrival p90 µs |', '|---|---|---|---|---|']
    lines += [f'| {p["ms from request"]} | {p["periods"]} | {p["not served %"]:.1f} | '
              f'{p["state to callback p90 µs"]:.0f} | '
              f'{p["callback to command arrival p90 µs"]:.0f} |'
              for p in result['retune profile']]
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('folder', type=Path, help='DIR/<label> of control_path.py --keep DIR')
    parser.add_argument('--out', type=Path, default=None,
                        help='write <out>.md and <out>.json')
    args = parser.parse_args(argv)
    result = analyse(args.folder)
    text = markdown(result)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.with_suffix('.md').write_text(
            f'Command: `.venv/bin/python bench/offpath_spans.py {args.folder}`\n\n' + text)
        args.out.with_suffix('.json').write_text(json.dumps(result, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
