"""Decoding and validation of JointState messages, rejection counters, diagnostics.

Shared by the loom node (which decodes ``joint_commands``) and the controller node (which
decodes ``joint_states``). The checks are pure functions on names, arrays and integer
nanosecond stamps that return a value or a :class:`Rejection` (a reason from
:data:`REASONS` and a sentence for humans), so they are tested without rclpy; thin wrappers
(:func:`decode_command`, :func:`decode_state`) apply them to a ``sensor_msgs/JointState``.
A refused message is never integrated: the caller counts it (:class:`RejectionCounter`) and
carries on.

What is refused, by reason (the first failing check wins, in this order):

=================== =====================================================================
``unknown_joint``   a name the receiver does not know (commands only name ``beater_joint``;
                    a state may carry extra joints, which are ignored)
``duplicate_joint`` a joint named twice
``missing_joint``   a required joint is absent (an empty message included)
``length_mismatch`` an array neither empty nor as long as ``name`` (or a required array
                    empty: ``effort`` of a command, ``position``/``velocity`` of a state)
``non_finite``      NaN or inf in a value that is used
``huge``            a command with ``|effort| > max_effort`` (implausible: refused, not
                    saturated); ``torque_limit < |effort| <= max_effort`` is saturated to
                    ``±torque_limit`` and accepted (``Command.clamped``); a state with
                    ``|beater position| > max_position``, a velocity above
                    ``max_velocity`` or ``|shaft angle| >`` :data:`MAX_SHAFT_ANGLE`
``future_stamp``    stamped after the receiver's clock (plus ``max_ahead_ns``), or in
                    lockstep after the awaited stamp
``stale``           older than ``max_age_ns`` relative to the receiver's clock, older than
                    the last accepted message, or in lockstep before the awaited stamp
``duplicate``       lockstep: a second answer to the state already stepped
=================== =====================================================================

:class:`Watchdog` tracks the age of the last good message, and :func:`diagnostic_status`
builds the ``diagnostic_msgs/DiagnosticStatus`` both nodes publish.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
import math
from typing import Any, NamedTuple

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from beatup_common.interfaces import BEATER_JOINT, SHAFT_JOINT, STATE_JOINTS

__all__ = [
    'UNKNOWN_JOINT', 'DUPLICATE_JOINT', 'MISSING_JOINT', 'LENGTH_MISMATCH', 'NON_FINITE',
    'HUGE', 'FUTURE_STAMP', 'STALE', 'DUPLICATE', 'REASONS',
    'Rejection', 'Command', 'LoomState',
    'check_joint_names', 'check_lengths', 'check_finite', 'check_stamp',
    'check_awaited_stamp', 'limit_effort', 'command_from_arrays', 'state_from_arrays',
    'stamp_to_ns', 'ns_to_stamp', 'decode_command', 'decode_state',
    'new_state_message', 'fill_state', 'new_command_message', 'fill_command',
    'new_reference_message', 'fill_reference',
    'RejectionCounter', 'Watchdog', 'LEVELS', 'diagnostic_status', 'format_value',
    'MAX_SHAFT_ANGLE', 'check_plausible_state', 'MAX_HORIZON', 'horizon_joint',
]

UNKNOWN_JOINT = 'unknown_joint'
DUPLICATE_JOINT = 'duplicate_joint'
MISSING_JOINT = 'missing_joint'
LENGTH_MISMATCH = 'length_mismatch'
NON_FINITE = 'non_finite'
HUGE = 'huge'
FUTURE_STAMP = 'future_stamp'
STALE = 'stale'
DUPLICATE = 'duplicate'
#: Largest plausible |unwrapped shaft angle| [rad]: beyond it a double resolves the shaft
#: phase to worse than 1.2e-4 rad (its spacing at 1e12 rad), so a pick cannot be located.
MAX_SHAFT_ANGLE = 1e12
#: Most forecast entries a command may carry (``beater_joint/+1`` ... ``/+MAX_HORIZON``).
MAX_HORIZON = 100
#: Every rejection reason, in the order the checks run.
REASONS = (UNKNOWN_JOINT, DUPLICATE_JOINT, MISSING_JOINT, LENGTH_MISMATCH, NON_FINITE, HUGE,
           FUTURE_STAMP, STALE, DUPLICATE)


class Rejection(NamedTuple):
    """Why a message was refused: a reason from :data:`REASONS` and a sentence."""

    reason: str
    detail: str

    def __str__(self) -> str:  # noqa: D105
        return f'{self.reason}: {self.detail}'


class Command(NamedTuple):
    """A good effort command for one joint."""

    torque: float
    """Torque to apply [N*m], saturated to ``±torque_limit``."""
    requested: float
    """Torque as received [N*m]."""
    stamp_ns: int
    """``header.stamp`` [ns]: the stamp of the state the command answers."""
    clamped: bool
    """True when ``requested`` exceeded the torque limit or a forecast entry did, saturated."""
    horizon: tuple[float, ...] = ()
    """Forecast torques [N*m] for the periods after the command's own, in order (entries
    ``beater_joint/+1``, ``/+2``, ...), saturated like ``torque``; empty for a plain command
    (docs/CONTRACT.md, "Late commands")."""


class LoomState(NamedTuple):
    """The loom's state as ``joint_states`` reports it."""

    beater_position: float
    """Beater angle θ [rad]."""
    beater_velocity: float
    """Beater velocity θ' [rad/s]."""
    beater_effort: float
    """Torque applied over the step that ended in this state [N*m] (NaN when not sent)."""
    shaft_position: float
    """Unwrapped main-shaft angle [rad]; pick number = floor(angle / 2π)."""
    shaft_velocity: float
    """Main-shaft speed [rad/s]."""
    stamp_ns: int
    """``header.stamp`` [ns]."""


