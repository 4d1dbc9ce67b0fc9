"""Shared fixtures: the coarse-femur FMUs, built once per test run."""

from __future__ import annotations

import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest


@dataclass
class BuiltModel:
    tmesh: object
    mechanics_config: object
    biology_params: object
    mechanics: Path
    biology: Path
    unzipped: dict


@pytest.fixture(scope="session")
def built(tmp_path_factory) -> BuiltModel:
    """Mechanics.fmu and Biology.fmu of the coarse healthy femur, default parameters."""
    import biology
    from fmus.build import build_model_fmus
    from mechanics.config import MechanicsConfig
    from mechanics.geometry import GeometryConfig, load_geometry

    out = tmp_path_factory.mktemp("fmus")
    tmesh = load_geometry(GeometryConfig(variant="hf", size="coarse"))
    mc, bp = MechanicsConfig(), biology.BiologyParams()
    paths = build_model_fmus(
        tmesh, mc, bp, out, scenario_toml="# test\n", default_experiment=(0.0, 7.0, 0.05)
    )
    unzipped = {}
    for name, p in paths.items():
        d = out / f"{name}_unzipped"
        with zipfile.ZipFile(p) as z:
            z.extractall(d)
        unzipped[name] = d
    yield BuiltModel(tmesh, mc, bp, paths["Mechanics"], paths["Biology"], unzipped)
    shutil.rmtree(out, ignore_errors=True)


class Fmu:
    """A thin fmpy FMU2Slave holder with name-based access and a message log."""

    def __init__(self, path: Path, unzipdir: Path, instance: str = "inst"):
        from fmpy import read_model_description
        from fmpy.fmi2 import FMU2Slave

        self.md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        self.slave = FMU2Slave(
            guid=self.md.guid,
            unzipDirectory=str(unzipdir),
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=instance,
        )
        self.slave.instantiate(loggingOn=False)

    def md_start(self, name: str):
        """The start value of variable ``name`` in the modelDescription."""
        return next(v.start for v in self.md.modelVariables if v.name == name)

    def array_vrs(self, base: str) -> list[int]:
        n = sum(1 for k in self.vr if k.startswith(base + "["))
        return [self.vr[f"{base}[{i}]"] for i in range(1, n + 1)]

    def get(self, names) -> np.ndarray:
        return np.array(self.slave.getReal([self.vr[n] for n in names]))

    def get_array(self, base: str) -> np.ndarray:
        return np.array(self.slave.getReal(self.array_vrs(base)))

    def set(self, **values) -> None:
        self.slave.setReal([self.vr[k] for k in values], list(values.values()))

    def set_array(self, base: str, values) -> None:
        self.slave.setReal(self.array_vrs(base), list(np.asarray(values, dtype=float)))

    def init(self, **inputs) -> None:
        self.slave.setupExperiment(startTime=0.0)
        self.slave.enterInitializationMode()
        for k, v in inputs.items():
            if np.ndim(v):
                self.set_array(k, v)
            else:
                self.set(**{k: v})
        self.slave.exitInitializationMode()

    def close(self) -> None:
        try:
            self.slave.terminate()
        finally:
            self.slave.freeInstance()


@pytest.fixture
def open_fmu(built):
    opened: list[Fmu] = []

    def _open(name: str, instance: str = "inst") -> Fmu:
        path = built.mechanics if name == "Mechanics" else built.biology
        f = Fmu(path, built.unzipped[name], instance)
        opened.append(f)
        return f

    yield _open
    for f in opened:
        try:
            f.close()
        except Exception:  # noqa: BLE001 - best effort cleanup
            pass


def validate_fmu_quickly(path) -> list[str]:
    """fmpy's ``validate_fmu`` with each variable-name pattern parsed once.

    fmpy parses every variable name with an Earley grammar (about 27 s of CPU for the
    4400 names of a coarse-femur FMU). The grammar treats every digit string alike, so
    names that differ only in their digits (``rho[1]`` ... ``rho[2179]``) are valid or
    invalid together: one name per pattern (digit strings replaced by ``0``) is parsed;
    everything else (schema, model structure, start values, causality and variability,
    units, file paths) is checked as by ``validate_fmu``. Unique names are checked too.
    """
    import copy
    import re

    import fmpy.validation as fv

    original = fv._validate_variable_names

    def one_per_pattern(md):
        names = [v.name for v in md.modelVariables]
        counts: dict[str, int] = {}
        for n in names:
            counts[n] = counts.get(n, 0) + 1
        dup = sorted(n for n, k in counts.items() if k > 1)
        seen: dict[str, object] = {}
        for v in md.modelVariables:
            seen.setdefault(re.sub(r"[0-9]+", "0", v.name), v)
        proxy = copy.copy(md)
        proxy.modelVariables = list(seen.values())
        return [f"variable name {n!r} is not unique" for n in dup] + original(proxy)

    fv._validate_variable_names = one_per_pattern
    try:
        return fv.validate_fmu(str(path))
    finally:
        fv._validate_variable_names = original


@pytest.fixture(scope="session", autouse=True)
def _collect_fmu_objects_before_exit():
    """Free importer objects (libcosim executions, fmpy slaves) while Python is alive."""
    yield
    import gc

    gc.collect()


@pytest.fixture(scope="session")
def built3(tmp_path_factory, built):
    """Mechanics.fmu and Biology.fmu (FMI 3.0) of the model of ``built``."""
    from fmus.build import build_model_fmus

    out = tmp_path_factory.mktemp("fmus3")
    paths = build_model_fmus(
        built.tmesh,
        built.mechanics_config,
        built.biology_params,
        out,
        default_experiment=(0.0, 7.0, 0.05),
        fmi_version=3,
    )
    unzipped = {}
    for name, p in paths.items():
        d = out / f"{name}_unzipped"
        with zipfile.ZipFile(p) as z:
            z.extractall(d)
        unzipped[name] = d
    yield paths, unzipped
    shutil.rmtree(out, ignore_errors=True)
