"""``beatup_demo``: the loom under control against the open-loop baseline, recorded and reported.

What ``make demo`` runs. It starts ``loom_sim`` and ``beatup_controller`` (and the bag
recorder) for a number of picks, once in ``closed_loop`` and once in ``feedforward_only`` on
the same scenario, shows a progress bar for each run, prints the side-by-side metrics table
and writes everything under ``runs/<timestamp>/``: the two bags, ``report.md`` and the plots
(:func:`beatup_control.tools.report.write_report`, the code ``beatup_report`` runs).

By default the loom runs in ``lockstep`` (reproducible numbers, as fast as the loop goes) with
every node in one process and one executor; ``--processes`` runs each node as its own process
over DDS, as a deployment would; ``--realtime`` runs on the wall clock at 1 kHz, always with
the nodes as processes and the two runs one after the other (in one process the loom, the
controller and the recorder would share one Python thread).

The terminal shows the progress and the results only. What the nodes log goes to files in
``<output>/logs/`` (their paths are printed at the end), through ROS's own file logging:
each run's process has ``ROS_LOG_DIR`` pointed there and is started with
``--ros-args --log-file-name <run> --disable-stdout-logs``, so rcl writes
``<run>_<pid>_<ms>.log``; with ``--processes`` each node process does the same under
``<run>_<node>`` and its stderr (anything not logged through ROS, a traceback) goes to
``<run>_<node>.stderr``. ``--verbose`` keeps the node logs on the terminal as well.

Usage: ``ros2 run beatup beatup_demo [--picks N] [--ppm PPM] [--seed S] [-o DIR] ...``
"""

from __future__ import annotations

import argparse
import dataclasses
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
import yaml

from beatup_common import dds
from beatup_common.config import config_file
from beatup_common.interfaces import IMPACT, JOINT_STATES, QOS
from beatup_common.ros.executors import make_executor
from beatup_control.offline import SENSOR_NAMES, assignments
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.ros.node_params import ControllerNodeParams
from beatup_control.tools.offline_cli import add_plant_and_set
from beatup_control.tools.record import DEFAULT_TOPICS, BagRecorder
from beatup_control.tools.report import write_report
from beatup_sim.model import TWO_PI, BeaterParams
from beatup_sim.ros.node import LoomSimNode
from beatup_sim.ros.node_params import LoomNodeParams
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


