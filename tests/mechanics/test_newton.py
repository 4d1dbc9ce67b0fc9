"""Newton: quadratic convergence, load substepping, failure reported in the result."""

import dataclasses

import numpy as np
import pytest
from mech_helpers import mixed_mesh, nonuniform_density

from mechanics.config import MechanicsConfig, NewtonConfig
from mechanics.errors import NewtonConvergenceError
from mechanics.newton import NewtonResult
from mechanics.solver import MechanicsSolver


def _solver(**newton):
    cfg = MechanicsConfig(
        thickness=1.0,
        newton=NewtonConfig(**{"rtol": 1e-10, "atol": 0.0, "inc_rtol": 1e-9, **newton}),
    )
    return MechanicsSolver(mixed_mesh(8, 4), cfg)


@pytest.mark.parametrize("hypothesis", ["plane_stress", "plane_strain"])
def test_newton_converges_quadratically(hypothesis):
    s = MechanicsSolver(
        mixed_mesh(8, 4),
        MechanicsConfig(
            hypothesis=hypothesis,
            thickness=1.0,
            newton=NewtonConfig(rtol=1e-10, atol=0.0, inc_rtol=1e-10, max_substeps=0),
        ),
        linear_solver="newton",  # full Newton (the default "reuse" does chord iterations)
    )
    rho = nonuniform_density(s)
    sol = s.solve(rho, 10.0, -60.0)  # bending of the cantilever, strains of several %
    res = np.array(sol.newton.residual_norms)
    assert sol.newton.converged, sol.newton.message
    assert sol.newton.substeps == 1
    # Orders from the iterates above the round-off floor.
    r = res[res > 1e-10 * res[0]]
    assert r.size >= 4, res
    orders = np.log(r[2:] / r[1:-1]) / np.log(r[1:-1] / r[:-2])
    assert orders[-1] > 1.8, (res, orders)


def test_substepping_rescues_a_large_load():
    s = _solver(max_iter=6)
    sol = s.solve(None, 200.0, -90.0)  # too large for 6 iterations from zero
    assert sol.newton.converged, sol.newton.message
    assert sol.newton.substeps > 1
    ref = _solver(max_iter=40, max_substeps=0).solve(None, 200.0, -90.0)
    if ref.newton.converged:
        assert np.allclose(sol.u, ref.u, atol=1e-7 * np.abs(ref.u).max())


def test_failure_is_reported_not_raised():
    s = _solver(max_iter=1, max_substeps=0)
    sol = s.solve(None, 50.0, -90.0)
    assert isinstance(sol.newton, NewtonResult)
    assert not sol.newton.converged
    assert "no convergence" in sol.newton.message
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.newton.converged = True  # type: ignore[misc]
    with pytest.raises(NewtonConvergenceError, match="Newton failed"):
        s.solve(None, 50.0, -90.0, raise_on_failure=True)


def test_inverting_load_fails_cleanly():
    s = _solver(max_substeps=2, max_iter=8)
    sol = s.solve(None, 1e9, -90.0)
    assert not sol.newton.converged
    assert sol.newton.load_fraction < 1.0


def test_zero_load_gives_zero_displacement():
    s = _solver()
    sol = s.solve(None, 0.0)
    assert sol.newton.converged and sol.newton.iterations == 0
    assert np.all(sol.u == 0.0)


def test_warm_start_converges_in_fewer_iterations():
    s = _solver()
    a = s.solve(None, 30.0, -90.0)
    b = s.solve(None, 31.0, -90.0, u0=a.u)
    c = s.solve(None, 31.0, -90.0)
    assert b.newton.converged and c.newton.converged
    assert b.newton.iterations < c.newton.iterations
    assert np.allclose(b.u, c.u, atol=1e-8 * np.abs(c.u).max())


