"""Real-time settings (beatup_common.realtime) and the DDS transport choice (beatup_common.dds).

Both modules are pure: the system calls and the environment are passed in, so the logic is
tested without privileges; one test per setting applies it for real to a child process where
the system allows it (root or CAP_SYS_NICE / CAP_IPC_LOCK), and skips where it does not.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from beatup_common import dds
from beatup_common.realtime import (
    DEFAULT_SLICE_US,
    MCL_CURRENT,
    MCL_FUTURE,
    RELIST_ROUNDS,
    Outcome,
    RealtimeRequest,
    Syscalls,
    apply,
    current,
    fifo_permitted,
    set_thread_slice,
    thread_slice_ns,
    threads,
)
from beatup_common.schema import ParameterError, replace, specs
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_sim.ros.node_params import LoomNodeParams

ROOT = Path(__file__).resolve().parents[1]
NAMES = ('thread_priority', 'cpu_affinity', 'lock_memory')


class FakeCalls:
    """Records the calls; raises ``errors[name]`` (an errno) for the named call."""

    def __init__(self, slices: dict[int, int | None] | None = None, **errors: int) -> None:
        self.errors = errors
        self.slices = slices or {}  # tid -> the slice the kernel reports after the call
        self.calls: list[tuple] = []

    def _call(self, name: str, *args) -> None:
        self.calls.append((name, *args))
        err = self.errors.get(name)
        if err is not None:
            raise OSError(err, os.strerror(err))

    def _slice(self, tid: int, ns: int) -> int | None:
        self._call('slice', tid, ns)
        return self.slices.get(tid, ns)

    def syscalls(self) -> Syscalls:
        return Syscalls(lambda tid, prio: self._call('fifo', tid, prio),
                        lambda tid, cpus: self._call('affinity', tid, cpus),
                        lambda flags: self._call('mlockall', flags), self._slice)


# -- the parameters ------------------------------------------------------------------------


@pytest.mark.parametrize('cls', [LoomNodeParams, ControllerNodeParams])
def test_both_nodes_declare_the_settings_off_by_default(cls):
    by_name = {s.name: s for s in specs(cls)}
    assert [by_name[n].default for n in NAMES] == [0, -1, False]
    assert not any(by_name[n].live for n in NAMES)  # read-only: applied once, at start
    # The one setting that needs no privilege is on: a shorter slice than the kernel's.
    assert by_name['scheduler_slice'].default == DEFAULT_SLICE_US == 300
    assert not by_name['scheduler_slice'].live
    assert RealtimeRequest.of(cls()) == RealtimeRequest(scheduler_slice=300)
    assert RealtimeRequest.of(replace(cls(), scheduler_slice=0)).empty
    assert RealtimeRequest.of(replace(cls(), thread_priority=50, cpu_affinity=1,
                                      lock_memory=True)) == RealtimeRequest(50, 1, True, 300)


@pytest.mark.parametrize('cls', [LoomNodeParams, ControllerNodeParams])
@pytest.mark.parametrize('name, value', [('thread_priority', 100), ('thread_priority', -1),
                                         ('cpu_affinity', -2), ('cpu_affinity', 1024),
                                         ('scheduler_slice', -1), ('scheduler_slice', 1),
                                         ('scheduler_slice', 99),
                                         ('scheduler_slice', 100_001)])
def test_out_of_range_settings_are_refused(cls, name, value):
    with pytest.raises(ParameterError, match=name) as err:
        replace(cls(), **{name: value})
    if name == 'scheduler_slice':
        assert '100000' in str(err.value)  # the allowed range is named


@pytest.mark.parametrize('cls', [LoomNodeParams, ControllerNodeParams])
def test_the_slice_bounds_are_accepted(cls):
    for value in (0, 100, 100_000):
        assert replace(cls(), scheduler_slice=value).scheduler_slice == value


# -- apply, with fake system calls ------------------------------------------------------------


def test_a_default_request_makes_no_call():
    fake = FakeCalls()
    assert apply(RealtimeRequest(), tids=[1, 2], calls=fake.syscalls()) == []
    assert fake.calls == []


def test_every_thread_gets_the_priority_and_the_cpu_and_memory_is_locked_once():
    fake = FakeCalls()
    out = apply(RealtimeRequest(50, 1, True), tids=[11, 12, 13], calls=fake.syscalls())
    assert fake.calls == ([('affinity', t, (1,)) for t in (11, 12, 13)]
                          + [('fifo', t, 50) for t in (11, 12, 13)]
                          + [('mlockall', MCL_CURRENT | MCL_FUTURE)])
    assert MCL_CURRENT | MCL_FUTURE == 3  # <sys/mman.h> on Linux
    assert [(o.setting, o.applied) for o in out] == [
        ('cpu_affinity', True), ('thread_priority', True), ('lock_memory', True)]
    assert out[1].message == 'thread_priority: SCHED_FIFO priority 50 on 3 thread(s)'


def test_a_refusal_is_reported_with_its_errno_and_the_rest_still_applied():
    fake = FakeCalls(fifo=errno.EPERM, mlockall=errno.ENOMEM)
    out = apply(RealtimeRequest(50, 0, True), tids=[5, 6], calls=fake.syscalls())
    by = {o.setting: o for o in out}
    assert by['cpu_affinity'].applied
    assert not by['thread_priority'].applied and not by['lock_memory'].applied
    assert 'EPERM' in by['thread_priority'].message
    assert 'CAP_SYS_NICE' in by['thread_priority'].message
    assert 'ENOMEM' in by['lock_memory'].message and 'memlock' in by['lock_memory'].message
    # The first refused thread ends the attempt: the others are not tried.
    assert [c for c in fake.calls if c[0] == 'fifo'] == [('fifo', 5, 50)]


def test_the_slice_goes_to_every_thread_in_nanoseconds():
    fake = FakeCalls()
    out = apply(RealtimeRequest(scheduler_slice=300), tids=[7, 8], calls=fake.syscalls())
    assert fake.calls == [('slice', 7, 300_000), ('slice', 8, 300_000)]
    assert out == [Outcome('scheduler_slice', True,
                           'scheduler_slice: 300 us on 2 thread(s)')]


def test_a_thread_at_another_policy_keeps_its_own_and_is_counted_apart():
    fake = FakeCalls(slices={8: None})  # e.g. a SCHED_IDLE helper thread
    out = apply(RealtimeRequest(scheduler_slice=500), tids=[7, 8, 9], calls=fake.syscalls())
    assert out[0].applied
    assert out[0].message == ('scheduler_slice: 500 us on 2 thread(s) (1 thread(s) at '
                              'another policy left as they are)')


def test_a_kernel_that_ignores_the_slice_is_reported_not_applied():
    fake = FakeCalls(slices={7: 2_800_000})  # before Linux 6.12: the default slice stays
    out = apply(RealtimeRequest(scheduler_slice=300), tids=[7, 8], calls=fake.syscalls())
    assert [(o.setting, o.applied) for o in out] == [('scheduler_slice', False)]
    assert '2800 us' in out[0].message and '6.12' in out[0].message
    assert fake.calls == [('slice', 7, 300_000)]  # the first thread shows it: no more tried


def test_a_refused_slice_is_reported_and_the_rest_still_applied():
    fake = FakeCalls(slice=errno.EINVAL)
    out = apply(RealtimeRequest(cpu_affinity=0, scheduler_slice=300), tids=[7],
                calls=fake.syscalls())
    by = {o.setting: o for o in out}
    assert by['cpu_affinity'].applied and not by['scheduler_slice'].applied
    assert 'EINVAL' in by['scheduler_slice'].message


def test_at_sched_fifo_the_slice_is_left_out():
    # A SCHED_FIFO thread runs until it blocks: no slice to set, and no warning for the
    # default slice when the user asks for a priority.
    fake = FakeCalls()
    out = apply(RealtimeRequest(thread_priority=50, scheduler_slice=300), tids=[7],
                calls=fake.syscalls())
    assert [c[0] for c in fake.calls] == ['fifo']
    assert [(o.setting, o.applied) for o in out] == [('thread_priority', True)]


def test_threads_started_while_the_settings_are_applied_get_them_too():
    # A thread started by one that has no setting yet inherits the old one: listed again.
    listings = []

    def listing():
        listings.append(None)
        return [1, 2] if len(listings) == 1 else [1, 2, 3]

    fake = FakeCalls()
    out = apply(RealtimeRequest(cpu_affinity=0, scheduler_slice=300), calls=fake.syscalls(),
                list_threads=listing)
    assert [c[1] for c in fake.calls if c[0] == 'affinity'] == [1, 2, 3]
    assert [c[1] for c in fake.calls if c[0] == 'slice'] == [1, 2, 3]
    assert [o.message for o in out] == ['cpu_affinity: pinned to CPU 0 on 3 thread(s)',
                                        'scheduler_slice: 300 us on 3 thread(s)']


def test_a_process_that_keeps_starting_threads_is_listed_a_bounded_number_of_times():
    count = iter(range(100))
    fake = FakeCalls()
    apply(RealtimeRequest(scheduler_slice=300), calls=fake.syscalls(),
          list_threads=lambda: [next(count)])
    assert len(fake.calls) == RELIST_ROUNDS == 3


def test_a_thread_that_ended_meanwhile_is_skipped():
    calls = []

    def fifo(tid, prio):
        calls.append(tid)
        if tid == 2:
            raise OSError(errno.ESRCH, 'No such process')

    out = apply(RealtimeRequest(thread_priority=10), tids=[1, 2, 3],
                calls=Syscalls(fifo, lambda *a: None, lambda f: None))
    assert calls == [1, 2, 3]
    assert out == [Outcome('thread_priority', True,
                           'thread_priority: SCHED_FIFO priority 10 on 2 thread(s)')]


def test_threads_lists_this_process_including_a_new_thread():
    import threading
    started, release = threading.Event(), threading.Event()
    ids = []

    def body():
        ids.append(threading.get_native_id())
        started.set()
        release.wait()

    t = threading.Thread(target=body)
    t.start()
    started.wait()
    try:
        tids = threads()
        assert os.getpid() in tids and ids[0] in tids
    finally:
        release.set()
        t.join()


# -- apply, for real, in a child process ---------------------------------------------------


CHILD = """
import errno, json, sys, threading
from beatup_common.realtime import RealtimeRequest, apply, current, threads
def listed(read):  # each thread's value; one that ended after the listing is left out
    out = []
    for tid in threads():
        try:
            out.append(read(tid))
        except OSError as err:
            if err.errno != errno.ESRCH:
                raise
    return out
