"""The FMI 3.0 FMUs (``fmi_version=3``): arrays, validation, the FMI 2.0 behaviour, via fmpy.

The coarse healthy femur, built once as FMI 3.0 next to the FMI 2.0 build of
``conftest.built``; every check drives the FMUs through fmpy's FMI 3.0 API.
"""

from __future__ import annotations

import zipfile

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

pytestmark = pytest.mark.fmu


class Fmu3:
    """An fmpy FMU3Slave with name-based access (arrays by name)."""

    def __init__(self, path, unzipdir, instance: str = "inst3"):
        from fmpy import read_model_description
        from fmpy.fmi3 import FMU3Slave

        self.md = read_model_description(str(path))
        self.var = {v.name: v for v in self.md.modelVariables}
        self.slave = FMU3Slave(
            guid=self.md.guid,
            unzipDirectory=str(unzipdir),
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=instance,
        )
        self.slave.instantiate(loggingOn=False)

    def size(self, name: str) -> int:
        dims = self.var[name].dimensions
        return int(dims[0].start) if dims else 1

    def get(self, name: str) -> np.ndarray:
        return np.array(self.slave.getFloat64([self.var[name].valueReference], self.size(name)))

    def set(self, name: str, values) -> None:
        vals = np.atleast_1d(np.asarray(values, dtype=float)).tolist()
        self.slave.setFloat64([self.var[name].valueReference], vals)

    def init(self, t0: float = 0.0, **inputs) -> None:
        self.slave.enterInitializationMode(startTime=t0)
        for k, v in inputs.items():
            self.set(k, v)
        self.slave.exitInitializationMode()

    def close(self) -> None:
        try:
            self.slave.terminate()
        finally:
            self.slave.freeInstance()


@pytest.fixture
def open3(built3):
    opened: list[Fmu3] = []

    def _open(name: str, instance: str = "inst3") -> Fmu3:
        paths, unzipped = built3
        f = Fmu3(paths[name], unzipped[name], instance)
        opened.append(f)
        return f

    yield _open
    for f in opened:
        try:
            f.close()
        except Exception:  # noqa: BLE001 - best effort cleanup
            pass


def test_fmi3_fmus_validate_and_have_one_value_reference_per_array(built, built3):
    from fmpy import read_model_description
    from fmpy.validation import validate_fmu

    paths, _ = built3
    for name in ("Mechanics", "Biology"):
        assert validate_fmu(str(paths[name])) == [], name
        md3 = read_model_description(str(paths[name]))
        md2 = read_model_description(str(getattr(built, name.lower())))
        assert md3.fmiVersion == "3.0" and md3.coSimulation.canGetAndSetFMUstate
        assert md3.coSimulation.canSerializeFMUstate
        de = md3.defaultExperiment
        assert (float(de.startTime), float(de.stopTime), float(de.stepSize)) == (0.0, 7.0, 0.05)
        v3 = {v.name: v for v in md3.modelVariables}
        n = sum(1 for v in md2.modelVariables if v.name.startswith("rho["))
        assert n > 1000
        for arr in ("rho", "psi"):
            assert [int(d.start) for d in v3[arr].dimensions] == [n], (name, arr)
        # every FMI 2.0 scalar is one FMI 3.0 variable or an element of an array
        names2 = {v.name.split("[")[0] for v in md2.modelVariables}
        assert names2 == set(v3) - {"time"}, name
        for res in ("result_dir", "result_times"):
            assert v3[res].type == "String" and v3[res].causality == "parameter", res
            assert v3[res].start in ("", [""]), res
        vrs = [v.valueReference for v in md3.modelVariables]
        assert len(set(vrs)) == len(vrs)
        assert len(md3.modelVariables) < 100 < n
        inputs = [v for v in md3.modelVariables if v.causality == "input"]
        assert all(v.start is not None for v in inputs)
        # the whole start list is written (pythonfmu3's own writer cuts it to "8")
        with zipfile.ZipFile(paths[name]) as z:
            xml = z.read("modelDescription.xml").decode()
        with zipfile.ZipFile(getattr(built, name.lower())) as z:
            xml2 = z.read("modelDescription.xml")
        assert len(xml) * 20 < len(xml2), (len(xml), len(xml2))
        import xml.etree.ElementTree as ET

        root = ET.fromstring(xml)
        for el in root.iter("Float64"):
            if el.find("Dimension") is not None and el.get("start") is not None:
                assert len(el.get("start").split()) == n, el.get("name")


