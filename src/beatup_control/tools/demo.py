"""``beatup_demo``: the loom under control against the open-loop baseline, recorded and reported.

What ``make demo`` runs. It starts ``loom_sim`` and ``beatup_controller`` (and the bag
recorder) for a number of picks, once in ``closed_loop`` and once in ``feedforward_only`` on
the same scenario, shows a progress bar for each run, prints the side-by-side metrics table
and writes everything under ``runs/<timestamp>/``: the two bags, ``report.md`` and the plots
(:func:`beatup_control.tools.report.write_report`, the code ``beatup_report`` runs).

By default the loom runs in ``lockstep`` (reproducible numbers, as fast as the loop goes) with
every node in one process and one executor; ``--realtime`` runs on the wall clock at 1 kHz,
``--processes`` runs each node as its own process over DDS, as a deployment would.

Usage: ``ros2 run beatup beatup_demo [--picks N] [--ppm PPM] [--seed S] [-o DIR] ...``
"""

from __future__ import annotations

import argparse
import datetime
import gc
import multiprocessing
import os
from pathlib import Path
import signal
import subprocess
import sys
import time
from typing import Any, Callable

import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from beatup_common import dds
from beatup_common.config import config_file
from beatup_common.interfaces import IMPACT, JOINT_STATES, QOS
from beatup_common.ros.executors import make_executor
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.tools.record import DEFAULT_TOPICS, BagRecorder
from beatup_control.tools.report import write_report
from beatup_sim.model import TWO_PI
from beatup_sim.ros.node import LoomSimNode
from beatup_sim.tools.paper_cli import table1

__all__ = ['main', 'run_scenario', 'MODES']

#: The two runs of the comparison: the controller's mode parameter.
MODES = ('closed_loop', 'feedforward_only')


class Progress:
    """One line of progress bars on stderr, one bar per run (redrawn ten times a second)."""

    def __init__(self, labels: list[str], total: int, stream: Any = sys.stderr) -> None:
        self.labels, self.total, self.stream = labels, total, stream
        self.t0 = time.monotonic()
        self._drawn = -1.0
        self._tty = getattr(stream, 'isatty', lambda: False)()

    def _bar(self, label: str, done: int) -> str:
        frac = min(1.0, done / self.total) if self.total else 1.0
        bar = '#' * int(20 * frac) + '.' * (20 - int(20 * frac))
        return f'{label} [{bar}] {done:>4}/{self.total}'

    def update(self, done: list[int], force: bool = False) -> None:
        """Redraw with ``done[i]`` of ``total`` picks for run i."""
        now = time.monotonic()
        if not force and now - self._drawn < (0.1 if self._tty else 5.0):
            return
        self._drawn = now
        bars = '  '.join(self._bar(label, d) for label, d in zip(self.labels, done))
        lead, end = ('\r', '') if self._tty else ('', '\n')
        self.stream.write(f'{lead}{bars}  {now - self.t0:5.1f} s{end}')
        self.stream.flush()

    def close(self, done: list[int]) -> None:
        """Draw the final state and end the line."""
        self.update(done, force=True)
        if self._tty:
            self.stream.write('\n')


