"""``beatup_report``: plots and a metrics table from one or more beatup bags.

Usage::

    ros2 run beatup beatup_report BAG [BAG ...] -o DIR [--label NAME ...]

Each bag is read with :func:`beatup_control.tools.bagdata.read_bag`; the per-pick metrics come
from :mod:`beatup_control.metrics` (the same functions the demo and the tests use). The
first bag is the one under study, the second (if any) its comparison, e.g. closed loop
against the feedforward-only baseline. Written to ``DIR``:

- ``tracking.png``: beater position and velocity against the tracked and the nominal
  reference over the last few picks, one column per bag;
- ``impact_zoom.png``: one impact, every bag on the same axes (time from the impact);
- ``per_pick.png``: impact velocity and post-impact peak of each pick over the whole run;
- ``torque.png``: commanded and applied torque against the torque limit;
- ``fig3.png``: Fig. 3 of the paper beside the measured velocity jumps, normalised as in
  docs/model.md: ``|Δθ'| / (β Ω) · |Φ|`` against ``τ``;
- ``report.md``: the bags, a "Partial recording" section if a bag misses part of its run,
  the metrics table (one column per bag) and the plots inline.

A bag recorded from mid-run, or whose topics start late or have gaps
(:func:`beatup_control.tools.bagcheck.check_bag`), is reported as such: the section names the
topic, where it starts and the picks concerned; every figure of the table is computed over
the complete picks only (the per-pick plot leaves the others out), the "after pick 10" and
growth windows keep counting picks from the run's start, and the starting-mark goal is not
assessed (``n/a``) unless the run's first ``skip`` picks are whole in the bag. The same
findings are printed as warnings (:attr:`ReportResult.warnings`).

:func:`write_report` does all of it and returns a :class:`ReportResult` with the table as
data, so that ``beatup_demo`` prints the very numbers of the report.

The physical parameters the plots need (torque limit, β, l, a, fell position) are taken, in
this order, from the call (CLI options), from the bag's ``/diagnostics`` KeyValues of the same
name, or from the defaults of :class:`beatup_sim.model.BeaterParams`; the report says which.
matplotlib (Agg) is imported only when plotting.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import dataclasses
import math
from pathlib import Path
import sys

import numpy as np

from beatup_control.metrics import (
    GOALS,
    PickMetrics,
    Summary,
    goals,
    mask_picks,
    pick_metrics,
    summarize,
)
from beatup_control.offline import ROWS, format_value
from beatup_control.params import ProfileParams
from beatup_control.tools.bagcheck import TOLERANCE, Coverage, check_bag, matched, pick_ranges
from beatup_control.tools.bagdata import BagData, read_bags
from beatup_sim import paper
from beatup_sim.model import BeaterParams

__all__ = [
    'MetricRow', 'MetricsTable', 'ReportResult', 'PhysicalValues', 'physical_values',
    'bag_metrics', 'bag_summary', 'format_value', 'metrics_table', 'normalised_jumps',
    'write_report', 'main', 'STARTING_MARK_GOAL',
]

#: The physical values the report needs, by their BeaterParams / KeyValue name.
PHYSICAL_KEYS = ('torque_limit', 'max_displacement', 'beater_length', 'shed_angle',
                 'fell_position')
PLOTS = {
    'tracking': 'Beater position and velocity against the reference',
    'impact_zoom': 'One impact, bag against bag',
    'per_pick': 'Impact velocity and post-impact peak, pick by pick',
    'torque': 'Torque against its limit',
    'fig3': "Fig. 3 of the paper beside the measured velocity jumps",
}


# -- the parameters --------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class PhysicalValues:
    """The beater values a report uses, and where each came from."""

    torque_limit: float
    max_displacement: float
    beater_length: float
    shed_angle: float
    fell_position: float
    source: dict[str, str]
    """Per key: ``'option'``, ``'diagnostics'`` or ``'default'``."""

    @property
    def phi(self) -> float:
        """``|Φ| = 0.15 β / (l² a)`` of Eq. 13."""
        return abs(paper.phi(self.max_displacement, self.beater_length, self.shed_angle))


def physical_values(data: BagData, overrides: dict[str, float] | None = None
                    ) -> PhysicalValues:
    """Return the values of :data:`PHYSICAL_KEYS` for ``data``: option, diagnostics, default."""
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    defaults = BeaterParams()
    values, source = {}, {}
    for key in PHYSICAL_KEYS:
        if key in overrides:
            values[key], source[key] = float(overrides[key]), 'option'
        elif (found := data.diagnostic_float(key)) is not None:
            values[key], source[key] = found, 'diagnostics'
        else:
            values[key], source[key] = float(getattr(defaults, key)), 'default'
    return PhysicalValues(**values, source=source)


# -- metrics ---------------------------------------------------------------------------


def bag_metrics(data: BagData, settle_fraction: float = 0.05,
                torque_limit: float = math.inf) -> PickMetrics:
    """Per-pick metrics of one bag (:func:`beatup_control.metrics.pick_metrics`).

    The inputs are those of the offline loop (:class:`beatup_control.offline.Run`), so a
    lockstep bag and the offline run give the same numbers: the ``joint_states`` samples,
    the nominal reference (``points[1]`` of ``beater/reference``, matched to the state it
    answers by stamp), the torque *applied* over each period (``joint_states`` effort), the
    shaft angle and the impact records. A period whose applied torque is at ``torque_limit``
    is saturated; the unsaturated demand is not in a bag.
    """
    js, ref = data.joint_states, data.reference
    return pick_metrics(js.t, js.theta, js.omega, _on(js.t, ref.t, ref.nominal_position),
                        _on(js.t, ref.t, ref.nominal_velocity), js.effort, js.shaft_angle,
                        data.impacts, settle_fraction, torque_limit=torque_limit)


def bag_summary(data: BagData, metrics: PickMetrics, skip: int = 10,
                complete: np.ndarray | None = None) -> Summary:
    """Return the :class:`Summary` of one bag, over its ``complete`` picks (default all).

    The set velocity is the controller's ``beat_up_velocity`` on /diagnostics (else the
    default); the run started from rest when the first state's shaft speed is zero.
    """
    v_set = data.diagnostic_float('beat_up_velocity [rad/s]')
    if v_set is None:
        v_set = ProfileParams().beat_up_velocity
    speed = data.joint_states.shaft_speed
    return summarize(metrics, skip=skip, set_velocity=v_set,
                     from_rest=bool(speed.size and speed[0] == 0.0), complete=complete)


def _on(t: np.ndarray, t_src: np.ndarray, values: np.ndarray) -> np.ndarray:
    """``values`` (stamped ``t_src``) at the stamps ``t``: same stamp (within 1 µs), else NaN."""
    out = np.full(len(t), np.nan)
    if len(t_src) == 0 or len(t) == 0:
        return out
    vs = np.asarray(values)[np.argsort(t_src, kind='stable')]
    hit, idx = matched(t, t_src)
    out[hit] = vs[idx[hit]]
    return out


#: The goal a bag without the run's first picks cannot be checked against.
STARTING_MARK_GOAL = next(g for g in GOALS if g.startswith('no starting mark'))


def _from_run_start(pm: PickMetrics, complete: np.ndarray) -> tuple[PickMetrics, np.ndarray]:
    """Prepend picks ``0 .. pm.pick[0] - 1`` (not in the bag: NaN, incomplete).

    :func:`~beatup_control.metrics.summarize` counts its windows ("after pick 10", picks
    11-110) in entries from the first, so a bag recorded from mid-run is aligned on the run.
    """
    lead = int(pm.pick[0]) if len(pm) else 0
    if lead <= 0:
        return pm, complete
    pad = {name: np.full(lead, np.nan) for name in PickMetrics._fields}
    pad['pick'] = np.arange(lead, dtype=pm.pick.dtype)
    pad['impacts'] = np.zeros(lead, dtype=pm.impacts.dtype)
    pad['secondary_impacts'] = np.zeros(lead, dtype=pm.secondary_impacts.dtype)
    pad['saturated_periods'] = np.zeros(lead, dtype=pm.saturated_periods.dtype)
    pad['samples'] = np.zeros(lead, dtype=pm.samples.dtype)
    aligned = PickMetrics(*(np.concatenate([pad[name], getattr(pm, name)])
                            for name in PickMetrics._fields))
    return aligned, np.concatenate([np.zeros(lead, dtype=bool), complete])


@dataclasses.dataclass(frozen=True)
class MetricRow:
    """One metric of the summary, one value per bag (in the unit of the row)."""

    label: str
    unit: str
    spec: str
    """Format spec of the values (``'.4f'``)."""
    values: tuple[float, ...]

    def cells(self) -> list[str]:
        """Return the values as the report prints them."""
        return [format_value(v, self.spec) for v in self.values]


@dataclasses.dataclass(frozen=True)
class MetricsTable:
    """The side-by-side metrics table: one row per metric, one column per bag.

    The rows are those of ``beatup_offline`` (:data:`beatup_control.offline.ROWS`), then the
    goals (:data:`beatup_control.metrics.GOALS`) checked against each bag's torque
    limit.
    """

    labels: tuple[str, ...]
    rows: tuple[MetricRow, ...]
    goals: tuple[tuple[str, tuple[bool | None, ...]], ...]
    """``(goal, met per bag)`` for each goal; None: not assessed (a partial bag)."""

    def value(self, metric: str, label: str) -> float:
        """Return the value of row ``metric`` (its label) for the bag labelled ``label``."""
        column = self.labels.index(label)
        for row in self.rows:
            if row.label == metric:
                return row.values[column]
        raise KeyError(metric)

    def _cells(self) -> list[list[str]]:
        cells = [[r.label, r.unit, *r.cells()] for r in self.rows]
        cells += [[f'goal: {g}', '',
                   *('n/a' if ok is None else 'yes' if ok else 'no' for ok in met)]
                  for g, met in self.goals]
        return cells

    def to_markdown(self) -> str:
        """Return the table in Markdown."""
        lines = ['| metric | unit | ' + ' | '.join(self.labels) + ' |',
                 '|---|---|' + '---:|' * len(self.labels)]
        lines += ['| ' + ' | '.join(row) + ' |' for row in self._cells()]
        return '\n'.join(lines)

    def to_text(self) -> str:
        """Return the table as aligned plain text, for a terminal."""
        cells = [['metric', 'unit', *self.labels], *self._cells()]
        widths = [max(len(row[i]) for row in cells) for i in range(len(cells[0]))]
        lines = []
        for n, row in enumerate(cells):
            left = [row[0].ljust(widths[0]), row[1].ljust(widths[1])]
            right = [c.rjust(w) for c, w in zip(row[2:], widths[2:])]
            lines.append('  '.join(left + right).rstrip())
            if n == 0:
                lines.append('  '.join('-' * w for w in widths))
        return '\n'.join(lines)


def metrics_table(summaries: Sequence[Summary], labels: Sequence[str],
                  torque_limits: Sequence[float],
                  unassessed: Sequence[Sequence[str]] | None = None) -> MetricsTable:
    """Build the table from one :class:`~beatup_control.metrics.Summary` per bag.

    ``unassessed`` names, per bag, the goals its bag cannot tell (shown ``n/a``).
    """
    rows = tuple(MetricRow(label, unit, spec, tuple(get(s) for s in summaries))
                 for label, unit, get, spec in ROWS)
    checks = [goals(s, limit) for s, limit in zip(summaries, torque_limits)]
    skipped = [set(u) for u in unassessed] if unassessed is not None else [set()] * len(checks)
    met = tuple((g, tuple(None if g in skip else bool(c[g])
                          for c, skip in zip(checks, skipped))) for g in GOALS)
    return MetricsTable(tuple(labels), rows, met)


# -- the measured velocity jumps -------------------------------------------------------


def normalised_jumps(data: BagData, values: PhysicalValues) -> tuple[np.ndarray, np.ndarray]:
    """``(τ, |Δθ'| / (β Ω) · |Φ|)`` of every impact of the bag (docs/model.md, Eq. 13).

    Ω is the main-shaft speed of ``joint_states`` at the impact (interpolated). With the
    paper's law and an impact that reverses the beater, the value equals ``g(τ)`` of Fig. 3;
    an impact clipped to a plastic one (docs/model.md, reading 5: the beater arrived faster
    than the paper's jump, and loses all its approach velocity) lies above the curve.
    """
    if not data.impacts:
        return np.zeros(0), np.zeros(0)
    imp = np.array([(r.time, r.tau, r.velocity_after - r.velocity_before)
                    for r in data.impacts], dtype=float)
    js = data.joint_states
    if len(js.t):
        omega = np.interp(imp[:, 0], js.t, js.shaft_speed)
    else:
        omega = np.full(len(imp), np.nan)
    y = np.abs(imp[:, 2]) / (values.max_displacement * omega) * values.phi
    return imp[:, 1], y


# -- plots -----------------------------------------------------------------------------


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _window_last_picks(data: BagData, picks: int) -> tuple[float, float] | None:
    js = data.joint_states
    if len(js.t) == 0:
        return None
    pick = js.pick
    last = int(np.nanmax(pick)) if np.isfinite(pick).any() else 0
    first_full = max(int(np.nanmin(pick)), last - picks)
    sel = (pick >= first_full) & (pick < last) if last > first_full else np.isfinite(js.t)
    if not sel.any():
        return float(js.t[0]), float(js.t[-1])
    return float(js.t[sel][0]), float(js.t[sel][-1])


def _plot_tracking(datas, labels, values, picks, path: Path) -> None:
    plt = _pyplot()
    n = len(datas)
    fig, axes = plt.subplots(2, n, figsize=(6.5 * n, 6), dpi=110, sharex='col',
                             squeeze=False)
    for col, (data, label, val) in enumerate(zip(datas, labels, values)):
        js, ref = data.joint_states, data.reference
        window = _window_last_picks(data, picks)
        ax_p, ax_v = axes[0, col], axes[1, col]
        if window is not None:
            a, b = window
            s = (js.t >= a) & (js.t <= b)
            r = (ref.t >= a) & (ref.t <= b)
            ax_p.plot(js.t[s], js.theta[s], label=r'$\theta$ measured')
            ax_p.plot(ref.t[r], ref.position[r], '--', label='reference (tracked)')
            ax_p.plot(ref.t[r], ref.nominal_position[r], ':', label='nominal DRRD')
            ax_p.axhline(val.fell_position, color='k', lw=0.8, alpha=0.5, label='fell')
            ax_v.plot(js.t[s], js.omega[s], label=r"$\theta'$ measured")
            ax_v.plot(ref.t[r], ref.velocity[r], '--', label='reference (tracked)')
            ax_v.plot(ref.t[r], ref.nominal_velocity[r], ':', label='nominal DRRD')
            for rec in data.impacts:
                if a <= rec.time <= b:
                    for ax in (ax_p, ax_v):
                        ax.axvline(rec.time, color='r', lw=0.6, alpha=0.4)
        ax_p.set_title(f'{label}: last {picks} picks (red: impacts)')
        ax_p.set_ylabel('position [rad]')
        ax_v.set_ylabel('velocity [rad/s]')
        ax_v.set_xlabel('time [s]')
        for ax in (ax_p, ax_v):
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, loc='best')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _zoom_pick(datas, pick: int | None) -> int | None:
    """Return the pick to zoom on: ``pick``, else the last pick with an impact in all bags."""
    if pick is not None:
        return pick
    common = None
    for data in datas:
        picks = {rec.pick for rec in data.impacts}
        common = picks if common is None else common & picks
    return max(common) if common else None


def _plot_impact_zoom(datas, labels, values, pick, path: Path,
                      before: float = 0.02, after: float = 0.15) -> int | None:
    plt = _pyplot()
    fig, (ax_p, ax_v, ax_u) = plt.subplots(3, 1, figsize=(7.5, 7.5), dpi=110, sharex=True)
    chosen = _zoom_pick(datas, pick)
    for data, label in zip(datas, labels):
        hits = [r for r in data.impacts if r.pick == chosen]
        if not hits:
            continue
        t0 = hits[0].time
        js, cmd = data.joint_states, data.commands
        s = (js.t >= t0 - before) & (js.t <= t0 + after)
        c = (cmd.t >= t0 - before) & (cmd.t <= t0 + after)
        (line,) = ax_p.plot(js.t[s] - t0, js.theta[s], label=label)
        ax_v.plot(js.t[s] - t0, js.omega[s], color=line.get_color(), label=label)
        ax_u.step(cmd.t[c] - t0, cmd.torque[c], where='post', color=line.get_color(),
                  label=f'{label} (commanded)')
        for r in hits:
            ax_v.plot([r.time - t0] * 2, [r.velocity_before, r.velocity_after], 'o-',
                      color=line.get_color(), ms=3, lw=0.8)
    ax_p.axhline(values[0].fell_position, color='k', lw=0.8, alpha=0.5, label='fell')
    ax_p.set_title(f'Impact of pick {chosen}' if chosen is not None else 'No common impact')
    ax_p.set_ylabel('position [rad]')
    ax_v.set_ylabel('velocity [rad/s]')
    ax_u.set_ylabel('torque [N·m]')
    ax_u.set_xlabel('time from the impact [s]')
    for ax in (ax_p, ax_v, ax_u):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc='best')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return chosen


def _plot_per_pick(per_picks, labels, path: Path) -> None:
    plt = _pyplot()
    fig, (ax_i, ax_p) = plt.subplots(2, 1, figsize=(7.5, 6), dpi=110, sharex=True)
    for pm, label in zip(per_picks, labels):
        ax_i.plot(pm.pick, pm.impact_velocity, '.-', label=label)
        ax_p.plot(pm.pick, pm.peak_error, '.-', label=label)
    ax_i.set_ylabel('impact velocity [rad/s]')
    ax_i.set_title('Per pick over the whole run: does it grow?')
    ax_p.set_ylabel('post-impact peak\nvelocity error [rad/s]')
    ax_p.set_xlabel('pick')
    ax_p.xaxis.get_major_locator().set_params(integer=True)
    for ax in (ax_i, ax_p):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_torque(datas, labels, values, path: Path) -> None:
    plt = _pyplot()
    n = len(datas)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.8 * n + 0.6), dpi=110, sharex=True,
                             squeeze=False)
    for ax, data, label, val in zip(axes[:, 0], datas, labels, values):
        js, cmd = data.joint_states, data.commands
        ax.plot(cmd.t, cmd.torque, lw=0.7, label='commanded (joint_commands)')
        ax.plot(js.t, js.effort, lw=0.7, alpha=0.8, label='applied (joint_states effort)')
        limit = val.torque_limit
        for sign in (1, -1):
            ax.axhline(sign * limit, color='r', ls='--', lw=0.9,
                       label=f'limit ±{limit:g} N·m ({val.source["torque_limit"]})'
                       if sign > 0 else None)
        ax.set_title(label)
        ax.set_ylabel('torque [N·m]')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc='upper right')
    axes[-1, 0].set_xlabel('time [s]')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _plot_fig3(datas, labels, values, path: Path) -> None:
    plt = _pyplot()
    tau = np.linspace(0.0, 1.0, 201)
    fig, (ax_a, ax_b) = plt.subplots(1, 2, figsize=(12, 4.5), dpi=110, sharey=True)
    for ax, color in ((ax_a, 'C0'), (ax_b, 'k')):
        ax.plot(tau, paper.velocity_law(tau), color=color,
                label=r'Eq. 13: $1 + 3\tau^2 + 2\tau^3 + 4\tau^4$')
        ax.set_xlabel(r'beater displacement $\tau = \theta/\beta$')
        ax.grid(True, alpha=0.3)
    ax_a.plot(paper.TABLE1_TAU, paper.TABLE1_VELOCITY, 'o', color='C1',
              label='Table 1 (as printed)')
    ax_a.set_ylabel(r'velocity $\Delta\tau\,|\Phi|$')
    ax_a.set_title('Fig. 3 of the paper')
    for data, label, val in zip(datas, labels, values):
        x, y = normalised_jumps(data, val)
        plastic = np.array([r.velocity_after == 0.0 for r in data.impacts], dtype=bool)
        off = np.abs(y[~plastic] - paper.velocity_law(x[~plastic]))
        worst = f', max |off the curve| {np.max(off):.2g}' if off.size else ''
        (pts,) = ax_b.plot(x[~plastic], y[~plastic], 'o', ms=4, alpha=0.6,
                           label=f'{label} ({int((~plastic).sum())} impacts{worst})')
        if plastic.any():
            ax_b.plot(x[plastic], y[plastic], 'x', ms=5, color=pts.get_color(),
                      label=f'{label}: clipped to plastic ({int(plastic.sum())})')
    ax_b.set_title(r"Measured: $|\Delta\theta'| / (\beta\,\Omega) \cdot |\Phi|$ at each impact")
    for ax in (ax_a, ax_b):
        ax.legend(fontsize=8, loc='upper left')
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# -- the report ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ReportResult:
    """What :func:`write_report` wrote, and the numbers in it."""

    out_dir: Path
    report: Path
    """``report.md``."""
    plots: dict[str, Path]
    """Plot name (:data:`PLOTS`) -> PNG path."""
    table: MetricsTable
    """The metrics table of the report, as data."""
    labels: tuple[str, ...]
    data: tuple[BagData, ...]
    per_pick: tuple[PickMetrics, ...]
    """Per bag, the per-pick metrics (:func:`beatup_control.metrics.pick_metrics`), with the
    picks a partial bag does not hold whole blanked (:func:`beatup_control.metrics.mask_picks`).
    """
    summaries: tuple[Summary, ...]
    """Per bag, their summary (:func:`beatup_control.metrics.summarize`) over the complete
    picks."""
    values: tuple[PhysicalValues, ...]
    zoom_pick: int | None
    coverage: tuple[Coverage, ...] = ()
    """Per bag, what it misses of its run (:func:`beatup_control.tools.bagcheck.check_bag`)."""
    warnings: tuple[str, ...] = ()
    """One line per partial bag, as printed."""


def write_report(bags: Sequence[Path | str | BagData], out_dir: Path | str,
                 labels: Sequence[str] | None = None, *, torque_limit: float | None = None,
                 max_displacement: float | None = None, beater_length: float | None = None,
                 shed_angle: float | None = None, fell_position: float | None = None,
                 picks_shown: int = 3, zoom_pick: int | None = None, skip: int = 10,
                 title: str = 'beatup report', jobs: int | None = None,
                 tolerance: float = TOLERANCE) -> ReportResult:
    """Read ``bags``, write the plots and ``report.md`` into ``out_dir``.

    Parameters
    ----------
    bags : sequence of Path or BagData
        Bag folders (or bags already read); the first is the one under study, the second
        its comparison in the impact zoom.
    out_dir : Path
        Folder to write into (created if needed).
    labels : sequence of str, optional
        One label per bag; default the bag folder names.
    torque_limit, max_displacement, beater_length, shed_angle, fell_position : float
        Override the value found in the bag's ``/diagnostics`` (or the BeaterParams default).
    picks_shown : int
        Number of picks in the tracking plot (the last complete ones).
    zoom_pick : int, optional
        The pick of the impact zoom; default the last pick with an impact in every bag.
    skip : int
        Start-up picks left out of the "after skip" figures (``summarize(skip=...)``).
    title : str
        Heading of ``report.md``.
    jobs : int, optional
        Processes reading the bags (:func:`beatup_control.tools.bagdata.read_bags`; default:
        parallel for large bags).
    tolerance : float
        Stretches of missing messages up to this long [s] are not a partial recording
        (:func:`beatup_control.tools.bagcheck.check_bag`).

    Returns
    -------
    ReportResult
        Paths written and the numbers of the table.

    """
    if not bags:
        raise ValueError('write_report needs at least one bag')
    to_read = [b for b in bags if not isinstance(b, BagData)]
    read = iter(read_bags(to_read, jobs=jobs))
    datas = tuple(b if isinstance(b, BagData) else next(read) for b in bags)
    labels = tuple(labels) if labels is not None else tuple(d.label for d in datas)
    if len(labels) != len(datas):
        raise ValueError(f'{len(labels)} labels for {len(datas)} bags')
    if len(set(labels)) != len(labels):
        raise ValueError(f'labels must differ, got {list(labels)}')
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    overrides = {'torque_limit': torque_limit, 'max_displacement': max_displacement,
                 'beater_length': beater_length, 'shed_angle': shed_angle,
                 'fell_position': fell_position}
    values = tuple(physical_values(d, overrides) for d in datas)
    raw = tuple(bag_metrics(d, torque_limit=v.torque_limit) for d, v in zip(datas, values))
    coverage = tuple(check_bag(d, pm.pick, tolerance) for d, pm in zip(datas, raw))
    per_pick = tuple(mask_picks(pm, c.complete) for pm, c in zip(raw, coverage))
    summaries, unassessed = [], []
    for d, pm, c in zip(datas, raw, coverage):
        aligned, complete = _from_run_start(pm, c.complete)
        summaries.append(bag_summary(d, aligned, skip, complete))
        start_whole = len(aligned) > 0 and bool(complete[:skip].all())
        unassessed.append(GOALS if not complete.any() and c.partial
                          else () if start_whole else (STARTING_MARK_GOAL,))
    summaries = tuple(summaries)
    table = metrics_table(summaries, labels, [v.torque_limit for v in values], unassessed)
    warnings = tuple(_warning(label, c) for label, c in zip(labels, coverage) if c.partial)

    plots = {name: out_dir / f'{name}.png' for name in PLOTS}
    _plot_tracking(datas, labels, values, picks_shown, plots['tracking'])
    chosen = _plot_impact_zoom(datas, labels, values, zoom_pick, plots['impact_zoom'])
    _plot_per_pick(per_pick, labels, plots['per_pick'])
    _plot_torque(datas, labels, values, plots['torque'])
    _plot_fig3(datas, labels, values, plots['fig3'])

    report = out_dir / 'report.md'
    partial = _partial_section(datas, labels, coverage, unassessed, skip)
    report.write_text(_markdown(title, datas, labels, values, table, plots, out_dir, chosen,
                                partial))
    return ReportResult(out_dir=out_dir, report=report, plots=plots, table=table,
                        labels=labels, data=datas, per_pick=per_pick, summaries=summaries,
                        values=values, zoom_pick=chosen, coverage=coverage,
                        warnings=warnings)


def _warning(label: str, coverage: Coverage) -> str:
    left = coverage.incomplete_picks
    out = (f'WARNING: {label}: partial recording: ' + '; '.join(coverage.lines()))
    if left:
        out += f'. Picks {pick_ranges(left)} left out of the metrics'
    return out + ' (report.md, "Partial recording")'


def _partial_section(datas, labels, coverage, unassessed, skip) -> list[str]:
    """Return the "Partial recording" section of report.md (no lines for complete bags)."""
    if not any(c.partial for c in coverage):
        return []
    lines = ['## Partial recording', '',
             'These bags miss part of their run (times from the bag\'s first state; stretches '
             f'of missing messages up to {coverage[0].tolerance * 1e3:g} ms are not counted). '
             'Every figure of the metrics table is computed over the complete picks only, the '
             '"after pick 10" and growth windows counting picks from the run\'s start; the '
             'per-pick plot leaves the other picks out.', '']
    for data, label, c, skipped in zip(datas, labels, coverage, unassessed):
        if not c.partial:
            continue
        lines.append(f'**{label}** (`{data.path}`):')
        lines.append('')
        lines += [f'- {line}.' for line in c.lines()]
        left = c.incomplete_picks
        kept = [int(p) for p in c.picks[c.complete]]
        if left:
            lines.append(f'- Left out of the metrics: {len(left)} of {len(c.picks)} picks '
                         f'({pick_ranges(left)}); the figures are those of picks '
                         f'{pick_ranges(kept) or "none"}.')
        if set(skipped) == set(GOALS):
            lines.append('- No complete pick: no goal is assessed (n/a).')
        elif skipped:
            lines.append(f'- Starting mark: the run\'s first {skip} picks are not whole in the '
                         'bag, so its starting mark cannot be told. The row gives the largest '
                         'deviation over the complete picks only; the goal is not assessed '
                         '(n/a).')
        lines.append('')
    return lines


def _markdown(title, datas, labels, values, table, plots, out_dir, zoom, partial) -> str:
    lines = [f'# {title}', '', '## Bags', '',
             '| label | bag | namespace | duration [s] | picks | impacts | messages |',
             '|---|---|---|---:|---:|---:|---:|']
    for data, label in zip(datas, labels):
        t = data.joint_states.t
        duration = float(t[-1] - t[0]) if len(t) else 0.0
        picks = data.joint_states.pick
        n_picks = int(np.nanmax(picks) - np.nanmin(picks) + 1) if len(picks) else 0
        messages = sum(s.count for s in data.topics.values())
        lines.append(f'| {label} | `{data.path}` | `{data.namespace or "/"}` | '
                     f'{duration:.3f} | {n_picks} | {len(data.impacts)} | {messages} |')
    lines += ['', *partial] if partial else ['']
    lines += ['## Metrics', '', table.to_markdown(), '',
              'Per-pick metrics from `beatup_control.metrics` (the definitions are in its '
              'docstring), against the nominal DRRD reference (`points[1]` of '
              '`beater/reference`), with the applied torque (`joint_states` effort).', '',
              '## Values used', '',
              '| value | ' + ' | '.join(labels) + ' |', '|---|' + '---:|' * len(labels)]
    for key in PHYSICAL_KEYS:
        cells = [f'{getattr(v, key):g} ({v.source[key]})' for v in values]
        lines.append(f'| {key} | ' + ' | '.join(cells) + ' |')
    lines += ['', '## Plots', '']
    for name, caption in PLOTS.items():
        if name == 'impact_zoom' and zoom is not None:
            caption = f'{caption} (pick {zoom})'
        rel = plots[name].relative_to(out_dir)
        lines += [f'### {caption}', '', f'![{caption}]({rel.as_posix()})', '']
    return '\n'.join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``beatup_report``."""
    parser = argparse.ArgumentParser(
        prog='beatup_report',
        description='Plots and a metrics table (report.md) from beatup bags. The first bag '
                    'is the one under study, the second its comparison (e.g. closed loop, '
                    'then the feedforward-only baseline).')
    parser.add_argument('bags', nargs='+', type=Path, help='bag folders (metadata.yaml)')
    parser.add_argument('-o', '--output', type=Path, required=True, help='output folder')
    parser.add_argument('--label', action='append', default=None,
                        help='label of each bag, in order (default: the folder names)')
    parser.add_argument('--picks', type=int, default=3,
                        help='picks shown in the tracking plot (default 3)')
    parser.add_argument('--zoom-pick', type=int, default=None,
                        help='pick of the impact zoom (default: last impact in every bag)')
    for key in PHYSICAL_KEYS:
        unit = 'N*m' if key == 'torque_limit' else 'm' if key == 'beater_length' else 'rad'
        parser.add_argument('--' + key.replace('_', '-'), type=float, default=None,
                            metavar=unit.upper().replace('*', ''),
                            help=f'{key} [{unit}] (default: from /diagnostics, else the '
                                 f'BeaterParams default {getattr(BeaterParams(), key):g})')
    parser.add_argument('--tolerance', type=float, default=TOLERANCE, metavar='S',
                        help='longest stretch of missing messages [s] not reported as a '
                             'partial recording (default %(default)g)')
    args, _ros_args = parser.parse_known_args(argv)
    for bag in args.bags:
        if not (bag / 'metadata.yaml').is_file():
            parser.error(f'{bag} is not a rosbag2 bag folder (no metadata.yaml)')
    result = write_report(
        args.bags, args.output, args.label, picks_shown=args.picks, zoom_pick=args.zoom_pick,
        tolerance=args.tolerance, **{key: getattr(args, key) for key in PHYSICAL_KEYS})
    for line in result.warnings:
        print(line, file=sys.stderr)
    print(result.table.to_text())
    print(f'Report written to {result.report}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
