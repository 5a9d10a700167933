"""Stability maps of the beat-up: spectral-radius heatmaps, bifurcation diagram, stochastic fell.

Parts (``--parts``, all by default):

- ``heat``: spectral radius of the 1-pick orbit over loom speed x damping and over fell
  position x shaft stiffness (at ``--heat-ppm``), for ``feedforward_only`` (Newton on the
  numpy batch of the open-loop map, all cells at once) and ``closed_loop`` (Newton on the
  numpy batch of the closed-loop map, :func:`beatup_control.stability.
  closed_loop_batch_orbits`, all cells at once; ``--cells`` also runs it cell by cell on
  :class:`beatup_control.stability.PickMap` and reports the agreement); wall time of each;
- ``bif``: impact velocity of the last 50 of 400 picks from rest against loom speed
  (150 ppm to the feasible maximum, speeds of a whole number of control periods a pick),
  open loop (numpy batch of the open-loop map) and closed loop
  (:func:`beatup_control.batch.run_batch`), with the default damping and with c = 0;
- ``stoch``: a random fell displacement every pick (normal, ``--sigma`` mrad, seeded),
  ``--seeds`` runs of 400 picks: the spread of the impact velocity over the runs against the
  pick count, open against closed loop, default c and c = 0;
- ``env``: the spectral radius of both modes against loom speed over the whole feasible
  envelope (every ``--env-step`` periods a pick), default c and c = 0;
- ``cont``: the open-loop orbit followed one control period a pick at a time from 150 ppm
  up, with where each branch ends.

Writes PNGs to docs/img/ and numbers to bench/results/stability_maps.json (+ .md).

    .venv/bin/python bench/stability_maps.py [--n 40] [--parts heat bif stoch cont]
"""

from __future__ import annotations

import argparse
import json
import math
import os
from pathlib import Path
import sys
import time

import numpy as np

from beatup_control.batch import _shared_designs
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_control.profile import InfeasibleProfile, max_shaft_speed, nominal_drrd
from beatup_control.stability import (
    PickMap,
    batch_orbits,
    branch_end,
    closed_loop_batch_orbits,
    continuation,
    feedforward_batch_map,
    feedforward_torques,
    find_orbit,
    section_ppm,
)
from beatup_sim.model import BeaterParams, ShaftParams

REPO = Path(__file__).resolve().parent.parent
IMG = REPO / 'docs' / 'img'
RESULTS = REPO / 'bench' / 'results'
FF = FeedbackParams(mode='feedforward_only')
CL = FeedbackParams()
PROFILE = ProfileParams()


def log(msg: str) -> None:
    """Progress on stderr."""
    print(f'[{time.strftime("%H:%M:%S")}] {msg}', file=sys.stderr, flush=True)


def speed_periods(n: int, low: float = 150.0) -> list[int]:
    """Return up to ``n`` whole periods-a-pick from ``low`` ppm to the feasible maximum."""
    top = max_shaft_speed(PROFILE, BeaterParams()) * 60.0 / (2 * math.pi)
    ms = sorted({int(math.ceil(60000.0 / p)) for p in np.linspace(low, top, n)},
                reverse=True)
    return ms


def feasible(beater: BeaterParams, m: int) -> bool:
    """Return True when the DRRD is feasible for ``beater`` at ``m`` periods a pick."""
    try:
        nominal_drrd(PROFILE, beater, ShaftParams(picks_per_minute=section_ppm(m)).speed)
    except InfeasibleProfile:
        return False
    return True


def ff_map(beaters: list[BeaterParams], periods: list[int]) -> np.ndarray:
    """Spectral radius of the open-loop orbit of each (beater, periods) cell; NaN: none."""
    ok = [feasible(b, m) for b, m in zip(beaters, periods)]
    idx = [i for i, x in enumerate(ok) if x]
    bs = [beaters[i] for i in idx]
    ms = [periods[i] for i in idx]
    with _shared_designs():
        tq = [feedforward_torques(b, PROFILE, FF, m) for b, m in zip(bs, ms)]
    z0 = np.zeros((len(bs), 2))
    t, w, _ = feedforward_batch_map(bs, ms, tq, z0[:, 0], z0[:, 1], picks=30)
    best = np.full(len(bs), np.nan)
    for seed in (-1, -2):  # the last two states of the transient
        got = batch_orbits(bs, ms, tq, np.column_stack([t[seed], w[seed]]))
        rho = got['spectral_radius']
        best = np.where(np.isnan(best), rho, np.fmin(best, rho))
    out = np.full(len(beaters), np.nan)
    out[idx] = best
    out[[i for i, x in enumerate(ok) if not x]] = -1.0  # infeasible profile
    return out


