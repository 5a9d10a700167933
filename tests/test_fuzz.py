"""Bad input thrown at both nodes: property-based fuzzing over real DDS.

Hypothesis generates malformed ``joint_commands`` (against ``loom_sim``), malformed
``joint_states`` (against ``beatup_controller``) and ``set_parameters`` calls (against both:
through the rclpy API, ``/set_parameters`` and ``/set_parameters_atomically``). A fuzz node
publishes each message over DDS, or calls the service, in the one executor that spins both
nodes for the whole module (:func:`rig`); an example is a batch of up to 12 messages (or 4
parameter calls), which spreads hypothesis's own cost per example. Every message is checked
on its own: the fuzz node spins until the node has taken it (its accepted and refused
counters moved), then

- the outcome is the one an oracle written here from the reason table of
  :mod:`beatup_common.ros.messages` predicts (and its pure checks agree with it), and
  every per-reason counter of the node equals the test's own tally: each refusal is counted once,
  under its reason;
- nothing non-finite entered the loom's model or any message the nodes published: states,
  impacts, commands (every effort also within the torque limit), references; every answer
  of the controller carries the stamp of the state it answers, as written;
- a refused parameter change names the parameter and says why (where rclpy refuses, as far
  as its messages allow: :func:`check_refusal`) and leaves the node's parameters as they
  were; an accepted one is in force at once.

The ``test_after_*`` tests then run the loop on normally (lockstep, good commands, the beater
meeting the fell; for the controller at the beat-up velocity, the test being the loom) and
read ``/diagnostics``: the ``rejected_<reason>`` counts equal what the test sent.

Timing. The loom runs in lockstep: it compares a command's stamp with the stamp it awaits,
which changes only when a command is accepted, so the oracle knows the fate of every stamp
exactly (a realtime loom compares with a clock that moves between publishing and taking). The
controller runs on sim time from a ``/clock`` of the fuzz node's own (remapped, so that the
loom's ``/clock`` does not reach it): its "now" is exactly what the test published, and stamps
on the edges of the ``state_timeout`` window are tried to the nanosecond. ``state_timeout`` is
10 s, its largest value, and a good state is sent whenever 5 s of wall time passed without
one (:func:`revive`): after ``state_timeout`` of wall time without a good state the controller
lets an earlier stamp start a new time line, a wall-clock matter the oracle leaves out.

Hypothesis runs derandomized (a fixed seed per test), without deadline, example database or
shrinking (the nodes keep their state from one example to the next; the first failure is
kept and reported, :meth:`Rig.run`). :data:`EXAMPLES` gives about 2000 messages per topic,
900 parameter calls on the loom and 250 on the controller (each of those designs the
feedback), 20 to 50 s on this 2-core machine depending on its load;
``BEATUP_FUZZ_SCALE=10`` runs ten times as many.
"""

from __future__ import annotations

import collections
import functools
import math
import os
import sys
import tempfile
import time
import traceback
from typing import Any, NamedTuple

from diagnostic_msgs.msg import DiagnosticArray
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st
from hypothesis.configuration import set_hypothesis_home_dir
import pytest
from rcl_interfaces.srv import SetParameters, SetParametersAtomically
import rclpy
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
import rosutil
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from beatup_common.interfaces import (
    BEATER_JOINT,
    CLOCK_QOS,
    COMMAND_QOS,
    DIAGNOSTICS,
    IMPACT,
    JOINT_COMMANDS,
    JOINT_STATES,
    REFERENCE,
    SHAFT_JOINT,
    STATE_QOS,
    decode_impact,
    encode_impact,
)
from beatup_common.ros import messages as ros_io
from beatup_common.ros.messages import (
    DUPLICATE,
    DUPLICATE_JOINT,
    FUTURE_STAMP,
    HUGE,
    LENGTH_MISMATCH,
    MAX_SHAFT_ANGLE,
    MISSING_JOINT,
    NON_FINITE,
    REASONS,
    STALE,
    UNKNOWN_JOINT,
)
from beatup_common.ros.params import ParameterBinding
from beatup_common.schema import ParameterError, ParamSpec, replace, specs
from beatup_control.design import DesignRefused, design
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_control.profile import InfeasibleProfile, nominal_drrd
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.model import BeaterParams, LoomModel, ShaftParams
from beatup_sim.ros.node import LoomSimNode
from beatup_sim.ros.node_params import LoomNodeParams, check_groups

if 'HYPOTHESIS_STORAGE_DIRECTORY' not in os.environ:
    # Hypothesis caches what it learns even without an example database: not in the tree.
    set_hypothesis_home_dir(os.path.join(tempfile.gettempdir(),
                                         f'beatup-hypothesis-{os.getuid()}'))
SCALE = float(os.environ.get('BEATUP_FUZZ_SCALE', '1'))
#: Examples per test (times BEATUP_FUZZ_SCALE).
EXAMPLES = {'commands': 400, 'states': 400, 'loom_parameters': 400,
            'controller_parameters': 100}
#: No shrinking: the nodes keep their state from one example to the next, so an example
#: replayed later meets another node; the first failure as generated is the one to read.
FUZZ = settings(derandomize=True, deadline=None, database=None, print_blob=False,
                phases=(Phase.explicit, Phase.generate), report_multiple_bugs=False,
                suppress_health_check=(HealthCheck.too_slow, HealthCheck.data_too_large))


def fuzz(test: str) -> settings:
    """The settings of one fuzz test: :data:`FUZZ` with its number of examples."""
    return settings(FUZZ, max_examples=round(EXAMPLES[test] * SCALE))


LOOM_NS, CTL_NS = 'fuzz_loom', 'fuzz_ctl'
LOOM_NAME, CTL_NAME = f'/{LOOM_NS}/loom_sim', f'/{CTL_NS}/beatup_controller'
#: The controller's /clock, remapped: only the fuzz node publishes it.
CTL_CLOCK = '/fuzz_clock'
T_NS = 1_000_000  # control period [ns] at the default 1 kHz
SEC = 1_000_000_000
STATE_TIMEOUT = 10.0  # [s], the largest allowed: see the module docstring
TIMEOUT_NS = round(STATE_TIMEOUT * SEC)
CTL_SAFE_TORQUE = 0.5  # [N*m], told apart from zero torque
CLOCK0 = 1000 * SEC  # the controller's sim time at the start
DIAGNOSTICS_RATE = 5.0  # [Hz] of both nodes: often enough to wait for, cheap to hear
LIMIT = BeaterParams().torque_limit
MAX_COMMAND = LoomNodeParams().max_command
PLAUSIBLE_POSITION = ControllerNodeParams().plausible_position
PLAUSIBLE_VELOCITY = ControllerNodeParams().plausible_velocity
LOOM_GROUPS = (BeaterParams, ShaftParams, LoomNodeParams)
CTL_GROUPS = (BeaterParams, ShaftParams, ProfileParams, FeedbackParams, ControllerNodeParams)
#: Subscriptions of the fuzz node: deep, so that nothing the nodes publish is lost.
DEEP = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100_000,
                  reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
INT32 = (-2**31, 2**31 - 1)
UINT32_MAX = 2**32 - 1


def finite(*values: float) -> bool:
    return all(math.isfinite(v) for v in values)


def pair_to_ns(pair: tuple[int, int]) -> int:
    """``builtin_interfaces/Time`` (sec, nanosec) as ns, as the nodes read it."""
    return pair[0] * SEC + pair[1]


def ns_to_pair(ns: int) -> tuple[int, int]:
    sec, nanosec = divmod(ns, SEC)
    return sec, nanosec


def denormal(ns: int) -> tuple[int, int]:
    """The same instant written with ``nanosec >= 1e9`` (a sender that does not normalise)."""
    sec, nanosec = ns_to_pair(ns)
    return (sec - 1, nanosec + SEC) if sec > INT32[0] else (sec, nanosec)


def fits(pair: tuple[int, int]) -> bool:
    return INT32[0] <= pair[0] <= INT32[1] and 0 <= pair[1] <= UINT32_MAX


# -- the fuzz node and the rig ------------------------------------------------------------


