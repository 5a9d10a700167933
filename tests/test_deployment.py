"""Deployment ("two hosts"): the loop across a network link, and looms that never cross.

1. ``loom_sim`` (lockstep) and ``beatup_controller`` (sim time) as two executables in two
   network namespaces joined by a veth pair, DDS over UDP only, discovery on the subnet: the
   closed loop runs 100 picks over the link and gives the per-pick metrics of the same loop
   in one process and of ``beatup_control.offline``, read from a bag ``beatup_record`` wrote
   beside the loom; the veth's byte counters show the traffic went over the link.
2. Two looms on two ROS_DOMAIN_IDs in one process never see each other's topics.
3. Two looms in two namespaces of one domain (``/clock`` remapped into each) never cross: each
   closed loop equals its own offline run while the other runs beside it.

The recorder is no part of the lockstep loop, which runs as fast as the two nodes answer, and
the loom's writers keep 10 samples: a recorder that falls behind loses messages for good. So
the run starts the loom first, the controller last, gives the recorder a higher priority and
every participant 4 MiB socket buffers (each measure answers a loss seen on this loaded
2-core machine, see docs/deployment.md), and checks that the bag holds every message.

The namespaces need root (``ip netns add``); the test skips with the reason where that fails.
Each run uses namespace and veth names with its pid and a random DDS domain, and deletes them.
"""

from __future__ import annotations

import collections
import contextlib
import dataclasses
import os
from pathlib import Path
import random
import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import rclpy
from rclpy.parameter import Parameter
from rosbags.rosbag2 import Reader
import rosutil
from rosutil import read_until
from sensor_msgs.msg import JointState

from beatup_common.interfaces import IMPACT, JOINT_COMMANDS, JOINT_STATES, QOS, SHAFT_JOINT
from beatup_control.metrics import PickMetrics
from beatup_control.offline import run as offline_run
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.tools.bagdata import JointStates, read_bag
from beatup_control.tools.record import BagRecorder
from beatup_control.tools.report import bag_metrics
from beatup_sim.model import TWO_PI, ShaftParams
from beatup_sim.ros.node import LoomSimNode

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
#: The controller's file first, so that ``-p`` wins over both (see config/controller.yaml).
PARAMS_FILES = ['--ros-args', '--params-file', str(ROOT / 'config' / 'controller.yaml'),
                '--params-file', str(ROOT / 'config' / 'loom.yaml')]
PICKS = 100
PPM = 600.0  # 100 control periods a pick at 1 kHz: 10 000 periods for the run
SUBNET = '10.77.0'  # inside the two namespaces only: it cannot meet the host's routes
#: Integer fields of the per-pick metrics are compared exactly, the others to this [s, rad...].
ATOL = 1e-12
PROBE = 'import sys, rosutil; sys.exit(rosutil.probe_main(sys.argv[1:]))'
#: lockstep_resend of the loom over the link [s]: the loop starts at a resend that comes
#: 0 to RESEND s after the controller met the loom, well after it met the recorder.
RESEND = 2.0
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="beatup_two_hosts" is_default_profile="true">
    <rtps>
      <sendSocketBufferSize>4194304</sendSocketBufferSize>
      <listenSocketBufferSize>4194304</listenSocketBufferSize>
    </rtps>
  </participant>