def cl_map(beaters: list[BeaterParams], periods: list[int]) -> np.ndarray:
    """Spectral radius of the closed-loop orbit of each cell; NaN: none found.

    All cells at once on the numpy batch (:func:`closed_loop_batch_orbits`, 13 looms a cell).
    """
    ok = [feasible(b, m) for b, m in zip(beaters, periods)]
    idx = [i for i, x in enumerate(ok) if x]
    out = np.full(len(beaters), np.nan)
    out[[i for i, x in enumerate(ok) if not x]] = -1.0  # infeasible profile
    if idx:
        got = closed_loop_batch_orbits([beaters[i] for i in idx], [periods[i] for i in idx],
                                       PROFILE, CL, transient=4, check=False,
                                       progress=lambda msg: log(f'  batch Newton: {msg}'))
        out[idx] = got['spectral_radius']
    return out


def cl_map_cells(beaters: list[BeaterParams], periods: list[int]) -> np.ndarray:
    """Return the same cell by cell on PickMap (find_orbit): what the batch is compared with."""
    out = np.full(len(beaters), np.nan)
    with _shared_designs():
        for i, (b, m) in enumerate(zip(beaters, periods)):
            if not feasible(b, m):
                out[i] = -1.0
                continue
            try:
                out[i] = find_orbit(PickMap(b, PROFILE, CL, m), transient=4).spectral_radius
            except ValueError:
                pass
            if i % 200 == 0:
                log(f'  closed loop cell {i}/{len(beaters)}')
    return out


def heat(n: int, heat_ppm: float, modes: tuple[str, ...] = ('feedforward_only', 'closed_loop'),
         maps: tuple[str, ...] = ('speed_damping', 'fell_stiffness'),
         cells: bool = False) -> dict:
    """Both heatmaps for both modes (``cells``: the closed loop cell by cell as well)."""
    ms = speed_periods(n)
    dampings = np.linspace(0.0, 0.12, n)
    fells = np.linspace(0.20, 0.34, n)
    stiff = np.linspace(10.0, 60.0, n)
    m_heat = round(60000.0 / heat_ppm)
    grids = {
        'speed_damping': ([BeaterParams(damping=float(c)) for c in dampings for _ in ms],
                          [m for _ in dampings for m in ms]),
        'fell_stiffness': ([BeaterParams(fell_position=float(f), shaft_stiffness=float(k))
                            for k in stiff for f in fells], [m_heat] * (n * n)),
    }
    out: dict = {'ppm': [section_ppm(m) for m in ms], 'damping': dampings.tolist(),
                 'fell_position': fells.tolist(), 'shaft_stiffness': stiff.tolist(),
                 'heat_ppm': section_ppm(m_heat)}
    for name, (beaters, periods) in grids.items():
        if name not in maps:
            continue
        runs = [('feedforward_only', ff_map), ('closed_loop', cl_map)]
        if cells:
            runs.append(('closed_loop_cells', cl_map_cells))
        for mode, fn in runs:
            if mode.removesuffix('_cells') not in modes:
                continue
            log(f'heatmap {name} {mode}: {len(beaters)} cells ...')
            t0, c0, load0 = time.perf_counter(), time.process_time(), os.getloadavg()[0]
            rho = fn(beaters, periods)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            cols = len(ms) if name == 'speed_damping' else n
            out[f'{name}/{mode}'] = {'rho': rho.reshape(-1, cols).tolist(), 'seconds': wall,
                                     'cpu_seconds': cpu, 'cells': len(beaters),
                                     'loadavg': os.getloadavg()[0], 'loadavg_start': load0}
            log(f'  {wall:.1f} s (CPU {cpu:.1f} s)')
        if f'{name}/closed_loop_cells' in out and f'{name}/closed_loop' in out:
            out[f'{name}/agreement'] = agreement(out[f'{name}/closed_loop']['rho'],
                                                 out[f'{name}/closed_loop_cells']['rho'])
            log(f'  batch against cell by cell: {out[f"{name}/agreement"]}')
    if len(modes) == 2:
        plot_heat(out, maps)
    return out


