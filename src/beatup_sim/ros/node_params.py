"""Parameters of the loom node itself: clock mode, rates, watchdog, sensor realism.

The physics lives in :class:`beatup_sim.model.BeaterParams` and
:class:`beatup_sim.model.ShaftParams`; :class:`LoomNodeParams` holds what only the ROS node
needs. Like every parameter set of the project it is a frozen dataclass built with
:func:`beatup_common.schema.param`, so the node declares its ROS parameters from it and the
table of docs/nodes.md is rendered from it.

This module imports nothing from ROS.
"""

from __future__ import annotations

import dataclasses
from fractions import Fraction
from typing import Any

from beatup_common.realtime import (
    check_slice,
    cpu_affinity_param,
    lock_memory_param,
    scheduler_slice_param,
    thread_priority_param,
)
from beatup_common.schema import ParameterError, markdown_table, param, validate
from beatup_sim.model import BeaterParams, ShaftParams

__all__ = ['LoomNodeParams', 'MODES', 'substeps', 'period_ns', 'offset_ns', 'check_groups',
           'parameter_table']

#: The clock modes of the loom node.
MODES = ('realtime', 'lockstep')


def substeps(sim_rate: float, state_rate: float) -> int | None:
    """Return ``sim_rate / state_rate`` when it is a whole number >= 1, else None."""
    ratio = sim_rate / state_rate
    n = round(ratio)
    if n < 1 or abs(ratio - n) > 1e-9 * ratio:
        return None
    return n


@dataclasses.dataclass(frozen=True)
class LoomNodeParams:
    """Parameters of the ``loom_sim`` node (clock, rates, supervision, sensor realism)."""

    mode: str = param(
        'realtime', '', 'Clock mode: realtime (wall clock) or lockstep (one control period '
        'per command, publishes /clock)', choices=MODES)
    sim_rate: float = param(
        2000.0, 'Hz', 'Rate at which the model is stepped; an integer multiple of state_rate',
        low=10.0, high=100000.0)
    state_rate: float = param(
        1000.0, 'Hz', 'Control rate: joint_states published and one command applied per '
        'period T = 1/state_rate', low=1.0, high=10000.0)
    command_timeout: float = param(
        0.003, 's', 'Watchdog: the drive brakes when the last good command is older than this '
        'and than its forecast entries cover; older commands are refused as stale (realtime)',
        low=0.001, high=10.0, live=True)
    safe_torque: float = param(
        0.0, 'N*m', 'Torque applied while the watchdog is tripped or before the first command',
        low=-1e4, high=1e4, live=True)
    safe_damping: float = param(
        5.0, 'N*m*s/rad', 'While the watchdog is tripped the drive brakes: torque = '
        'safe_torque - safe_damping * beater velocity, clipped to torque_limit, at every model '
        'step (0: safe_torque alone)', low=0.0, high=1e4, live=True)
    max_command: float = param(
        1000.0, 'N*m', 'Commands with |effort| above this are refused as implausible; between '
        'torque_limit and this they are saturated to torque_limit', low=0.01, high=1e9)
    encoder_counts: int = param(
        0, 'counts/rev', 'Beater encoder resolution; the reported angle is floored to a count '
        '(0: exact)', low=0, high=2**30, live=True)
    velocity_noise: float = param(
        0.0, 'rad/s', 'Standard deviation of the Gaussian noise on the reported beater '
        'velocity (0: exact)', low=0.0, high=100.0, live=True)
    seed: int = param(
        0, '', 'Seed of the velocity-noise generator (numpy default_rng)', low=0,
        high=2**31 - 1)
    drop_states: float = param(
        0.0, '', 'Fault injection: share of joint_states messages not published (seeded by '
        'drop_seed; the first state is always sent). In lockstep a dropped state is stepped '
        'past at once with the held command, as a realtime loom does at the deadline',
        low=0.0, high=0.9, live=True)
    drop_seed: int = param(
        1, '', 'Seed of the drop_states generator', low=0, high=2**31 - 1)
    diagnostics_rate: float = param(
        1.0, 'Hz', 'Rate of the /diagnostics status', low=0.1, high=100.0)
    max_catch_up: int = param(
        10, 'periods', 'Realtime: control periods stepped and published in one timer tick to '
        'catch up a late tick; a larger lag (a stall) is integrated in full with what the '
        'drive applies, and only its last state is published (an overrun; the unpublished '
        'states count as skipped_periods)', low=1, high=10000)
    drop_commands: int = param(
        0, 'periods', 'Fault injection: lose runs of this many consecutive commands, one run '
        'every drop_commands_every periods (0: none); the drive goes on with what it holds',
        low=0, high=1000, live=True)
    drop_commands_every: int = param(
        211, 'periods', 'Period of the drop_commands runs (not a multiple of the pick, so that '
        'the runs try every phase)', low=2, high=10**9, live=True)
    start_on_command: bool = param(
        False, '', 'Realtime: the loom stands still (shaft and beater at rest, states '
        'published) until the first good command arrives, then runs up from rest, as a drive '
        'enabled by its controller; false: it runs up at once. Lockstep always waits for its '
        'first command')
    lockstep_resend: float = param(
        0.5, 's', 'Lockstep: the awaited state and /clock are published again after waiting '
        'this long (for late subscribers)', low=0.01, high=60.0)
    thread_priority: int = thread_priority_param()
    cpu_affinity: int = cpu_affinity_param()
    lock_memory: bool = lock_memory_param()
    scheduler_slice: int = scheduler_slice_param()

    def __post_init__(self) -> None:  # noqa: D105
        validate(self)

    def _check(self) -> None:
        check_slice(self.scheduler_slice)
        if self.drop_commands >= self.drop_commands_every:
            raise ParameterError(
                'drop_commands', f'{self.drop_commands!r} periods is not below '
                f'drop_commands_every {self.drop_commands_every!r}')
        if substeps(self.sim_rate, self.state_rate) is None:
            raise ParameterError(
                'sim_rate', f'{self.sim_rate!r} Hz is not an integer multiple of state_rate '
                f'{self.state_rate!r} Hz; allowed n*state_rate, n = 1, 2, ...')

    @property
    def substeps(self) -> int:
        """Model steps per control period, ``sim_rate / state_rate``."""
        n = substeps(self.sim_rate, self.state_rate)
        assert n is not None  # guaranteed by _check
        return n