# -- pure checks ------------------------------------------------------------------------


def check_joint_names(names: Sequence[str], *, required: Sequence[str],
                      allowed: Sequence[str] | None = None) -> dict[str, int] | Rejection:
    """Return the index of each required joint in ``names``, or a Rejection.

    Parameters
    ----------
    names : sequence of str
        ``JointState.name``.
    required : sequence of str
        Joints that must be present.
    allowed : sequence of str, optional
        When given, any other name is refused as ``unknown_joint``; when None, extra names
        are ignored.

    """
    if allowed is not None:
        # Every name first, then duplicates: the order of the reasons in the module table.
        for name in names:
            if name not in allowed:
                return Rejection(UNKNOWN_JOINT, f'unknown joint {name!r}; expected '
                                 f'{", ".join(allowed)}')
    index: dict[str, int] = {}
    for i, name in enumerate(names):
        if name in index:
            return Rejection(DUPLICATE_JOINT, f'joint {name!r} named twice')
        index[name] = i
    missing = [j for j in required if j not in index]
    if missing:
        return Rejection(MISSING_JOINT, f'joint {missing[0]!r} missing from names '
                         f'{list(names)!r}')
    return {j: index[j] for j in required}


def check_lengths(n_names: int, *, position: int, velocity: int, effort: int,
                  required: Sequence[str] = ('effort',)) -> Rejection | None:
    """Check the array lengths of a JointState with ``n_names`` names.

    Each of ``position``, ``velocity``, ``effort`` (the lengths) must be 0 or ``n_names``;
    those listed in ``required`` must be ``n_names``.
    """
    for what, length in (('position', position), ('velocity', velocity), ('effort', effort)):
        if length != n_names and (length != 0 or what in required):
            return Rejection(LENGTH_MISMATCH, f'{length} {what} value(s) for {n_names} '
                             f'name(s)')
    return None