class Fuzzer:
    """The test's node: publishes the bad input, hears everything the two nodes publish."""

    def __init__(self, context) -> None:
        node = self.node = rclpy.create_node('fuzzer', context=context)
        self.commands_out = node.create_publisher(
            JointState, f'/{LOOM_NS}/{JOINT_COMMANDS}', COMMAND_QOS)
        self.states_out = node.create_publisher(
            JointState, f'/{CTL_NS}/{JOINT_STATES}', STATE_QOS)
        self.impacts_out = node.create_publisher(
            Float64MultiArray, f'/{CTL_NS}/{IMPACT}', DEEP)
        self.clock_out = node.create_publisher(Clock, CTL_CLOCK, CLOCK_QOS)
        self.loom_states: list[tuple[int, tuple[float, ...]]] = []  # distinct stamps
        self.loom_impacts = []
        self.commands: list[tuple[tuple[int, int], float]] = []  # the controller's
        self.references = 0
        self.diagnostics: dict[str, tuple[float, dict[str, str]]] = {}
        self.bad: list[str] = []  # every non-finite or malformed thing heard
        sub = node.create_subscription
        self.subs = [
            sub(JointState, f'/{LOOM_NS}/{JOINT_STATES}', self._on_loom_state, DEEP),
            sub(Float64MultiArray, f'/{LOOM_NS}/{IMPACT}', self._on_loom_impact, DEEP),
            sub(JointState, f'/{CTL_NS}/{JOINT_COMMANDS}', self._on_command, DEEP),
            sub(JointTrajectory, f'/{CTL_NS}/{REFERENCE}', self._on_reference, DEEP),
            sub(DiagnosticArray, DIAGNOSTICS, self._on_diagnostics, DEEP)]
        self.services = {
            (name, kind): node.create_client(kind, f'{name}/{suffix}')
            for name in (LOOM_NAME, CTL_NAME)
            for kind, suffix in ((SetParameters, 'set_parameters'),
                                 (SetParametersAtomically, 'set_parameters_atomically'))}

    def _on_loom_state(self, m: JointState) -> None:
        s = ros_io.decode_state(m)
        if isinstance(s, ros_io.Rejection):
            self.bad.append(f'loom state refused by the pure checks: {s}')
            return
        if self.loom_states and s.stamp_ns == self.loom_states[-1][0]:
            return  # the lockstep resend of the awaited state
        self.loom_states.append((s.stamp_ns, s[:5]))

    def _on_loom_impact(self, m: Float64MultiArray) -> None:
        record = decode_impact(m)
        if not finite(*record[:1], *record[2:]):
            self.bad.append(f'non-finite impact {record}')
        self.loom_impacts.append(record)

    def _on_command(self, m: JointState) -> None:
        # The command, then its command_horizon forecast entries (docs/CONTRACT.md).
        horizon = [ros_io.horizon_joint(BEATER_JOINT, i)
                   for i in range(1, ControllerNodeParams().command_horizon + 1)]
        if (list(m.name) != [BEATER_JOINT, *horizon] or len(m.effort) != len(m.name)
                or m.position or m.velocity):
            self.bad.append(f'malformed command {m}')
            return
        effort = m.effort[0]
        for value in m.effort:
            if not (math.isfinite(value) and abs(value) <= LIMIT):
                self.bad.append(f'command effort {value!r} N*m')
        self.commands.append(((m.header.stamp.sec, m.header.stamp.nanosec), effort))

    def _on_reference(self, m: JointTrajectory) -> None:
        for p in m.points:
            if not finite(*p.positions, *p.velocities, *p.accelerations, *p.effort):
                self.bad.append(f'non-finite reference point {p}')
        self.references += 1

    def _on_diagnostics(self, m: DiagnosticArray) -> None:
        for status in m.status:
            self.diagnostics[status.name] = (time.monotonic(), rosutil.values_of(status))


class LoomTally:
    """What the loom must have done so far, worked out by the test alone."""

    def __init__(self) -> None:
        self.counts = {r: 0 for r in REASONS}
        self.accepted = 0
        self.clamped = 0
        self.awaited = 0  # lockstep: the stamp of the state the loom waits on [ns]
        self.previous: int | None = None
        self.held = LoomNodeParams().safe_torque  # applied over the next step


class ControllerTally:
    """What the controller must have done so far, worked out by the test alone."""

    def __init__(self) -> None:
        self.counts = {r: 0 for r in REASONS}
        self.now = 0  # sim time [ns] the controller reads
        self.last: int | None = None  # stamp of the state accepted last
        self.updates = 0
        self.resent = 0
        self.stale_states = 0
        self.resyncs = 0
        self.missed = 0
        self.answers = 0  # commands published
        self.references = 0
        self.last_torque: float | None = None
        self.measured = math.nan  # shaft speed of the state accepted last [rad/s]
        self.taken_wall = math.nan  # time.monotonic() when a state was accepted last
        self.revivals = 0


class Rig:
    """One context, one EventsExecutor: the loom, the controller and the fuzz node."""

    def __init__(self) -> None:
        self.ros = rosutil.Ros(executor='events')
        try:
            self._start()
        except BaseException:
            self.ros.close()
            raise

    def _start(self) -> None:
        ros = self.ros
        ctx = ros.context
        self.fz = fz = Fuzzer(ctx)
        ros.add(fz.node)
        self.ctl = ros.add(BeatupControllerNode(
            context=ctx, namespace=CTL_NS, cli_args=['--ros-args', '-r', f'/clock:={CTL_CLOCK}'],
            parameter_overrides=[Parameter(k, value=v) for k, v in dict(
                use_sim_time=True, state_timeout=STATE_TIMEOUT, safe_torque=CTL_SAFE_TORQUE,
                diagnostics_rate=DIAGNOSTICS_RATE).items()]))
        self.sim = ros.add(LoomSimNode(
            context=ctx, namespace=LOOM_NS,
            parameter_overrides=[Parameter(k, value=v) for k, v in dict(
                mode='lockstep', lockstep_resend=0.05,
                diagnostics_rate=DIAGNOSTICS_RATE).items()]))
        self.loom = LoomTally()
        self.control = ControllerTally()
        self.failures: dict[str, str] = {}  # by test: the first failure
        self.initial = {LOOM_NAME: self.sim.parameters, CTL_NAME: self.ctl.parameters}
        self.sent = {'commands': 0, 'states': 0, 'loom_parameters': 0,
                     'controller_parameters': 0}
        #: Outcomes of the parameter changes by node: 'taken' or what the refusal said.
        self.outcomes = {LOOM_NAME: collections.Counter(), CTL_NAME: collections.Counter()}
        deadline = time.monotonic() + 20.0
        pubs = (fz.commands_out, fz.states_out, fz.clock_out, fz.impacts_out)
        while not (all(p.get_subscription_count() >= 1 for p in pubs)
                   and all(s.get_publisher_count() >= 1 for s in fz.subs[:4])
                   and fz.subs[4].get_publisher_count() >= 2):
            assert time.monotonic() < deadline, 'discovery did not complete'
            time.sleep(0.01)
        for client in fz.services.values():
            assert client.wait_for_service(timeout_sec=10.0)
        self.set_clock(CLOCK0)

    def run(self, what: str, check, items) -> None:
        """Send ``items`` one by one with ``check``; keep the first failure.

        Hypothesis re-runs a failing example to report it, against nodes that have moved
        on: the failure it reports is the first one, kept here, not the re-run's.
        """
        assert what not in self.failures, f'an earlier example failed:\n{self.failures[what]}'
        try:
            for item in items:
                check(self, item)
                self.sent[what] += 1
        except BaseException:
            self.failures[what] = f'{traceback.format_exc()}while sending {item}'
            raise

    def after(self, *what: str) -> None:
        """Start a test that checks what the fuzz tests ``what`` left: they ran and passed."""
        for w in what:
            if not self.sent[w]:
                pytest.skip(f'the {w} fuzz did not run')
            assert w not in self.failures, f'the {w} fuzz failed:\n{self.failures[w]}'

    def spin_until(self, predicate, what: str, timeout: float = 10.0) -> None:
        assert self.ros.spin_until(predicate, timeout), f'timed out waiting for {what}'

    def set_clock(self, ns: int) -> None:
        """Publish the controller's sim time and spin until it reads it.

        rclpy's time source subscribes best effort: a lost /clock is sent again.
        """
        msg = Clock()
        ros_io.ns_to_stamp(ns, msg.clock)
        for _ in range(20):
            self.fz.clock_out.publish(msg)
            if self.ros.spin_until(lambda: self.ctl.get_clock().now().nanoseconds == ns, 0.5):
                self.control.now = ns
                return
        raise AssertionError(f'the controller never read the clock {ns} ns')

    def call(self, node_name: str, kind, params: list[Parameter]):
        request = kind.Request(parameters=[p.to_parameter_msg() for p in params])
        future = self.fz.services[(node_name, kind)].call_async(request)
        self.spin_until(future.done, f'{kind.__name__} on {node_name}')
        return future.result()

    def diagnostics(self, name: str) -> dict[str, str]:
        """Values of a /diagnostics status of ``name`` published from now on."""
        t = time.monotonic()
        self.spin_until(lambda: self.fz.diagnostics.get(name, (0.0,))[0] > t,
                        f'/diagnostics of {name}')
        return self.fz.diagnostics[name][1]

    def close(self) -> None:
        self.ros.close()


