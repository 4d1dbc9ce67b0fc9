"""Staggered coupling of the real mechanics and biology on a bone rectangle.

A 40 x 10 mm cantilever of homogeneous bone (left end fixed, force on the right
end in -y), stepwise load like the growth example, density from 800 kg/m^3.
"""

from __future__ import annotations

import numpy as np
import pytest

import biology
from mechanics.config import MechanicsConfig, NewtonConfig
from mechanics.shapes import rectangle
from mechanics.solver import MechanicsSolver
from orchestrator.convergence import ConvergenceMeasure
from orchestrator.coupling import CouplingConfig, TimeConfig, run_coupled
from orchestrator.monolithic import (
    MonolithicConfig,
    MonolithicError,
    MonolithicSolver,
    jacobian_block_errors,
    run_monolithic,
)
from orchestrator.participants import BiologyParticipant, MechanicsParticipant

PARAMS = biology.BiologyParams(c=1e5)
TIME = TimeConfig(t_end=1.0, dt=0.1, output_times=(0.5, 1.0))
RHO_REF = 800.0


def load(t: float) -> tuple[float, float]:
    """100 N ramp on [0, 0.1], 200 N to t = 1, then 100 N more per unit time."""
    t = float(t)
    if t <= 0.1:
        return 1000.0 * t, -90.0
    return 100.0 * (1.0 + np.floor(t + 1e-9)), -90.0


@pytest.fixture(scope="module")
def solver():
    tm = rectangle(
        40.0,
        10.0,
        12,
        3,
        zones={"zone1": lambda c: c[0] < 10.0, "zone2": lambda c: c[0] > 30.0},
    )
    cfg = MechanicsConfig(newton=NewtonConfig(rtol=1e-10, atol=1e-12, inc_rtol=1e-9))
    return MechanicsSolver(tm, cfg)


def tight(tol=1e-10, **kw):
    return CouplingConfig(
        measures=(
            ConvergenceMeasure(field="rho", kind="relative", tol=tol),
            ConvergenceMeasure(field="psi", kind="relative", tol=tol),
        ),
        max_iterations=200,
        **kw,
    )


def run(solver, cfg, time=TIME, reference=None, warm_start="latest"):
    rho0 = np.full(solver.n_coupling, RHO_REF)
    M = MechanicsParticipant(solver, load, rho0, warm_start=warm_start)
    B = BiologyParticipant(PARAMS, rho0)
    return run_coupled(
        M,
        B,
        time,
        cfg,
        rho0=rho0,
        zone_weights=solver.zone_node_weights,
        reference=reference,
    )


def mono(solver):
    return MonolithicSolver(solver, PARAMS, load, np.full(solver.n_coupling, RHO_REF))


def test_monolithic_jacobian_blocks_match_finite_differences(solver):
    m = mono(solver)
    m.advance(0.0, 0.1)
    rng = np.random.default_rng(2)
    rho = m.rho * (1 + 0.05 * rng.standard_normal(m.rho.size))
    errs = jacobian_block_errors(m, m.u, rho, 0.1, 200.0, -90.0)
    assert max(errs.values()) < 1e-5, errs


def test_monolithic_newton_converges_quadratically(solver):
    m = mono(solver)
    m.advance(0.0, 0.1)
    st = m.advance(0.1, 0.1)  # load jump 100 -> 200 N
    r = np.array(st.residual_norms)
    assert st.iterations >= 3, r
    pairs = [(r[i], r[i + 1]) for i in range(r.size - 1) if 1e-9 < r[i + 1] and r[i] < 0.05]
    assert pairs, r
    for a, b in pairs:
        assert b <= 10.0 * a**2, r


