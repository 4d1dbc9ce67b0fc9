"""Mechanics.fmu parameter ``warm_start`` (0 = state, 1 = latest), coarse healthy femur."""

from __future__ import annotations

import io

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

pytestmark = pytest.mark.fmu

STATE, LATEST = 0, 1


def rho_field(n: int, scale: float = 1.0) -> np.ndarray:
    return scale * (800.0 + 300.0 * np.sin(np.linspace(0.0, 7.0, n)))


def init_mechanics(m, mode: int, **inputs) -> None:
    m.slave.setupExperiment(startTime=0.0)
    m.slave.enterInitializationMode()
    m.slave.setInteger([m.vr["warm_start"]], [mode])
    for k, v in inputs.items():
        if np.ndim(v):
            m.set_array(k, v)
        else:
            m.set(**{k: v})
    m.slave.exitInitializationMode()


def state_u(m, state) -> np.ndarray:
    """The displacement a state carries (from its serialized form)."""
    data = m.slave.serializeFMUstate(state)
    with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as z:
        return np.array(z["u"])


def newton_iterations(m) -> int:
    return int(m.get(["newton_iterations"])[0])


# ---------------------------------------------------------------- the parameter
def test_warm_start_parameter_is_described_with_default_state(open_fmu):
    m = open_fmu("Mechanics")
    v = {x.name: x for x in m.md.modelVariables}["warm_start"]
    assert (v.type, v.causality, v.variability) == ("Integer", "parameter", "fixed")
    assert (v.start, v.min, v.max) == ("0", "0", "1")
    assert "0 = state" in v.description and "1 = latest" in v.description
    # value references of the MechanicsConfig Integer parameters come first, unchanged;
    # only the choice of the directional derivative and the result files' timing were
    # registered after it
    ints = [x for x in m.md.modelVariables if x.type == "Integer"]
    names = [x.name for x in ints[-3:]]
    assert names == ["warm_start", "directional_derivative", "result_when"]
    m.init()
    assert m.slave.getInteger([m.vr["warm_start"]]) == [0]


def test_bad_warm_start_value_is_an_error_naming_it(open_fmu, capsys):
    m = open_fmu("Mechanics")
    m.slave.setupExperiment(startTime=0.0)
    m.slave.enterInitializationMode()
    for bad in (2, -1):
        with pytest.raises(FMICallException) as e:
            m.slave.setInteger([m.vr["warm_start"]], [bad])
        assert int(e.value.status) == 3  # fmi2Error
        out = capsys.readouterr().out
        assert "warm_start" in out and "0 = state, 1 = latest" in out
    assert m.slave.getInteger([m.vr["warm_start"]]) == [0]  # nothing stored
    m.slave.setInteger([m.vr["warm_start"]], [1])
    m.slave.exitInitializationMode()
    m.slave.doStep(0.0, 0.05)
    with pytest.raises(FMICallException):  # fixed after initialization
        m.slave.setInteger([m.vr["warm_start"]], [0])


# ---------------------------------------------------------------- latest mode
def test_latest_restore_then_step_gives_the_converged_solution_of_the_restored_inputs(
    built, open_fmu
):
    """After setFMUstate in latest mode: the state's values are back, the step converges."""
    from mechanics.solver import MechanicsSolver

    m = open_fmu("Mechanics")
    n = len(m.array_vrs("rho"))
    init_mechanics(m, LATEST, rho=rho_field(n), load=800.0)
    m.slave.doStep(0.0, 0.05)
    psi_s, u_s = m.get_array("psi"), None
    state = m.slave.getFMUstate()
    u_s = state_u(m, state)
    # a different step moves the latest solution and the factorization away
    m.set(load=2200.0)
    m.set_array("rho", rho_field(n, 0.8))
    m.slave.doStep(0.05, 0.05)
    m.slave.setFMUstate(state)
    # time, inputs, outputs and the state's displacement are the state's
    assert m.get(["load"])[0] == 800.0
    assert np.array_equal(m.get_array("rho"), rho_field(n))
    assert np.array_equal(m.get_array("psi"), psi_s)
    again = m.slave.getFMUstate()
    assert np.array_equal(state_u(m, again), u_s)
    m.slave.freeFMUstate(again)
    with pytest.raises(FMICallException):
        m.slave.doStep(0.1, 0.05)  # the time is the state's 0.05
    # step with new inputs: the converged solution of those inputs
    rho_x = rho_field(n, 1.1)
    m.set(load=1500.0)
    m.set_array("rho", rho_x)
    m.slave.doStep(0.05, 0.05)
    s = MechanicsSolver(built.tmesh, built.mechanics_config)
    ref = s.solve(rho_x, 1500.0, -90.0).u  # cold, in process
    want = s.psi_nodal(ref)
    got = m.get_array("psi")
    # both within the Newton tolerance (rtol 1e-8 on the residual) of the same solution
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * np.max(want))
    zone = m.get(["zone1.von_mises"])[0]
    assert zone == pytest.approx(s.outputs(ref, rho_x)["zone_von_mises"]["zone1"], rel=1e-6)
    m.slave.freeFMUstate(state)


