"""Mechanics.fmu and Biology.fmu built at the coarse size, driven through importers."""

from __future__ import annotations

import sys

import numpy as np
import pytest
from conftest import validate_fmu_quickly
from fmpy.fmi1 import FMICallException

pytestmark = pytest.mark.fmu


def status_of(exc: FMICallException) -> int:
    return int(exc.status)


def rho_field(n: int) -> np.ndarray:
    return 800.0 + 300.0 * np.sin(np.linspace(0.0, 7.0, n))


# ---------------------------------------------------------------- model description
def test_both_fmus_validate_without_problems(built):
    assert validate_fmu_quickly(built.mechanics) == []
    assert validate_fmu_quickly(built.biology) == []


@pytest.mark.slow
def test_both_fmus_validate_with_every_name_parsed(built):
    """fmpy's full validation (every name through its grammar: about 1 min of CPU); the
    default test above parses one name per pattern."""
    from fmpy.validation import validate_fmu

    assert validate_fmu(str(built.mechanics)) == []
    assert validate_fmu(str(built.biology)) == []


def test_quick_validation_finds_bad_and_repeated_names():
    import fmpy.validation as fv
    from fmpy.model_description import ModelDescription, ScalarVariable

    md = ModelDescription()
    md.variableNamingConvention = "structured"
    for i, name in enumerate(["rho[1]", "rho[2]", "1bad[3]", "psi[4]", "psi[4]"]):
        md.modelVariables.append(ScalarVariable(name=name, valueReference=i))
    captured = {}

    def fake_validate(path):  # what validate_fmu_quickly hands to fmpy's name check
        captured["problems"] = fv._validate_variable_names(md)
        return captured["problems"]

    real = fv.validate_fmu
    fv.validate_fmu = fake_validate
    try:
        problems = validate_fmu_quickly("unused.fmu")
    finally:
        fv.validate_fmu = real
    assert any("'psi[4]' is not unique" in p for p in problems), problems
    assert any("1bad[3]" in p for p in problems), problems
    assert not any("rho[" in p for p in problems), problems


def test_interfaces_share_n_and_node_order(built, open_fmu):
    from mechanics.solver import MechanicsSolver

    m, b = open_fmu("Mechanics"), open_fmu("Biology")
    n = MechanicsSolver(built.tmesh, built.mechanics_config).n_coupling
    for f, names in ((m, ("rho", "psi")), (b, ("psi", "rho"))):
        for base in names:
            assert [f"{base}[{i}]" in f.vr for i in (1, n)] == [True, True]
            assert f"{base}[{n + 1}]" not in f.vr and f"{base}[0]" not in f.vr
    c_m = np.load(built.unzipped["Mechanics"] / "resources/model/coupling.npz")
    c_b = np.load(built.unzipped["Biology"] / "resources/model/coupling.npz")
    assert np.array_equal(c_m["nodes"], c_b["nodes"])
    mv = {v.name: v for v in m.md.modelVariables}
    assert mv["rho[1]"].unit == "kg/m3" and mv["psi[1]"].unit == "MPa"
    assert mv["load"].unit == "N" and mv["load_angle"].start == "-90.0"
    assert all(v.description for v in m.md.modelVariables + b.md.modelVariables)
    outs = [v for v in m.md.modelVariables if v.causality == "output"]
    assert {v.name for v in outs} >= {"zone1.von_mises", "zone3.strain", "zone1.psi"}
    assert len(m.md.initialUnknowns) == len(outs)
    assert m.md.coSimulation.canGetAndSetFMUstate and m.md.coSimulation.canSerializeFMUstate


def test_every_output_is_defined_after_initialization(open_fmu):
    for name in ("Mechanics", "Biology"):
        f = open_fmu(name)
        f.init()
        outs = [v.name for v in f.md.modelVariables if v.causality == "output"]
        assert np.isfinite(f.get(outs)).all(), name