def agreement(batch: list, cells: list) -> dict:
    """Batch against cell-by-cell spectral radii of the same grid."""
    a, b = np.array(batch, dtype=float), np.array(cells, dtype=float)
    both = np.isfinite(a) & np.isfinite(b) & (a >= 0) & (b >= 0)
    return {'cells_compared': int(both.sum()),
            'max_abs_delta_rho': float(np.max(np.abs(a[both] - b[both]))) if both.any()
            else None,
            'identical_cells': int((a[both] == b[both]).sum()),
            'orbit_in_one_only': int((np.isfinite(a) != np.isfinite(b)).sum())}


def plot_heat(out: dict, maps: tuple[str, ...] = ('speed_damping', 'fell_stiffness')) -> None:
    """docs/img/stability_heat.png (both maps), else stability_heat_<map>.png."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.colors import ListedColormap
    import matplotlib.pyplot as plt
    rows = [m for m in ('speed_damping', 'fell_stiffness') if m in maps]
    fig, axes = plt.subplots(len(rows), 2, figsize=(12, 4.5 * len(rows)), squeeze=False,
                             constrained_layout=True)
    cmap = plt.get_cmap('viridis').copy()
    cmap.set_bad('lightgrey')
    for row, name in enumerate(rows):
        for col, mode in enumerate(('feedforward_only', 'closed_loop')):
            ax = axes[row, col]
            rho = np.array(out[f'{name}/{mode}']['rho'], dtype=float)
            infeasible = rho < 0
            shown = np.ma.masked_invalid(np.where(infeasible, np.nan, rho))
            if name == 'speed_damping':
                x, y = out['ppm'], out['damping']
                ax.set_xlabel('loom speed [ppm]')
                ax.set_ylabel('damping c [N m s/rad]')
                ax.axhline(BeaterParams().damping, color='w', lw=0.8, ls='--')
            else:
                x, y = out['fell_position'], out['shaft_stiffness']
                ax.set_xlabel('fell position [rad]')
                ax.set_ylabel('shaft stiffness K [N m/rad]')
                ax.plot([BeaterParams().fell_position], [BeaterParams().shaft_stiffness], 'w+',
                        ms=12)
            im = ax.pcolormesh(x, y, shown, cmap=cmap, vmin=0.0, vmax=1.0, shading='nearest')
            if infeasible.any():
                ax.pcolormesh(x, y, np.ma.masked_where(~infeasible, np.ones_like(rho)),
                              cmap=ListedColormap(['black']), shading='nearest')
            where = '' if name == 'speed_damping' else f' at {out["heat_ppm"]:g} ppm'
            ax.set_title(f'{mode}{where}: spectral radius of the 1-pick orbit\n'
                         '(grey: no 1-pick orbit found; black: profile infeasible)',
                         fontsize=9)
    fig.colorbar(im, ax=axes, shrink=0.6, label='spectral radius')
    n = len(out['damping'])
    extra = '' if len(rows) == 2 else f' --n {n} --heat-maps {rows[0]}'
    fig.suptitle(f'bench/stability_maps.py --parts heat{extra}', fontsize=9)
    name = 'stability_heat.png' if len(rows) == 2 else f'stability_heat_{rows[0]}.png'
    fig.savefig(IMG / name, dpi=110)
    plt.close(fig)


def bif(n: int, cl_every: int = 1) -> dict:
    """Bifurcation diagram: last 50 of 400 picks from rest (closed loop: every ``cl_every``)."""
    ms = speed_periods(n)
    out: dict = {'ppm': [section_ppm(m) for m in ms], 'cl_every': cl_every}
    for c in (BeaterParams().damping, 0.0):
        beaters = [BeaterParams(damping=c) for _ in ms]
        log(f'bifurcation, open loop, c = {c:g}: {len(ms)} speeds ...')
        t0 = time.perf_counter()
        with _shared_designs():
            tq = [feedforward_torques(b, PROFILE, FF, m) for b, m in zip(beaters, ms)]
        z = np.zeros(len(ms))
        _, _, vel = feedforward_batch_map(beaters, ms, tq, z, z, picks=400)
        out[f'feedforward_only/{c:g}'] = {'v': vel[-50:].T.tolist(),
                                          'seconds': time.perf_counter() - t0}
        log(f'bifurcation, closed loop (PickMap), c = {c:g} ...')
        t0 = time.perf_counter()
        rows = []
        for i, (b, m) in enumerate(zip(beaters, ms)):
            if i % cl_every:
                rows.append([math.nan] * 50)
                continue
            pm = PickMap(b, PROFILE, CL, m)
            z, hint, v = pm.zero_state(), (0.0, 0.0), []
            for _ in range(400):
                p = pm(z, hint)
                z, hint = p.state, p.hint
                v.append(p.impact_velocity)
            rows.append(v[-50:])
        out[f'closed_loop/{c:g}'] = {'v': rows, 'seconds': time.perf_counter() - t0}
    plot_bif(out)
    return out


def period_of(v: np.ndarray, max_period: int = 16, tol: float = 1e-6) -> int | None:
    """Smallest period of a sequence (NaN repeats NaN) up to ``max_period``, else None."""
    for q in range(1, max_period + 1):
        a, b = v[:-q], v[q:]
        if np.all((np.isnan(a) & np.isnan(b)) | (np.abs(a - b) <= tol)):
            return q
    return None


def plot_bif(out: dict) -> None:
    """docs/img/stability_bifurcation.png."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(2, 1, figsize=(11, 9), sharex=True, constrained_layout=True)
    ppm = np.array(out['ppm'])
    for ax, c in zip(axes, (BeaterParams().damping, 0.0)):
        for mode, colour in (('feedforward_only', 'tab:red'), ('closed_loop', 'tab:blue')):
            v = np.array(out[f'{mode}/{c:g}']['v'], dtype=float)
            x = np.repeat(ppm[:, None], v.shape[1], axis=1)
            ax.plot(x.ravel(), v.ravel(), '.', ms=2.5, color=colour, label=mode)
            miss = np.isnan(v).sum(axis=1)
            if mode == 'feedforward_only':
                ax.plot(ppm[miss > 0], np.zeros((miss > 0).sum()), 'x', color=colour, ms=4,
                        label='open loop: a pick without impact (plotted at 0)')
        ax.set_ylabel('impact velocity [rad/s]')
        ax.set_title(f'c = {c:g} N m s/rad: last 50 of 400 picks from rest', fontsize=10)
        ax.legend(fontsize=8, markerscale=3)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel('loom speed [ppm] (whole control periods a pick; closed loop at every '
                        f'{out.get("cl_every", 1)}. speed)')
    fig.suptitle('bench/stability_maps.py --parts bif', fontsize=9)
    fig.savefig(IMG / 'stability_bifurcation.png', dpi=110)
    plt.close(fig)


