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

A second table follows the time-varying gain (``kalman_gain: time_varying``) after an impact,
where it restarts from the covariance of the measurement: the gain n periods later, frozen,
in the loop of the design (the margins a constant gain of that value would have), for the
process noise it then assumes at the least (``process_noise_min``, 0.01 N*m) and at the
default 1 N*m.

Usage: ``python bench/sensor_design.py [--out bench/results/sensor_design.md]``
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from pathlib import Path
import sys

import control
import numpy as np
from scipy.stats import norm

from beatup_control.design import (
    design,
    frequency_grid,
    frequency_response,
    loop_transfer,
    measurement_noise,
    plant,
)
from beatup_control.law import ControlLaw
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


#: Periods after the impact at which the time-varying gain is frozen.
AFTER = (1, 2, 3, 5, 10, 20, 50, 100, 200)


def transient(beater: BeaterParams, fb: FeedbackParams) -> list[str]:
    """Return table rows: the time-varying gain n periods after an impact, its margins."""
    tv = dataclasses.replace(fb, kalman_gain='time_varying')
    d = design(beater, tv)
    law = ControlLaw(d, beater.torque_limit, 10.0, 'off')
    law.reset(0.0, 0.0)
    law.command(0.0, 0.0, 0.0)
    rows = []
    omega = frequency_grid(d.period)
    for n in range(1, max(AFTER) + 1):
        law.observe(0.0, 0.0)
        law.command(0.0, 0.0, 0.0)
        if n not in AFTER:
            continue
        gain = (law._m11, law._m12, law._m21, law._m22)
        frozen = dataclasses.replace(d, observer_gain=gain)
        loop = loop_transfer(beater, frozen)
        gm, pm, _, _, _, _ = control.stability_margins(control.frd(
            frequency_response(loop, omega), omega))
        gm_db = 20.0 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
        poles = np.linalg.eigvals(np.asarray(control.feedback(loop, 1).A))
        rows.append(f'| 2^{round(math.log2(fb.encoder_counts))} | {fb.process_noise:g} | {n} | '
                    f'{gain[0]:.4f} | {gain[3]:.4f} | {gm_db:.1f} | {pm:.1f} | '
                    f'{float(np.max(np.abs(poles))):.6f} |')
    rows.append(f'| 2^{round(math.log2(fb.encoder_counts))} | {fb.process_noise:g} | steady | '
                f'{d.observer_gain[0]:.4f} | {d.observer_gain[3]:.4f} | '
                f'{d.report.gain_margin:.1f} | {d.report.phase_margin:.1f} | '
                f'{d.report.max_pole_radius:.6f} |')
    return rows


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
    after = ['| encoder | process_noise [N*m] | periods after the impact | M_11 (angle) | '
             'M_22 (velocity) | gain margin [dB] | phase margin [deg] | largest pole radius |',
             '|---:|---:|---:|---:|---:|---:|---:|---:|']
    for counts in (2**17, 2**12):
        for q in (0.01, 1.0):
            after += transient(beater, FeedbackParams(
                encoder_counts=counts, velocity_noise=0.05, process_noise=q,
                min_gain_margin=0.0, min_phase_margin=0.0))
    text = ('<!-- produced by: python bench/sensor_design.py -->\n\n'
            f'The median largest of 100 picks is {K100:.2f} standard deviations: a restart '
            f'mark within 1 % over 100 picks asks for a CV of {1 / K100:.2f} % at most.\n\n'
            + '\n'.join(lines) + '\n\n'
            'The time-varying gain after an impact (restarted from the measurement\'s '
            'covariance), frozen n periods later, in the loop of the design:\n\n'
            + '\n'.join(after) + '\n')
    args.out.write_text(text)
    print(text, end='')
    return 0


if __name__ == '__main__':
    sys.exit(main())
