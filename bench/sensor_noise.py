"""The closed loop with a noisy sensor: encoder quantisation and velocity noise.

Runs :func:`beatup_control.offline.run` (lockstep, default parameters, the loom running up
from rest) with a :class:`beatup_sim.sensor.Sensor` on the state the controller sees, for
each loom speed and each Kalman ``process_noise``, and prints a markdown table: impact
velocity CV, the worst pick's deviation from the steady state (the starting-mark metric),
settling and the design margins. Deterministic (seeded noise), pure core, a few seconds.

    .venv/bin/python bench/sensor_noise.py > bench/results/sensor_noise.md
    .venv/bin/python bench/sensor_noise.py --counts 65536 --noise 0.05 --process-noise 1 0.1
"""

from __future__ import annotations

import argparse
import sys

from beatup_control.design import design
from beatup_control.offline import run
from beatup_control.params import FeedbackParams
from beatup_sim.model import BeaterParams, ShaftParams
from beatup_sim.sensor import Sensor


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--ppm', type=float, nargs='+', default=[300.0, 600.0])
    parser.add_argument('--picks', type=int, default=200)
    parser.add_argument('--run-up', type=float, default=1.0, help='run-up time [s]')
    parser.add_argument('--counts', type=int, default=65536, help='encoder counts/rev')
    parser.add_argument('--noise', type=float, default=0.05, help='velocity noise [rad/s]')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--process-noise', type=float, nargs='+', default=[1.0, 0.1],
                        help='Kalman process_noise values [N*m] (default: 1 0.1)')
    args = parser.parse_args(argv)
    beater = BeaterParams()
    print(f'Lockstep offline loop, {args.picks} picks per run, run-up {args.run_up:g} s, '
          f'sensor: {args.counts} counts/rev, velocity noise {args.noise:g} rad/s '
          f'(seed {args.seed}); every metric over all picks.\n')
    print('| ppm | process_noise [N*m] | impact velocity CV [%] | worst pick: dev. from '
          'steady state [%] | settling max [pick] | gain margin [dB] | phase margin [deg] |')
    print('|---|---|---|---|---|---|---|')
    for ppm in args.ppm:
        for q in args.process_noise:
            feedback = FeedbackParams(process_noise=q)
            report = design(beater, feedback).report
            print(f'  {ppm:g} ppm, process_noise {q:g} ...', file=sys.stderr, flush=True)
            r = run(beater, ShaftParams(picks_per_minute=ppm, run_up_time=args.run_up),
                    feedback=feedback, picks=args.picks,
                    sensor=Sensor(args.counts, args.noise, args.seed))
            s = r.summary()
            print(f'| {ppm:g} | {q:g} | {100 * s.impact_velocity_cv:.2f} | '
                  f'{100 * s.starting_mark:.2f} | {s.settling_max:.3f} | '
                  f'{report.gain_margin:.1f} | {report.phase_margin:.1f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
