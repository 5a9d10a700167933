"""Faults without ROS: the watchdog's worst case over the pick, and the loop under lost states.

Two studies of the pure core, both deterministic (no timing is measured):

1. **Controller loss** (:func:`beatup_control.loss.controller_loss`): the controller falls
   silent after each state of a steady pick, the loom holds its last command for
   ``command_timeout``, then brakes (``safe_damping``). For every timeout and brake the worst
   impact over every phase, against the controlled pick's impact velocity.
2. **Lost states** (``beatup_control.offline.run(drop=DropInjector(...))``): the closed loop
   with 0, 5, 10 and 20 % of the states lost (seeded), per-pick metrics against the loss-free
   run.

Writes ``bench/results/faults.json``, ``docs/img/controller_loss.png`` and
``docs/img/lost_states.png``, and prints the two markdown tables of docs/faults.md.

    .venv/bin/python bench/faults.py [--picks 40]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import time

import numpy as np

from beatup_control.loss import controller_loss
from beatup_control.offline import run as offline_run
from beatup_sim.faults import DropInjector
from beatup_sim.model import ShaftParams

REPO = Path(__file__).resolve().parents[1]
SPEEDS = (300.0, 600.0)
TIMEOUTS = (0.001, 0.002, 0.003, 0.004, 0.005, 0.01, 0.02, 0.05)
DAMPINGS = (0.0, 5.0)
FRACTIONS = (0.0, 0.05, 0.1, 0.2)
METRICS = ('impact_velocity', 'peak_error', 'settling_time', 'tracking_rms', 'torque_peak')
SKIP = 10


def log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def loss_study() -> dict:
    out = {}
    for ppm in SPEEDS:
        shaft = ShaftParams(picks_per_minute=ppm)
        for damping in DAMPINGS:
            for timeout in TIMEOUTS:
                t0 = time.perf_counter()
                r = controller_loss(shaft=shaft, command_timeout=timeout, safe_damping=damping)
                key = f'{ppm:g}/{damping:g}/{timeout:g}'
                out[key] = dict(ppm=ppm, damping=damping, timeout=timeout, held=r.held,
                                worst=r.worst, nominal=r.nominal_impact,
                                rest_max=float(r.rest_time.max()),
                                phase=r.phase.tolist(), worst_by_phase=r.worst_impact.tolist())
                log(f'  loss {key}: worst {r.worst:.3f} rad/s (nominal '
                    f'{r.nominal_impact:.3f}), {time.perf_counter() - t0:.1f} s')
    return out


def drop_study(picks: int) -> dict:
    out = {}
    for ppm in SPEEDS:
        shaft = ShaftParams(picks_per_minute=ppm)
        base = None
        for fraction in FRACTIONS:
            drops = DropInjector(fraction, 11) if fraction else None
            run = offline_run(shaft=shaft, picks=picks, drop=drops)
            m = run.metrics()
            row = {k: np.abs(getattr(m, k)[SKIP:]) for k in METRICS}
            if base is None:
                base = row
            v = m.impact_velocity[SKIP:]
            out[f'{ppm:g}/{fraction:g}'] = dict(
                ppm=ppm, fraction=fraction, lost=0 if drops is None else drops.dropped,
                skipped=run.counters['skipped'],
                impact_cv=float(np.std(v) / np.mean(v)),
                impact_velocity=v.tolist(),
                worst_ratio={k: float(row[k].max() / base[k].max()) for k in METRICS},
                mean_ratio={k: float(row[k].mean() / base[k].mean()) for k in METRICS},
                secondary=int(m.secondary_impacts.sum()))
            cv = out[f'{ppm:g}/{fraction:g}']['impact_cv']
            log(f'  drops {ppm:g} ppm {fraction:.0%}: impact CV {cv:.2%}')
    return out


def plot(loss: dict, drops: dict) -> None:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.2))
    for ppm, style in zip(SPEEDS, ('-', '--')):
        for damping, colour in zip(DAMPINGS, ('tab:red', 'tab:blue')):
            rows = [loss[f'{ppm:g}/{damping:g}/{t:g}'] for t in TIMEOUTS]
            a.plot([r['timeout'] * 1e3 for r in rows], [r['worst'] / r['nominal'] for r in rows],
                   style, color=colour, marker='o',
                   label=f'{ppm:g} ppm, safe_damping {damping:g}')
    a.axhline(1.0, color='k', lw=0.8)
    a.axvline(3.0, color='grey', ls=':', lw=1)
    a.set_xscale('log')
    a.set_xlabel('command_timeout [ms]')
    a.set_ylabel('worst impact after the loss / controlled impact')
    a.set_title('Controller lost at the worst phase of the pick')
    a.legend(fontsize=8)
    for ppm, colour in zip(SPEEDS, ('tab:green', 'tab:purple')):
        for t, style in ((0.003, '-'), (0.05, ':')):
            r = loss[f'{ppm:g}/5/{t:g}']
            period = 60.0 / ppm * 1e3  # [ms]: one phase step is one 1 ms period
            b.plot(np.asarray(r['phase']) / period * 360.0, r['worst_by_phase'],
                   style, color=colour, label=f'{ppm:g} ppm, timeout {t * 1e3:g} ms')
    b.axhline(loss['300/5/0.003']['nominal'], color='k', lw=0.8)
    b.set_xlabel('shaft phase at the loss [deg]')
    b.set_ylabel('impact velocity after the loss [rad/s] (0: none)')
    b.set_title('By phase (safe_damping 5 N*m*s/rad)')
    b.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(REPO / 'docs' / 'img' / 'controller_loss.png', dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 4))
    for ppm, colour in zip(SPEEDS, ('tab:green', 'tab:purple')):
        fr = [drops[f'{ppm:g}/{f:g}'] for f in FRACTIONS]
        ax.plot([f * 100 for f in FRACTIONS], [r['impact_cv'] * 100 for r in fr], 'o-',
                color=colour, label=f'{ppm:g} ppm')
    ax.set_xlabel('states lost [%]')
    ax.set_ylabel('impact velocity CV [%]')
    ax.set_title('Closed loop under lost states (seeded, offline)')
    ax.legend()
    fig.tight_layout()
    fig.savefig(REPO / 'docs' / 'img' / 'lost_states.png', dpi=110)
    plt.close(fig)


def markdown(loss: dict, drops: dict) -> str:
    lines = ['| command_timeout | held periods | ' + ' | '.join(
        f'{ppm:g} ppm, damping {d:g}' for ppm in SPEEDS for d in DAMPINGS) + ' |',
        '|---|---|' + '---|' * (len(SPEEDS) * len(DAMPINGS))]
    for t in TIMEOUTS:
        cells = []
        for ppm in SPEEDS:
            for d in DAMPINGS:
                r = loss[f'{ppm:g}/{d:g}/{t:g}']
                cells.append(f'{r["worst"]:.2f} ({r["worst"] / r["nominal"]:.2f}x)')
        held = loss[f'{SPEEDS[0]:g}/{DAMPINGS[0]:g}/{t:g}']['held']
        lines.append(f'| {t * 1e3:g} ms | {held} | ' + ' | '.join(cells) + ' |')
    lines += ['', '| ppm | lost | impact CV | worst pick / loss-free worst: impact v, peak '
              'error, settling, tracking rms, torque | mean settling ratio |',
              '|---|---|---|---|---|']
    for r in drops.values():
        if r['fraction'] == 0:
            lines.append(f'| {r["ppm"]:g} | 0 | {r["impact_cv"]:.4%} | 1 | 1 |')
            continue
        w = r['worst_ratio']
        lines.append(f'| {r["ppm"]:g} | {r["fraction"]:.0%} ({r["lost"]} states) | '
                     f'{r["impact_cv"]:.2%} | ' + ', '.join(f'{w[k]:.2f}' for k in METRICS)
                     + f' | {r["mean_ratio"]["settling_time"]:.2f} |')
    return '\n'.join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=40)
    args = parser.parse_args()
    t0 = time.perf_counter()
    log('controller loss (every phase of a pick, per timeout and brake):')
    loss = loss_study()
    log('lost states:')
    drops = drop_study(args.picks)
    result = dict(loss=loss, drops=drops, picks=args.picks, seconds=time.perf_counter() - t0)
    (REPO / 'bench' / 'results' / 'faults.json').write_text(json.dumps(result, indent=1))
    plot(loss, drops)
    print(markdown(loss, drops))
    log(f'done in {time.perf_counter() - t0:.0f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
