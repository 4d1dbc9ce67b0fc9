"""The fast linear-solver path (factorization reuse) against the plain one."""

import numpy as np
import pytest
from mech_helpers import mixed_mesh, nonuniform_density

from mechanics.config import MechanicsConfig, NewtonConfig
from mechanics.newton import cholmod_available
from mechanics.solver import MechanicsSolver

#: every test of this module runs with both factorization backends of the fast path
#: (CHOLMOD only where cvxopt is installed, as in CI through the ``test`` extra)
BACKENDS = ["superlu"] + (["cholmod"] if cholmod_available() else [])
_BACKEND = {"name": "auto"}


@pytest.fixture(autouse=True, params=BACKENDS)
def backend(request):
    _BACKEND["name"] = request.param
    yield request.param
    _BACKEND["name"] = "auto"


def _pair(**newton):
    newton = {"rtol": 1e-10, "atol": 0.0, "factorization": _BACKEND["name"], **newton}
    cfg = MechanicsConfig(thickness=1.0, newton=NewtonConfig(**newton))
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


def test_first_solve_factorizes_at_the_start_and_later_ones_reuse_the_factorization():
    plain, fast = _pair()
    rho = nonuniform_density(fast)
    first = fast.solve(rho, 5.0, -60.0)
    assert first.newton.converged
    # cold start: factorized at u0, then chord iterations (refactorized when slow)
    assert 1 <= first.newton.factorizations < first.newton.iterations
    ref = plain.solve(rho, 5.0, -60.0)
    np.testing.assert_allclose(first.u, ref.u, rtol=0, atol=1e-8 * np.abs(ref.u).max())
    newton = MechanicsSolver(fast.tmesh, fast.config, linear_solver="newton")
    full = newton.solve(rho, 5.0, -60.0)
    assert full.newton.factorizations == full.newton.iterations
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


def test_the_same_problem_from_its_accepted_solution_does_no_work():
    """A solve started at the accepted solution of the same inputs returns it (0 iterations).

    Any other input (load, density, initial guess) is solved; the plain path (the
    reference) always solves; the digest in the factor anchor restores the rule in
    another solver, and a bad digest is refused with a message naming it.
    """
    plain, fast = _pair()
    rho = nonuniform_density(fast)
    a = fast.solve(rho, 5.0, -60.0)
    n_fact = fast.factor_cache.factorizations
    again = fast.solve(rho, 5.0, -60.0, u0=a.u)
    assert again.newton.converged and again.newton.iterations == 0
    assert again.newton.message.startswith("initial guess is the accepted solution")
    assert np.array_equal(again.u, a.u) and again.u is not a.u
    assert fast.factor_cache.factorizations == n_fact
    assert not fast.solve(rho, 5.5, -60.0, u0=a.u).newton.message.startswith("initial guess")
    b = fast.solve(rho * 1.01, 5.0, -60.0, u0=a.u)
    assert b.newton.iterations >= 1
    assert fast.solve(rho * 1.01, 5.0, -60.0, u0=b.u).newton.iterations == 0
    anchor = fast.factor_anchor()
    assert anchor["accepted"].shape == (20,) and anchor["accepted"].dtype == np.uint8
    p = plain.solve(rho, 5.0, -60.0)
    assert not plain.solve(rho, 5.0, -60.0, u0=p.u).newton.message.startswith("initial guess")
    # a fresh solver given the anchor (a restored state) knows the accepted problem
    _, other = _pair()
    other.set_factor_anchor(anchor)
    hit = other.solve(rho * 1.01, 5.0, -60.0, u0=b.u)
    assert hit.newton.iterations == 0 and np.array_equal(hit.u, b.u)
    other.set_factor_anchor({**anchor, "accepted": np.zeros(0)})
    assert other.solve(rho * 1.01, 5.0, -60.0, u0=b.u).newton.message.startswith("converged")
    with pytest.raises(ValueError, match="accepted"):
        other.set_factor_anchor({**anchor, "accepted": np.arange(5)})


def test_bad_linear_solver_is_named():
    with pytest.raises(ValueError, match="linear_solver"):
        MechanicsSolver(mixed_mesh(2, 1), MechanicsConfig(), linear_solver="fast")


def test_anderson_and_plain_chord_reach_the_same_solution():
    plain, fast = _pair()
    _, chord = _pair()
    chord.factor_cache.anderson = 0
    rho = nonuniform_density(fast)
    u_f = u_c = None
    acc_iters = chord_iters = 0
    for k, load in enumerate((3.0, 3.0, 3.0, 6.0)):
        rho_k = rho * (1.0 + 0.1 * k) ** ((-1) ** k)  # density up and down by ~10-30 %
        a = plain.solve(rho_k, load, -60.0)
        b = fast.solve(rho_k, load, -60.0, u0=u_f)
        c = chord.solve(rho_k, load, -60.0, u0=u_c)
        assert b.newton.converged and c.newton.converged
        u_f, u_c = b.u, c.u
        scale = np.abs(a.u).max()
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-8 * scale)
        np.testing.assert_allclose(c.u, a.u, rtol=0, atol=1e-8 * scale)
        if k:
            acc_iters += b.newton.iterations + 5 * b.newton.factorizations
            chord_iters += c.newton.iterations + 5 * c.newton.factorizations
    # acceleration does not cost more (a factorization counted as 5 chord iterations)
    assert acc_iters <= chord_iters, (acc_iters, chord_iters)


