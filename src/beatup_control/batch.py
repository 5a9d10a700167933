"""Many looms at once: the offline closed loop stepped for N parameter sets as numpy arrays.

:func:`run_batch` runs the loop of :func:`beatup_control.offline.run` (lockstep, one-period
transport delay, impacts handed over before the state that follows them) for N looms side
by side, for parameter sweeps. Per control period, the arrays carry what every loom does in
every period:

- the beater model: the exact zero-order-hold transition of ``J θ'' + c θ' + K θ = u``
  (:func:`beatup_sim.model.transition`) for all looms at once, sub-step by sub-step; a loom
  whose step would cross the fell is handed to its own :class:`~beatup_sim.model.LoomModel`
  for that sub-step (the crossing, the impact law and the record are the model's code);
- the control law: the Kalman current estimator, the LQR feedback with the delay state, the
  integral with its anti-windup clamps and the saturation of :class:`beatup_control.law.
  ControlLaw`, written out on arrays in the same order of operations (the ZOH prediction
  and the held-period feedforward are the law's own functions, :func:`~beatup_control.law.
  zoh_predict` and :func:`~beatup_control.law.held_feedforward`, which take floats or
  arrays; the branching parts, saturation and anti-windup, are masks here);
- the reference: each loom's tracked DRRD as a table of cubic pieces (the Ruckig profiles'
  phases, the constant-velocity head and tail, the held end points), evaluated for all looms
  at the stamp, ``t + T``, ``t + 1.5 T`` and ``t + 2 T`` with the feedforward of
  :meth:`beatup_control.controller.BeatupController.update` (Simpson mean over the period the
  command is held) and its evaluation cache.

What happens only at events stays per loom and is the project's own code: each loom has a
:class:`~beatup_control.profile.DrrdGenerator` that plans with Ruckig when a rise is due, at
the end of a window, when an override ends, and after an impact (:meth:`DrrdGenerator.
replan` from the state the law predicts); its piece table is rebuilt then.

:class:`BatchPickMap` runs the same loop as the closed-loop pick map of
:mod:`beatup_control.stability`: N looms re-armed at the section (shaft phase 0) with the map's
state ``(θ, θ', θ̂⁻, θ̂'⁻, I, v)`` and join hint, stepped one pick each, bit for bit
:class:`beatup_control.stability.PickMap` (tests/test_stability_batch.py).

Scope: the controller in ``closed_loop`` mode with learning off (the model as given, as
:func:`beatup_control.offline.run` with ``learning=LearningParams(learning=False)``), started
at the first period, a loom at constant speed (``run_up_time = 0``), no sensor model, no
live parameter changes. One loom of
a batch reproduces :func:`beatup_control.offline.run` to rounding (tests/test_batch.py; the
Ruckig phases are evaluated here with numpy in Ruckig's own order of operations, so the two
agree to the last bits, and the closed loop keeps it that way).

This module imports nothing from ROS.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
import contextlib
import dataclasses
import math
import time

import numpy as np

from beatup_control import controller as _controller
from beatup_control.controller import BeatupController
from beatup_control.law import held_feedforward, zoh_predict
from beatup_control.offline import model_substeps
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.profile import RISE_LEAD, DrrdGenerator, RefPoint, Segment
from beatup_sim.model import BeaterParams, ImpactRecord, LoomModel, ShaftParams

__all__ = ['BatchRun', 'BatchPickMap', 'run_batch', 'segment_pieces', 'PieceTable']

#: Columns of a piece: start time (inclusive), origin, two offsets, p0, v0, a0, jerk, scale,
#: and 1.0 for a Ruckig phase that continues the piece before it (see :func:`_select`).
_T, _ORIGIN, _OFFSET, _OFFSET2, _P, _V, _A, _J, _SCALE, _CONT = range(10)
_NCOL = 10
_INF = math.inf


#: The batch reproduces the loop without learning (its model is the one given).
_NO_LEARNING = LearningParams(learning=False)


def _piece(t_lo: float, origin: float, offset: float, p: float, v: float, a: float,
           j: float, scale: float = 1.0, offset2: float = 0.0, cont: float = 0.0
           ) -> tuple[float, ...]:
    return (t_lo, origin, offset, offset2, p, v, a, j, scale, cont)


def _hold(t_lo: float, point: RefPoint) -> tuple[float, ...]:
    return _piece(t_lo, 0.0, 0.0, point.position, point.velocity, point.acceleration, 0.0,
                  0.0)


def _ruckig_pieces(segment: Segment) -> list[tuple[float, ...]]:
    """Return the Ruckig part of ``segment`` from its start ``_rk_t0``, phase by phase."""
    origin = segment._rk_t0
    profile = segment.trajectory.profiles[0][0]
    out = []
    t_pre = 0.0
    brake = profile.brake
    if brake.duration > 0.0:
        bt = list(brake.t)
        out.append(_piece(origin, origin, 0.0, brake.p[0], brake.v[0], brake.a[0],
                          brake.j[0]))
        if bt[0] < brake.duration:
            out.append(_piece(origin + bt[0], origin, bt[0], brake.p[1], brake.v[1],
                              brake.a[1], brake.j[1], cont=1.0))
        t_pre = brake.duration
    t_sum = np.cumsum(np.asarray(profile.t, dtype=float))
    ps, vs, as_, js = list(profile.p), list(profile.v), list(profile.a), list(profile.j)
    # Ruckig: dt' = dt - t_pre, then the phase of dt' by t_sum, dt'' = dt' - t_sum[i-1].
    for i in range(len(t_sum)):
        offset = 0.0 if i == 0 else float(t_sum[i - 1])
        start = t_pre + offset
        if i > 0 and t_sum[i] <= t_sum[i - 1]:
            continue  # a phase of zero length
        out.append(_piece(origin + start, origin, t_pre, ps[i], vs[i], as_[i], js[i],
                          offset2=offset, cont=float(i > 0 or t_pre > 0.0)))
    end_offset = float(t_sum[-1])
    out.append(_piece(origin + t_pre + end_offset, origin, t_pre, ps[-1], vs[-1], as_[-1],
                      0.0, offset2=end_offset, cont=1.0))
    return out


def segment_pieces(segment: Segment) -> list[tuple[float, ...]]:
    """Return the pieces of :meth:`Segment.at` over all time, sorted by start time.

    Each piece ``(t_lo, origin, offset, offset2, p0, v0, a0, j, scale)`` holds from
    ``t_lo`` (inclusive) to the next piece's ``t_lo``; its value at ``t`` is Ruckig's
    ``integrate`` of ``dt = (((t - origin) - offset) - offset2) * scale`` (Ruckig's own
    subtractions: the brake's duration, then the phase's start). Before the segment's start
    it answers as :meth:`Segment.at` does: from the segment it replaced, or holding the start
    point.
    """
    before = segment.before
    t0 = segment.t0
    if before is None:
        head = [_hold(-_INF, segment.start)]
    else:
        head = [p for p in segment_pieces(before) if p[_T] < t0]
        head.append(_hold(t0, segment.start))  # t == t0 exactly: the start point
    if head[-1][_T] < t0:
        head.append(_hold(t0, segment.start))
    out = head
    rk_t0, rk_t1, t1 = segment._rk_t0, segment._rk_t1, segment.t1
    start, end = segment.start, segment.end
    if rk_t0 > t0:
        # t0 < t < rk_t0: the constant-velocity head from the start point.
        out.append(_piece(math.nextafter(t0, _INF), t0, 0.0, start.position, start.velocity,
                          0.0, 0.0))
    out.extend(p for p in _ruckig_pieces(segment) if p[_T] < rk_t1)
    if t1 > rk_t1:
        out.append(_piece(rk_t1, rk_t1, 0.0, segment._tail_p0, end.velocity, 0.0, 0.0))
    out.append(_hold(t1, end))
    return _normalise(out)


def _normalise(pieces: list[tuple[float, ...]]) -> list[tuple[float, ...]]:
    """Keep, for each start time, the last piece given; sorted by start time."""
    out: list[tuple[float, ...]] = []
    for p in pieces:
        while out and out[-1][_T] >= p[_T]:
            out.pop()
        out.append(p)
    return out


def _clip(pieces: list[tuple[float, ...]], t_hi: float) -> list[tuple[float, ...]]:
    return [p for p in pieces if p[_T] < t_hi]


def _from(pieces: list[tuple[float, ...]], t_lo: float) -> list[tuple[float, ...]]:
    """Return the pieces in force from ``t_lo`` on, the first one starting at ``t_lo``."""
    keep = [p for p in pieces if p[_T] <= t_lo]
    first = keep[-1] if keep else pieces[0]
    return [(t_lo, *first[1:])] + [p for p in pieces if p[_T] > t_lo]


def tracked_pieces(gen: DrrdGenerator, cache: dict | None = None) -> list[tuple[float, ...]]:
    """Return the pieces of ``gen.tracked`` (its state now) over all time.

    ``cache`` keeps the nominal's pieces by the identity of its segments (for generators that
    share their planned rises, :class:`_SharedRises`).
    """
    rise, ret = gen._rise, gen._ret
    if rise is None:
        nominal = [_hold(-_INF, gen._rest)]
    else:
        key = (id(rise), id(ret))
        hit = None if cache is None else cache.get(key)
        if hit is not None and hit[0] is rise and hit[1] is ret:
            nominal = hit[2]
        else:
            nominal = _clip(segment_pieces(rise), rise.t1)
            nominal += _from(segment_pieces(ret), rise.t1)  # type: ignore[arg-type]
            if cache is not None:
                cache[key] = (rise, ret, nominal)  # (the segments keep their ids valid)
    override = gen._override
    if override is None:
        return _normalise(nominal)
    pieces = segment_pieces(override)
    if gen.stage == 'stop':
        return pieces
    return _normalise(_clip(pieces, override.t1) + _from(nominal, override.t1))


class PieceTable:
    """The tracked references of N looms as one padded array, evaluated together."""

    def __init__(self, n: int, width: int = 32) -> None:
        self.data = np.full((n, width, _NCOL), np.nan)
        self.data[:, :, _T] = _INF
        #: The pieces' start times, contiguous (the lookup of :meth:`at_times`).
        self.starts = np.full((n, width), _INF)
        self.used = 1  # the most pieces of a row (columns beyond are all inf)

    def set(self, i: int, pieces: Sequence[tuple[float, ...]]) -> None:
        """Install loom ``i``'s pieces (the table widens when needed)."""
        width = self.data.shape[1]
        if len(pieces) > width:
            grown = np.full((self.data.shape[0], 2 * len(pieces), _NCOL), np.nan)
            grown[:, :, _T] = _INF
            grown[:, :width] = self.data
            self.data = grown
            self.starts = np.ascontiguousarray(grown[:, :, _T])
        row = self.data[i]
        row[:] = np.nan
        row[:, _T] = _INF
        row[:len(pieces)] = pieces
        self.starts[i] = row[:, _T]
        self.used = max(self.used, len(pieces))

    def at(self, t: np.ndarray | float, looms: np.ndarray | None = None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Return position, velocity, acceleration of every loom (or of ``looms``) at ``t``."""
        data = self.data if looms is None else self.data[looms]
        t = np.broadcast_to(np.asarray(t, dtype=float), (data.shape[0],))
        idx = (data[:, :, _T] <= t[:, None]).sum(axis=1) - 1
        return _integrate(_select(data, np.arange(data.shape[0]), idx, t), t)

    def at_times(self, times: Sequence[float]) -> np.ndarray:
        """Return (instants, 3, looms): position, velocity, acceleration at each instant."""
        t = np.asarray(times, dtype=float)[:, None]
        starts = self.starts[:, :self.used]
        idx = np.count_nonzero(starts[None] <= t[:, :, None], axis=2) - 1
        piece = _select(self.data, np.arange(self.data.shape[0])[None], idx, t)
        return np.stack(_integrate(piece, t), axis=1)


def _select(data: np.ndarray, rows: np.ndarray, idx: np.ndarray, t: np.ndarray
            ) -> np.ndarray:
    """Return the piece of each row at ``t``, found by start time (``idx``) as Ruckig finds it.

    Between the phases of one Ruckig profile, Ruckig compares the time since the profile's
    start with the phase ends (``(t - origin) - offset >= offset2``), not ``t`` with the
    phase's absolute start; the two can round apart by one ulp at a boundary. There (within
    :data:`_NEAR` of a piece's start) the neighbouring piece is the one Ruckig evaluates.
    """
    piece = data[rows, idx]
    width = data.shape[1]
    nxt_t = data[rows, np.minimum(idx + 1, width - 1), _T]
    near = (t - piece[..., _T] < _NEAR) | (nxt_t - t < _NEAR)
    if not near.any():
        return piece
    at = np.nonzero(near)
    r = np.broadcast_to(rows, idx.shape)[at]
    i = idx[at]
    tt = np.broadcast_to(t, idx.shape)[at]
    cur = data[r, i]
    prev = data[r, np.maximum(i - 1, 0)]
    back = ((i > 0) & (cur[:, _CONT] == 1.0) & (prev[:, _ORIGIN] == cur[:, _ORIGIN])
            & ((tt - cur[:, _ORIGIN]) - cur[:, _OFFSET] < cur[:, _OFFSET2]))
    nxt = data[r, np.minimum(i + 1, width - 1)]
    ahead = ((i + 1 < width) & (nxt[:, _CONT] == 1.0) & ~back
             & (nxt[:, _ORIGIN] == cur[:, _ORIGIN])
             & ((tt - nxt[:, _ORIGIN]) - nxt[:, _OFFSET] >= nxt[:, _OFFSET2]))
    piece[at] = data[r, i - back + ahead]
    return piece


#: How close to a piece's start [s] the phase is checked as Ruckig finds it (rounding of
#: times of order 1 s is 1e-16 s).
_NEAR = 1e-9


def _integrate(piece: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return Ruckig's ``integrate`` of ``piece`` (..., 9) at ``t``: position, velocity, acc."""
    dt = (((t - piece[..., _ORIGIN]) - piece[..., _OFFSET]) - piece[..., _OFFSET2]
          ) * piece[..., _SCALE]
    p0, v0, a0, j = piece[..., _P], piece[..., _V], piece[..., _A], piece[..., _J]
    # Ruckig's integrate(): the same operations in the same order.
    pos = p0 + dt * (v0 + dt * (a0 / 2 + dt * j / 6))
    vel = v0 + dt * (a0 + dt * j / 2)
    acc = a0 + dt * j
    return pos, vel, acc


@dataclasses.dataclass(frozen=True)
class BatchRun:
    """What :func:`run_batch` returns: per-loom impacts and, when asked, per-period arrays."""

    impacts: list[list[ImpactRecord]]
    """Every impact of each loom."""
    periods: np.ndarray
    """Control periods each loom ran (its state ``k`` samples: 0 .. periods-1)."""
    simulated: float
    """Loom-seconds simulated (sum over looms of periods × T)."""
    construct_seconds: float
    """Wall time spent building the per-loom models and controllers (the designs) [s]."""
    loop_seconds: float
    """Wall time of the stepping loop [s]."""
    theta: np.ndarray | None = None
    """(looms, periods) true beater angle at each state [rad] (``record=True``); NaN after a
    loom's last sample."""
    omega: np.ndarray | None = None
    """Same, beater velocity [rad/s]."""
    command: np.ndarray | None = None
    """Same, command k computed from state k [N·m]."""
    torque: np.ndarray | None = None
    """Same, torque applied over the period from state k (command k-1) [N·m]."""
    reference_position: np.ndarray | None = None
    """Same, the tracked reference at the state [rad]."""
    state: np.ndarray | None = None
    """(looms, 6) the closed-loop map state ``(θ, θ', θ̂⁻, θ̂'⁻, I, v)`` at each loom's last
    state (:class:`BatchPickMap`: the next section); None from :func:`run_batch`."""
    hints: list[tuple[float, float]] | None = None
    """Each loom's join hint after its last period (:class:`BatchPickMap`)."""
    clean: np.ndarray | None = None
    """(looms,) False where an impact fell in the last period (its record still pending)."""
    peak_theta: np.ndarray | None = None
    """(looms,) largest beater angle at the control instants [rad] (:class:`BatchPickMap`)."""

    def impact_velocity(self) -> list[np.ndarray]:
        """Per loom, the velocity just before each impact [rad/s]."""
        return [np.array([r.velocity_before for r in rec]) for rec in self.impacts]


def _check(shafts: Sequence[ShaftParams], feedbacks: Sequence[FeedbackParams], n: int) -> None:
    if len(shafts) != n:
        raise ValueError('one ShaftParams per loom')
    rates = {f.control_rate for f in feedbacks}
    if len(rates) != 1:
        raise ValueError(f'the looms must share one control rate, not {sorted(rates)}')
    if any(f.encoder_counts for f in feedbacks):
        raise ValueError('run_batch has no sensor model: encoder_counts must be 0')
    if any(f.kalman_gain != 'steady' for f in feedbacks):
        raise ValueError('run_batch runs the steady-state Kalman gain only (kalman_gain steady)')
    if any(f.mode != 'closed_loop' for f in feedbacks):
        raise ValueError('run_batch runs the closed loop only')
    if any(s.run_up_time != 0.0 for s in shafts):
        raise ValueError('run_batch runs looms at constant speed (run_up_time = 0)')


class _MemoPlanner:
    """A planner that answers an input it has planned before with the same segment."""

    def __init__(self, planner: object) -> None:
        self._planner = planner
        self._memo: dict = {}

    def plan(self, start: RefPoint, target: RefPoint, t0: float, duration: float | None,
             tail: float = 0.0, head: float = 0.0) -> Segment:
        """Return :meth:`_Planner.plan` of the arguments, planned once."""
        key = (start, target, t0, duration, tail, head)
        hit = self._memo.get(key)
        if hit is None:
            if len(self._memo) > 100000:
                self._memo.clear()
            hit = self._memo[key] = self._planner.plan(start, target, t0, duration, tail,
                                                       head)
        return hit


class _SharedRises(DrrdGenerator):
    """A generator whose pick plans (rise and return from rest) come from a shared memo.

    The looms of a pick map start every pick from rest at the same shaft phase, so their
    rise and return plans are the same Ruckig segments: planned once, shared (and their
    pieces with them). Only the plans of :meth:`DrrdGenerator._start_rise` are shared; they
    are never changed afterwards (a re-plan or re-lock plans new segments).
    """

    def __init__(self, profile: ProfileParams, beater: BeaterParams, period: float,
                 memo: _MemoPlanner) -> None:
        super().__init__(profile, beater, period)
        self._memo = memo
        self._own = self._planner

    def _start_rise(self, t: float, t_r0: float, shaft_angle: float, speed: float) -> bool:
        self._planner = self._memo  # type: ignore[assignment]
        try:
            return super()._start_rise(t, t_r0, shaft_angle, speed)
        finally:
            self._planner = self._own


class _Looms:
    """The per-loom objects and constants of a batch, built once (the designs are slow).

    ``copies`` looms stand for each (beater, shaft, profile, feedback) given: they share its
    controller's constants (design, model) and have a generator and a model each (with
    ``share_rises``, generators that share their pick plans, :class:`_SharedRises`).
    ``check`` refuses a profile infeasible at a loom's speed (InfeasibleProfile), as the
    controller does; without it the caller has checked.
    """

    _COLUMNS = ('mp11', 'mp12', 'mp21', 'mp22', 'mg1', 'mg2', 'fell', 'limit', 'speed',
                'lp11', 'lp12', 'lp21', 'lp22', 'lg1', 'lg2', 'kt', 'kw', 'ku', 'kq', 'm11',
                'm12', 'm21', 'm22', 'int_limit', 'law_period', 'J', 'c', 'K', 'detect',
                'relock', 'back')

    def __init__(self, beaters: Sequence[BeaterParams], shafts: Sequence[ShaftParams],
                 profiles: Sequence[ProfileParams], feedbacks: Sequence[FeedbackParams],
                 sim_rate: float, copies: int = 1, share_rises: bool = False,
                 check: bool = True) -> None:
        T = feedbacks[0].period
        self.T = T
        self.rate = feedbacks[0].control_rate
        self.substeps = model_substeps(sim_rate, feedbacks[0])
        self.dt = T / self.substeps
        dt = self.dt
        with _shared_designs():
            ctrls = [BeatupController(b, p, f, shaft_speed=s.speed if check else None,
                                      learning=_NO_LEARNING)
                     for b, p, f, s in zip(beaters, profiles, feedbacks, shafts)]
        rep = [i for i in range(len(ctrls)) for _ in range(copies)]
        self.models = [LoomModel(beaters[i], shafts[i], dt) for i in rep]
        if not share_rises:
            self.gens = [c.generator for c in ctrls]
            self.counters = [c.counters for c in ctrls]
        else:
            memos: dict = {}
            for c in ctrls:
                memos.setdefault(c._profile, _MemoPlanner(c.generator._planner))
            self.gens = [_SharedRises(ctrls[i]._profile, ctrls[i]._beater, T,
                                      memos[ctrls[i]._profile]) for i in rep]
            self.counters = [{'impacts': 0, 'replans': 0, 'detected': 0} for _ in rep]
        self.pieces: dict | None = {} if share_rises else None
        laws = [c._law for c in ctrls]
        steps = [LoomModel(b, s, dt)._step for b, s in zip(beaters, shafts)]
        cols: dict[str, list[float]] = {
            'fell': [b.fell_position for b in beaters],
            'limit': [b.torque_limit for b in beaters],
            'speed': [s.speed for s in shafts],
            'int_limit': [x._int_limit for x in laws], 'law_period': [x._period for x in laws],
            'J': [c._J for c in ctrls], 'c': [c._c for c in ctrls], 'K': [c._K for c in ctrls],
            'detect': [f.impact_detection for f in feedbacks],
            'relock': [p.relock_tolerance for p in profiles],
            'back': [p.back_position for p in profiles]}
        for k in ('p11', 'p12', 'p21', 'p22', 'g1', 'g2'):
            cols['m' + k] = [getattr(x, k) for x in steps]
            cols['l' + k] = [getattr(x, '_' + k) for x in laws]
        for k in ('kt', 'kw', 'ku', 'kq', 'm11', 'm12', 'm21', 'm22'):
            cols[k] = [getattr(x, '_' + k) for x in laws]
        idx = np.array(rep, dtype=np.int64)
        self.columns = {k: np.array(cols[k], dtype=float)[idx] for k in self._COLUMNS}

    def __len__(self) -> int:
        return len(self.gens)

    def take(self, looms: np.ndarray) -> '_Looms':
        """Return the looms ``looms`` (indices) as a batch of their own (shared objects)."""
        out = object.__new__(_Looms)
        out.T, out.rate, out.substeps, out.dt = self.T, self.rate, self.substeps, self.dt
        out.models = [self.models[i] for i in looms]
        out.gens = [self.gens[i] for i in looms]
        out.counters = [self.counters[i] for i in looms]
        out.columns = {k: v[looms] for k, v in self.columns.items()}
        out.pieces = self.pieces
        return out


def run_batch(beaters: Sequence[BeaterParams], shafts: Sequence[ShaftParams],
              profiles: Sequence[ProfileParams] | None = None,
              feedbacks: Sequence[FeedbackParams] | None = None, picks: int = 100,
              sim_rate: float = 2000.0, record: bool = False,
              progress: Callable[[int, int], None] | None = None) -> BatchRun:
    """Run N looms (one per entry of ``beaters`` and ``shafts``) until each did ``picks``.

    Parameters are as for :func:`beatup_control.offline.run`, one per loom (``profiles``
    and ``feedbacks`` default to the defaults); every loom must share the control rate.
    ``record`` keeps the per-period arrays (memory: 5 × looms × periods floats).
    ``progress(done, total)`` is called about every 1000 periods with the looms done.
    """
    n = len(beaters)
    profiles = list(profiles) if profiles is not None else [ProfileParams()] * n
    feedbacks = list(feedbacks) if feedbacks is not None else [FeedbackParams()] * n
    _check(shafts, feedbacks, n)
    # Per-loom objects, used at events only; looms with the same beater and feedback share
    # one design (the design is the slow part of building a controller).
    t_build = time.perf_counter()
    looms = _Looms(beaters, shafts, profiles, feedbacks, sim_rate)
    return _step(looms, time.perf_counter() - t_build, picks=picks, record=record,
                 progress=progress)


class BatchPickMap:
    """The closed-loop pick map of N looms at once: re-armed at the section, one pick each.

    Parameters
    ----------
    beaters, profiles, feedbacks : sequences
        One per cell (``closed_loop`` feedbacks sharing one control rate).
    periods : sequence of int
        Control periods of each cell's pick (its loom speed is ``60 · control_rate /
        periods`` ppm).
    copies : int
        Looms per cell (e.g. 13: a state and its 12 central-difference neighbours); loom
        ``copies · i + j`` is copy j of cell i.
    sim_rate : float
        Model step rate [Hz].
    check : bool
        Refuse a cell whose profile is infeasible at its speed
        (:class:`~beatup_control.profile.InfeasibleProfile`); False when the caller checked.

    Notes
    -----
    Each call re-arms the looms it is given as :class:`beatup_control.stability.PickMap`
    re-arms its one loom: the model at time 0, shaft angle 0, with ``(θ, θ')``; the
    generator waiting for pick 0 from rest at ``back_position`` with the join hint; the law
    started, with the prior ``(θ̂⁻, θ̂'⁻)``, the integral ``I``, the delay state ``v`` and the
    torque being applied ``u_ff + v`` (``u_ff`` the dwell's held feedforward,
    ``K · back_position``). Then it steps them with :func:`run_batch`'s loop for exactly
    their ``periods`` control periods and returns the state at the next section.

    """

    def __init__(self, beaters: Sequence[BeaterParams], periods: Sequence[int],
                 profiles: Sequence[ProfileParams] | None = None,
                 feedbacks: Sequence[FeedbackParams] | None = None, copies: int = 1,
                 sim_rate: float = 2000.0, check: bool = True) -> None:
        n = len(beaters)
        profiles = list(profiles) if profiles is not None else [ProfileParams()] * n
        feedbacks = list(feedbacks) if feedbacks is not None else [FeedbackParams()] * n
        rate = feedbacks[0].control_rate
        shafts = [ShaftParams(picks_per_minute=60.0 * rate / int(m)) for m in periods]
        _check(shafts, feedbacks, n)
        t_build = time.perf_counter()
        self.copies = int(copies)
        self.cells = n
        self.looms = _Looms(beaters, shafts, profiles, feedbacks, sim_rate, self.copies,
                            share_rises=True, check=check)
        self.periods = np.repeat(np.asarray(periods, dtype=np.int64), self.copies)
        self.construct_seconds = time.perf_counter() - t_build
        col = self.looms.columns
        b, T = col['back'], self.looms.T
        #: The feedforward of the dwell (the torque fed forward at the section), per loom.
        self.dwell_feedforward = held_feedforward(col['J'], col['c'], col['K'], T, b, 0.0, b,
                                                  b, 0.0)

    #: Looms a batch at least, when a call is split by speed.
    GROUP = 4000

    def __len__(self) -> int:
        """Return the number of looms (cells × copies)."""
        return len(self.looms)

    def __call__(self, states: np.ndarray, hints: Sequence[tuple[float, float]],
                 looms: np.ndarray | None = None) -> BatchRun:
        """Return one pick of the looms ``looms`` (all by default) from ``states`` (L, 6).

        ``hints`` holds each loom's join hint. The returned :attr:`BatchRun.state` is the
        state at the next section, :attr:`BatchRun.hints` the hints after the pick,
        :attr:`BatchRun.impacts` the pick's impacts (times from its start).
        """
        idx = np.arange(len(self.looms)) if looms is None else np.asarray(looms, np.int64)
        states = np.asarray(states, dtype=float)
        if states.shape != (idx.size, 6):
            raise ValueError(f'the states must be ({idx.size}, 6), not {states.shape}')
        hints = list(hints)
        # Looms of similar speed together: a batch steps until its slowest loom is done.
        order = np.argsort(self.periods[idx], kind='stable')
        parts = [order] if idx.size < 2 * self.GROUP else np.array_split(
            order, idx.size // self.GROUP)
        runs = []
        for part in parts:
            sub = self.looms.take(idx[part])
            for g, a in zip(sub.gens, part):
                g.start(float(self.looms.columns['back'][idx[a]]))
                g._join_hint = (float(hints[a][0]), float(hints[a][1]))
            z = states[part]
            runs.append(_step(sub, 0.0, section=(z, self.dwell_feedforward[idx[part]] + z[:, 5],
                                                 self.periods[idx[part]])))
        return _merge(runs, parts, idx.size)


def _merge(runs: list[BatchRun], parts: list[np.ndarray], n: int) -> BatchRun:
    """Return the runs of the looms ``parts`` (indices into n) as one run, in loom order."""
    if len(runs) == 1 and np.array_equal(parts[0], np.arange(n)):
        return runs[0]
    impacts: list = [None] * n
    hints: list = [None] * n
    periods = np.zeros(n, dtype=np.int64)
    state = np.zeros((n, 6))
    clean = np.zeros(n, bool)
    peak = np.zeros(n)
    for r, part in zip(runs, parts):
        for j, a in enumerate(part):
            impacts[a] = r.impacts[j]
            hints[a] = r.hints[j]
        periods[part], state[part], clean[part], peak[part] = (r.periods, r.state, r.clean,
                                                               r.peak_theta)
    return BatchRun(impacts, periods, sum(r.simulated for r in runs), 0.0,
                    sum(r.loop_seconds for r in runs), state=state, hints=hints, clean=clean,
                    peak_theta=peak)


def _step(looms: _Looms, construct: float, picks: int | None = None, record: bool = False,
          progress: Callable[[int, int], None] | None = None,
          section: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> BatchRun:
    """Step ``looms`` as :func:`beatup_control.offline.run` steps one loom.

    From rest until each loom's shaft completed ``picks`` (:func:`run_batch`), or, with
    ``section = (states, applied, periods)``, from the section states (generators already
    started) for ``periods`` control periods each (:class:`BatchPickMap`).
    """
    n = len(looms)
    T, rate, substeps, dt = looms.T, looms.rate, looms.substeps, looms.dt
    models, gens, counters = looms.models, looms.gens, looms.counters
    pieces_cache = looms.pieces
    col = looms.columns
    # Model constants and state.
    mp11, mp12, mp21, mp22, mg1, mg2 = (col[k] for k in ('mp11', 'mp12', 'mp21', 'mp22',
                                                         'mg1', 'mg2'))
    fell, limit, speed = col['fell'], col['limit'], col['speed']
    angle = np.zeros(n)
    mtime = np.zeros(n)
    # Law constants (from each loom's own ControlLaw, as loaded from its design).
    lp11, lp12, lp21, lp22, lg1, lg2 = (col[k] for k in ('lp11', 'lp12', 'lp21', 'lp22',
                                                         'lg1', 'lg2'))
    kt, kw, ku, kq = col['kt'], col['kw'], col['ku'], col['kq']
    m11, m12, m21, m22 = col['m11'], col['m12'], col['m21'], col['m22']
    int_limit, law_period = col['int_limit'], col['law_period']
    J, c_, K = col['J'], col['c'], col['K']
    detect, relock = col['detect'], col['relock']
    th_hat = np.zeros(n)
    om_hat = np.zeros(n)
    innovation = np.zeros(n)
    if section is None:
        theta = np.zeros(n)
        omega = np.zeros(n)
        prior_t = np.zeros(n)
        prior_w = np.zeros(n)
        integral = np.zeros(n)
        fb_prev = np.zeros(n)
        applied = np.zeros(n)
        held = np.zeros(n)
        stop = None
        started = False
    else:
        z, applied, stop = section
        theta, omega, prior_t, prior_w, integral, fb_prev = (z[:, j].copy() for j in range(6))
        held = applied.copy()
        started = True
        out_state = np.full((n, 6), np.nan)
        out_hints: list[tuple[float, float]] = [(0.0, 0.0)] * n
        clean = np.ones(n, bool)
        peak = np.full(n, -_INF)
    # Controller bookkeeping.
    last_replan = np.full(n, -_INF)
    pending_impacts: list[list[ImpactRecord]] = [[] for _ in range(n)]
    queued: list[list[ImpactRecord]] = [[] for _ in range(n)]
    has_queued = np.zeros(n, bool)
    has_pending = np.zeros(n, bool)
    impacts: list[list[ImpactRecord]] = [[] for _ in range(n)]
    version = np.full(n, -1, dtype=np.int64)
    c_version = np.full(n, -2, dtype=np.int64)
    c_r2 = np.zeros((3, n))
    c_r1 = np.zeros((3, n))
    table = PieceTable(n)
    # Schedule state mirrored from the generators for the vectorised event tests.
    angles = np.zeros((3, n))
    stage = np.zeros(n, dtype=np.int64)
    rise_t1 = np.full(n, _INF)
    ret_t1 = np.full(n, _INF)
    over_t1 = np.full(n, _INF)
    has_over = np.zeros(n, bool)

    def sync(i: int) -> None:
        g = gens[i]
        stage[i] = g._stage  # rise -> return changes no version
        angles[:, i] = g._angles
        if g.version == version[i]:
            return
        version[i] = g.version
        table.set(i, tracked_pieces(g, pieces_cache))
        rise_t1[i] = g._rise.t1 if g._rise is not None else _INF
        ret_t1[i] = g._ret.t1 if g._ret is not None else _INF
        has_over[i] = g._override is not None
        over_t1[i] = g._override.t1 if g._override is not None else _INF

    t_loop = time.perf_counter()
    done = np.zeros(n, bool)
    periods = np.zeros(n, dtype=np.int64)
    rows: list[np.ndarray] = []
    k = 0
    while True:
        stamp = k / rate  # as offline.run: the ROS stamp k * period_ns / 1e9
        if stop is not None:
            # The next section: a loom that ran its pick keeps the state it reached.
            ending = ~done & (stop <= k)
            if ending.any():
                out_state[ending] = np.column_stack(
                    [theta, omega, prior_t, prior_w, integral, fb_prev])[ending]
                clean[ending] = ~has_queued[ending]
                for i in np.nonzero(ending)[0]:
                    out_hints[i] = tuple(gens[i]._join_hint)
                done |= ending
                if done.all():
                    break
        active = ~done
        # 1. The impact records of the last period, before the state (impacts_first).
        for i in np.nonzero(has_queued & active)[0]:
            has_queued[i] = False
            for record in queued[i]:
                counters[i]['impacts'] += 1
                if 0.0 <= last_replan[i] - record.time <= T * (1.0 + 1e-9):
                    continue  # already re-planned from the state
                pending_impacts[i].append(record)
                has_pending[i] = True
            queued[i] = []
        # 2. The controller update: observe.
        if not started:
            th_hat[:] = prior_t[:] = theta
            om_hat[:] = prior_w[:] = omega
            th, om = theta.copy(), omega.copy()
            for i in range(n):
                gens[i].start(float(th[i]))
            started = True
        else:
            rt, rw = theta - prior_t, omega - prior_w
            innovation = rw
            th_hat = prior_t + m11 * rt + m12 * rw
            om_hat = prior_w + m21 * rt + m22 * rw
            th, om = th_hat, om_hat
        if stop is not None:
            peak = np.where(active & (theta > peak), theta, peak)
        # advance(): only looms with something to do call their generator.
        t_r0 = stamp + (angles[0] - angle) / speed
        need = (stage == 1) & (t_r0 <= stamp + RISE_LEAD * T) | (k == 0)  # k = 0: the pick
        need |= (stage == 2) & (stamp >= rise_t1)
        need |= (stage == 3) & (stamp >= ret_t1)
        need |= has_over & (stamp >= over_t1)
        # A window end drifting from the shaft (a re-lock): let the generator check.
        need |= (stage == 2) & (np.abs(stamp + (angles[1] - angle) / speed - rise_t1)
                                > 0.5 * relock)
        need |= (stage == 3) & (np.abs(stamp + (angles[2] - angle) / speed - ret_t1)
                                > 0.5 * relock)
        need &= active
        for i in np.nonzero(need)[0]:
            gens[i].advance(stamp, float(angle[i]), float(speed[i]))
            sync(i)
        # Impacts: a record due, or one inferred from the velocity innovation.
        replan = np.zeros(n, bool)
        for i in np.nonzero(has_pending & active)[0]:
            q = pending_impacts[i]
            if q[0].time <= stamp + 1e-12:
                while q and q[0].time <= stamp + 1e-12:
                    q.pop(0)
                replan[i] = True
                has_pending[i] = bool(q)
        near = fell - (np.abs(om) + np.abs(innovation)) * T - 2e-3
        inferred = (~replan & (innovation < -detect) & (th > near)
                    & ((stage == 2) | (stage == 3)) & active)
        if inferred.any():
            for i in np.nonzero(inferred)[0]:
                counters[i]['detected'] += 1
        replan |= inferred
        if replan.any():
            th_hat = np.where(replan, theta, th_hat)
            om_hat = np.where(replan, omega, om_hat)
            th, om = th_hat, om_hat
            last_replan = np.where(replan, stamp, last_replan)
            # law.predict() from the estimate and the torque being applied.
            pth, pom = zoh_predict(lp11, lp12, lp21, lp22, lg1, lg2, th_hat, om_hat, applied)
            acc = (applied - c_ * pom - K * pth) / J
            for i in np.nonzero(replan)[0]:
                counters[i]['replans'] += 1
                gens[i].replan(stamp + T, float(pth[i]), float(pom[i]), float(acc[i]),
                               float(speed[i]))
                sync(i)
            fb_prev = np.where(replan, 0.0, fb_prev)
        # References at t, t + T, t + 1.5 T, t + 2 T, with the controller's cache.
        t1, t2 = stamp + T, stamp + 2.0 * T
        same = c_version == version
        reuse = same if k > 0 else np.zeros(n, bool)  # the cached t + 2T of the last update
        r1, rm, r2, ref = table.at_times((t1, stamp + 1.5 * T, t2, stamp))
        if reuse.any():
            r1[:, reuse] = c_r2[:, reuse]
        ff = held_feedforward(J, c_, K, T, r1[0], r1[1], rm[0], r2[0], r2[1])
        reuse1 = reuse  # ... and its t + T (the reference at the stamp)
        if reuse1.any():
            ref[:, reuse1] = c_r1[:, reuse1]
        if replan.any():
            ref[0] = np.where(replan, th_hat, ref[0])
            ref[1] = np.where(replan, om_hat, ref[1])
        c_version = version.copy()
        c_r1, c_r2 = r1, r2
        # law.command(), closed loop, on arrays.
        et = th_hat - ref[0]
        ew = om_hat - ref[1]
        states = -(kt * et + kw * ew + ku * fb_prev)
        raw = ff + states + integral
        u = np.where(raw > limit, limit, np.where(raw < -limit, -limit, raw))
        step = -kq * law_period * et
        clamp = ((raw > limit) & (step > 0.0)) | ((raw < -limit) & (step < 0.0))
        step = np.where(clamp, 0.0, step)
        new = integral + step
        grow = ((new > int_limit) | (new < -int_limit)) & (np.abs(new) > np.abs(integral))
        new = np.where(grow, np.where(np.abs(integral) > int_limit, integral,
                                      np.where(new > 0.0, int_limit, -int_limit)), new)
        integral = new
        fb_prev = u - ff
        prior_t, prior_w = zoh_predict(lp11, lp12, lp21, lp22, lg1, lg2, th_hat, om_hat,
                                       applied)
        applied = u
        # Record state k; a loom whose shaft completed its picks stops after this sample.
        if record:
            rows.append(np.stack([np.where(active, theta, np.nan),
                                  np.where(active, omega, np.nan),
                                  np.where(active, u, np.nan),
                                  np.where(active, held, np.nan),
                                  np.where(active, ref[0], np.nan)]))
        periods += active
        if picks is not None:
            finished = active & (np.floor_divide(angle, 2.0 * math.pi) >= picks)
            done |= finished
            if done.all():
                break
        # 3. The model steps k -> k+1 with command k-1 held; command k is kept.
        torque = np.where(held > limit, limit, np.where(held < -limit, -limit, held))
        for _ in range(substeps):
            th1 = mp11 * theta + mp12 * omega + mg1 * torque
            om1 = mp21 * theta + mp22 * omega + mg2 * torque
            cross = (th1 > fell) & ~done  # at or past the fell: the model's own code
            if cross.any():
                for i in np.nonzero(cross)[0]:
                    m = models[i]
                    m.theta, m.omega, m.time = float(theta[i]), float(omega[i]), float(mtime[i])
                    m.shaft.angle = float(angle[i])
                    m.applied_torque = float(torque[i])
                    records = m._advance_beater(float(torque[i]), dt)
                    th1[i], om1[i] = m.theta, m.omega
                    if records:
                        queued[i].extend(records)
                        impacts[i].extend(records)
                        has_queued[i] = True
            theta = np.where(done, theta, th1)
            omega = np.where(done, omega, om1)
            angle = np.where(done, angle, angle + speed * dt)
            mtime = np.where(done, mtime, mtime + dt)
        held = u
        k += 1
        if progress is not None and k % 1000 == 0:
            progress(int(done.sum()), n)
    loop = time.perf_counter() - t_loop
    if progress is not None:
        progress(n, n)
    arrays: dict = {}
    if record:
        data = np.stack(rows, axis=2)  # (5, looms, periods)
        arrays = dict(theta=data[0], omega=data[1], command=data[2], torque=data[3],
                      reference_position=data[4])
    if section is not None:
        arrays.update(state=out_state, hints=out_hints, clean=clean, peak_theta=peak)
    return BatchRun(impacts, periods, float(periods.sum() * T), construct, loop, **arrays)


@contextlib.contextmanager
def _shared_designs() -> Iterator[None]:
    """Let controllers built inside share the design of equal (beater, feedback) pairs."""
    original = _controller.design
    cache: dict = {}

    def shared(beater: BeaterParams, feedback: FeedbackParams):  # noqa: ANN202
        key = (beater, feedback)
        if key not in cache:
            cache[key] = original(beater, feedback)
        return cache[key]

    _controller.design = shared
    try:
        yield
    finally:
        _controller.design = original
