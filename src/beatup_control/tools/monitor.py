"""``beatup_monitor``: a terminal view of a running loom, refreshed a few times a second.

Usage::

    ros2 run beatup beatup_monitor [--rate HZ] [--duration S] [--ros-args -r __ns:=/loom2]

It listens to the loom's ``joint_states`` and ``beater/impact`` and to ``/diagnostics``
(keeping only the statuses of the nodes in its own namespace) and shows: picks, loom speed,
the latest impact velocity, the post-impact peak and settling time, the watchdog, loop latency
p99 and the diagnostics level of each node. On a terminal it redraws a small panel in place;
piped, it prints one line per refresh.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from typing import Any, TextIO

from diagnostic_msgs.msg import DiagnosticArray
import rclpy
from rclpy.clock import Clock as RclpyClock
from rclpy.clock import ClockType
from rclpy.node import Node
from rclpy.utilities import remove_ros_args
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from beatup_common.interfaces import DIAGNOSTICS, IMPACT, JOINT_STATES, QOS, decode_impact
from beatup_common.realtime import add_nice_argument, yield_cpu
from beatup_common.ros.executors import run_node
from beatup_sim.model import TWO_PI

__all__ = ['LoomMonitor', 'main']

_LEVELS = {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}


class LoomMonitor(Node):
    """Collects what the panel shows; :meth:`lines` renders it."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('beatup_monitor', **kwargs)
        self.pick = None
        self.ppm = math.nan
        self.impacts = 0
        self.last_impact = None
        self.status: dict[str, tuple[str, str, dict[str, str]]] = {}
        ns = self.get_namespace().rstrip('/')
        self._prefix = ns + '/'
        self.create_subscription(JointState, JOINT_STATES, self._on_state, QOS[JOINT_STATES])
        self.create_subscription(Float64MultiArray, IMPACT, self._on_impact, QOS[IMPACT])
        self.create_subscription(DiagnosticArray, DIAGNOSTICS, self._on_diagnostics,
                                 QOS[DIAGNOSTICS])

    def _on_state(self, msg: JointState) -> None:
        try:
            i = list(msg.name).index('main_shaft_joint')
            angle, speed = msg.position[i], msg.velocity[i]
        except (ValueError, IndexError):
            return
        if math.isfinite(angle) and math.isfinite(speed):
            self.pick = int(angle // TWO_PI)
            self.ppm = speed * 60.0 / TWO_PI

    def _on_impact(self, msg: Float64MultiArray) -> None:
        try:
            self.last_impact = decode_impact(msg)
        except ValueError:
            return
        self.impacts += 1

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            name = status.name
            # Only this namespace's nodes: /loom2/loom_sim, not /loom2/x/loom_sim or /loom_sim.
            if not name.startswith(self._prefix) or '/' in name[len(self._prefix):]:
                continue
            level = _LEVELS.get(status.level[0] if isinstance(status.level, bytes)
                                else int(status.level), '?')
            self.status[name] = (level, status.message,
                                 {kv.key: kv.value for kv in status.values})

    def _value(self, key: str) -> str:
        for _, _, values in self.status.values():
            if key in values:
                return values[key]
        return '-'

    def lines(self) -> list[str]:
        """Return the panel as lines of text."""
        imp = self.last_impact
        impact = ('-' if imp is None else
                  f'{imp.velocity_before:+.3f} -> {imp.velocity_after:+.3f} rad/s '
                  f'(pick {imp.pick}, tau {imp.tau:.3f})')
        ppm = '-' if math.isnan(self.ppm) else f'{self.ppm:.1f}'
        pick = '-' if self.pick is None else self.pick
        out = [
            f'loom {self._prefix.rstrip("/") or "/"}: pick {pick}, {ppm} ppm, '
            f'impacts {self.impacts}',
            f'  latest impact     {impact}',
            f'  post-impact peak  {self._value("peak_post_impact_error [rad/s]")} rad/s, '
            f'settling {self._value("settling_time [s]")} s, '
            f'secondary {self._value("secondary_impacts")}',
            f'  watchdog          tripped {self._value("watchdog_tripped")}, '
            f'trips {self._value("watchdog_trips")}, command age '
            f'{self._value("command_age")} s',
            f'  loop              latency p99 {self._value("latency_p99 [us]")} us, compute p99 '
            f'{self._value("compute_p99 [us]")} us, missed {self._value("missed_periods")}',
        ]
        if not self.status:
            out.append('  diagnostics       (none yet)')
        for name, (level, message, _) in sorted(self.status.items()):
            out.append(f'  {level:<5} {name}: {message}')
        return out


class Panel:
    """Draws the monitor's lines: in place on a terminal, one line per refresh otherwise."""

    def __init__(self, stream: TextIO = sys.stdout) -> None:
        self.stream = stream
        self.tty = getattr(stream, 'isatty', lambda: False)()
        self._height = 0

    def draw(self, lines: list[str]) -> None:
        """Show ``lines``."""
        if self.tty:
            up = f'\x1b[{self._height}F' if self._height else ''
            self.stream.write(up + ''.join(f'\x1b[2K{line}\n' for line in lines))
            self._height = len(lines)
        else:
            self.stream.write(' | '.join(line.strip() for line in lines) + '\n')
        self.stream.flush()


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``beatup_monitor``."""
    argv = sys.argv if argv is None else ['beatup_monitor', *argv]
    parser = argparse.ArgumentParser(prog='beatup_monitor',
                                     description='Terminal view of a running loom.')
    parser.add_argument('--rate', type=float, default=4.0, help='refreshes per second')
    parser.add_argument('--duration', type=float, default=0.0,
                        help='exit after this many seconds (0: until Ctrl-C)')
    add_nice_argument(parser)
    args = parser.parse_args(remove_ros_args(argv)[1:])
    refused = yield_cpu(args.nice)
    if refused:
        parser.error(refused)

    def make_node() -> LoomMonitor:
        node = LoomMonitor()
        panel = Panel()
        steady = RclpyClock(clock_type=ClockType.STEADY_TIME)
        node.create_timer(1.0 / args.rate, lambda: panel.draw(node.lines()), clock=steady)
        if args.duration > 0:
            end = time.monotonic() + args.duration
            node.create_timer(0.05, lambda: time.monotonic() > end and rclpy.try_shutdown(),
                              clock=steady)
        return node

    return run_node(make_node, argv, name='beatup_monitor')


if __name__ == '__main__':
    sys.exit(main())
