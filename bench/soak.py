"""Soak: 50,000 picks in lockstep; per-pick metrics, memory and counters must not drift.

``loom_sim`` (``mode:=lockstep``) and ``beatup_controller`` (closed loop,
``use_sim_time:=true``) run as **two processes** over DDS on a fresh domain, as a deployment
runs them, so that each node's resident memory is measured on its own. Each process is this
script in a child role that builds the node class of the executable and spins it the way
``beatup_common.ros.executors.run_node`` does (one EventsExecutor, ``gc.freeze()``); the node code
is unchanged, the child only adds what the soak reads:

- ``--child loom``: holds the loom (``LoomSimNode.hold``) on the first period of pick
  ``--picks``, so the run ends on an exact pick and the graph falls quiet; writes the loom's
  counters to a status file once a second and a final one after the hold;
- ``--child controller``: a subclass whose ``diagnostics()`` (the 1 Hz diagnostics tick) also
  streams the per-pick metrics the node has just computed online (``PickLog`` ->
  ``metrics.pick_metrics``, every pick, ``node.last_metrics``) to a CSV file, and writes its
  counters to a status file; a final flush when it is stopped.

The parent (no ROS in it) samples the RSS and CPU of both processes every 2 s
(``benchlib.Sampler``), follows the CSV and keeps bounded online statistics per metric (the
first ``--window`` picks after ``--skip``, the last ``--window`` picks, and a running linear
regression on the pick number), prints progress on stderr and rewrites the JSON result every
``--report-every`` s, so an interrupted run still reports. At the end it compares the
counters of the two nodes (read from the nodes themselves once the graph is quiet), writes
``bench/results/soak.json``, gzips the per-pick CSV, draws ``docs/img/soak.png`` and prints
the markdown tables (``--markdown`` prints them again from the JSON).

    .venv/bin/python bench/soak.py [--picks 50000] [--ppm 600]
    nohup .venv/bin/python bench/soak.py > bench/results/soak.md 2> bench/results/soak.log &
    .venv/bin/python bench/soak.py --markdown       # the tables of docs/performance.md
    .venv/bin/python bench/soak.py --plot-only      # redraw the plot from JSON + CSV
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import math
import os
from pathlib import Path
import shutil
import signal
import sys
import tempfile
import threading
import time
from typing import Any

from benchlib import (
    CONTROLLER_MODULE,
    REPO,
    SIM_MODULE,
    Processes,
    Sampler,
    log,
    machine,
    node_command,
    random_domain,
    ros_env,
    shown,
)
import numpy as np

RESULTS = REPO / 'bench' / 'results'
#: Per-pick fields streamed by the controller child (``beatup_control.metrics.PickMetrics``).
FIELDS = ('pick', 'start', 'period', 'impacts', 'impact_velocity', 'jump', 'peak_error',
          'settling_time', 'secondary_impacts', 'tracking_rms', 'torque_peak')
#: Metrics reported: field -> (label, unit, scale from the SI value to the unit).
METRICS = {
    'impact_velocity': ('impact velocity', 'rad/s', 1.0),
    'peak_error': ('peak post-impact velocity error', 'rad/s', 1.0),
    'settling_time': ('settling time (5 % of the jump)', 'ms', 1e3),
    'tracking_rms': ('tracking RMS error vs nominal', 'mrad', 1e3),
    'torque_peak': ('torque peak', 'N*m', 1.0),
    'secondary_impacts': ('secondary impacts per pick', '', 1.0),
    'period': ('pick duration', 'ms', 1e3),
}
#: A metric grows when its last/first window ratio or its trend's end/start ratio exceeds this
#: (the growth goal of the README: ratio <= 1.05).
GROWTH_LIMIT = 1.05
#: "No memory growth beyond a few MB": the bound used here [MiB].
MEMORY_LIMIT_MIB = 5.0
MIB = 2.0 ** 20
STATUS_EVERY = 1.0  # s, children's status files
DRAIN = 1.0  # s the held loom keeps receiving before its final counters


# -- children ------------------------------------------------------------------------------

def _write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` atomically (a reader never sees half a file)."""
    tmp = path.with_name(path.name + '.tmp')
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def _child_context(ros_args: list[str]) -> tuple[threading.Event, Any]:
    """rclpy.init without rclpy's signal handler; SIGINT/SIGTERM set the returned Event."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    return stop, rclpy


def _finish(node: Any, rclpy: Any) -> None:
    """End as run_node does: destroy, shut down, let gc free the frozen objects."""
    import gc

    if node is not None:
        node.destroy_node()
    rclpy.try_shutdown()
    gc.unfreeze()
    gc.collect()


def loom_counters(sim: Any) -> dict[str, Any]:
    """Return the loom's counters (public attributes of LoomSimNode)."""
    return {'step': sim.step_index, 'pick': sim.model.shaft.pick,
            'impacts': sim.model.impact_count, 'impacts_published': sim.impacts_published,
            'commands_accepted': sim.commands_accepted,
            'commands_clamped': sim.commands_clamped,
            'rejections': sim.rejections.as_dict(), 'rejections_total': sim.rejections.total,
            'overruns': sim.overruns, 'skipped_periods': sim.skipped_periods,
            'watchdog_trips': sim.watchdog.trips}


def run_loom_child(status: Path, hold_at: int, ros_args: list[str]) -> int:
    """``loom_sim`` as run_node spins it, held on the first period of pick ``hold_at``."""
    import gc

    stop, rclpy = _child_context(ros_args)
    from beatup_common.ros.executors import make_executor
    from beatup_sim.ros.node import LoomSimNode

    parent = os.getppid()
    sim = None
    try:
        executor = make_executor()
        sim = LoomSimNode()
        executor.add_node(sim)
        gc.freeze()
        model = sim.model
        held_at = None
        final = False
        next_status = 0.0
        while not stop.is_set():
            executor.spin_once(timeout_sec=0.1)
            if held_at is None and model.shaft.pick >= hold_at:
                sim.hold()
                held_at = time.monotonic()
            now = time.monotonic()
            if now >= next_status:
                next_status = now + STATUS_EVERY
                if os.getppid() != parent:
                    break  # the soak ended without stopping us
                if not final:
                    final = held_at is not None and now > held_at + DRAIN
                    _write_json(status, {'t': now, 'final': final,
                                         'held': held_at is not None, 'held_t': held_at,
                                         **loom_counters(sim)})
        if not final:
            _write_json(status, {'t': time.monotonic(), 'final': True,
                                 'held': held_at is not None, 'held_t': held_at,
                                 **loom_counters(sim)})
    finally:
        _finish(sim, rclpy)
    return 0