def plant_and_settings(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """Return ``--plant`` (the loom's own values) and ``--set`` (the controller's), typed.

    Raises ValueError for an unknown name, a value of the wrong type or out of range.
    """
    beater_names = {f.name for f in dataclasses.fields(BeaterParams)}
    plant_names = beater_names | set(SENSOR_NAMES)
    for item in args.plant:
        name = item.partition('=')[0].strip()
        if name not in plant_names:
            raise ValueError(f'--plant {name!r}: the loom\'s truth is a beater parameter or '
                             f'one of {", ".join(SENSOR_NAMES)}')
    loom = assignments(args.plant, {'beater': BeaterParams(), 'node': LoomNodeParams()})
    ctl = assignments(args.settings, {
        'beater': BeaterParams(), 'profile': ProfileParams(), 'feedback': FeedbackParams(),
        'learning': LearningParams(), 'node': ControllerNodeParams()})

    def changed(items: list[str], groups: dict[str, Any]) -> dict[str, Any]:
        names = [i.partition('=')[0].strip() for i in items]
        return {n: getattr(g, n) for n in names for g in groups.values()
                if n in {f.name for f in dataclasses.fields(g)}}
    return changed(args.plant, loom), changed(args.settings, ctl)


def _overrides(args: argparse.Namespace, control_mode: str) -> tuple[dict, dict]:
    """Return the (loom, controller) parameter overrides of one run."""
    physics = {'picks_per_minute': float(args.ppm), 'run_up_time': float(args.run_up_time)}
    plant, settings = plant_and_settings(args)
    # Realtime: the loom waits for the controller's first command before it runs up (in
    # lockstep it always does), so the run-up from rest is controlled and recorded.
    loom = {**physics, 'mode': 'realtime' if args.realtime else 'lockstep',
            'seed': int(args.seed), **({'start_on_command': True} if args.realtime else {}),
            **plant}
    controller = {**physics, **settings, 'mode': control_mode,
                  'use_sim_time': not args.realtime}
    return loom, controller


def log_args(name: str, verbose: bool) -> list[str]:
    """Return the ROS arguments that make a process log to ``<ROS_LOG_DIR>/<name>_*.log``.

    rcl names the file ``<name>_<pid>_<ms>.log``. Without ``verbose`` the console copy
    (stderr) of the logs is turned off. rcl configures the logging of a process once, at its
    first ``rclpy.init``: these must be the arguments of that one.
    """
    quiet = [] if verbose else ['--disable-stdout-logs']
    return ['--ros-args', '--log-file-name', name, *quiet]


def run_scenario(args: argparse.Namespace, control_mode: str, bag: Path,
                 progress: Callable[[int], None] = lambda done: None) -> dict[str, Any]:
    """Run one scenario until ``args.picks`` picks are complete.

    ``progress(picks_done)`` is called as the run goes. Returns ``{'counts': messages per
    topic in the bag, 'impacts': impacts the loom counted (None with --processes, where the
    loom's count is only on its /diagnostics)}``. The nodes log as :func:`log_args` says
    (``args.verbose``), named after ``control_mode``, under ``ROS_LOG_DIR`` (set by
    :func:`run_all` to the output's ``logs`` folder).
    """
    loom_p, ctl_p = _overrides(args, control_mode)
    verbose = getattr(args, 'verbose', True)
    ctx = Context()
    rclpy.init(context=ctx, args=log_args(control_mode, verbose))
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
            procs.append(_spawn('loom_sim', loom_p, control_mode, verbose, bag.parent))
            _spin_until(executor, lambda: heard(JOINT_STATES) > 0 and heard(IMPACT) > 0,
                        30.0, 'the loom')
            procs.append(_spawn('beatup_controller', ctl_p, control_mode, verbose, bag.parent))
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
            stop_node(proc)
        if nodes:
            nodes[0].hold()  # the loom stops stepping: the graph falls quiet
        recorder.drain(executor)
        impacts = nodes[0].model.impact_count if nodes else None
        return {'counts': recorder.close(), 'impacts': impacts}
    finally:
        for proc in procs:
            stop_node(proc)
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def _parameters(values: dict[str, Any]) -> list[Parameter]:
    return [Parameter(name, value=value) for name, value in values.items()]


def _spawn(executable: str, params: dict[str, Any], run: str, verbose: bool,
           folder: Path | None = None) -> subprocess.Popen:
    """Start a node as its own process with ``params`` over the parameter files.

    The values are written to ``folder/<executable>.yaml`` under the fully qualified node name
    (``/loom_sim:``), given after loom.yaml: a key that first appears after ``/**`` wins over
    it, so the loom's truth and the controller's own model can differ. (``-p name:=value``
    joins ``/**``, which both nodes read, and ``-p node:name:=value`` joins the node's block
    of controller.yaml or loom.yaml, which ``/**`` overrides.) The node logs as
    :func:`log_args` says; unless ``verbose``, its stderr goes to
    ``<ROS_LOG_DIR>/<run>_<executable>.stderr``.
    """
    module = {'loom_sim': 'beatup_sim.ros.node', 'beatup_controller': 'beatup_control.ros.node'}
    name = f'{run}_{executable}'
    cmd = [sys.executable, '-m', module[executable], *log_args(name, verbose),
           *_params_files()]
    if folder is not None:
        path = folder / f'{executable}.yaml'
        path.write_text(yaml.safe_dump({f'/{executable}': {'ros__parameters': params}}))
        cmd += ['--params-file', str(path)]
    else:
        for key, value in params.items():
            text = str(value).lower() if isinstance(value, bool) else str(value)
            cmd += ['-p', f'{key}:={text}']
    log_dir = os.environ.get('ROS_LOG_DIR')
    if verbose or not log_dir:
        return subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.DEVNULL)
    with open(Path(log_dir) / f'{name}.stderr', 'w') as err:
        return subprocess.Popen(cmd, env=os.environ.copy(), stdout=subprocess.DEVNULL,
                                stderr=err)