def check_finite(values: Iterable[float], what: str) -> Rejection | None:
    """Return a ``non_finite`` Rejection when any of ``values`` is NaN or inf."""
    for v in values:
        if not math.isfinite(v):
            return Rejection(NON_FINITE, f'{what} {v!r} is not finite')
    return None


def check_plausible_state(beater_position: float, beater_velocity: float,
                          shaft_position: float, shaft_velocity: float, *,
                          max_position: float, max_velocity: float) -> Rejection | None:
    """Return a ``huge`` Rejection for finite but implausible state values.

    ``|beater_position| <= max_position``, both ``|velocity| <= max_velocity`` and
    ``|shaft_position| <=`` :data:`MAX_SHAFT_ANGLE` pass. Such values would otherwise drive
    the estimator's arithmetic to overflow (inf - inf is NaN).
    """
    if abs(beater_position) > max_position:
        return Rejection(HUGE, f'beater position {beater_position!r} rad exceeds the '
                         f'plausible {max_position:g} rad')
    for what, v in (('beater', beater_velocity), ('shaft', shaft_velocity)):
        if abs(v) > max_velocity:
            return Rejection(HUGE, f'{what} velocity {v!r} rad/s exceeds the plausible '
                             f'{max_velocity:g} rad/s')
    if abs(shaft_position) > MAX_SHAFT_ANGLE:
        return Rejection(HUGE, f'shaft angle {shaft_position!r} rad exceeds the plausible '
                         f'{MAX_SHAFT_ANGLE:g} rad')
    return None


def check_stamp(stamp_ns: int, now_ns: int, *, max_age_ns: int | None,
                max_ahead_ns: int = 0, not_before_ns: int | None = None) -> Rejection | None:
    """Check a stamp against the receiver's clock ``now_ns`` (all in integer ns).

    Refused as ``future_stamp`` when ``stamp_ns > now_ns + max_ahead_ns``; as ``stale`` when
    ``now_ns - stamp_ns > max_age_ns`` (skipped when ``max_age_ns`` is None) or when
    ``stamp_ns < not_before_ns`` (older than the last accepted message).
    """
    if stamp_ns > now_ns + max_ahead_ns:
        return Rejection(FUTURE_STAMP, f'stamp {stamp_ns * 1e-9:.9f} s is '
                         f'{(stamp_ns - now_ns) * 1e-9:.6f} s ahead of the clock')
    if max_age_ns is not None and now_ns - stamp_ns > max_age_ns:
        return Rejection(STALE, f'stamp {stamp_ns * 1e-9:.9f} s is '
                         f'{(now_ns - stamp_ns) * 1e-9:.6f} s old; timeout '
                         f'{max_age_ns * 1e-9:g} s')
    if not_before_ns is not None and stamp_ns < not_before_ns:
        return Rejection(STALE, f'stamp {stamp_ns * 1e-9:.9f} s is older than the last '
                         f'accepted {not_before_ns * 1e-9:.9f} s')
    return None


def check_awaited_stamp(stamp_ns: int, awaited_ns: int,
                        previous_ns: int | None = None) -> Rejection | None:
    """Lockstep: accept only the answer to the awaited state.

    ``previous_ns`` is the stamp of the state stepped last: a second answer to it (after a
    resent state) is a ``duplicate``; any other earlier stamp is ``stale``, a later one
    ``future_stamp``.
    """
    if stamp_ns == awaited_ns:
        return None
    if previous_ns is not None and stamp_ns == previous_ns:
        return Rejection(DUPLICATE, f'stamp {stamp_ns * 1e-9:.9f} s was answered already; '
                         f'awaiting {awaited_ns * 1e-9:.9f} s')
    if stamp_ns < awaited_ns:
        return Rejection(STALE, f'stamp {stamp_ns * 1e-9:.9f} s is before the awaited '
                         f'{awaited_ns * 1e-9:.9f} s')
    return Rejection(FUTURE_STAMP, f'stamp {stamp_ns * 1e-9:.9f} s is after the awaited '
                     f'{awaited_ns * 1e-9:.9f} s')


