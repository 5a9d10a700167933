"""Shared plumbing of the ROS benchmarks: environment, processes, load sampling, traces.

- :func:`ros_env`: a fresh random ``ROS_DOMAIN_ID`` (as tests/conftest.py picks one),
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a private log folder;
- :class:`Processes`: every process a benchmark starts, stopped on exit even on failure
  (SIGINT, then SIGKILL after a grace period);
- :class:`Sampler`: a thread that samples the load average, the machine's CPU time and the
  CPU time and resident memory of the benchmark's processes twice a second, so that each
  result is reported beside the load it was measured under;
- :func:`load_traces` and :func:`loop_stats`: read the ``BEATUP_TRACE`` files of the nodes
  (:mod:`beatup_common.ros.trace`) and compute round trips, served periods and compute times;
- :func:`shown` and :func:`scrub`: paths as results print them (repository-relative, never
  the checkout's absolute path or a scratch folder).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
import dataclasses
import json
import os
from pathlib import Path
import random
import signal
import subprocess
import sys
import sysconfig
import tempfile
import threading
import time
from typing import Any

import numpy as np
import psutil

REPO = Path(__file__).resolve().parent.parent
#: The controller's file first, so that ``-p`` wins over both (see config/controller.yaml:
#: rcl applies the node blocks in file order, and ``-p`` joins the ``/**`` block of loom.yaml).
CONFIG = [str(REPO / 'config' / 'controller.yaml'), str(REPO / 'config' / 'loom.yaml')]
SIM_MODULE = 'beatup_sim.ros.node'
CONTROLLER_MODULE = 'beatup_control.ros.node'
PERIOD_NS = 1_000_000  # 1 kHz


def shown(path: str | os.PathLike[str]) -> str:
    """Return ``path`` as a result may print it: relative to the repository, else its name.

    Results in ``bench/results/`` carry no machine paths: a path inside the checkout is
    written relative to it, any other (a scratch folder, another checkout) as ``<name>``.
    """
    path = Path(path).resolve()
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else f'<{path.name}>'


def scrub(text: str) -> str:
    """Return ``text`` with the machine's absolute paths made relative (profiles, logs).

    The interpreter's site-packages becomes ``<site-packages>``, the checkout the empty
    prefix (repository-relative), the temporary folder ``<tmp>``.
    """
    for prefix, name in ((sysconfig.get_paths()['purelib'], '<site-packages>'),
                         (str(REPO), ''), (tempfile.gettempdir(), '<tmp>')):
        text = text.replace(prefix + os.sep, name + os.sep if name else '')
    return text


def random_domain() -> int:
    """Return a random ROS domain id in [1, 200) (as tests/conftest.py picks one)."""
    return random.SystemRandom().randrange(1, 200)


def ros_env(domain: int | None = None, **extra: str) -> dict[str, str]:
    """Return an environment for ROS processes on their own domain, localhost only."""
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(random_domain() if domain is None else domain)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_LOG_DIR', f'/tmp/beatup-bench-log-{os.getpid()}')
    env.update(extra)
    return env


def node_command(module: str, params: dict[str, Any] | None = None,
                 namespace: str | None = None) -> list[str]:
    """``python -m module --ros-args --params-file controller.yaml --params-file loom.yaml``."""
    cmd = [sys.executable, '-m', module, '--ros-args']
    for path in CONFIG:
        cmd += ['--params-file', path]
    for name, value in (params or {}).items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        cmd += ['-p', f'{name}:={text}']
    if namespace:
        cmd += ['-r', f'__ns:={namespace}']
    return cmd


class Processes:
    """Processes started by a benchmark; all stopped on :meth:`stop` or leaving ``with``."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def start(self, cmd: Sequence[str], env: dict[str, str], quiet: bool = True
              ) -> subprocess.Popen:
        """Start ``cmd`` (stdout and stderr to /dev/null when ``quiet``)."""
        out = subprocess.DEVNULL if quiet else None
        proc = subprocess.Popen(list(cmd), env=env, stdout=out, stderr=out)
        self.procs.append(proc)
        return proc

    def stop(self, grace: float = 10.0) -> list[int | None]:
        """SIGINT every process still running, wait ``grace`` s, SIGKILL the rest."""
        for proc in self.procs:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + grace
        codes = []
        for proc in self.procs:
            try:
                codes.append(proc.wait(timeout=max(0.1, deadline - time.monotonic())))
            except subprocess.TimeoutExpired:
                proc.kill()
                codes.append(proc.wait())
        self.procs = []
        return codes

    def __enter__(self) -> Processes:  # noqa: D105
        return self

    def __exit__(self, *exc: object) -> None:  # noqa: D105
        self.stop()


@dataclasses.dataclass
class Sample:
    """One sample of the machine and the benchmark's processes."""

    t: float
    load1: float
    cpu_busy: float  # machine CPU seconds not idle, all cores
    procs: dict[int, tuple[float, int]]  # pid -> (cpu seconds, rss bytes)
    cpu_steal: float = 0.0  # machine CPU seconds the hypervisor ran something else, all cores


