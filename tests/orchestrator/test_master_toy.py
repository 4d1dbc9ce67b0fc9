"""Master, acceleration and monolithic reference on a cheap coupled problem.

The mechanics is the 1D bar of ``toy.py`` (same hooks as MechanicsSolver); the
biology is the real :func:`biology.step` with a smaller rate constant.
"""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from toy import ToyMechanics, toy_load  # noqa: E402

import biology  # noqa: E402
from orchestrator.acceleration import IQNILS, _filtered_least_squares  # noqa: E402
from orchestrator.convergence import ConvergenceMeasure  # noqa: E402
from orchestrator.coupling import (  # noqa: E402
    ConvergenceError,
    CouplingConfig,
    CouplingConfigError,
    DivergenceError,
    StepFailedError,
    TimeConfig,
    run_coupled,
)
from orchestrator.monolithic import (  # noqa: E402
    MonolithicConfig,
    MonolithicSolver,
    jacobian_block_errors,
    run_monolithic,
)
from orchestrator.participants import (  # noqa: E402
    BiologyParticipant,
    MechanicsParticipant,
    StepDiscarded,
)

PARAMS = biology.BiologyParams(c=8e4)
TIME = TimeConfig(t_end=2.0, dt=0.1, output_times=(1.0, 2.0))


def tight(tol=1e-10, **kw):
    return CouplingConfig(
        measures=(
            ConvergenceMeasure(field="rho", kind="relative", tol=tol),
            ConvergenceMeasure(field="psi", kind="relative", tol=tol),
        ),
        max_iterations=kw.pop("max_iterations", 300),
        **kw,
    )


def make(mech=None, params=PARAMS):
    mech = mech or ToyMechanics()
    rho0 = np.full(mech.n_coupling, 800.0)
    return mech, MechanicsParticipant(mech, toy_load, rho0), BiologyParticipant(params, rho0), rho0


def monolithic_run(time=TIME, params=PARAMS):
    mech = ToyMechanics()
    rho0 = np.full(mech.n_coupling, 800.0)
    mono = MonolithicSolver(mech, params, toy_load, rho0)
    return run_monolithic(mono, time)


@pytest.fixture(scope="module")
def mono_ref():
    return monolithic_run()


def run(cfg, time=TIME, reference=None, **kw):
    mech, M, B, rho0 = make()
    return run_coupled(
        M, B, time, cfg, rho0=rho0, zone_weights=mech.zone_node_weights, reference=reference, **kw
    )


# configuration -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw, word",
    [
        ({"scheme": "gauss"}, "scheme"),
        ({"order": "x"}, "order"),
        ({"mode": "tight"}, "mode"),
        ({"acceleration": "anderson"}, "acceleration"),
        ({"omega": 2.5}, "omega"),
        ({"max_iterations": 0}, "max_iterations"),
        ({"on_max_iterations": "ignore"}, "on_max_iterations"),
        ({"measures": ({"field": "u", "kind": "relative", "tol": 1e-6},)}, "field"),
        ({"measures": ({"field": "rho", "kind": "rel", "tol": 1e-6},)}, "kind"),
        ({"measures": ({"field": "rho", "tol": -1.0},)}, "tol"),
        ({"reference": "exact"}, "reference"),
        ({"reuse": -1}, "reuse"),
    ],
)
def test_bad_coupling_config_names_the_parameter(kw, word):
    with pytest.raises(ValueError, match=word):
        CouplingConfig(**kw)


def test_measures_from_dicts_and_time_grid():
    cfg = CouplingConfig(measures=({"field": "psi", "kind": "absolute", "tol": 1e-3},))
    assert cfg.measures[0] == ConvergenceMeasure(field="psi", kind="absolute", tol=1e-3)
    with pytest.raises(CouplingConfigError, match="multiple of dt"):
        TimeConfig(t_end=1.0, dt=0.3)
    with pytest.raises(CouplingConfigError, match="output_times"):
        TimeConfig(t_end=1.0, dt=0.1, output_times=(0.55,))
    assert TimeConfig(t_end=1.0, dt=0.1).n_steps == 10


def test_reference_monolithic_needs_a_reference_object():
    with pytest.raises(CouplingConfigError, match="reference"):
        run(tight(reference="monolithic"))


