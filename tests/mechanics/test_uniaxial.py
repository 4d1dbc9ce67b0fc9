"""Finite-strain uniaxial stress in a rectangle on rollers vs the semi-analytic solution."""

import numpy as np
import pytest
from scipy.optimize import brentq

from mechanics import shapes
from mechanics.config import MechanicsConfig, NeoHookeanBone, NewtonConfig, SaintVenantKirchhoff
from mechanics.solver import MechanicsSolver

LAM, MU = 300.0, 200.0
W, H, T = 4.0, 1.0, 2.0


def _nh_lateral(l1, hypothesis):
    """Lateral stretch l2 (and l3) with P22 = 0 (and P33 = 0) for axial stretch l1."""
    if hypothesis == "plane_strain":
        g = lambda l2: MU * l2**2 + LAM * np.log(l1 * l2) - MU  # noqa: E731
    else:  # l2 = l3 by symmetry
        g = lambda l2: MU * l2**2 + LAM * np.log(l1 * l2**2) - MU  # noqa: E731
    l2 = brentq(g, 0.3, 1.5, xtol=1e-15)
    l3 = 1.0 if hypothesis == "plane_strain" else l2
    return l2, l3


def _nh_P11(l1, l2, l3):
    J = l1 * l2 * l3
    return MU * l1 + (LAM * np.log(J) - MU) / l1


def _solver(hypothesis, material, region="bone"):
    tm = shapes.rectangle(W, H, 8, 3, region=region, load="right", fixed=None)
    cfg = MechanicsConfig(
        materials={region: material},
        hypothesis=hypothesis,
        thickness=T,
        supports={"left": "x", "bottom": "y"},
        newton=NewtonConfig(rtol=1e-12, atol=0.0, inc_rtol=1e-10),
    )
    return MechanicsSolver(tm, cfg)


def _stretches(s, u):
    X = s.basis.doflocs
    ux, uy = u[0::2], u[1::2]
    xs, ys = X[0, 0::2], X[1, 0::2]
    right = np.isclose(xs, W)
    top = np.isclose(ys, H)
    return 1.0 + ux[right].mean() / W, 1.0 + uy[top].mean() / H, ux, uy, xs, ys


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
@pytest.mark.parametrize("stretch", [1.05, 1.1, 1.2])
def test_neo_hookean_uniaxial_matches_semi_analytic(hypothesis, stretch):
    l2, l3 = _nh_lateral(stretch, hypothesis)
    force = _nh_P11(stretch, l2, l3) * H * T
    s = _solver(hypothesis, NeoHookeanBone(lam=LAM, mu=MU))
    sol = s.solve(None, force, 0.0)
    assert sol.newton.converged, sol.newton.message
    l1_fe, l2_fe, ux, uy, xs, ys = _stretches(s, sol.u)
    assert l1_fe == pytest.approx(stretch, rel=1e-10)
    assert l2_fe == pytest.approx(l2, rel=1e-10)
    # The field is homogeneous: u = (l1 - 1) x, (l2 - 1) y everywhere.
    assert np.allclose(ux, (stretch - 1) * xs, atol=1e-10)
    assert np.allclose(uy, (l2 - 1) * ys, atol=1e-10)
    out = s.outputs(sol.u)
    assert np.allclose(out["lambda3"], l3, rtol=1e-10)
    # Cauchy sigma_xx = P11 l1 / J, other components zero; von Mises = |sigma_xx| (ps).
    sxx = _nh_P11(stretch, l2, l3) * stretch / (stretch * l2 * l3)
    assert np.allclose(out["cauchy"][:, 0, 0], sxx, rtol=1e-9)
    assert np.allclose(out["cauchy"][:, 1, 1], 0.0, atol=1e-8 * sxx)
    if hypothesis == "plane_stress":
        assert np.allclose(out["von_mises"], sxx, rtol=1e-9)
    else:
        szz = (MU * 1.0 + (LAM * np.log(stretch * l2) - MU)) / (stretch * l2)
        assert np.allclose(out["cauchy"][:, 2, 2], szz, rtol=1e-9)
        vm = np.sqrt(0.5 * (sxx**2 + szz**2 + (sxx - szz) ** 2))
        assert np.allclose(out["von_mises"], vm, rtol=1e-9)


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
def test_svk_uniaxial_matches_semi_analytic(hypothesis):
    mat = SaintVenantKirchhoff(E=1000.0, nu=0.3)
    lam, mu = mat.lam, mat.mu
    l1 = 1.2
    E11 = 0.5 * (l1**2 - 1)
    if hypothesis == "plane_strain":
        E22 = -lam * E11 / (lam + 2 * mu)  # S22 = 0 with E33 = 0
        E33 = 0.0
    else:  # S22 = S33 = 0, E22 = E33
        E22 = -lam * E11 / (2 * lam + 2 * mu)
        E33 = E22
    S11 = lam * (E11 + E22 + E33) + 2 * mu * E11
    force = l1 * S11 * H * T
    s = _solver(hypothesis, mat, region="stem")
    sol = s.solve(None, force, 0.0)
    assert sol.newton.converged, sol.newton.message
    l1_fe, l2_fe, *_ = _stretches(s, sol.u)
    assert l1_fe == pytest.approx(l1, rel=1e-10)
    assert l2_fe == pytest.approx(np.sqrt(1 + 2 * E22), rel=1e-10)
    out = s.outputs(sol.u)
    assert np.allclose(out["lambda3"], np.sqrt(1 + 2 * E33), rtol=1e-10)