def test_a_cycling_chord_run_is_given_up_for_full_newton_at_once():
    """r(u) = sin u + u/20 from u0 = 1.6: the Newton step and the accelerated chord step
    both raise the residual, so the chord run goes back to its best iterate, u0, where it
    already factorized: it would repeat itself until max_iter (a paper-size coupling step
    once spent 25 iterations and 16 factorizations so). The run stops at the repeat, one
    factorization made (newton_solve then goes on with full Newton from the start).
    This is with ``restart_growth = 1`` (every growing residual sends the run back to its
    best iterate); with the default the accelerated step (2.4 times the residual) is kept
    and the run converges from there, in at most 3 factorizations."""
    import scipy.sparse as sp

    from mechanics import newton
    from mechanics.newton import FactorCache

    def evaluate(u, s):
        return np.sin(u) + 0.05 * u, sp.csr_matrix(np.diag(np.cos(u) + 0.05))

    def residual(u, s):
        return np.sin(u) + 0.05 * u

    cache = FactorCache(backend="superlu", restart_growth=1.0)
    free = np.array([0])
    cfg = NewtonConfig(max_substeps=0)
    u, ok, res, _, msg = newton._newton_run(
        evaluate, np.array([1.6]), 1.0, free, 1.0, cfg, 1.0, cache, residual
    )
    assert not ok and msg == "chord iterations cycle"
    assert cache.factorizations == 1 and len(res) <= 4
    cache = FactorCache(backend="superlu")
    u, ok, res, _, msg = newton._newton_run(
        evaluate, np.array([1.6]), 1.0, free, 1.0, cfg, 1.0, cache, residual
    )
    assert ok and abs(residual(u, 1.0)[0]) < 1e-8, msg
    assert cache.factorizations <= 3


def _stiff_spring_run(a, restart_growth, monkeypatch, **cfg):
    """r(u) = u + a u^3 - 1 (a spring that stiffens) from u0 = 0, with the factorization
    kept at u0 (the tangent of the last solve, as at a load jump: the chord step is the
    linear prediction). Returns the residuals of the chord run and where the whole solve
    (the chord run, and full Newton if it gave up) factorized."""
    import scipy.sparse as sp

    from mechanics import newton
    from mechanics.newton import FactorCache

    def evaluate(u, s):
        return u + a * u**3 - 1.0, sp.csr_matrix(np.diag(1.0 + 3.0 * a * u**2))

    def residual(u, s):
        return u + a * u**3 - 1.0

    cache = FactorCache(backend="superlu", restart_growth=restart_growth)
    cache.factor(evaluate(np.zeros(1), 1.0)[1], np.zeros(1))
    at = []
    factor = cache.factor

    def record(K, u):
        at.append(float(u[0]))
        return factor(K, u)

    monkeypatch.setattr(cache, "factor", record)
    config = NewtonConfig(rtol=1e-12, atol=0.0, inc_rtol=1e-12, max_substeps=0, **cfg)
    first = newton._newton_run(
        evaluate, np.zeros(1), 1.0, np.array([0]), 1.0, config, 1.0, cache, residual
    )
    cache.clear()  # the whole solve again, from the same kept factorization
    cache.factor(evaluate(np.zeros(1), 1.0)[1], np.zeros(1))
    del at[:]
    u, result = newton.newton_solve(
        evaluate,
        np.zeros(1),
        np.array([0]),
        np.zeros(0, dtype=int),
        np.zeros(0),
        1.0,
        config,
        cache=cache,
        residual=residual,
    )
    assert result.converged, result.message
    assert abs(u[0] + a * u[0] ** 3 - 1.0) < 1e-11
    return first[2], at


def test_a_chord_step_that_raised_the_residual_moderately_is_refactorized_where_it_landed(
    monkeypatch,
):
    """a = 30: the chord step lands at u = 1 with 30 times the residual. Going back to the
    best iterate, u0, and factorizing there (``restart_growth = 1``, the rule for every
    growth before) repeats the same step, since the tangent there is the kept one; here
    the chord run then cycles and the solve starts again as full Newton. The default
    (100) factorizes at u = 1: the same root with fewer factorizations."""
    res_back, at_back = _stiff_spring_run(30.0, 1.0, monkeypatch)
    with monkeypatch.context() as m:
        res_here, at_here = _stiff_spring_run(30.0, 100.0, m)
    assert res_back[1] == pytest.approx(30.0) and res_here[1] == pytest.approx(30.0)
    assert at_back[0] == 0.0 and at_here[0] == pytest.approx(1.0)
    assert len(at_here) < len(at_back), (at_here, at_back)


def test_a_wild_chord_step_still_goes_back_to_the_best_iterate(monkeypatch):
    """a = 3000: the chord step raises the residual 3000 times, more than the default
    ``restart_growth`` (100): the run goes back to u0 and factorizes there."""
    res, at = _stiff_spring_run(3000.0, 100.0, monkeypatch, max_iter=60)
    assert res[1] == pytest.approx(3000.0)
    assert at[0] == 0.0


def test_restart_growth_must_be_at_least_one():
    from mechanics.newton import FactorCache

    with pytest.raises(ValueError, match="restart_growth"):
        FactorCache(restart_growth=0.5)