def controller_counters(node: Any) -> dict[str, Any]:
    """Return the controller's counters (public attributes of BeatupControllerNode)."""
    ctl = node.controller
    return {'commands_published': node.commands_published,
            'impacts_received': node.impacts_received, 'stale_states': node.stale_states,
            'resent_states': node.resent_states, 'missed_periods': node.missed_periods,
            'rejections': node.rejections.as_dict(), 'rejections_total': node.rejections.total,
            'controller': dict(ctl.counters) if ctl is not None else {},
            'lifecycle': node.lifecycle_state,
            # newer counters (None on a node without them)
            'resyncs': getattr(node, 'resyncs', None),
            'stale_events': getattr(node, 'stale_events', None)}


class PickSink:
    """Appends per-pick metrics to a CSV file (one row a pick, :data:`FIELDS`), flushed."""

    def __init__(self, path: Path) -> None:
        self._file = open(path, 'w', encoding='ascii')  # closed by close()
        self._file.write(','.join(FIELDS) + '\n')
        self._file.flush()
        self.picks = 0
        self.last_pick = -1

    def write(self, metrics: Any) -> None:
        """Append the rows of a ``PickMetrics`` (exact: Python's float repr)."""
        columns = [getattr(metrics, name).tolist() for name in FIELDS]
        self._file.write(''.join(','.join(map(repr, row)) + '\n' for row in zip(*columns)))
        self._file.flush()
        self.picks += len(metrics)
        self.last_pick = int(metrics.pick[-1])

    def close(self) -> None:
        """Close the file."""
        self._file.close()


def soak_controller_class() -> type:
    """Return the controller node subclass of the soak (imports rclpy when called)."""
    from beatup_control.ros.node import BeatupControllerNode

    class SoakController(BeatupControllerNode):
        """BeatupControllerNode whose diagnostics tick also streams its per-pick metrics."""

        def __init__(self, sink: PickSink, status: Path, **kwargs: Any) -> None:
            self.soak_sink, self.soak_status = sink, status
            self.soak_streamed: Any = None
            self.soak_parent = os.getppid()
            self.soak_orphaned = False
            super().__init__(**kwargs)

        def diagnostics(self) -> Any:
            """Return the node's diagnostics; stream the picks it completed, write counters."""
            status = super().diagnostics()
            self.soak_flush(final=False)
            return status

        def soak_flush(self, final: bool) -> None:
            """Stream picks not streamed yet (``last_metrics`` is replaced at each tick)."""
            m = self.last_metrics
            if m is not None and m is not self.soak_streamed and len(m):
                self.soak_streamed = m
                self.soak_sink.write(m)
            _write_json(self.soak_status, {
                't': time.monotonic(), 'final': final, 'picks_streamed': self.soak_sink.picks,
                'last_pick': self.soak_sink.last_pick, **controller_counters(self)})
            self.soak_orphaned = os.getppid() != self.soak_parent

    return SoakController


def run_controller_child(status: Path, picks_csv: Path, ros_args: list[str]) -> int:
    """``beatup_controller`` as run_node spins it, streaming its per-pick metrics."""
    stop, rclpy = _child_context(ros_args)
    from beatup_common.ros.executors import make_executor, spin

    sink = PickSink(picks_csv)
    node = None
    try:
        executor = make_executor()
        node = soak_controller_class()(sink, status)
        executor.add_node(node)
        watcher = threading.Thread(target=_watch_orphan, args=(node, stop), daemon=True)
        watcher.start()
        spin(executor, stop=stop)
        node.diagnostics()  # the picks completed since the last tick
        node.soak_flush(final=True)
    finally:
        _finish(node, rclpy)
        sink.close()
    return 0


def _watch_orphan(node: Any, stop: threading.Event) -> None:
    while not stop.wait(2.0):
        if node.soak_orphaned:
            stop.set()


# -- the parent: following the run ---------------------------------------------------------

