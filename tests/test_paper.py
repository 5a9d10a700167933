import numpy as np
import pytest

from beatup_sim import paper
from beatup_sim.tools.paper_cli import main, table1


def test_table1_matches_the_paper():
    computed = paper.velocity_law(np.array(paper.TABLE1_TAU))
    printed = np.array(paper.TABLE1_VELOCITY, dtype=float)
    # The paper prints g(0.8) = 1 + 1.92 + 1.024 + 1.6384 = 5.5824 as 5.5825 (its rounding);
    # that one entry is held to the paper's last digit, every other one to 1e-12.
    at_08 = paper.TABLE1_TAU.index(0.8)
    assert computed[at_08] == pytest.approx(5.5824, abs=1e-12)
    assert abs(computed[at_08] - printed[at_08]) <= 1e-4 + 1e-12
    others = np.arange(11) != at_08
    np.testing.assert_allclose(computed[others], printed[others], rtol=0, atol=1e-12)


def test_eq10_is_minus_20J_over_3beta_times_eq13():
    tau = np.linspace(0, 1, 11)
    np.testing.assert_allclose(paper.impulse(tau, beta=0.35, inertia=0.015),
                               -20 * 0.015 / (3 * 0.35) * paper.velocity_law(tau), rtol=1e-15)


def test_eq8_plus_eq9_do_not_sum_to_eq10():
    # Documented in docs/model.md: J (V_Re + V_Ri) = 20J/(3 beta) (-1 + 3 tau^2 + 8 tau^3).
    tau = np.linspace(0, 1, 11)
    beta, inertia = 0.35, 0.015
    summed = paper.impulse_from_velocities(tau, beta, inertia)
    np.testing.assert_allclose(summed, 20 * inertia / (3 * beta) * (-1 + 3 * tau**2 + 8 * tau**3),
                               rtol=1e-12, atol=1e-15)
    assert not np.allclose(summed, paper.impulse(tau, beta, inertia))


def test_eq8_eq9_values():
    assert paper.return_velocity(0.0, 2.0) == pytest.approx(-20 / 2 / 3)
    assert paper.rise_velocity(1.0, 2.0) == pytest.approx(20 / 6 * 10)


def test_phi():
    assert paper.phi(0.35, 0.15, 0.30) == pytest.approx(-0.15 * 0.35 / (0.15**2 * 0.30))


def test_cli_prints_table_and_plots(tmp_path, capsys):
    out = tmp_path / 'fig3.png'
    assert main(['--plot', str(out)]) == 0
    text = capsys.readouterr().out
    assert text.startswith(table1())
    rows = table1().splitlines()
    assert rows[1].split()[2:] == ['0', '0.1', '0.2', '0.3', '0.4', '0.5', '0.6', '0.7', '0.8',
                                   '0.9', '1']
    assert rows[2].split()[1:] == ['1', '1.0324', '1.1424', '1.3564', '1.7104', '2.25',
                                   '3.0304', '4.1164', '5.5824', '7.5124', '10']
    assert out.read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