def test_latest_keeps_the_latest_solution_as_newton_start(open_fmu):
    """Repeat a restored step with the same inputs: latest starts at the answer."""
    runs = {}
    for mode in (STATE, LATEST):
        m = open_fmu("Mechanics", f"m{mode}")
        n = len(m.array_vrs("rho"))
        init_mechanics(m, mode, rho=rho_field(n), load=600.0)
        state = m.slave.getFMUstate()
        its, psis = [], []
        for _ in range(2):
            m.slave.setFMUstate(state)
            m.set(load=1800.0)
            m.set_array("rho", rho_field(n, 1.05))
            m.slave.doStep(0.0, 0.05)
            its.append(newton_iterations(m))
            psis.append(m.get_array("psi"))
        m.slave.freeFMUstate(state)
        runs[mode] = (its, psis)
    its, psis = runs[STATE]
    assert its[0] == its[1] >= 2 and np.array_equal(psis[0], psis[1])  # bit for bit
    its_l, psis_l = runs[LATEST]
    assert its_l[0] == its[0] and np.array_equal(psis_l[0], psis[0])  # same first solve
    assert its_l[1] <= 1  # Newton starts at the solution of these very inputs
    np.testing.assert_allclose(psis_l[1], psis[1], rtol=0, atol=1e-8 * np.max(psis[1]))


def test_latest_state_serialized_continues_identically_in_a_fresh_instance(open_fmu):
    """A deserialized state is a checkpoint: restored exactly, also in latest mode."""
    a = open_fmu("Mechanics", "a")
    n = len(a.array_vrs("rho"))
    init_mechanics(a, LATEST, rho=rho_field(n), load=900.0)
    a.set(load=1400.0)
    a.slave.doStep(0.0, 0.05)
    data = a.slave.serializeFMUstate(a.slave.getFMUstate())
    fresh = open_fmu("Mechanics", "fresh")
    fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(data))
    assert fresh.slave.getInteger([fresh.vr["warm_start"]]) == [LATEST]  # part of the state
    for f in (a, fresh):
        f.set(load=1700.0)
        f.set_array("rho", rho_field(n, 0.95))
        f.slave.doStep(0.05, 0.05)
    assert np.array_equal(a.get_array("psi"), fresh.get_array("psi"))
    # an initialized fresh instance (it has its own initial solve) restores exactly too
    b = open_fmu("Mechanics", "b")
    init_mechanics(b, LATEST)
    b.slave.setFMUstate(b.slave.deSerializeFMUstate(data))
    b.set(load=1700.0)
    b.set_array("rho", rho_field(n, 0.95))
    b.slave.doStep(0.05, 0.05)
    assert np.array_equal(a.get_array("psi"), b.get_array("psi"))


