"""The control path at a diagnostics tick and during a live retune, against the other periods.

Runs, on one fresh ROS domain, the realtime loom and the controller (config/loom.yaml,
config/controller.yaml, 1 kHz, ``BEATUP_TRACE`` on) for ``--seconds``, while this process

- every ``--retune-every`` seconds calls the controller's ``set_parameters`` service with a
  new ``weight_position`` (alternating 2e6 and 4e6: each a full python-control re-design),
  keeping the monotonic time of the request and of the response.

From the loom's trace (every state it sends, every command it receives) each period's round
trip (state sent to command received) and whether it was served (the command arrived
before the next state). Periods are classed by the state's send time: *diagnostics tick*
(from 1 ms before a node's diagnostics work starts to 2 ms after its publish returns, both
nodes publishing once a second; the nodes' traces keep each tick's start and end),
*retune* (between a request and its response, plus 5 ms), and *other*. With
``--listen-diagnostics`` this process also subscribes to ``/diagnostics``, as a monitor
beside the loom would (before, the ticks were timed by their arrival here: the
subscriber's own work on this 2-core machine was then part of what was measured). For each
class: periods, p50 / p99 / max round trip, the controller callback's p99 / max, the share
served, and the ratios of the class's p99 and max to those of the other periods in the same
run.

Variants, each its own pair of processes: ``design_worker:=process`` (the default) and
``design_worker:=thread``; with ``--baseline DIR`` also the nodes of another source tree
(e.g. the previous release's ``src``, run with ``PYTHONPATH=DIR``), whose parameter
services and diagnostics run on the control path.

    .venv/bin/python bench/control_path.py --seconds 30 [--baseline /path/to/old/src]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from typing import Any

from benchlib import (
    CONTROLLER_MODULE,
    REPO,
    SIM_MODULE,
    Processes,
    load_traces,
    log,
    machine,
    match,
    node_command,
    pct,
    random_domain,
    ros_env,
)
import numpy as np


def _client(domain: int, seconds: float, retune_every: float, ready: threading.Event,
            out: dict[str, list], listen: bool = False,
            values: tuple[float, float] = (4e6, 2e6)) -> None:
    """Retune the controller (and with ``listen`` take /diagnostics), in this process."""
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.msg import Parameter as ParameterMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    ctx = Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_client', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    if listen:
        node.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda m: out['diagnostics'].append(time.monotonic_ns()), 10)
    client = node.create_client(SetParameters, '/beatup_controller/set_parameters')
    try:
        while not client.wait_for_service(timeout_sec=0.5):
            ex.spin_once(timeout_sec=0.01)
        ready.wait()
        end = time.monotonic() + seconds
        next_call = time.monotonic() + retune_every
        value = values[0]
        while time.monotonic() < end:
            ex.spin_once(timeout_sec=max(0.0, min(next_call, end) - time.monotonic()))
            if time.monotonic() >= next_call:
                next_call += retune_every
                req = SetParameters.Request(parameters=[ParameterMsg(
                    name='weight_position', value=ParameterValue(
                        type=ParameterType.PARAMETER_DOUBLE, double_value=value))])
                value = values[1] if value == values[0] else values[0]
                t0 = time.monotonic_ns()
                future = client.call_async(req)
                # Waits on the wait set, as `ros2 param set` does (a 1 ms polling loop here
                # would load the machine during exactly the periods being classed).
                ex.spin_until_future_complete(future, timeout_sec=end + 5 - time.monotonic())
                t1 = time.monotonic_ns()
                ok = bool(future.done() and future.result().results[0].successful)
                out['retunes'].append((t0, t1, ok))
    finally:
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


def measure(label: str, seconds: float, retune_every: float, params: dict[str, str],
            pythonpath: str | None = None, skip: float = 3.0,
            both: dict[str, str] | None = None, keep: Path | None = None,
            listen: bool = False, values: tuple[float, float] = (4e6, 2e6)) -> dict[str, Any]:
    domain = random_domain()
    out: dict[str, list] = {'diagnostics': [], 'retunes': []}
    with tempfile.TemporaryDirectory(prefix='beatup-cp-') as tmp:
        trace = Path(tmp) / 'trace'
        extra = {'BEATUP_TRACE': str(trace)}
        if pythonpath:
            extra['PYTHONPATH'] = pythonpath
        env = ros_env(domain, **extra)
        with Processes() as procs:
            procs.start(node_command(SIM_MODULE, {'mode': 'realtime', **(both or {})}), env)
            errlog = Path(tmp) / 'controller.log'
            with open(errlog, 'w') as err:
                ctl = subprocess.Popen(node_command(CONTROLLER_MODULE,
                                                    {**params, **(both or {})}), env=env,
                                       stdout=subprocess.DEVNULL, stderr=err)
            procs.procs.append(ctl)
            deadline = time.monotonic() + 60
            while 'DRRD starts' not in errlog.read_text(errors='replace'):
                if time.monotonic() > deadline or ctl.poll() is not None:
                    raise RuntimeError(f'{label}: the controller did not start')
                time.sleep(0.1)
            ready = threading.Event()
            thread = threading.Thread(target=_client, args=(domain, seconds + skip,
                                                           retune_every, ready, out, listen,
                                                           values))
            thread.start()
            time.sleep(skip)
            ready.set()
            t_start = time.monotonic_ns()
            thread.join()
            t_end = time.monotonic_ns()
            procs.stop()
        traces = load_traces(trace)
        if keep is not None:  # the raw traces and the client's times, for a closer look
            where = keep / label.replace(' ', '_').replace('=', '-')
            shutil.copytree(trace, where, dirs_exist_ok=True)
            (where / 'client.json').write_text(json.dumps(
                {'t_start': t_start, 't_end': t_end, **out}))
    sim, resp = traces['loom_sim'], traces['beatup_controller']
    states, commands = sim['state'], sim['command']
    sel = (states[:, 1] >= t_start) & (states[:, 1] < t_end)
    idx = np.nonzero(sel)[0]
    idx = idx[idx + 1 < len(states)]
    st, nxt = states[idx], states[idx + 1]
    pos, found = match(st[:, 0], commands[:, 0])
    arrival = commands[pos, 1]
    rt = np.where(found, (arrival - st[:, 1]) * 1e-3, np.inf)
    served = found & (arrival < nxt[:, 1])
    sent = st[:, 1]
    diag = np.zeros(sent.size, bool)
    ticks = np.concatenate([node.get('diagnostics', np.zeros((0, 3), np.int64))[:, 1:]
                            for node in (sim, resp)])
    if ticks.size == 0:
        # Nodes from before the traced ticks: their statuses' arrival here, as before
        # (from 5 ms before to 1 ms after), with --listen-diagnostics.
        if not out['diagnostics']:
            raise RuntimeError(f'{label}: no diagnostics tick in the traces (nodes from '
                               'before them: run with --listen-diagnostics)')
        ticks = np.array([(t - 4_000_000, t - 1_000_000) for t in out['diagnostics']])
    for start, end in ticks:
        diag |= (sent >= start - 1_000_000) & (sent <= end + 2_000_000)
    retune = np.zeros(sent.size, bool)
    for t0, t1, _ in out['retunes']:
        retune |= (sent >= t0) & (sent <= t1 + 5_000_000)
    other = ~diag & ~retune
    # Where in a retune the periods suffer: each retune period's send time from the request
    # and from the response [ms], its round trip [µs] and whether it was served.
    profile = []
    for t0, t1, _ in out['retunes']:
        for i in np.nonzero((sent >= t0 - 3_000_000) & (sent <= t1 + 5_000_000))[0]:
            profile.append(((sent[i] - t0) * 1e-6, (sent[i] - t1) * 1e-6,
                            float(rt[i]) if np.isfinite(rt[i]) else None, bool(served[i])))
    rs = resp['state']
    cpos, cfound = match(st[:, 0], rs[:, 0])
    cb = np.where(cfound, (rs[cpos, 2] - rs[cpos, 1]) * 1e-3, np.nan)
    result: dict[str, Any] = {'label': label, 'params': params, 'periods': int(sent.size),
                              'retunes': out['retunes'],
                              'retune_ms': [(b - a) * 1e-6 for a, b, _ in out['retunes']],
                              'diagnostics_ticks': int(len(ticks)),
                              'diagnostics_ms': [float((b - a) * 1e-6) for a, b in ticks],
                              'listened': len(out['diagnostics']),
                              'retune_profile': profile}
    for name, mask in (('other', other), ('diagnostics', diag), ('retune', retune)):
        r = rt[mask]
        finite = r[np.isfinite(r)]
        p50, p99, _, mx = pct(finite)
        c = cb[mask]
        c = c[np.isfinite(c)]
        cp50, cp99, _, cmx = pct(c)
        result[name] = {'periods': int(mask.sum()), 'served': float(served[mask].mean())
                        if mask.any() else float('nan'),
                        'unanswered': int((~np.isfinite(r)).sum()),
                        'rt_p50': p50, 'rt_p99': p99, 'rt_max': mx,
                        'cb_p50': cp50, 'cb_p99': cp99, 'cb_max': cmx}
    return result


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = ['| nodes | class | periods | served % | round trip p50 / p99 / max µs | '
             'x other p99 | x other max | callback p99 / max µs |',
             '|---|---|---|---|---|---|---|---|']
    for r in rows:
        o = r['other']
        for name in ('other', 'diagnostics', 'retune'):
            c = r[name]
            lines.append(
                f"| {r['label']} | {name} | {c['periods']} | {100 * c['served']:.2f} | "
                f"{c['rt_p50']:.0f} / {c['rt_p99']:.0f} / {c['rt_max']:.0f} | "
                f"{c['rt_p99'] / o['rt_p99']:.2f} | {c['rt_max'] / o['rt_max']:.2f} | "
                f"{c['cb_p99']:.0f} / {c['cb_max']:.0f} |")
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--seconds', type=float, default=30.0)
    parser.add_argument('--retune-every', type=float, default=0.7)
    parser.add_argument('--baseline', type=Path, default=None,
                        help='also run the nodes of this source tree (PYTHONPATH)')
    parser.add_argument('--variants', nargs='*', default=['process', 'thread'],
                        help='design_worker values to run (none: the baseline alone)')
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                        help='a parameter of both nodes in every run (repeatable), e.g. '
                        'scheduler_slice=100')
    parser.add_argument('--listen-diagnostics', action='store_true',
                        help='also subscribe to /diagnostics in this process (a monitor)')
    parser.add_argument('--keep', type=Path, default=None, metavar='DIR',
                        help='keep each run\'s node traces and client times in DIR/<label>')
    parser.add_argument('--retune-values', type=float, nargs=2, default=[4e6, 2e6],
                        metavar=('A', 'B'),
                        help='the weight_position values the retunes alternate between '
                        '(a value out of its range, e.g. 1e13, is refused: the request and '
                        'its response without a design)')
    parser.add_argument('--out', type=Path, default=REPO / 'bench' / 'results' /
                        'control_path')
    args = parser.parse_args(argv)
    values = tuple(args.retune_values)
    both = dict(item.split('=', 1) for item in args.set)
    tag = ''.join(f' {k}={v}' for k, v in both.items())
    info = machine()
    log(f'{info["nproc"]} cores, load {info["loadavg"]}')
    rows = []
    if args.baseline is not None:
        log('baseline ...')
        rows.append(measure('baseline', args.seconds, args.retune_every, {},
                            pythonpath=str(args.baseline), keep=args.keep,
                            listen=args.listen_diagnostics, values=values))  # its own parameters
    for worker in args.variants:
        log(f'design_worker {worker} ...')
        rows.append(measure(f'design_worker {worker}{tag}', args.seconds, args.retune_every,
                            {'design_worker': worker}, both=both, keep=args.keep,
                            listen=args.listen_diagnostics, values=values))
    for r in rows:
        log(f"{r['label']}: retunes {len(r['retunes'])} (ms: "
            f"{', '.join(f'{x:.0f}' for x in r['retune_ms'][:8])} ...), ticks "
            f"{r['diagnostics_ticks']}")
    table = markdown(rows)
    head = (f'Realtime loom + controller, {args.seconds:g} s each, a retune every '
            f'{args.retune_every:g} s; load1 {info["loadavg"][0]:.2f} at start.\n'
            f'Command: `.venv/bin/python bench/control_path.py --seconds {args.seconds:g}'
            f'{" --baseline <previous src>" if args.baseline else ""}'
            f'{"".join(" --set " + x for x in args.set)}'
            f'{" --listen-diagnostics" if args.listen_diagnostics else ""}'
            f'{" --retune-values %g %g" % values if values != (4e6, 2e6) else ""}`.\n\n')
    print(head + table)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.with_suffix('.md').write_text(head + table)
    args.out.with_suffix('.json').write_text(json.dumps(
        {'machine': info, 'rows': [{k: v for k, v in r.items()} for r in rows]}, indent=1,
        default=float))
    return 0


if __name__ == '__main__':
    sys.exit(main())