# monolithic ------------------------------------------------------------------------------
def test_monolithic_jacobian_blocks_match_finite_differences():
    mech = ToyMechanics()
    rho0 = np.full(mech.n_coupling, 800.0)
    mono = MonolithicSolver(mech, PARAMS, toy_load, rho0)
    mono.advance(0.0, 0.1)
    rng = np.random.default_rng(1)
    rho = mono.rho * (1 + 0.05 * rng.standard_normal(rho0.size))
    errs = jacobian_block_errors(mono, mono.u, rho, 0.1, 7.0, -90.0)
    assert max(errs.values()) < 1e-6, errs


def test_monolithic_newton_converges_quadratically():
    mech = ToyMechanics()
    rho0 = np.full(mech.n_coupling, 800.0)
    mono = MonolithicSolver(
        mech, PARAMS, toy_load, rho0, config=MonolithicConfig(tol=1e-13, predictor="previous")
    )
    mono.advance(0.0, 0.1)
    st = mono.advance(0.1, 1.0)  # big load jump: several Newton steps
    r = np.array(st.residual_norms)
    assert st.iterations >= 3
    # e_{k+1} <= C e_k^2 on the iterates before round-off
    k = [i for i in range(1, r.size - 1) if r[i] < 1e-2 and r[i + 1] > 1e-13]
    assert k, r
    for i in k:
        assert r[i + 1] <= 50.0 * r[i] ** 2, r


# converged staggered == monolithic --------------------------------------------------------
@pytest.mark.parametrize(
    "scheme, order",
    [("gauss_seidel", "mechanics_first"), ("gauss_seidel", "biology_first"), ("jacobi", None)],
)
def test_converged_staggered_matches_monolithic(scheme, order, mono_ref):
    kw = {"scheme": scheme, "acceleration": "iqn_ils"}
    if order:
        kw["order"] = order
    mech = ToyMechanics()
    rho0 = np.full(mech.n_coupling, 800.0)
    ref = MonolithicSolver(mech, PARAMS, toy_load, rho0)
    res = run(tight(reference="monolithic", **kw), reference=ref)
    assert all(s.status == "converged" for s in res.steps)
    d = np.array([[s.reference_diff["rho"], s.reference_diff["u"]] for s in res.steps])
    assert d.shape == (TIME.n_steps, 2)
    assert np.all(d < 1e-8), d.max(axis=0)
    # and the same against an independent monolithic run
    np.testing.assert_allclose(res.final["rho"], mono_ref.rho[-1], rtol=0, atol=1e-8 * 800)


# loose coupling ----------------------------------------------------------------------------
def test_loose_coupling_error_is_first_order_in_the_macro_step():
    T = 0.4  # inside the first load plateau (the toy load jumps at t = 1)
    errs, hs = [], [0.05, 0.025, 0.0125, 0.00625]
    for h in hs:
        tc = TimeConfig(t_end=T, dt=h)
        ref = monolithic_run(tc)
        res = run(CouplingConfig(mode="loose"), time=tc)
        errs.append(np.max(np.abs(res.final["rho"] - ref.rho[-1])) / 800.0)
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - 1.0) < 0.2, (slope, errs)


# iterations per scheme --------------------------------------------------------------------
@pytest.fixture(scope="module")
def iteration_table():
    table = {}
    for scheme in ("gauss_seidel", "jacobi"):
        for acc in ("constant", "aitken", "iqn_ils"):
            res = run(tight(1e-8, scheme=scheme, acceleration=acc, omega=0.5))
            table[(scheme, acc)] = res.mean_iterations
    return table


def test_aitken_and_iqn_need_fewer_iterations_than_constant(iteration_table):
    t = iteration_table
    assert t[("gauss_seidel", "aitken")] < t[("gauss_seidel", "constant")], t
    assert t[("gauss_seidel", "iqn_ils")] < t[("gauss_seidel", "constant")], t
    # Jacobi: the iteration operator has eigenvalue pairs +-sqrt(.), which one scalar
    # Aitken factor cannot damp (as preCICE notes, use IQN for parallel coupling)
    assert t[("jacobi", "iqn_ils")] < t[("jacobi", "constant")], t


def test_gauss_seidel_needs_fewer_iterations_than_jacobi(iteration_table):
    for acc in ("constant", "aitken", "iqn_ils"):
        assert iteration_table[("gauss_seidel", acc)] < iteration_table[("jacobi", acc)]
    print("\nmean iterations per step:", iteration_table)


