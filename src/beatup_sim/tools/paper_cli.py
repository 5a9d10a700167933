"""``beatup_paper``: print the paper's Table 1 from Eq. 13 and draw its Fig. 3.

Usage: ``ros2 run beatup beatup_paper [--plot FILE.png]``.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from beatup_sim import paper


def _number(value: float) -> str:
    """Format like the paper: up to four decimals, no trailing zeros (1, 2.25, 1.0324)."""
    return f'{value:.4f}'.rstrip('0').rstrip('.')


def table1() -> str:
    """Return Table 1 as the paper lays it out, with the velocities computed from Eq. 13."""
    taus = np.array(paper.TABLE1_TAU)
    velocity = paper.velocity_law(taus)
    head = ['Beater displacement'] + [_number(t) for t in taus]
    row = ['Velocity'] + [_number(v) for v in velocity]
    widths = [max(len(a), len(b)) for a, b in zip(head, row)]
    lines = ['Table 1: Velocity for impact torque',
             '  '.join(h.ljust(w) for h, w in zip(head, widths)),
             '  '.join(r.ljust(w) for r, w in zip(row, widths))]
    return '\n'.join(line.rstrip() for line in lines)


def plot_fig3(path: str) -> None:
    """Draw Fig. 3, velocity against non-dimensional displacement, to a PNG file."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    tau = np.linspace(0.0, 1.0, 201)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=120)
    ax.plot(tau, paper.velocity_law(tau), label=r'Eq. 13: $1 + 3\tau^2 + 2\tau^3 + 4\tau^4$')
    ax.plot(paper.TABLE1_TAU, paper.TABLE1_VELOCITY, 'o', label='Table 1 (as printed)')
    ax.set_xlabel(r'beater displacement $\tau = \theta/\beta$')
    ax.set_ylabel(r'velocity $\Delta\tau\,|\Phi|$')
    ax.set_title('Fig. 3: effect of impact torque on beater velocity')
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``beatup_paper``."""
    parser = argparse.ArgumentParser(
        prog='beatup_paper', description='Reproduce Table 1 and Fig. 3 of the seed paper.')
    parser.add_argument('--plot', metavar='FILE.png', help='also draw Fig. 3 to this PNG')
    args, _ros_args = parser.parse_known_args(argv)
    print(table1())
    print('(the paper prints 5.5825 at 0.8; Eq. 13 gives 5.58240)')
    if args.plot:
        plot_fig3(args.plot)
        print(f'Fig. 3 written to {args.plot}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