# ---------------------------------------------------------------- numerics equality
def test_mechanics_outputs_equal_in_process_solver(built, open_fmu):
    from mechanics.solver import MechanicsSolver

    s = MechanicsSolver(built.tmesh, built.mechanics_config)
    rho = rho_field(s.n_coupling)
    m = open_fmu("Mechanics")
    m.init(rho=rho, load=1200.0, load_angle=-80.0)
    m.set(load=2300.0)
    m.slave.doStep(0.0, 0.05)
    u0 = s.solve(rho, 1200.0, -80.0).u
    sol = s.solve(rho, 2300.0, -80.0, u0=u0)
    ref = s.outputs(sol.u, rho)
    zref = s.zone_outputs(sol.u, rho)
    np.testing.assert_allclose(m.get_array("psi"), ref["psi_nodal"], rtol=1e-12, atol=0)
    for z in ("zone1", "zone3"):
        # zone values read alone: computed on the zone elements (zone_outputs); the full
        # post-processing solves the plane-stress stretch on every element at once, so
        # its zone averages agree to the stretch's tolerance, not bit for bit
        got = m.get([f"{z}.von_mises", f"{z}.strain", f"{z}.psi"])
        want = [zref["zone_von_mises"][z], zref["zone_strain_eq"][z], zref["zone_psi"][z]]
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0)
        full = [ref["zone_von_mises"][z], ref["zone_strain_eq"][z], ref["zone_psi"][z]]
        np.testing.assert_allclose(got, full, rtol=1e-10, atol=0)
    np.testing.assert_allclose(
        m.get(["head_displacement.x", "head_displacement.y"]), ref["load_displacement"], rtol=1e-12
    )
    assert ref["zone_von_mises"]["zone1"] > 0.1  # a loaded femur, not a trivial zero


def test_biology_outputs_equal_in_process_step(built, open_fmu):
    import biology

    b = open_fmu("Biology")
    n = len(b.array_vrs("psi"))
    psi = 0.02 * (1.0 + np.cos(np.linspace(0.0, 5.0, n)))
    b.init(psi=psi)
    rho = np.full(n, built.biology_params.rho_ref)
    for k in range(3):
        b.slave.doStep(0.05 * k, 0.05)
        rho = biology.step(rho, psi, 0.05, built.biology_params).rho
    np.testing.assert_allclose(b.get_array("rho"), rho, rtol=1e-12, atol=0)
    c = np.load(b.slave.unzipDirectory + "/resources/model/coupling.npz")
    w = {z: c[f"w_{z}"] for z in ("zone1", "zone3")}
    want = biology.zone_averages(rho, w)
    np.testing.assert_allclose(
        b.get(["zone1.rho", "zone3.rho"]), [want["zone1"], want["zone3"]], rtol=1e-12
    )


# ---------------------------------------------------------------- state
def test_step_save_step_restore_step_is_bit_identical(open_fmu):
    m = open_fmu("Mechanics")
    n = len(m.array_vrs("rho"))
    m.init(rho=rho_field(n), load=800.0)
    m.slave.doStep(0.0, 0.05)
    state = m.slave.getFMUstate()
    m.set(load=1900.0)
    m.set_array("rho", rho_field(n) * 1.1)
    m.slave.doStep(0.05, 0.05)
    first = m.get_array("psi")
    m.slave.setFMUstate(state)
    assert m.get(["load"])[0] == 800.0  # inputs are part of the state
    m.set(load=1900.0)
    m.set_array("rho", rho_field(n) * 1.1)
    m.slave.doStep(0.05, 0.05)  # the restored time is 0.05
    assert np.array_equal(m.get_array("psi"), first)
    m.slave.freeFMUstate(state)


def test_serialized_state_continues_identically_in_a_fresh_instance(open_fmu):
    for name, inputs, change in (
        ("Mechanics", {"load": 1000.0}, {"load": 1500.0}),
        ("Biology", {}, None),
    ):
        a = open_fmu(name, "a")
        n = len(a.array_vrs("rho"))
        if name == "Biology":
            inputs = {"psi": np.full(n, 0.015)}
        a.init(**inputs)
        a.slave.doStep(0.0, 0.05)
        data = a.slave.serializeFMUstate(a.slave.getFMUstate())
        fresh = open_fmu(name, "fresh")
        fresh.slave.setFMUstate(fresh.slave.deSerializeFMUstate(data))
        for f in (a, fresh):
            if change:
                f.set(**change)
            f.slave.doStep(0.05, 0.05)
        out = "psi" if name == "Mechanics" else "rho"
        assert np.array_equal(a.get_array(out), fresh.get_array(out)), name