def test_outputs_equal_the_fmi2_fmus_step_by_step(open_fmu, open3):
    m2, m3 = open_fmu("Mechanics"), open3("Mechanics")
    n = m3.size("rho")
    rho = np.linspace(600.0, 1200.0, n)
    m2.init(load=1700.0, rho=rho)
    m3.init(load=1700.0, rho=rho)
    np.testing.assert_allclose(m3.get("psi"), m2.get_array("psi"), rtol=1e-12, atol=0)
    for k in range(2):
        rho = rho * 1.01
        m2.set_array("rho", rho)
        m3.set("rho", rho)
        m2.slave.doStep(0.05 * k, 0.05)
        m3.slave.doStep(0.05 * k, 0.05)
        np.testing.assert_allclose(m3.get("psi"), m2.get_array("psi"), rtol=1e-12, atol=0)
        z = "zone1.von_mises"
        np.testing.assert_allclose(m3.get(z), m2.get([z]), rtol=1e-12)
    assert float(m3.get("time")[0]) == pytest.approx(0.1)

    b2, b3 = open_fmu("Biology"), open3("Biology")
    b2.init()
    b3.init()
    psi = m3.get("psi")
    b2.set_array("psi", psi)
    b3.set("psi", psi)
    b2.slave.doStep(0.0, 0.05)
    b3.slave.doStep(0.0, 0.05)
    np.testing.assert_allclose(b3.get("rho"), b2.get_array("rho"), rtol=1e-13)
    # the exact d rho / d psi of the step, through fmi3GetDirectionalDerivative
    vr = b3.var
    d3 = b3.slave.getDirectionalDerivative(
        [vr["rho"].valueReference], [vr["psi"].valueReference], [1.0] * n, n
    )
    rho_vr, psi_vr = b2.array_vrs("rho"), b2.array_vrs("psi")
    d2 = b2.slave.getDirectionalDerivative(rho_vr, psi_vr, [1.0] * n)
    np.testing.assert_allclose(d3, d2, rtol=1e-12)
    assert np.any(np.asarray(d3) != 0)


def test_initialization_mode_outputs_are_finite(open3):
    m = open3("Mechanics")
    m.slave.enterInitializationMode(startTime=0.0)
    m.set("load", 1700.0)
    outs = [v.name for v in m.md.modelVariables if v.causality == "output"]
    for name in outs:
        assert np.all(np.isfinite(m.get(name))), name
    assert m.get("psi").max() > 0
    m.slave.exitInitializationMode()
    b = open3("Biology")
    b.slave.enterInitializationMode(startTime=0.0)
    assert np.all(b.get("rho") == b.get("rho_initial")[0])
    b.slave.exitInitializationMode()


def test_bad_inputs_are_errors_and_nothing_is_stored(open3, capsys):
    m = open3("Mechanics")
    n = m.size("rho")
    m.init(load=1000.0)
    good = m.get("psi")
    rho = np.full(n, 800.0)
    rho[6] = np.nan
    with pytest.raises(FMICallException) as e:
        m.set("rho", rho)
    assert e.value.status == 3
    assert "rho[7]" in capsys.readouterr().out
    with pytest.raises(FMICallException) as e:  # wrong array length
        m.set("rho", np.full(n - 1, 800.0))
    assert e.value.status == 3
    assert "wrong array length" in capsys.readouterr().out
    with pytest.raises(FMICallException):  # an output cannot be set
        m.set("psi", np.zeros(n))
    with pytest.raises(FMICallException):  # time is not settable
        m.set("time", [1.0])
    with pytest.raises(FMICallException) as e:  # a type this FMU does not have
        m.slave.getFloat32([1], 1)
    assert e.value.status == 3
    m.slave.doStep(0.0, 0.05)
    np.testing.assert_array_equal(m.get("psi"), good)  # nothing bad was stored
    assert np.all(m.get("rho") == 800.0)

    b = open3("Biology")
    b.init()
    psi = np.zeros(n)
    psi[2] = -1e-3
    with pytest.raises(FMICallException) as e:
        b.set("psi", psi)
    assert e.value.status == 3 and "psi[3]" in capsys.readouterr().out
    # an invalid Int32 parameter value is refused with its range
    b2 = open3("Biology", "second")
    with pytest.raises(FMICallException):
        b2.slave.setInt32([b2.var["integrator"].valueReference], [7])
    assert "integrator = 7" in capsys.readouterr().out


def test_newton_failure_is_a_discard_with_state_unchanged(open3):
    m = open3("Mechanics")
    m.init(load=1000.0)
    psi = m.get("psi")
    m.set("load", 1e9)  # far beyond what Newton can follow in one step
    with pytest.raises(FMICallException) as e:
        m.slave.doStep(0.0, 0.05)
    assert e.value.status == 2
    np.testing.assert_array_equal(m.get("psi"), psi)
    assert float(m.get("time")[0]) == 0.0
    m.set("load", 1000.0)
    m.slave.doStep(0.0, 0.05)


