"""Many looms on one machine: N namespaced loom_sim + beatup_controller pairs.

Each loom K is its own pair of processes (``python -m beatup_sim.ros.node`` and ``python -m
beatup_control.ros.node``, config/loom.yaml and config/controller.yaml, ``--ros-args -r
__ns:=/loomK``), as a deployment would run them.

- ``realtime`` at 1 kHz, all looms on one ROS domain (no ``/clock``): for N = 1, 2, 4, ...
  the served-period rate (the command answering state k reached the loom before state k+1),
  the p99 round trip (state sent to command arrived) and the CPU per loom, from the nodes'
  ``BEATUP_TRACE`` files; and the largest N that still serves 99.9 % of periods on every loom.
- ``lockstep``: every loom on its own ROS domain (``/clock`` is global to a domain, so two
  lockstep looms on one domain would drive each other's controllers' time); aggregate control
  periods per second against N.

The load average and the CPU other users of the machine took are recorded beside each row.

    .venv/bin/python bench/scale.py [--looms 1 2 4 8] [--seconds 20]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import tempfile
import time
from typing import Any

from benchlib import (
    CONTROLLER_MODULE,
    REPO,
    SIM_MODULE,
    Processes,
    Sampler,
    load_traces,
    log,
    loop_stats,
    machine,
    node_command,
    random_domain,
    ros_env,
)
import numpy as np

STARTUP = 4.0  # s per loom allowed for the controllers to import, design and activate


def realtime(n: int, seconds: float) -> dict[str, Any]:
    """N looms in realtime mode on one domain; per-loom stats and the worst loom."""
    domain = random_domain()
    with tempfile.TemporaryDirectory(prefix='beatup-scale-') as tmp:
        env = ros_env(domain, BEATUP_TRACE=tmp)
        with Processes() as procs:
            pids = []
            for k in range(1, n + 1):
                ns = f'/loom{k}'
                sim = procs.start(node_command(SIM_MODULE, {'mode': 'realtime'}, ns), env)
                ctl = procs.start(node_command(CONTROLLER_MODULE, None, ns), env)
                pids.append((sim.pid, ctl.pid))
            with Sampler([p for pair in pids for p in pair]) as sampler:
                t_end = time.monotonic() + STARTUP * n + 3.0 + seconds + 0.5
                while time.monotonic() < t_end:
                    time.sleep(0.5)
                    if any(p.poll() is not None for p in procs.procs):
                        raise RuntimeError('a node ended early')
                procs.stop()
        traces = load_traces(Path(tmp))
    # The common window: every loom's controller is answering (the last first command).
    starts = [traces[f'loom{k}.loom_sim']['command'][0, 1] for k in range(1, n + 1)]
    t_first = max(starts)
    looms = []
    for k in range(1, n + 1):
        sim_t, ctl_t = traces[f'loom{k}.loom_sim'], traces[f'loom{k}.beatup_controller']
        skip = 2.0 + (t_first - sim_t['command'][0, 1]) * 1e-9
        s = loop_stats(sim_t, ctl_t, skip=skip, seconds=seconds)
        looms.append(s)
    t0, t1 = looms[0]['t_start'], looms[0]['t_end']
    w = sampler.window(t0, t1)
    cpu = [w['cpu'].get(a, np.nan) + w['cpu'].get(b, np.nan) for a, b in pids]
    rt = np.concatenate([s['rt_send_us'] for s in looms])
    return {
        'looms': n, 'window_s': min(s['window_s'] for s in looms),
        'served_rate_min': min(s['served_rate'] for s in looms),
        'served_rate_mean': float(np.mean([s['served_rate'] for s in looms])),
        'longest_unserved_run': max(s['longest_unserved_run'] for s in looms),
        'rt_p50_us': float(np.percentile(rt, 50)), 'rt_p99_us': float(np.percentile(rt, 99)),
        'cpu_per_loom': float(np.mean(cpu)), 'load1': w['load1'], 'others': w['others'],
        'machine_busy': w['machine']}


def lockstep(n: int, seconds: float) -> dict[str, Any]:
    """N lockstep looms, each on its own domain; aggregate periods per second."""
    base = random_domain()
    with tempfile.TemporaryDirectory(prefix='beatup-scale-') as tmp:
        with Processes() as procs:
            pids = []
            for k in range(1, n + 1):
                env = ros_env(1 + (base + k) % 200, BEATUP_TRACE=tmp)
                ns = f'/loom{k}'
                sim = procs.start(node_command(SIM_MODULE, {'mode': 'lockstep'}, ns), env)
                ctl = procs.start(node_command(CONTROLLER_MODULE, {'use_sim_time': True}, ns),
                                  env)
                pids.append((sim.pid, ctl.pid))
            with Sampler([p for pair in pids for p in pair]) as sampler:
                t_end = time.monotonic() + STARTUP * n + 3.0 + seconds
                while time.monotonic() < t_end:
                    time.sleep(0.5)
                procs.stop()
        traces = load_traces(Path(tmp))
    sends = [traces[f'loom{k}.loom_sim']['state'][:, 1] for k in range(1, n + 1)]
    # Window: from when every loom has been stepping for 2 s, for `seconds` or to the end.
    t0 = max(s[min(2000, len(s) - 1)] for s in sends)
    t1 = min(s[-1] for s in sends)
    t1 = min(t1, t0 + round(seconds * 1e9))
    per = [int(((s >= t0) & (s < t1)).sum()) / ((t1 - t0) * 1e-9) for s in sends]
    w = sampler.window(t0 * 1e-9, t1 * 1e-9)
    return {'looms': n, 'window_s': (t1 - t0) * 1e-9, 'aggregate_periods_per_s': sum(per),
            'per_loom_min': min(per), 'per_loom_max': max(per), 'load1': w['load1'],
            'others': w['others'], 'machine_busy': w['machine']}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--looms', type=int, nargs='+', default=[1, 2, 4, 8])
    parser.add_argument('--seconds', type=float, default=20.0)
    parser.add_argument('--json', type=Path, default=REPO / 'bench' / 'results' / 'scale.json')
    args = parser.parse_args(argv)
    info = machine()
    log(f'{info["nproc"]} cores ({info["cpu"]}), load {info["loadavg"]}')
    rt_rows, ls_rows = [], []
    for n in args.looms:
        log(f'realtime, {n} loom(s), {args.seconds:g} s ...')
        r = realtime(n, args.seconds)
        log(f'    served min {100 * r["served_rate_min"]:.3f} %, p99 {r["rt_p99_us"]:.0f} us, '
            f'load {r["load1"]:.2f}, others {r["others"]:.2f}')
        rt_rows.append(r)
    for n in args.looms:
        log(f'lockstep, {n} loom(s), {args.seconds:g} s ...')
        r = lockstep(n, args.seconds)
        log(f'    {r["aggregate_periods_per_s"]:.0f} periods/s, load {r["load1"]:.2f}')
        ls_rows.append(r)
    print('Realtime, 1 kHz, each loom a process pair, one domain:\n')
    print('| looms | served % (worst loom) | mean | longest run not served | round trip p50 '
          '/ p99 µs | CPU per loom % | machine busy cores | others busy cores | load1 |')
    print('|---|---|---|---|---|---|---|---|---|')
    for r in rt_rows:
        print(f"| {r['looms']} | {100 * r['served_rate_min']:.3f} | "
              f"{100 * r['served_rate_mean']:.3f} | {r['longest_unserved_run']} | "
              f"{r['rt_p50_us']:.0f} / {r['rt_p99_us']:.0f} | {100 * r['cpu_per_loom']:.0f} | "
              f"{r['machine_busy']:.2f} | {r['others']:.2f} | {r['load1']:.2f} |")
    ok = [r['looms'] for r in rt_rows if r['served_rate_min'] >= 0.999]
    print(f'\nLargest N serving 99.9 % of periods on every loom: {max(ok) if ok else "none"}\n')
    print('Lockstep, each loom a process pair on its own domain:\n')
    print('| looms | aggregate periods/s | per loom min / max | x one loom | machine busy '
          'cores | others busy cores | load1 |')
    print('|---|---|---|---|---|---|---|')
    one = ls_rows[0]['aggregate_periods_per_s']
    for r in ls_rows:
        print(f"| {r['looms']} | {r['aggregate_periods_per_s']:.0f} | {r['per_loom_min']:.0f} / "
              f"{r['per_loom_max']:.0f} | {r['aggregate_periods_per_s'] / one:.2f} | "
              f"{r['machine_busy']:.2f} | {r['others']:.2f} | {r['load1']:.2f} |")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({'machine': info, 'realtime': rt_rows,
                                     'lockstep': ls_rows}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