@pytest.fixture(scope='module')
def rig():
    r = Rig()
    try:
        yield r
    finally:
        r.close()


# -- the oracle: the reason table of beatup_common.ros.messages, written out ---------------------


class Accepted(NamedTuple):
    torque: float
    clamped: bool


def command_verdict(names, position, velocity, effort, stamp_ns, *, awaited: int,
                    previous: int | None) -> str | Accepted:
    """The fate of a command at a lockstep loom awaiting ``awaited`` (ros_io's table)."""
    n = len(names)
    if any(name != BEATER_JOINT for name in names):
        return UNKNOWN_JOINT
    if len(set(names)) < n:
        return DUPLICATE_JOINT
    if BEATER_JOINT not in names:
        return MISSING_JOINT
    if len(effort) != n or len(position) not in (0, n) or len(velocity) not in (0, n):
        return LENGTH_MISMATCH
    (u,) = effort
    if not math.isfinite(u):
        return NON_FINITE
    if abs(u) > MAX_COMMAND:
        return HUGE
    if stamp_ns != awaited:
        if stamp_ns == previous:
            return DUPLICATE
        return STALE if stamp_ns < awaited else FUTURE_STAMP
    return Accepted(min(LIMIT, max(-LIMIT, u)), abs(u) > LIMIT)


def state_verdict(names, position, velocity, effort, stamp_ns, *, now: int,
                  last: int | None) -> str | None:
    """The reason a controller refuses a state for, None when it takes it (ros_io's table)."""
    n = len(names)
    if len(set(names)) < n:
        return DUPLICATE_JOINT
    if BEATER_JOINT not in names or SHAFT_JOINT not in names:
        return MISSING_JOINT
    if len(position) != n or len(velocity) != n or len(effort) not in (0, n):
        return LENGTH_MISMATCH
    b, s = names.index(BEATER_JOINT), names.index(SHAFT_JOINT)
    used = (position[b], velocity[b], position[s], velocity[s])
    if not finite(*used, *(effort[b:b + 1] if effort else ())):
        return NON_FINITE
    if (abs(position[b]) > PLAUSIBLE_POSITION or abs(velocity[b]) > PLAUSIBLE_VELOCITY
            or abs(velocity[s]) > PLAUSIBLE_VELOCITY or abs(position[s]) > MAX_SHAFT_ANGLE):
        return HUGE
    if stamp_ns > now + TIMEOUT_NS:
        return FUTURE_STAMP
    if now - stamp_ns > TIMEOUT_NS:
        return STALE
    if last is not None and stamp_ns < last:
        return STALE  # out of order (a new time line only after state_timeout of quiet)
    return None


# -- strategies -----------------------------------------------------------------------------


def edges(limit: float) -> st.SearchStrategy[float]:
    """Values on and around a plausibility limit, and the IEEE specials."""
    beyond = math.nextafter(limit, math.inf)
    return st.sampled_from([0.0, -0.0, 5e-324, limit, -limit, beyond, -beyond, 1e300,
                            -1e300, sys.float_info.max, math.inf, -math.inf, math.nan])


def weighted(*table: tuple[int, st.SearchStrategy]) -> st.SearchStrategy:
    """Draw from one of the strategies, chosen with the integer weights given.

    (``st.one_of`` draws its branches evenly and merges equal ones, so repeating a branch
    does not weigh it.) Shrinks towards the first entry.
    """
    index = st.sampled_from([i for i, (w, _) in enumerate(table) for _ in range(w)])
    branches = [strategy for _, strategy in table]

    @st.composite
    def pick(draw):
        return draw(branches[draw(index)])

    return pick()


def values(usual: float, limit: float) -> st.SearchStrategy[float]:
    """Mostly usual values, sometimes anything up to the limit, its edges, or any float."""
    return weighted((40, st.floats(-usual, usual)), (1, st.floats(-limit, limit)),
                    (1, edges(limit)), (1, st.floats()))


# Strategies are built once here: building them inside a composite costs hypothesis more
# than drawing from them.
#: Names: the right ones, near misses, and arbitrary text (no NUL: it ends a C string).
NAME_POOL = [BEATER_JOINT, SHAFT_JOINT, 'elbow', '', 'beater_joint ', 'Beater_Joint']
TEXT = st.text(st.characters(blacklist_categories=('Cs',), blacklist_characters='\x00'),
               max_size=12)
ANY_NAME = st.one_of(st.sampled_from(NAME_POOL), TEXT)
ANY_NAMES = st.lists(ANY_NAME, max_size=4)
EFFORT = weighted((10, st.floats(-LIMIT, LIMIT)), (2, st.floats(-MAX_COMMAND, MAX_COMMAND)),
                  (3, edges(MAX_COMMAND)), (1, edges(LIMIT)), (1, st.floats()))
IGNORED = st.lists(st.floats(), max_size=3)
ARBITRARY = st.floats()


@functools.lru_cache(maxsize=None)
def lengths(n: int) -> st.SearchStrategy[int]:
    """``n`` most of the time, else any length up to ``n + 2``."""
    return weighted((16, st.just(n)), (1, st.integers(0, n + 2)))


class Msg(NamedTuple):
    """A JointState as sent: names, arrays, and the stamp as a symbolic spec."""

    names: list[str]
    position: list[float]
    velocity: list[float]
    effort: list[float]
    stamp: tuple


COMMAND_NAMES = weighted((16, st.just([BEATER_JOINT])), (1, st.just([])),
                         (1, st.just([BEATER_JOINT, BEATER_JOINT])), (2, ANY_NAMES))
COMMAND_IGNORED = weighted((8, st.just([])), (1, IGNORED))
COMMAND_STAMPS = weighted(
    (16, st.just(('awaited', 0))),
    (1, st.tuples(st.just('awaited'), st.sampled_from([1, -1, T_NS, -T_NS, 2 * T_NS, SEC]))),
    (1, st.tuples(st.just('awaited'), st.integers(-10**15, 10**15))),
    (2, st.tuples(st.just('previous'), st.sampled_from([0, 0, 1, -1]))),
    (1, st.tuples(st.just('denormal'), st.sampled_from([0, 0, T_NS]))),
    (1, st.tuples(st.just('raw'), st.integers(*INT32), st.integers(0, UINT32_MAX))))


@st.composite
def commands(draw) -> Msg:
    """A ``joint_commands`` message, well-formed about half of the time."""
    names = draw(COMMAND_NAMES)
    effort = [draw(EFFORT) for _ in range(draw(lengths(len(names))))]
    return Msg(names, draw(COMMAND_IGNORED), draw(COMMAND_IGNORED), effort,
               draw(COMMAND_STAMPS))


#: Usual values by joint and field (position, velocity, effort); other joints: any float.
USUAL = {BEATER_JOINT: (st.floats(-0.5, 0.5), st.floats(-30.0, 30.0), st.floats(-LIMIT, LIMIT)),
         SHAFT_JOINT: (st.floats(0.0, 1e4), weighted((1, st.just(ShaftParams().speed)),
                                                     (1, st.floats(-100.0, 100.0))),
                       st.just(0.0))}
