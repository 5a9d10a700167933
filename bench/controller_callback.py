"""Where the controller's cycle goes: its ``joint_states`` callback, in-process, part by part.

The real ``BeatupControllerNode`` (config/loom.yaml, config/controller.yaml, realtime clock,
``state_timeout`` widened so that replayed stamps are fresh) is fed the states of an offline
run (``beatup_control.offline.run``, 300 ppm), one per control period, with each impact
record handed to its impact callback first, as the loom sends them. No DDS transport is
timed: the publishers are real, but nobody subscribes. Timed per call (``perf_counter``):

- ``callback``: the whole ``_on_state`` (what the loop pays per period), with the reference
  publish on and off (it runs off the control path: both should cost the same);
- its parts, called on the same data in the same order: ``decode_state`` (message to core
  values, validation), ``BeatupController.update`` (the control core, incl. the Ruckig
  re-plan after each impact), ``BeatupController.forecast`` (the ``command_horizon``
  entries), the ``joint_commands`` publish with them, and the hand-off to the off-path
  thread; then, off the path, the ``beater/reference`` fill and publish and the per-pick
  log append (what the callback paid before they moved).

Percentiles over all periods and over the re-plan periods apart.

    .venv/bin/python bench/controller_callback.py [--picks 100]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import sys
import time

from benchlib import CONFIG, REPO, random_domain
import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--picks', type=int, default=100)
    parser.add_argument('--json', type=Path,
                        default=REPO / 'bench' / 'results' / 'controller_callback.json')
    args = parser.parse_args(argv)
    os.environ['ROS_DOMAIN_ID'] = str(random_domain())
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from beatup_common.interfaces import encode_impact
    from beatup_common.ros.messages import (
        decode_state,
        fill_reference,
        fill_state,
        new_state_message,
    )
    from beatup_control.controller import BeatupController, Flags
    from beatup_control.offline import run
    from beatup_control.params import FeedbackParams, ProfileParams
    from beatup_control.ros.node import BeatupControllerNode
    from beatup_sim.model import BeaterParams, ShaftParams

    beater, shaft = BeaterParams(), ShaftParams()
    r = run(beater, shaft, picks=args.picks)
    n = r.t.size
    by_period: dict[int, list] = {}
    for rec in r.impacts:
        by_period.setdefault(int(np.ceil(rec.time * 1000.0 - 1e-9)), []).append(rec)
    replan = (r.flags & Flags.REPLANNED) != 0
    cli = ['--ros-args'] + [x for path in CONFIG for x in ('--params-file', path)]
    out: dict = {'load1_start': os.getloadavg()[0], 'periods': n}
    ctx = Context()
    rclpy.init(context=ctx, args=[])
    try:
        for publish_reference in (True, False):
            node = BeatupControllerNode(context=ctx, cli_args=cli, parameter_overrides=[
                Parameter('state_timeout', value=10.0),
                Parameter('publish_reference', value=publish_reference)])
            base = node.get_clock().now().nanoseconds - 5_000_000_000
            msg = new_state_message()
            times = np.zeros(n)
            impact_msg = None
            on_state, on_impact = node._on_state, node._on_impact
            clock = time.perf_counter
            for k in range(n):
                stamp = base + k * 1_000_000
                for rec in by_period.get(k, ()):
                    impact_msg = encode_impact(rec, impact_msg, time_offset=base * 1e-9)
                    on_impact(impact_msg)
                fill_state(msg, stamp, r.theta[k], r.omega[k], r.torque[k], r.shaft_angle[k],
                           r.shaft_speed[k])
                t0 = clock()
                on_state(msg)
                times[k] = clock() - t0
            out[f'callback_ref_{"on" if publish_reference else "off"}'] = times * 1e6
            node.destroy_node()
        # The parts, on the same data.
        node = BeatupControllerNode(context=ctx, cli_args=cli, parameter_overrides=[
            Parameter('state_timeout', value=10.0)])
        ctl = BeatupController(beater, ProfileParams(), FeedbackParams(),
                               shaft_speed=shaft.speed)
        ctl.start()
        parts = {k: np.zeros(n) for k in ('decode_state', 'update', 'forecast',
                                           'publish_command', 'handoff',
                                           'off_path_publish_reference',
                                           'off_path_log_append')}
        horizon = node._horizon
        handoff = node._handoff
        base = node.get_clock().now().nanoseconds - 5_000_000_000
        msg = new_state_message()
        cmd_msg, ref_msg, log = node._cmd, node._ref, node._log
        cmd_pub, ref_pub = node._cmd_pub, node._ref_pub
        clock = time.perf_counter
        for k in range(n):
            stamp = base + k * 1_000_000
            for rec in by_period.get(k, ()):
                ctl.on_impact(rec)
            fill_state(msg, stamp, r.theta[k], r.omega[k], r.torque[k], r.shaft_angle[k],
                       r.shaft_speed[k])
            t0 = clock()
            now = node.get_clock().now().nanoseconds
            state = decode_state(msg, now_ns=now, max_age_ns=10**10, max_ahead_ns=10**10,
                                 not_before_ns=None)
            t1 = clock()
            cmd = ctl.update(k / 1000.0, state.beater_position, state.beater_velocity,
                             state.shaft_position, state.shaft_velocity)
            t2 = clock()
            fc = ctl.forecast(horizon)
            t3 = clock()
            cmd_msg.header.stamp = msg.header.stamp
            cmd_msg.effort = [cmd.torque, *fc]
            cmd_pub.publish(cmd_msg)
            t4 = clock()
            handoff.append((stamp, k / 1000.0, state.beater_position, state.beater_velocity,
                            state.shaft_position, cmd, t0, clock(), 0))
            t5 = clock()
            handoff.drain()
            t6 = clock()
            ref_pub.publish(fill_reference(ref_msg, msg.header.stamp, cmd.reference,
                                           cmd.nominal))
            t7 = clock()
            log.append(k / 1000.0, state.beater_position, state.beater_velocity,
                       cmd.nominal.position, cmd.nominal.velocity, cmd.torque,
                       state.shaft_position)
            t8 = clock()
            for name, dt in zip(parts, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t7 - t6,
                                        t8 - t7)):
                parts[name][k] = dt * 1e6
        node.destroy_node()
        out.update(parts)
    finally:
        rclpy.try_shutdown(context=ctx)
    out['load1_end'] = os.getloadavg()[0]
    print(f'{n} periods ({args.picks} picks at 300 ppm), {int(replan.sum())} with a re-plan; '
          f'load {out["load1_start"]:.2f} -> {out["load1_end"]:.2f}.\n')
    print('| part | p50 µs | p99 µs | p99.9 µs | max µs | re-plan periods p50 / p99 / max µs |')
    print('|---|---|---|---|---|---|')
    keys = ['callback_ref_on', 'callback_ref_off', *parts]
    summary = {}
    for key in keys:
        v = out[key]
        q = np.percentile(v, [50, 99, 99.9, 100])
        rq = np.percentile(v[replan], [50, 99, 100])
        summary[key] = {'p50': q[0], 'p99': q[1], 'p99.9': q[2], 'max': q[3],
                        'replan_p50': rq[0], 'replan_p99': rq[1], 'replan_max': rq[2]}
        print(f'| {key} | {q[0]:.1f} | {q[1]:.1f} | {q[2]:.1f} | {q[3]:.0f} | '
              f'{rq[0]:.1f} / {rq[1]:.1f} / {rq[2]:.0f} |')
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'load1_start': out['load1_start'],
                                     'load1_end': out['load1_end'], 'periods': n,
                                     'summary': summary}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
