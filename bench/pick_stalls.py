"""Which picks the machine spoiled: each realtime pick against the stalls within it.

Reads the runs ``bench/realtime_quality.py --keep DIR`` kept (``DIR/controller-<ppm>-<condition>``:
the nodes' traces, the impacts, the machine probe's late wake-ups) and, for every pick
counted there (from the third after the first impact), takes over the pick (from the impact
before to its own): the probe's longest late wake-up (a process of its own at SCHED_FIFO 60:
late only when the host did not run this virtual machine, or the kernel held the core), the
oldest command the loom held (in periods; the watchdog brakes past ``command_horizon`` + 2)
and the longest gap between ``joint_states`` stamps. Per run it reports how many of all picks
and of the picks more than 1 % off had a machine stall of 3 ms or more, and of 10 ms or more,
and a command so old that the forecast was used up (the loom then holds the last entry and
the watchdog brakes), and the worst pick of those that did not use it up: a pick off with no
machine stall is the nodes' (or the forecast's) doing, not the machine's. Then each gap over
5 ms between ``joint_states`` stamps, with the probe's late wake-ups in it.

    .venv/bin/python bench/pick_stalls.py /tmp/keep --out bench/results/pick_stalls
    .venv/bin/python bench/pick_stalls.py /tmp/keep40 --horizon 40 --beyond 20 --out ...

(``--horizon``: the ``command_horizon`` the runs used; ``--beyond 20`` also counts the picks
whose commands outlasted a 20-period forecast but not the runs' longer one, and their worst.)

Output: a table on stdout, ``<out>.md``, ``<out>.json`` and ``<out>.png`` (each pick's
deviation against the oldest command held in it, coloured by the longest machine stall in
it, one panel a run).
"""

from __future__ import annotations

import argparse
from bisect import bisect_left
import json
from pathlib import Path
import sys
from typing import Any

from benchlib import command_age, load_traces
import numpy as np
from realtime_quality import gap_interval, late_within, lost_within, probe_rows

HORIZON = 20  # the command_horizon of the kept runs unless told (--horizon)
STALLS_MS = (3.0, 10.0)


def load_run(run: Path) -> tuple[dict[str, np.ndarray], np.ndarray, list[dict[str, Any]]]:
    """Return a kept run's loom traces, the probe's late wake-ups and the impacts."""
    _, probe = probe_rows(run / 'probe.txt')
    return (load_traces(run)['loom_sim'], probe,
            json.loads((run / 'impacts.json').read_text()))


def per_pick(sim: dict[str, np.ndarray], probe: np.ndarray, impacts: list[dict[str, Any]],
             target: float, skip_picks: int = 3) -> dict[str, np.ndarray]:
    """Return one row a pick of the run (:func:`load_run`).

    The rows: deviation [%], longest probe stall [ms], oldest command held [periods],
    longest state gap [ms]; a pick without an impact has an infinite deviation.
    """
    states = sim['state']
    first: dict[int, dict[str, Any]] = {}
    for imp in impacts:
        first.setdefault(imp['pick'], imp)
    start = min(first) + skip_picks if first else 0
    picks = sorted(p for p in first if p >= start)
    # Impact instants (stamp clock) on the monotonic clock, through the loom's own states.
    stamp_ns = np.array([round(first[p]['time'] * 1e9) for p in picks], np.int64)
    mono = np.interp(stamp_ns, states[:, 0], states[:, 1]).astype(np.int64)
    age = command_age(states, sim['command'])
    gap = np.diff(states[:, 0], prepend=states[0, 0])
    rows = []
    for n in range(picks[0] + 1, picks[-1] + 1) if picks else ():
        # Over the pick: from the impact before to its own; a pick without an impact (its
        # deviation infinite: off) from the impact before to the next one.
        k = bisect_left(picks, n)
        a, b = mono[k - 1], mono[k]
        sel = slice(*np.searchsorted(states[:, 1], (a, b)))
        late = late_within(probe, a, b)
        dev = (abs(abs(first[n]['velocity_before']) - target) / target if n in first
               else np.inf)
        rows.append((100 * dev, late[:, 1].max() * 1e-6 if len(late) else 0.0,
                     age[sel].max() if age[sel].size else 0,
                     gap[sel].max() * 1e-6 if gap[sel].size else 0.0))
    out = np.array(rows, float).reshape(-1, 4)
    return {'dev_pct': out[:, 0], 'stall_ms': out[:, 1], 'age': out[:, 2],
            'gap_ms': out[:, 3]}