def limit_effort(effort: float, *, torque_limit: float,
                 max_effort: float) -> tuple[float, bool] | Rejection:
    """Return ``(torque, clamped)`` for a finite ``effort`` [N*m], or a ``huge`` Rejection.

    ``|effort| <= torque_limit`` passes unchanged; up to ``max_effort`` it is saturated to
    ``±torque_limit`` (``clamped`` True); beyond ``max_effort`` it is refused.
    """
    if abs(effort) > max_effort:
        return Rejection(HUGE, f'effort {effort!r} N*m exceeds the plausible {max_effort:g} '
                         f'N*m')
    if effort > torque_limit:
        return torque_limit, True
    if effort < -torque_limit:
        return -torque_limit, True
    return effort, False


def horizon_joint(joint: str, offset: int) -> str:
    """Return the name of forecast entry ``offset`` (>= 1) of ``joint``: ``joint/+offset``."""
    return f'{joint}/+{offset}'


_OFFSETS: dict[str, dict[str, int]] = {}


def _offsets(joint: str) -> dict[str, int]:
    """Name -> period offset of a command for ``joint``: 0 for the joint, i for ``joint/+i``."""
    table = _OFFSETS.get(joint)
    if table is None:
        table = {joint: 0}
        table.update((horizon_joint(joint, i), i) for i in range(1, MAX_HORIZON + 1))
        _OFFSETS[joint] = table
    return table


def command_from_arrays(
        names: Sequence[str], position: Sequence[float], velocity: Sequence[float],
        effort: Sequence[float], stamp_ns: int, *, torque_limit: float,
        max_effort: float = math.inf, now_ns: int | None = None,
        max_age_ns: int | None = None, max_ahead_ns: int = 0,
        not_before_ns: int | None = None, awaited_ns: int | None = None,
        previous_ns: int | None = None, joint: str = BEATER_JOINT) -> Command | Rejection:
    """Validate an effort command for ``joint`` given as JointState fields.

    Structure, finiteness and magnitude are checked first (see the module table), then the
    stamp: against ``awaited_ns``/``previous_ns`` in lockstep (:func:`check_awaited_stamp`),
    otherwise against ``now_ns`` with :func:`check_stamp` when ``now_ns`` is given.
    ``position`` and ``velocity`` may be empty or one per name; their values are ignored.

    Besides ``joint`` a command may name its forecast entries ``joint/+1`` ... ``joint/+H``
    (:func:`horizon_joint`, H <= :data:`MAX_HORIZON`), each once and without a gap, each
    effort the torque for that many periods after the command's own; they are checked and
    saturated like the command and returned as :attr:`Command.horizon`.
    """
    offsets = _offsets(joint)
    for name in names:
        if name not in offsets:
            return Rejection(UNKNOWN_JOINT, f'unknown joint {name!r}; expected {joint} (and '
                             f'its forecast entries {horizon_joint(joint, 1)}, ...)')
    index = check_joint_names(names, required=(joint,))
    if isinstance(index, Rejection):
        return index
    n = len(names)
    bad = check_lengths(n, position=len(position), velocity=len(velocity),
                        effort=len(effort), required=('effort',))
    if bad is None:
        bad = check_finite(effort, 'effort')
    if bad is not None:
        return bad
    requested = float(effort[index[joint]])
    limited = limit_effort(requested, torque_limit=torque_limit, max_effort=max_effort)
    if isinstance(limited, Rejection):
        return limited
    horizon: tuple[float, ...] = ()
    clamped = limited[1]
    if n > 1:
        order = [0.0] * n
        for name, value in zip(names, effort):
            i = offsets[name]
            if i >= n:
                return Rejection(MISSING_JOINT, f'forecast entry {name!r} without the '
                                 f'entries before it ({n - 1} given)')
            order[i] = value
        out = []
        for value in order[1:]:
            entry = limit_effort(float(value), torque_limit=torque_limit,
                                 max_effort=max_effort)
            if isinstance(entry, Rejection):
                return entry
            out.append(entry[0])
            clamped = clamped or entry[1]
        horizon = tuple(out)
    if awaited_ns is not None:
        bad = check_awaited_stamp(stamp_ns, awaited_ns, previous_ns)
    elif now_ns is not None:
        bad = check_stamp(stamp_ns, now_ns, max_age_ns=max_age_ns, max_ahead_ns=max_ahead_ns,
                          not_before_ns=not_before_ns)
    if bad is not None:
        return bad
    return Command(torque=limited[0], requested=requested, stamp_ns=stamp_ns,
                   clamped=clamped, horizon=horizon)