def test_a_state_passed_itself_to_free_is_freed(open_fmu):
    """fmusim 0.0.39 calls fmi2FreeFMUstate with the state, not its address."""
    import ctypes

    m = open_fmu("Mechanics", "free")
    m.init(load=1000.0)
    # a prototype of its own (fmpy's function object keeps its argtypes)
    addr = ctypes.cast(m.slave.dll.fmi2FreeFMUstate, ctypes.c_void_p).value
    free = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)(addr)
    for _ in range(3):  # freed each time: no crash, and a new state can be taken
        state = m.slave.getFMUstate()
        assert free(m.slave.component, state.value) == 0
    kept = m.slave.getFMUstate()
    m.slave.doStep(0.0, 0.05)
    after = m.get_array("psi")
    m.slave.setFMUstate(kept)
    holder = ctypes.c_void_p(kept.value)
    assert free(m.slave.component, ctypes.addressof(holder)) == 0  # the usual form
    assert holder.value is None
    m.slave.doStep(0.0, 0.05)
    assert np.array_equal(m.get_array("psi"), after)


def test_a_null_or_freed_state_is_refused_and_the_instance_goes_on(open_fmu, capsys):
    """The state calls check that the state is one handed out and not freed.

    Before, serializing a NULL state was a fatal error of the instance, serializing or
    freeing a freed one read freed memory (a segmentation fault of the host).
    """
    import ctypes

    m = open_fmu("Mechanics", "stale")
    m.init(load=1000.0)
    psi0 = m.get_array("psi")

    def fn(name, *argtypes):  # a prototype of its own, no fmpy status check
        addr = ctypes.cast(getattr(m.slave.dll, name), ctypes.c_void_p).value
        return ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, *argtypes)(addr)

    size = fn("fmi2SerializedFMUstateSize", ctypes.c_void_p, ctypes.POINTER(ctypes.c_size_t))
    serialize = fn("fmi2SerializeFMUstate", ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t)
    set_state = fn("fmi2SetFMUstate", ctypes.c_void_p)
    free = fn("fmi2FreeFMUstate", ctypes.c_void_p)
    state = m.slave.getFMUstate()
    stale = state.value
    m.slave.freeFMUstate(state)
    n, buf = ctypes.c_size_t(0), ctypes.create_string_buffer(64)
    for st in (None, stale):
        assert size(m.slave.component, st, ctypes.byref(n)) == 3
        assert serialize(m.slave.component, st, buf, 64) == 3
        assert set_state(m.slave.component, st) == 3
    holder = ctypes.c_void_p(stale)
    assert free(m.slave.component, ctypes.addressof(holder)) == 3  # freed twice
    out = capsys.readouterr().out
    assert "fmi2SerializeFMUstate: not a state of this FMU" in out
    assert "fmi2SerializedFMUstateSize: NULL argument" in out
    assert "fmi2FreeFMUstate: not a state of this FMU" in out
    # the instance is unharmed: a step, a new state, its bytes
    m.slave.doStep(0.0, 0.05)
    assert np.array_equal(m.get_array("psi"), psi0)
    kept = m.slave.getFMUstate()
    assert len(m.slave.serializeFMUstate(kept)) > 0
    m.slave.freeFMUstate(kept)


def test_instances_in_one_process_are_independent(open_fmu):
    a, b = open_fmu("Mechanics", "a"), open_fmu("Mechanics", "b")
    a.init(load=500.0)
    b.init(load=2500.0)
    a.slave.doStep(0.0, 0.05)
    b.slave.doStep(0.0, 0.05)
    pa, pb = a.get_array("psi"), b.get_array("psi")
    assert pb.max() > 4 * pa.max()
    c = open_fmu("Mechanics", "c")
    c.init(load=500.0)
    c.slave.doStep(0.0, 0.05)
    assert np.array_equal(c.get_array("psi"), pa)


# ---------------------------------------------------------------- errors
def test_bad_inputs_give_error_and_the_fmu_recovers(open_fmu, capsys):
    m = open_fmu("Mechanics")
    n = len(m.array_vrs("rho"))
    m.init(load=1000.0)
    good = m.get_array("psi")
    rho = np.full(n, 800.0)
    rho[6] = -5.0
    with pytest.raises(FMICallException) as e:
        m.set_array("rho", rho)
    assert status_of(e.value) == 3
    assert "rho[7]" in capsys.readouterr().out
    with pytest.raises(FMICallException):
        m.set(load=float("nan"))
    m.set_array("rho", np.full(n, 800.0))
    m.slave.doStep(0.0, 0.05)
    assert np.array_equal(m.get_array("psi"), good)  # nothing bad was stored

    b = open_fmu("Biology")
    b.init()
    for bad in (-1e-3, float("inf")):
        with pytest.raises(FMICallException) as e:
            b.set(**{"psi[3]": bad})
        assert status_of(e.value) == 3
    assert "psi[3]" in capsys.readouterr().out
    b.slave.doStep(0.0, 0.05)