class PickStream:
    """Reads the rows appended to the per-pick CSV since the last call (plain or .gz)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._offset = 0
        self._rest = ''
        self._header = True

    def read(self) -> np.ndarray:
        """Return the new complete rows as an (n, len(FIELDS)) array."""
        if self.path.suffix == '.gz':
            with gzip.open(self.path, 'rt', encoding='ascii') as f:
                text = f.read()
            self._offset, self._rest, self._header = 0, '', True
        else:
            try:
                with open(self.path, encoding='ascii') as f:
                    f.seek(self._offset)
                    text = f.read()
                    self._offset = f.tell()
            except FileNotFoundError:
                return np.zeros((0, len(FIELDS)))
        lines = (self._rest + text).split('\n')
        self._rest = lines.pop()  # an incomplete last line, completed next time
        if self._header and lines:
            lines.pop(0)
            self._header = False
        rows = [[float(x) for x in line.split(',')] for line in lines if line]
        return np.array(rows, dtype=float).reshape(-1, len(FIELDS))


def _stats(y: np.ndarray) -> dict[str, Any]:
    finite = y[np.isfinite(y)]
    if finite.size == 0:
        return {'n': int(y.size), 'nonfinite': int(y.size), 'mean': math.nan, 'std': math.nan,
                'min': math.nan, 'max': math.nan}
    return {'n': int(y.size), 'nonfinite': int(y.size - finite.size),
            'mean': float(finite.mean()), 'std': float(finite.std()),
            'min': float(finite.min()), 'max': float(finite.max())}


class Track:
    """Bounded online statistics of one per-pick metric after the start-up.

    The first ``window`` values, the last ``window`` values (a deque), and a running linear
    regression of the value on the pick number (the merged co-moments of Chan et al., so
    50,000 picks cost the same memory as 5), with the count of non-finite values (NaN: no
    impact; inf: never settled in its pick), which the regression leaves out.
    """

    def __init__(self, window: int) -> None:
        self.window = window
        self.first: list[tuple[float, float]] = []
        self.last: collections.deque[tuple[float, float]] = collections.deque(maxlen=window)
        self.count = 0
        self.nonfinite = 0
        self.n = 0
        self.mx = self.my = self.m2x = self.m2y = self.cxy = 0.0
        self.lo, self.hi = math.inf, -math.inf
        self.x_first = self.x_last = math.nan

    def add(self, x: np.ndarray, y: np.ndarray) -> None:
        """Add the values ``y`` of the picks ``x``."""
        if x.size == 0:
            return
        room = self.window - len(self.first)
        if room > 0:
            self.first.extend(zip(x[:room].tolist(), y[:room].tolist()))
        self.last.extend(zip(x.tolist(), y.tolist()))
        self.count += int(x.size)
        ok = np.isfinite(y)
        self.nonfinite += int(x.size - ok.sum())
        if math.isnan(self.x_first):
            self.x_first = float(x[0])
        self.x_last = float(x[-1])
        x, y = x[ok], y[ok]
        if x.size == 0:
            return
        nb, mxb, myb = x.size, float(x.mean()), float(y.mean())
        dxb, dyb = x - mxb, y - myb
        m2xb, m2yb, cxyb = float(dxb @ dxb), float(dyb @ dyb), float(dxb @ dyb)
        na, n = self.n, self.n + nb
        dx, dy = mxb - self.mx, myb - self.my
        f = na * nb / n
        self.mx += dx * nb / n
        self.my += dy * nb / n
        self.m2x += m2xb + dx * dx * f
        self.m2y += m2yb + dy * dy * f
        self.cxy += cxyb + dx * dy * f
        self.n = n
        self.lo, self.hi = min(self.lo, float(y.min())), max(self.hi, float(y.max()))

    def result(self) -> dict[str, Any]:
        """First and last window, their ratio, the trend and its end/start ratio."""
        first = np.array(self.first).reshape(-1, 2)
        last = np.array(self.last).reshape(-1, 2)
        out: dict[str, Any] = {'picks': self.count, 'nonfinite': self.nonfinite,
                               'min': self.lo if self.n else math.nan,
                               'max': self.hi if self.n else math.nan,
                               'mean': self.my if self.n else math.nan}
        for name, w in (('first', first), ('last', last)):
            out[name] = {'from_pick': int(w[0, 0]) if len(w) else None,
                         'to_pick': int(w[-1, 0]) if len(w) else None, **_stats(w[:, 1])}
        out['windows_overlap'] = bool(len(first) and len(last) and last[0, 0] <= first[-1, 0])
        out['ratio_last_first'] = _ratio(out['last']['mean'], out['first']['mean'])
        slope = self.cxy / self.m2x if self.m2x > 0 else math.nan
        start = self.my + slope * (self.x_first - self.mx) if self.n else math.nan
        end = self.my + slope * (self.x_last - self.mx) if self.n else math.nan
        r = (self.cxy / math.sqrt(self.m2x * self.m2y) if self.m2x > 0 and self.m2y > 0
             else math.nan)
        out['trend'] = {'slope_per_10k_picks': slope * 1e4, 'start': start, 'end': end,
                        'ratio_end_start': _ratio(end, start), 'r': r,
                        'from_pick': self.x_first, 'to_pick': self.x_last}
        ratios = [out['ratio_last_first'], out['trend']['ratio_end_start']]
        out['grows'] = any(v > GROWTH_LIMIT for v in ratios if math.isfinite(v))
        return out


def _ratio(a: float, b: float) -> float:
    if not (math.isfinite(a) and math.isfinite(b)):
        return math.nan
    if b == 0.0:
        return 1.0 if a == 0.0 else math.inf
    return a / b


class Follower:
    """Online statistics of the whole stream: a :class:`Track` per metric after ``skip``."""

    def __init__(self, skip: int, window: int) -> None:
        self.skip = skip
        self.tracks = {name: Track(window) for name in METRICS}
        self.picks = 0
        self.first_pick: int | None = None
        self.last_pick: int | None = None
        self.impacts = 0
        self.secondary_all = 0
        self.without_impact = 0

    def add(self, rows: np.ndarray) -> None:
        """Add rows of the CSV (columns :data:`FIELDS`)."""
        if rows.size == 0:
            return
        col = {name: rows[:, i] for i, name in enumerate(FIELDS)}
        if self.first_pick is None:
            self.first_pick = int(col['pick'][0])
        self.last_pick = int(col['pick'][-1])
        self.picks += len(rows)
        self.impacts += int(col['impacts'].sum())
        self.secondary_all += int(col['secondary_impacts'].sum())
        self.without_impact += int((col['impacts'] == 0).sum())
        keep = col['pick'] >= self.first_pick + self.skip
        for name, track in self.tracks.items():
            track.add(col['pick'][keep], col[name][keep])

    def result(self) -> dict[str, Any]:
        """Per-metric results, plus the pick totals."""
        return {'picks_measured': self.picks, 'first_pick': self.first_pick,
                'last_pick': self.last_pick, 'skip': self.skip,
                'impacts_in_measured_picks': self.impacts,
                'secondary_impacts_all_picks': self.secondary_all,
                'picks_without_impact': self.without_impact,
                'metrics': {name: t.result() for name, t in self.tracks.items()}}


# -- the parent: memory, counters --------------------------------------------------------

def _stepping(progress: list[tuple[float, int]]) -> list[tuple[float, int]]:
    """Return ``progress`` up to the first entry at its last pick (while the loom stepped)."""
    if not progress:
        return []
    last = progress[-1][1]
    end = next(i for i, (_, p) in enumerate(progress) if p == last)
    return progress[:end + 1]


def memory_series(sampler: Sampler, pids: dict[str, int], progress: list[tuple[float, int]],
                  t0: float) -> list[dict[str, Any]]:
    """RSS of each process at every sample, with the pick the loom was at (interpolated)."""
    if not progress:
        return []
    pt = np.array([p[0] for p in progress])
    pp = np.array([p[1] for p in progress], dtype=float)
    rows = []
    for s in list(sampler.samples):
        if not all(pid in s.procs for pid in pids.values()) or s.t > pt[-1]:
            continue
        row = {'t': s.t - t0, 'pick': int(np.interp(s.t, pt, pp)), 'load1': s.load1}
        row.update({name: s.procs[pid][1] for name, pid in pids.items()})
        rows.append(row)
    return rows


def memory_result(series: list[dict[str, Any]], names: list[str],
                  warmup: int) -> dict[str, Any]:
    """RSS at warm-up and at the end, growth, largest growth and trend, per process."""
    after = [r for r in series if r['pick'] >= warmup]
    out: dict[str, Any] = {'warmup_pick': warmup, 'samples': len(series),
                           'limit_mib': MEMORY_LIMIT_MIB}
    if len(after) < 2:
        return {**out, 'error': 'not enough samples after warm-up'}
    first, last = after[0], after[-1]
    out.update(from_pick=first['pick'], to_pick=last['pick'], from_t=first['t'],
               to_t=last['t'])
    picks = np.array([r['pick'] for r in after], dtype=float)
    for name in names:
        rss = np.array([r[name] for r in after], dtype=float) / MIB
        slope = (float(np.polyfit(picks, rss, 1)[0]) * 1e4 if np.ptp(picks) > 0
                 else math.nan)
        out[name] = {'rss_start_mib': rss[0], 'rss_end_mib': rss[-1],
                     'rss_max_mib': float(rss.max()), 'growth_mib': rss[-1] - rss[0],
                     'max_growth_mib': float(rss.max() - rss[0]),
                     'trend_mib_per_10k_picks': slope,
                     'rss_first_sample_mib': series[0][name] / MIB}
        out[name]['within_limit'] = bool(out[name]['max_growth_mib'] <= MEMORY_LIMIT_MIB)
    return out


def counter_checks(loom: dict[str, Any], ctl: dict[str, Any],
                   picks: dict[str, Any], hold_at: int) -> list[dict[str, Any]]:
    """Return the end-of-run comparisons, each ``{'check', 'values', 'ok'}``.

    Read once the held loom has drained, so the two sets of counters describe the same
    run. The held loom ignores the answer to its last state; a command is lost only when
    DDS drops it (possible only while the two processes discover each other: a lost
    answer stalls the loop until the loom resends the state, counted in ``resent_states``).
    """
    c = ctl.get('controller', {})
    lost = (ctl['commands_published'] - loom['commands_accepted']
            - loom['rejections_total'] - 1)
    rows = [
        ('loom held on the first period of pick --picks', {'pick': loom['pick'],
                                                           '--picks': hold_at},
         loom['held'] and loom['pick'] == hold_at),
        ('impacts: loom counted = loom published = controller received = controller '
         'handled', {'loom': loom['impacts'], 'published': loom['impacts_published'],
                     'received': ctl['impacts_received'], 'handled': c.get('impacts')},
         loom['impacts'] == loom['impacts_published'] == ctl['impacts_received']
         == c.get('impacts')),
        ('impacts: loom counted = sum over the measured picks',
         {'loom': loom['impacts'], 'measured picks': picks['impacts_in_measured_picks']},
         loom['impacts'] == picks['impacts_in_measured_picks']),
        ('states: loom stepped + 1 = controller updates (each state handled once)',
         {'loom steps + 1': loom['step'] + 1, 'controller updates': c.get('updates')},
         loom['step'] + 1 == c.get('updates')),
        ('commands: controller published = loom accepted + refused + 1 (answer to the '
         'held state) + lost', {'published': ctl['commands_published'],
                                'accepted': loom['commands_accepted'],
                                'refused': loom['rejections_total'], 'lost': lost},
         lost == 0),
        # A stall of the loop longer than lockstep_resend makes the loom send the awaited
        # state again; the controller answers it again with the same command and the loom
        # refuses that second answer as a duplicate: one each, by design, not a drift.
        ('loom refusals = 0, duplicates apart (one per resent state)', loom['rejections'],
         loom['rejections_total'] - loom['rejections'].get('duplicate', 0) == 0),
        ('controller refusals = 0', ctl['rejections'], ctl['rejections_total'] == 0),
        ('missed periods (controller) = 0, overruns and skipped periods (loom) = 0',
         {'missed': ctl['missed_periods'], 'overruns': loom['overruns'],
          'skipped': loom['skipped_periods']},
         ctl['missed_periods'] == loom['overruns'] == loom['skipped_periods'] == 0),
        ('stale states = 0, watchdog trips = 0', {'stale': ctl['stale_states'],
                                                  'trips': loom['watchdog_trips']},
         ctl['stale_states'] == 0 and loom['watchdog_trips'] == 0),
        ('controller resyncs = 0 and restarts = 0 (a restart starts a new pick log)',
         {'resyncs': ctl.get('resyncs'), 'restarts': c.get('restarts')},
         ctl.get('resyncs') in (0, None) and c.get('restarts') in (0, None)),
        ('resent states (a stall >= lockstep_resend) = duplicate answers the loom refused',
         {'resent': ctl['resent_states'], 'after warm-up': ctl.get('resent_after_warmup'),
          'duplicates refused': loom['rejections'].get('duplicate', 0)},
         ctl['resent_states'] == loom['rejections'].get('duplicate', 0)),
    ]
    info = {'clamped commands (loom)': loom['commands_clamped'],
            'stale events (controller; no state for state_timeout of wall time: a pause of '
            'the lockstep loop)': ctl.get('stale_events'),
            **{f'controller {k}': v for k, v in c.items()}}
    out = [{'check': name, 'values': values, 'ok': bool(ok)} for name, values, ok in rows]
    out.append({'check': 'for information', 'values': info, 'ok': None})
    return out


# -- the parent: the run -----------------------------------------------------------------

def _read_status(path: Path) -> dict[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None


class Interrupted(Exception):
    """SIGINT or SIGTERM reached the soak."""


def _raise_interrupted(*_: Any) -> None:
    raise Interrupted('signal')


def run(args: argparse.Namespace) -> int:
    """Run the soak; return the exit status (0 complete, 1 failed, 130 interrupted)."""
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _raise_interrupted)
    work = Path(tempfile.mkdtemp(prefix='beatup-soak-'))
    picks_csv = args.json.with_name(args.json.stem + '_picks.csv')
    st_loom, st_ctl = work / 'loom_sim.status.json', work / 'beatup_controller.status.json'
    for path in (picks_csv, Path(str(picks_csv) + '.gz')):
        path.unlink(missing_ok=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    skip = min(args.skip, args.picks // 10)
    window = max(1, min(args.window, (args.picks - skip) // 2))
    warmup = min(args.warmup, args.picks // 5)
    env = ros_env(random_domain())
    info = machine()
    log(f'soak: {args.picks} picks at {args.ppm:g} ppm, lockstep, two processes; '
        f'{info["nproc"]} cores, load {info["loadavg"]}, domain {env["ROS_DOMAIN_ID"]}')
    physics = {'picks_per_minute': args.ppm}
    me = [sys.executable, str(Path(__file__).resolve())]

    def command(role: str, module: str, params: dict[str, Any], *extra: str) -> list[str]:
        ros = node_command(module, params)
        return [*me, '--child', role, *extra, *ros[ros.index('--ros-args'):]]

    follower = Follower(skip, window)
    stream = PickStream(picks_csv)
    progress: list[tuple[float, int]] = []
    result: dict[str, Any] = {
        'status': 'starting', 'machine': info, 'ppm': args.ppm, 'picks': args.picks,
        'periods_per_pick': round(60.0 * 1000.0 / args.ppm), 'skip': skip, 'window': window,
        'warmup': warmup, 'picks_csv': _relative(picks_csv),
        'command': ' '.join(['.venv/bin/python', 'bench/soak.py', *sys.argv[1:]])}
    t0 = time.monotonic()
    status, code = 'failed', 1
    pids: dict[str, int] = {}
    sampler = Sampler(interval=2.0)
    loom_final = ctl_final = None
    ctl_warm: dict[str, Any] | None = None
    try:
        with Processes() as procs, sampler:
            # The controller first: its endpoints exist when the loom appears, and the
            # loom's first resend (1 s after it starts) finds them matched.
            ctl = procs.start(command('controller', CONTROLLER_MODULE,
                                      {'use_sim_time': True, **physics},
                                      '--status', str(st_ctl), '--picks-csv', str(picks_csv)),
                              env, quiet=False)
            pids['beatup_controller'] = ctl.pid
            sampler.add(ctl.pid)
            _wait_for(lambda: _read_status(st_ctl) is not None, [ctl], 60.0,
                      'the controller')
            sim = procs.start(command('loom', SIM_MODULE, {'mode': 'lockstep', **physics},
                                      '--status', str(st_loom), '--hold-at', str(args.picks)),
                              env, quiet=False)
            pids['loom_sim'] = sim.pid
            sampler.add(sim.pid)
            result['status'] = 'running'
            _write_result(args, result, follower, sampler, pids, progress, t0, warmup)
            last_report = last_move = time.monotonic()
            last_pick = -1
            while True:
                time.sleep(1.0)
                now = time.monotonic()
                for name, proc in (('loom_sim', sim), ('beatup_controller', ctl)):
                    if proc.poll() is not None:
                        raise RuntimeError(f'{name} ended early (status {proc.returncode})')
                follower.add(stream.read())
                loom = _read_status(st_loom)
                if loom is None:
                    if now - t0 > 120:
                        raise RuntimeError('the loom wrote no status within 120 s')
                    continue
                # (the loom's own time of the pick: the same monotonic clock as ours)
                seen = (loom['held_t'], loom['pick']) if loom['held'] else (loom['t'],
                                                                            loom['pick'])
                if not progress or seen[0] > progress[-1][0]:
                    progress.append(seen)
                if loom['pick'] != last_pick:
                    last_pick, last_move = loom['pick'], now
                elif now - last_move > args.stall and not loom['held']:
                    raise RuntimeError(f'the loop stalled: no pick for {args.stall:g} s '
                                       f'(pick {last_pick})')
                if ctl_warm is None and loom['pick'] >= warmup:
                    ctl_warm = _read_status(st_ctl)
                if loom['final']:
                    loom_final = loom
                    break
                if now - last_report >= args.report_every:
                    last_report = now
                    _progress(progress, args.picks, now - t0, sampler, pids)
                    _write_result(args, result, follower, sampler, pids, progress, t0,
                                  warmup)
            # The loom is held and drained: stop the controller, which flushes its picks.
            ctl.send_signal(signal.SIGINT)
            _wait_for(lambda: (_read_status(st_ctl) or {}).get('final'), [], 60.0,
                      'the controller\'s final counters')
            ctl_final = _read_status(st_ctl)
        status, code = 'complete', 0
    except (Interrupted, KeyboardInterrupt):
        status, code = 'interrupted', 130
        log('soak: interrupted; writing the partial result')
    except Exception as err:  # reported in the result; exit status 1
        result['error'] = f'{type(err).__name__}: {err}'
        log(f'soak: failed: {result["error"]}')
    finally:
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
    follower.add(stream.read())
    result['status'] = status
    result['wall_s'] = time.monotonic() - t0
    if loom_final is not None and ctl_final is not None:
        if ctl_warm is not None:
            ctl_final['resent_after_warmup'] = (ctl_final['resent_states']
                                                - ctl_warm['resent_states'])
        result['counters'] = {'loom_sim': loom_final, 'beatup_controller': ctl_final}
        picks = follower.result()
        checks = counter_checks(loom_final, ctl_final, picks, args.picks)
        result['counter_checks'] = checks
        result['counters_agree'] = all(c['ok'] for c in checks if c['ok'] is not None)
    else:
        result['counters'] = {'loom_sim': _read_status(st_loom),
                              'beatup_controller': _read_status(st_ctl)}
        result['counters_agree'] = None
    _write_result(args, result, follower, sampler, pids, progress, t0, warmup)
    if picks_csv.exists():
        with open(picks_csv, 'rb') as src, gzip.open(str(picks_csv) + '.gz', 'wb') as dst:
            shutil.copyfileobj(src, dst)
        picks_csv.unlink()
        result['picks_csv'] = _relative(picks_csv) + '.gz'
        _write_json(args.json, json.loads(json.dumps(result, default=_json_default)))
    shutil.rmtree(work, ignore_errors=True)
    try:
        plot(result, args.plot)
        log(f'soak: plot {_relative(args.plot)}')
    except Exception as err:  # a plot failure must not lose the result
        log(f'soak: no plot: {type(err).__name__}: {err}')
    print(markdown(result))
    log(f'soak: {status} in {result["wall_s"]:.0f} s; result {_relative(args.json)}')
    return code


def _wait_for(condition: Any, procs: list[Any], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f'{what}: nothing within {timeout:g} s')
        if any(p.poll() is not None for p in procs):
            raise RuntimeError(f'{what}: the process ended')
        time.sleep(0.2)


def _rate(progress: list[tuple[float, int]], seconds: float) -> float:
    """Return the picks per second over the last ``seconds`` of progress."""
    if len(progress) < 2:
        return math.nan
    t1, p1 = progress[-1]
    t0, p0 = next(((t, p) for t, p in progress if t >= t1 - seconds), progress[0])
    return (p1 - p0) / (t1 - t0) if t1 > t0 else math.nan


def _progress(progress: list[tuple[float, int]], total: int, elapsed: float,
              sampler: Sampler, pids: dict[str, int]) -> None:
    pick = progress[-1][1]
    rate = _rate(progress, 60.0)
    eta = (total - pick) / rate if rate > 0 else math.nan
    last = sampler.samples[-1].procs if sampler.samples else {}
    rss = ', '.join(f'{name} {last[pid][1] / MIB:.1f} MiB' for name, pid in pids.items()
                    if pid in last)
    log(f'  pick {pick}/{total} ({100.0 * pick / total:.1f} %), {rate:.1f} picks/s, '
        f'{elapsed / 60:.1f} min, ETA {eta / 60:.1f} min; RSS {rss}; '
        f'load {os.getloadavg()[0]:.2f}')


def _write_result(args: argparse.Namespace, result: dict[str, Any], follower: Follower,
                  sampler: Sampler, pids: dict[str, int],
                  progress: list[tuple[float, int]], t0: float, warmup: int) -> None:
    """Fill ``result`` from what is known now and (re)write the JSON.

    Rates, load and memory are taken while the loom steps: up to the first time it reported
    the pick it is at now (the held loom's drain and the shutdown are left out); the rates
    and the throughput windows from the warm-up on.
    """
    stepping = _stepping(progress)
    series = memory_series(sampler, pids, stepping, t0)
    result.update(follower.result())
    result['memory'] = memory_result(series, list(pids), warmup)
    result['memory_series'] = series
    result['progress'] = [(t - t0, p) for t, p in stepping[::5]] + (
        [(stepping[-1][0] - t0, stepping[-1][1])] if stepping else [])
    steady = [(t, p) for t, p in stepping if p >= warmup]
    if len(steady) < 2:
        steady = stepping
    if len(steady) >= 2 and len(sampler.samples) > 1:
        moving = [t for t, p in stepping if p > 0]
        result['picks_done'] = stepping[-1][1]
        result['stepping_s'] = stepping[-1][0] - moving[0] if moving else math.nan
        (ta, pa), (tb, pb) = steady[0], steady[-1]
        result['rate_from_pick'] = pa
        result['picks_per_s'] = (pb - pa) / (tb - ta) if tb > ta else math.nan
        result['periods_per_s'] = result['picks_per_s'] * result['periods_per_pick']
        span = tb - ta
        result['throughput'] = {
            label: _throughput(sampler, pids, stepping, a, b, result['periods_per_pick'])
            for label, (a, b) in (('first_10pct', (ta, ta + 0.1 * span)),
                                  ('last_10pct', (tb - 0.1 * span, tb)))}
        whole = sampler.window(ta, tb)
        result['load1_mean'] = whole['load1']
        result['load1_max'] = whole['load1_max']
        result['others_busy_cores'] = whole['others']
    result['wall_s'] = time.monotonic() - t0
    args.json.parent.mkdir(parents=True, exist_ok=True)
    _write_json(args.json, json.loads(json.dumps(result, default=_json_default)))


def _throughput(sampler: Sampler, pids: dict[str, int], stepping: list[tuple[float, int]],
                a: float, b: float, periods_per_pick: int) -> dict[str, Any]:
    """Return picks/s, CPU per period of each process, load, others: samples in [a, b].

    All from the same two samples (the first and the last inside the window), the picks at
    their instants interpolated from the loom's progress.
    """
    inside = [x for x in sampler.samples
              if a <= x.t <= b and all(pid in x.procs for pid in pids.values())]
    if len(inside) < 2:
        return {'from_pick': None, 'to_pick': None, 'picks_per_s': math.nan,
                'cpu_us_per_period': {}, 'load1': math.nan, 'others_busy_cores': math.nan}
    s0, s1 = inside[0], inside[-1]
    pt = [t for t, _ in stepping]
    pp = [p for _, p in stepping]
    p0, p1 = float(np.interp(s0.t, pt, pp)), float(np.interp(s1.t, pt, pp))
    dt, periods = s1.t - s0.t, (p1 - p0) * periods_per_pick
    cpu = {name: (s1.procs[pid][0] - s0.procs[pid][0]) * 1e6 / periods if periods > 0
           else math.nan for name, pid in pids.items()}
    ours = sum(s1.procs[pid][0] - s0.procs[pid][0] for pid in pids.values())
    return {'from_pick': round(p0), 'to_pick': round(p1), 'seconds': dt,
            'picks_per_s': (p1 - p0) / dt, 'cpu_us_per_period': cpu,
            'load1': float(np.mean([x.load1 for x in inside])),
            'others_busy_cores': max(0.0, (s1.cpu_busy - s0.cpu_busy - ours) / dt)}


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(type(value).__name__)


# -- output ------------------------------------------------------------------------------

def _f(value: Any, digits: int = 4) -> str:
    if value is None:
        return 'n/a'
    if isinstance(value, float):
        if math.isnan(value):
            return 'n/a'
        if math.isinf(value):
            return 'inf'
        return f'{value:.{digits}f}'
    return str(value)


def markdown(result: dict[str, Any]) -> str:
    """Return the soak's tables in markdown, from a ``soak.json`` result."""
    lines = []
    rate = result.get('picks_per_s', math.nan)
    lines.append(
        f"Soak ({result['status']}): lockstep, two processes, {result['ppm']:g} ppm, "
        f"{result.get('picks_done', 'n/a')} of {result['picks']} picks "
        f"({result['periods_per_pick']} periods a pick) in {result['wall_s'] / 60:.1f} min "
        f"(stepping {_f(result.get('stepping_s', math.nan) / 60, 1)} min; from pick "
        f"{result.get('rate_from_pick', 'n/a')} {_f(rate, 1)} picks/s, "
        f"{_f(result.get('periods_per_s'), 0)} periods/s); "
        f"load1 mean {_f(result.get('load1_mean'), 2)} (max "
        f"{_f(result.get('load1_max'), 2)}), others busy "
        f"{_f(result.get('others_busy_cores'), 2)} cores; {result['machine']['nproc']} "
        f"cores.")
    if result.get('error'):
        lines.append(f"\nerror: {result['error']}")
    metrics = result.get('metrics')
    if metrics:
        m0 = next(iter(metrics.values()))
        fa, fb = m0['first']['from_pick'], m0['first']['to_pick']
        la, lb = m0['last']['from_pick'], m0['last']['to_pick']
        lines += [
            '',
            f"Per-pick metrics of every pick ({result['picks_measured']} measured, picks "
            f"{result['first_pick']}-{result['last_pick']}; statistics after the first "
            f"{result['skip']}): mean (std) of picks {fa}-{fb} and of picks {la}-{lb}, "
            f"linear trend over picks {_f(m0['trend']['from_pick'], 0)}-"
            f"{_f(m0['trend']['to_pick'], 0)}."
            + (' The two windows overlap: the run is too short for them.'
               if m0['windows_overlap'] else ''),
            '',
            f'| metric | unit | picks {fa}-{fb} | picks {la}-{lb} | last / first | '
            'trend per 10k picks | trend end / start | min | max | grows (> 1.05) |',
            '|---|---|---|---|---|---|---|---|---|---|']
        for name, m in metrics.items():
            label, unit, k = METRICS[name]
            d = 3 if unit in ('ms', 'mrad') else 4
            first, last, tr = m['first'], m['last'], m['trend']
            extra = ''
            if m['nonfinite']:
                extra = f" ({m['nonfinite']} n/a)"
            lines.append(
                f"| {label}{extra} | {unit} | {_f(first['mean'] * k, d)} "
                f"({_f(first['std'] * k, d)}) | {_f(last['mean'] * k, d)} "
                f"({_f(last['std'] * k, d)}) | {_f(m['ratio_last_first'])} | "
                f"{_f(tr['slope_per_10k_picks'] * k, d + 2)} | {_f(tr['ratio_end_start'])} | "
                f"{_f(m['min'] * k, d)} | {_f(m['max'] * k, d)} | "
                f"{'**yes**' if m['grows'] else 'no'} |")
        lines.append(
            f"\nImpacts in the measured picks: {result['impacts_in_measured_picks']}; "
            f"secondary impacts, all picks: {result['secondary_impacts_all_picks']}; picks "
            f"without impact: {result['picks_without_impact']}.")
    mem = result.get('memory') or {}
    names = [n for n in ('loom_sim', 'beatup_controller') if n in mem]
    if names:
        lines += [
            '',
            f"Resident memory (psutil RSS, sampled every 2 s, {mem['samples']} samples), "
            f"from pick {mem['from_pick']} (after a {mem['warmup_pick']}-pick warm-up) to "
            f"pick {mem['to_pick']}:",
            '',
            '| | ' + ' | '.join(names) + ' |',
            '|---|' + '---|' * len(names)]
        for key, label in (('rss_first_sample_mib', 'RSS at the first sample, MiB'),
                           ('rss_start_mib', 'RSS after warm-up, MiB'),
                           ('rss_end_mib', 'RSS at the end, MiB'),
                           ('growth_mib', 'growth after warm-up, MiB'),
                           ('max_growth_mib', 'largest growth after warm-up, MiB'),
                           ('trend_mib_per_10k_picks', 'trend, MiB per 10k picks')):
            signed = key in ('growth_mib', 'max_growth_mib', 'trend_mib_per_10k_picks')
            cells = [f'{mem[n][key]:+.2f}' if signed else f'{mem[n][key]:.1f}'
                     for n in names]
            lines.append(f'| {label} | ' + ' | '.join(cells) + ' |')
        lines.append(f'| within {MEMORY_LIMIT_MIB:g} MiB | ' + ' | '.join(
            'yes' if mem[n]['within_limit'] else '**no**' for n in names) + ' |')
    tp = result.get('throughput')
    if tp:
        lines += ['', '| throughput | picks/s | CPU µs/period loom_sim | CPU µs/period '
                  'beatup_controller | load1 | others busy cores |', '|---|---|---|---|---|---|']
        for label, key in (('first 10 %', 'first_10pct'), ('last 10 %', 'last_10pct')):
            w = tp[key]
            cpu = w['cpu_us_per_period']
            lines.append(f"| {label} of the time after warm-up (picks {w['from_pick']}-"
                         f"{w['to_pick']}) | {_f(w['picks_per_s'], 1)} | "
                         f"{_f(cpu.get('loom_sim'), 0)} | "
                         f"{_f(cpu.get('beatup_controller'), 0)} | {_f(w['load1'], 2)} | "
                         f"{_f(w['others_busy_cores'], 2)} |")
    checks = result.get('counter_checks')
    if checks:
        lines += ['', 'Counters at the end (read from the nodes once the held loom had '
                  'drained):', '', '| check | values | agree |', '|---|---|---|']
        for c in checks:
            values = ', '.join(f'{k} {v}' for k, v in c['values'].items())
            ok = '' if c['ok'] is None else ('yes' if c['ok'] else '**no**')
            lines.append(f"| {c['check']} | {values} | {ok} |")
    else:
        lines.append('\nCounters not compared (the run did not end on a held loom).')
    verdict = _verdict(result)
    if verdict:
        lines += ['', verdict]
    return '\n'.join(lines)


def _verdict(result: dict[str, Any]) -> str:
    metrics = result.get('metrics') or {}
    mem = result.get('memory') or {}
    if not metrics:
        return ''
    grows = [METRICS[n][0] for n, m in metrics.items() if m['grows']]
    names = [n for n in ('loom_sim', 'beatup_controller') if n in mem]
    over = [n for n in names if not mem[n]['within_limit']]
    if not names:
        memory = f"memory not measured ({mem.get('error', 'no samples')})"
    elif over:
        memory = f'**memory growth over {MEMORY_LIMIT_MIB:g} MiB: {", ".join(over)}**'
    else:
        memory = f'memory growth within {MEMORY_LIMIT_MIB:g} MiB'
    parts = [
        'no per-pick metric grows (both ratios <= 1.05)' if not grows
        else f'**growing: {", ".join(grows)}**',
        memory,
        {True: 'counters agree exactly', False: '**counters disagree**',
         None: 'counters not compared'}[result.get('counters_agree')]]
    return f"Goals ({result['status']} run): " + '; '.join(parts) + '.'


def _relative(path: Path) -> str:
    """Return ``path`` relative to the repository when it is inside it."""
    return shown(path)


def _read_picks(path: Path) -> np.ndarray:
    path = path if path.is_absolute() else REPO / path
    if not path.exists():
        alt = Path(str(path) + '.gz') if path.suffix != '.gz' else path.with_suffix('')
        path = alt
    return PickStream(path).read() if path.exists() else np.zeros((0, len(FIELDS)))


def plot(result: dict[str, Any], path: Path) -> None:
    """Per-pick metrics over the picks and RSS over time (``docs/img/soak.png``)."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    rows = _read_picks(Path(result['picks_csv']))
    col = {name: rows[:, i] for i, name in enumerate(FIELDS)}
    fig, axes = plt.subplots(4, 2, figsize=(12, 12), constrained_layout=True)
    panels = ['impact_velocity', 'peak_error', 'settling_time', 'tracking_rms',
              'torque_peak', 'secondary_impacts']
    metrics = result.get('metrics', {})
    for ax, name in zip(axes.flat, panels):
        label, unit, k = METRICS[name]
        x, y = col['pick'], col[name] * k
        if name == 'secondary_impacts':
            ax.plot(x, np.cumsum(col[name]), lw=1.0)
            ax.set_ylabel('secondary impacts, cumulative')
        else:
            ax.plot(x, y, '.', ms=1.0)
            ax.set_ylabel(f'{label} [{unit}]')
            _flat_ylim(ax, y)
        m = metrics.get(name)
        if m and m['first']['from_pick'] is not None:
            for w, colour in ((m['first'], 'tab:green'), (m['last'], 'tab:red')):
                ax.axvspan(w['from_pick'], w['to_pick'], color=colour, alpha=0.12, lw=0)
        ax.set_xlabel('pick')
        ax.grid(alpha=0.3)
    series = result.get('memory_series') or []
    mem = result.get('memory') or {}
    ax = axes[3, 0]
    lo, hi = -1.0, MEMORY_LIMIT_MIB + 0.5
    for name in ('loom_sim', 'beatup_controller'):
        if series and name in series[0]:
            t = np.array([r['t'] for r in series]) / 60
            rss = np.array([r[name] for r in series]) / MIB
            warm = np.array([r['pick'] for r in series]) >= mem.get('warmup_pick', 0)
            base = mem.get(name, {}).get('rss_start_mib', rss[0])
            ax.plot(t, rss - base, lw=1.0, label=f'{name} (after warm-up {base:.1f} MiB)')
            if warm.any():
                lo = min(lo, float((rss[warm] - base).min()) - 0.5)
                hi = max(hi, float((rss[warm] - base).max()) + 0.5)
    if mem.get('from_t') is not None:
        ax.axvline(mem['from_t'] / 60, color='grey', lw=0.8)
        ax.text(mem['from_t'] / 60, hi, ' warm-up done', va='top', fontsize=8)
    ax.set_xlabel('time [min]')
    ax.set_ylabel('RSS - RSS after warm-up [MiB] (start-up below)')
    ax.set_ylim(lo, hi)
    ax.axhline(MEMORY_LIMIT_MIB, color='grey', ls='--', lw=0.8)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[3, 1]
    prog = result.get('progress') or []
    if len(prog) > 2:
        t = np.array([p[0] for p in prog])
        p = np.array([p[1] for p in prog], dtype=float)
        mid = 0.5 * (t[1:] + t[:-1]) / 60
        with np.errstate(divide='ignore', invalid='ignore'):
            ax.plot(mid, np.diff(p) / np.diff(t), lw=1.0, label='picks/s')
        ax.set_ylim(bottom=0)
    if series:
        twin = ax.twinx()
        twin.plot(np.array([r['t'] for r in series]) / 60, [r['load1'] for r in series],
                  color='tab:orange', lw=0.8, label='load1')
        twin.set_ylabel('1-min load average')
        twin.set_ylim(bottom=0)
        twin.legend(loc='lower right', fontsize=8)
    ax.set_xlabel('time [min]')
    ax.set_ylabel('picks per second')
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc='lower left', fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(f"Soak, lockstep, two processes, {result['ppm']:g} ppm: "
                 f"{result.get('picks_measured', 0)} picks measured ({result['status']}); "
                 f"shaded: first and last windows")
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _flat_ylim(ax: Any, y: np.ndarray) -> None:
    """Y axis spanning at least +-5 % of the mean, so a constant metric looks constant."""
    y = y[np.isfinite(y)]
    if y.size == 0:
        return
    mean = float(np.mean(y))
    half = max(0.05 * abs(mean), 0.5 * float(np.ptp(y)) * 1.1, 1e-12)
    centre = 0.5 * (float(y.min()) + float(y.max()))
    ax.set_ylim(centre - half, centre + half)


# -- entry point ---------------------------------------------------------------------------

def _split_ros(argv: list[str]) -> tuple[list[str], list[str]]:
    if '--ros-args' in argv:
        i = argv.index('--ros-args')
        return argv[:i], argv[i:]
    return argv, []


def main(argv: list[str] | None = None) -> int:
    own, ros = _split_ros(list(sys.argv[1:] if argv is None else argv))
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=50000,
                        help='picks to run (the loom holds at the first period of this '
                        'pick; default %(default)s)')
    parser.add_argument('--ppm', type=float, default=600.0,
                        help='picks per minute (default %(default)s: 100 periods a pick)')
    parser.add_argument('--skip', type=int, default=100,
                        help='start-up picks left out of the statistics (default '
                        '%(default)s, at most picks/10)')
    parser.add_argument('--window', type=int, default=1000,
                        help='picks in the first and the last window (default %(default)s, '
                        'at most half the picks after --skip)')
    parser.add_argument('--warmup', type=int, default=1000,
                        help='memory growth is counted from this pick (default %(default)s, '
                        'at most picks/5)')
    parser.add_argument('--report-every', type=float, default=30.0, metavar='S',
                        help='progress line and partial JSON every S s (default %(default)s)')
    parser.add_argument('--stall', type=float, default=120.0, metavar='S',
                        help='give up when no pick completes for S s (default %(default)s)')
    parser.add_argument('--json', type=Path, default=RESULTS / 'soak.json')
    parser.add_argument('--plot', type=Path, default=REPO / 'docs' / 'img' / 'soak.png')
    parser.add_argument('--markdown', action='store_true',
                        help='print the tables from --json and exit')
    parser.add_argument('--plot-only', action='store_true',
                        help='draw --plot from --json and its per-pick CSV and exit')
    parser.add_argument('--child', choices=('loom', 'controller'), help=argparse.SUPPRESS)
    parser.add_argument('--status', type=Path, help=argparse.SUPPRESS)
    parser.add_argument('--hold-at', type=int, help=argparse.SUPPRESS)
    parser.add_argument('--picks-csv', type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(own)
    if args.child == 'loom':
        return run_loom_child(args.status, args.hold_at, ros)
    if args.child == 'controller':
        return run_controller_child(args.status, args.picks_csv, ros)
    if args.markdown or args.plot_only:
        result = json.loads(args.json.read_text())
        if result['status'] != 'complete':
            # A run killed hard: its JSON is up to --report-every old, the CSV is not.
            follower = Follower(result['skip'], result['window'])
            follower.add(_read_picks(Path(result['picks_csv'])))
            result.update(follower.result())
            result['status'] += ' (per-pick metrics re-read from the CSV)'
        counters = result.get('counters') or {}
        if counters.get('loom_sim') and counters.get('beatup_controller') and \
                result['status'] == 'complete':
            # The checks again from the stored counters (the rules may have been refined).
            checks = counter_checks(counters['loom_sim'], counters['beatup_controller'],
                                    result, result['picks'])
            result['counter_checks'] = checks
            result['counters_agree'] = all(c['ok'] for c in checks if c['ok'] is not None)
        if args.plot_only:
            plot(result, args.plot)
        if args.markdown:
            print(markdown(result))
        return 0
    if args.picks < 10:
        parser.error('--picks must be at least 10')
    return run(args)


if __name__ == '__main__':
    sys.exit(main())