class _ShaftWatch:
    """Follows the main-shaft pick count from ``joint_states`` (for --processes)."""

    def __init__(self, node: Any) -> None:
        self.pick = -1
        self.node = node
        node.create_subscription(JointState, JOINT_STATES, self._on_state, QOS[JOINT_STATES])

    def _on_state(self, msg: JointState) -> None:
        try:
            i = list(msg.name).index('main_shaft_joint')
            self.pick = int(msg.position[i] // TWO_PI)
        except (ValueError, IndexError):
            pass


def _params_files() -> list[str]:
    args = ['--ros-args']
    # controller.yaml first: rcl applies the blocks in the order their keys first appear and
    # `-p` joins the `/**` block of loom.yaml, so the -p overrides below win over both files.
    for name in ('controller.yaml', 'loom.yaml'):
        args += ['--params-file', str(config_file(name))]
    return args


def _overrides(args: argparse.Namespace, control_mode: str) -> tuple[dict, dict]:
    """Return the (loom, controller) parameter overrides of one run."""
    physics = {'picks_per_minute': float(args.ppm), 'run_up_time': float(args.run_up_time)}
    loom = {**physics, 'mode': 'realtime' if args.realtime else 'lockstep',
            'seed': int(args.seed)}
    controller = {**physics, 'mode': control_mode, 'use_sim_time': not args.realtime}
    return loom, controller


def run_scenario(args: argparse.Namespace, control_mode: str, bag: Path,
                 progress: Callable[[int], None] = lambda done: None) -> dict[str, Any]:
    """Run one scenario until ``args.picks`` picks are complete.

    ``progress(picks_done)`` is called as the run goes. Returns ``{'counts': messages per
    topic in the bag, 'impacts': impacts the loom counted (None with --processes, where the
    loom's count is only on its /diagnostics)}``.
    """
    loom_p, ctl_p = _overrides(args, control_mode)
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    executor = make_executor(ctx)
    procs: list[subprocess.Popen] = []
    nodes: list[Any] = []
    try:
        recorder = BagRecorder(ctx, bag, DEFAULT_TOPICS, node_name='beatup_demo_record')
        executor.add_node(recorder.node)
        recorder.start()
        watch = _ShaftWatch(rclpy.create_node('beatup_demo_watch', context=ctx))
        executor.add_node(watch.node)
        heard = recorder.matched
        if args.processes:
            # The loom first, and the controller only once the recorder is matched with the
            # loom's topics (match level, not just seen on the graph): a lockstep loom waits
            # for its first command, so every state and impact is recorded. Started the
            # other way round the recorder was seen to stop receiving the loom after a few
            # messages in about one run in four. The controller's first commands can still
            # reach the loom before the recorder has matched them (DDS discovery across
            # processes gives no order): the demo warns when a bag is short.
            procs.append(_spawn('loom_sim', loom_p))
            _spin_until(executor, lambda: heard(JOINT_STATES) > 0 and heard(IMPACT) > 0,
                        30.0, 'the loom')
            procs.append(_spawn('beatup_controller', ctl_p))
        else:
            sim = LoomSimNode(context=ctx, cli_args=_params_files(),
                              parameter_overrides=_parameters(loom_p))
            nodes.append(sim)
            executor.add_node(sim)
            # Everything recorded from the first state: wait until the recorder hears the loom.
            _spin_until(executor, lambda: heard(JOINT_STATES) > 0, 20.0, 'the loom')
            executor.spin_once(timeout_sec=0.05)
            ctl = BeatupControllerNode(context=ctx, cli_args=_params_files(),
                                       parameter_overrides=_parameters(ctl_p))
            nodes.append(ctl)
            executor.add_node(ctl)
        deadline = time.monotonic() + args.timeout
        while time.monotonic() < deadline:
            done = nodes[0].model.shaft.pick if nodes else watch.pick
            progress(max(done, 0))
            if done >= args.picks:
                break
            executor.spin_once(timeout_sec=0.05)
        else:
            raise TimeoutError(f'{control_mode}: {args.picks} picks not reached within '
                               f'{args.timeout:g} s')
        progress(args.picks)
        for proc in procs:  # the loom first: the controller then falls quiet
            _stop(proc)
        if nodes:
            nodes[0].hold()  # the loom stops stepping: the graph falls quiet
        recorder.drain(executor)
        impacts = nodes[0].model.impact_count if nodes else None
        return {'counts': recorder.close(), 'impacts': impacts}
    finally:
        for proc in procs:
            _stop(proc)
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _parameters(values: dict[str, Any]) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def _spawn(executable: str, params: dict[str, Any]) -> subprocess.Popen:
    module = {'loom_sim': 'beatup_sim.ros.node', 'beatup_controller': 'beatup_control.ros.node'}
    cmd = [sys.executable, '-m', module[executable], *_params_files()]
    for name, value in params.items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        cmd += ['-p', f'{name}:={text}']
    return subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.DEVNULL)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