def test_latest_coupled_run_equals_in_process_latest(built):
    """Coarse femur, 3 growth steps: FMU latest vs in-process latest, same master."""
    from mechanics.activities import LoadConfig, load_at
    from mechanics.solver import MechanicsSolver
    from orchestrator.convergence import ConvergenceMeasure
    from orchestrator.coupling import CouplingConfig, TimeConfig, run_coupled
    from orchestrator.participants import (
        BiologyParticipant,
        MechanicsParticipant,
        biology_fmu,
        mechanics_fmu,
    )

    lc = LoadConfig(kind="growth")

    def load(t: float) -> tuple[float, float]:
        f, ang = load_at(t, lc)
        return float(f), float(ang)

    cfg = CouplingConfig(
        measures=(
            ConvergenceMeasure(field="rho", kind="relative", tol=1e-7),
            ConvergenceMeasure(field="psi", kind="relative", tol=1e-7),
        ),
        acceleration="iqn_ils",
        initial_jacobian="local",
        max_iterations=100,
    )
    tc = TimeConfig(t_end=0.15, dt=0.05)
    solver = MechanicsSolver(built.tmesh, built.mechanics_config)
    rho0 = np.full(solver.n_coupling, built.biology_params.rho_ref)
    ri = run_coupled(
        MechanicsParticipant(solver, load, rho0, warm_start="latest"),
        BiologyParticipant(built.biology_params, rho0),
        tc,
        cfg,
        rho0=rho0,
    )
    M = mechanics_fmu(str(built.mechanics), load)  # default: latest
    B = biology_fmu(str(built.biology))
    try:
        assert M.fmu.getInteger([M._byname["warm_start"].valueReference]) == [LATEST]
        rf = run_coupled(M, B, tc, cfg, rho0=rho0)
    finally:
        M.terminate()
        B.terminate()
    assert min(ri.iterations) >= 3  # rolled back by FMU state at every iteration
    assert np.all(np.abs(rf.iterations - ri.iterations) <= 1), (rf.iterations, ri.iterations)
    np.testing.assert_allclose(rf.final["rho"], ri.final["rho"], rtol=1e-8, atol=0)
    np.testing.assert_allclose(
        rf.final["psi"], ri.final["psi"], rtol=0, atol=1e-7 * np.max(ri.final["psi"])
    )


# ---------------------------------------------------------------- cheap states
def test_state_defers_the_post_processing_and_restores_it(open_fmu):
    """getFMUstate does not compute the on-demand outputs; a restore computes them on read."""
    zone = ["zone1.von_mises", "zone3.strain", "head_displacement.y", "max_von_mises"]
    a = open_fmu("Mechanics", "a")
    n = len(a.array_vrs("rho"))
    init_mechanics(a, LATEST, rho=rho_field(n), load=700.0)
    a.set(load=1600.0)
    a.slave.doStep(0.0, 0.05)
    state = a.slave.getFMUstate()
    data = bytes(a.slave.serializeFMUstate(state))
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        assert np.array_equal(z["pending.rho"], rho_field(n))  # outputs not computed yet
    a.set(load=300.0)
    a.set_array("rho", rho_field(n, 0.7))  # after the step: not the outputs' density
    want = a.get(zone)  # computed now, with the step's density
    a.slave.doStep(0.05, 0.05)
    assert not np.array_equal(a.get(zone), want)
    a.slave.setFMUstate(state)
    assert np.array_equal(a.get(zone), want)
    fresh = open_fmu("Mechanics", "fresh")
    fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(data))
    assert np.array_equal(fresh.get(zone), want)
    # a state taken after the outputs were read carries them, nothing pending
    again = a.slave.getFMUstate()
    with np.load(io.BytesIO(bytes(a.slave.serializeFMUstate(again))), allow_pickle=False) as z:
        assert z["pending.rho"].size == 0
    a.slave.freeFMUstate(again)
    a.slave.freeFMUstate(state)


def test_zone_outputs_read_alone_are_computed_on_the_zones_and_equal_the_full_ones(open_fmu):
    """Reading only zone values computes them on the zone elements; the rest stays pending."""
    zones = ["zone1.von_mises", "zone1.strain", "zone1.psi", "zone3.von_mises", "zone3.strain"]
    rest = ["max_von_mises", "head_displacement.y"]
    a, b = open_fmu("Mechanics", "zones"), open_fmu("Mechanics", "full")
    n = len(a.array_vrs("rho"))
    for m in (a, b):
        init_mechanics(m, LATEST, rho=rho_field(n), load=700.0)
        m.set(load=1600.0)
        m.slave.doStep(0.0, 0.05)
    alone = a.get(zones)  # zone values only: the zone elements
    state = a.slave.getFMUstate()
    with np.load(io.BytesIO(bytes(a.slave.serializeFMUstate(state))), allow_pickle=False) as z:
        assert z["pending.rho"].size == n  # the other outputs are still pending
    a.slave.freeFMUstate(state)
    full = b.get(zones + rest)  # the whole post-processing
    np.testing.assert_allclose(alone, full[: len(zones)], rtol=1e-10, atol=0)
    assert np.all(alone > 0)
    # the rest computed later; the zone values already read do not change
    np.testing.assert_allclose(a.get(rest), full[len(zones) :], rtol=1e-12, atol=0)
    assert np.array_equal(a.get(zones), alone)
    # the next step: the zone values of the new solution
    for m in (a, b):
        m.set(load=900.0)
        m.slave.doStep(0.05, 0.05)
    np.testing.assert_allclose(a.get(zones), b.get(zones + rest)[: len(zones)], rtol=1e-10)
    assert not np.allclose(a.get(zones), alone)


