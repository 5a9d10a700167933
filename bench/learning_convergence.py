"""Why the learning converges: the lifted pick-to-pick model, checked with numpy/python-control.

Two parts (docs/control.md, "Learning the loom"):

1. **The estimator, pick to pick.** ``p[n+1] = sat(p[n] + λ (p̂_n - p[n]))`` with the pick's
   least-squares fit ``p̂_n``, which does not depend on the estimate in use (the regression is
   the loom's own physics). Lifted over one pick the error map is ``e[n+1] = (1 - λ) e[n]``:
   its only eigenvalue is ``1 - λ`` for each of J, c, K. Measured here on offline runs
   (controller told the nominal values, the loom off by J ±30 %, K ±30 %, c ×10): the ratio of
   successive errors of the estimate, pick by pick, against ``1 - λ``.
2. **The loop for every model the estimate may hold.** The gains stay those designed for the
   given values; the observer and the predictions use the estimate. For the true loom at the
   corners of the must-show box and the estimate anywhere in the learning bounds (a grid),
   the closed loop (true ZOH plant, one-period delay, the controller's observer on the
   *estimated* model, the LQR gains) must be stable with margins: its largest pole radius and
   the gain/phase margins at the plant input, from python-control.

Usage: ``python bench/learning_convergence.py`` (prints markdown; writes
``bench/results/learning_convergence.md``).
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
from pathlib import Path
import sys

import control
import numpy as np

from beatup_control.design import (
    _controller,
    delayed_plant,
    design,
    frequency_grid,
    frequency_response,
    plant,
)
from beatup_control.offline import run
from beatup_control.params import FeedbackParams, LearningParams
from beatup_sim.model import BeaterParams, ShaftParams, transition

NOMINAL = BeaterParams()
J0 = NOMINAL.inertia
R = dataclasses.replace


def estimates_per_pick(truth: BeaterParams, ppm: float, picks: int = 40) -> np.ndarray:
    """(J, c, K) the controller uses at the start of each pick of an offline run."""
    seen: dict[int, tuple[float, float, float]] = {}

    def hook(k, ctrl, model):  # noqa: ANN001, ANN202
        seen.setdefault(model.shaft.pick, ctrl.model)
    run(truth, ShaftParams(picks_per_minute=ppm, run_up_time=1.0), picks=picks,
        controller_beater=NOMINAL, hook=hook)
    return np.array([seen[p] for p in sorted(seen)])


def error_ratios(truth: BeaterParams, ppm: float) -> tuple[np.ndarray, int]:
    """Per pick: |e[n+1]| / |e[n]| of the relative model error (J, c, K), while it is large."""
    est = estimates_per_pick(truth, ppm)
    true = np.array([truth.inertia, truth.damping, truth.shaft_stiffness])
    err = np.abs(est - true) / true
    # the first pick the estimate moved (the run-up before it is frozen)
    first = int(np.argmax(np.any(np.abs(est - est[0]) > 0, axis=1)))
    ratios = []
    for n in range(first - 1, len(err) - 1):
        big = err[n] > 1e-3  # above the fit's own error
        if np.any(big):
            ratios.append(np.max(err[n + 1][big] / err[n][big]))
    return np.array(ratios), first


@functools.lru_cache(maxsize=4)
def _nominal_design(feedback: FeedbackParams):  # noqa: ANN202
    return design(NOMINAL, feedback)


def mismatched_loop(truth: BeaterParams, model: tuple[float, float, float],
                    feedback: FeedbackParams) -> control.StateSpace:
    """L(z) at the plant input: true plant, one-period delay, controller on the model."""
    T = feedback.period
    d = _nominal_design(feedback)  # the gains: designed for the given values
    p = plant(truth, T)
    delayed = delayed_plant(p)
    tr = transition(*model, T)
    phi_m = np.array([[tr.p11, tr.p12], [tr.p21, tr.p22]])
    gamma_m = np.array([[tr.g1], [tr.g2]])
    ctrl = _controller(phi_m, gamma_m, np.asarray(d.gain),
                       np.asarray(d.observer_gain).reshape(2, 2), T)
    return -ctrl * delayed


def loop_numbers(truth: BeaterParams, model: tuple[float, float, float],
                 feedback: FeedbackParams) -> tuple[float, float, float]:
    """(largest closed-loop pole radius, gain margin dB, phase margin deg)."""
    loop = mismatched_loop(truth, model, feedback)
    radius = float(np.max(np.abs(np.linalg.eigvals(np.asarray(control.feedback(loop, 1).A)))))
    omega = frequency_grid(feedback.period)
    gm, pm, *_ = control.stability_margins(control.frd(frequency_response(loop, omega), omega))
    gm_db = 20 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    return radius, gm_db, float(pm)


def main() -> int:
    """Print both parts as markdown and write them to bench/results."""
    lam = LearningParams().learning_gain
    lines = ['<!-- produced by: python bench/learning_convergence.py -->', '',
             f'Estimator, pick to pick (λ = {lam:g}: predicted factor 1 - λ = {1 - lam:g})', '',
             '| loom | ppm | picks to first update | measured factor: median | max |',
             '|---|---:|---:|---:|---:|']
    cases = {'J +30 %': R(NOMINAL, beater_inertia=NOMINAL.beater_inertia + 0.3 * J0),
             'J -30 %': R(NOMINAL, beater_inertia=NOMINAL.beater_inertia - 0.3 * J0),
             'K +30 %': R(NOMINAL, shaft_stiffness=39.0),
             'K -30 %': R(NOMINAL, shaft_stiffness=21.0),
             'c x10': R(NOMINAL, damping=0.3)}
    for name, truth in cases.items():
        for ppm in (300.0, 600.0):
            ratios, first = error_ratios(truth, ppm)
            lines.append(f'| {name} | {ppm:g} | {first} | {np.median(ratios):.4f} | '
                         f'{np.max(ratios):.4f} |')
    fb = FeedbackParams()
    lp = LearningParams()
    lines += ['', 'The loop for every model in the bounds (gains of the nominal design; '
              'observer on the model)', '',
              '| true loom | models checked | largest pole radius | smallest gain margin '
              '[dB] | smallest phase margin [deg] |', '|---|---:|---:|---:|---:|']
    span = np.linspace(1 - lp.learning_range, 1 + lp.learning_range, 5)
    worst_all = (0.0, math.inf, math.inf)
    for tj, tk, tc in itertools.product((0.7, 1.0, 1.3), (0.7, 1.0, 1.3), (1.0, 10.0)):
        truth = R(NOMINAL, beater_inertia=tj * J0 - NOMINAL.shaft_inertia,
                  shaft_stiffness=tk * NOMINAL.shaft_stiffness, damping=tc * NOMINAL.damping)
        worst = (0.0, math.inf, math.inf)
        count = 0
        for mj, mk in itertools.product(span, span):
            J, K = mj * J0, mk * NOMINAL.shaft_stiffness
            for c in (0.0, NOMINAL.damping, 2 * lp.learning_max_damping_ratio
                      * math.sqrt(K * J)):
                r, gm, pm = loop_numbers(truth, (J, c, K), fb)
                worst = (max(worst[0], r), min(worst[1], gm), min(worst[2], pm))
                count += 1
        worst_all = (max(worst_all[0], worst[0]), min(worst_all[1], worst[1]),
                     min(worst_all[2], worst[2]))
        lines.append(f'| J x{tj:g}, K x{tk:g}, c x{tc:g} | {count} | {worst[0]:.6f} | '
                     f'{worst[1]:.2f} | {worst[2]:.1f} |')
    lines += ['', f'Over all: largest pole radius {worst_all[0]:.6f}, smallest gain margin '
              f'{worst_all[1]:.2f} dB, smallest phase margin {worst_all[2]:.1f} deg.']
    text = '\n'.join(lines) + '\n'
    out = Path(__file__).parent / 'results' / 'learning_convergence.md'
    out.write_text(text)
    print(text, end='')
    return 0


if __name__ == '__main__':
    sys.exit(main())
