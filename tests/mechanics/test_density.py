"""Density weighting: uniform s * rho* scales displacements as s^-n and psi as s^-2n."""

import numpy as np
import pytest
from mech_helpers import mixed_mesh

from mechanics.config import MechanicsConfig, NeoHookeanBone, NewtonConfig
from mechanics.solver import MechanicsSolver


@pytest.mark.parametrize("n", [2.0, 3.0])
@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
def test_uniform_density_scaling(n, hypothesis):
    tm = mixed_mesh(6, 3).relabel({"cortical": "bone", "spongy": "bone", "stem": "bone"})
    mat = NeoHookeanBone(lam=9230.0, mu=6153.0, n=n, rho_ref=800.0)
    s = MechanicsSolver(
        tm,
        MechanicsConfig(
            materials={"bone": mat},
            hypothesis=hypothesis,
            thickness=1.0,
            newton=NewtonConfig(rtol=1e-10, atol=0.0),
        ),
    )
    load = 1e-3  # strains ~ 1e-7: linear regime
    ref = s.solve(np.full(s.n_coupling, 800.0), load)
    psi_ref = s.psi_nodal(ref.u)
    for scale in (0.5, 1.7):
        sol = s.solve(np.full(s.n_coupling, scale * 800.0), load)
        assert sol.newton.converged
        expected = ref.u * scale**-n
        assert np.linalg.norm(sol.u - expected) < 1e-5 * np.linalg.norm(expected)
        psi = s.psi_nodal(sol.u)
        assert np.allclose(psi, psi_ref * scale ** (-2 * n), rtol=1e-4)
        assert np.all(psi > 0)


def test_implant_ignores_density():
    s = MechanicsSolver(mixed_mesh(), MechanicsConfig(thickness=1.0))
    u = np.zeros(s.n_dofs)
    u[0::2] = 0.01 * s.basis.doflocs[0, 0::2]
    stem = np.setdiff1d(np.arange(s.tmesh.n_elements), s.bone_elements)
    stem_only = np.setdiff1d(np.unique(s.edofs[:, stem]), np.unique(s.edofs[:, s.bone_elements]))
    r1 = s.internal_force(u, np.full(s.n_coupling, 800.0))
    r2 = s.internal_force(u, np.full(s.n_coupling, 300.0))
    assert np.allclose(r1[stem_only], r2[stem_only], rtol=1e-14)
    assert not np.allclose(r1, r2)