def state_from_arrays(
        names: Sequence[str], position: Sequence[float], velocity: Sequence[float],
        effort: Sequence[float], stamp_ns: int, *, now_ns: int | None = None,
        max_age_ns: int | None = None, max_ahead_ns: int = 0,
        not_before_ns: int | None = None, max_position: float = math.inf,
        max_velocity: float = math.inf, beater: str = BEATER_JOINT,
        shaft: str = SHAFT_JOINT) -> LoomState | Rejection:
    """Validate a loom state given as JointState fields.

    ``beater`` and ``shaft`` must be named (other joints are ignored), ``position`` and
    ``velocity`` must have one value per name, ``effort`` one per name or none (the beater
    effort is then NaN). The values of the two joints must be finite and plausible
    (:func:`check_plausible_state`). The stamp is checked with :func:`check_stamp` when
    ``now_ns`` is given.
    """
    index = check_joint_names(names, required=(beater, shaft))
    if isinstance(index, Rejection):
        return index
    bad = check_lengths(len(names), position=len(position), velocity=len(velocity),
                        effort=len(effort), required=('position', 'velocity'))
    if bad is not None:
        return bad
    b, s = index[beater], index[shaft]
    values = (position[b], velocity[b], position[s], velocity[s])
    beater_effort = float(effort[b]) if len(effort) else math.nan
    bad = check_finite(values, f'{beater}/{shaft} position or velocity')
    if bad is None and len(effort):
        bad = check_finite((beater_effort,), f'{beater} effort')
    if bad is None:
        bad = check_plausible_state(*values, max_position=max_position,
                                    max_velocity=max_velocity)
    if bad is None and now_ns is not None:
        bad = check_stamp(stamp_ns, now_ns, max_age_ns=max_age_ns, max_ahead_ns=max_ahead_ns,
                          not_before_ns=not_before_ns)
    if bad is not None:
        return bad
    return LoomState(beater_position=float(values[0]), beater_velocity=float(values[1]),
                     beater_effort=beater_effort, shaft_position=float(values[2]),
                     shaft_velocity=float(values[3]), stamp_ns=stamp_ns)


# -- messages ---------------------------------------------------------------------------


def stamp_to_ns(stamp: Time) -> int:
    """Return a ``builtin_interfaces/Time`` as integer nanoseconds."""
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def ns_to_stamp(ns: int, out: Time | None = None) -> Time:
    """Return integer nanoseconds as a ``builtin_interfaces/Time`` (filled in place if given)."""
    if out is None:
        out = Time()
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    out.sec = sec
    out.nanosec = nanosec
    return out


def decode_command(msg: JointState, **checks: Any) -> Command | Rejection:
    """Validate a ``joint_commands`` message; ``checks`` as for :func:`command_from_arrays`."""
    return command_from_arrays(msg.name, msg.position, msg.velocity, msg.effort,
                               stamp_to_ns(msg.header.stamp), **checks)


def decode_state(msg: JointState, **checks: Any) -> LoomState | Rejection:
    """Validate a ``joint_states`` message; ``checks`` as for :func:`state_from_arrays`."""
    return state_from_arrays(msg.name, msg.position, msg.velocity, msg.effort,
                             stamp_to_ns(msg.header.stamp), **checks)