def test_invalid_parameter_is_an_error_at_initialization(open_fmu, capsys):
    b = open_fmu("Biology")
    b.slave.setupExperiment(startTime=0.0)
    b.slave.enterInitializationMode()
    b.set(rho_min=5000.0)
    with pytest.raises(FMICallException) as e:
        b.slave.exitInitializationMode()
    assert status_of(e.value) == 3 and "rho_min" in capsys.readouterr().out
    b.set(rho_min=10.0)
    b.slave.exitInitializationMode()
    b.slave.doStep(0.0, 0.05)


def test_newton_failure_is_a_discard_with_state_unchanged(open_fmu):
    m = open_fmu("Mechanics")
    m.slave.setupExperiment(startTime=0.0)
    m.slave.enterInitializationMode()
    m.slave.setInteger([m.vr["newton.max_iter"], m.vr["newton.max_substeps"]], [2, 1])
    m.slave.exitInitializationMode()
    before = m.get_array("psi")
    m.set(load=3.0e5)
    with pytest.raises(FMICallException) as e:
        m.slave.doStep(0.0, 0.05)
    assert status_of(e.value) == 2
    assert np.array_equal(m.get_array("psi"), before)
    assert m.slave.getRealStatus(2) == 0.0  # fmi2LastSuccessfulTime
    m.set(load=0.0)
    m.slave.doStep(0.0, 0.05)  # same communication point: the time did not advance


def test_calls_out_of_order_give_error_status(open_fmu):
    m = open_fmu("Mechanics")
    with pytest.raises(FMICallException) as e:
        m.slave.doStep(0.0, 0.05)
    assert status_of(e.value) == 3
    m.init()
    with pytest.raises(FMICallException) as e:
        m.slave.doStep(1.0, 0.05)  # wrong current time
    assert status_of(e.value) == 3
    with pytest.raises(FMICallException) as e:
        m.set(**{"psi[1]": 1.0})  # an output
    assert status_of(e.value) == 3
    m.slave.doStep(0.0, 0.05)


# ---------------------------------------------------------------- fmpy simulate_fmu
def test_simulate_mechanics_alone_with_the_walking_load_as_input(built):
    from fmpy import simulate_fmu

    from mechanics.activities import LoadConfig, load_at, peak_force, peak_time

    cfg = LoadConfig(kind="walking")
    t = np.round(np.arange(0.0, cfg.period + 1e-9, 0.01), 10)
    force, angle = load_at(t, cfg)
    signal = np.array(
        list(zip(t, force, angle, strict=True)),
        dtype=[("time", float), ("load", float), ("load_angle", float)],
    )
    res = simulate_fmu(
        str(built.mechanics),
        stop_time=cfg.period,
        step_size=0.05,
        output_interval=0.05,
        input=signal,
        output=["zone1.von_mises", "zone3.von_mises", "max_von_mises"],
    )
    assert res["time"][-1] == pytest.approx(cfg.period, abs=0.051)
    vm1, vm3 = res["zone1.von_mises"], res["zone3.von_mises"]
    assert np.isfinite(vm1).all() and np.isfinite(vm3).all()
    assert 0.5 < vm1.max() < 182.0  # loaded, below cortical yield (docs/model.md)
    # fmpy sets the input at the start of a step; the FMU solves at its end.
    t_peak = res["time"][np.argmax(vm1)]
    assert abs(t_peak - peak_time(cfg)) <= 0.1 + 1e-9
    # the response follows the load: von Mises per newton nearly constant over the cycle
    f_held = np.interp(res["time"] - 0.05, t, force)
    loaded = f_held > 0.3 * peak_force(cfg)
    ratio = vm1[loaded] / f_held[loaded]
    assert ratio.std() / ratio.mean() < 0.2


