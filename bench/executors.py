"""The rclpy floor: a JointState ping-pong measured for each executor and hot-path variant.

Two measurements, each run for every variant in the same invocation so that they are compared
on the same machine load:

- ``lockstep``: two nodes in one process and one executor answer each other as fast as they
  can (the shape of the lockstep loop); reported as periods per second.
- ``realtime``: a pinger process publishes ``joint_states`` at 1 kHz from a timer, an echo
  process answers each with ``joint_commands``; reported as round-trip percentiles.

Variants: executor (``single`` = SingleThreadedExecutor, ``events`` = rclpy.experimental
EventsExecutor, both kept persistent and spun with ``spin_once``), message construction on the
hot path (``reuse`` one preallocated message or ``new`` per message), and ``gc.freeze()``
after set-up.

Usage: ``.venv/bin/python bench/executors.py [--periods N] [--seconds S] [--markdown]``
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time

import numpy as np
import rclpy
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from beatup_common.ros.executors import make_executor

QOS = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                 history=HistoryPolicy.KEEP_LAST)


def _state_msg() -> JointState:
    msg = JointState()
    msg.name = ['beater_joint', 'main_shaft_joint']
    msg.position = [0.0, 0.0]
    msg.velocity = [0.0, 0.0]
    msg.effort = [0.0, 0.0]
    return msg


def _command_msg() -> JointState:
    msg = JointState()
    msg.name = ['beater_joint']
    msg.effort = [0.0]
    return msg


def lockstep(executor: str, construct: str, freeze: bool, periods: int) -> dict:
    """Two nodes in one executor answering each other; return periods per second."""
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        sim = rclpy.create_node('bench_sim', context=ctx)
        ctl = rclpy.create_node('bench_ctl', context=ctx)
        pub_state = sim.create_publisher(JointState, 'joint_states', QOS)
        pub_cmd = ctl.create_publisher(JointState, 'joint_commands', QOS)
        state, cmd = _state_msg(), _command_msg()
        count = [0]

        def on_state(msg: JointState) -> None:
            out = _command_msg() if construct == 'new' else cmd
            out.header.stamp = msg.header.stamp
            out.effort[0] = msg.position[0]
            pub_cmd.publish(out)

        def on_command(msg: JointState) -> None:
            count[0] += 1
            out = _state_msg() if construct == 'new' else state
            out.header.stamp.nanosec = count[0] % 1_000_000_000
            out.position[0] = msg.effort[0]
            pub_state.publish(out)

        ctl.create_subscription(JointState, 'joint_states', on_state, QOS)
        sim.create_subscription(JointState, 'joint_commands', on_command, QOS)
        ex = make_executor(ctx, executor)
        ex.add_node(sim)
        ex.add_node(ctl)
        deadline = time.monotonic() + 10
        while (pub_state.get_subscription_count() == 0 or pub_cmd.get_subscription_count() == 0
               ) and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        if freeze:
            gc.freeze()
        pub_state.publish(state)
        t0, c0 = time.perf_counter(), time.process_time()
        while count[0] < periods:
            ex.spin_once(timeout_sec=1.0)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        ex.shutdown()
        return {'periods_per_s': periods / wall, 'us_per_period': 1e6 * wall / periods,
                'cpu_per_period_us': 1e6 * cpu / periods}
    finally:
        if freeze:
            gc.unfreeze()
        rclpy.try_shutdown(context=ctx)


def echo_main(executor: str, construct: str, freeze: bool) -> None:
    """Run the echo process: answer each joint_states with a joint_commands message."""
    rclpy.init()
    node = rclpy.create_node('bench_echo')
    pub = node.create_publisher(JointState, 'joint_commands', QOS)
    cmd = _command_msg()

    def on_state(msg: JointState) -> None:
        out = _command_msg() if construct == 'new' else cmd
        out.header.stamp = msg.header.stamp
        pub.publish(out)

    node.create_subscription(JointState, 'joint_states', on_state, QOS)
    ex = make_executor(None, executor)
    ex.add_node(node)
    if freeze:
        gc.freeze()
    from beatup_common.ros.executors import spin
    spin(ex)
    rclpy.try_shutdown()


def realtime(executor: str, construct: str, freeze: bool, seconds: float) -> dict:
    """Pinger at 1 kHz against an echo process; return round-trip percentiles [us]."""
    env = dict(os.environ)
    echo = subprocess.Popen([sys.executable, __file__, '--echo', executor, construct,
                             str(int(freeze))], env=env)
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    try:
        node = rclpy.create_node('bench_ping', context=ctx)
        pub = node.create_publisher(JointState, 'joint_states', QOS)
        n = int(seconds * 1000)
        sent = np.zeros(n)
        rtt = np.full(n, np.nan)
        k = [0]
        msg = _state_msg()

        def on_command(m: JointState) -> None:
            i = m.header.stamp.nanosec
            if i < n:
                rtt[i] = time.perf_counter() - sent[i]

        node.create_subscription(JointState, 'joint_commands', on_command, QOS)
        ex = make_executor(ctx, executor)
        ex.add_node(node)
        deadline = time.monotonic() + 15
        while pub.get_subscription_count() == 0 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)
        while node.count_publishers('joint_commands') == 0 and time.monotonic() < deadline:
            ex.spin_once(timeout_sec=0.05)

        def tick() -> None:
            i = k[0]
            if i < n:
                msg.header.stamp.nanosec = i
                sent[i] = time.perf_counter()
                pub.publish(msg)
                k[0] = i + 1

        node.create_timer(0.001, tick)
        if freeze:
            gc.freeze()
        end = time.monotonic() + seconds + 1.0
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
        ok = rtt[~np.isnan(rtt)] * 1e6
        ex.shutdown()
        return {'sent': int(k[0]), 'answered': int(ok.size),
                'p50_us': float(np.percentile(ok, 50)), 'p99_us': float(np.percentile(ok, 99)),
                'p999_us': float(np.percentile(ok, 99.9)), 'max_us': float(ok.max())}
    finally:
        if freeze:
            gc.unfreeze()
        echo.send_signal(2)
        try:
            echo.wait(timeout=10)
        except subprocess.TimeoutExpired:
            echo.kill()
        rclpy.try_shutdown(context=ctx)


VARIANTS = [('single', 'reuse', False), ('events', 'reuse', False), ('events', 'new', False),
            ('events', 'reuse', True)]


def main() -> None:
    """Run every variant and print a table (markdown with --markdown, JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--periods', type=int, default=20000, help='lockstep periods')
    parser.add_argument('--seconds', type=float, default=10.0, help='realtime run length')
    parser.add_argument('--json', action='store_true', help='print JSON instead of markdown')
    parser.add_argument('--echo', nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.echo:
        echo_main(args.echo[0], args.echo[1], bool(int(args.echo[2])))
        return
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    if 'ROS_DOMAIN_ID' not in os.environ:  # one fresh domain per run, as tests/conftest.py
        import random
        os.environ['ROS_DOMAIN_ID'] = str(random.SystemRandom().randrange(1, 200))
    print(f"ROS_DOMAIN_ID {os.environ['ROS_DOMAIN_ID']}, {os.cpu_count()} cores, load "
          f"{os.getloadavg()}", file=sys.stderr, flush=True)
    rows = []
    for i, (executor, construct, freeze) in enumerate(VARIANTS, 1):
        print(f'[{i}/{len(VARIANTS)}] {executor} executor, {construct} messages, '
              f'gc.freeze {"on" if freeze else "off"} ...', file=sys.stderr, flush=True)
        row = {'executor': executor, 'messages': construct, 'gc_freeze': freeze}
        row.update(lockstep(executor, construct, freeze, args.periods))
        row.update(realtime(executor, construct, freeze, args.seconds))
        row['load1'] = os.getloadavg()[0]
        rows.append(row)
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    base = rows[0]
    print('| executor | messages | gc.freeze | lockstep periods/s | x single | '
          'round trip p50 us | p99 us | p99.9 us | max us | answered | load1 |')
    print('|---|---|---|---|---|---|---|---|---|---|---|')
    for r in rows:
        print(f"| {r['executor']} | {r['messages']} | {'on' if r['gc_freeze'] else 'off'} | "
              f"{r['periods_per_s']:.0f} | {r['periods_per_s'] / base['periods_per_s']:.2f} | "
              f"{r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['p999_us']:.0f} | "
              f"{r['max_us']:.0f} | {r['answered']}/{r['sent']} | {r['load1']:.2f} |")


if __name__ == '__main__':
    main()