def state_gaps(sim: dict[str, np.ndarray], probe: np.ndarray, limit_ms: float = 5.0,
               skip_s: float = 3.0) -> list[dict[str, Any]]:
    """Each gap over ``limit_ms`` between ``joint_states`` stamps, the probe's wake-ups in it.

    From ``skip_s`` after the loom's first command on (the start-up left out). In a gap (from
    the instant the state before it was due to the send after it,
    :func:`realtime_quality.gap_interval`), the probe's wake-ups more than 1 ms late (how
    many, the worst) and the time they add up to in it (:func:`realtime_quality.lost_within`:
    a brown-out of many short stalls shows there); none late means the machine ran and the
    nodes' own threads waited.
    """
    states = sim['state']
    t0 = sim['command'][0, 1] + round(skip_s * 1e9) if sim['command'].size else states[0, 1]
    gaps = np.diff(states[:, 0])
    out = []
    for i in np.nonzero((gaps > limit_ms * 1e6) & (states[:-1, 1] >= t0))[0]:
        a, b = gap_interval(states, int(i))
        late = late_within(probe, a, b)
        out.append({'at_s': float((a - states[0, 1]) * 1e-9), 'gap_ms': float(gaps[i] * 1e-6),
                    'stalled_ms': float((b - a) * 1e-6),
                    'probe_late': int(len(late)),
                    'probe_lost_ms': lost_within(probe, a, b) * 1e-6,
                    'probe_worst_ms': float(late[:, 1].max() * 1e-6) if len(late) else 0.0})
    return out


def gaps_markdown(gaps: dict[str, list[dict[str, Any]]]) -> str:
    """Return the table of the state gaps, one line a gap."""
    lines = ['| run (ppm-condition) | at [s into the run] | state gap ms | from due to sent ms | '
             'probe wake-ups more than 1 ms late in it | the worst of them ms | '
             "the probe's time without a core in it ms |",
             '|---|---|---|---|---|---|---|']
    for name, rows in gaps.items():
        for g in rows:
            lines.append(f'| {name} | {g["at_s"]:.1f} | {g["gap_ms"]:.0f} | '
                         f'{g["stalled_ms"]:.1f} | {g["probe_late"]} | '
                         f'{g["probe_worst_ms"]:.1f} | {g["probe_lost_ms"]:.1f} |')
    return '\n'.join(lines) + '\n'


def summary(name: str, p: dict[str, np.ndarray], horizon: int = HORIZON,
            beyond: int | None = None) -> dict[str, Any]:
    """Return the counts over all picks and over the picks more than 1 % off.

    ``horizon``: the runs' ``command_horizon`` (the forecast is used up, and the watchdog
    brakes, at a command ``horizon + 2`` periods old). ``beyond``: a shorter horizon; the
    picks that held a command older than it covers but within ``horizon`` are counted, with
    their worst deviation (what the longer forecast bridged).
    """
    watchdog_age = horizon + 2
    off = p['dev_pct'] > 1.0
    row: dict[str, Any] = {'run': name, 'picks': int(p['dev_pct'].size),
                           'without_impact': int(np.isinf(p['dev_pct']).sum()),
                           'off_1pct': int(off.sum())}
    for sel, tag in ((np.ones_like(off), 'all'), (off, 'off')):
        for ms in STALLS_MS:
            row[f'{tag}_stall_{ms:g}ms'] = int((p['stall_ms'][sel] >= ms).sum())
        row[f'{tag}_age_over_watchdog'] = int((p['age'][sel] >= watchdog_age).sum())
    row['off_without_stall'] = int((off & (p['stall_ms'] < STALLS_MS[0])).sum())
    within = p['age'] < watchdog_age
    row['worst_pct_within_forecast'] = (float(p['dev_pct'][within].max()) if within.any()
                                        else None)
    row['horizon'] = horizon
    if beyond is not None:
        band = within & (p['age'] >= beyond + 2)
        row['beyond'] = beyond
        row['bridged'] = int(band.sum())
        row['worst_pct_bridged'] = float(p['dev_pct'][band].max()) if band.any() else None
    return row