def new_state_message(joints: Sequence[str] = STATE_JOINTS) -> JointState:
    """Return a ``joint_states`` message with its names set and zeroed arrays, for reuse."""
    msg = JointState()
    msg.name = list(joints)
    msg.position = [0.0] * len(joints)
    msg.velocity = [0.0] * len(joints)
    msg.effort = [0.0] * len(joints)
    return msg


def fill_state(msg: JointState, stamp_ns: int, beater_position: float,
               beater_velocity: float, beater_effort: float, shaft_position: float,
               shaft_velocity: float) -> JointState:
    """Fill a message from :func:`new_state_message` in place (no allocation) and return it."""
    ns_to_stamp(stamp_ns, msg.header.stamp)
    position, velocity, effort = msg.position, msg.velocity, msg.effort
    position[0] = beater_position
    velocity[0] = beater_velocity
    effort[0] = beater_effort
    position[1] = shaft_position
    velocity[1] = shaft_velocity
    effort[1] = 0.0
    return msg


def new_command_message(joint: str = BEATER_JOINT, horizon: int = 0) -> JointState:
    """Return a ``joint_commands`` message: one name and effort, no position or velocity.

    With ``horizon`` > 0 the names ``joint/+1`` ... ``joint/+horizon`` follow, one effort
    each (the forecast entries, docs/CONTRACT.md).
    """
    msg = JointState()
    msg.name = [joint] + [horizon_joint(joint, i) for i in range(1, horizon + 1)]
    msg.effort = [0.0] * (1 + horizon)
    return msg


def fill_command(msg: JointState, stamp_ns: int, torque: float) -> JointState:
    """Fill a message from :func:`new_command_message` in place and return it.

    ``stamp_ns`` must be the stamp of the state the command answers.
    """
    ns_to_stamp(stamp_ns, msg.header.stamp)
    msg.effort[0] = torque
    return msg


def new_reference_message(joint: str = BEATER_JOINT) -> JointTrajectory:
    """Return a `beater/reference` message, two one-joint points (tracked, nominal), reusable."""
    return JointTrajectory(joint_names=[joint], points=[
        JointTrajectoryPoint(positions=[0.0], velocities=[0.0], accelerations=[0.0],
                             effort=[0.0]) for _ in range(2)])


def fill_reference(msg: JointTrajectory, stamp: Time, tracked: Any, nominal: Any
                   ) -> JointTrajectory:
    """Fill a message from :func:`new_reference_message` in place and return it.

    ``tracked`` and ``nominal`` have ``position``, ``velocity``, ``acceleration`` and
    ``feedforward`` (``beatup_control.controller.ReferencePoint``); ``stamp`` is the stamp of
    the state answered.
    """
    msg.header.stamp = stamp
    for point, value in zip(msg.points, (tracked, nominal)):
        point.positions[0] = value.position
        point.velocities[0] = value.velocity
        point.accelerations[0] = value.acceleration
        point.effort[0] = value.feedforward
    return msg


# -- counters, watchdog, diagnostics ----------------------------------------------------


class RejectionCounter:
    """Refused messages counted by reason (every reason of :data:`REASONS` starts at 0)."""

    def __init__(self, reasons: Iterable[str] = REASONS) -> None:
        self._counts = {r: 0 for r in reasons}
        self.last: Rejection | None = None

    def add(self, rejection: Rejection | str) -> None:
        """Count one refused message (a Rejection or a bare reason)."""
        if isinstance(rejection, Rejection):
            self.last = rejection
            reason = rejection.reason
        else:
            reason = rejection
        self._counts[reason] = self._counts.get(reason, 0) + 1

    def __getitem__(self, reason: str) -> int:
        """Return the count of one reason (0 when never seen)."""
        return self._counts.get(reason, 0)

    @property
    def total(self) -> int:
        """Return the number of refused messages."""
        return sum(self._counts.values())

    def as_dict(self) -> dict[str, int]:
        """Return reason -> count, every known reason included."""
        return dict(self._counts)

    def key_values(self, prefix: str = 'rejected_') -> dict[str, int]:
        """Return ``{prefix + reason: count}`` and ``{prefix + 'total': total}``."""
        counts = dict(self._counts)  # one copy: another thread may count meanwhile
        out = {prefix + r: n for r, n in counts.items()}
        out[prefix + 'total'] = sum(counts.values())
        return out