def stoch(sigma: float, seeds: int, speeds: list[float], picks: int = 400) -> dict:
    """Per-pick random fell displacement: spread of the impact velocity over the runs."""
    out: dict = {'sigma_mrad': sigma, 'seeds': seeds, 'picks': picks}
    for ppm in speeds:
        m = round(60000.0 / ppm)
        for c in (BeaterParams().damping, 0.0):
            beater = BeaterParams(damping=c)
            rng = np.random.default_rng(12345)
            fells = beater.fell_position + 1e-3 * sigma * rng.standard_normal((picks, seeds))
            log(f'stochastic {ppm:g} ppm, c = {c:g} ...')
            tq = feedforward_torques(beater, PROFILE, FF, m)
            z = np.zeros(seeds)
            _, _, v_ff = feedforward_batch_map([beater] * seeds, [m] * seeds, [tq] * seeds,
                                               z, z, picks=picks, fells=fells)
            pm = PickMap(beater, PROFILE, CL, m)
            v_cl = np.full((picks, seeds), np.nan)
            for s in range(seeds):
                zz, hint = pm.zero_state(), (0.0, 0.0)
                for k in range(picks):
                    p = pm(zz, hint, fell=float(fells[k, s]))
                    zz, hint = p.state, p.hint
                    v_cl[k, s] = p.impact_velocity
            key = f'{ppm:g}/{c:g}'
            out[key] = {}
            for mode, v in (('feedforward_only', v_ff), ('closed_loop', v_cl)):
                sd = np.nanstd(v, axis=1)
                out[key][mode] = {
                    'std': sd.tolist(), 'mean': np.nanmean(v, axis=1).tolist(),
                    'missed': np.isnan(v).sum(axis=1).tolist(),
                    'std_picks_11_60': float(np.nanmean(sd[10:60])),
                    'std_last_50': float(np.nanmean(sd[-50:]))}
    plot_stoch(out, speeds)
    return out