# ---------------------------------------------------------------- build command
def test_build_fmus_command_builds_a_scenario_variant(tmp_path):
    import argparse
    import zipfile

    from fmpy import simulate_fmu

    from orchestrator.cli import CLIError
    from orchestrator.commands import build_fmus

    p = argparse.ArgumentParser()
    build_fmus.add_arguments(p)
    args = p.parse_args(["example2", "--out", str(tmp_path), "--variant", "fp"])
    assert build_fmus.run(args) == 0
    mech = tmp_path / "Mechanics.fmu"
    assert validate_fmu_quickly(mech) == [] and (tmp_path / "Biology.fmu").is_file()
    # both modelDescriptions carry the scenario's time grid as DefaultExperiment
    from fmpy import read_model_description

    from orchestrator.scenario import load_scenario

    time = load_scenario("example2").time
    for fmu in (mech, tmp_path / "Biology.fmu"):
        de = read_model_description(str(fmu)).defaultExperiment
        assert (float(de.startTime), float(de.stopTime), float(de.stepSize)) == (
            time.t_start,
            time.t_end,
            time.dt,
        ), fmu.name
    with zipfile.ZipFile(mech) as z:
        toml = z.read("resources/model/scenario.toml").decode()
        assert 'variant = "fp"' in toml
        config = z.read("resources/model/fmu_config.toml").decode()
        assert "[mechanics.materials.stem]" in config and "[biology]" in config
        from mechanics import ckernels

        assert f"resources/mechanics/{ckernels.library_path().name}" in z.namelist()
    res = simulate_fmu(
        str(mech),
        stop_time=0.05,
        output_interval=0.05,
        start_values={"load": 1000.0},
        output=["zone2.von_mises", "zone4.von_mises"],
    )
    assert res["zone4.von_mises"][-1] > 0.0
    with pytest.raises(CLIError, match="no-such-scenario"):
        build_fmus.run(p.parse_args(["no-such-scenario", "--out", str(tmp_path)]))


def test_reset_returns_to_a_fresh_instance(open_fmu):
    b = open_fmu("Biology")
    n = len(b.array_vrs("psi"))
    b.init(psi=np.full(n, 0.03))
    b.slave.doStep(0.0, 0.05)
    assert b.get(["rho[1]"])[0] != 800.0
    b.slave.reset()
    b.init()
    assert b.get(["rho[1]", "psi[1]"]).tolist() == [800.0, 0.0]
    b.slave.doStep(0.0, 0.05)