def stop_node(proc: subprocess.Popen) -> None:
    """Stop a node process as Ctrl-C does; kill it if it has not ended within 10 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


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
    p.add_argument('--run-up-time', type=float, default=1.0, metavar='S',
                   help='the loom runs up from rest over S seconds; 0 starts at speed (no '
                   'start from rest: the starting-mark goal is then not met) (default: '
                   '%(default)s)')
    p.add_argument('-o', '--output', type=Path, default=None,
                   help='output folder (default: runs/<timestamp>)')
    p.add_argument('--realtime', action='store_true',
                   help='run on the wall clock at 1 kHz instead of in lockstep (each node in '
                   'its own process, the two runs one after the other)')
    p.add_argument('--processes', action='store_true',
                   help='run loom_sim and beatup_controller as separate processes over DDS '
                   '(always in realtime)')
    add_plant_and_set(p)
    p.add_argument('--timeout', type=float, default=600.0,
                   help='give up a run after this many seconds (default: %(default)s)')
    p.add_argument('-v', '--verbose', action='store_true',
                   help='show what the nodes log on the terminal too (it always goes to '
                   'the files in <output>/logs)')
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``beatup_demo``."""
    args = parser().parse_args(argv)
    # In realtime one process would run the loom, the controller and the recorder on one
    # Python thread (one executor, one interpreter lock): each node gets its own, as
    # deployed.
    args.processes = args.processes or args.realtime
    if args.picks < 1:
        parser().error('--picks must be at least 1')
    try:
        plant_and_settings(args)
    except ValueError as err:
        parser().error(str(err))
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    dds.configure()  # the transports of every beatup executable (docs/realtime.md)
    stamp = datetime.datetime.now().strftime('%Y%m%d-%H%M%S')
    out = args.output or Path('runs') / stamp
    out.mkdir(parents=True, exist_ok=True)
    print(table1())
    clock = 'realtime' if args.realtime else 'lockstep'
    where = 'separate processes' if args.processes else 'one process'
    print(f'\n{args.picks} picks at {args.ppm:g} ppm, run-up {args.run_up_time:g} s, {clock}, '
          f'{where}; output {out}')
    if args.plant or args.settings:
        print(f'loom truth: {" ".join(args.plant) or "as loom.yaml"}; controller: '
              f'{" ".join(args.settings) or "as controller.yaml and loom.yaml"}')
    t0 = time.monotonic()
    bags = [out / mode for mode in MODES]
    for mode, run in zip(MODES, run_all(args, bags)):
        print(format_counts_line(mode, run, waits=args.realtime))
    result = write_report(bags, out, labels=list(MODES),
                          title=f'beatup demo: {args.picks} picks at {args.ppm:g} ppm '
                          f'({clock})')
    print()
    for line in result.warnings:
        print(line)
    print(result.table.to_text())
    print(f'\nreport: {result.report}')
    for name, path in result.plots.items():
        print(f'plot {name}: {path}')
    for path in sorted(log_folder(out).iterdir()):
        if path.suffix == '.stderr' and not path.stat().st_size:
            path.unlink()  # a node process that wrote nothing outside its log
        else:
            print(f'node log: {path}')
    print(f'done in {time.monotonic() - t0:.1f} s')
    return 0


def log_folder(out: Path) -> Path:
    """Return the folder of the node logs of a demo writing to ``out``."""
    return out / 'logs'


def _worker(args: argparse.Namespace, mode: str, bag: Path, domain: int, done: Any,
            results: Any) -> None:
    """Run one scenario in its own process and DDS domain (``/clock`` is global)."""
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_LOG_DIR'] = str(log_folder(bag.parent))  # before the first rclpy.init
    try:
        run = run_scenario(args, mode, bag, lambda n: setattr(done, 'value', n))
        results.put((mode, run, None))
        gc.collect()  # free the nodes' Ruckig objects before exit (no nanobind leak report)
    except BaseException as err:  # reported by the parent
        results.put((mode, None, f'{type(err).__name__}: {err}'))


def run_all(args: argparse.Namespace, bags: list[Path]) -> list[dict[str, Any]]:
    """Run the scenarios of :data:`MODES`, one process and domain each.

    In lockstep side by side: the two runs share nothing, so on a machine with two cores
    they take the time of one. In realtime one after the other: each loop has the machine's
    cores to itself, as a loom has its controller's computer.
    """
    mp = multiprocessing.get_context('spawn')
    base = int(os.environ.get('ROS_DOMAIN_ID', '0'))
    for bag in bags:
        log_folder(bag.parent).mkdir(parents=True, exist_ok=True)
    dones = [mp.Value('i', 0) for _ in MODES]
    results = mp.Queue()
    workers = [mp.Process(target=_worker, args=(args, mode, bag, 1 + (base + i) % 200, d,
                                                  results), daemon=True)
               for i, (mode, bag, d) in enumerate(zip(MODES, bags, dones))]
    waiting = list(workers)
    if not args.realtime:
        for w in waiting:
            w.start()
        waiting = []
    progress = Progress(list(MODES), args.picks)
    got: dict[str, dict[str, Any]] = {}
    errors = []
    while len(got) + len(errors) < len(workers):
        if waiting and len(got) + len(errors) == len(workers) - len(waiting):
            waiting.pop(0).start()  # realtime: the next run once the last has ended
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


def format_counts_line(mode: str, run: dict[str, Any], waits: bool = False) -> str:
    """One line per run: the loom's impact count and the bag's message count per topic.

    A bag holding clearly fewer states, commands or references than the others (each period
    has one of each) gets a warning line: the recorder missed messages. ``waits``: the loom
    stood still until the controller's first command (``start_on_command``), publishing
    states no command answers, so only commands against references are compared (the
    report's bag check finds any command missing after the start).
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
    if (states < commands - 2 or abs(commands - refs) > 2
            or (not waits and commands < 0.98 * states)):
        line += (f'\n  WARNING: {mode}: the bag holds {states} states, {commands} commands and '
                 f'{refs} references: the recorder missed messages (--processes, see '
                 'docs/recording.md); '
                 'its numbers below are incomplete')
    return line


if __name__ == '__main__':
    sys.exit(main())
