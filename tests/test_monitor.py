"""beatup_monitor shows a running loom of its own namespace and nothing of another."""

import io
import time

import rclpy
from rclpy.parameter import Parameter

from beatup_common.ros.executors import make_executor
from beatup_control.ros.node import BeatupControllerNode
from beatup_control.tools.monitor import LoomMonitor, Panel
from beatup_sim.ros.node import LoomSimNode


def test_monitor_follows_its_namespace_only():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    nodes = []
    try:
        sim = LoomSimNode(context=ctx, namespace='loom2',
                          parameter_overrides=[Parameter('mode', value='lockstep')])
        ctl = BeatupControllerNode(context=ctx, namespace='loom2',
                                   parameter_overrides=[Parameter('use_sim_time', value=True)])
        decoy = LoomSimNode(context=ctx)  # a loom in the root namespace, never commanded
        mon = LoomMonitor(context=ctx, namespace='loom2')
        nodes = [sim, ctl, decoy, mon]
        ex = make_executor(ctx)
        for n in nodes:
            ex.add_node(n)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (
                mon.impacts >= 3 and len(mon.status) == 2 and mon.pick is not None
                and mon.pick >= 3 and mon.impacts == sim.impacts_published):
            ex.spin_once(timeout_sec=0.05)
        lines = mon.lines()
        text = '\n'.join(lines)
        assert lines[0].startswith('loom /loom2: pick ')
        assert mon.pick is not None and mon.pick >= 3
        assert abs(mon.ppm - 300.0) < 1e-6
        assert mon.impacts == sim.impacts_published
        assert set(mon.status) == {'/loom2/loom_sim', '/loom2/beatup_controller'}
        assert ' /loom_sim:' not in text  # the decoy's diagnostics are filtered out
        assert f'(pick {mon.last_impact.pick}' in text
        assert 'latency p99' in text and 'watchdog' in text
        out = io.StringIO()
        Panel(out).draw(lines)
        assert out.getvalue().count('\n') == 1 and 'loom /loom2' in out.getvalue()
    finally:
        for n in nodes:
            n.destroy_node()
        rclpy.try_shutdown(context=ctx)