t = threading.Thread(target=threading.Event().wait, args=(5,), daemon=True); t.start()
out = apply(RealtimeRequest(*json.loads(sys.argv[1])))
print(json.dumps({'outcomes': [[o.setting, o.applied, o.message] for o in out],
                  'threads': listed(current), 'main': current()}))
"""


def _child(request: list) -> dict:
    import json
    env = {**os.environ, 'PYTHONPATH': str(ROOT / 'src')}
    done = subprocess.run([sys.executable, '-c', CHILD, json.dumps(request)], env=env,
                          capture_output=True, text=True, timeout=60, check=True)
    return json.loads(done.stdout)


def test_affinity_pins_every_thread_of_the_process():
    cpu = max(os.sched_getaffinity(0))
    got = _child([0, cpu, False])
    assert got['outcomes'] == [['cpu_affinity', True,
                                f'cpu_affinity: pinned to CPU {cpu} on 2 thread(s)']]
    assert [t['cpus'] for t in got['threads']] == [str(cpu)] * 2


@pytest.mark.skipif(not fifo_permitted(), reason='SCHED_FIFO is not permitted here')
def test_fifo_priority_is_set_on_every_thread_where_permitted():
    got = _child([50, -1, False])
    assert got['outcomes'][0][:2] == ['thread_priority', True]
    assert [(t['policy'], t['priority']) for t in got['threads']] == [('SCHED_FIFO', 50)] * 2
    assert current()['policy'] == 'SCHED_OTHER'  # this process is untouched


def _slices_supported() -> bool:
    """Whether this kernel takes a custom fair slice (Linux 6.12 and later), on a thread."""
    import threading
    got: list[int | None] = []

    def probe() -> None:
        try:
            got.append(set_thread_slice(0, 250_000))
        except OSError:
            got.append(None)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return got == [250_000]


@pytest.mark.skipif(not _slices_supported(), reason='this kernel takes no custom slice')
def test_the_slice_is_set_on_every_thread_and_inherited_and_no_privilege_is_needed():
    child = CHILD.replace('print(json.dumps({', """