class Sampler:
    """Samples load, machine CPU time and per-process CPU and RSS every ``interval`` s."""

    def __init__(self, pids: Iterable[int] = (), interval: float = 0.5) -> None:
        self.interval = interval
        self.samples: list[Sample] = []
        self._procs = {pid: psutil.Process(pid) for pid in pids}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def add(self, pid: int) -> None:
        """Sample ``pid`` too from the next sample on."""
        self._procs[pid] = psutil.Process(pid)

    def sample(self) -> Sample:
        """Take one sample now."""
        ct = psutil.cpu_times()
        busy = ct.user + ct.nice + ct.system + ct.irq + ct.softirq + getattr(ct, 'steal', 0.0)
        procs = {}
        for pid, proc in list(self._procs.items()):
            try:
                with proc.oneshot():
                    c = proc.cpu_times()
                    procs[pid] = (c.user + c.system, proc.memory_info().rss)
            except psutil.Error:
                pass
        s = Sample(time.monotonic(), os.getloadavg()[0], busy, procs,
                   getattr(ct, 'steal', 0.0))
        self.samples.append(s)
        return s

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def __enter__(self) -> Sampler:  # noqa: D105
        self.sample()
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:  # noqa: D105
        self._stop.set()
        self._thread.join()
        self.sample()

    def window(self, t0: float, t1: float) -> dict[str, Any]:
        """Load and CPU over the samples nearest ``[t0, t1]`` (monotonic seconds).

        Returns ``load1`` (mean of the 1-min load average over the window, and its max),
        ``cpu`` per pid (fraction of one core), ``ours`` (sum), ``machine`` (busy cores) and
        ``others`` (busy cores not ours: the other users of the machine, and the
        hypervisor's), ``steal`` (the cores the hypervisor took from this virtual machine:
        time a runnable thread of it waited for a physical CPU).
        """
        s = self.samples
        ts = np.array([x.t for x in s])
        i0 = int(np.clip(np.searchsorted(ts, t0), 0, len(s) - 1))
        i1 = int(np.clip(np.searchsorted(ts, t1), 0, len(s) - 1))
        if i1 <= i0:
            i0, i1 = max(0, i1 - 1), i1
        a, b = s[i0], s[i1]
        dt = max(b.t - a.t, 1e-9)
        cpu = {pid: (b.procs[pid][0] - a.procs[pid][0]) / dt
               for pid in b.procs if pid in a.procs}
        loads = [x.load1 for x in s[i0:i1 + 1]]
        machine = (b.cpu_busy - a.cpu_busy) / dt
        ours = float(sum(cpu.values()))
        return {'load1': float(np.mean(loads)), 'load1_max': float(max(loads)),
                'cpu': cpu, 'ours': ours, 'machine': machine,
                'others': max(0.0, machine - ours),
                'steal': (b.cpu_steal - a.cpu_steal) / dt, 'seconds': dt}

    def rss(self, pid: int, t: float | None = None) -> int:
        """Resident memory [bytes] of ``pid`` at the sample nearest ``t`` (default: last)."""
        samples = [x for x in self.samples if pid in x.procs]
        if t is None:
            return samples[-1].procs[pid][1]
        best = min(samples, key=lambda x: abs(x.t - t))
        return best.procs[pid][1]


