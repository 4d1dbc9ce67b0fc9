"""Patch test: a homogeneous finite deformation is reproduced to sqrt(machine eps)."""

import numpy as np
import pytest

from mechanics import shapes
from mechanics.config import MechanicsConfig, NeoHookeanBone, NewtonConfig, SaintVenantKirchhoff
from mechanics.mesh import TaggedMesh
from mechanics.solver import MechanicsSolver

F_HOM = np.array([[1.15, 0.12], [-0.05, 0.9]])


def _patch_mesh(region):
    tm = shapes.perturbed(shapes.rectangle(1.0, 1.0, 5, 5, region=region), 0.25, seed=3)
    return TaggedMesh(
        mesh=tm.mesh,
        regions=tm.regions,
        boundaries={"all": tm.mesh.boundary_facets()},
    )


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
@pytest.mark.parametrize(
    ("region", "material"),
    [("bone", NeoHookeanBone(lam=120.0, mu=80.0)), ("stem", SaintVenantKirchhoff(E=200.0, nu=0.3))],
)
def test_homogeneous_deformation_reproduced(hypothesis, region, material):
    tm = _patch_mesh(region)
    cfg = MechanicsConfig(
        materials={region: material},
        hypothesis=hypothesis,
        thickness=2.0,
        supports={"all": "xy"},
        newton=NewtonConfig(rtol=1e-13, atol=0.0, inc_rtol=1e-12),
    )
    s = MechanicsSolver(tm, cfg)
    X = s.basis.doflocs  # (2, n_dofs): location of each dof
    u_exact = np.einsum("ij,jn->in", F_HOM - np.eye(2), X)
    comp = np.arange(s.n_dofs) % 2
    u_exact = u_exact[comp, np.arange(s.n_dofs)]
    rho = None if region == "stem" else np.full(s.n_coupling, 800.0)
    sol = s.solve_with_force(rho, np.zeros(s.n_dofs), u_fixed=u_exact)
    assert sol.newton.converged, sol.newton.message
    err = np.abs(sol.u - u_exact).max() / np.abs(u_exact).max()
    assert err < np.sqrt(np.finfo(float).eps)
    # Interior residual of the exact field vanishes, and the stress is uniform.
    r = s.internal_force(u_exact, rho)
    assert np.abs(r[s.free_dofs]).max() < 1e-10 * np.abs(r).max()
    out = s.outputs(sol.u, rho)
    sig = out["cauchy"]
    assert np.ptp(sig, axis=0).max() < 1e-8 * np.abs(sig).max()