from beatup_common.realtime import fifo_permitted, thread_slice_ns
late = []
t2 = threading.Thread(target=lambda: late.append(thread_slice_ns(0))); t2.start(); t2.join()
print(json.dumps({'slices': listed(thread_slice_ns), 'late': late,
                  'fifo': fifo_permitted(),
                  """)
    env = {**os.environ, 'PYTHONPATH': str(ROOT / 'src')}
    cmd = [sys.executable, '-c', child, '[0, -1, false, 300]']
    if shutil.which('setpriv'):  # every capability dropped, as an unprivileged user has
        cmd = ['setpriv', '--bounding-set=-all', '--inh-caps=-all', *cmd]
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=60,
                          check=True)
    got = json.loads(done.stdout)
    assert got['outcomes'] == [['scheduler_slice', True,
                                'scheduler_slice: 300 us on 2 thread(s)']]
    assert got['slices'] == [300_000, 300_000]
    assert got['late'] == [300_000]  # a thread started afterwards inherits it
    if shutil.which('setpriv'):
        assert not got['fifo']  # no privilege: SCHED_FIFO refused, the slice granted
    assert thread_slice_ns() != 300_000  # this process is untouched


@pytest.mark.skipif(not _slices_supported(), reason='this kernel takes no custom slice')
def test_an_idle_thread_keeps_its_policy_when_the_slice_is_set():
    import threading
    got = []

    def body() -> None:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        got.append(set_thread_slice(0, 300_000))
        got.append(os.sched_getscheduler(0))

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert got == [None, os.SCHED_IDLE]


def test_memory_locking_locks_the_resident_pages_or_says_why_not():
    got = _child([0, -1, True])
    setting, applied, message = got['outcomes'][0]
    assert setting == 'lock_memory'
    if applied:
        assert got['main']['locked_kb'] > 1000  # the interpreter alone is more than 1 MB
    else:
        assert 'refused' in message and 'memlock' in message


# -- the DDS transports ----------------------------------------------------------------------


def _env(**values: str) -> dict[str, str]:
    return dict(values)


def test_localhost_gets_the_udp_profile_and_the_system_default_range(tmp_path):
    env = _env(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    text = dds.configure(env, cwd=tmp_path)
    assert 'UDPv4 on 127.0.0.1' in text
    assert Path(env['FASTRTPS_DEFAULT_PROFILES_FILE']).name == dds.PROFILE
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    assert 'FASTDDS_BUILTIN_TRANSPORTS' not in env


def test_without_the_profile_file_the_stock_transports_stay(tmp_path, monkeypatch):
    def missing(name):
        raise FileNotFoundError(f'{name} not found')

    monkeypatch.setattr(dds, 'config_file', missing)
    env = _env(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    assert 'stock' in dds.configure(env, cwd=tmp_path)
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def test_the_deprecated_localhost_only_counts_as_localhost(tmp_path):
    env = _env(ROS_LOCALHOST_ONLY='1')
    dds.configure(env, cwd=tmp_path)
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    assert 'ROS_LOCALHOST_ONLY' not in env


@pytest.mark.parametrize('scope', ['', 'SUBNET', 'SYSTEM_DEFAULT'])
def test_other_ranges_keep_their_discovery_and_lose_shared_memory(scope, tmp_path):
    env = _env(ROS_AUTOMATIC_DISCOVERY_RANGE=scope, ROS_STATIC_PEERS='10.77.0.2')
    before = dict(env)
    dds.configure(env, cwd=tmp_path)
    assert env == {**before, 'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}


@pytest.mark.parametrize('env, says', [
    ({'BEATUP_DDS_PROFILE': 'off', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}, 'stock'),
    ({'FASTRTPS_DEFAULT_PROFILES_FILE': '/x.xml'}, '/x.xml'),
    ({'FASTDDS_DEFAULT_PROFILES_FILE': '/y.xml'}, '/y.xml'),
    ({'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}, 'rmw_cyclonedds_cpp'),
    ({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_STATIC_PEERS': 'h2'}, 'shared memory'),
    ({'FASTDDS_BUILTIN_TRANSPORTS': 'DEFAULT'}, 'as set'),
])
def test_the_user_s_choice_is_left_alone(env, says, tmp_path):
    before = dict(env)
    assert says in dds.configure(env, cwd=tmp_path)
    assert env == before


def test_a_profile_in_the_working_directory_is_the_user_s(tmp_path):
    (tmp_path / 'DEFAULT_FASTRTPS_PROFILES.xml').write_text('<profiles/>')
    env = _env(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    assert 'working directory' in dds.configure(env, cwd=tmp_path)
    assert env == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def test_the_profile_is_udp_on_loopback_with_unicast_discovery():
    ns = {'p': 'http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles'}
    root = ET.parse(ROOT / 'config' / dds.PROFILE).getroot()
    transports = root.findall('p:transport_descriptors/p:transport_descriptor', ns)
    assert [t.findtext('p:type', namespaces=ns) for t in transports] == ['UDPv4']
    assert [a.text for a in transports[0].findall('p:interfaceWhiteList/p:address', ns)] == [
        '127.0.0.1']
    (part,) = root.findall('p:participant', ns)
    assert part.get('is_default_profile') == 'true'
    rtps = part.find('p:rtps', ns)
    assert rtps.findtext('p:useBuiltinTransports', namespaces=ns) == 'false'
    builtin = rtps.find('p:builtin', ns)
    assert builtin.find('p:metatrafficMulticastLocatorList', ns) is None
    for tag in ('metatrafficUnicastLocatorList', 'initialPeersList'):
        addresses = [a.text for a in builtin.findall(f'p:{tag}/p:locator/p:udpv4/p:address', ns)]
        assert addresses == ['127.0.0.1'], tag


SHM_CHILD = """
import rclpy
from beatup_common import dds
print(dds.configure())
rclpy.init()
node = rclpy.create_node('shm_probe')
maps = open('/proc/self/maps').read()
print('fastrtps segments:', sum('/dev/shm/fastrtps' in line for line in maps.splitlines()))
node.destroy_node()
rclpy.shutdown()
"""


@pytest.mark.parametrize('choice, segments', [('auto', False), ('off', True)])
def test_a_participant_with_the_profile_maps_no_shared_memory(choice, segments):
    env = {**os.environ, 'PYTHONPATH': str(ROOT / 'src'), 'BEATUP_DDS_PROFILE': choice,
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    done = subprocess.run([sys.executable, '-c', SHM_CHILD], env=env, capture_output=True,
                          text=True, timeout=60, check=True)
    count = int(done.stdout.split('fastrtps segments:')[1].split()[0])
    assert (count > 0) == segments, done.stdout



def test_yield_cpu_raises_the_niceness_and_refuses_out_of_range():
    """The tools beside the loop run nicer; any process may do that without privileges."""
    code = ('import os; from beatup_common.realtime import yield_cpu; b = os.nice(0); '
            'print(yield_cpu(7), os.nice(0) - b, yield_cpu(20), os.nice(0) - b)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60, env={**os.environ, 'PYTHONPATH': str(ROOT / 'src')})
    first, raised, refused = out.stdout.split(' ', 2)
    assert (first, int(raised)) == ('None', 7), out
    assert refused.startswith('--nice 20 is not in [0, 19]') and refused.split()[-1] == '7'


def test_record_and_monitor_default_to_yielding_the_cpu():
    from beatup_common.realtime import TOOL_NICE
    from beatup_control.tools import monitor, record
    assert record._parser().parse_args([]).nice == TOOL_NICE == 10
    with pytest.raises(SystemExit) as exit_:
        monitor.main(['--nice', '25'])  # refused before any ROS work
    assert exit_.value.code == 2


# -- the parameter, end to end: a node's executable ----------------------------------------


def _start_loom(*args: str, until: str, timeout: float) -> tuple[subprocess.Popen, str]:
    """Start ``loom_sim`` (lockstep: it waits for a controller); its log until ``until``."""
    from rosutil import read_until
    params = ['--ros-args', '--params-file', str(ROOT / 'config' / 'loom.yaml'),
              '-p', 'mode:=lockstep', *args]
    proc = subprocess.Popen([str(Path(sys.executable).parent / 'loom_sim'), *params],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED='1'))
    log = read_until(proc, 'lockstep: state', 60.0)
    return proc, log + read_until(proc, until, timeout)


def _slices_of(pid: int) -> dict[int, int]:
    """Slice [ns] of each thread of ``pid`` at SCHED_OTHER."""
    out = {}
    for tid in threads(pid):
        try:
            if os.sched_getscheduler(tid) == os.SCHED_OTHER:
                out[tid] = thread_slice_ns(tid)
        except ProcessLookupError:
            continue
    return out


@pytest.mark.skipif(not _slices_supported(), reason='this kernel takes no custom slice')
@pytest.mark.parametrize('value', [None, 0, 1000])
def test_the_node_executable_applies_its_slice_to_every_thread(value):
    args = () if value is None else ('-p', f'scheduler_slice:={value}')
    # The settings are applied once the node is built: logged after its start-up line (with
    # none to apply, nothing is logged: 3 s of waiting for a line that must not come).
    from beatup_control.tools.demo import stop_node
    proc, log = (_start_loom(*args, until='real time: scheduler_slice', timeout=30.0)
                 if value != 0 else _start_loom(*args, until='real time:', timeout=3.0))
    try:
        slices = _slices_of(proc.pid)
    finally:
        stop_node(proc)
    us = DEFAULT_SLICE_US if value is None else value
    assert len(slices) > 5, log  # the executor's and the DDS threads
    if us:
        assert f'real time: scheduler_slice: {us} us on ' in log, log
        assert set(slices.values()) == {us * 1000}, slices
    else:
        assert 'scheduler_slice' not in log, log
        assert us * 1000 not in slices.values()
        assert len(set(slices.values())) == 1  # the kernel's own, alike on every thread
