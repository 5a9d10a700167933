"""Pick-to-pick learning of the beater model: J, c and K from the measured free motion.

The controller is told J, c and K (its own node block, or the shared defaults); a real loom
differs. Between impacts the beater obeys ``J θ'' + c θ' + K θ = u`` exactly, with the torque
``u`` held over each period. Integrated over a window of ``m`` periods from state ``i`` to
state ``i + m``:

    J (θ'[i+m] - θ'[i]) + c (θ[i+m] - θ[i]) + K ∫θ dt = T Σ u

with ``∫θ dt`` by the trapezoid rule over each period. Within a period θ is smooth (u is
held), so the rule's error is exactly ``T²/12 (θ'[end] - θ'[start])`` to order ``T⁴``
(Euler-Maclaurin), and summed over a window ``T²/12 (θ'[i+m] - θ'[i])``: the ``K ∫θ dt``
column carries ``K T²/12`` times the ``J`` column, and the least-squares J comes out
``K T²/12`` low (2.5e-6 kg·m², 0.017 % of the default J at 1 kHz), whatever the motion. The
fit adds it back (:meth:`ModelLearner._learn`); what remains is the next Euler-Maclaurin
term, ``K² T⁴ / (720 J)`` low in J: 5.6e-9 of the default J (5.5e-9 measured on the exact
plant, ``bench/results/learning.json``). Each window is one row of a linear regression in
``p = (J, c, K)``, whatever the controller did: the fit does not depend on the estimate in
use, so learning and control do not chase each other. Windows that hold an impact (a sample
within ``learning_fell_margin`` of the fell, or a period the controller took an impact in) are
left out; longer windows average the velocity noise (``θ'`` enters as a difference).

**The torque applied.** ``u`` of a period is the torque the loom reports it applied over it
(``effort`` of the beater joint in ``joint_states``, docs/CONTRACT.md) and, when the loom
reports none (the plain topic_based_ros2_control convention), the controller's own command
for it. A period whose reported torque differs from the command the controller sent for it
by more than :data:`EFFORT_TOLERANCE` was not the controller's command (a late command made
the drive apply a forecast entry or hold an older command, the watchdog braked, the drive
clipped at a lower limit): the window restarts after it, so no row holds it
(``periods_substituted`` counts them). Such a period is not regressed on its reported torque
either: under the brake the torque changes within the period and the report is its last
model step's.

**Pick to pick** (the lifted model): at the end of each pick the normal equations of the
pick's windows give the least-squares fit ``p̂_n``; the estimate moves a fraction λ
(``learning_gain``) of the way there and is clamped to the bounds:

    p[n+1] = sat(p[n] + λ (p̂_n - p[n]))

With exact data ``p̂_n = p*`` (the truth), so the error ``e[n] = p[n] - p*`` obeys
``e[n+1] = (1 - λ) e[n]``: it shrinks monotonically by ``1 - λ`` a pick for any
``0 < λ ≤ 1`` (the clamp is a projection on a box holding p*, which only shortens the
error). With noisy data ``p̂_n = p* + w_n`` and the estimate is a first-order low-pass of the
fits: variance ``λ / (2 - λ)`` of that of one pick's fit. docs/control.md ("Learning the
loom") gives the numbers and the closed-loop check over the bounds.

**Frozen** (no data taken, the pick's fit discarded): while not running, in a pick whose
shaft speed changes by more than 0.1 % (run-up, speed change), in a pick with lost states
(:meth:`ModelLearner.lost`) and in a pick whose fit is ill-conditioned. **Reset** to the given
values by :meth:`ModelLearner.reset` (a controller restart).

This module imports nothing from ROS. Hot path: each period appends its sample to the window
in progress; the window's rows are made at its end and the normal equations at the pick's end,
by whole numpy columns, with the arithmetic of a row at a time (the same bits).
"""

from __future__ import annotations

from array import array
import math

import numpy as np

from beatup_control.params import LearningParams

__all__ = ['ModelLearner']