def test_states_restore_and_serialize_bit_for_bit(open3):
    m = open3("Mechanics")
    n = m.size("rho")
    m.init(load=1700.0)
    m.slave.doStep(0.0, 0.05)
    state = m.slave.getFMUState()
    data = m.slave.serializeFMUState(state)
    m.set("rho", np.full(n, 850.0))
    m.slave.doStep(0.05, 0.05)
    first = m.get("psi")
    m.slave.setFMUState(state)
    m.set("rho", np.full(n, 850.0))
    m.slave.doStep(0.05, 0.05)
    np.testing.assert_array_equal(m.get("psi"), first)
    m.slave.freeFMUState(state)

    fresh = open3("Mechanics", "fresh")
    fresh.slave.enterInitializationMode(startTime=0.0)
    fresh.slave.exitInitializationMode()
    st = fresh.slave.deserializeFMUState(data)
    fresh.slave.setFMUState(st)
    fresh.set("rho", np.full(n, 850.0))
    fresh.slave.doStep(0.05, 0.05)
    np.testing.assert_array_equal(fresh.get("psi"), first)
    fresh.slave.freeFMUState(st)
    with pytest.raises(FMICallException):
        fresh.slave.deserializeFMUState(b"not a state" * 10)


def test_start_time_comes_from_enter_initialization_mode(open3):
    b = open3("Biology")
    b.init(t0=2.0)
    b.slave.doStep(2.0, 0.05)
    with pytest.raises(FMICallException):  # the FMU is at t = 2.05
        b.slave.doStep(0.0, 0.05)
    assert float(b.get("time")[0]) == pytest.approx(2.05)


def test_fmpy_simulates_the_fmi3_biology_fmu(built3):
    from fmpy import simulate_fmu

    paths, _ = built3
    res = simulate_fmu(
        str(paths["Biology"]),
        stop_time=0.25,
        output_interval=0.05,
        output=["zone1.rho", "zone1.stimulus"],
    )
    assert res["time"][-1] == pytest.approx(0.25)
    assert np.all(np.isfinite(res["zone1.rho"]))


def test_build_fmus_command_builds_fmi3(tmp_path):
    import argparse

    from fmpy import read_model_description

    from orchestrator.commands import build_fmus

    p = argparse.ArgumentParser()
    build_fmus.add_arguments(p)
    args = p.parse_args(
        ["example2", "--out", str(tmp_path), "--variant", "hf", "--fmi-version", "3"]
    )
    assert build_fmus.run(args) == 0
    for name in ("Mechanics", "Biology"):
        md = read_model_description(str(tmp_path / f"{name}.fmu"))
        assert md.fmiVersion == "3.0"
        assert float(md.defaultExperiment.stepSize) == 0.05


def test_state_pointers_are_checked_and_the_state_itself_is_freed(open3, capsys):
    """fmusim 0.0.39 calls fmi3FreeFMUState with the state, not its address."""
    import ctypes

    m = open3("Mechanics")
    m.init(load=1000.0)
    # a prototype of its own (fmpy's function object keeps its argtypes)
    addr = ctypes.cast(m.slave.dll.fmi3FreeFMUState, ctypes.c_void_p).value
    free = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p)(addr)
    state = m.slave.getFMUState()
    assert free(m.slave.component, state.value) == 0  # the state itself: freed
    bogus = ctypes.c_void_p(0x1234)
    assert free(m.slave.component, ctypes.addressof(bogus)) == 3
    assert "not a state of this instance" in capsys.readouterr().out
    with pytest.raises(FMICallException):  # freed: refused, not dereferenced
        m.slave.setFMUState(state)
    fine = m.slave.getFMUState()
    m.slave.setFMUState(fine)
    m.slave.freeFMUState(fine)
    m.slave.doStep(0.0, 0.05)


def test_reset_returns_to_a_fresh_instance(open3):
    b = open3("Biology")
    n = b.size("psi")
    b.init()
    b.set("psi", np.full(n, 0.02))
    b.slave.doStep(0.0, 0.05)
    stepped = b.get("rho")
    b.slave.reset()  # a new Python slave: the shim's callbacks are registered again
    assert float(b.get("time")[0]) == 0.0
    b.init()
    b.set("psi", np.full(n, 0.02))
    b.slave.doStep(0.0, 0.05)
    np.testing.assert_array_equal(b.get("rho"), stepped)
    with pytest.raises(FMICallException):
        b.set("psi", np.full(n + 1, 0.02))