def test_density_cache_follows_the_density_values():
    """The cached density factor is keyed on the values: a stale cache would fail this."""
    _, fast = _pair()
    rho = nonuniform_density(fast)
    u = fast.solve(rho, 5.0, -60.0).u
    r1 = fast.residual(u, rho, 5.0, -60.0)
    rho2 = rho.copy()
    rho2[: rho2.size // 2] *= 1.3
    r2 = fast.residual(u, rho2, 5.0, -60.0)
    # the same array object modified in place must not reuse the cached factor
    rho_inplace = rho.copy()
    fast.residual(u, rho_inplace, 5.0, -60.0)
    rho_inplace[: rho_inplace.size // 2] *= 1.3
    r3 = fast.residual(u, rho_inplace, 5.0, -60.0)
    fresh = MechanicsSolver(fast.tmesh, fast.config)
    np.testing.assert_array_equal(r2, fresh.residual(u, rho2, 5.0, -60.0))
    np.testing.assert_array_equal(r3, r2)
    assert np.abs(r2 - r1).max() > 1e-3 * np.abs(r1).max()
    # and the solve sees the new density (the solution moves)
    u2 = fast.solve(rho2, 5.0, -60.0, u0=u).u
    u2_fresh = fresh.solve(rho2, 5.0, -60.0, u0=u).u
    np.testing.assert_allclose(u2, u2_fresh, rtol=0, atol=1e-8 * np.abs(u2).max())


def test_residual_kernel_matches_the_material_law():
    """The fast residual kernel (no tangent) gives the stress of ``neo_hookean``/SVK."""
    from mechanics.materials import neo_hookean

    for hyp in ("plane_stress", "plane_strain"):
        s = MechanicsSolver(mixed_mesh(8, 4), MechanicsConfig(thickness=1.0, hypothesis=hyp))
        rho = nonuniform_density(s)
        u = s.solve(rho, 8.0, -60.0).u
        P_fast, _ = s._stress(u, rho, False)
        P_ref, A = s._stress(u, rho, True)  # the tangent path evaluates the full laws
        np.testing.assert_allclose(P_fast, P_ref, rtol=1e-12, atol=1e-12 * np.abs(P_ref).max())
        be = s.bone_elements
        F = s._grad(u)[:, :, be]
        psi_ref = neo_hookean(F, s._lam_bone, s._mu_bone, hyp, tangent=False).psi
        # psi = lam/2 ln J^2 + mu/2 (I1 - 3 - 2 ln J) cancels at small strain: the two
        # evaluations (ln J2 + ln l3 against ln(J2 l3)) agree to round-off of its terms
        np.testing.assert_allclose(
            s.psi_quadrature(u), psi_ref, rtol=1e-8, atol=1e-9 * np.abs(psi_ref).max()
        )


def test_forcing_stops_at_a_fraction_of_the_initial_residual_and_tightens():
    """Inexact solves (NewtonConfig.forcing): error ~ forcing x the change; plain-accurate at 0."""
    plain, _ = _pair()
    mesh = plain.tmesh
    inexact = MechanicsSolver(
        mesh,
        MechanicsConfig(thickness=1.0, newton=NewtonConfig(rtol=1e-10, atol=0.0, forcing=1e-2)),
    )
    rho = nonuniform_density(plain)
    first = inexact.solve(rho, 5.0, -60.0)
    u = first.u
    # the first solve (no kept factorization) is exact: the forcing stop is for warm solves
    assert first.newton.message.startswith("converged in")
    ref = plain.solve(rho, 5.0, -60.0).u
    np.testing.assert_allclose(u, ref, rtol=0, atol=1e-8 * np.abs(ref).max())
    # a sequence of shrinking density changes, as in a converging coupling loop
    for k, step in enumerate((0.1, 0.01, 1e-3, 1e-4)):
        rho_k = rho * (1.0 + step * (-1) ** k)
        u_prev = u
        b = inexact.solve(rho_k, 5.0, -60.0, u0=u_prev)
        a = plain.solve(rho_k, 5.0, -60.0)
        res = b.newton.residual_norms
        assert b.newton.converged and res[-1] <= 1e-2 * res[0]
        change = np.abs(a.u - u_prev).max()
        # the error is a small fraction of this solve's change of the solution
        assert np.abs(b.u - a.u).max() <= 0.05 * change, (k, np.abs(b.u - a.u).max(), change)
        u = b.u
    with pytest.raises(ValueError, match="forcing"):
        NewtonConfig(forcing=1.0)


def test_max_chord_trades_factorizations_for_chord_iterations():
    plain, _ = _pair()
    rho = nonuniform_density(plain)
    counts = {}
    for mc in (0.0, 50.0):
        _, s = _pair()
        s.factor_cache.max_chord = mc
        u = s.solve(rho, 5.0, -60.0).u
        n_f = n_i = 0
        for k in range(4):
            rho_k = rho * (1.0 + 0.25 * (k + 1))
            sol = s.solve(rho_k, 5.0, -60.0, u0=u)
            ref = plain.solve(rho_k, 5.0, -60.0)
            np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-8 * np.abs(ref.u).max())
            u = sol.u
            n_f += sol.newton.factorizations
            n_i += sol.newton.iterations
        counts[mc] = (n_f, n_i)
    assert counts[50.0][0] < counts[0.0][0], counts
