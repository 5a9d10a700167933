"""The closed-loop pick map on the numpy batch is PickMap's, bit for bit, and so are its orbits.

The batch (:class:`beatup_control.batch.BatchPickMap`) re-arms N looms at the section with the
state ``(θ, θ', θ̂⁻, θ̂'⁻, I, v)`` and the join hint and steps them with the batch mode's loop;
:class:`beatup_control.stability.PickMap` does the same with one loom's own objects. The two
do the same arithmetic in the same order, so they agree to the last bit (compared with
``==``, not a tolerance); PickMap is the offline loop (tests/test_stability.py).
"""

import numpy as np
import pytest

from beatup_control.batch import BatchPickMap
from beatup_control.offline import run
from beatup_control.params import LearningParams
from beatup_control.stability import (
    STATE_SCALES,
    PickMap,
    closed_loop_batch_orbits,
    find_orbit,
)
from beatup_sim.model import BeaterParams, ShaftParams

#: (beater, periods a pick): the default at 300 ppm, undamped (c = 0), the far end of the
#: envelope (87 periods: 689.7 ppm), a slow loom with another fell and stiffness, one with
#: more damping, and 400 ppm undamped (whose re-planned reference crosses a Ruckig phase
#: boundary where absolute and relative time round apart: the piece table must follow Ruckig).
CELLS = [(BeaterParams(), 200), (BeaterParams(damping=0.0), 200), (BeaterParams(), 87),
         (BeaterParams(damping=0.0), 87), (BeaterParams(damping=0.0), 150),
         (BeaterParams(fell_position=0.25, shaft_stiffness=20.0), 400),
         (BeaterParams(damping=0.1), 120)]
SCALES = np.array(STATE_SCALES['closed_loop'])


def _same_pick(p, r, i):
    """Assert that loom ``i`` of the batch run ``r`` is the PickMap pick ``p``, bit for bit."""
    np.testing.assert_array_equal(r.state[i], p.state)
    assert r.hints[i] == p.hint
    assert r.impacts[i] == p.impacts
    assert bool(r.clean[i]) == p.clean
    assert r.peak_theta[i] == p.peak_theta


def test_the_batch_closed_loop_map_is_the_pick_map():
    """Six picks of each cell, from rest and from a state off the orbit, all cells at once."""
    beaters, periods = [b for b, _ in CELLS], [m for _, m in CELLS]
    bm = BatchPickMap(beaters * 2, periods * 2)
    bm.GROUP = 3  # the 12 looms stepped as 4 batches by speed, merged back in loom order
    maps = [PickMap(b, periods=m) for b, m in CELLS]
    rng = np.random.default_rng(1)
    z0 = [pm.zero_state() for pm in maps]
    z0 += [z + 0.05 * SCALES * rng.standard_normal(6) for z in z0]
    z, hints = np.array(z0), [(0.0, 0.0)] * len(z0)
    zs, hs = [np.array(x) for x in z0], list(hints)
    impacts = 0
    for _ in range(6):
        r = bm(z, hints)
        for i in range(len(z0)):
            p = maps[i % len(CELLS)](zs[i], hs[i])
            _same_pick(p, r, i)
            zs[i], hs[i] = p.state, p.hint
            impacts += len(p.impacts)
        z, hints = r.state, r.hints
    assert impacts >= 6 * len(z0)  # every pick beats up: the impact path was compared too


def test_iterating_the_batch_map_is_the_offline_run():
    """From rest, the batch map pick by pick is offline.run at the sections.

    Not bit for bit: the map restarts its clock at 0 every pick, the offline run's clock runs
    on, so the same instants are other floats (the reference, the crossing search) and the
    rounding differs, by about 1e-14 rad after five picks; 1e-10 as for PickMap.
    """
    r = run(shaft=ShaftParams(picks_per_minute=300.0), picks=5,
            learning=LearningParams(learning=False))
    bm = BatchPickMap([BeaterParams()], [200])
    z, hints = np.array([PickMap().zero_state()]), [(0.0, 0.0)]
    for n in range(1, 6):
        out = bm(z, hints)
        z, hints = out.state, out.hints
        np.testing.assert_allclose(z[0, :2], [r.theta[200 * n], r.omega[200 * n]], rtol=0,
                                   atol=1e-10)
        assert len(out.impacts[0]) == sum(1 for x in r.impacts
                                          if 200 * (n - 1) <= 1000 * x.time < 200 * n)


@pytest.mark.parametrize('component', range(6))
def test_a_wrong_state_component_changes_the_map(component):
    """Each component of the state enters the map: one moved by 1e-3 of its scale moves F.

    So the bit-for-bit agreement above would fail if the batch armed any component wrongly
    (e.g. the prior reset to the measurement, as a run from rest does, or the delay state
    left out of the torque being applied).
    """
    pm = PickMap(periods=200)
    orbit = find_orbit(pm)
    wrong = orbit.state.copy()
    wrong[component] += 1e-3 * SCALES[component]
    bm = BatchPickMap([BeaterParams()] * 2, [200] * 2)
    r = bm(np.array([orbit.state, wrong]), [orbit.hint] * 2)
    _same_pick(pm(orbit.state, orbit.hint), r, 0)
    _same_pick(pm(wrong, orbit.hint), r, 1)
    # the smallest effect, of the delay state v, is 1.6e-7 N*m in the integral
    assert np.max(np.abs(r.state[1] - r.state[0])) > 1e-8


def test_batch_newton_finds_the_orbits_of_find_orbit():
    """All cells at once: the same orbit, Jacobian, multipliers and hint as cell by cell."""
    got = closed_loop_batch_orbits([b for b, _ in CELLS], [m for _, m in CELLS])
    for i, (b, m) in enumerate(CELLS):
        orbit = find_orbit(PickMap(b, periods=m), transient=4)
        np.testing.assert_array_equal(got['state'][i], orbit.state)
        np.testing.assert_array_equal(got['jacobian'][i], orbit.jacobian)
        np.testing.assert_array_equal(got['multipliers'][i], orbit.multipliers)
        assert got['spectral_radius'][i] == orbit.spectral_radius
        assert tuple(got['hint'][i]) == orbit.hint
        assert got['iterations'][i] == orbit.iterations
        assert got['residual'][i] == orbit.residual
        assert got['impact_velocity'][i] == orbit.impact_velocity
        assert got['impacts'][i] == len(orbit.pick.impacts)
    rho = got['spectral_radius']
    assert np.all(rho < 1.0)  # every cell has a stable orbit
    assert rho[2] > 2.5 * rho[0]  # the far speed is the least damped (0.46 against 0.15)


def test_a_cell_without_an_orbit_is_nan():
    """Newton that cannot converge in its iterations leaves the cell NaN (not a radius)."""
    got = closed_loop_batch_orbits([BeaterParams()] * 2, [200, 87], transient=0, max_iter=1)
    assert np.all(np.isnan(got['spectral_radius']))
    assert np.all(np.isnan(got['state']))
