"""Identification error of ``beatup_identify`` on plants far from the defaults.

Three tables, written to ``bench/results/identify.md`` (and ``.json``):

1. **offline**: :func:`beatup_control.identify.simulate` (the commissioning run against the
   loom model with loom_sim's lockstep timing and sensor: 2^17 counts, 0.05 rad/s) on each
   far plant, with ``--seeds`` seeds (sensor noise and excitation draws); the largest error
   of J, c, K and the fell over the seeds, the 95 % intervals, the impact law chosen;
   then the defaults and c x10 with coarser encoders and more velocity noise (sensitivity);
2. **over ROS**: ``loom_sim`` (lockstep) and the ``beatup_identify`` node in one process, then
   ``beatup_controller`` started with the file it wrote, ``--picks`` picks on the same plant,
   beside the controller started with ``config/loom.yaml`` (the defaults): the mean impact
   velocity against the set 3 rad/s.

The prior of every run is ``config/loom.yaml`` (the dataclass defaults); no plant is tuned.
Not a timing benchmark. Usage: ``python bench/identify.py [--seeds 5] [--picks 20]
[--no-ros]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
from pathlib import Path
import sys
import tempfile
import time

import numpy as np

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(REPO / 'src'))

from beatup_control.identify import IdentifyParams, simulate  # noqa: E402
from beatup_sim.model import BeaterParams  # noqa: E402

PRIOR = BeaterParams()
COUNTS = 2**17
NOISE = 0.05


def _inertia(f: float) -> dict:
    return dict(shaft_inertia=PRIOR.shaft_inertia * f, beater_inertia=PRIOR.beater_inertia * f)


#: name -> changes from the defaults.
PLANTS = {
    'defaults': {},
    'J x0.6': _inertia(0.6),
    'J x1.5': _inertia(1.5),
    'K x0.6': dict(shaft_stiffness=18.0),
    'K x1.6': dict(shaft_stiffness=48.0),
    'c x10': dict(damping=0.3),
    'fell 0.22': dict(fell_position=0.22),
    'fell 0.33': dict(fell_position=0.33),
    'Newton e 0.3': dict(impact_model='newton', restitution=0.3),
    'J x1.5, K x0.6, c x10, fell 0.24': dict(**_inertia(1.5), shaft_stiffness=18.0,
                                            damping=0.3, fell_position=0.24),
    'J x0.6, K x1.6, c x10, fell 0.25': dict(**_inertia(0.6), shaft_stiffness=48.0,
                                            damping=0.3, fell_position=0.25),
}
#: Plants of the ROS table.
ROS_PLANTS = ('c x10', 'K x0.6', 'J x0.6, K x1.6, c x10, fell 0.25',
              'J x1.5, K x0.6, c x10, fell 0.24')


def offline(seeds: int) -> list[dict]:
    rows = []
    for name, changes in PLANTS.items():
        plant = dataclasses.replace(PRIOR, **changes)
        errs, halfs, fells, laws, refused, length = [], [], [], [], [], 0
        for seed in range(seeds):
            run = simulate(plant, PRIOR, IdentifyParams(seed=seed + 1), encoder_counts=COUNTS,
                           velocity_noise=NOISE, seed=seed)
            r = run.result
            length = max(length, run.samples)
            if not r.accepted:
                refused.append('; '.join(r.refusals))
                continue
            b = r.beater
            truth = np.array([plant.inertia, plant.damping, plant.shaft_stiffness])
            got = np.array([b.inertia, b.damping, b.shaft_stiffness])
            errs.append(100 * (got / truth - 1))
            halfs.append(100 * np.array(r.plant.relative_interval()))
            fells.append(b.fell_position - plant.fell_position)
            laws.append(b.impact_model == plant.impact_model)
        e = np.array(errs) if errs else np.full((1, 3), math.nan)
        w = np.array(halfs) if halfs else np.full((1, 3), math.nan)
        row = dict(plant=name, runs=seeds, accepted=len(errs), refused=refused,
                   max_abs_error_pct=dict(zip('JcK', np.abs(e).max(axis=0).tolist())),
                   mean_interval_pct=dict(zip('JcK', w.mean(axis=0).tolist())),
                   max_abs_fell_error=float(np.abs(fells).max()) if fells else math.nan,
                   law_right=int(sum(laws)), run_seconds=length * 1e-3)
        rows.append(row)
        print(f'{name}: {row["max_abs_error_pct"]} fell {row["max_abs_fell_error"]:.2e}',
              file=sys.stderr, flush=True)
    return rows


#: Encoder resolutions [counts/rev] and velocity noise [rad/s] of the sensitivity table.
SENSORS = ((2**17, 0.05), (2**14, 0.05), (2**12, 0.05), (2**10, 0.05), (2**17, 1.0))


def sensitivity(seeds: int) -> list[dict]:
    """Run the defaults and the c x10 plant with coarser encoders and more noise."""
    rows = []
    for name in ('defaults', 'c x10'):
        plant = dataclasses.replace(PRIOR, **PLANTS[name])
        for counts, noise in SENSORS:
            errs, halfs, verdicts, kept = [], [], [], []
            for seed in range(seeds):
                r = simulate(plant, PRIOR, IdentifyParams(seed=seed + 1),
                             encoder_counts=counts, velocity_noise=noise, seed=seed).result
                verdicts.append('accepted' if r.accepted else r.refusals[0])
                if r.plant is None:
                    continue
                truth = np.array([plant.inertia, plant.damping, plant.shaft_stiffness])
                errs.append(100 * (np.array(r.plant.plant) / truth - 1))
                halfs.append(100 * np.array(r.plant.relative_interval()))
                kept.append(r.accepted)
            e = np.abs(errs).max(axis=0) if errs else [math.nan] * 3
            ea = (np.abs(np.array(errs)[np.array(kept)]).max(axis=0) if any(kept)
                  else [math.nan] * 3)
            w = np.mean(halfs, axis=0) if halfs else [math.nan] * 3
            rows.append(dict(plant=name, counts=counts, noise=noise,
                             accepted=verdicts.count('accepted'), runs=seeds,
                             refusals=sorted({v for v in verdicts if v != 'accepted'}),
                             max_abs_error_pct=dict(zip('JcK', map(float, e))),
                             max_abs_error_accepted_pct=dict(zip('JcK', map(float, ea))),
                             mean_interval_pct=dict(zip('JcK', map(float, w)))))
            print(f'sensor {name} {counts} {noise}: {rows[-1]["max_abs_error_pct"]}',
                  file=sys.stderr, flush=True)
    return rows


def over_ros(picks: int) -> list[dict]:
    import rclpy
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64MultiArray
    import yaml

    from beatup_common.interfaces import IMPACT, QOS, decode_impact
    from beatup_common.ros.executors import make_executor
    from beatup_common.schema import ParameterError
    from beatup_control.ros.node import BeatupControllerNode
    from beatup_control.tools.identify import IdentifyNode
    from beatup_sim.ros.node import LoomSimNode

    sensor = dict(encoder_counts=COUNTS, velocity_noise=NOISE)

    def session(args, build):
        ctx = rclpy.context.Context()
        rclpy.init(args=args, context=ctx)
        ex = make_executor(ctx, 'events')
        nodes = []
        try:
            return build(ctx, ex, nodes)
        finally:
            ex.shutdown()
            for n in nodes:
                n.destroy_node()
            rclpy.try_shutdown(context=ctx)

    def sim(ctx, changes):
        over = [Parameter(k, value=v) for k, v in
                dict(mode='lockstep', lockstep_resend=0.05, **sensor, **changes).items()]
        return LoomSimNode(context=ctx, parameter_overrides=over)

    def identify(path, changes):
        def build(ctx, ex, nodes):
            node = IdentifyNode(context=ctx, parameter_overrides=[
                Parameter('output', value=str(path))])
            loom = sim(ctx, changes)
            nodes += [node, loom]
            ex.add_node(node)
            ex.add_node(loom)
            deadline = time.monotonic() + 600
            while not node.done and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            return node.run.result
        return session(None, build)

    def closed_loop(files, changes):
        args = ['--ros-args'] + [x for f in files for x in ('--params-file', str(f))]

        def build(ctx, ex, nodes):
            impacts = []
            probe = rclpy.create_node('probe', context=ctx)
            probe.create_subscription(Float64MultiArray, IMPACT,
                                      lambda m: impacts.append(decode_impact(m)), QOS[IMPACT])
            nodes.append(probe)
            try:
                ctl = BeatupControllerNode(context=ctx, parameter_overrides=[
                    Parameter('use_sim_time', value=True)])
            except ParameterError as err:
                return dict(refused=str(err))
            nodes.append(ctl)
            if ctl.controller is None:
                return dict(refused='configure failed')
            loom = sim(ctx, changes)
            nodes.append(loom)
            for n in nodes:
                ex.add_node(n)
            deadline = time.monotonic() + 10
            while loom.impact_publisher.get_subscription_count() < 2:
                if time.monotonic() > deadline:
                    raise RuntimeError('discovery did not complete')
                time.sleep(0.01)
            deadline = time.monotonic() + 600
            while loom.model.shaft.pick < picks and time.monotonic() < deadline:
                ex.spin_once(timeout_sec=0.01)
            end = time.monotonic() + 5
            while len(impacts) < loom.impacts_published and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.01)
            first: dict[int, float] = {}
            for r in impacts:
                first.setdefault(r.pick, r.velocity_before)
            v = np.array([first[p] for p in range(5, picks) if p in first])
            return dict(mean=float(v.mean()), min=float(v.min()), max=float(v.max()),
                        picks=int(v.size))
        return session(args, build)

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in ROS_PLANTS:
            changes = PLANTS[name]
            plant = dataclasses.replace(PRIOR, **changes)
            path = Path(tmp) / 'identified.yaml'
            result = identify(path, changes)
            row: dict = dict(plant=name, accepted=result.accepted,
                             refusals=list(result.refusals))
            if result.accepted:
                b = result.beater
                row['error_pct'] = dict(
                    J=100 * (b.inertia / plant.inertia - 1),
                    c=100 * (b.damping / plant.damping - 1),
                    K=100 * (b.shaft_stiffness / plant.shaft_stiffness - 1))
                row['fell_error'] = b.fell_position - plant.fell_position
                values = yaml.safe_load(path.read_text())
                row['file_values'] = len(values['beatup_controller']['ros__parameters'])
                row['identified'] = closed_loop(
                    [REPO / 'config' / 'controller.yaml', path], changes)
            row['defaults'] = closed_loop(
                [REPO / 'config' / 'controller.yaml', REPO / 'config' / 'loom.yaml'], changes)
            rows.append(row)
            print(f'ROS {name}: {row}', file=sys.stderr, flush=True)
    return rows


def render(off: list[dict], sens: list[dict], ros: list[dict], command: str) -> str:
    lines = [
        '# Identification error of beatup_identify',
        '',
        f'Command: `{command}`. Prior: config/loom.yaml (the defaults) for every plant; '
        f'sensor: {COUNTS} counts/rev encoder, {NOISE} rad/s velocity noise (loom_sim\'s '
        'sensor); default IdentifyParams (4 s excitation, 6 beat-ups).',
        '',
        '## Offline (the commissioning run against the loom model, lockstep timing)',
        '',
        '| plant | accepted | max abs error J / c / K [%] | mean 95 % interval J / c / K '
        '[+-%] | max abs fell error [rad] | law right | run [s] |',
        '|---|---|---|---|---|---|---|',
    ]
    for r in off:
        e, w = r['max_abs_error_pct'], r['mean_interval_pct']
        lines.append(
            f'| {r["plant"]} | {r["accepted"]}/{r["runs"]} | {e["J"]:.4f} / {e["c"]:.4f} / '
            f'{e["K"]:.4f} | {w["J"]:.4f} / {w["c"]:.4f} / {w["K"]:.4f} | '
            f'{r["max_abs_fell_error"]:.1e} | {r["law_right"]}/{r["accepted"]} | '
            f'{r["run_seconds"]:.1f} |')
    refused = [(r['plant'], x) for r in off for x in r['refused']]
    if refused:
        lines += ['', 'Refused runs:', ''] + [f'- {p}: {x}' for p, x in refused]
    if sens:
        lines += [
            '', '## Sensitivity to the sensor (offline, beyond loom_sim\'s sensor)', '',
            'The same run with coarser encoders and more velocity noise; the fit reads the '
            'encoder only, so the velocity noise does not enter J, c, K.', '',
            '| plant | counts/rev | velocity noise [rad/s] | accepted | max abs error J / c / K '
            '[%], all runs | the same, accepted runs | mean 95 % interval J / c / K [+-%] | '
            'refusals |',
            '|---|---|---|---|---|---|---|---|',
        ]
        for r in sens:
            e, w = r['max_abs_error_pct'], r['mean_interval_pct']
            ea = r['max_abs_error_accepted_pct']
            why = '; '.join(x.split(':')[0] + ': ' + x.split(':')[1].split(' > ')[0].strip()
                            for x in r['refusals'])
            lines.append(
                f'| {r["plant"]} | {r["counts"]} | {r["noise"]:g} | {r["accepted"]}/{r["runs"]} '
                f'| {e["J"]:.3f} / {e["c"]:.3f} / {e["K"]:.3f} | {ea["J"]:.3f} / {ea["c"]:.3f} / '
                f'{ea["K"]:.3f} | {w["J"]:.3f} / {w["c"]:.3f} / {w["K"]:.3f} | {why} |')
    if ros:
        lines += [
            '', '## Over ROS (loom_sim lockstep + beatup_identify, then beatup_controller)',
            '',
            'Closed loop: 300 ppm, set beat-up velocity 3 rad/s; impact velocity of picks 5 '
            'to the end. "identified": controller.yaml + the written file; "defaults": '
            'controller.yaml + loom.yaml (the controller\'s model is the defaults).',
            '',
            '| plant | error J / c / K [%] | fell error [rad] | identified: impact velocity '
            'mean (min-max) [rad/s] | defaults: impact velocity mean (min-max) [rad/s] |',
            '|---|---|---|---|---|',
        ]

        def loop(x):
            if 'refused' in x:
                return f'controller refused the file: {x["refused"]}'
            return f'{x["mean"]:.4f} ({x["min"]:.3f}-{x["max"]:.3f})'

        for r in ros:
            if not r['accepted']:
                lines.append(f'| {r["plant"]} | refused: {"; ".join(r["refusals"])} | | | |')
                continue
            e = r['error_pct']
            lines.append(
                f'| {r["plant"]} | {e["J"]:+.4f} / {e["c"]:+.4f} / {e["K"]:+.4f} | '
                f'{r["fell_error"]:+.1e} | '
                f'{loop(r["identified"])} | '
                f'{loop(r["defaults"])} |')
    return '\n'.join(lines) + '\n'


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--seeds', type=int, default=5)
    ap.add_argument('--picks', type=int, default=20)
    ap.add_argument('--no-ros', action='store_true')
    ap.add_argument('-o', '--output', type=Path, default=HERE / 'results' / 'identify.md')
    a = ap.parse_args(argv)
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    command = 'python bench/identify.py' + ''.join(
        f' {x}' for x in (argv if argv is not None else sys.argv[1:]))
    off = offline(a.seeds)
    sens = sensitivity(a.seeds)
    ros = [] if a.no_ros else over_ros(a.picks)
    a.output.write_text(render(off, sens, ros, command))
    a.output.with_suffix('.json').write_text(
        json.dumps(dict(offline=off, sensitivity=sens, ros=ros), indent=1))
    print(f'wrote {a.output}', file=sys.stderr)
    return 0


if __name__ == '__main__':
    sys.exit(main())
