"""The failure-based case measure: Hoffman's effective stress and its energy."""

import math

import numpy as np
import pytest

from mechanics.config import MechanicsConfig
from mechanics.errors import ConfigError
from mechanics.failure import (
    check_tension_ratio,
    failure_energy,
    hoffman_effective_stress,
    young_modulus,
)
from mechanics.geometry import GeometryConfig, load_geometry
from mechanics.loadset import CLASSIC_CASES, LoadSetSolver
from mechanics.solver import MechanicsSolver

LAM, MU = 9230.0, 6153.0


def _diag(*s):
    out = np.zeros((3, 3, 1))
    for i, v in enumerate(s):
        out[i, i, 0] = v
    return out


def test_effective_stress_matches_a_hand_computation():
    # diag(2, -1, 0), r = 1.5: I1 = 1, q = (9 + 1 + 4) / 2 = 7,
    # sigma_eff = (0.5 + sqrt(0.25 + 4 * 1.5 * 7)) / 2 = (0.5 + 6.5) / 2 = 3.5
    assert hoffman_effective_stress(_diag(2.0, -1.0, 0.0), 1.5)[0] == pytest.approx(3.5, 1e-14)
    # uniaxial compression s gives s, tension s gives r s, whatever r
    for r in (1.0, 1.5, 2.5):
        assert hoffman_effective_stress(_diag(-4.0, 0.0, 0.0), r)[0] == pytest.approx(4.0, 1e-14)
        assert hoffman_effective_stress(_diag(0.0, 4.0, 0.0), r)[0] == pytest.approx(4.0 * r, 1e-14)
    # pure shear tau: I1 = 0, q = 3 tau^2, sigma_eff = tau sqrt(3 r) (r = 1: von Mises)
    s = np.zeros((3, 3, 1))
    s[0, 1, 0] = s[1, 0, 0] = 2.0
    assert hoffman_effective_stress(s, 2.0)[0] == pytest.approx(2.0 * math.sqrt(6.0), 1e-14)


def test_failure_energy_of_plane_strain_stretch_matches_a_hand_computation():
    # F = diag(1 + e, 1), plane strain: J = 1 + e, P = mu F + (lam ln J - mu) F^-T, so
    # sigma_11 = (mu (J^2 - 1) + lam ln J) / J, sigma_22 = sigma_33 = lam ln J / J
    r = 1.5
    for e in (2e-3, -2e-3):
        F = np.zeros((2, 2, 1))
        F[0, 0, 0], F[1, 1, 0] = 1.0 + e, 1.0
        J = 1.0 + e
        s11 = (MU * (J * J - 1.0) + LAM * math.log(J)) / J
        s22 = LAM * math.log(J) / J
        i1, q = s11 + 2.0 * s22, (s11 - s22) ** 2
        se = 0.5 * ((r - 1.0) * i1 + math.sqrt((r - 1.0) ** 2 * i1 * i1 + 4.0 * r * q))
        E = MU * (3.0 * LAM + 2.0 * MU) / (LAM + MU)
        got = failure_energy(F, LAM, MU, "plane_strain", r)[0]
        assert got == pytest.approx(se * se / (2.0 * E), rel=1e-12)


def test_failure_energy_is_the_strain_energy_in_compression_and_r_squared_in_tension():
    # uniaxial stress in plane stress at small strain: the lateral stretch from sigma_22 = 0
    from scipy.optimize import brentq

    from mechanics.materials import neo_hookean

    E = float(young_modulus(LAM, MU))
    for e, factor in ((-1e-4, 1.0), (1e-4, 2.0**2)):

        def s22(f22, e=e):
            F = np.zeros((2, 2, 1))
            F[0, 0, 0], F[1, 1, 0] = 1.0 + e, f22
            return neo_hookean(F, LAM, MU, "plane_stress", tangent=False).P[1, 1, 0]

        F = np.zeros((2, 2, 1))
        F[0, 0, 0], F[1, 1, 0] = 1.0 + e, brentq(s22, 1.0 - 0.01, 1.0 + 0.01, xtol=1e-15)
        psi = neo_hookean(F, LAM, MU, "plane_stress", tangent=False).psi[0]
        assert psi == pytest.approx(0.5 * E * e * e, rel=1e-3)
        assert failure_energy(F, LAM, MU, "plane_stress", 2.0)[0] == pytest.approx(
            factor * psi, rel=1e-3
        )


def test_load_set_with_the_failure_measure_weights_each_case_failure_energy():
    tm = load_geometry(GeometryConfig(variant="hf", size="coarse", homogeneous=True))
    s = MechanicsSolver(tm, MechanicsConfig())
    cycles = [c.cycles for c in CLASSIC_CASES]
    forces = np.array([c.forces() for c in CLASSIC_CASES])
    ls = LoadSetSolver(s, cycles, measure="failure", tension_ratio=1.5)
    sol = ls.solve(None, forces)
    assert sol.converged
    ref = np.array([s.failure_psi_nodal(u, 1.5) for u in sol.u])
    np.testing.assert_allclose(sol.psi_cases, ref, rtol=1e-12, atol=0)
    np.testing.assert_allclose(sol.psi, ls.weights @ ref, rtol=1e-12, atol=0)
    # tension weighs more: where a case pulls, r = 1.5 gives more than r = 1 (up to r^2)
    r1 = np.array([s.failure_psi_nodal(u, 1.0) for u in sol.u])
    assert np.any(ref > 1.5 * r1) and np.any(ref < r1)
    with pytest.raises(ConfigError, match="measure = 'energy'"):
        ls.density_sensitivity(sol.u, None, np.ones(s.n_coupling))


def test_bad_failure_settings_are_refused_with_one_line():
    from mechanics.activities import LoadConfig, LoadCurveError

    assert LoadConfig(kind="daily").measure == "energy"
    assert LoadConfig(kind="daily", measure="failure", tension_ratio=2).tension_ratio == 2
    for bad in (0.5, float("nan"), 20.0, True, "1.5"):
        with pytest.raises(LoadCurveError, match=r"tension_ratio must be (in \[1, 10\]|a number)"):
            LoadConfig(kind="daily", measure="failure", tension_ratio=bad)
        with pytest.raises(ConfigError, match=r"tension_ratio must be"):
            check_tension_ratio(bad)
    with pytest.raises(LoadCurveError, match="measure must be one of"):
        LoadConfig(kind="daily", measure="tsai_wu")