def _read_npz(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def test_result_files_equal_the_fmi2_ones(open_fmu, open3, tmp_path):
    """``result_dir`` / ``result_times`` as String variables: the same files as FMI 2.0."""
    import os

    d2, d3 = tmp_path / "f2", tmp_path / "f3"
    m2, m3 = open_fmu("Mechanics", "res2"), open3("Mechanics", "res3")
    b2, b3 = open_fmu("Biology", "bres2"), open3("Biology", "bres3")
    n = m3.size("rho")
    rho = np.linspace(600.0, 1200.0, n)
    for f2, f3 in ((m2, m3), (b2, b3)):
        f2.slave.setupExperiment(startTime=0.0)
        f2.slave.enterInitializationMode()
        f2.slave.setString([f2.vr["result_dir"]], [str(d2)])
        f2.slave.setString([f2.vr["result_times"]], ["0 0.1"])
        f3.slave.enterInitializationMode(startTime=0.0)
        vr3 = [f3.var["result_dir"].valueReference, f3.var["result_times"].valueReference]
        f3.slave.setString(vr3, [str(d3), "0 0.1"])
        assert f3.slave.getString(vr3) == [str(d3), "0 0.1"]
    for f2, f3 in ((m2, m3),):
        f2.set(load=1700.0)
        f2.set_array("rho", rho)
        f3.set("load", 1700.0)
        f3.set("rho", rho)
    for f in (m2, m3, b2, b3):
        f.slave.exitInitializationMode()
    for k in range(2):
        psi = m3.get("psi")
        b2.set_array("psi", psi)
        b3.set("psi", psi)
        for f in (m2, m3, b2, b3):
            f.slave.doStep(0.05 * k, 0.05)
        rho = b3.get("rho")
        m2.set_array("rho", rho)
        m3.set("rho", rho)
    want = ["Biology_t0.1.npz", "Biology_t0.npz", "Mechanics_t0.1.npz", "Mechanics_t0.npz"]
    assert sorted(os.listdir(d3)) == sorted(os.listdir(d2)) == want
    for fname in want:
        a, b = _read_npz(d2 / fname), _read_npz(d3 / fname)
        assert sorted(a) == sorted(b), fname
        for key in a:
            if a[key].dtype.kind in "fc":
                scale = np.nanmax(np.abs(a[key])) if a[key].size else 0.0
                np.testing.assert_allclose(
                    b[key], a[key], rtol=1e-12, atol=1e-12 * scale, err_msg=f"{fname} {key}"
                )
            else:
                np.testing.assert_array_equal(b[key], a[key], err_msg=f"{fname} {key}")


def test_a_bad_result_dir_is_an_fmi3_error_and_nothing_is_stored(open3, tmp_path, capsys):
    (tmp_path / "FILE").write_text("x")
    m = open3("Mechanics", "badres3")
    m.slave.enterInitializationMode(startTime=0.0)
    vr = m.var["result_dir"].valueReference
    with pytest.raises(FMICallException):
        m.slave.setString([vr], [str(tmp_path / "FILE")])
    assert "is a file, not a folder" in capsys.readouterr().out
    assert m.slave.getString([vr]) == [""]
    with pytest.raises(FMICallException):
        m.slave.setString([m.var["result_times"].valueReference], ["0.1 soon"])
    with pytest.raises(FMICallException):  # a Float64 value reference is not a String
        m.slave.setString([m.var["load"].valueReference], ["1"])
    m.slave.exitInitializationMode()
    with pytest.raises(FMICallException):  # fixed: not after initialization
        m.slave.setString([vr], [str(tmp_path)])


def test_a_resource_folder_the_wrapper_cannot_open_is_refused_not_a_hang(built3, tmp_path):
    """pythonfmu3's wrapper reads %20 in a native path as a space and, not finding its
    class there, hung the host inside fmi3InstantiateCoSimulation; the shim checks the
    folder first and refuses with a message (in a child process: a regression would hang)."""
    import shutil
    import subprocess
    import sys

    paths, unzipped = built3
    odd = tmp_path / "a%20b" / "M"
    shutil.copytree(unzipped["Mechanics"], odd)
    code = (
        "import sys\n"
        "from fmpy import read_model_description\n"
        "from fmpy.fmi3 import FMU3Slave\n"
        "md = read_model_description(sys.argv[1])\n"
        "s = FMU3Slave(guid=md.guid, unzipDirectory=sys.argv[2], modelIdentifier='Mechanics',"
        " instanceName='m')\n"
        "try:\n"
        "    s.instantiate()\n"
        "    print('OK')\n"
        "except Exception:\n"
        "    print('REFUSED')\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code, str(paths["Mechanics"]), str(odd)],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "REFUSED", out.stdout + out.stderr[-2000:]
    assert "has '%20' in its path, which pythonfmu's wrapper reads as a space" in (
        out.stdout + out.stderr
    )