def test_continuation_in_the_biology_step_solves_a_step_plain_newton_cannot(solver):
    """A long step (H = 1) with only 4 Newton iterations allowed: plain Newton fails, the
    continuation h = f H (f -> 1) reaches the solution of the step's own equations."""
    rho0 = np.full(solver.n_coupling, RHO_REF)
    ref = MonolithicSolver(solver, PARAMS, load, rho0, config=MonolithicConfig(tol=1e-10))
    ref.advance(0.0, 0.1)
    start = ref.save_state()
    a = ref.advance(0.1, 1.0)
    assert a.continuation_levels == 0 and a.iterations > 4
    for cont in (False, True):
        m = MonolithicSolver(
            solver,
            PARAMS,
            load,
            rho0,
            config=MonolithicConfig(tol=1e-9, max_iter=4, continuation=cont),
        )
        m.restore_state(start)
        if not cont:
            with pytest.raises(MonolithicError, match="did not converge"):
                m.advance(0.1, 1.0)
            continue
        b = m.advance(0.1, 1.0)
        assert b.continuation_levels >= 2
        np.testing.assert_allclose(b.rho, a.rho, rtol=0, atol=1e-7 * RHO_REF)
        np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-6 * np.abs(a.u).max())
    # one iteration per level is never enough: the error says how far the continuation got
    m = MonolithicSolver(solver, PARAMS, load, rho0, config=MonolithicConfig(tol=1e-9, max_iter=1))
    m.restore_state(start)
    with pytest.raises(MonolithicError, match=r"continuation in the biology step reached h = "):
        m.advance(0.1, 1.0)


@pytest.mark.parametrize(
    "scheme, order",
    [
        ("gauss_seidel", "mechanics_first"),
        ("gauss_seidel", "biology_first"),
        ("jacobi", "mechanics_first"),
    ],
)
def test_converged_staggered_equals_monolithic(solver, scheme, order):
    res = run(
        solver,
        tight(scheme=scheme, order=order, acceleration="iqn_ils", reference="monolithic"),
        reference=mono(solver),
    )
    assert len(res.steps) == TIME.n_steps
    assert all(s.status == "converged" for s in res.steps)
    d_rho = np.array([s.reference_diff["rho"] for s in res.steps])
    d_u = np.array([s.reference_diff["u"] for s in res.steps])
    assert np.all(d_rho < 1e-8), d_rho
    assert np.all(d_u < 1e-8), d_u
    # the density has really moved (the test is not trivially satisfied)
    assert np.ptp(res.final["rho"]) > 100.0


def test_loose_coupling_error_is_first_order_in_the_macro_step(solver):
    T = 0.4
    hs = [0.05, 0.025, 0.0125]
    errs = []
    for h in hs:
        tc = TimeConfig(t_end=T, dt=h)
        ref = run_monolithic(mono(solver), tc)
        res = run(solver, CouplingConfig(mode="loose"), time=tc)
        errs.append(np.max(np.abs(res.final["rho"] - ref.rho[-1])) / RHO_REF)
    slope = np.polyfit(np.log(hs), np.log(errs), 1)[0]
    assert abs(slope - 1.0) < 0.2, (slope, errs)


@pytest.fixture(scope="module")
def iterations(solver):
    out = {}
    for scheme, acc in [
        ("gauss_seidel", "constant"),
        ("gauss_seidel", "aitken"),
        ("gauss_seidel", "iqn_ils"),
        ("jacobi", "constant"),
        ("jacobi", "iqn_ils"),
    ]:
        res = run(solver, tight(1e-8, scheme=scheme, acceleration=acc, omega=0.5))
        out[(scheme, acc)] = res.mean_iterations
    return out


def test_aitken_and_iqn_need_fewer_iterations_than_constant_relaxation(iterations):
    c = iterations[("gauss_seidel", "constant")]
    assert iterations[("gauss_seidel", "aitken")] < c, iterations
    assert iterations[("gauss_seidel", "iqn_ils")] < c, iterations
    assert iterations[("jacobi", "iqn_ils")] < iterations[("jacobi", "constant")], iterations


def test_gauss_seidel_needs_fewer_iterations_than_jacobi(iterations):
    for acc in ("constant", "iqn_ils"):
        assert iterations[("gauss_seidel", acc)] < iterations[("jacobi", acc)], iterations