def _spin_until(executor: Any, condition: Any, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise TimeoutError(f'{what} did not appear on the graph within {timeout:g} s')
        executor.spin_once(timeout_sec=0.05)


def parser() -> argparse.ArgumentParser:
    """Return the command-line parser of ``beatup_demo``."""
    p = argparse.ArgumentParser(
        prog='beatup_demo', description='Run the loom under closed-loop control and the '
        'feedforward-only baseline on the same scenario, record both as rosbag2 bags and '
        'write a report with plots.')
    p.add_argument('--picks', type=int, default=200,
                   help='picks (main-shaft revolutions) per run (default: %(default)s)')
    p.add_argument('--ppm', type=float, default=300.0,
                   help='loom speed in picks per minute (default: %(default)s)')
    p.add_argument('--seed', type=int, default=0,
                   help='seed of the loom\'s sensor noise (default: %(default)s)')
    p.add_argument('--run-up-time', type=float, default=0.0, metavar='S',
                   help='the loom runs up from rest over S seconds (default: starts at speed)')
    p.add_argument('-o', '--output', type=Path, default=None,
                   help='output folder (default: runs/<timestamp>)')
    p.add_argument('--realtime', action='store_true',
                   help='run on the wall clock at 1 kHz instead of in lockstep')
    p.add_argument('--processes', action='store_true',
                   help='run loom_sim and beatup_controller as separate processes over DDS')
    p.add_argument('--timeout', type=float, default=600.0,
                   help='give up a run after this many seconds (default: %(default)s)')
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``beatup_demo``."""
    args = parser().parse_args(argv)
    if args.picks < 1:
        parser().error('--picks must be at least 1')
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    dds.configure()  # the transports of every beatup executable (docs/realtime.md)
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    out = args.output or Path('runs') / stamp
    out.mkdir(parents=True, exist_ok=True)
    print(table1())
    clock = 'realtime' if args.realtime else 'lockstep'
    where = 'separate processes' if args.processes else 'one process'
    print(f'\n{args.picks} picks at {args.ppm:g} ppm, {clock}, {where}; output {out}')
    t0 = time.monotonic()
    bags = [out / mode for mode in MODES]
    for mode, run in zip(MODES, run_all(args, bags)):
        print(format_counts_line(mode, run))
    result = write_report(bags, out, labels=list(MODES),
                          title=f'beatup demo: {args.picks} picks at {args.ppm:g} ppm '
                          f'({clock})')
    print()
    print(result.table.to_text())
    print(f'\nreport: {result.report}')
    for name, path in result.plots.items():
        print(f'plot {name}: {path}')
    print(f'done in {time.monotonic() - t0:.1f} s')
    return 0


def _worker(args: argparse.Namespace, mode: str, bag: Path, domain: int, done: Any,
            results: Any) -> None:
    """Run one scenario in its own process and DDS domain (``/clock`` is global)."""
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    try:
        run = run_scenario(args, mode, bag, lambda n: setattr(done, 'value', n))
        results.put((mode, run, None))
        gc.collect()  # free the nodes' Ruckig objects before exit (no nanobind leak report)
    except BaseException as err:  # reported by the parent
        results.put((mode, None, f'{type(err).__name__}: {err}'))


def run_all(args: argparse.Namespace, bags: list[Path]) -> list[dict[str, Any]]:
    """Run the scenarios of :data:`MODES` side by side, one process and domain each.

    The two runs share nothing, so on a machine with two cores they take the time of one.
    """
    mp = multiprocessing.get_context('spawn')
    base = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    dones = [mp.Value('i', 0) for _ in MODES]
    results = mp.Queue()
    workers = [mp.Process(target=_worker, args=(args, mode, bag, 1 + (base + i) % 200, d,
                                                  results), daemon=True)
               for i, (mode, bag, d) in enumerate(zip(MODES, bags, dones))]
    for w in workers:
        w.start()
    progress = Progress(list(MODES), args.picks)
    got: dict[str, dict[str, Any]] = {}
    errors = []
    while len(got) + len(errors) < len(workers):
        progress.update([d.value for d in dones])
        try:
            mode, counts, error = results.get(timeout=0.1)
        except Exception:  # queue.Empty
            if not any(w.is_alive() for w in workers) and results.empty():
                errors.append('a run ended without a result')
            continue
        if error:
            errors.append(f'{mode}: {error}')
        else:
            got[mode] = counts
    progress.close([d.value for d in dones])
    for w in workers:
        w.join(timeout=10)
    if errors:
        raise RuntimeError('; '.join(errors))
    return [got[mode] for mode in MODES]


def format_counts_line(mode: str, run: dict[str, Any]) -> str:
    """One line per run: the loom's impact count and the bag's message count per topic.

    A bag holding clearly fewer states, commands or references than the others (each period
    has one of each) gets a warning line: the recorder missed messages.
    """
    impacts = '' if run['impacts'] is None else f'loom counted {run["impacts"]} impacts; '
    counts = run['counts']
    line = f'  {mode}: {impacts}bag: ' + ', '.join(f'{t} {n}' for t, n in counts.items())
    def count(name: str) -> int:
        return next((n for t, n in counts.items() if t.endswith(name)), 0)

    # One state, command and reference a period; a waiting lockstep loom resends its state,
    # so a few states more than commands are normal.
    states, commands, refs = count('/joint_states'), count('/joint_commands'), count(
        '/beater/reference')
    if states < commands - 2 or abs(commands - refs) > 2 or commands < 0.98 * states:
        line += (f'\n  WARNING: {mode}: the bag holds {states} states, {commands} commands and '
                 f'{refs} references: the recorder missed messages (--processes, see README); '
                 'its numbers below are incomplete')
    return line


if __name__ == '__main__':
    sys.exit(main())