def test_iqn_reuse_reduces_iterations():
    base = run(tight(1e-8, acceleration="iqn_ils", reuse=0)).mean_iterations
    reused = run(tight(1e-8, acceleration="iqn_ils", reuse=3)).mean_iterations
    assert reused < base


# divergence, max iterations, discards ------------------------------------------------------
def test_over_relaxation_is_detected_as_divergence():
    stiff = biology.BiologyParams(c=4e5)
    mech, M, B, rho0 = make(params=stiff)
    cfg = tight(acceleration="constant", omega=1.95)
    with pytest.raises(DivergenceError, match="diverged") as ei:
        run_coupled(M, B, TIME, cfg, rho0=rho0)
    assert ei.value.result is not None


def test_max_iterations_error_policy_raises_with_partial_result():
    with pytest.raises(ConvergenceError, match="did not converge in 2 iterations") as ei:
        run(tight(acceleration="none", max_iterations=2))
    assert len(ei.value.result.steps) == 1


def test_max_iterations_warn_policy_records_and_goes_on():
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        res = run(tight(acceleration="none", max_iterations=2, on_max_iterations="warn"))
    assert len(res.steps) == TIME.n_steps
    assert any(s.status == "max_iterations" for s in res.steps)
    assert res.warnings and any("did not converge" in str(x.message) for x in w)


class Discarding(BiologyParticipant):
    """Discards any step longer than ``h_max`` (like an FMU returning fmi2Discard)."""

    def __init__(self, *a, h_max, **k):
        super().__init__(*a, **k)
        self.h_max = h_max
        self.discards = 0

    def do_step(self, t, H):
        if H > self.h_max + 1e-12:
            self.discards += 1
            raise StepDiscarded(f"H={H} too long")
        super().do_step(t, H)


def test_discarded_step_is_retried_with_smaller_steps_and_lands_on_the_grid():
    mech, M, _, rho0 = make()
    B = Discarding(PARAMS, rho0, h_max=0.03)
    res = run_coupled(M, B, TimeConfig(t_end=0.4, dt=0.1), tight(), rho0=rho0)
    assert B.discards > 0
    assert res.times[-1] == pytest.approx(0.4)
    np.testing.assert_allclose(res.times, np.linspace(0, 0.4, 5))
    assert max(s.H for s in res.steps) <= 0.03
    assert sum(s.retries for s in res.steps) > 0
    assert "too long" in res.steps[0].discards[0]
    # same answer as the run with the small step throughout
    ref = run(tight(), time=TimeConfig(t_end=0.4, dt=0.025))
    np.testing.assert_allclose(res.final["rho"], ref.final["rho"], rtol=1e-8)


def test_discard_below_minimum_step_fails_loudly():
    mech, M, _, rho0 = make()
    B = Discarding(PARAMS, rho0, h_max=0.001)
    with pytest.raises(StepFailedError, match="min_macro_step"):
        run_coupled(M, B, TimeConfig(t_end=0.2, dt=0.1), tight(min_macro_step=0.01), rho0=rho0)


# recording ---------------------------------------------------------------------------------
def test_recording_of_iterations_residuals_times_and_fields():
    res = run(tight(1e-8, acceleration="aitken"))
    assert len(res.steps) == TIME.n_steps
    assert len(res.times) == TIME.n_steps + 1
    s = res.steps[3]
    assert len(s.measures["rho:relative"]) == s.iterations == len(s.residual_norms)
    assert len(s.omegas) == s.iterations - 1 and all(np.isfinite(s.omegas))
    assert set(s.time_in) == {"mechanics", "biology"}
    for z in ("zone1", "zone2"):
        assert len(res.zone_series[f"{z}.rho"]) == TIME.n_steps + 1
    assert res.output_times == [1.0, 2.0]
    assert len(res.fields["rho"]) == 2 and res.fields["u"][0].shape == (12,)
    np.testing.assert_array_equal(res.field_at("rho", 2.0), res.final["rho"])


# acceleration units ------------------------------------------------------------------------
def test_qr_filter_drops_linearly_dependent_columns():
    rng = np.random.default_rng(0)
    a, b = rng.standard_normal(10), rng.standard_normal(10)
    V = np.column_stack([a, b, a + 2 * b, rng.standard_normal(10)])
    alpha, keep = _filtered_least_squares(V, rng.standard_normal(10), 1e-8)
    assert keep.tolist() == [0, 1, 3]
    assert alpha.shape == (3,)


