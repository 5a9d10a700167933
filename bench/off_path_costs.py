"""What used to run on the controller's control path, and what the path pays for it now.

The controller node (config/loom.yaml, config/controller.yaml, realtime clock) is fed the
states of an offline run (300 ppm) in-process, as in ``bench/controller_callback.py``, for
``--picks`` picks. Then, timed by the calling thread's CPU clock (``time.thread_time``, which
other processes on a loaded machine inflate far less than the wall clock):

- ``diagnostics``: composing the status and publishing it (``_on_diagnostics``), once a
  second. It used to run in the node's executor, between two state callbacks; it now runs in
  the off-path thread.
- ``retune (thread)``: a ``weight_position`` change validated and applied with the design in
  the calling thread (``design_worker: thread``, and every retune before the design moved).
  It used to run in the executor, between two state callbacks.
- ``retune (process)``: the same change with ``design_worker: process`` made from the
  off-path thread. That thread only waits for the worker, which is counted apart as the
  worker's wall time.
- ``swap``: the part the control path still pays, applying the accepted change at a period
  boundary (``_apply``).

Each is repeated ``--repeats`` times. Reported: the median and the largest, against the
median state callback of the same run.

    .venv/bin/python bench/off_path_costs.py [--picks 20 --repeats 10]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import sys
import threading
import time

from benchlib import CONFIG, REPO, random_domain
import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=20)
    parser.add_argument('--repeats', type=int, default=10)
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' /
                        'off_path_costs')
    args = parser.parse_args(argv)
    os.environ['ROS_DOMAIN_ID'] = str(random_domain())
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from beatup_common.interfaces import encode_impact
    from beatup_common.ros.messages import fill_state, new_state_message
    from beatup_control.offline import run
    from beatup_control.ros.node import BeatupControllerNode

    r = run(picks=args.picks)
    by_period: dict[int, list] = {}
    for rec in r.impacts:
        by_period.setdefault(int(np.ceil(rec.time * 1000.0 - 1e-9)), []).append(rec)
    cli = ['--ros-args'] + [x for path in CONFIG for x in ('--params-file', path)]
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    out: dict[str, list[float]] = {k: [] for k in (
        'callback', 'diagnostics', 'retune (thread)', 'retune (process)',
        'worker wall (process)', 'swap')}
    clock = time.thread_time
    try:
        node = BeatupControllerNode(context=ctx, cli_args=cli, parameter_overrides=[
            Parameter('state_timeout', value=10.0)])
        # An executor nobody spins: a change made off the path waits there for the swap.
        from rclpy.executors import SingleThreadedExecutor
        idle = SingleThreadedExecutor(context=ctx)
        idle.add_node(node)
        base = node.get_clock().now().nanoseconds - 5_000_000_000
        msg = new_state_message()
        impact_msg = None
        for k in range(r.t.size):
            for rec in by_period.get(k, ()):
                impact_msg = encode_impact(rec, impact_msg, time_offset=base * 1e-9)
                node._on_impact(impact_msg)
            fill_state(msg, base + k * 1_000_000, r.theta[k], r.omega[k], r.torque[k],
                       r.shaft_angle[k], r.shaft_speed[k])
            t0 = clock()
            node._on_state(msg)
            out['callback'].append(clock() - t0)
        time.sleep(0.05)  # the off-path thread drains the hand-off
        real_apply = node._apply

        def timed_apply(*a, **kw):  # noqa: ANN002, ANN003, ANN202
            t0 = clock()
            real_apply(*a, **kw)
            out['swap'].append(clock() - t0)

        node._apply = timed_apply
        # A new value each time, so that every change is a full re-design.
        weights = [2e6 + 1e5 * j for j in range(2 * args.repeats + 2)]
        for i in range(args.repeats):
            t0 = clock()
            node._on_diagnostics()
            out['diagnostics'].append(clock() - t0)
            # In the calling thread (this one spins the node: the change applies at once).
            t0 = clock()
            (res,) = node.set_parameters([Parameter('weight_position',
                                                    value=weights[2 * i])])
            out['retune (thread)'].append(clock() - t0)
            assert res.successful, res.reason
            # From the off-path thread with the worker process.
            done = threading.Event()
            cpu: list[float] = []
            wall: list[float] = []

            def call(i: int = i, done: threading.Event = done, cpu: list = cpu,
                     wall: list = wall) -> None:
                t0, w0 = clock(), time.perf_counter()
                node.set_parameters([Parameter('weight_position', value=weights[2 * i + 1])])
                cpu.append(clock() - t0)
                wall.append(time.perf_counter() - w0)
                done.set()

            node.offpath.executor.create_task(call)
            assert done.wait(60.0)
            out['retune (process)'].append(cpu[0])
            out['worker wall (process)'].append(wall[0])
            node._apply_changes()  # the control path's swap (normally at the next period)
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
    cb = float(np.median(out['callback']))
    lines = [f'Controller node in-process, {args.picks} picks then {args.repeats} repeats; '
             f'CPU time of the calling thread; load1 {os.getloadavg()[0]:.2f} at the end.',
             f'Command: `.venv/bin/python bench/off_path_costs.py --picks {args.picks} '
             f'--repeats {args.repeats}`.', '',
             '| work | runs in | median ms | max ms | x median state callback |',
             '|---|---|---|---|---|']
    where = {'callback': 'control path (every period)',
             'diagnostics': 'off-path thread (was: executor, once a second)',
             'retune (thread)': 'caller thread (was: executor, at each ros2 param set)',
             'retune (process)': 'off-path thread, waiting for the worker',
             'worker wall (process)': 'worker process (wall time)',
             'swap': 'control path, at a period boundary'}
    for key, v in out.items():
        if not v:
            continue
        a = np.array(v) * 1e3
        lines.append(f'| {key} | {where[key]} | {np.median(a):.3f} | {a.max():.3f} | '
                     f'{np.median(a) / (cb * 1e3):.1f} |')
    table = '\n'.join(lines) + '\n'
    print(table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(table)
    args.out.with_suffix('.json').write_text(json.dumps(out, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