# ---------------------------------------------------------------- cost counters
def test_factorization_counters_count_and_are_not_rolled_back(open_fmu):
    m = open_fmu("Mechanics", "counters")
    v = {x.name: x for x in m.md.modelVariables}
    for name in ("factorizations", "factorization_time"):
        assert (v[name].type, v[name].causality) == ("Real", "output")
    n = len(m.array_vrs("rho"))
    init_mechanics(m, STATE, rho=rho_field(n), load=600.0)
    n0, t0 = m.get(["factorizations", "factorization_time"])
    assert n0 >= 1 and t0 > 0.0  # the initial cold solve factorized
    state = m.slave.getFMUstate()
    m.set(load=1800.0)
    m.set_array("rho", rho_field(n, 1.3))
    m.slave.doStep(0.0, 0.05)
    n1, t1 = m.get(["factorizations", "factorization_time"])
    assert n1 > n0 and t1 > t0  # a large change of density and load: refactorized
    m.slave.setFMUstate(state)  # a restore does not roll the cost counters back
    n2, t2 = m.get(["factorizations", "factorization_time"])
    assert n2 >= n1 and t2 >= t1
    m.slave.freeFMUstate(state)


def test_state_carries_the_refresh_counters_and_a_fresh_instance_takes_them(open_fmu):
    """The refresh rules depend on the counters of past solves: a serialized state carries
    them (``factor.counters``), so a resumed instance decides its next refresh as the
    uninterrupted one; bad counters are refused with a message naming them."""
    a = open_fmu("Mechanics", "cnt")
    n = len(a.array_vrs("rho"))
    init_mechanics(a, LATEST, rho=rho_field(n), load=700.0)
    a.set(load=1600.0)
    a.slave.doStep(0.0, 0.05)
    data = bytes(a.slave.serializeFMUstate(a.slave.getFMUstate()))
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        assert z["factor.counters"].shape == (2,)
        fields = {k: z[k] for k in z.files}

    def with_counters(c) -> bytes:
        fields["factor.counters"] = np.array(c, dtype=float)
        buf = io.BytesIO()
        np.savez(buf, **fields)
        return buf.getvalue()

    fresh = open_fmu("Mechanics", "cnt2")
    init_mechanics(fresh, LATEST, rho=rho_field(n), load=700.0)
    fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(with_counters([3, 5])))
    again = bytes(fresh.slave.serializeFMUstate(fresh.slave.getFMUstate()))
    with np.load(io.BytesIO(again), allow_pickle=False) as z:
        assert z["factor.counters"].tolist() == [3.0, 5.0]
    with pytest.raises(FMICallException):
        fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(with_counters([1, -2])))


