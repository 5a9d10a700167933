"""Lockstep throughput: closed-loop control periods per second, as a real-time factor at 1 kHz.

Four measurements in one invocation, each in its own process and on its own fresh ROS domain
(lockstep's ``/clock`` is global to a domain):

- ``floor``: the bare rclpy lockstep ping-pong of bench/executors.py (two nodes, one
  process, one EventsExecutor, reused messages, gc.freeze): the most this stack can do;
- ``one process``: ``loom_sim`` (lockstep) and ``beatup_controller`` (``use_sim_time``) in one
  process on one executor, as ``beatup_demo`` runs them;
- ``one process + recorder``: the same with the bag recorder (``beatup_control.tools.record``,
  its default topics, MCAP) on the same executor, exactly as ``beatup_demo`` runs a scenario;
- ``two processes``: ``python -m beatup_sim.ros.node`` and
  ``python -m beatup_control.ros.node`` over DDS, periods counted from the loom's ``BEATUP_TRACE``.

Each run skips a warm-up, then counts ``--periods`` control periods (default 20000, 20 s of
loom time, 100 picks at 300 ppm). The load is recorded beside each result.

    .venv/bin/python bench/lockstep.py [--periods N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import subprocess
import sys
import tempfile
import time
from typing import Any

from benchlib import (
    CONFIG,
    CONTROLLER_MODULE,
    REPO,
    SIM_MODULE,
    Processes,
    Sampler,
    load_traces,
    log,
    machine,
    node_command,
    random_domain,
    ros_env,
)

WARMUP = 2000


def child(kind: str, periods: int) -> dict[str, Any]:
    """Run one in-process measurement (in a child process); return its numbers."""
    if kind == 'floor':
        from executors import lockstep
        return lockstep('events', 'reuse', True, periods)
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from beatup_common.ros.executors import make_executor
    from beatup_control.ros.node import BeatupControllerNode
    from beatup_control.tools.record import DEFAULT_TOPICS, BagRecorder
    from beatup_sim.ros.node import LoomSimNode

    cli = ['--ros-args'] + [x for path in CONFIG for x in ('--params-file', path)]
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    executor = make_executor(ctx)
    nodes = []
    recorder = None
    tmp = tempfile.TemporaryDirectory(prefix='beatup-lockstep-')
    try:
        if kind == 'recorder':
            recorder = BagRecorder(ctx, Path(tmp.name) / 'bag', DEFAULT_TOPICS,
                                   node_name='bench_record')
            executor.add_node(recorder.node)
            recorder.start()
        sim = LoomSimNode(context=ctx, cli_args=cli,
                          parameter_overrides=[Parameter('mode', value='lockstep')])
        executor.add_node(sim)
        ctl = BeatupControllerNode(context=ctx, cli_args=cli, parameter_overrides=[
            Parameter('use_sim_time', value=True)])
        executor.add_node(ctl)
        nodes = [sim, ctl]
        deadline = time.monotonic() + 120
        while sim.step_index < WARMUP and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        import gc
        gc.freeze()
        k0, t0, c0 = sim.step_index, time.perf_counter(), time.process_time()
        while sim.step_index < k0 + periods and time.monotonic() < deadline + 600:
            executor.spin_once(timeout_sec=0.05)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        done = sim.step_index - k0
        if recorder is not None:
            sim.hold()
            recorder.drain(executor)
            recorder.close()
        return {'periods_per_s': done / wall, 'us_per_period': 1e6 * wall / done,
                'cpu_per_period_us': 1e6 * cpu / done, 'periods': done}
    finally:
        executor.shutdown()
        for node in nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        tmp.cleanup()


def in_child(kind: str, periods: int) -> dict[str, Any]:
    """Run :func:`child` in a fresh process on a fresh domain, sampling the load."""
    env = ros_env(random_domain())
    cmd = [sys.executable, __file__, '--child', kind, '--periods', str(periods)]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL,
                            text=True, cwd=str(REPO / 'bench'))
    try:
        with Sampler([proc.pid]) as sampler:
            out, _ = proc.communicate(timeout=900)
    finally:
        if proc.poll() is None:
            proc.kill()
    result = json.loads(out.strip().splitlines()[-1])
    # the child's last samples are after it ended: keep those it was alive for
    alive = [x.t for x in sampler.samples if proc.pid in x.procs]
    w = sampler.window(alive[0], alive[-1])
    result.update(load1=w['load1'], others=w['others'])
    return result


def two_processes(periods: int) -> dict[str, Any]:
    """Loom and controller as two processes (lockstep over DDS); periods/s from the trace."""
    with tempfile.TemporaryDirectory(prefix='beatup-trace-') as tmp:
        env = ros_env(random_domain(), BEATUP_TRACE=tmp)
        with Processes() as procs:
            sim = procs.start(node_command(SIM_MODULE, {'mode': 'lockstep'}), env)
            ctl = procs.start(node_command(CONTROLLER_MODULE, {'use_sim_time': True}), env)
            with Sampler([sim.pid, ctl.pid]) as sampler:
                # time for start-up and warm-up, then the periods at a guessed >= 500 Hz
                seconds = 8.0 + periods / 500.0
                t_end = time.monotonic() + seconds
                while time.monotonic() < t_end:
                    time.sleep(0.5)
                    if sim.poll() is not None or ctl.poll() is not None:
                        raise RuntimeError('a lockstep node ended early')
                procs.stop()
        states = load_traces(Path(tmp))['loom_sim']['state']
    t = states[:, 1] * 1e-9
    t_first = t[min(WARMUP, len(t) - 1)]
    sel = t >= t_first
    n = int(sel.sum()) - 1
    wall = t[sel][-1] - t_first
    w = sampler.window(t_first, t[sel][-1])
    return {'periods_per_s': n / wall, 'us_per_period': 1e6 * wall / n, 'periods': n,
            'cpu_sim': w['cpu'].get(sim.pid), 'cpu_controller': w['cpu'].get(ctl.pid),
            'cpu_per_period_us': 1e6 * w['ours'] / (n / wall), 'load1': w['load1'],
            'others': w['others']}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--periods', type=int, default=20000)
    parser.add_argument('--json', type=Path,
                        default=REPO / 'bench' / 'results' / 'lockstep.json')
    parser.add_argument('--child', help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(json.dumps(child(args.child, args.periods)), flush=True)
        return 0
    info = machine()
    log(f'{info["nproc"]} cores ({info["cpu"]}), load {info["loadavg"]}')
    rows = []
    for i, (label, fn) in enumerate([
            ('floor (bare rclpy ping-pong)', lambda: in_child('floor', args.periods)),
            ('one process', lambda: in_child('inproc', args.periods)),
            ('one process + recorder', lambda: in_child('recorder', args.periods)),
            ('two processes', lambda: two_processes(args.periods))], 1):
        log(f'[{i}/4] {label}: {args.periods} periods ...')
        r = fn()
        r['label'] = label
        log(f'    {r["periods_per_s"]:.0f} periods/s, load {r["load1"]:.2f}, others busy '
            f'{r["others"]:.2f} cores')
        rows.append(r)
    floor = rows[0]['periods_per_s']
    print('| loop | periods/s | real-time factor at 1 kHz | x floor | µs/period | '
          'CPU µs/period | load1 | others busy cores |')
    print('|---|---|---|---|---|---|---|---|')
    for r in rows:
        print(f"| {r['label']} | {r['periods_per_s']:.0f} | {r['periods_per_s'] / 1000:.2f} "
              f"| {r['periods_per_s'] / floor:.2f} | {r['us_per_period']:.0f} | "
              f"{r['cpu_per_period_us']:.0f} | {r['load1']:.2f} | {r['others']:.2f} |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'machine': info, 'rows': rows}, indent=1))
    return 0


if __name__ == '__main__':
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    sys.exit(main())