def period_ns(state_rate: float) -> Fraction:
    """Return the control period ``1e9 / state_rate`` [ns] as an exact fraction."""
    return Fraction(10**9) / Fraction(state_rate)


def offset_ns(k: int, period: Fraction) -> int:
    """Return ``k`` periods in whole nanoseconds, rounded, by exact integer arithmetic.

    Stamps built as ``start + offset_ns(k, period)`` never drift however long the loom runs.
    """
    num, den = period.numerator, period.denominator
    return (2 * k * num + den) // (2 * den)


def check_groups(groups: dict[str, Any]) -> None:
    """Check the loom node's parameter groups against each other; raise ParameterError.

    ``groups`` maps ``'beater'``, ``'shaft'`` and ``'node'`` to :class:`BeaterParams`,
    :class:`ShaftParams` and :class:`LoomNodeParams`.
    """
    beater, node = groups['beater'], groups['node']
    limit = beater.torque_limit
    if abs(node.safe_torque) > limit:
        raise ParameterError(
            'safe_torque', f'{node.safe_torque!r} N*m exceeds torque_limit {limit!r} N*m; '
            f'allowed [-torque_limit, torque_limit] N*m')
    if node.max_command < limit:
        raise ParameterError(
            'max_command', f'{node.max_command!r} N*m is below torque_limit {limit!r} N*m; '
            f'allowed [torque_limit, 1e+09] N*m')


def parameter_table() -> str:
    """Return the markdown table of every ``loom_sim`` parameter (docs/nodes.md holds it).

    Regenerate with ``python -c 'from beatup_sim.ros.node_params import parameter_table as t;
    print(t())'``; ``tests/test_sim_params.py`` fails when the docs/nodes.md copy is out of date.
    """
    return markdown_table(BeaterParams, ShaftParams, LoomNodeParams)