def markdown(rows: list[dict[str, Any]]) -> str:
    """Return the table, one line a run (:func:`summary`'s rows, one horizon)."""
    age = rows[0]['horizon'] + 2 if rows else HORIZON + 2
    beyond = rows[0].get('beyond') if rows else None
    extra = ('' if beyond is None else
             f' picks that held a command {beyond + 2} to {age - 1} periods old (past a '
             f'{beyond}-period forecast, within this one) | the worst % of them |')
    lines = ['| run | picks | off > 1 % | picks with a machine stall ≥ 3 ms / ≥ 10 ms | '
             'of the picks off | picks that used the forecast up (a command held '
             f'{age} periods old or older) | of the picks off | '
             'picks off without a machine stall ≥ 3 ms | picks without an impact | '
             'worst % of the picks that did not use the forecast up |' + extra,
             '|---|---|---|---|---|---|---|---|---|---|' + ('' if beyond is None else '---|---|')]
    for r in rows:
        tail = ''
        if beyond is not None:
            worst = r['worst_pct_bridged']
            tail = f' {r["bridged"]} | {"-" if worst is None else f"{worst:.2f}"} |'
        lines.append(
            f'| {r["run"]} | {r["picks"]} | {r["off_1pct"]} | {r["all_stall_3ms"]} / '
            f'{r["all_stall_10ms"]} | {r["off_stall_3ms"]} / {r["off_stall_10ms"]} | '
            f'{r["all_age_over_watchdog"]} | {r["off_age_over_watchdog"]} | '
            f'{r["off_without_stall"]} | {r["without_impact"]} | '
            f'{r["worst_pct_within_forecast"]:.2f} |' + tail)
    return '\n'.join(lines) + '\n'


def plot(picks: dict[str, dict[str, np.ndarray]], path: Path, horizon: int = HORIZON
         ) -> None:
    """Plot each pick's deviation against the oldest command held in it, a panel a run.

    The colour: the longest machine stall in the pick.
    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    n = len(picks)
    cols = min(n, 3)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.4 * cols, 3.5 * rows), squeeze=False,
                             sharey=True, sharex=True)
    dots = None
    for ax, (name, p) in zip(axes.flat, picks.items()):
        off = p['dev_pct'] > 1.0
        finite = p['dev_pct'][np.isfinite(p['dev_pct'])]
        top = max(1000.0, 2 * finite.max()) if finite.size else 1000.0
        dev = np.clip(p['dev_pct'], 1e-3, top)  # no impact: drawn at the top
        order = np.argsort(p['stall_ms'])  # the stalled picks drawn last, on top
        dots = ax.scatter(p['age'][order], dev[order], c=p['stall_ms'][order], s=6,
                          cmap='viridis', vmin=0.0, vmax=15.0)
        ax.scatter(p['age'][off], dev[off], s=40, facecolors='none', edgecolors='tab:red',
                   label='more than 1 % off')
        ax.axhline(1.0, color='k', lw=0.6, ls='--')
        ax.axvline(horizon + 2.5, color='tab:red', lw=0.6, ls=':')
        ax.set_yscale('log')
        ax.set_title(f'{name} ppm', fontsize=9)
    for ax in axes[-1, :]:
        ax.set_xlabel('oldest command the loom held in the pick [periods]', fontsize=8)
    for ax in axes[:, 0]:
        ax.set_ylabel('impact velocity off the set point [%]', fontsize=8)
    for ax in list(axes.flat)[n:]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=7, loc='upper left')
    fig.suptitle('each pick: dotted, the forecast used up (the watchdog brakes past it); '
                 'a pick without an impact at the top', fontsize=9)
    fig.tight_layout()
    if dots is not None:
        fig.colorbar(dots, ax=axes, shrink=0.8,
                     label='longest machine stall in the pick [ms] (the probe)')
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    """Read the kept runs; print and write the table, the JSON and the plot."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('keep', type=Path, help='the --keep folder of realtime_quality.py')
    parser.add_argument('--set-velocity', type=float, default=3.0)
    parser.add_argument('--out', type=Path, default=None)
    parser.add_argument('--horizon', type=int, default=HORIZON,
                        help="the runs' command_horizon (default %(default)s)")
    parser.add_argument('--beyond', type=int, default=None, metavar='H',
                        help='count the picks whose commands outlasted a forecast of H '
                        'periods but not that of the runs')
    args = parser.parse_args(argv)
    runs = sorted(d for d in args.keep.glob('controller-*') if (d / 'probe.txt').exists())
    if not runs:
        print(f'no kept controller run with a probe under {args.keep}', file=sys.stderr)
        return 1
    picks, gaps = {}, {}
    for d in runs:
        name = d.name.removeprefix('controller-')
        sim, probe, impacts = load_run(d)
        picks[name] = per_pick(sim, probe, impacts, args.set_velocity)
        gaps[name] = state_gaps(sim, probe)
    rows = [summary(name, p, args.horizon, args.beyond) for name, p in picks.items()]
    table = markdown(rows) + '\nThe state gaps over 5 ms:\n\n' + gaps_markdown(gaps)
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        cmd = f'`.venv/bin/python bench/pick_stalls.py {" ".join(argv or sys.argv[1:])}`\n\n'
        args.out.with_suffix('.md').write_text(cmd + table)
        args.out.with_suffix('.json').write_text(json.dumps({'picks': rows, 'state_gaps': gaps},
                                                            indent=1))
        plot(picks, args.out.with_suffix('.png'), args.horizon)
    return 0


if __name__ == '__main__':
    sys.exit(main())
