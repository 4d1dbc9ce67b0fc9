"""Outputs in Initialization Mode (the InitialUnknowns) and a host that reads them there."""

from __future__ import annotations

import numpy as np
import pytest

pytestmark = pytest.mark.fmu

H = 0.05
LOAD = 1700.0


def _init_outputs(f, base: str) -> np.ndarray:
    return np.array([v for v in f.slave.getReal(f.array_vrs(base))])


def test_outputs_finite_in_initialization_mode(open_fmu):
    m, b = open_fmu("Mechanics", "m"), open_fmu("Biology", "b")
    for f in (m, b):
        f.slave.setupExperiment(startTime=0.0)
        f.slave.enterInitializationMode()
    outputs = {f: [v.name for v in f.md.modelVariables if v.causality == "output"] for f in (m, b)}
    for f, names in outputs.items():
        got = f.get(names)
        assert np.isfinite(got).all(), [n for n, x in zip(names, got, strict=True) if np.isnan(x)]
    # unloaded femur: no strain; biology: rho = rho_initial everywhere
    assert np.all(m.get_array("psi") == 0.0)
    np.testing.assert_array_equal(b.get_array("rho"), b.get(["rho_initial"])[0])
    # outputs follow what is set in Initialization Mode
    m.set(load=LOAD)
    b.set(rho_initial=900.0)
    psi0 = m.get_array("psi")
    assert psi0.max() > 0 and np.isfinite(psi0).all()
    assert np.all(b.get_array("rho") == 900.0)
    b.set_array("psi", psi0)
    stim = b.get(["zone1.stimulus"])[0]
    assert stim > 0
    for f in (m, b):
        f.slave.exitInitializationMode()
    # the end of initialization keeps what was computed for the same inputs
    np.testing.assert_array_equal(m.get_array("psi"), psi0)
    assert b.get(["zone1.stimulus"])[0] == stim


def test_initialization_outputs_equal_those_after_exit(open_fmu):
    """Reading in Initialization Mode changes nothing: same outputs as a host that doesn't."""
    a, r = open_fmu("Mechanics", "reads"), open_fmu("Mechanics", "plain")
    a.slave.setupExperiment(startTime=0.0)
    a.slave.enterInitializationMode()
    a.get_array("psi")  # solved unloaded
    a.set(load=LOAD)
    a.get_array("psi")  # solved again, loaded
    a.slave.exitInitializationMode()
    r.init(load=LOAD)
    names = ["psi[1]", "psi[40]", "zone1.von_mises", "head_displacement.y"]
    np.testing.assert_allclose(a.get(names), r.get(names), rtol=1e-10, atol=0)
    for f in (a, r):
        f.slave.doStep(0.0, H)
    np.testing.assert_allclose(a.get(names), r.get(names), rtol=1e-10, atol=0)


def test_bad_parameter_in_initialization_mode_is_an_error_not_nan(open_fmu):
    from fmpy.fmi1 import FMICallException

    b = open_fmu("Biology", "bad")
    b.slave.setupExperiment(startTime=0.0)
    b.slave.enterInitializationMode()
    b.set(rho_min=2000.0)  # above rho_max: BiologyParams refuses it
    with pytest.raises(FMICallException):
        b.get(["rho[1]"])
    b.set(rho_min=100.0)
    assert np.isfinite(b.get(["rho[1]"])[0])


def _fmpy_jacobi(open_fmu, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """Loose Jacobi through fmpy, ordered as libcosim's fixed-step algorithm."""
    m, b = open_fmu("Mechanics", "jm"), open_fmu("Biology", "jb")
    for f in (m, b):
        f.slave.setupExperiment(startTime=0.0)
        f.slave.enterInitializationMode()
    m.set(load=LOAD)
    m.set_array("rho", b.get_array("rho"))
    b.set_array("psi", m.get_array("psi"))
    for f in (m, b):
        f.slave.exitInitializationMode()
    for k in range(steps):
        for f in (m, b):
            f.slave.doStep(k * H, H)
        psi, rho = m.get_array("psi"), b.get_array("rho")
        m.set_array("rho", rho)
        b.set_array("psi", psi)
    return psi, rho


def test_libcosim_connected_node_by_node_from_the_start(built, open_fmu):
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimObserver import CosimObserver
    from libcosimpy.CosimSlave import CosimLocalSlave

    steps = 4
    ex = CosimExecution.from_step_size(int(round(H * 1e9)))
    obs = CosimObserver.create_last_value()
    ex.add_observer(obs)
    mi = ex.add_local_slave(CosimLocalSlave(fmu_path=str(built.mechanics), instance_name="M"))
    bi = ex.add_local_slave(CosimLocalSlave(fmu_path=str(built.biology), instance_name="B"))
    probe_m, probe_b = open_fmu("Mechanics", "probe_m"), open_fmu("Biology", "probe_b")
    psi_m, rho_m = probe_m.array_vrs("psi"), probe_m.array_vrs("rho")
    psi_b, rho_b = probe_b.array_vrs("psi"), probe_b.array_vrs("rho")
    for i in range(len(psi_m)):
        assert ex.connect_real_variables(mi, psi_m[i], bi, psi_b[i]) == 0  # C status
        assert ex.connect_real_variables(bi, rho_b[i], mi, rho_m[i]) == 0
    ex.real_initial_value(mi, probe_m.vr["load"], LOAD)
    assert ex.step(steps)
    psi = np.array(obs.last_real_values(mi, psi_m))
    rho = np.array(obs.last_real_values(bi, rho_b))
    assert np.isfinite(psi).all() and np.isfinite(rho).all()
    psi_ref, rho_ref = _fmpy_jacobi(open_fmu, steps)
    # the same loose Jacobi; only the Newton starts and factorizations may differ, so the
    # two agree to a few times the mechanics' Newton tolerance (rtol 1e-8): psi directly,
    # rho through four biology steps fed by that psi (seen: 4.1e-9 and 5.8e-9)
    np.testing.assert_allclose(psi, psi_ref, rtol=3e-8, atol=1e-10 * psi_ref.max())
    np.testing.assert_allclose(rho, rho_ref, rtol=3e-8, atol=0)
    assert np.abs(rho - rho[0]).max() > 0  # the density moved
