"""What the loom does when its controller falls silent: the worst case over the pick.

The loom node's watchdog (``beatup_sim.ros.node``, realtime) keeps applying the last good command
while it is at most ``command_timeout`` older than the state being produced, then brakes:
``safe_torque - safe_damping θ'`` clipped to the torque limit at every model step
(:func:`beatup_sim.faults.brake_torque`). :func:`controller_loss` replays exactly that, without
ROS: the closed loop runs up to a steady pick, the controller goes silent after answering the
state of a given phase, and the beater is followed until it rests. Every phase of one pick is
tried, so the result is the worst case, not a lucky instant.

The node judges each period by the stamp at its end: with the last command answering state
``L`` (stamped ``L T``), the period from state ``m`` to ``m + 1`` is braked once
``(m + 1 - L) T > command_timeout``. The command is meant for the period from ``L + 1``; it
is applied there and for ``floor(command_timeout / T) - 2`` periods more, so
:func:`held_periods` gives 2 at 3 ms and 1 kHz, and the brake starts ``command_timeout`` after
the last command's stamp (the watchdog's "within ``command_timeout`` plus one period" is when
the state reports it).

``bench/faults.py`` sweeps the timeout and the brake and draws the figure of
docs/faults.md; ``tests/test_faults.py`` holds the defaults to the bound this gives.

This module imports nothing from ROS.
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np

from beatup_control.controller import BeatupController
from beatup_control.offline import model_substeps
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_sim.faults import brake_torque
from beatup_sim.model import BeaterParams, LoomModel, ShaftParams

__all__ = ['LossResult', 'controller_loss', 'held_periods']

#: |θ'| below which the beater counts as at rest [rad/s].
REST_VELOCITY = 1e-3


def held_periods(command_timeout: float, period: float) -> int:
    """Return the periods the last command is applied for, its own included (module docstring)."""
    return max(0, int(math.floor(command_timeout / period * (1.0 + 1e-12))) - 1)


@dataclasses.dataclass(frozen=True)
class LossResult:
    """The controller lost at each phase of one pick (one entry per control period)."""

    phase: np.ndarray
    """Period of the pick after whose state the controller fell silent (0 = pick start)."""
    worst_impact: np.ndarray
    """Largest |impact velocity| after the loss [rad/s] (0: no impact)."""
    impacts: np.ndarray
    """Impacts after the loss."""
    rest_time: np.ndarray
    """Time from the loss until |θ'| stays below :data:`REST_VELOCITY` [s] (inf: not within
    the window)."""
    nominal_impact: float
    """|impact velocity| of the controlled pick before [rad/s]."""
    held: int
    """Periods the last command was applied for (its own included) before the brake."""

    @property
    def worst(self) -> float:
        """Largest impact velocity over every phase [rad/s]."""
        return float(self.worst_impact.max())


def controller_loss(beater: BeaterParams | None = None, shaft: ShaftParams | None = None,
                    profile: ProfileParams | None = None,
                    feedback: FeedbackParams | None = None, *, command_timeout: float = 0.003,
                    safe_torque: float = 0.0, safe_damping: float = 5.0,
                    warm_picks: int = 3, window: float = 1.5, sim_rate: float = 2000.0,
                    phases: slice | None = None) -> LossResult:
    """Lose the controller after each state of pick ``warm_picks``; see the module docstring.

    Parameters
    ----------
    beater, shaft, profile, feedback
        Parameter sets (defaults when None); the shaft runs at full speed from the start.
    command_timeout, safe_torque, safe_damping
        The loom node's watchdog and brake (``LoomNodeParams``).
    warm_picks : int
        Controlled picks before the one whose phases are tried.
    window : float
        How long the beater is followed after the loss [s].
    sim_rate : float
        Model step rate [Hz], an integer multiple of the control rate.
    phases : slice, optional
        Which periods of the pick to try (all by default).

    """
    beater = beater or BeaterParams()
    shaft = shaft or ShaftParams()
    profile = profile or ProfileParams()
    feedback = feedback or FeedbackParams()
    T = feedback.period
    substeps = model_substeps(sim_rate, feedback)
    per_pick = round(60.0 / shaft.picks_per_minute / T)
    model = LoomModel(beater, shaft, T / substeps)
    ctrl = BeatupController(beater, profile, feedback, shaft_speed=shaft.speed)
    ctrl.start()
    first = warm_picks * per_pick
    # The controlled loop up to the tried pick, keeping (model, last command) at each state.
    snapshots: list[tuple[LoomModel, float]] = []  # (model at state k, command k - 1)
    held = 0.0
    nominal = math.nan
    pending: list = []
    for k in range(first + per_pick):
        for record in pending:
            ctrl.on_impact(record)
        torque = ctrl.update(k * T, model.theta, model.omega, model.shaft.angle,
                             model.shaft.speed).torque
        if k >= first:
            snapshots.append((copy.deepcopy(model), held))
        pending = []
        for _ in range(substeps):
            pending.extend(model.step(held))
        if pending and k >= first:
            nominal = abs(pending[0].velocity_before)  # the tried pick's impact
        held = torque
    hold = held_periods(command_timeout, T)
    limit = beater.torque_limit
    steps = round(window / T)
    chosen = range(per_pick)[phases or slice(None)]
    worst = np.zeros(len(chosen))
    count = np.zeros(len(chosen), dtype=np.int64)
    rest = np.full(len(chosen), math.inf)
    for i, j in enumerate(chosen):
        # Silent after answering state first + j - 1: over the period from state first + j
        # the drive applies that answer (held[j], the command of the state before).
        m, last = snapshots[j]
        m = copy.deepcopy(m)
        moving_since = 0
        for n in range(steps):
            braking = n >= hold
            for _ in range(substeps):
                u = brake_torque(m.omega, safe_torque, safe_damping, limit) if braking else last
                for record in m.step(u):
                    count[i] += 1
                    worst[i] = max(worst[i], abs(record.velocity_before))
            if abs(m.omega) >= REST_VELOCITY:
                moving_since = n + 1
        if moving_since < steps:
            rest[i] = moving_since * T
    return LossResult(np.asarray(list(chosen)), worst, count, rest, nominal, hold)