def test_a_repeated_problem_does_no_work_also_after_a_deserialized_restore(open_fmu):
    """The same inputs again from the accepted solution: 0 Newton iterations, the same psi.

    The master starts a step at the last input of the previous one, so at an unchanged
    load the first mechanics step repeats the last one. The state carries the digest of
    the last accepted solve (``factor.accepted``): a fresh instance restored from a
    serialized state skips that repetition as the live one does; a bad digest is an error.
    """
    a = open_fmu("Mechanics", "acc")
    n = len(a.array_vrs("rho"))
    init_mechanics(a, LATEST, rho=rho_field(n), load=900.0)
    a.set(load=1400.0)
    a.set_array("rho", rho_field(n, 1.02))
    a.slave.doStep(0.0, 0.05)
    assert newton_iterations(a) >= 1
    psi1 = a.get_array("psi")
    data = bytes(a.slave.serializeFMUstate(a.slave.getFMUstate()))
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        assert z["factor.accepted"].shape == (20,)
        fields = {k: z[k] for k in z.files}
    a.slave.doStep(0.05, 0.05)  # same inputs
    assert newton_iterations(a) == 0
    assert np.array_equal(a.get_array("psi"), psi1)
    fresh = open_fmu("Mechanics", "acc2")
    fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(data))
    fresh.slave.doStep(0.05, 0.05)
    assert newton_iterations(fresh) == 0
    assert np.array_equal(fresh.get_array("psi"), psi1)
    # another load is another problem
    fresh.set(load=1500.0)
    fresh.slave.doStep(0.1, 0.05)
    assert newton_iterations(fresh) >= 1
    fields["factor.accepted"] = np.arange(5, dtype=np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **fields)
    with pytest.raises(FMICallException):
        fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(buf.getvalue()))


# ---------------------------------------------------------------- without restores
def _plain_run(open_fmu, mode: int, steps: int, tag: str):
    """Mechanics.fmu through fmpy with no state call: a density that changes every step."""
    m = open_fmu("Mechanics", f"m{tag}")
    n = len(m.array_vrs("rho"))
    init_mechanics(m, mode, load=1700.0, rho=rho_field(n))
    psi = []
    for k in range(steps):
        m.set_array("rho", rho_field(n, 1.0 + 0.03 * (k + 1)))
        m.slave.doStep(k * 0.05, 0.05)
        psi.append(m.get_array("psi"))
    return np.array(psi), m.get(["factorizations"])[0]


def _slave(instance: str):
    import gc

    from fmus.base import VectorSlave

    (slave,) = [
        o
        for o in gc.get_objects()
        if isinstance(o, VectorSlave) and getattr(o, "instance_name", None) == instance
    ]
    return slave


def test_latest_without_restores_changes_only_the_refresh_rule(open_fmu):
    """warm_start = 1 acts at every step, not only after restores (documented): one kept
    factorization and the refresh rules on; the Newton start is the same (no restore), so
    the results stay within the Newton tolerance of warm_start = 0."""
    from mechanics.linalg import EXCESS_REFRESH, LATEST_REFRESH

    p0, f0 = _plain_run(open_fmu, STATE, 10, "0")
    p1, f1 = _plain_run(open_fmu, LATEST, 10, "1")
    for tag, policy in (("0", (4, 0, 0)), ("1", (1, LATEST_REFRESH, EXCESS_REFRESH))):
        cache = _slave(f"m{tag}").solver.factor_cache
        assert (cache.keep, cache.refresh, cache.excess_refresh) == policy, tag
    # here no solve triggers a refresh (equal counts and results on this machine); a
    # solve slower than LATEST_REFRESH chord iterations would factorize again with 1
    assert f1 >= f0
    np.testing.assert_allclose(p1, p0, rtol=0, atol=1e-6 * np.abs(p0).max())


def test_forcing_makes_no_inexact_solve_with_warm_start_0(open_fmu):
    """An FMU stepped alone after a load jump, newton.forcing = 0.1 and warm_start = 0.

    An inexact solve would be accurate only to 0.1 of the jump's residual (about 11 %
    in the head displacement here), and the next step with the same inputs would keep
    that answer; with warm_start = 0 every solve is exact, so the equilibrium is the
    one of newton.forcing = 0 at every step.
    """
    runs = {}
    for forcing in (0.0, 0.1):
        m = open_fmu("Mechanics", f"f{forcing}")
        m.slave.setupExperiment(startTime=0.0)
        m.slave.enterInitializationMode()
        m.set(**{"newton.forcing": forcing, "load": 100.0})
        m.slave.exitInitializationMode()
        out = []
        for k in range(3):
            m.set(load=1700.0)
            m.slave.doStep(0.05 * k, 0.05)
            out.append(m.get(["head_displacement.y", "max_von_mises"]))
        runs[forcing] = np.array(out)
    np.testing.assert_allclose(runs[0.1], runs[0.0], rtol=1e-7)