def test_zone_series_and_output_fields_are_recorded(solver):
    res = run(solver, CouplingConfig(mode="loose"))
    assert set(res.zone_series) == {"zone1.rho", "zone1.psi", "zone2.rho", "zone2.psi"}
    assert all(len(v) == TIME.n_steps + 1 for v in res.zone_series.values())
    # near the clamp the bending stimulus is high: density grows there
    assert res.zone_series["zone1.rho"][-1] > res.zone_series["zone2.rho"][-1]
    assert res.output_times == [0.5, 1.0]
    assert res.fields["u"][1].shape == (solver.n_dofs,)


def test_over_relaxation_is_detected_and_reported_as_divergence(solver):
    from orchestrator.coupling import DivergenceError

    with pytest.raises(DivergenceError, match="diverged.*omega=1.95") as ei:
        run(solver, tight(acceleration="constant", omega=1.95))
    assert ei.value.result is not None  # the partial record comes with the error


class Watching(MechanicsParticipant):
    """Records the density every mechanics solve receives."""

    seen: list

    def set_inputs(self, values):
        self.seen.append(np.array(values["rho"]))
        super().set_inputs(values)


@pytest.mark.parametrize("acc", ["aitken", "iqn_ils"])
def test_accelerated_density_respects_the_bounds(solver, acc):
    # narrow bounds that both become active (unbounded, rho would span ~180..1060)
    params = biology.BiologyParams(c=1e6, rho_min=400.0, rho_max=1000.0)
    rho0 = np.full(solver.n_coupling, RHO_REF)
    M = Watching(solver, load, rho0)
    M.seen = []
    B = BiologyParticipant(params, rho0)
    res = run_coupled(M, B, TimeConfig(t_end=0.5, dt=0.1), tight(1e-8, acceleration=acc), rho0=rho0)
    seen = np.array(M.seen)
    assert seen.min() >= params.rho_min and seen.max() <= params.rho_max
    assert np.isclose(res.final["rho"].min(), params.rho_min)  # bounds active
    assert np.isclose(res.final["rho"].max(), params.rho_max)
    assert all(s.status == "converged" for s in res.steps)


def test_linear_extrapolation_reduces_iterations(solver):
    base = run(solver, tight(1e-8, acceleration="iqn_ils")).mean_iterations
    extra = run(solver, tight(1e-8, acceleration="iqn_ils", extrapolation=1)).mean_iterations
    assert extra < base, (extra, base)


@pytest.mark.parametrize("scheme", ["gauss_seidel", "jacobi"])
def test_a_step_starts_at_the_last_input_and_its_first_solve_does_no_work(solver, scheme):
    """After a converged step the next one starts at the input its last iteration had.

    At an unchanged load the first mechanics solve of the step is then the last one
    repeated: the solver returns its accepted solution without iterating. The result
    is still the monolithic one (the start moves within the tolerance).
    """
    calls = []
    orig = MechanicsParticipant.do_step

    def do_step(self, t, H):
        orig(self, t, H)
        calls.append((t, self.rho.copy(), self.last_newton.message))

    MechanicsParticipant.do_step = do_step
    try:
        # the reference with a solver of its own (its solves are other problems)
        ref = mono(MechanicsSolver(solver.tmesh, solver.config))
        res = run(solver, tight(scheme=scheme, reference="monolithic"), reference=ref)
    finally:
        MechanicsParticipant.do_step = orig
    assert all(s.status == "converged" for s in res.steps)
    assert np.all(np.array([s.reference_diff["rho"] for s in res.steps]) < 1e-8)
    firsts = [i for i, c in enumerate(calls) if i == 0 or c[0] != calls[i - 1][0]]
    unchanged = 0
    for i in firsts[1:]:
        t = calls[i][0]
        H = TIME.dt
        assert np.array_equal(calls[i][1], calls[i - 1][1])  # the previous step's last input
        if load(t + H) == load(t):
            assert calls[i][2].startswith("initial guess is the accepted solution"), t
            unchanged += 1
    assert unchanged >= 5


