"""The hand-written assembly equals scikit-fem's for linear elasticity."""

import numpy as np
import pytest
from skfem.models.elasticity import linear_elasticity

from mechanics import shapes
from mechanics.config import MechanicsConfig, NeoHookeanBone, SaintVenantKirchhoff
from mechanics.solver import MechanicsSolver


@pytest.mark.parametrize("hypothesis", ["plane_strain", "plane_stress"])
def test_tangent_at_zero_equals_skfem_linear_elasticity(hypothesis):
    tm = shapes.perturbed(shapes.rectangle(3.0, 2.0, 6, 4), 0.2, seed=1)
    lam, mu, t = 100.0, 50.0, 2.5
    cfg = MechanicsConfig(
        materials={"bone": NeoHookeanBone(lam=lam, mu=mu)}, hypothesis=hypothesis, thickness=t
    )
    s = MechanicsSolver(tm, cfg)
    K = s.tangent(np.zeros(s.n_dofs))
    lam_eff = lam if hypothesis == "plane_strain" else 2 * lam * mu / (lam + 2 * mu)
    K_ref = linear_elasticity(lam_eff, mu).assemble(s.basis) * t
    assert abs(K - K_ref).max() <= 1e-13 * abs(K_ref).max()


def test_svk_tangent_at_zero_equals_skfem_linear_elasticity():
    mat = SaintVenantKirchhoff(E=1000.0, nu=0.3)
    tm = shapes.rectangle(2.0, 1.0, 4, 2, region="stem")
    s = MechanicsSolver(
        tm, MechanicsConfig(materials={"stem": mat}, hypothesis="plane_strain", thickness=1.0)
    )
    K = s.tangent(np.zeros(s.n_dofs))
    K_ref = linear_elasticity(mat.lam, mat.mu).assemble(s.basis)
    assert abs(K - K_ref).max() <= 1e-13 * abs(K_ref).max()


def test_uniform_load_spreads_total_force():
    tm = shapes.rectangle(2.0, 1.0, 4, 3)
    s = MechanicsSolver(tm, MechanicsConfig(thickness=3.0))
    f = s.external_force(250.0, -90.0)
    assert f[0::2].sum() == pytest.approx(0.0, abs=1e-10)
    assert f[1::2].sum() == pytest.approx(-250.0, rel=1e-12)
    f = s.external_force(100.0, 30.0)
    assert f[0::2].sum() == pytest.approx(100.0 * np.cos(np.pi / 6), rel=1e-12)
    assert f[1::2].sum() == pytest.approx(50.0, rel=1e-12)
