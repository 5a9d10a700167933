"""What the Kalman design predicts for a sensor: the estimate's spread at the impact.

For each encoder and ``process_noise``, the controller told the datasheet values
(``encoder_counts``, ``velocity_noise`` 0.05 rad/s, the default ``position_noise``): the
margins of the design and the a-posteriori standard deviations of the estimate, from the
steady-state covariance P of ``control.dlqe`` (``P_post = (I - M) P``). The velocity one,
over the beat-up velocity, is what a pick's impact velocity is off by (the feedback makes the
estimate follow the reference; the beater is off by the estimate's error), so it predicts the
impact-velocity CV; the largest of 100 such picks (the restart window of bench/learning.py)
is, at the median, ``k100 = 2.81`` of them (``(2 Phi(k) - 1)^100 = 1/2``). The last column is
the largest CV for which the median of that largest pick is within 1 %.

Usage: ``python bench/sensor_design.py [--out bench/results/sensor_design.md]``
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
import sys

import control
import numpy as np
from scipy.stats import norm

from beatup_control.design import design, measurement_noise, plant
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_sim.model import BeaterParams

#: Median of the largest |deviation| of 100 normal picks, in standard deviations.
K100 = float(norm.ppf((1.0 + 0.5 ** (1.0 / 100)) / 2.0))


def posterior(beater: BeaterParams, fb: FeedbackParams) -> np.ndarray:
    """Return the a-posteriori covariance of the estimate ``[θ, θ']``."""
    p = plant(beater, fb.period)
    phi, gamma = np.asarray(p.A), np.asarray(p.B)
    rn = measurement_noise(fb)
    qn = gamma @ gamma.T * fb.process_noise**2
    _, cov, _ = control.dlqe(phi, np.eye(2), np.eye(2), (qn + qn.T) / 2, rn)
    cov = np.asarray(cov)
    m = cov @ np.linalg.inv(cov + rn)
    return (np.eye(2) - m) @ cov


def main(argv: list[str] | None = None) -> int:
    """Print and write the table."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--out', type=Path, default=Path(__file__).parent / 'results'
                   / 'sensor_design.md')
    args = p.parse_args(argv)
    beater, v_set = BeaterParams(), ProfileParams().beat_up_velocity
    lines = ['| encoder [counts/rev] | q [mrad] | process_noise [N*m] | gain margin [dB] | '
             'phase margin [deg] | sd angle [mrad] | sd velocity [rad/s] | predicted CV [%] | '
             'predicted largest of 100 picks [%] |',
             '|---:|---:|---:|---:|---:|---:|---:|---:|---:|']
    for counts in (2**17, 2**12):
        for q in (1.0, 0.3, 0.1, 0.03, 0.01):
            fb = FeedbackParams(encoder_counts=counts, velocity_noise=0.05, process_noise=q,
                                min_gain_margin=0.0, min_phase_margin=0.0)
            rep = design(beater, fb).report
            post = posterior(beater, fb)
            cv = math.sqrt(post[1, 1]) / v_set
            lines.append(f'| 2^{round(math.log2(counts))} | {1e3 * fb.position_resolution:.3f} | '
                         f'{q:g} | {rep.gain_margin:.1f} | {rep.phase_margin:.1f} | '
                         f'{1e3 * math.sqrt(post[0, 0]):.3f} | {math.sqrt(post[1, 1]):.4f} | '
                         f'{100 * cv:.2f} | {100 * K100 * cv:.2f} |')
    text = ('<!-- produced by: python bench/sensor_design.py -->\n\n'
            f'The median largest of 100 picks is {K100:.2f} standard deviations: a restart '
            f'mark within 1 % over 100 picks asks for a CV of {1 / K100:.2f} % at most.\n\n'
            + '\n'.join(lines) + '\n')
    args.out.write_text(text)
    print(text, end='')
    return 0


if __name__ == '__main__':
    sys.exit(main())