def test_a_bad_start_is_refused_before_the_first_step(solver):
    """rho0 other than the biology's, swapped participants, bad psi0 or zone weights."""
    from orchestrator.coupling import CouplingConfigError
    from orchestrator.participants import ParticipantConfigError

    n = solver.n_coupling
    rho = np.full(n, RHO_REF)

    def run(rho0=rho, mech_rho=rho, bio_rho=rho, swap=False, **kw):
        mech = MechanicsParticipant(solver, load, mech_rho)
        bio = BiologyParticipant(PARAMS, bio_rho)
        a, b = (bio, mech) if swap else (mech, bio)
        t = TimeConfig(t_end=0.1, dt=0.1)
        return run_coupled(
            a, b, t, CouplingConfig(mode="loose"), rho0=rho0, rho_ref=RHO_REF, **kw
        )

    with pytest.raises(CouplingConfigError, match="rho0 must be the biology participant's"):
        run(rho0=np.full(n, 500.0))  # before: a silently wrong loose run
    with pytest.raises(CouplingConfigError, match=r"rho0 has shape \(3,\)"):
        run(rho0=np.ones(3))
    with pytest.raises(CouplingConfigError, match="are they swapped"):
        run(swap=True)
    with pytest.raises(CouplingConfigError, match="psi0 must be"):
        run(psi0=np.full(n, np.nan))
    with pytest.raises(CouplingConfigError, match=r"zone_weights\['z'\]"):
        run(zone_weights={"z": np.ones(n + 1)})
    with pytest.raises(CouplingConfigError, match=r"zone_weights\['z'\]"):
        run(zone_weights={"z": np.zeros(n)})
    with pytest.raises(ParticipantConfigError, match=r"mechanics: rho0 has shape"):
        run(mech_rho=np.full(n + 1, RHO_REF))
    with pytest.raises(ParticipantConfigError, match=r"biology: rho0\[2\] = nan"):
        run(bio_rho=np.r_[RHO_REF, RHO_REF, np.nan, np.full(n - 3, RHO_REF)])
    with pytest.raises(ParticipantConfigError, match=r"biology: rho0\[0\] = 5000.0 is outside"):
        run(rho0=np.full(n, 5000.0), mech_rho=np.full(n, 5000.0), bio_rho=np.full(n, 5000.0))
    assert run().times[-1] == pytest.approx(0.1)  # the good start runs


def test_mismatched_bone_constants_and_bad_loads_are_refused_naming_them(solver):
    from orchestrator.participants import ParticipantConfigError, StepFailedError

    n = solver.n_coupling
    rho = np.full(n, RHO_REF)
    other = biology.BiologyParams(c=1e5, n=3.0, m=4.0, rho_ref=1000.0)
    t = TimeConfig(t_end=0.1, dt=0.1)
    with pytest.raises(ParticipantConfigError, match="bone region 'bone' has n = 2.0"):
        run_coupled(MechanicsParticipant(solver, load, rho), BiologyParticipant(other, rho),
                    t, CouplingConfig(), rho0=rho)  # fmt: skip
    with pytest.raises(ParticipantConfigError, match="the biology n = 3.0, rho_ref = 1000.0"):
        MonolithicSolver(solver, other, load, rho)

    def run(load_fn):
        mech = MechanicsParticipant(solver, load_fn, rho)
        return run_coupled(mech, BiologyParticipant(PARAMS, rho), t, CouplingConfig(), rho0=rho)

    # at once, not after six halvings of the step
    with pytest.raises(ParticipantConfigError, match=r"load\(t=0.1\) = \(nan, -90.0\)"):
        run(lambda t: (float("nan"), -90.0))
    with pytest.raises(ParticipantConfigError, match=r"must return \(force_N, angle_deg\)"):
        run(lambda t: 100.0)

    class NanMechanics(MechanicsParticipant):
        def get_outputs(self):
            out = dict(super().get_outputs())
            out["psi"] = np.full(n, np.nan)
            return out

    with pytest.raises(StepFailedError, match=r"mechanics: output psi\[0\] = nan is not finite"):
        run_coupled(NanMechanics(solver, load, rho), BiologyParticipant(PARAMS, rho), t,
                    CouplingConfig(), rho0=rho, psi0=np.zeros(n))  # fmt: skip