class Watchdog:
    """Trips when the last good message is older than ``timeout_ns``.

    Pure bookkeeping on integer nanoseconds: :meth:`feed` with the stamp of each good
    message, :meth:`update` with the receiver's clock. Before the first message it is
    tripped (``fed`` False) but that does not count as a trip; every later transition from
    fresh to tripped counts one in :attr:`trips`.
    """

    def __init__(self, timeout_ns: int) -> None:
        self.timeout_ns = int(timeout_ns)
        self.last_ns: int | None = None
        self.tripped = True
        self.trips = 0
        self.covered_ns = 0
        """How long after its stamp the last good message still covers the drive (its
        forecast's end); the watchdog trips only past ``max(timeout_ns, covered_ns)``."""

    @property
    def fed(self) -> bool:
        """Return True once a good message has been seen."""
        return self.last_ns is not None

    def feed(self, stamp_ns: int, covered_ns: int = 0) -> None:
        """Record a good message stamped ``stamp_ns`` covering ``covered_ns`` after it."""
        if self.last_ns is None or stamp_ns > self.last_ns:
            self.last_ns = stamp_ns
            self.covered_ns = covered_ns

    def age_ns(self, now_ns: int) -> int | None:
        """Return ``now_ns`` minus the last good stamp, or None before the first."""
        return None if self.last_ns is None else now_ns - self.last_ns

    def update(self, now_ns: int) -> bool:
        """Return True when tripped at ``now_ns`` (age > timeout, or nothing yet)."""
        age = self.age_ns(now_ns)
        tripped = age is None or age > max(self.timeout_ns, self.covered_ns)
        if tripped and not self.tripped:
            self.trips += 1
        self.tripped = tripped
        return tripped


#: DiagnosticStatus levels by name.
LEVELS = {'OK': 0, 'WARN': 1, 'ERROR': 2, 'STALE': 3}


def format_value(value: Any) -> str:
    """Return a KeyValue value as text: floats to 6 significant digits, bools lower case."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, float):
        return f'{value:.6g}'
    return str(value)


def diagnostic_status(name: str, level: int | str | bytes, message: str,
                      values: Mapping[str, Any] | Iterable[tuple[str, Any]] = (), *,
                      hardware_id: str = '') -> DiagnosticStatus:
    """Return a ``diagnostic_msgs/DiagnosticStatus``.

    Parameters
    ----------
    name : str
        Status name; by the contract the node's fully qualified name.
    level : int, str or bytes
        0..3, ``'OK'``/``'WARN'``/``'ERROR'``/``'STALE'`` or a ``DiagnosticStatus`` constant.
    message : str
        One line: the reason for the level.
    values : mapping or iterable of (key, value)
        KeyValues, formatted with :func:`format_value`.
    hardware_id : str
        Optional hardware identifier.

    """
    if isinstance(level, str):
        level = LEVELS[level.upper()]
    if isinstance(level, bytes):
        level = level[0]
    if not 0 <= int(level) <= 3:
        raise ValueError(f'diagnostic level {level!r} is not 0..3')
    items = values.items() if isinstance(values, Mapping) else values
    return DiagnosticStatus(
        level=bytes([int(level)]), name=name, message=message, hardware_id=hardware_id,
        values=[KeyValue(key=str(k), value=format_value(v)) for k, v in items])
