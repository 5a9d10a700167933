"""The equations of the seed paper, literally, with their numbers.

Raji et al., *Impact Analysis of Narrow Loom Beat-up Mechanism*. The beater obeys
``J θ'' + K θ = T_c + T_i`` (Eq. 1, 2); integrating over the impact gives the
impulse-momentum balance ``J Δθ' = l·a·Ho`` (Eq. 3 to 12) and, in non-dimensional form,
``Δτ·|Φ| = 1 + 3τ² + 2τ³ + 4τ⁴`` (Eq. 13) with ``Φ = −0.15β/(l²a)``.

The functions here are the paper's formulas as printed, nothing more; where the paper is
ambiguous (Eq. 8 + Eq. 9 do not sum to Eq. 10, the units of Eq. 8 to 10) the reading is
documented in ``docs/model.md`` and applied in :mod:`beatup_sim.model`, not here.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

__all__ = [
    'TABLE1_TAU', 'TABLE1_VELOCITY', 'rise_velocity', 'return_velocity', 'impulse',
    'impulse_from_velocities', 'velocity_law', 'phi',
]

#: Table 1 of the paper: beater displacement τ (non-dimensional) ...
TABLE1_TAU = tuple(round(0.1 * i, 1) for i in range(11))
#: ... and the "velocity for impact torque", as printed (5.5825 is the paper's rounding
#: of g(0.8) = 5.5824).
TABLE1_VELOCITY = (1, 1.0324, 1.1424, 1.3564, 1.7104, 2.25, 3.0304, 4.1164, 5.5825, 7.5124,
                   10)


def return_velocity(tau: ArrayLike, beta: float) -> np.ndarray:
    """Beater-return velocity after impact, Eq. 8: ``V_Re = −20/β (1/3 − τ³ + 2/3 τ⁴)``.

    Parameters
    ----------
    tau : array_like
        Non-dimensional beater displacement ``τ = θ/β``.
    beta : float
        Maximum beater displacement β [rad].

    Returns
    -------
    ndarray
        ``V_Re(τ)`` in the paper's units (1/rad as printed; see docs/model.md).

    """
    tau = np.asarray(tau, dtype=float)
    return -20.0 / beta * (1.0 / 3.0 - tau**3 + 2.0 / 3.0 * tau**4)


def rise_velocity(tau: ArrayLike, beta: float) -> np.ndarray:
    """Beater-rise velocity before impact, Eq. 9: ``V_Ri = 20/(3β) (3τ² + 5τ³ + 2τ⁴)``.

    Parameters and returns as :func:`return_velocity`.
    """
    tau = np.asarray(tau, dtype=float)
    return 20.0 / (3.0 * beta) * (3.0 * tau**2 + 5.0 * tau**3 + 2.0 * tau**4)


def impulse_from_velocities(tau: ArrayLike, beta: float, inertia: float) -> np.ndarray:
    """System impulse from Eq. 7 with Eq. 8 and 9 substituted: ``Ho = J (V_Re + V_Ri)``.

    This does *not* equal Eq. 10 (the paper's substitution does not check out: the sum is
    ``20/(3β) (−1 + 3τ² + 8τ³)``); it is kept so that the discrepancy is tested and visible.
    """
    return inertia * (return_velocity(tau, beta) + rise_velocity(tau, beta))


def velocity_law(tau: ArrayLike) -> np.ndarray:
    """Post-impact velocity law, the right-hand side of Eq. 10 and Eq. 13.

    ``g(τ) = 1 + 3τ² + 2τ³ + 4τ⁴``; Table 1 tabulates it for τ = 0, 0.1, ..., 1.
    """
    tau = np.asarray(tau, dtype=float)
    return 1.0 + 3.0 * tau**2 + 2.0 * tau**3 + 4.0 * tau**4


def impulse(tau: ArrayLike, beta: float, inertia: float) -> np.ndarray:
    """System impulse Ho, Eq. 10: ``Ho = −20J/(3β) (1 + 3τ² + 2τ³ + 4τ⁴)``.

    Parameters
    ----------
    tau : array_like
        Non-dimensional beater displacement at impact.
    beta : float
        Maximum beater displacement β [rad].
    inertia : float
        Beater system inertia ``J = J_s + J_b`` [kg·m²].

    """
    return -20.0 * inertia / (3.0 * beta) * velocity_law(tau)


def phi(beta: float, length: float, shed_angle: float) -> float:
    """Non-dimensional impact parameter of Eq. 13: ``Φ = −0.15β/(l²a)``.

    Parameters
    ----------
    beta : float
        Maximum beater displacement β [rad].
    length : float
        Beater length l from the axis of rotation to the impact point [m].
    shed_angle : float
        Angle a subtended by the shed opening [rad].

    """
    return -0.15 * beta / (length**2 * shed_angle)
