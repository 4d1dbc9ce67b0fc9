"""``initial_jacobian = "exact"``: Newton steps with the exact interface Jacobian.

On the bone rectangle of ``test_master_rectangle.py``: the converged run equals the
local-Jacobian IQN-ILS run and the monolithic reference within the coupling tolerance,
converges in fewer coupling iterations, and reports its Jacobian products; bad settings
are refused with a message naming the field.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from test_master_rectangle import PARAMS, RHO_REF, TIME, load, mono, run, tight  # noqa: E402

from orchestrator.coupling import CouplingConfig, CouplingConfigError  # noqa: E402
from orchestrator.participants import (  # noqa: E402
    BiologyParticipant,
    MechanicsParticipant,
)


@pytest.fixture(scope="module")
def solver():
    from mechanics.config import MechanicsConfig, NewtonConfig
    from mechanics.shapes import rectangle
    from mechanics.solver import MechanicsSolver

    tm = rectangle(40.0, 10.0, 12, 3)
    cfg = MechanicsConfig(newton=NewtonConfig(rtol=1e-10, atol=1e-12, inc_rtol=1e-9))
    return MechanicsSolver(tm, cfg)


@pytest.fixture(scope="module")
def runs(solver):
    ref = mono(solver)
    exact = run(
        solver,
        tight(1e-8, initial_jacobian="exact", reference="monolithic"),
        reference=ref,
    )
    local = run(solver, tight(1e-8, initial_jacobian="local"))
    return exact, local


def test_exact_jacobian_equals_the_local_path_and_the_monolithic_reference(runs):
    exact, local = runs
    assert all(s.status == "converged" for s in exact.steps)
    assert len(exact.steps) == TIME.n_steps
    np.testing.assert_allclose(exact.final["rho"], local.final["rho"], rtol=0, atol=1e-6 * RHO_REF)
    np.testing.assert_allclose(
        exact.final["psi"], local.final["psi"], rtol=0, atol=1e-6 * np.abs(local.final["psi"]).max()
    )
    d_rho = np.array([s.reference_diff["rho"] for s in exact.steps])
    assert np.all(d_rho < 1e-6), d_rho
    assert np.ptp(exact.final["rho"]) > 100.0  # the density has moved


def test_exact_jacobian_needs_fewer_iterations_and_counts_its_products(runs):
    exact, local = runs
    assert exact.mean_iterations < local.mean_iterations, (
        exact.mean_iterations,
        local.mean_iterations,
    )
    assert sum(s.jacobian_products for s in exact.steps) > 0
    assert all(s.jacobian_products == 0 for s in local.steps)


def test_exact_jacobian_products_use_no_new_factorization(solver):
    rho0 = np.full(solver.n_coupling, RHO_REF)
    M = MechanicsParticipant(solver, load, rho0)
    M.do_step(0.0, 0.1)
    n_fact = solver.factor_cache.factorizations
    v = np.linspace(-1.0, 1.0, solver.n_coupling) * 10.0
    jp = M.jacobian_product(v)
    assert solver.factor_cache.factorizations == n_fact
    np.testing.assert_allclose(jp, solver.density_sensitivity(M.u, M.rho, v), rtol=1e-12)


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"initial_jacobian": "exact", "scheme": "jacobi"}, "needs scheme='gauss_seidel'"),
        ({"initial_jacobian": "exact", "order": "biology_first"}, "order='mechanics_first'"),
        ({"initial_jacobian": "exact", "acceleration": "aitken"}, "acceleration='iqn_ils'"),
        ({"initial_jacobian": "newton"}, "initial_jacobian='newton' is not one of"),
        ({"krylov_tol": 0.0}, "krylov_tol=0.0 must be a number in"),
        ({"krylov_tol": 1.5}, "krylov_tol=1.5"),
        ({"krylov_max": 0}, "krylov_max=0 must be an integer >= 1"),
        ({"krylov_max": 2.5}, "krylov_max must be a whole number, got 2.5"),
    ],
)
def test_bad_exact_jacobian_settings_are_refused(kw, match):
    with pytest.raises(CouplingConfigError, match=match):
        CouplingConfig(**kw)


def test_exact_jacobian_needs_a_mechanics_with_products(solver):
    from orchestrator.coupling import TimeConfig, run_coupled

    class NoProducts:
        name = "no-products"

        def __init__(self, inner):
            self._m = inner

        def __getattr__(self, k):
            if k == "jacobian_product":
                raise AttributeError(k)
            return getattr(self._m, k)

    rho0 = np.full(solver.n_coupling, RHO_REF)
    M = NoProducts(MechanicsParticipant(solver, load, rho0))
    with pytest.raises(CouplingConfigError, match="exact Jacobian products"):
        run_coupled(
            M,
            BiologyParticipant(PARAMS, rho0),
            TimeConfig(t_end=0.1, dt=0.1),
            CouplingConfig(initial_jacobian="exact"),
            rho0=rho0,
        )