#: One value of a message made unusual (field, joint, value), or none: drawn once per
#: message, which costs hypothesis less than a weighted choice for every value.
ODD = weighted(
    (12, st.none()),
    *[(1, st.tuples(st.just(field), st.just(joint), strategy)) for field, joint, strategy in (
        (0, BEATER_JOINT, st.floats(-PLAUSIBLE_POSITION, PLAUSIBLE_POSITION)),
        (0, BEATER_JOINT, edges(PLAUSIBLE_POSITION)),
        (1, BEATER_JOINT, st.floats(-PLAUSIBLE_VELOCITY, PLAUSIBLE_VELOCITY)),
        (1, BEATER_JOINT, edges(PLAUSIBLE_VELOCITY)),
        (2, BEATER_JOINT, edges(LIMIT)),
        (0, SHAFT_JOINT, st.floats(-MAX_SHAFT_ANGLE, MAX_SHAFT_ANGLE)),
        (0, SHAFT_JOINT, edges(MAX_SHAFT_ANGLE)),
        (1, SHAFT_JOINT, edges(PLAUSIBLE_VELOCITY)),
        (1, SHAFT_JOINT, st.floats()))])
EFFORT_LENGTHS = {2: weighted((8, st.just(0)), (8, st.just(2)), (1, st.integers(0, 4)))}
REQUIRED = st.permutations([BEATER_JOINT, SHAFT_JOINT])
EXTRA_NAMES = st.lists(ANY_NAME, min_size=1, max_size=2)
#: 0: the two joints; 1: with extra names among them; 2: any names.
NAME_SHAPES = st.sampled_from([0] * 16 + [1, 2])
STATE_STAMPS = weighted(
    (30, st.just(('next', 1))),
    (2, st.tuples(st.just('next'), st.sampled_from([2, 3, 50, 51, 1000]))),
    (2, st.tuples(st.just('last'), st.sampled_from([0, 0, -1, 1, -T_NS]))),
    (1, st.tuples(st.just('now'), st.sampled_from(
        [0, TIMEOUT_NS, -TIMEOUT_NS, TIMEOUT_NS + 1, -TIMEOUT_NS - 1]))),
    (1, st.tuples(st.just('now'), st.integers(-2 * TIMEOUT_NS, 2 * TIMEOUT_NS))),
    (1, st.tuples(st.just('denormal'), st.just(0))),
    (1, st.tuples(st.just('raw'), st.integers(*INT32), st.integers(0, UINT32_MAX))))


@st.composite
def states(draw) -> Msg:
    """A ``joint_states`` message, well-formed two times in three."""
    shape = draw(NAME_SHAPES)
    if shape == 2:
        names = draw(ANY_NAMES)
    else:
        names = draw(REQUIRED)
        if shape == 1:
            where = draw(st.integers(0, 2))
            names = names[:where] + draw(EXTRA_NAMES) + names[where:]
    n = len(names)

    def array(field: int, length: int) -> list[float]:
        return [draw(USUAL[names[i]][field] if i < n and names[i] in USUAL else ARBITRARY)
                for i in range(length)]

    arrays = (array(0, draw(lengths(n))), array(1, draw(lengths(n))),
              array(2, draw(EFFORT_LENGTHS[n] if n in EFFORT_LENGTHS else lengths(n))))
    odd = draw(ODD)
    if odd is not None and odd[1] in names and names.index(odd[1]) < len(arrays[odd[0]]):
        arrays[odd[0]][names.index(odd[1])] = odd[2]
    return Msg(names, *arrays, draw(STATE_STAMPS))


#: How the controller's sim time moves before a state: mostly to one period after the last
#: state taken (as a lockstep loom's /clock does), now and then not at all, on by a random
#: amount, or to anywhere (a clock jump, even backwards).
CLOCK_MOVES = weighted(
    (12, st.just(('follow', T_NS))), (3, st.none()),
    (1, st.tuples(st.just('advance'), st.integers(1, 3 * TIMEOUT_NS))),
    (1, st.tuples(st.just('set'), st.integers(0, 2**30 * SEC))))


def resolve_command_stamp(spec: tuple, tally: LoomTally) -> tuple[int, int]:
    kind = spec[0]
    if kind == 'raw':
        return spec[1], spec[2]
    if kind == 'previous':
        base = tally.previous if tally.previous is not None else tally.awaited - T_NS
        return ns_to_pair(base + spec[1])
    if kind == 'denormal':
        return denormal(tally.awaited + spec[1])
    return ns_to_pair(tally.awaited + spec[1])


def resolve_state_stamp(spec: tuple, tally: ControllerTally) -> tuple[int, int]:
    kind, last, now = spec[0], tally.last, tally.now
    if kind == 'raw':
        return spec[1], spec[2]
    if kind == 'next':
        return ns_to_pair((now if last is None else last + spec[1] * T_NS))
    if kind == 'last':
        return ns_to_pair((now if last is None else last) + spec[1])
    if kind == 'denormal':
        return denormal(now if last is None else last)
    return ns_to_pair(now + spec[1])


def to_message(msg: Msg, stamp: tuple[int, int]) -> JointState:
    out = JointState(name=list(msg.names), position=list(msg.position),
                     velocity=list(msg.velocity), effort=list(msg.effort))
    out.header.stamp.sec, out.header.stamp.nanosec = stamp
    return out


# -- 1. joint_commands against loom_sim -----------------------------------------------------


def check_loom(rig: Rig, context: str) -> None:
    sim, tally, model = rig.sim, rig.loom, rig.sim.model
    assert sim.rejections.as_dict() == tally.counts, context
    assert (sim.commands_accepted, sim.commands_clamped) == (tally.accepted, tally.clamped), (
        context)
    assert sim.state_stamp_ns == tally.awaited and sim.step_index == tally.accepted, context
    assert finite(model.theta, model.omega, model.applied_torque, model.time,
                  model.shaft.angle, model.shaft.speed), 'non-finite loom model state'
    assert not rig.fz.bad, rig.fz.bad


def send_command(rig: Rig, msg: Msg) -> str | Accepted:
    """Publish one command, wait until the loom took it, check it against the oracle."""
    sim, tally = rig.sim, rig.loom
    stamp = resolve_command_stamp(msg.stamp, tally)
    assert fits(stamp)
    stamp_ns = pair_to_ns(stamp)
    verdict = command_verdict(msg.names, msg.position, msg.velocity, msg.effort, stamp_ns,
                              awaited=tally.awaited, previous=tally.previous)
    pure = ros_io.command_from_arrays(
        msg.names, msg.position, msg.velocity, msg.effort, stamp_ns, torque_limit=LIMIT,
        max_effort=MAX_COMMAND, awaited_ns=tally.awaited, previous_ns=tally.previous)
    if isinstance(verdict, Accepted):
        assert isinstance(pure, ros_io.Command) and (pure.torque, pure.clamped) == verdict
    else:
        assert isinstance(pure, ros_io.Rejection) and pure.reason == verdict, (pure, verdict)
    context = (f'{msg}: stamp {stamp_ns} ns, awaited {tally.awaited} ns, previous '
               f'{tally.previous} ns, expected {verdict}')
    taken = sim.commands_accepted + sim.rejections.total
    rig.fz.commands_out.publish(to_message(msg, stamp))
    rig.spin_until(lambda: sim.commands_accepted + sim.rejections.total > taken, 'the loom')
    if isinstance(verdict, Accepted):
        applied = tally.held
        tally.accepted += 1
        tally.clamped += verdict.clamped
        tally.held = verdict.torque
        tally.previous, tally.awaited = tally.awaited, tally.awaited + T_NS
        # Lockstep: the step just taken applied the command answering the state before.
        assert sim.model.applied_torque == applied, context
        rig.spin_until(lambda: rig.fz.loom_states[-1][0] == tally.awaited, 'the next state')
        assert finite(*rig.fz.loom_states[-1][1])
    else:
        tally.counts[verdict] += 1
    check_loom(rig, context)
    return verdict


nan, inf = math.nan, math.inf