def test_mechanics_fmu_carries_and_uses_the_compiled_kernels(built, tmp_path):
    """The FMU holds the installation's compiled kernels and, in a Python where the
    project is not importable, loads that copy (its log names the kernels in use)."""
    import os
    import subprocess
    import textwrap
    import zipfile
    from pathlib import Path

    from fmus.env import fmu_environment
    from mechanics import ckernels

    lib = ckernels.library_path()
    names = zipfile.ZipFile(built.mechanics).namelist()
    assert f"resources/mechanics/{lib.name}" in names
    assert (built.unzipped["Mechanics"] / "resources/mechanics" / lib.name).read_bytes() == (
        lib.read_bytes()
    )
    script = textwrap.dedent(
        f"""
        import importlib.util, sys
        assert importlib.util.find_spec("mechanics") is None, "the project is importable"
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave
        md = read_model_description({str(built.mechanics)!r})
        messages = []
        s = FMU2Slave(guid=md.guid, unzipDirectory={str(built.unzipped["Mechanics"])!r},
                      modelIdentifier=md.coSimulation.modelIdentifier, instanceName="k",
                      fmiCallLogger=None)
        s.instantiate(loggingOn=True)
        s.setDebugLogging(True, ["logAll"])
        s.setupExperiment(startTime=0.0)
        s.enterInitializationMode()
        s.exitInitializationMode()
        s.terminate()
        s.freeInstance()
        """
    )
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTHON")}
    env.update(fmu_environment())
    proc = subprocess.run(
        [str(Path(sys.base_prefix) / "bin" / "python3"), "-c", script],
        env=env,
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = proc.stdout + proc.stderr
    assert "mechanics kernels: c (" in out, out[-3000:]
    used = out.split("mechanics kernels: c (", 1)[1].split(")", 1)[0]
    assert Path(used).name == lib.name and Path(used).parent.name == "mechanics"
    assert Path(used) != lib  # the FMU's own copy, not the installation's


def test_model_description_is_indented_as_minidom_would_and_the_builder_is_restored(built):
    """The builder's pretty-printing by lxml: the same XML as minidom's, tab-indented."""
    import xml.etree.ElementTree as ET
    import zipfile
    from xml.dom.minidom import parseString

    import pythonfmu.builder

    from fmus.build import _IndentedXml

    with zipfile.ZipFile(built.biology) as z:
        written = z.read("modelDescription.xml")
    raw = ET.tostring(ET.fromstring(written), "UTF-8")
    ours = _IndentedXml(raw).toprettyxml(encoding="UTF-8")
    theirs = parseString(raw).toprettyxml(encoding="UTF-8")
    canon = lambda x: ET.canonicalize(x.decode(), strip_text=True)  # noqa: E731
    assert canon(ours) == canon(theirs) == canon(written)
    assert ours.startswith(b'<?xml version="1.0" encoding="UTF-8"?>\n<fmiModelDescription')
    assert b"\n\t<ModelVariables>" in ours and b"\n\t<ModelVariables>" in written
    assert pythonfmu.builder.parseString is parseString  # put back after the build


# ---------------------------------------------------------------- host mistakes
def test_a_nan_time_and_a_step_past_the_stop_time_are_errors(open_fmu, capsys):
    b = open_fmu("Biology", "stop")
    b.slave.setupExperiment(startTime=0.0, stopTime=0.1)
    b.slave.enterInitializationMode()
    b.slave.exitInitializationMode()
    with pytest.raises(FMICallException) as e:
        b.slave.doStep(float("nan"), 0.05)
    assert status_of(e.value) == 3
    assert "current communication point nan differs" in capsys.readouterr().out
    for k in range(2):  # 0.05 + 0.05 ends at the stop time within round-off
        b.slave.doStep(0.05 * k, 0.05)
    with pytest.raises(FMICallException) as e:
        b.slave.doStep(0.1, 0.05)
    assert status_of(e.value) == 3
    assert "ends past the stop time 0.10000000000000001" in capsys.readouterr().out
    a = open_fmu("Biology", "backwards")
    with pytest.raises(FMICallException):
        a.slave.setupExperiment(startTime=1.0, stopTime=0.5)
    assert "stop time 0.5 must be finite and not before the start time 1" in (
        capsys.readouterr().out
    )
    with pytest.raises(FMICallException):
        a.slave.setupExperiment(startTime=float("nan"))
    assert "start time nan must be finite" in capsys.readouterr().out
    a.slave.setupExperiment(startTime=1.0, stopTime=2.0)  # still instantiated: corrected


def test_integer_and_string_errors_name_the_value_reference_given(open_fmu, capsys):
    m = open_fmu("Mechanics", "vrs")
    load = m.vr["load"]
    for call, args in (
        (m.slave.setInteger, ([load], [1])),
        (m.slave.setInteger, ([999999], [1])),
        (m.slave.getString, ([0],)),
    ):
        with pytest.raises(FMICallException):
            call(*args)
    out = capsys.readouterr().out
    assert f"value reference {load} is not an Integer variable" in out
    assert "value reference 999999 is not an Integer variable" in out
    assert "value reference 0 is not a String variable" in out


def test_parameters_without_effect_or_out_of_range_are_refused_naming_them(open_fmu, capsys):
    m = open_fmu("Mechanics", "params")
    m.slave.setupExperiment(startTime=0.0)
    m.slave.enterInitializationMode()
    with pytest.raises(FMICallException):
        m.slave.setInteger([m.vr["intorder"]], [99])
    assert "intorder = 99 is outside [2, 19]" in capsys.readouterr().out
    m.set(**{"materials.stem.E": 5000.0})  # the healthy femur has no stem
    with pytest.raises(FMICallException):
        m.slave.exitInitializationMode()
    out = capsys.readouterr().out
    assert "materials.stem.E = 5000.0 has no effect: the mesh of this FMU has no region" in out
    assert "(its regions: cortical, spongy)" in out
    m.set(**{"materials.stem.E": float(m.md_start("materials.stem.E"))})
    m.slave.exitInitializationMode()  # corrected: the start value again
    m.slave.doStep(0.0, 0.05)

    b = open_fmu("Biology", "rho0")
    b.slave.setupExperiment(startTime=0.0)
    b.slave.enterInitializationMode()
    b.set(rho_initial=5000.0)
    with pytest.raises(FMICallException):
        b.slave.exitInitializationMode()
    assert "rho_initial = 5000.0 kg/m3 is outside [rho_min, rho_max] = [10.0, 2000.0]" in (
        capsys.readouterr().out
    )
    b.set(rho_initial=2000.0)  # on the bound: allowed
    b.slave.exitInitializationMode()


def test_bytes_that_are_no_state_are_refused_without_numpys_pickle_advice(open_fmu, capsys):
    m = open_fmu("Mechanics", "garbage")
    m.init(load=100.0)
    with pytest.raises(FMICallException):
        m.slave.deSerializeFMUstate(b"garbage" * 10)
    out = capsys.readouterr().out
    assert "the 70 bytes are not an FMU state (not an archive of the FMU's state arrays)" in out
    assert "allow_pickle" not in out


_INSTANTIATE = r'''
import sys, pathlib
from ctypes import byref
from fmpy import read_model_description
from fmpy.fmi2 import FMU2Slave, fmi2CoSimulation
from fmpy.fmi2 import defaultCallbacks
fmu, unzipped = sys.argv[1], sys.argv[2]
md = read_model_description(fmu)
s = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier="Mechanics", instanceName="m")
res = pathlib.Path(unzipped, "resources")
for name, uri in (
    ("m", "file:" + str(res)),                      # one slash
    ("m", "file://localhost" + str(res)),
    ("m", res.as_uri()),                            # the usual file:///
    ("m", "file:///nonexistent/resources"),
    ("m", "http://example.org/resources"),
    (None, res.as_uri()),
):
    c = s.fmi2Instantiate(None if name is None else name.encode(), fmi2CoSimulation,
                          md.guid.encode(), uri.encode(), byref(defaultCallbacks), 0, 0)
    print("OK" if c else "NULL", flush=True)
    if c:
        s.fmi2FreeInstance(c)
'''


def test_resource_locations_the_wrapper_cannot_open_are_refused_not_a_crash(built, tmp_path):
    """pythonfmu's wrapper only strips file:// and reads %20 as a space: a folder it cannot
    find was a segmentation fault of the host (FMI 2.0) or a hang (FMI 3.0), a NULL instance
    name an abort. The shim decodes the URI (file:/, file:///, file://localhost/), checks the
    folder and refuses what the wrapper cannot open, with a message."""
    import shutil
    import subprocess
    import sys

    odd = tmp_path / "a%20b" / "M"
    shutil.copytree(built.unzipped["Mechanics"], odd)
    script = tmp_path / "inst.py"
    script.write_text(_INSTANTIATE)
    for where, expect in (
        (built.unzipped["Mechanics"], ["OK", "OK", "OK", "NULL", "NULL", "NULL"]),
        (odd, ["NULL"] * 6),
    ):
        out = subprocess.run(
            [sys.executable, str(script), str(built.mechanics), str(where)],
            capture_output=True, text=True, timeout=300, check=False,
        )  # fmt: skip
        assert out.returncode == 0, out.stderr[-2000:]
        got = [ln for ln in out.stdout.splitlines() if ln in ("OK", "NULL")]
        assert got == expect, out.stdout + out.stderr[-2000:]
        if where == odd:
            assert "has '%20' in its path, which pythonfmu's wrapper reads" in out.stdout
        else:
            assert "no resources of this FMU in '/nonexistent/resources'" in out.stdout
            assert "is not a local file: URI" in out.stdout
            assert "instanceName is NULL" in out.stdout


def test_a_null_string_value_is_refused_naming_the_parameter(open_fmu, capsys, tmp_path):
    """Before: stored as 'None', and the result files went to ./None."""
    import ctypes

    from fmpy.fmi2 import fmi2String, fmi2ValueReference

    b = open_fmu("Biology", "nullstr")
    b.slave.setupExperiment(startTime=0.0)
    fn = b.slave.dll.fmi2SetString
    fn.restype = ctypes.c_int
    fn.argtypes = [ctypes.c_void_p, ctypes.POINTER(fmi2ValueReference), ctypes.c_size_t,
                   ctypes.POINTER(fmi2String)]  # fmt: skip
    vr = (fmi2ValueReference * 1)(b.vr["result_dir"])
    assert fn(b.slave.component, vr, 1, (fmi2String * 1)(None)) == 3
    assert "result_dir: the value is a NULL string" in capsys.readouterr().out
    assert b.slave.getString([b.vr["result_dir"]]) == [b""]  # nothing stored