#: A pick's shaft speed may vary by this fraction and still count as steady.
SPEED_TOLERANCE = 1e-3
#: Largest difference [N·m] between the torque the loom reports applied over a period and the
#: command sent for it that still counts as that command. The loom applies the float64 it was
#: sent (clipped to its limit), so agreement is exact; 1e-4 N·m is 20 times a float32
#: rounding at the 40 N·m limit (a drive passing the torque through single precision), and a
#: difference that small left in every period biases a window's torque impulse by 1e-5 of a
#: 10 N·m torque. A forecast entry or a brake differs by far more (docs/control.md).
EFFORT_TOLERANCE = 1e-4
#: A pick's fit this many standard deviations from the estimate (of their difference, from
#: the estimate's variance and the fit's) is taken for a change of the loom.
CHANGE = 4.0
#: Fewest regression windows for a pick's fit.
MIN_ROWS = 20
#: Smallest determinant of the normal equations scaled to a unit diagonal that is accepted
#: (1 for orthogonal regressors, 0 for dependent ones).
MIN_DET = 1e-10


class ModelLearner:
    """Least-squares estimates of J, c, K, pick by pick (see the module docstring).

    Parameters
    ----------
    inertia, damping, stiffness : float
        The values the controller was given (the start and the centre of the bounds).
    period : float
        Control period T [s].
    params : LearningParams
        Gain, window and bounds.

    """

    def __init__(self, inertia: float, damping: float, stiffness: float, period: float,
                 params: LearningParams) -> None:
        self.given = (float(inertia), float(damping), float(stiffness))
        self._T = float(period)
        self._window = array('d')
        """The samples of the window in progress, (θ, θ', applied, effort) each."""
        self.params = params
        self.picks_learned = 0
        """Picks whose fit moved the estimate."""
        self.picks_frozen = 0
        """Picks left out (speed change, lost states, too few windows, ill-conditioned)."""
        self.changes = 0
        """Parameter updates whose fit was so far from the estimate that the loom changed."""
        self.periods_substituted = 0
        """Periods left out because the loom applied something other than the command."""
        self.last_fit: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        """The last pick's least-squares fit (J, c, K)."""
        self.last_fit_variance: tuple[float, float, float] = (math.nan, math.nan, math.nan)
        """Variances of the last pick's fit (J, c, K), ``s² (XᵀX)⁻¹`` of its regression."""
        self.reset()

    @property
    def params(self) -> LearningParams:
        """The learning parameters in force."""
        return self._params

    @params.setter
    def params(self, params: LearningParams) -> None:
        if self._window:
            self._end_window()  # its rows so far, at the window length they were taken with
        self._params = params
        self._m = int(params.learning_window)

    def reset(self) -> None:
        """Forget everything learned: the estimate is the given values again."""
        self.estimate = self.given
        """(J, c, K) in use."""
        self.variance = self._prior_variance()
        """Variances of the estimate's error (J, c, K): what is known of the model in use."""
        self._clear_pick()
        self._pick = None
        self._speed0 = math.nan
        self._speed_band = math.nan
        self._frozen = True

    def _end_window(self) -> None:
        """Turn the window's samples into regression rows; the next sample starts a new one.

        The window holds ``(θ, θ', applied, effort)`` of each sample since it started; a
        row ends at every sample ``j >= m``: ``(θ'[j] - θ'[j-m], θ[j] - θ[j-m], Σ area,
        Σ T u)`` over the ``m`` periods before it, with ``area = T/2 (θ[i-1] + θ[i])`` and
        ``u`` the torque of the period (the effort reported, else the command sent for it).
        Each sum adds its ``m`` terms one by one from the oldest (``0.0 + a + b + ...``,
        as the built-in ``sum`` of floats does before Python 3.12), by whole columns: the
        rows of a window cost a few numpy operations at its end instead of a few µs each
        period.
        """
        window = self._window
        m = self._m
        n = len(window) // 4
        if n > m and not self._frozen:  # (a frozen pick's rows are never used)
            th, om, applied, effort = np.array(window).reshape(n, 4).T
            T = self._T
            rows = n - m
            terms = np.empty((n - 1, 2))  # each period's ∫θ dt and T u, side by side
            np.multiply(0.5 * T, th[:-1] + th[1:], out=terms[:, 0])
            reported = effort[1:]
            np.multiply(T, np.where(reported == reported, reported, applied[:-1]),
                        out=terms[:, 1])
            sums = 0.0 + terms[:rows]
            for i in range(1, m):
                sums += terms[i:i + rows]
            self._blocks.append((om[m:] - om[:-m], th[m:] - th[:-m], sums[:, 0], sums[:, 1]))
            self._row_count += rows
        del window[:]

    def _clear_pick(self) -> None:
        # The pick's regression rows, as column blocks (a, b, c, y), one block a window: the
        # normal equations are formed from them at the pick's end (:meth:`_normal_equations`).
        self._blocks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
        self._row_count = 0
        del self._window[:]

    def lost(self) -> None:
        """States were lost: the window restarts and the pick's data is discarded."""
        self._frozen = True
        self._end_window()

    def interrupt(self) -> None:
        """Start a new window: the free motion was interrupted (an impact, a state not taken)."""
        self._end_window()

    def sample(self, theta: float, omega: float, applied: float, valid: bool,
               effort: float = math.nan) -> None:
        """Take the measured state and the torque about to be applied over the next period.

        ``applied``: the controller's command for the next period. ``valid``: the period
        that ended at this state was free motion (no impact in it, not near the fell, the
        controller running). ``effort``: the torque the loom reports it applied over the
        period that ended at this state [N·m], NaN when it reports none (the controller's
        own command is then taken as applied). The sample joins the window in progress (a
        clean state starts one); its rows are made when the window ends
        (:meth:`_end_window`).
        """
        window = self._window
        if not valid:
            if window:
                self._end_window()
            return
        if effort == effort and window and abs(effort - window[-2]) > EFFORT_TOLERANCE:
            # Not the controller's command (window[-2]: the last sample's): no row holds it.
            self.periods_substituted += 1
            self._end_window()
        window.fromlist([theta, omega, applied, effort])  # (twice as fast as extend)

    def _normal_equations(self) -> list[float]:
        """Return the 6 entries of the symmetric 3x3, the right-hand side and Σ y², of the rows.

        Each entry is the sum over the pick's rows, in their order, added one by one from
        0.0 (``np.add.accumulate`` is sequential). Σ y² gives the fit's residual variance.
        """
        a, b, c, y = (np.concatenate(col) for col in zip(*self._blocks))
        products = np.empty((10, a.size + 1))
        products[:, 0] = 0.0
        for i, (u, v) in enumerate(((a, a), (a, b), (a, c), (b, b), (b, c), (c, c), (a, y),
                                    (b, y), (c, y), (y, y))):
            np.multiply(u, v, out=products[i, 1:])
        return np.add.accumulate(products, axis=1)[:, -1].tolist()

    def pick(self, pick: int, shaft_speed: float, running: bool) -> bool:
        """Follow the shaft; at a new pick, learn from the one that ended; True if moved."""
        if self._pick is None or pick != self._pick:
            moved = False
            if self._pick is not None and running and not self._frozen:
                moved = self._learn()
            elif self._pick is not None:
                self.picks_frozen += 1
            self._pick = pick
            self._speed0 = shaft_speed
            self._speed_band = SPEED_TOLERANCE * abs(shaft_speed)  # (read every period)
            self._frozen = not running or shaft_speed <= 0.0
            self._clear_pick()
            return moved
        if not self._frozen and (not running or abs(shaft_speed - self._speed0)
                                 > self._speed_band):
            self._frozen = True
        return False

    def _learn(self) -> bool:
        self._end_window()  # the window in progress holds rows of the pick too
        if self._row_count < MIN_ROWS:
            self.picks_frozen += 1
            return False
        s = self._normal_equations()
        if not (s[0] > 0.0 and s[3] > 0.0 and s[5] > 0.0):
            self.picks_frozen += 1
            return False
        # Scaled to a unit diagonal (a correlation matrix), solved by Cramer's rule: plain
        # floats, a few µs at the pick boundary (numpy's cond and solve take ~50 µs here).
        d0, d1, d2 = math.sqrt(s[0]), math.sqrt(s[3]), math.sqrt(s[5])
        r01, r02, r12 = s[1] / (d0 * d1), s[2] / (d0 * d2), s[4] / (d1 * d2)
        y0, y1, y2 = s[6] / d0, s[7] / d1, s[8] / d2
        det = 1.0 + 2.0 * r01 * r02 * r12 - r01 * r01 - r02 * r02 - r12 * r12
        if det < MIN_DET:
            self.picks_frozen += 1
            return False
        a, b, c = r01, r02, r12
        x0 = (y0 * (1.0 - c * c) - a * (y1 - c * y2) + b * (c * y1 - y2)) / det
        x1 = ((y1 - c * y2) - y0 * (a - b * c) + b * (a * y2 - b * y1)) / det
        x2 = ((y2 - c * y1) - a * (a * y2 - b * y1) + y0 * (a * c - b)) / det
        # The trapezoid ∫θ dt holds K T²/12 of the J column (module docstring): add it back.
        K = x2 / d2
        fit = (x0 / d0 + K * self._T * self._T / 12.0, x1 / d1, K)
        self.last_fit = fit
        # The fit's covariance s² (XᵀX)⁻¹: s² the residual variance of the rows, the inverse
        # of the correlation matrix (its diagonal) over the scales.
        yy = s[9]
        n = self._row_count
        s2 = max(yy - (x0 * y0 + x1 * y1 + x2 * y2), 0.0) / (n - 3)
        var = (s2 * (1.0 - c * c) / det / s[0], s2 * (1.0 - b * b) / det / s[3],
               s2 * (1.0 - a * a) / det / s[5])
        self.last_fit_variance = var
        lam = self._params.learning_gain
        drift = self._params.learning_drift
        est, new_var = [], []
        for e, f, p, v, g in zip(self.estimate, fit, self.variance, var, self.given):
            # The Kalman gain of a parameter that drifts slowly (random walk), measured by the
            # fit; at most learning_gain (exact data: learning_gain, bit for bit). A fit
            # farther from the estimate than CHANGE standard deviations of their difference
            # says the loom changed: the estimate's variance is reset to that distance.
            d2 = (f - e) * (f - e)
            if d2 > CHANGE * CHANGE * (p + v):
                p = d2
                self.changes += 1
            gain = p / (p + v) if p + v > 0.0 else 1.0
            k = lam if gain > lam else gain
            est.append(e + k * (f - e))
            new_var.append((1.0 - k) ** 2 * p + k * k * v + (drift * g) ** 2)
        self.estimate = self.clamp(*est)
        self.variance = tuple(new_var)  # type: ignore[assignment]
        self.picks_learned += 1
        return True

    def _prior_variance(self) -> tuple[float, float, float]:
        """Variances of the given values' error: uniform over the bounds."""
        r = self._params.learning_range
        j0, c0, k0 = self.given
        c_max = max(2.0 * self._params.learning_max_damping_ratio * math.sqrt(k0 * j0), c0)
        return ((r * j0) ** 2 / 3.0, c_max**2 / 12.0, (r * k0) ** 2 / 3.0)

    def torque_variance(self, acceleration: float, velocity: float, position: float
                        ) -> float:
        """Return the variance [(N·m)²] of the torque the model in use gets wrong in a motion.

        ``δJ θ'' + δc θ' + δK θ`` with the estimate's errors independent, of the variances
        :attr:`variance`: what the model in use cannot explain, given what was learned.
        """
        vj, vc, vk = self.variance
        return (vj * acceleration * acceleration + vc * velocity * velocity
                + vk * position * position)

    def clamp(self, inertia: float, damping: float, stiffness: float
              ) -> tuple[float, float, float]:
        """Return (J, c, K) within the bounds.

        J and K within ``learning_range`` of the given values, c within
        ``[0, 2 ζ sqrt(K J)]`` (at least up to the given c).
        """
        r = self._params.learning_range
        j0, _, k0 = self.given
        J = min(max(inertia, j0 * (1.0 - r)), j0 * (1.0 + r))
        K = min(max(stiffness, k0 * (1.0 - r)), k0 * (1.0 + r))
        c_max = 2.0 * self._params.learning_max_damping_ratio * math.sqrt(K * J)
        c = min(max(damping, 0.0), max(c_max, self.given[1]))
        return J, c, K

    def summary(self) -> dict[str, str]:
        """Return the learning state as key/value text, for /diagnostics.

        The estimate in use is the controller's model, published with it.
        """
        fj, fc, fk = self.last_fit
        return {
            'learning last fit (J c K)': f'{fj:.6g} {fc:.6g} {fk:.6g}',
            'learning picks learned': str(self.picks_learned),
            'learning picks frozen': str(self.picks_frozen),
            'learning periods substituted': str(self.periods_substituted),
            'learning changes': str(self.changes),
            'learning sd (J c K)': ' '.join(f'{math.sqrt(v):.3g}' for v in self.variance),
        }
