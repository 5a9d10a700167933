"""``beatup_offline``: the closed loop without ROS against the open-loop baseline, as a table.

Usage::

    beatup_offline --ppm 300 600 --picks 1000
    beatup_offline --plant beater_inertia=0.0195 --set learning=false --json run.json

The loop is :func:`beatup_control.offline.run`; this module is its command line: the loom's
truth (``--plant``: its beater parameters and sensor, validated by the loom node's own
parameter set) apart from the controller's parameters (``--set``), a markdown table on
stdout, and with ``--json`` the summary, goals and per-pick metrics of every run.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
import dataclasses
import json
from pathlib import Path
import sys

from beatup_control.offline import (
    SENSOR_NAMES,
    SensorLike,
    assignments,
    compare,
    markdown_table,
    run_record,
)
from beatup_control.params import FeedbackParams, LearningParams, ProfileParams
from beatup_sim.model import BeaterParams
from beatup_sim.ros.node_params import LoomNodeParams

__all__ = ['main', 'add_plant_and_set']


def add_plant_and_set(parser: argparse.ArgumentParser) -> None:
    """Add ``--plant`` (the loom's truth) and ``--set`` (the controller's parameters)."""
    parser.add_argument('--plant', action='append', default=[], metavar='NAME=VALUE',
                        help='the loom\'s truth (repeatable): a beater parameter '
                        '(beater_inertia=0.0165, impact_model=newton, ...) or the sensor '
                        '(encoder_counts, velocity_noise, seed); the controller is not told')
    parser.add_argument('--set', action='append', default=[], metavar='NAME=VALUE',
                        dest='settings', help='a controller parameter as the node takes it '
                        '(repeatable): its model of the beater (beater_inertia, damping, ...), '
                        'profile, feedback or learning (learning=false)')


def main(argv: Sequence[str] | None = None) -> int:
    """``beatup_offline``: closed loop vs feedforward-only baseline, markdown to stdout."""
    parser = argparse.ArgumentParser(
        prog='beatup_offline', description='Offline closed loop (model + controller, the '
        'lockstep contract) against the feedforward-only baseline; prints a markdown table.')
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0],
                        help='loom speeds [picks/min] (default: 300 600)')
    parser.add_argument('--picks', type=int, default=1000, help='picks per run (1000)')
    parser.add_argument('--run-up', type=float, default=1.0,
                        help='run-up time of the loom from rest [s]; 0 starts at speed (no '
                        'start from rest: the starting-mark goal is not met) (default 1)')
    add_plant_and_set(parser)
    parser.add_argument('--json', type=Path, metavar='PATH',
                        help='also write summary, goals and per-pick metrics of every run')
    parser.add_argument('--quiet', action='store_true', help='no progress on stderr')
    args = parser.parse_args(argv)
    try:
        plant = assignments(args.plant, {'beater': BeaterParams(),
                                         'sensor': LoomNodeParams()})
        if any(n.partition('=')[0].strip() not in
               {f.name for f in dataclasses.fields(BeaterParams)} | set(SENSOR_NAMES)
               for n in args.plant):
            raise ValueError(f'--plant takes the beater parameters and {", ".join(SENSOR_NAMES)}')
        # The controller's model defaults to the shared /** values, not to the plant's truth.
        mine = assignments(args.settings, {'beater': BeaterParams(), 'profile': ProfileParams(),
                                           'feedback': FeedbackParams(),
                                           'learning': LearningParams()})
    except ValueError as err:
        parser.error(str(err))
    sens = plant['sensor']
    sensor = None
    if sens.encoder_counts or sens.velocity_noise:
        from beatup_sim.sensor import Sensor

        def sensor() -> SensorLike:
            return Sensor(sens.encoder_counts, sens.velocity_noise, sens.seed)

    def progress(mode: str, pick: int, picks: int) -> None:
        if not args.quiet and (pick % 100 == 0 or pick == picks):
            print(f'  {mode}: pick {pick}/{picks}', file=sys.stderr, flush=True)

    results = {}
    for ppm in args.ppm:
        if not args.quiet:
            print(f'{ppm:g} ppm, {args.picks} picks, run-up {args.run_up:g} s',
                  file=sys.stderr, flush=True)
        results[f'{ppm:g} ppm'] = compare(
            ppm, args.picks, args.run_up, beater=plant['beater'], profile=mine['profile'],
            feedback=mine['feedback'], progress=progress, controller_beater=mine['beater'],
            learning=mine['learning'], sensor=sensor)
    print(markdown_table(results, plant['beater'].torque_limit), end='')
    if args.json is not None:
        doc = {'plant': args.plant, 'set': args.settings, 'picks': args.picks,
               'run_up': args.run_up,
               'runs': {name: {mode: run_record(r) for mode, r in runs.items()}
                        for name, runs in results.items()}}
        args.json.write_text(json.dumps(doc, indent=1, allow_nan=False) + '\n')
    return 0



if __name__ == '__main__':  # pragma: no cover
    sys.exit(main())