def load_traces(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    """Read every ``<node>-<pid>.npz`` in ``folder``; key: the node name (``ns.node``)."""
    out = {}
    for path in sorted(Path(folder).glob('*.npz')):
        name = path.stem.rsplit('-', 1)[0]
        with np.load(path) as data:
            out[name] = {k: data[k] for k in data.files}
    return out


def match(stamps: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Index into ``keys`` of the first row with each stamp, and whether it was found."""
    order = np.argsort(keys, kind='stable')
    sk = keys[order]
    pos = np.clip(np.searchsorted(sk, stamps), 0, max(sk.size - 1, 0))
    found = (sk.size > 0) & (sk[pos] == stamps) if sk.size else np.zeros(stamps.size, bool)
    return order[pos] if sk.size else pos, found


def loop_stats(sim: dict[str, np.ndarray], responder: dict[str, np.ndarray] | None = None,
               skip: float = 3.0, seconds: float | None = None) -> dict[str, Any]:
    """Round trips, served periods and responder compute from one loom's traces.

    The window starts ``skip`` s after the first command reached the loom and lasts
    ``seconds`` (default: to the last state). Served period: the command answering state k
    reached the loom before it sent state k+1 (so it is the command applied over the period
    from k+1); a period skipped by the loom's timer (no state sent) counts as not served.
    Round trip from the stamp: arrival minus the instant state k was due (the stamp on the
    monotonic clock); from the send: arrival minus the call that published state k. Command
    age: when state k is sent, the periods since the state the newest command that reached
    the loom answers (1: served; ``max_command_age`` is what the watchdog compares with
    ``command_horizon + 2``; ``late_answers`` counts the periods over 1).
    """
    states, commands = sim['state'], sim['command']
    if commands.size == 0 or states.size == 0:
        return {'periods': 0, 'served': 0, 'served_rate': 0.0, 'error': 'no commands'}
    base_stamp, base_wall = int(sim['meta_stamp_base_ns']), int(sim['meta_wall_base_ns'])
    t_start = commands[0, 1] + round(skip * 1e9)
    t_end = states[-1, 1] if seconds is None else t_start + round(seconds * 1e9)
    in_win = (states[:, 1] >= t_start) & (states[:, 1] < t_end)
    idx = np.nonzero(in_win)[0]
    idx = idx[idx + 1 < len(states)]  # state k+1 must exist
    st = states[idx]
    nxt = states[idx + 1]
    pos, found = match(st[:, 0], commands[:, 0])
    arrival = commands[pos, 1]
    served = found & (arrival < nxt[:, 1])
    # Periods the loom's timer skipped (overruns): stamp gaps longer than one period.
    gaps = np.diff(st[:, 0]) // PERIOD_NS - 1
    skipped = int(np.clip(gaps, 0, None).sum())
    periods = int(st.shape[0] + skipped)
    ok = np.ones(periods, bool)
    slot = (st[:, 0] - st[0, 0]) // PERIOD_NS
    ok[:] = False
    ok[slot[served]] = True
    runs = _longest_false_run(ok)
    age = command_age(st, commands)
    due = base_wall + (st[:, 0] - base_stamp)
    rt_stamp = (arrival - due)[found] * 1e-3
    rt_send = (arrival - st[:, 1])[found] * 1e-3
    timer_late = (st[:, 1] - due) * 1e-3
    out: dict[str, Any] = {
        'window_s': (st[-1, 1] - st[0, 1]) * 1e-9 if st.size else 0.0,
        't_start': t_start * 1e-9, 't_end': min(t_end, states[-1, 1]) * 1e-9,
        'periods': periods, 'served': int(served.sum()),
        'unserved': int(periods - served.sum()),
        'served_rate': float(served.sum() / periods) if periods else 0.0,
        'longest_unserved_run': runs, 'skipped_by_timer': skipped,
        'answered': int(found.sum()),
        'max_command_age': int(age.max()) if age.size else 0,
        'late_answers': int((age > 1).sum()),
        'rt_stamp_us': rt_stamp, 'rt_send_us': rt_send, 'timer_late_us': timer_late,
    }
    if responder is not None and responder['state'].size:
        rs, rc = responder['state'], responder['command']
        sel = (rs[:, 1] >= t_start) & (rs[:, 1] < t_end)
        rs = rs[sel]
        out['callback_us'] = (rs[:, 2] - rs[:, 1]) * 1e-3
        cpos, cfound = match(rs[:, 0], rc[:, 0])
        out['in_to_command_us'] = (rc[cpos, 2] - rs[:, 1])[cfound] * 1e-3
    return out


def command_age(states: np.ndarray, commands: np.ndarray) -> np.ndarray:
    """Return, as the watchdog sees it, the age of the newest command held at each state's send.

    In periods since the state that command answers: 1 = the answer to the state before
    (served); more = a late answer, covered by the previous command's forecast until the age
    passes ``command_horizon`` + 2; -1 before the first command. ``states`` and ``commands``:
    the loom's trace rows (stamp, start, end [ns]).
    """
    order = np.argsort(commands[:, 1], kind='stable')
    newest = np.maximum.accumulate(commands[order, 0])
    held = np.searchsorted(commands[order, 1], states[:, 1]) - 1
    return np.where(held >= 0, (states[:, 0] - newest[np.maximum(held, 0)]) // PERIOD_NS, -1)


def _longest_false_run(ok: np.ndarray) -> int:
    if ok.all():
        return 0
    bad = np.concatenate([[0], (~ok).astype(np.int8), [0]])
    d = np.diff(bad)
    starts, ends = np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]
    return int((ends - starts).max())


def pct(values: np.ndarray, qs: Sequence[float] = (50, 99, 99.9, 100)) -> list[float]:
    """Percentiles of ``values`` (NaN for none)."""
    if values.size == 0:
        return [float('nan')] * len(qs)
    return [float(x) for x in np.percentile(values, qs)]


def machine() -> dict[str, Any]:
    """nproc, CPU model, the load averages and the Python version."""
    model = 'unknown'
    try:
        for line in Path('/proc/cpuinfo').read_text().splitlines():
            if line.startswith('model name'):
                model = line.split(':', 1)[1].strip()
                break
    except OSError:
        pass
    return {'nproc': os.cpu_count(), 'cpu': model, 'loadavg': os.getloadavg(),
            'python': sys.version.split()[0]}


def log(msg: str) -> None:
    """Progress on stderr."""
    print(msg, file=sys.stderr, flush=True)


def write_results(out: Path, text: str, data: Any) -> None:
    """Print ``text`` and write it to ``<out>.md``, ``data`` to ``<out>.json``."""
    print(text)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix('.md').write_text(text)
    out.with_suffix('.json').write_text(json.dumps(data, indent=1, default=float))
