"""Tangent, d residual / d rho and d psi / d u against central finite differences."""

import numpy as np
import pytest
from mech_helpers import mixed_solver, nonuniform_density, smooth_displacement


def _fd(f, x, v, h):
    return (f(x + h * v) - f(x - h * v)) / (2 * h)


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
def test_tangent_matches_central_differences(hypothesis):
    s = mixed_solver(hypothesis)
    rho = nonuniform_density(s)
    u = smooth_displacement(s, amp=0.04)
    K = s.tangent(u, rho)
    rng = np.random.default_rng(1)
    # Separate checks on bone and implant dofs, plus the full field.
    bone_dofs = np.unique(s.edofs[:, s.bone_elements])
    stem_el = np.setdiff1d(np.arange(s.tmesh.n_elements), s.bone_elements)
    stem_dofs = np.setdiff1d(np.unique(s.edofs[:, stem_el]), bone_dofs)
    for dofs in (bone_dofs, stem_dofs, np.arange(s.n_dofs)):
        v = np.zeros(s.n_dofs)
        v[dofs] = rng.standard_normal(dofs.size)
        v *= np.abs(u).max() / np.abs(v).max()
        fd = _fd(lambda x: s.internal_force(x, rho), u, v, 1e-5)
        kv = K @ v
        assert np.linalg.norm(kv - fd) < 1e-6 * np.linalg.norm(kv)


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
def test_dresidual_drho_matches_central_differences(hypothesis):
    s = mixed_solver(hypothesis)
    rho = nonuniform_density(s)
    u = smooth_displacement(s, amp=0.04)
    D = s.dresidual_drho(u, rho)
    assert D.shape == (s.n_dofs, s.n_coupling)
    v = np.random.default_rng(2).uniform(-1, 1, s.n_coupling) * 100.0
    fd = _fd(lambda r: s.residual(u, r, 10.0, -90.0), rho, v, 1e-3)
    dv = D @ v
    assert np.linalg.norm(dv - fd) < 1e-6 * np.linalg.norm(dv)


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
def test_dpsi_du_matches_central_differences(hypothesis):
    s = mixed_solver(hypothesis)
    u = smooth_displacement(s, amp=0.04)
    D = s.dpsi_du(u)
    assert D.shape == (s.n_coupling, s.n_dofs)
    v = smooth_displacement(s, amp=0.04, seed=5)
    fd = _fd(s.psi_nodal, u, v, 1e-5)
    dv = D @ v
    assert np.linalg.norm(dv - fd) < 1e-6 * np.linalg.norm(dv)


def test_psi_nodal_is_lumped_p1_projection():
    s = mixed_solver()
    u = smooth_displacement(s, amp=0.04)
    psi_q = s.psi_quadrature(u)
    psi = s.psi_nodal(u)
    assert np.all(psi > 0)
    # sum_i w_i psi_i = int_bone psi dA (the projection conserves the integral)
    dxb = s.dx[s.bone_elements]
    assert np.dot(s.p1.weights, psi) == pytest.approx((psi_q * dxb).sum(), rel=1e-12)
    # A uniform field projects exactly.
    assert np.allclose(s.p1.project(np.full_like(psi_q, 3.0)), 3.0)


def test_zone_node_weights_integrate_zone_area():
    s = mixed_solver()
    for z, el in s.tmesh.zones.items():
        area = s.dx[el].sum()
        assert s.zone_node_weights[z].sum() == pytest.approx(area, rel=1e-12)
        assert np.all(s.zone_node_weights[z] >= 0)


def test_density_interpolation_is_exact_for_linear_fields():
    s = mixed_solver()
    x, y = s.mesh.p[:, s.coupling_nodes]
    rho = 700.0 + 30.0 * x - 55.0 * y
    xq = s.sbasis.global_coordinates()  # (2, E, Q)
    be = s.bone_elements
    expected = 700.0 + 30.0 * xq[0][be] - 55.0 * xq[1][be]
    assert np.allclose(s.p1.to_quadrature(rho), expected, rtol=1e-13)