def test_iqn_solves_a_linear_fixed_point_in_n_plus_one_iterations_and_respects_bounds():
    rng = np.random.default_rng(3)
    n = 6
    A = 0.9 * rng.standard_normal((n, n)) / np.sqrt(n)
    b = rng.standard_normal(n)
    acc = IQNILS(omega=0.1, filter_eps=1e-12)
    acc.start_step()
    x = np.zeros(n)
    k = 0
    for k in range(n + 2):  # noqa: B007
        x_out = A @ x + b
        if np.linalg.norm(x_out - x) < 1e-10:
            break
        x = acc.update(x, x_out)
    assert np.linalg.norm(A @ x + b - x) < 1e-8
    assert k <= n + 1
    acc.start_step()
    acc.set_bounds(np.full(n, -0.01), np.full(n, 0.01))
    y = acc.update(np.zeros(n), 100 * np.ones(n))
    assert np.all(np.abs(y) <= 0.01)


def test_trapezoidal_biology_with_substeps_matches_monolithic():
    params = biology.BiologyParams(c=8e4, integrator="trapezoidal", substeps=3)
    mech, M, B, rho0 = make(params=params)
    ref = MonolithicSolver(ToyMechanics(), params, toy_load, rho0)
    res = run_coupled(M, B, TIME, tight(reference="monolithic"), rho0=rho0, reference=ref)
    assert max(s.reference_diff["rho"] for s in res.steps) < 1e-8
    assert max(s.reference_diff["u"] for s in res.steps) < 1e-8


@pytest.mark.parametrize(
    "scheme, order", [("gauss_seidel", "biology_first"), ("jacobi", "mechanics_first")]
)
def test_loose_jacobi_and_biology_first_are_first_order_too(scheme, order):
    errs, hs = [], [0.05, 0.025, 0.0125]
    for h in hs:
        tc = TimeConfig(t_end=0.4, dt=h)
        ref = monolithic_run(tc)
        res = run(CouplingConfig(mode="loose", scheme=scheme, order=order), time=tc)
        assert all(s.status == "loose" and s.iterations == 1 for s in res.steps)
        errs.append(np.max(np.abs(res.final["rho"] - ref.rho[-1])) / 800.0)
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - 1.0) < 0.2, (slope, errs)


def test_monolithic_linear_solve_checks_accuracy_and_falls_back(monkeypatch):
    """An inaccurate diagonal-pivot LU is refined, then replaced by partial pivoting."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    import orchestrator.monolithic as mono

    rng = np.random.default_rng(3)
    n = 60
    J = sp.csc_matrix(sp.random(n, n, density=0.1, random_state=4) + 5 * sp.eye(n))
    b = rng.random(n)
    real_splu = spla.splu
    calls = []

    def poor_splu(A, **kw):  # the symmetric-mode factors are those of 2 A: a poor LU
        calls.append(kw.get("permc_spec"))
        if kw.get("options", {}).get("SymmetricMode"):
            return real_splu(sp.csc_matrix(2 * A), **kw)
        return real_splu(A, **kw)

    monkeypatch.setattr(mono.spla, "splu", poor_splu)
    x = mono._solve(J, b)
    assert calls == ["MMD_AT_PLUS_A", "COLAMD"]
    assert np.linalg.norm(J @ x - b) <= 1e-6 * np.linalg.norm(b)


def test_gram_least_squares_matches_the_qr_filter_over_changing_columns():
    from orchestrator.acceleration import _GramCache

    rng = np.random.default_rng(5)
    n = 200
    cache = _GramCache()
    cols = [rng.standard_normal(n) for _ in range(3)]
    for it in range(12):
        new = rng.standard_normal(n)
        if it % 4 == 3:  # nearly dependent on the newest two: the filter drops one
            new = cols[0] + 0.5 * cols[1] + 1e-3 * rng.standard_normal(n)
        cols = [new, *cols][:8]  # newest first, oldest dropped, as IQN-ILS does
        b = rng.standard_normal(n)
        a_ref, k_ref = _filtered_least_squares(np.column_stack(cols), b, 0.1)
        a, k = cache.least_squares(cols, b, 0.1)
        assert k.tolist() == k_ref.tolist()
        np.testing.assert_allclose(a, a_ref, rtol=1e-9, atol=1e-12)
        live = {id(c) for c in cols}
        assert all(key[0] in live and key[1] in live for key in cache._dots)