#: The named cases (NaN, inf, wrong sizes, unknown joints, stale), sent first.
COMMAND_CASES = [
    Msg([BEATER_JOINT], [], [], [nan], ('awaited', 0)),
    Msg([BEATER_JOINT], [], [], [-inf], ('awaited', 0)),
    Msg([], [], [], [], ('awaited', 0)),
    Msg([BEATER_JOINT], [], [], [], ('awaited', 0)),
    Msg([BEATER_JOINT], [1.0, 2.0], [], [1.0], ('awaited', 0)),
    Msg(['elbow'], [], [], [1.0], ('awaited', 0)),
    Msg([BEATER_JOINT, BEATER_JOINT], [], [], [1.0, 1.0], ('awaited', 0)),
    Msg([BEATER_JOINT, BEATER_JOINT, 'elbow'], [], [], [1.0, 1.0, 1.0], ('awaited', 0)),
    Msg([BEATER_JOINT], [], [], [math.nextafter(MAX_COMMAND, inf)], ('awaited', 0)),
    Msg([BEATER_JOINT], [], [], [MAX_COMMAND], ('awaited', 0)),  # clamped to the limit
    Msg([BEATER_JOINT], [nan], [inf], [-1.0], ('awaited', 0)),  # unused values: accepted
    Msg([BEATER_JOINT], [], [], [1.0], ('raw', INT32[0], 0)),
    Msg([BEATER_JOINT], [], [], [1.0], ('raw', INT32[1], UINT32_MAX)),
    Msg([BEATER_JOINT], [], [], [1.0], ('previous', 0)),
    Msg([BEATER_JOINT], [], [], [1.0], ('awaited', T_NS)),
    Msg([BEATER_JOINT], [], [], [1.0], ('denormal', 0)),
]


@fuzz('commands')
@given(batch=st.lists(commands(), min_size=1, max_size=12))
@example(batch=COMMAND_CASES)
def test_joint_commands_fuzz_the_loom(rig, batch):
    rig.run('commands', send_command, batch)


def beat(state: tuple[float, ...], k: int) -> float:
    """A law that drives the beater into the fell now and then (tests/test_loom_node.py)."""
    push = 12.0 if (k // 60) % 2 == 0 else -6.0
    return push - 0.3 * state[1]


def drive_loom(rig: Rig, periods: int) -> None:
    """Answer the loom's states with good commands until it stepped ``periods`` more times."""
    sim, fz = rig.sim, rig.fz
    start, refused, impacts = sim.step_index, sim.rejections.total, len(fz.loom_impacts)
    answered = None
    cmd = ros_io.new_command_message()
    while sim.step_index < start + periods:
        rig.spin_until(lambda a=answered: fz.loom_states and fz.loom_states[-1][0] != a,
                       'a loom state')
        answered, state = fz.loom_states[-1]
        k = sim.step_index
        fz.commands_out.publish(ros_io.fill_command(cmd, answered, beat(state, k)))
        rig.spin_until(lambda k=k: sim.step_index > k, 'a step')
    assert sim.rejections.total == refused
    assert len(fz.loom_states) > periods // 2
    assert finite(*fz.loom_states[-1][1], sim.model.theta, sim.model.omega)
    rig.spin_until(lambda: len(fz.loom_impacts) == sim.impacts_published, 'the impacts')
    assert len(fz.loom_impacts) > impacts, 'the beater never met the fell'
    assert not fz.bad, fz.bad


def assert_rejections_reported(values: dict[str, str], counts: dict[str, int]) -> None:
    for reason in REASONS:
        assert values[f'rejected_{reason}'] == str(counts[reason]), reason
    assert values['rejected_total'] == str(sum(counts.values()))


def test_after_the_command_fuzz_the_loom_runs_on_and_reports_every_refusal(rig):
    rig.after('commands')
    tally = rig.loom
    # (about a thousand of each; hypothesis' generation may stop a little short of the
    # examples asked for, so the floor is below the usual count)
    assert sum(tally.counts.values()) >= 800 * min(SCALE, 1.0) and tally.accepted > 500
    assert all(tally.counts[r] > 0 for r in REASONS), tally.counts  # every reason was tried
    stamps = [s for s, _ in rig.fz.loom_states]
    assert stamps == [k * T_NS for k in range(stamps[0] // T_NS, tally.accepted + 1)]
    values = rig.diagnostics(LOOM_NAME)
    assert_rejections_reported(values, tally.counts)
    assert values['commands_accepted'] == str(tally.accepted)
    assert values['commands_clamped'] == str(tally.clamped)
    drive_loom(rig, 600)
    values = rig.diagnostics(LOOM_NAME)
    assert_rejections_reported(values, tally.counts)  # nothing new refused
    print(f'\nloom: {tally.accepted} commands accepted ({tally.clamped} clamped), refused '
          f'{tally.counts}')


# -- 2. joint_states against beatup_controller ------------------------------------------


def controller_counts(ctl: BeatupControllerNode) -> dict[str, int]:
    return dict(ctl.rejections.as_dict(), updates=ctl.controller.counters['updates'],
                resent=ctl.resent_states, stale_states=ctl.stale_states, resyncs=ctl.resyncs,
                missed=ctl.missed_periods)


def tally_counts(tally: ControllerTally) -> dict[str, int]:
    return dict(tally.counts, updates=tally.updates, resent=tally.resent,
                stale_states=tally.stale_states, resyncs=tally.resyncs, missed=tally.missed)


def check_controller(rig: Rig, context: str = '') -> None:
    ctl = rig.ctl
    assert ctl.lifecycle_state == 'active' and ctl.controller is not None
    got, expected = controller_counts(ctl), tally_counts(rig.control)
    assert got == expected, (f'{context}\nnode: '
                             f'{ {k: v for k, v in got.items() if v != expected[k]} }, '
                             f'test: { {k: v for k, v in expected.items() if v != got[k]} }')
    assert not rig.fz.bad, rig.fz.bad


def move_clock(rig: Rig, move: tuple | None) -> None:
    tally = rig.control
    if move is not None:
        kind, ns = move
        base = {'advance': tally.now, 'follow': tally.now if tally.last is None else tally.last,
                'set': 0}[kind]
        rig.set_clock(base + ns)


def send_state(rig: Rig, step: tuple[tuple | None, Msg]) -> str | None:
    """Move the clock, publish one state, wait until the controller took it, check it."""
    ctl, tally, fz = rig.ctl, rig.control, rig.fz
    move, msg = step
    if time.monotonic() - tally.taken_wall > STATE_TIMEOUT / 2:
        revive(rig)
    move_clock(rig, move)
    stamp = resolve_state_stamp(msg.stamp, tally)
    assert fits(stamp)
    stamp_ns = pair_to_ns(stamp)
    verdict = state_verdict(msg.names, msg.position, msg.velocity, msg.effort, stamp_ns,
                            now=tally.now, last=tally.last)
    pure = ros_io.state_from_arrays(
        msg.names, msg.position, msg.velocity, msg.effort, stamp_ns, now_ns=tally.now,
        max_age_ns=TIMEOUT_NS, max_ahead_ns=TIMEOUT_NS,
        not_before_ns=tally.last, max_position=PLAUSIBLE_POSITION,
        max_velocity=PLAUSIBLE_VELOCITY)
    assert (pure.reason if isinstance(pure, ros_io.Rejection) else None) == verdict, (
        pure, verdict)
    context = (f'{msg}: stamp {stamp_ns} ns, now {tally.now} ns, last {tally.last} ns, '
               f'expected {verdict or "taken"}')
    taken = ctl.rejections.total + ctl.controller.counters['updates'] + ctl.resent_states
    fz.states_out.publish(to_message(msg, stamp))
    rig.spin_until(lambda: ctl.rejections.total + ctl.controller.counters['updates']
                   + ctl.resent_states > taken, 'the controller')
    answer = None  # the torque the answer must carry; math.nan: the controller's own
    if verdict is None and stamp_ns == tally.last:
        tally.resent += 1
        answer = tally.last_torque
    elif verdict is None:
        if tally.last is not None:
            gap = stamp_ns - tally.last
            period_ns = 1e9 / FeedbackParams().control_rate
            if gap < 0 or gap > ControllerNodeParams().resync_gap * 1e9:
                tally.resyncs += 1
            elif gap > 1.5 * period_ns:
                tally.missed += round(gap / period_ns) - 1
        tally.last = stamp_ns
        tally.updates += 1
        tally.references += 1
        tally.measured = pure.shaft_velocity
        tally.taken_wall = time.monotonic()
        answer = math.nan
    else:
        tally.counts[verdict] += 1
        if verdict == STALE:
            tally.stale_states += 1
            answer = CTL_SAFE_TORQUE
    check_controller(rig, context)
    if answer is not None:
        tally.answers += 1
        rig.spin_until(lambda: len(fz.commands) >= tally.answers, 'the answer')
        assert len(fz.commands) == tally.answers, 'an answer to a refused state'
        got_stamp, torque = fz.commands[-1]
        assert got_stamp == stamp  # the state's stamp, as written
        if math.isnan(answer):
            tally.last_torque = torque
        else:
            assert torque == answer
        rig.spin_until(lambda: fz.references >= tally.references, 'the reference')
    check_controller(rig)
    return verdict


def revive(rig: Rig) -> None:
    """Send a good state after a long run of refused ones (a clock far from every stamp).

    Otherwise, after ``state_timeout`` of wall time without a good state, the controller
    would let an earlier stamp start a new time line (a restarted loom): a wall-clock
    matter the oracle leaves out (module docstring).
    """
    tally = rig.control
    tally.revivals += 1
    tally.taken_wall = time.monotonic()
    rig.set_clock(tally.last + T_NS)
    good = Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, ShaftParams().speed], [],
               ('next', 1))
    assert send_state(rig, (None, good)) is None


#: The named cases, sent first (stamps: one period on unless said otherwise).
_next = ('next', 1)
STATE_CASES = [
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], _next),  # good
    Msg([BEATER_JOINT, SHAFT_JOINT], [nan, 0.0], [0.0, 31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, -inf], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [inf, 0.0], _next),
    Msg([], [], [], [], _next),
    Msg([SHAFT_JOINT, BEATER_JOINT], [0.0], [0.0, 31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT, 'elbow'], [0.0, 0.0], [0.0, 31.4, 0.0], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT, BEATER_JOINT], [0.0] * 3, [0.0] * 3, [], _next),
    Msg(['elbow', SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT], [1e300, 0.0], [0.0, 31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT], [PLAUSIBLE_POSITION, 0.0], [0.0, 31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [math.nextafter(PLAUSIBLE_VELOCITY, inf),
                                                  31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 2 * MAX_SHAFT_ANGLE], [0.0, 31.4], [], _next),
    Msg([BEATER_JOINT, SHAFT_JOINT, 'elbow'], [0.0, 0.0, nan], [0.0, 31.4, inf],
        [0.0, nan, nan], _next),  # non-finite values nobody uses: taken
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('now', TIMEOUT_NS + 1)),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('now', -TIMEOUT_NS - 1)),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('next', 1)),  # not stale
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('last', -1)),  # older
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('last', 0)),  # resend
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('denormal', 0)),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('raw', INT32[0], 0)),
    Msg([BEATER_JOINT, SHAFT_JOINT], [0.0, 0.0], [0.0, 31.4], [], ('next', 51)),  # resync
]