</profiles>
"""


# -- helpers --------------------------------------------------------------------------------


def other_domain(*taken: int) -> int:
    """A random DDS domain, not one of ``taken`` (1..101: ports clear of Linux's ephemeral)."""
    free = sorted(set(range(1, 102)) - set(taken))
    return random.SystemRandom().choice(free)


def run_domain() -> int:
    return int(os.environ['ROS_DOMAIN_ID'])  # set by tests/conftest.py


def unused_domain(*taken: int, listen: float = 0.5) -> int:
    """A random domain on which no other node shows up on this machine within ``listen`` s."""
    for _ in range(10):
        domain = other_domain(*taken)
        with contextlib.closing(rosutil.DomainRos(domain)) as ros:
            node = ros.add(rclpy.create_node('domain_check', context=ros.context))
            ros.spin_for(listen)
            if node.get_node_names_and_namespaces() == [('domain_check', '/')]:
                return domain
        taken += (domain,)
    raise RuntimeError(f'no unused DDS domain found (tried {taken})')


def loop_metrics(bag: Path, picks: int, namespace: str | None = None) -> PickMetrics:
    """Per-pick metrics of the first ``picks`` picks of a lockstep bag, checked complete.

    A waiting lockstep loom sends its awaited state again (``lockstep_resend``): the first copy
    of each stamp is kept. Every state up to the first of pick ``picks`` must be in the bag,
    with the command and reference answering it, so the metrics see the whole loop.
    """
    data = read_bag(bag, namespace)
    js = data.joint_states
    _, first = np.unique(js.t, return_index=True)
    js = JointStates(*(getattr(js, f.name)[first] for f in dataclasses.fields(JointStates)))
    n = js.t.size
    np.testing.assert_allclose(js.t, np.arange(n) * 1e-3, rtol=0, atol=ATOL,
                               err_msg='the bag misses states')
    ends = np.flatnonzero(js.pick >= picks)
    assert ends.size, f'the bag ends in pick {js.pick[-1]:.0f}, before pick {picks}'
    end = int(ends[0]) + 1  # up to the first state of pick `picks`
    for name, answered in (('command', data.commands.t), ('reference', data.reference.t)):
        missing = np.setdiff1d(js.t[:end], answered)
        assert missing.size == 0, f'no {name} in the bag for the states at {missing[:5]} s'
    m = bag_metrics(dataclasses.replace(data, joint_states=js))
    assert len(m) >= picks
    return PickMetrics(*(values[:picks] for values in m))


def offline_metrics(ppm: float, picks: int) -> PickMetrics:
    m = offline_run(shaft=ShaftParams(picks_per_minute=ppm), picks=picks).metrics()
    # a bag holds no demand (PickMetrics._replace trips over its __len__, the pick count)
    return PickMetrics(*(np.full(len(m), np.nan) if f == 'demand_peak' else v
                         for f, v in zip(PickMetrics._fields, m)))


def assert_same_metrics(mine: PickMetrics, theirs: PickMetrics) -> float:
    """Counts exactly, the rest to :data:`ATOL`; return the largest difference found."""
    worst = 0.0
    for name in PickMetrics._fields:
        a, b = getattr(mine, name), getattr(theirs, name)
        assert a.shape == b.shape, name
        if np.issubdtype(b.dtype, np.integer):
            np.testing.assert_array_equal(a, b, err_msg=name)
            continue
        np.testing.assert_allclose(a, b, rtol=0, atol=ATOL, err_msg=name)
        finite = np.isfinite(b)
        if finite.any():
            worst = max(worst, float(np.max(np.abs(a[finite] - b[finite]))))
    return worst


def payload(bag: Path) -> dict[str, tuple[int, int]]:
    """``topic -> (messages, bytes of serialized CDR)`` as received by the recorder."""
    totals: dict[str, list[int]] = collections.defaultdict(lambda: [0, 0])
    with Reader(bag) as reader:
        for conn, _, raw in reader.messages():
            totals[conn.topic][0] += 1
            totals[conn.topic][1] += len(raw)
    return {topic: (n, size) for topic, (n, size) in totals.items()}


def parameters(**values) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def run_in_process(bag: Path, ppm: float, picks: int) -> float:
    """The same loop in one process and one executor, recorded; return its wall time [s].

    Timed as over the link: from the first step to the first state of pick ``picks``.
    """
    with rosutil.ros_session(PARAMS_FILES, executor='events') as ros:
        recorder = BagRecorder(ros.context, bag)
        ros.add(recorder.node)
        recorder.start()
        sim = ros.add(LoomSimNode(context=ros.context, parameter_overrides=parameters(
            mode='lockstep', picks_per_minute=ppm)))
        # As beatup_demo: everything recorded from the first state, then the controller.
        assert ros.spin_until(lambda: recorder.matched(JOINT_STATES) > 0
                              and recorder.matched(IMPACT) > 0, 20.0)
        ros.add(BeatupControllerNode(context=ros.context, parameter_overrides=parameters(
            picks_per_minute=ppm, use_sim_time=True)))
        assert ros.spin_until(lambda: sim.step_index > 0, 20.0)
        t0 = time.monotonic()
        assert ros.spin_until(lambda: sim.model.shaft.pick >= picks, 120.0)
        wall = time.monotonic() - t0
        sim.hold()
        recorder.drain(ros.executor)
        recorder.close()
    return wall


# -- two hosts: two network namespaces and a veth pair -----------------------------------------


@dataclasses.dataclass(frozen=True)
class Host:
    """One end of the link: a network namespace, its veth and its address."""

    netns: str
    veth: str
    address: str

    def command(self, *argv: str) -> list[str]:
        """``argv`` run inside the namespace."""
        return ['ip', 'netns', 'exec', self.netns, *argv]

    def counters(self) -> tuple[int, int]:
        """``(rx_bytes, tx_bytes)`` of the veth, read inside the namespace."""
        stats = f'/sys/class/net/{self.veth}/statistics'
        out = _ip('netns', 'exec', self.netns, 'cat', f'{stats}/rx_bytes', f'{stats}/tx_bytes')
        rx, tx = out.split()
        return int(rx), int(tx)


    def udp_receive_errors(self) -> int:
        """Datagrams the namespace dropped for a full socket buffer (Udp RcvbufErrors)."""
        lines = [line.split() for line in _ip('netns', 'exec', self.netns, 'cat',
                                              '/proc/net/snmp').splitlines()
                 if line.startswith('Udp:')]
        return int(lines[1][lines[0].index('RcvbufErrors')])


def _ip(*argv: str, check: bool = True) -> str:
    done = subprocess.run(['ip', *argv], capture_output=True, text=True, timeout=20)
    if check and done.returncode:
        raise RuntimeError(f'ip {" ".join(argv)}: {done.stderr.strip()}')
    return done.stdout


@pytest.fixture
def two_hosts():
    """Two network namespaces joined by a veth pair, on one /24, deleted afterwards."""
    if shutil.which('ip') is None:
        pytest.skip('two hosts need iproute2 (`ip netns`), which is not installed')
    if os.geteuid() != 0:
        pytest.skip('two hosts need `ip netns add`, which needs root (this run is not root)')
    tag = str(os.getpid())
    hosts = [Host(f'bu{tag}{end}', f'bv{tag}{end}', f'{SUBNET}.{i + 1}')
             for i, end in enumerate('ab')]
    try:
        added = subprocess.run(['ip', 'netns', 'add', hosts[0].netns], capture_output=True,
                               text=True, timeout=20)
        if added.returncode:
            pytest.skip(f'`ip netns add` is not permitted here: {added.stderr.strip()}')
        _ip('netns', 'add', hosts[1].netns)
        _ip('link', 'add', hosts[0].veth, 'type', 'veth', 'peer', 'name', hosts[1].veth)
        for host in hosts:
            _ip('link', 'set', host.veth, 'netns', host.netns)
            _ip('-n', host.netns, 'addr', 'add', f'{host.address}/24', 'dev', host.veth)
            _ip('-n', host.netns, 'link', 'set', 'lo', 'up')
            _ip('-n', host.netns, 'link', 'set', host.veth, 'up')
            # Fast DDS discovers by multicast (SPDP): route it onto the link.
            _ip('-n', host.netns, 'route', 'add', '224.0.0.0/4', 'dev', host.veth)
        yield hosts
    finally:
        for host in hosts:
            _ip('netns', 'del', host.netns, check=False)  # deletes the veth inside it too
        _ip('link', 'del', hosts[0].veth, check=False)  # if it never left the host's netns
        left = _ip('netns', 'list', check=False)
        assert not any(h.netns in left for h in hosts), f'network namespaces left: {left}'


def _stop(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """SIGINT (the executables close cleanly on it), SIGKILL if that does not end it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=timeout)
            return None
    return proc.returncode


def test_closed_loop_over_a_veth_between_two_network_namespaces(two_hosts, tmp_path):
    loom_host, controller_host = two_hosts
    domain = other_domain(run_domain())  # unused: nothing else runs in the new namespaces
    env = {**os.environ, 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET',  # conftest's LOCALHOST would not leave lo
           'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4',  # no shared memory across /dev/shm
           'PYTHONPATH': os.pathsep.join([str(ROOT / 'tests'),
                                          os.environ.get('PYTHONPATH', '')]).rstrip(os.pathsep)}
    for name in ('ROS_STATIC_PEERS', 'ROS_LOCALHOST_ONLY'):
        env.pop(name, None)
    # Socket buffers of 4 MiB (net.core.rmem_max here): with the default 208 KiB the
    # recorder's socket overflowed on this loaded machine and the bag lost what the loom's
    # writer (10 samples deep) no longer held.
    profile = tmp_path / 'fastdds.xml'
    profile.write_text(FASTDDS_PROFILE)
    env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profile)
    bag = tmp_path / 'over_veth'
    ppm = ['-p', f'picks_per_minute:={PPM}']
    procs: dict[str, subprocess.Popen] = {}

    def start(name: str, host: Host, argv: list[str], stdout=subprocess.DEVNULL):
        if name == 'record':
            # The recorder is no part of the lockstep loop, which runs flat out: on a loaded
            # machine it fell behind, and the loom's writer keeps 10 samples, so a recorder
            # further behind loses them for good. A logger runs at a higher priority.
            argv = ['nice', '-n', '-10', *argv]
        log = open(tmp_path / f'{name}.log', 'w')
        procs[name] = subprocess.Popen(host.command(*argv), env=env, stdout=stdout,
                                       stderr=log, text=True)
        log.close()
        return procs[name]

    def logs() -> str:
        return '\n'.join(f'--- {p.name}\n{p.read_text()[-2000:]}'
                         for p in sorted(tmp_path.glob('*.log')))

    before = [h.counters() for h in two_hosts]
    t_start = time.monotonic()
    try:
        # Beside the loom: the recorder and a probe that gates the start and counts picks.
        start('record', loom_host, [str(BIN / 'beatup_record'), '-o', str(bag)],
              stdout=subprocess.PIPE)
        start('loom', loom_host, [str(BIN / 'loom_sim'), *PARAMS_FILES, *ppm,
                                  '-p', 'mode:=lockstep', '-p', f'lockstep_resend:={RESEND}'])
        probe = start('probe', loom_host, [
            sys.executable, '-c', PROBE, str(PICKS),
            *(f'pub:/{t}:loom_sim' for t in ('joint_states', 'beater/impact')),
            *(f'sub:/{t}:beatup_record' for t in ('joint_states', 'beater/impact',
                                                   'joint_commands', 'beater/reference'))],
            stdout=subprocess.PIPE)
        # The controller last, once the loom and the recorder are on the probe's graph: the
        # idle loom waits for its first command, and the controller's publishers reach the
        # idle recorder as its subscription reaches the loom, which sends its first state
        # again only every RESEND s. (Started before the loom, the controller heard the
        # loom's first state before the recorder did in 4 runs of 16 here: up to the first
        # 1645 states were missing from the bag; with the loom first and the default resend
        # of 0.5 s, 1 run of 9 lost the first 450 commands.)
        seen = read_until(probe, 'ready', 45.0)
        assert 'ready' in seen, 'the loom and the recorder never met\n' + logs()
        start('controller', controller_host, [str(BIN / 'beatup_controller'), *PARAMS_FILES,
                                               *ppm, '-p', 'use_sim_time:=true'])
        seen += read_until(probe, f'pick {PICKS} ', 90.0)
        done = re.search(rf'^pick {PICKS} ([\d.]+)$', seen, re.M)
        assert done, (f'{PICKS} picks not reached over the link; the probe saw:\n'
                      f'{seen[-500:]}\n{logs()}')
        wall = float(done.group(1)) - float(re.search(r'^stepping ([\d.]+)$', seen,
                                                      re.M).group(1))
        # The loom first: the controller then falls quiet, and the recorder drains last.
        for name in ('loom', 'controller', 'record', 'probe'):
            assert _stop(procs[name]) == 0, f'{name} did not end cleanly on SIGINT\n{logs()}'
        recorded = procs['record'].stdout.read()
    finally:
        for proc in procs.values():
            _stop(proc)
    total = time.monotonic() - t_start
    after = [h.counters() for h in two_hosts]
    dropped = [h.udp_receive_errors() for h in two_hosts]
    assert 'Bag ' in recorded, recorded

    try:
        over_veth = loop_metrics(bag, PICKS)
    except AssertionError as err:
        raise AssertionError(f'{err}\nUDP datagrams dropped for full socket buffers in the '
                             f'two namespaces: {dropped}') from None
    offline = offline_metrics(PPM, PICKS)
    worst = assert_same_metrics(over_veth, offline)
    assert (over_veth.impacts == 1).all()  # a real loop: every pick beats up once

    # Bytes the run must have sent over the link (serialized payload, without the RTPS, UDP,
    # IP and Ethernet headers the counters also count): each state the controller answered
    # went to it, each step of the loom took a command from it, and the recorder received
    # its own copy of every command and reference.
    sizes = payload(bag)
    n_states, state_bytes = sizes['/joint_states']
    n_cmd, cmd_bytes = sizes['/joint_commands']
    n_ref, ref_bytes = sizes['/beater/reference']
    data = read_bag(bag)
    answered = np.unique(data.commands.t).size
    steps = np.unique(data.joint_states.t).size - 1
    to_controller = answered * state_bytes // n_states
    to_loom = (steps + n_cmd) * cmd_bytes // n_cmd + ref_bytes
    (rx_a, tx_a), (rx_b, tx_b) = (np.subtract(a, b) for a, b in zip(after, before))
    assert answered >= PICKS * 100 and steps >= PICKS * 100
    assert tx_a >= to_controller and rx_b >= to_controller, (tx_a, rx_b, to_controller)
    assert rx_a >= to_loom and tx_b >= to_loom, (rx_a, tx_b, to_loom)

    in_process = run_in_process(tmp_path / 'in_process', PPM, PICKS)
    assert_same_metrics(loop_metrics(tmp_path / 'in_process', PICKS), offline)
    print(f'\n{PICKS} picks at {PPM:g} ppm ({steps} periods) over the veth: {wall:.2f} s '
          f'({steps / wall:.0f} periods/s; whole test part {total:.1f} s), in one process '
          f'{in_process:.2f} s; loom side tx {tx_a} B (payload bound {to_controller} B), rx '
          f'{rx_a} B (bound {to_loom} B); {n_states} states, {n_cmd} commands, {n_ref} '
          f'references in the bag; largest metric difference to offline {worst:.1e}; UDP '
          f'datagrams dropped for full socket buffers {dropped}')


# -- isolation: domains and namespaces ----------------------------------------------------------


class ShaftListener:
    """Counts ``joint_states`` by main-shaft speed: which loom (by its speed) was heard."""

    def __init__(self, node, topic: str = JOINT_STATES) -> None:
        self.node = node
        self.speeds: collections.Counter[float] = collections.Counter()
        node.create_subscription(JointState, topic, self._on_state, QOS[JOINT_STATES])

    def _on_state(self, msg: JointState) -> None:
        self.speeds[round(msg.velocity[list(msg.name).index(SHAFT_JOINT)], 6)] += 1

    @property
    def heard(self) -> int:
        return sum(self.speeds.values())


def test_two_domains_on_one_machine_never_see_each_other():
    """Two realtime looms, same names, on two domains: each domain holds only its own."""
    first = unused_domain(run_domain())
    domains = (first, unused_domain(run_domain(), first))
    speeds = {domains[0]: 300.0, domains[1]: 450.0}  # ppm: tells the looms apart
    with contextlib.ExitStack() as stack:
        sessions, listeners = {}, {}
        for d in domains:
            ros = stack.enter_context(contextlib.closing(rosutil.DomainRos(d)))
            ros.sim(mode='realtime', picks_per_minute=speeds[d])
            listeners[d] = ShaftListener(ros.add(rclpy.create_node('listener',
                                                                   context=ros.context)))
            sessions[d] = ros

        def spin_all(until, timeout: float) -> bool:
            deadline = time.monotonic() + timeout
            while not until():
                if time.monotonic() > deadline:
                    return False
                for ros in sessions.values():
                    ros.executor.spin_once(timeout_sec=0.001)
            return True

        assert spin_all(lambda: all(lis.heard >= 200 for lis in listeners.values()), 20.0)
        t0 = time.monotonic()
        spin_all(lambda: time.monotonic() - t0 > 1.5, 5.0)  # longer than discovery took
        for d, lis in listeners.items():
            expected = round(speeds[d] / 60.0 * TWO_PI, 6)
            assert dict(lis.speeds) == {expected: lis.heard}, (d, lis.speeds)
            node = lis.node
            pubs = node.get_publishers_info_by_topic('/' + JOINT_STATES)
            assert [(p.node_name, p.node_namespace) for p in pubs] == [('loom_sim', '/')]
            # (hidden nodes, named _..., are not counted: the loom's off-path helper)
            names = [n for n in node.get_node_names_and_namespaces()
                     if not n[0].startswith('_')]
            assert sorted(names) == [('listener', '/'), ('loom_sim', '/')], names
        print(f'\ndomains {domains}: heard {[lis.heard for lis in listeners.values()]} states, '
              'each only from its own loom')


def test_two_namespaces_on_one_domain_never_cross(tmp_path):
    """Looms /a (600 ppm) and /b (300 ppm), lockstep, ``/clock`` remapped into each.

    For 2.2 s (and 1000 steps of /a at least) only /a has a controller: /b's loom, resending
    its first state, counts no command at all while /a's controller answers /a's states and
    refuses none.
    Then /b gets its controller: both loops run side by side and each equals its offline run.
    """
    ppm = {'/a': 600.0, '/b': 300.0}
    b_picks = 10
    with rosutil.ros_session(PARAMS_FILES, executor='events') as ros:
        def clock_args(ns: str) -> list[str]:
            return ['--ros-args', '-r', f'/clock:={ns}/clock']  # /clock is global otherwise

        recorders, sims, controllers = {}, {}, {}
        for ns in ppm:
            recorders[ns] = BagRecorder(ros.context, tmp_path / ns.strip('/'), namespace=ns,
                                        node_name=f'record_{ns.strip("/")}')
            ros.add(recorders[ns].node)
            recorders[ns].start()
            sims[ns] = ros.add(LoomSimNode(
                context=ros.context, namespace=ns, cli_args=clock_args(ns),
                parameter_overrides=parameters(mode='lockstep', picks_per_minute=ppm[ns])))
        assert ros.spin_until(lambda: all(r.matched(JOINT_STATES) and r.matched(IMPACT)
                                          for r in recorders.values()), 20.0)

        def controller(ns: str) -> BeatupControllerNode:
            return ros.add(BeatupControllerNode(
                context=ros.context, namespace=ns, cli_args=clock_args(ns),
                parameter_overrides=parameters(picks_per_minute=ppm[ns], use_sim_time=True)))

        controllers['/a'] = controller('/a')
        t0 = time.monotonic()
        a, b, ctl_a = sims['/a'], sims['/b'], controllers['/a']
        # /b resends its state 0 at 1.0, 1.5 and 2.0 s: every copy reaches what listens on it.
        assert ros.spin_until(lambda: time.monotonic() - t0 >= 2.2 and a.step_index >= 1000,
                              60.0)
        node = recorders['/a'].node
        assert a.step_index >= 1000 and a.commands_accepted == a.step_index
        assert ctl_a.commands_published >= a.step_index and ctl_a.rejections.total == 0
        assert recorders['/b'].counts['/b/joint_states'] >= 3  # /b was publishing
        assert (b.step_index, b.commands_accepted, b.rejections.total) == (0, 0, 0)
        assert [p.node_namespace for p in node.get_publishers_info_by_topic(
            '/a/' + JOINT_COMMANDS)] == ['/a']
        assert node.get_publishers_info_by_topic('/b/' + JOINT_COMMANDS) == []
        assert node.get_publishers_info_by_topic('/clock') == []
        phase1 = (a.step_index, ctl_a.commands_published, time.monotonic() - t0)

        controllers['/b'] = controller('/b')
        assert ros.spin_until(lambda: b.model.shaft.pick >= b_picks, 60.0)
        for sim in sims.values():
            sim.hold()
        for rec in recorders.values():
            rec.drain(ros.executor)
            rec.close()
        a_picks = a.model.shaft.pick
        for ns in ppm:
            assert sims[ns].rejections.total == 0 and controllers[ns].rejections.total == 0
            assert sims[ns].commands_accepted == sims[ns].step_index
    assert_same_metrics(loop_metrics(tmp_path / 'a', a_picks, '/a'),
                        offline_metrics(ppm['/a'], a_picks))
    assert_same_metrics(loop_metrics(tmp_path / 'b', b_picks, '/b'),
                        offline_metrics(ppm['/b'], b_picks))
    print(f'\nalone for {phase1[2]:.1f} s /a stepped {phase1[0]} times on {phase1[1]} commands, '
          f'/b none; then side by side /a {a_picks} picks and /b {b_picks}, each equal to '
          'its offline run')
