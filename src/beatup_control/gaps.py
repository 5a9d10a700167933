"""Late and lost commands at every phase of a pick: what the forecast entries buy.

Each ``joint_commands`` message can carry the torques the controller predicts for the next
periods (``command_horizon`` entries, :meth:`BeatupController.forecast`, docs/CONTRACT.md).
When the next commands are late or lost the loom applies them in turn, holds the last entry
while the watchdog's ``command_timeout`` allows, and then brakes
(:func:`beatup_sim.faults.drive_torque`). :func:`command_gaps` replays exactly that without
ROS (the offline loop of :mod:`beatup_control.offline` with ``lose``, which a lockstep loom
with ``drop_commands`` equals): the closed loop runs up to a steady pick, then the commands
answering ``gap`` consecutive states from a given phase of the pick never reach the drive,
and the picks that follow are measured. Every phase of the pick is tried.

A late command is a lost one as far as the drive is concerned: it takes the latest command
that has arrived, at the offset of the period (a command late by ``d`` periods is applied
from its entry ``d``), so a burst of ``g`` late commands overtaken by a fresh one is a gap
of ``g``.

``bench/command_gaps.py`` sweeps the gap, the horizon and the speed and writes the table of
docs/realtime.md (``--realtime``: the same gaps injected into a realtime loom);
``tests/test_realtime.py`` holds a sample of phases to the same bounds.

This module imports nothing from ROS.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses

import numpy as np

from beatup_control.offline import SensorLike, run
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_sim.faults import GapInjector, hold_limit
from beatup_sim.model import BeaterParams, ShaftParams

__all__ = ['GapResult', 'command_gaps']


@dataclasses.dataclass(frozen=True)
class GapResult:
    """One gap length and horizon, tried at each phase of a pick (one entry per phase)."""

    gap: int
    """Consecutive commands lost."""
    horizon: int
    """Forecast entries each command carried."""
    braked: bool
    """True when the gap outlasts what the drive holds, so that the watchdog brakes."""
    phase: np.ndarray
    """Period of the pick at whose state the gap starts (0 = pick start)."""
    impact_error: np.ndarray
    """Largest ``|impact velocity / set point - 1|`` over the picks measured."""
    settling_time: np.ndarray
    """Largest post-impact settling time over the picks measured [s]."""
    nominal_settling: float
    """Settling time of the same picks without a gap [s]."""
    nominal_error: float
    """``|impact velocity / set point - 1|`` without a gap."""

    @property
    def worst_error(self) -> float:
        """Largest impact-velocity error over every phase (a fraction)."""
        return float(self.impact_error.max())


def command_gaps(gap: int, horizon: int, *, beater: BeaterParams | None = None,
                 shaft: ShaftParams | None = None, profile: ProfileParams | None = None,
                 feedback: FeedbackParams | None = None, command_timeout: float = 0.003,
                 warm_picks: int = 3, measured_picks: int = 2,
                 phases: slice | None = None,
                 learning: LearningParams | None = None,
                 controller_beater: BeaterParams | None = None,
                 sensor: Callable[[], SensorLike] | None = None) -> GapResult:
    """Lose ``gap`` commands from each phase of pick ``warm_picks``; see the module docstring.

    The picks ``warm_picks`` to ``warm_picks + measured_picks - 1`` are measured (a gap late
    in a pick shows in the next). ``command_timeout`` and the brake are the loom node's
    defaults unless given, and so is the controller's learning (``learning``: on).
    ``beater`` is the loom's truth and ``controller_beater`` what the controller is told
    (default: the truth); ``sensor`` makes the sensor of each run (e.g. a seeded
    ``beatup_sim.sensor.Sensor``, the same seed each time, so that every run sees the same
    noise; default: the exact state).
    """
    beater = beater or BeaterParams()
    shaft = shaft or ShaftParams()
    profile = profile or ProfileParams()
    feedback = feedback or FeedbackParams()
    T = feedback.period
    per_pick = round(60.0 / shaft.picks_per_minute / T)
    picks = warm_picks + measured_picks
    target = profile.beat_up_velocity
    measured = slice(warm_picks, picks)

    def measure(lose: GapInjector | None) -> tuple[float, float]:
        r = run(beater, shaft, profile, feedback, picks=picks, horizon=horizon, lose=lose,
                command_timeout=command_timeout, learning=learning,
                controller_beater=controller_beater,
                sensor=None if sensor is None else sensor())
        m = r.metrics()
        v = m.impact_velocity[measured]
        err = float(np.nanmax(np.abs(v / target - 1.0))) if v.size else float('nan')
        return err, float(np.nanmax(m.settling_time[measured]))

    nominal_error, nominal_settling = measure(None)
    chosen = range(per_pick)[phases or slice(None)]
    errors = np.zeros(len(chosen))
    settle = np.zeros(len(chosen))
    for i, j in enumerate(chosen):
        errors[i], settle[i] = measure(GapInjector(gap, 10**9, warm_picks * per_pick + j))
    held = hold_limit(round(command_timeout * 1e9), round(T * 1e9))
    return GapResult(gap, horizon, gap > max(horizon, held), np.asarray(list(chosen)), errors,
                     settle, nominal_settling, nominal_error)
