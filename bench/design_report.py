"""The design figures docs/control.md quotes: feedback design, feedforward, feasibility.

Deterministic (no timing), pure core, about a second:

- the design report of the default feedback (``design(...).report``: gains, poles, margins,
  crossovers, bandwidth), and the margins with ``observer: none`` and ``process_noise 0.1``;
- the peak of the nominal feedforward at 300 and 600 ppm against ``torque_headroom`` ×
  ``torque_limit`` (``nominal_drrd``);
- the fastest feasible loom with the default profile (``max_shaft_speed``) and the length of
  its return window there.

    .venv/bin/python bench/design_report.py > bench/results/design_report.md
"""

from __future__ import annotations

import math
import sys

from beatup_control.design import design
from beatup_control.params import FeedbackParams, ProfileParams
from beatup_control.profile import max_shaft_speed, nominal_drrd
from beatup_sim.model import BeaterParams


def _z(poles) -> str:
    return ', '.join(f'{p.real:.4f}{p.imag:+.4f}j' if abs(p.imag) > 1e-12 else f'{p.real:.4f}'
                     for p in poles)


def main() -> int:
    beater, profile = BeaterParams(), ProfileParams()
    r = design(beater, FeedbackParams()).report
    T = r.period
    print('Default feedback design (`design(BeaterParams(), FeedbackParams()).report`):\n')
    print('| | |\n|---|---|')
    print(f'| LQR gain k | {", ".join(f"{g:.4g}" for g in r.gain)} |')
    print(f'| regulator poles (z) | {_z(r.regulator_poles)} |')
    s_poles = [complex(math.log(abs(p)), math.atan2(p.imag, p.real)) / T
               for p in r.regulator_poles if abs(p) > 1e-9]
    print(f'| regulator poles (s = ln z / T) | {_z(s_poles)} |')
    print(f'| observer poles (z) | {_z(r.observer_poles)} |')
    print(f'| gain margin | {r.gain_margin:.2f} dB at {r.phase_crossover:.4g} rad/s |')
    print(f'| phase margin | {r.phase_margin:.1f} deg at {r.gain_crossover:.4g} rad/s |')
    print(f'| stability margin min abs(1+L) | {r.stability_margin:.3g} |')
    print(f'| bandwidth of L/(1+L) (-3 dB) | {r.bandwidth:.4g} rad/s |')
    print('\nMargins of other feedback settings:\n')
    print('| setting | gain margin [dB] | phase margin [deg] |\n|---|---|---|')
    for label, fb in (('observer none', FeedbackParams(observer='none')),
                      ('process_noise 0.1', FeedbackParams(process_noise=0.1))):
        o = design(beater, fb).report
        print(f'| {label} | {o.gain_margin:.2f} | {o.phase_margin:.1f} |')
    print('\nNominal feedforward (default profile and beater):\n')
    limit = profile.torque_headroom * beater.torque_limit
    print('| ppm | peak feedforward [N*m] | torque_headroom x torque_limit [N*m] |')
    print('|---|---|---|')
    for ppm in (300.0, 600.0):
        nominal = nominal_drrd(profile, beater, 2.0 * math.pi * ppm / 60.0)
        print(f'| {ppm:g} | {nominal.peak_feedforward:.2f} | {limit:.1f} |')
    top = max_shaft_speed(profile, beater)
    ppm = 60.0 * top / (2.0 * math.pi)
    print(f'\nFastest feasible loom (`max_shaft_speed`): {ppm:.1f} ppm; its return window '
          f'there: {1e3 * profile.return_fraction * 60.0 / ppm:.2f} ms.')
    return 0


if __name__ == '__main__':
    sys.exit(main())