def plot_stoch(out: dict, speeds: list[float]) -> None:
    """docs/img/stability_stochastic.png."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(speeds), 2, figsize=(12, 4 * len(speeds)), squeeze=False,
                             constrained_layout=True)
    for i, ppm in enumerate(speeds):
        for j, c in enumerate((BeaterParams().damping, 0.0)):
            ax = axes[i, j]
            for mode, colour in (('feedforward_only', 'tab:red'), ('closed_loop', 'tab:blue')):
                sd = np.array(out[f'{ppm:g}/{c:g}'][mode]['std'])
                ax.plot(np.arange(1, sd.size + 1), sd, color=colour, lw=0.8, label=mode)
            ax.set_yscale('log')
            ax.set_title(f'{ppm:g} ppm, c = {c:g}: fell σ = {out["sigma_mrad"]:g} mrad a pick, '
                         f'{out["seeds"]} runs', fontsize=9)
            ax.set_xlabel('pick')
            ax.set_ylabel('std of impact velocity over the runs [rad/s]')
            ax.grid(alpha=0.3, which='both')
            ax.legend(fontsize=8)
    fig.suptitle('bench/stability_maps.py --parts stoch', fontsize=9)
    fig.savefig(IMG / 'stability_stochastic.png', dpi=110)
    plt.close(fig)


def cont() -> dict:
    """Follow the open-loop orbit from 150 ppm, one control period a pick at a time."""
    out: dict = {}
    top = int(math.ceil(60000.0 / (max_shaft_speed(PROFILE, BeaterParams()) * 60 / 2 / math.pi)))
    for c in (BeaterParams().damping, 0.0):
        beater = BeaterParams(damping=c)
        branches = []
        m = 400
        while m > top:
            pm = PickMap(beater, PROFILE, FF, m)
            try:
                find_orbit(pm)
            except ValueError:
                m -= 1
                continue
            last, failed = branch_end(beater, PROFILE, FF, m, top)
            entry = {'from_ppm': section_ppm(m), 'to_ppm': last.picks_per_minute,
                     'ends_before_ppm': None if failed is None else section_ppm(failed),
                     'multipliers_at_end': [[float(x.real), float(x.imag)]
                                            for x in last.multipliers],
                     'impact_velocity_at_end': last.impact_velocity,
                     'impacts_at_end': len(last.pick.impacts),
                     'closest_free_approach_mrad': 1e3 * last.pick.min_gap,
                     'loss': last.loss()}
            branches.append(entry)
            log(f'  c = {c:g}: branch {entry["from_ppm"]:.1f}-{entry["to_ppm"]:.1f} ppm')
            if failed is None:
                break
            m = failed - 1
        out[f'{c:g}'] = branches
    return out


def envelope(step: int) -> dict:
    """Spectral radius against loom speed over the feasible envelope, both modes, c and 0."""
    top = int(math.ceil(60000.0 / (max_shaft_speed(PROFILE, BeaterParams()) * 60 / 2 / math.pi)))
    ms = list(range(400, top - 1, -step))
    out: dict = {'ppm': [section_ppm(m) for m in ms]}
    for c in (BeaterParams().damping, 0.0):
        beater = BeaterParams(damping=c)
        log(f'envelope c = {c:g}: closed loop ...')
        t0 = time.perf_counter()
        rho, vel = [], []
        with _shared_designs():
            for m in ms:
                try:
                    o = find_orbit(PickMap(beater, PROFILE, CL, m), transient=4)
                    rho.append(o.spectral_radius)
                    vel.append(o.impact_velocity)
                except ValueError:
                    rho.append(math.nan)
                    vel.append(math.nan)
        out[f'closed_loop/{c:g}'] = {'rho': rho, 'v': vel, 'seconds': time.perf_counter() - t0}
        log(f'envelope c = {c:g}: open loop (continuation) ...')
        orbits = continuation(beater, PROFILE, FF, ms)
        out[f'feedforward_only/{c:g}'] = {
            'rho': [math.nan if o is None else o.spectral_radius for o in orbits],
            'v': [math.nan if o is None else o.impact_velocity for o in orbits]}
    plot_envelope(out)
    return out


def plot_envelope(out: dict) -> None:
    """docs/img/stability_envelope.png."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(10, 5), constrained_layout=True)
    ppm = np.array(out['ppm'])
    for key, style in (('closed_loop/0.03', 'b-'), ('closed_loop/0', 'b--'),
                       ('feedforward_only/0.03', 'r.'), ('feedforward_only/0', 'rx')):
        ax.plot(ppm, np.array(out[key]['rho'], dtype=float), style, ms=4,
                label=key.replace('/', ', c = '))
    ax.axhline(1.0, color='k', lw=0.8)
    ax.set_xlabel('loom speed [ppm]')
    ax.set_ylabel('spectral radius of the 1-pick orbit')
    ax.set_ylim(0, 1.1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title('no point: no 1-pick orbit found (open loop)', fontsize=9)
    fig.suptitle('bench/stability_maps.py --parts env', fontsize=9)
    fig.savefig(IMG / 'stability_envelope.png', dpi=110)
    plt.close(fig)


def markdown(res: dict) -> str:
    """bench/results/stability_maps.md."""
    lines = ['# Stability maps', '', 'Command: `.venv/bin/python bench/stability_maps.py '
             + ' '.join(res['argv']) + '`', '']
    if 'heat' in res:
        h = res['heat']
        lines += ['## Heatmaps: wall time', '',
                  '| map | mode | cells | wall s | CPU s | load1 (start, end) |',
                  '|---|---|---|---|---|---|']
        for name in ('speed_damping', 'fell_stiffness'):
            for mode in ('feedforward_only', 'closed_loop', 'closed_loop_cells'):
                if f'{name}/{mode}' not in h:
                    continue
                e = h[f'{name}/{mode}']
                rho = np.array(e['rho'], dtype=float)
                cpu = e.get('cpu_seconds', math.nan)
                start = e.get('loadavg_start')
                load = (f'{e["loadavg"]:.2f}' if start is None
                        else f'{start:.2f}, {e["loadavg"]:.2f}')
                lines.append(f'| {name} | {mode} | {e["cells"]} | {e["seconds"]:.1f} | '
                             f'{cpu:.1f} | {load} |')
        lines += ['']
        for name in ('speed_damping', 'fell_stiffness'):
            a = h.get(f'{name}/agreement')
            if a:
                d = a['max_abs_delta_rho']
                lines.append(f'- {name}, closed loop, batch against cell by cell: '
                             f'{a["cells_compared"]} cells compared, max |delta spectral '
                             f'radius| = {"n/a" if d is None else f"{d:.3g}"}, '
                             f'{a["identical_cells"]} bit-identical, '
                             f'{a["orbit_in_one_only"]} with an orbit in one only')
        for name in ('speed_damping', 'fell_stiffness'):
            for mode in ('feedforward_only', 'closed_loop', 'closed_loop_cells'):
                if f'{name}/{mode}' not in h:
                    continue
                rho = np.array(h[f'{name}/{mode}']['rho'], dtype=float)
                ok = rho[~(rho < 0)]  # feasible cells (NaN: no orbit found)
                lines.append(f'- {name}, {mode}: {np.isfinite(ok).sum()} of {ok.size} feasible '
                             f'cells have a 1-pick orbit; spectral radius '
                             f'{np.nanmin(ok):.3g} to {np.nanmax(ok):.3g}; unstable cells: '
                             f'{int((ok >= 1).sum())}; infeasible cells: {int((rho < 0).sum())}')
        lines += ['']
    if 'bif' in res:
        b = res['bif']
        lines += ['## Bifurcation diagram: period of the last 50 of 400 picks', '',
                  '| ppm | ff c=0.03 | cl c=0.03 | ff c=0 | cl c=0 |', '|---|---|---|---|---|']
        for i, ppm in enumerate(b['ppm']):
            cells = []
            for key in ('feedforward_only/0.03', 'closed_loop/0.03', 'feedforward_only/0',
                        'closed_loop/0'):
                if key.startswith('closed_loop') and i % b.get('cl_every', 1):
                    cells.append('-')  # not run
                    continue
                v = np.array(b[key]['v'][i], dtype=float)
                p = period_of(v)
                miss = int(np.isnan(v).sum())
                cells.append(f'{p if p else ">16"}' + (f' ({miss} missed)' if miss else ''))
            lines.append(f'| {ppm:.1f} | ' + ' | '.join(cells) + ' |')
        lines += ['']
    if 'stoch' in res:
        s = res['stoch']
        lines += [f'## Stochastic fell (σ = {s["sigma_mrad"]:g} mrad, {s["seeds"]} runs)', '',
                  '| case | mode | std picks 11-60 | std last 50 | picks missed |',
                  '|---|---|---|---|---|']
        for key, v in s.items():
            if not isinstance(v, dict):
                continue
            for mode, e in v.items():
                lines.append(f'| {key} | {mode} | {e["std_picks_11_60"]:.4g} | '
                             f'{e["std_last_50"]:.4g} | {sum(e["missed"])} |')
        lines += ['']
    if 'env' in res:
        e = res['env']
        lines += ['## Spectral radius over the feasible envelope', '']
        for key in ('closed_loop/0.03', 'closed_loop/0', 'feedforward_only/0.03',
                    'feedforward_only/0'):
            rho = np.array(e[key]['rho'], dtype=float)
            lines.append(f'- {key}: orbit found at {np.isfinite(rho).sum()} of {rho.size} '
                         f'speeds {e["ppm"][0]:.0f}-{e["ppm"][-1]:.0f} ppm; spectral radius '
                         f'{np.nanmin(rho):.3g} to {np.nanmax(rho):.3g}')
        lines += ['']
    if 'cont' in res:
        lines += ['## Open-loop 1-pick orbit, followed one period a pick at a time', '',
                  '| c | branch [ppm] | ends before | multipliers at the end | v at end | '
                  'loss |', '|---|---|---|---|---|---|']
        for c, branches in res['cont'].items():
            for e in branches:
                mu = ', '.join(f'{re:.3g}' + (f'{im:+.3g}i' if abs(im) > 1e-12 else '')
                               for re, im in e['multipliers_at_end'])
                end = '-' if e['ends_before_ppm'] is None else f'{e["ends_before_ppm"]:.1f}'
                lines.append(f'| {c} | {e["from_ppm"]:.1f}-{e["to_ppm"]:.1f} | {end} | {mu} | '
                             f'{e["impact_velocity_at_end"]:.3g} | {e["loss"]} |')
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--n', type=int, default=40, help='cells per heatmap axis (40)')
    parser.add_argument('--bif-n', type=int, default=120, help='speeds of the diagram')
    parser.add_argument('--bif-cl-every', type=int, default=1,
                        help='closed loop at every k-th speed of the diagram only (1)')
    parser.add_argument('--heat-ppm', type=float, default=300.0)
    parser.add_argument('--heat-modes', nargs='+', default=['feedforward_only', 'closed_loop'])
    parser.add_argument('--heat-maps', nargs='+', default=['speed_damping', 'fell_stiffness'])
    parser.add_argument('--cells', action='store_true',
                        help='heat: also run the closed loop cell by cell on PickMap and '
                        'compare it with the batch')
    parser.add_argument('--sigma', type=float, default=1.0, help='fell σ [mrad] (1)')
    parser.add_argument('--seeds', type=int, default=16)
    parser.add_argument('--stoch-ppm', type=float, nargs='+', default=[300.0, 600.0])
    parser.add_argument('--env-step', type=int, default=2,
                        help='periods a pick between the speeds of the envelope scan (2)')
    parser.add_argument('--parts', nargs='+', default=['cont', 'env', 'heat', 'bif', 'stoch'],
                        help='parts to run; "none" rewrites the markdown from the JSON')
    parser.add_argument('--out', type=Path, default=RESULTS / 'stability_maps.json')
    args = parser.parse_args(argv)
    IMG.mkdir(parents=True, exist_ok=True)
    res: dict = {}
    if args.out.exists():
        res = json.loads(args.out.read_text())  # keep the parts not rerun
    if set(args.parts) & {'cont', 'env', 'heat', 'bif', 'stoch'}:
        res['argv'] = sys.argv[1:] if argv is None else list(argv)
    if 'cont' in args.parts:
        res['cont'] = cont()
    if 'env' in args.parts:
        res['env'] = envelope(args.env_step)
    if 'heat' in args.parts:
        res['heat'] = heat(args.n, args.heat_ppm, tuple(args.heat_modes), tuple(args.heat_maps),
                           args.cells)
    if 'bif' in args.parts:
        res['bif'] = bif(args.bif_n, args.bif_cl_every)
    if 'stoch' in args.parts:
        res['stoch'] = stoch(args.sigma, args.seeds, args.stoch_ppm)
    args.out.write_text(json.dumps(res) + '\n')
    args.out.with_suffix('.md').write_text(markdown(res))
    log(f'wrote {args.out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
