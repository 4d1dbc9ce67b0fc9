"""The shim's fast Real exchange (C arrays to numpy, no Python lists) against the list path.

The project's slaves register two ctypes callbacks with the status shim while it
instantiates them; fmi2GetReal/fmi2SetReal then skip pythonfmu's list conversion. The
results, the checks and the error messages must be those of the list path, which
``BONE_COSIM_FAST_EXCHANGE=0`` keeps.
"""

from __future__ import annotations

import gc

import numpy as np
import pytest
from fmpy.fmi1 import FMICallException

from fmus.base import VectorSlave


def _slaves(instance: str) -> list[VectorSlave]:
    return [
        o
        for o in gc.get_objects()
        if isinstance(o, VectorSlave) and getattr(o, "instance_name", None) == instance
    ]


def _pair(open_fmu, monkeypatch, name: str):
    fast = open_fmu(name, "fast")
    monkeypatch.setenv("BONE_COSIM_FAST_EXCHANGE", "0")
    lists = open_fmu(name, "lists")
    monkeypatch.delenv("BONE_COSIM_FAST_EXCHANGE")
    return fast, lists


def test_slaves_in_fmus_register_the_fast_exchange(open_fmu, monkeypatch, tmp_path):
    from toy_slave import Toy

    fast, lists = _pair(open_fmu, monkeypatch, "Biology")
    assert [s.fast_exchange for s in _slaves("fast")] == [True]
    assert [s.fast_exchange for s in _slaves("lists")] == [False]
    # a slave constructed outside an FMU has no shim to register with
    assert Toy(instance_name="t", resources=str(tmp_path)).fast_exchange is False


@pytest.mark.parametrize("name", ["Mechanics", "Biology"])
def test_fast_and_list_exchange_give_the_same_values(open_fmu, monkeypatch, name):
    fast, lists = _pair(open_fmu, monkeypatch, name)
    for f in (fast, lists):
        f.init()
    inp = "rho" if name == "Mechanics" else "psi"
    out = "psi" if name == "Mechanics" else "rho"
    n = len(fast.array_vrs(inp))
    x = np.linspace(600.0, 1500.0, n) if name == "Mechanics" else np.linspace(0.0, 0.05, n)
    for f in (fast, lists):
        f.set_array(inp, x)
        f.slave.doStep(0.0, 0.05)
    a, b = fast.get_array(out), lists.get_array(out)
    assert np.array_equal(a, b) and np.all(np.isfinite(a))
    # scattered value references, scalars and array entries mixed, repeated, reversed
    real_vr = sorted(v.valueReference for v in fast.md.modelVariables if v.type == "Real")
    vr = real_vr[::-7] + [fast.vr[f"{out}[1]"]] * 2
    assert np.array_equal(fast.slave.getReal(vr), lists.slave.getReal(vr))


def test_fast_exchange_errors_match_the_list_path_and_store_nothing(open_fmu, monkeypatch, capsys):
    fast, lists = _pair(open_fmu, monkeypatch, "Biology")
    for f in (fast, lists):
        f.init()
    capsys.readouterr()
    n = len(fast.array_vrs("psi"))
    messages = []
    for f in (fast, lists):
        before = f.get_array("psi")
        bad = np.full(n, 0.01)
        bad[2] = float("nan")
        with pytest.raises(FMICallException) as e:
            f.set_array("psi", bad)
        assert e.value.status == 3
        assert np.array_equal(f.get_array("psi"), before)  # nothing stored
        with pytest.raises(FMICallException) as e:
            f.slave.getReal([10**6])
        assert e.value.status == 3
        with pytest.raises(FMICallException) as e:
            f.set(**{"rho[1]": 900.0})  # an output
        assert e.value.status == 3
        messages.append(capsys.readouterr().out)
        f.set_array("psi", np.full(n, 0.01))  # usable afterwards
        f.slave.doStep(0.0, 0.05)
    for text in ("psi[3] = nan", "value reference 1000000 is not a Real variable", "rho[1]"):
        assert text in messages[0] and text in messages[1]


def test_fast_exchange_survives_reset(open_fmu, monkeypatch):
    b = open_fmu("Biology", "fast")
    b.init()
    b.set(**{"psi[1]": 0.03})
    b.slave.doStep(0.0, 0.05)
    b.slave.reset()
    gc.collect()  # the old slave and its callbacks may be gone now
    b.init()
    assert b.get(["rho[1]", "psi[1]"]).tolist() == [800.0, 0.0]
    assert [s.fast_exchange for s in _slaves("fast")][-1] is True