@fuzz('states')
@given(batch=st.lists(st.tuples(CLOCK_MOVES, states()), min_size=1, max_size=12))
@example(batch=[(('follow', T_NS), msg) for msg in STATE_CASES])
def test_joint_states_fuzz_the_controller(rig, batch):
    rig.run('states', send_state, batch)


def drive_controller(rig: Rig, periods: int, base_ns: int | None = None) -> list:
    """Be the lockstep loom for ``periods`` periods on a new time line; return the impacts.

    The test steps a model of the loom with the controller's own beater and shaft
    parameters, sets the controller's clock to each state's stamp, publishes the state and
    the impacts, and applies each command over the period after the state it answers.
    """
    ctl, fz, tally = rig.ctl, rig.fz, rig.control
    g = ctl.parameters
    model = LoomModel(g['beater'], g['shaft'], T_NS * 1e-9 / 2)
    if base_ns is None:
        base_ns = (max(tally.now, tally.last or 0) // SEC + 100) * SEC  # a new time line
    state, held, impacts = ros_io.new_state_message(), 0.0, []
    refused = ctl.rejections.total
    for k in range(periods):
        stamp = base_ns + k * T_NS
        rig.set_clock(stamp)
        answers = len(fz.commands)
        fz.states_out.publish(ros_io.fill_state(
            state, stamp, model.theta, model.omega, model.applied_torque, model.shaft.angle,
            model.shaft.speed))
        rig.spin_until(lambda n=answers: len(fz.commands) > n, 'the answer')
        (sec, nanosec), torque = fz.commands[-1]
        assert sec * SEC + nanosec == stamp
        for _ in range(2):
            for record in model.step(held):
                impacts.append(record)
                fz.impacts_out.publish(encode_impact(record, time_offset=base_ns * 1e-9))
        held = torque
    tally.now = tally.last = stamp
    tally.measured = model.shaft.speed
    assert ctl.rejections.total == refused
    assert not fz.bad, fz.bad
    return impacts


def assert_beats_up(impacts: list, beat_up_velocity: float) -> None:
    """Every impact after the first pick meets the fell at the beat-up velocity, once."""
    later = [r for r in impacts if r.pick >= 1]
    assert later, 'the beater never met the fell'
    assert len({r.pick for r in later}) == len(later), 'a secondary impact'
    for r in later:
        assert r.velocity_before == pytest.approx(beat_up_velocity, rel=0.02), r


def test_after_the_state_fuzz_the_controller_closes_the_loop_and_reports_every_refusal(rig):
    rig.after('states')
    tally = rig.control
    assert sum(tally.counts.values()) > 500 * min(SCALE, 1.0) and tally.updates > 500
    # Every reason a state can be refused for was tried; extra joints are ignored, and a
    # second answer is a lockstep loom's reason.
    for reason in REASONS:
        assert (tally.counts[reason] > 0) == (reason not in (UNKNOWN_JOINT, DUPLICATE)), (
            reason, tally.counts)
    assert tally.resent > 0 and tally.resyncs > 0 and tally.missed > 0
    assert rig.fz.references == tally.references and not rig.fz.bad
    values = rig.diagnostics(CTL_NAME)
    assert_rejections_reported(values, tally.counts)
    assert values['stale_states'] == str(tally.stale_states)
    assert values['resent_states'] == str(tally.resent)
    # Lockstep over a new time line, the test being the loom: the controller restarts and
    # beats up from the next pick as a fresh one does.
    resyncs = rig.ctl.resyncs
    impacts = drive_controller(rig, 700)
    assert rig.ctl.resyncs == resyncs + 1
    assert_beats_up(impacts, rig.ctl.parameters['profile'].beat_up_velocity)
    values = rig.diagnostics(CTL_NAME)
    assert_rejections_reported(values, tally.counts)  # nothing new refused
    print(f'\ncontroller: {tally.updates} states taken ({tally.resent} resent, '
          f'{tally.resyncs} new time lines, {tally.missed} periods missed), refused '
          f'{tally.counts}')


# -- 3. set_parameters against both nodes -----------------------------------------------

TYPES = {bool: Parameter.Type.BOOL, int: Parameter.Type.INTEGER, float: Parameter.Type.DOUBLE,
         str: Parameter.Type.STRING}
#: rclpy's own parameters: use_sim_time is only sent with wrong types (switching the clock
#: would change the test, not the node), the other is read-only.
RCLPY_SPECS = {name: ParamSpec(name, default, '', '', live=live) for name, default, live in (
    ('use_sim_time', False, True), ('start_type_description_service', True, False))}
UNKNOWN_NAMES = ['no_such_parameter', 'fell_positio', 'beater.fell_position',
                 'Fell_Position', 'mode ', '', 'qos_overrides./clock.subscription.depth']
WRONG = {bool: st.booleans(), int: st.integers(-2**63, 2**63 - 1), float: st.floats(),
         str: TEXT, list: st.lists(st.floats(allow_nan=False), min_size=1, max_size=2)}


def wrong_type(kind: type) -> st.SearchStrategy:
    return st.one_of(*[strategy for k, strategy in WRONG.items() if k is not kind])


def int64(v: int) -> int:
    return max(-2**63, min(2**63 - 1, v))


@functools.lru_cache(maxsize=None)
def parameter_values(spec: ParamSpec) -> st.SearchStrategy:
    """In range, on and just past the edges (inside rclpy's 1e-6 tolerance too), far out,
    non-finite, and of every wrong type."""
    kind = spec.kind
    if kind is float:
        lo, hi = float(spec.low), float(spec.high)
        edges_ = [lo, hi, math.nextafter(lo, -inf), math.nextafter(hi, inf), -hi, 2 * hi,
                  hi * (1 + 5e-7), nan, inf, -inf]
        if lo != 0.0:
            edges_.append(lo - abs(lo) * 5e-7)
        return weighted((6, st.floats(lo, hi)), (3, st.sampled_from(edges_)),
                        (1, st.floats()), (2, wrong_type(float)))
    if kind is int:
        lo, hi = int(spec.low), int(spec.high)
        return weighted((6, st.integers(lo, hi)),
                        (3, st.sampled_from([lo, hi, int64(lo - 1), int64(hi + 1), -2**63])),
                        (2, wrong_type(int)))
    if kind is bool:
        return weighted((4, st.booleans()), (1, wrong_type(bool)))
    if spec.choices is None:
        return weighted((4, TEXT), (1, wrong_type(str)))
    near = ['', 'x', *(c.upper() for c in spec.choices), *(c + ' ' for c in spec.choices)]
    return weighted((4, st.sampled_from(spec.choices)), (2, st.sampled_from(near)),
                    (1, TEXT), (1, wrong_type(str)))


ANY_VALUE = st.one_of(st.booleans(), st.integers(-2**63, 2**63 - 1), st.floats(), TEXT)


def parameter_changes(groups: tuple) -> st.SearchStrategy[list[tuple[str, Any]]]:
    """Lists of (name, value): mostly live parameters, some read-only, unknown, rclpy's."""
    all_specs = {s.name: s for g in groups for s in specs(g)}
    live = sorted(n for n, s in all_specs.items() if s.live)
    read_only = sorted(n for n, s in all_specs.items() if not s.live)

    @st.composite
    def change(draw) -> tuple[str, Any]:
        kind = draw(st.sampled_from(['live'] * 12 + ['read_only'] * 3 + ['unknown', 'rclpy']))
        if kind == 'unknown':
            return draw(st.sampled_from(UNKNOWN_NAMES)), draw(ANY_VALUE)
        if kind == 'rclpy':
            name = draw(st.sampled_from(sorted(RCLPY_SPECS)))
            return name, draw(wrong_type(bool) if name == 'use_sim_time' else WRONG[bool])
        name = draw(st.sampled_from(live if kind == 'live' else read_only))
        return name, draw(parameter_values(all_specs[name]))

    return st.lists(change(), min_size=1, max_size=3)


def rclpy_refusal(spec: ParamSpec, value: Any) -> str | None:
    """What rclpy refuses of a declared parameter before our callback runs."""
    if not spec.live:
        return 'read-only'
    kind = Parameter.Type.from_parameter_value(value)
    if spec.kind is float and kind == Parameter.Type.INTEGER:
        value = float(value)  # ros_params converts an integer for a float (not a bool)
    elif kind != TYPES[spec.kind]:
        return 'type'
    if spec.kind is float:
        lo, hi, tol = float(spec.low), float(spec.high), rclpy.node.Node.PARAM_REL_TOL
        if not (math.isclose(value, lo, rel_tol=tol) or math.isclose(value, hi, rel_tol=tol)
                or lo < value < hi):
            return 'range'
    if spec.kind is int and not spec.low <= value <= spec.high:
        return 'range'
    return None


@functools.lru_cache(maxsize=None)
def design_refusal(beater: BeaterParams, feedback: FeedbackParams) -> str | None:
    """What the reason of a refused design must hold, None when the design is accepted."""
    try:
        design(beater, feedback)
    except DesignRefused:
        return 'design refused'
    except Exception:  # a design that fails: ros_params refuses the change
        return 'could not be checked'
    return None


class Verdict(NamedTuple):
    ok: bool
    why: str  # '' or a word the reason must hold
    groups: dict


def parameter_verdict(node: str, groups: dict, changes: list[tuple[str, Any]],
                      measured: float) -> Verdict:
    """The fate of one atomic set of ``changes`` on ``groups`` (the parameters in force)."""
    all_specs = {s.name: (g, s) for g, obj in groups.items() for s in specs(obj)}
    declared = {n: s for n, (_, s) in all_specs.items()} | RCLPY_SPECS
    # rclpy: undeclared names first (but it misses a name that is '', see check_refusal),
    # then read-only, type and range in the order of the call; then our callback.
    if any(name not in declared and name for name, _ in changes):
        return Verdict(False, 'undeclared', groups)
    for name, value in changes:
        why = rclpy_refusal(declared[name], value) if name in declared else None
        if why is not None:
            return Verdict(False, why, groups)
    if any(name not in declared for name, _ in changes):
        return Verdict(False, 'undeclared', groups)
    fields: dict[str, dict[str, Any]] = {}
    for name, value in changes:
        if name in all_specs:
            fields.setdefault(all_specs[name][0], {})[name] = value
    try:
        new = {g: replace(obj, **fields[g]) if g in fields else obj
               for g, obj in groups.items()}
        if node == LOOM_NAME:
            check_groups(new)
        elif abs(new['node'].safe_torque) > new['beater'].torque_limit:
            raise ParameterError('safe_torque', 'exceeds torque_limit')
    except ParameterError as err:
        return Verdict(False, 'range' if 'range' in str(err) else '', groups)
    if node == CTL_NAME:
        beater, profile = new['beater'], new['profile']
        if (beater, new['feedback']) != (groups['beater'], groups['feedback']):
            why = design_refusal(beater, new['feedback'])
            if why is not None:
                return Verdict(False, why, groups)
        speed = new['shaft'].speed
        speed = speed if math.isnan(measured) else max(speed, measured)
        try:
            nominal_drrd(profile, beater, speed)
        except InfeasibleProfile:
            return Verdict(False, '', groups)
    return Verdict(True, '', new)


def check_refusal(reason: str, verdict: Verdict, changes: list[tuple[str, Any]]) -> None:
    """A refusal says why and names a parameter of the call.

    Except where rclpy refuses: its type message names no parameter ("Wrong parameter
    type, expected 'Type.DOUBLE' got 'Type.STRING'"), and its undeclared-parameter message
    lists the names after the first (``any()`` consumed the generator it lists), so for one
    unknown name it reads "Invalid access to undeclared parameter(s): []". The same ``any()``
    takes a parameter named '' for declared: ros_params refuses it instead.
    """
    assert verdict.why in reason, (reason, verdict.why)
    if verdict.why == 'type':
        assert 'Wrong parameter type' in reason, reason
    elif verdict.why != 'undeclared':
        assert any(name in reason for name, _ in changes), (reason, changes)
        assert len(reason) > max(len(name) for name, _ in changes) + 10, reason


def node_of(rig: Rig, name: str):
    return rig.sim if name == LOOM_NAME else rig.ctl


def check_in_force(rig: Rig, name: str, groups: dict, changes=()) -> None:
    node = node_of(rig, name)
    assert node.parameters == groups
    for param, _ in changes:
        for obj in groups.values():
            if hasattr(obj, param):
                assert node.get_parameter(param).value == getattr(obj, param), param
    if node is rig.sim:
        assert rig.sim.watchdog.timeout_ns == round(groups['node'].command_timeout * 1e9)
    else:
        ctl = rig.ctl.controller
        assert (ctl.beater, ctl.profile, ctl.feedback) == (
            groups['beater'], groups['profile'], groups['feedback'])


def set_parameters(rig: Rig, name: str, via: str, changes: list[tuple[str, Any]]) -> None:
    """Set ``changes`` on node ``name`` through the rclpy API, /set_parameters (one result
    per parameter, in order) or /set_parameters_atomically; check every result."""
    node = node_of(rig, name)
    measured = rig.control.measured
    params = [Parameter(n, value=v) for n, v in changes]
    if via == 'atomic':
        verdict = parameter_verdict(name, node.parameters, changes, measured)
        rig.outcomes[name][verdict.why if not verdict.ok else 'taken'] += 1
        result = rig.call(name, SetParametersAtomically, params).result
        assert result.successful == verdict.ok, (changes, result.reason, verdict)
        if not result.successful:
            check_refusal(result.reason, verdict, changes)
        check_in_force(rig, name, verdict.groups, changes)
        return
    if via == 'api':
        (change,) = changes = changes[:1]
        verdict = parameter_verdict(name, node.parameters, changes, measured)
        if verdict.why == 'undeclared' and change[0]:
            with pytest.raises(ParameterNotDeclaredException):
                node.set_parameters(params[:1])
            check_in_force(rig, name, verdict.groups)
            return
        (result,) = node.set_parameters(params[:1])
        verdicts = [verdict]
        results = [result]
    else:
        # The service sets them one by one, each on what the ones before it left.
        verdicts, groups = [], node.parameters
        for change in changes:
            verdicts.append(parameter_verdict(name, groups, [change], measured))
            groups = verdicts[-1].groups
        results = rig.call(name, SetParameters, params).results
    for change, verdict, result in zip(changes, verdicts, results, strict=True):
        rig.outcomes[name][verdict.why if not verdict.ok else 'taken'] += 1
        assert result.successful == verdict.ok, (change, result.reason, verdict)
        if not result.successful:
            check_refusal(result.reason, verdict, [change])
    check_in_force(rig, name, verdicts[-1].groups, changes)


VIA = st.sampled_from(['api', 'service', 'atomic'])
#: Cases sent first: (how, [(name, value), ...]).
LOOM_PARAMETER_CASES = [
    ('api', [('fell_position', 2.0)]),  # out of range (rclpy's descriptor)
    ('api', [('picks_per_minute', 3000.0 * (1 + 5e-7))]),  # within rclpy's 1e-6, not ours
    ('api', [('fell_position', 0.4)]),  # beyond max_displacement (the dataclass)
    ('service', [('safe_torque', 100.0)]),  # beyond torque_limit (across groups)
    ('service', [('velocity_noise', nan), ('encoder_counts', -1)]),
    # a wrong type; an integer for a float, taken as the float; a bool, refused
    ('service', [('picks_per_minute', 'fast'), ('picks_per_minute', 450),
                 ('picks_per_minute', True)]),
    ('atomic', [('fell_position', 0), ('picks_per_minute', 2**63 - 1)]),  # converted: range
    ('atomic', [('sim_rate', 4000.0)]),  # read-only
    ('api', [('mode', 'realtime')]),
    ('service', [('no_such_parameter', 1.0)]),
    ('atomic', [('velocity_noise', 0.0), ('no_such_parameter', 1.0)]),
    ('api', [('', 1.0)]),  # slips through rclpy's own check
    ('atomic', [('velocity_noise', 0.0), ('', 'x')]),
    ('service', [('command_timeout', 0.01), ('safe_torque', 1.0)]),  # taken
]
CONTROLLER_PARAMETER_CASES = [
    ('api', [('weight_torque', 1e-9)]),  # a refused design
    ('service', [('process_noise', 2000.0)]),  # a design that raises
    ('service', [('rise_fraction', 0.7)]),  # the fractions add up to more than a pick
    ('atomic', [('max_velocity', 2.0), ('beat_up_velocity', 1.0)]),
    ('api', [('max_acceleration', 50.0)]),  # an infeasible profile
    ('api', [('control_rate', 500.0)]),  # read-only
    ('api', [('safe_torque', 50.0)]),  # beyond torque_limit
    ('service', [('mode', 'fast'), ('mode', 'feedforward_only'), ('mode', 'closed_loop')]),
    ('atomic', [('use_sim_time', 'yes')]),
    # Valid only together: a fell too far for the profile in force, and the profile that
    # reaches it (the node must not check one against the other's old value).
    ('api', [('max_acceleration', 290.0)]),
    ('atomic', [('fell_position', 0.35), ('max_acceleration', 1500.0)]),
]


@fuzz('loom_parameters')
@given(calls=st.lists(st.tuples(VIA, parameter_changes(LOOM_GROUPS)), min_size=1,
                      max_size=4))
@example(calls=LOOM_PARAMETER_CASES)
def test_set_parameters_fuzz_the_loom(rig, calls):
    rig.run('loom_parameters', lambda r, call: set_parameters(r, LOOM_NAME, *call), calls)


@fuzz('controller_parameters')
@given(calls=st.lists(st.tuples(VIA, parameter_changes(CTL_GROUPS)), min_size=1,
                      max_size=4))
@example(calls=CONTROLLER_PARAMETER_CASES)
def test_set_parameters_fuzz_the_controller(rig, calls):
    rig.run('controller_parameters', lambda r, call: set_parameters(r, CTL_NAME, *call),
            calls)


def restore(rig: Rig, name: str) -> None:
    """Set every live parameter back to its value at start, atomically, through the service."""
    node = node_of(rig, name)
    start = rig.initial[name]
    changes = [(s.name, getattr(start[g], s.name)) for g, obj in node.parameters.items()
               for s in specs(obj) if s.live and getattr(obj, s.name) != getattr(start[g], s.name)]
    if changes:
        result = rig.call(name, SetParametersAtomically,
                          [Parameter(n, value=v) for n, v in changes]).result
        assert result.successful, result.reason
    check_in_force(rig, name, start)


def test_after_the_parameter_fuzz_both_nodes_run_on(rig):
    rig.after('loom_parameters', 'controller_parameters')
    # Every kind of outcome was met ('': refused by a check across fields or groups).
    kinds = {'taken', 'undeclared', 'read-only', 'type', 'range', ''}
    assert kinds <= set(rig.outcomes[LOOM_NAME]), rig.outcomes
    assert kinds | {'design refused'} <= set(rig.outcomes[CTL_NAME]), rig.outcomes
    refused = (dict(rig.sim.rejections.as_dict()), dict(rig.ctl.rejections.as_dict()))
    restore(rig, LOOM_NAME)
    drive_loom(rig, 600)
    restore(rig, CTL_NAME)
    assert_beats_up(drive_controller(rig, 700), ProfileParams().beat_up_velocity)
    assert_rejections_reported(rig.diagnostics(LOOM_NAME), refused[0])
    assert_rejections_reported(rig.diagnostics(CTL_NAME), refused[1])
    print(f'\nsent: {rig.sent}; outcomes: {rig.outcomes}; revivals: {rig.control.revivals}')


def test_refusals_name_what_was_set_and_a_failing_check_refuses(rig):
    """What the fuzz found in beatup_common.ros.params, pinned down on a node of its own."""
    node = rclpy.create_node('binding', context=rig.ros.context)
    try:
        def validator(groups):
            if groups['node'].safe_torque == 1.0:
                raise ZeroDivisionError('a check that fails')
            check_groups(groups)

        ParameterBinding(node, {'beater': BeaterParams(), 'shaft': ShaftParams(),
                                'node': LoomNodeParams()}, validator=validator)

        def refused(name, value):
            (result,) = node.set_parameters([Parameter(name, value=value)])
            assert not result.successful
            return result.reason

        # A check across groups names its own field: the reason names the one set too.
        assert refused('safe_torque', 100.0) == (
            'safe_torque: 100.0 N*m exceeds torque_limit 40.0 N*m; allowed [-torque_limit, '
            'torque_limit] N*m')
        reason = refused('torque_limit', 10.0)  # read-only: rclpy says so
        assert reason == 'Trying to set a read-only parameter: torque_limit.'
        (result,) = node.set_parameters([Parameter('max_displacement', value=0.2)])
        assert 'read-only' in result.reason
        # A failing check refuses the change instead of raising out of set_parameters.
        assert refused('safe_torque', 1.0) == (
            'safe_torque: could not be checked (ZeroDivisionError: a check that fails)')
        # rclpy takes a parameter named '' for a declared one: refused, not declared.
        assert refused('', 1.0) == (
            "undeclared parameter(s) ['']: the node has none of that name")
        assert not node.has_parameter('')
    finally:
        node.destroy_node()


def test_a_set_to_the_values_in_force_is_accepted_without_a_check(rig):
    """``ros2 param set`` of what ``get`` gave changes nothing: no check (a design, Ruckig)."""
    node = rclpy.create_node('binding_same', context=rig.ros.context)
    try:
        checks = []
        binding = ParameterBinding(node, {'beater': BeaterParams(), 'shaft': ShaftParams(),
                                          'node': LoomNodeParams()},
                                   validator=lambda groups: checks.append(groups))
        checks.clear()  # (the groups are checked once at construction)
        same = node.get_parameter('safe_torque').value
        (result,) = node.set_parameters([Parameter('safe_torque', value=same)])
        assert result.successful and checks == []
        (result,) = node.set_parameters([Parameter('safe_torque', value=same + 1.0)])
        assert result.successful and len(checks) == 1
        assert binding['node'].safe_torque == same + 1.0
    finally:
        node.destroy_node()
