"""The fast linear-solver path (factorization reuse) against the plain one."""

import numpy as np
import pytest
from mech_helpers import mixed_mesh, nonuniform_density

from mechanics.config import MechanicsConfig, NewtonConfig
from mechanics.solver import MechanicsSolver


def _pair(**newton):
    cfg = MechanicsConfig(
        thickness=1.0, newton=NewtonConfig(**{"rtol": 1e-10, "atol": 0.0, **newton})
    )
    mesh = mixed_mesh(8, 4)
    return MechanicsSolver(mesh, cfg, linear_solver="plain"), MechanicsSolver(mesh, cfg)


def test_reuse_matches_plain_over_a_sequence_of_loads_and_densities():
    plain, fast = _pair()
    rho = nonuniform_density(plain)
    u_p = u_f = None
    n_fact = n_iter = 0
    for k, load in enumerate((2.0, 2.5, 2.5, 6.0, 6.0, 10.0)):
        rho_k = rho * (1.0 + 0.02 * k)
        a = plain.solve(rho_k, load, -60.0, u0=u_p)
        b = fast.solve(rho_k, load, -60.0, u0=u_f)
        assert a.newton.converged and b.newton.converged, (a.newton.message, b.newton.message)
        assert a.newton.factorizations == 0
        u_p, u_f = a.u, b.u
        scale = np.abs(a.u).max()
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(fast.psi_nodal(b.u), plain.psi_nodal(a.u), rtol=1e-6, atol=1e-12)
        if k > 0:  # the first solve is full Newton
            n_fact += b.newton.factorizations
            n_iter += b.newton.iterations
    # the factorization is reused: far fewer factorizations than linear solves
    assert n_fact < n_iter / 2, (n_fact, n_iter)
    assert len(b.newton.residual_norms) == len(b.newton.increment_norms) + 1


def test_first_solve_is_full_newton_and_later_ones_reuse_the_factorization():
    _, fast = _pair()
    rho = nonuniform_density(fast)
    first = fast.solve(rho, 5.0, -60.0)
    assert first.newton.factorizations == first.newton.iterations
    again = fast.solve(rho * 1.001, 5.0, -60.0, u0=first.u)
    assert again.newton.converged
    assert again.newton.factorizations == 0


def test_stale_factorization_falls_back_to_newton():
    _, fast = _pair(max_iter=3, max_substeps=0)
    rho = nonuniform_density(fast)
    fast.solve(rho, 0.5, -60.0)  # factorization at a small load
    sol = fast.solve(rho, 10.0, 120.0)  # far away: chord with 3 iterations cannot make it
    ref = MechanicsSolver(fast.tmesh, fast.config, linear_solver="newton").solve(rho, 10.0, 120.0)
    assert sol.newton.converged == ref.newton.converged
    if ref.newton.converged:
        np.testing.assert_allclose(sol.u, ref.u, atol=1e-8 * np.abs(ref.u).max())


def test_factor_anchor_reselects_the_same_factorization_bit_for_bit():
    _, fast = _pair()
    rho = nonuniform_density(fast)
    base = fast.solve(rho, 5.0, -60.0)
    anchor = fast.factor_anchor()
    assert anchor["u"].shape == (fast.n_dofs,)
    first = fast.solve(rho * 1.05, 6.0, -60.0, u0=base.u)
    fast.set_factor_anchor(anchor)
    second = fast.solve(rho * 1.05, 6.0, -60.0, u0=base.u)
    assert np.array_equal(first.u, second.u)
    # a fresh solver given the anchor repeats it too (factorized at the anchor)
    _, other = _pair()
    other.set_factor_anchor(anchor)
    third = other.solve(rho * 1.05, 6.0, -60.0, u0=base.u)
    assert np.array_equal(first.u, third.u)


def test_bad_linear_solver_is_named():
    with pytest.raises(ValueError, match="linear_solver"):
        MechanicsSolver(mixed_mesh(2, 1), MechanicsConfig(), linear_solver="fast")
