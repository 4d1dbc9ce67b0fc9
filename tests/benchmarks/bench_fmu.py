"""Benchmark: exchanging all coupling values through FMI against one mechanics doStep.

Usage: python tests/benchmarks/bench_fmu.py [--size paper|medium|coarse] [--variant hf|fp]
                                      [--repeat 20] [--out DIR]

Builds Mechanics.fmu for the femur mesh of the given size (gmsh generates it when it
is not shipped), drives it through fmpy and prints the median wall time of

- ``fmi2SetReal`` of all N ``rho[i]`` (one call) and ``fmi2GetReal`` of all N ``psi[i]``;
- one ``fmi2DoStep`` after a 5 % change of the load and a 1 % change of the density
  (a typical staggered iteration: Newton from the previous displacement);

and the ratio (set + get) / doStep (target: below 5 %).
"""

from __future__ import annotations

import argparse
import ctypes
import os
import platform
import statistics
import tempfile
import time
import zipfile
from pathlib import Path

import numpy as np


def median_time(func, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        func()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="paper", choices=("coarse", "medium", "paper"))
    ap.add_argument("--variant", default="hf", choices=("hf", "fp"))
    ap.add_argument("--repeat", type=int, default=20)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from fmpy import read_model_description
    from fmpy.fmi2 import FMU2Slave, fmi2Real, fmi2ValueReference

    import biology
    from fmus.build import build_model_fmus
    from mechanics.config import MechanicsConfig
    from mechanics.geometry import GeometryConfig, load_geometry

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_fmu_"))
    t0 = time.perf_counter()
    tmesh = load_geometry(GeometryConfig(variant=args.variant, size=args.size))
    t_mesh = time.perf_counter() - t0
    t0 = time.perf_counter()
    paths = build_model_fmus(tmesh, MechanicsConfig(), biology.BiologyParams(), out)
    t_build = time.perf_counter() - t0
    fmu = paths["Mechanics"]
    unz = out / "Mechanics_unzipped"
    with zipfile.ZipFile(fmu) as z:
        z.extractall(unz)
    md = read_model_description(str(fmu))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    n = sum(1 for k in vr if k.startswith("rho["))
    rho_vr = [vr[f"rho[{i}]"] for i in range(1, n + 1)]
    psi_vr = [vr[f"psi[{i}]"] for i in range(1, n + 1)]
    s = FMU2Slave(
        guid=md.guid, unzipDirectory=str(unz), modelIdentifier="Mechanics", instanceName="b"
    )
    t0 = time.perf_counter()
    s.instantiate()
    s.setupExperiment(startTime=0.0)
    s.enterInitializationMode()
    s.setReal([vr["load"]], [1000.0])
    s.exitInitializationMode()
    t_init = time.perf_counter() - t0

    rng = np.random.default_rng(0)
    rho = 800.0 * (1.0 + 0.2 * rng.random(n))
    rho_list = rho.tolist()
    t_set = median_time(lambda: s.setReal(rho_vr, rho_list), args.repeat)
    t_get = median_time(lambda: s.getReal(psi_vr), args.repeat)
    # the same calls from numpy buffers, as the project's master makes them
    # (orchestrator.participants: C arrays of the value references made once)
    c_rho_vr = (fmi2ValueReference * n)(*rho_vr)
    c_psi_vr = (fmi2ValueReference * n)(*psi_vr)
    out = np.empty(n)
    p_rho = rho.ctypes.data_as(ctypes.POINTER(fmi2Real))
    p_out = out.ctypes.data_as(ctypes.POINTER(fmi2Real))
    t_set_np = median_time(lambda: s.fmi2SetReal(s.component, c_rho_vr, n, p_rho), args.repeat)
    t_get_np = median_time(lambda: s.fmi2GetReal(s.component, c_psi_vr, n, p_out), args.repeat)
    steps = []
    t, load = 0.0, 1000.0
    for _ in range(args.steps):
        load *= 1.05
        rho *= 1.01
        s.setReal(rho_vr, rho.tolist())
        s.setReal([vr["load"]], [load])
        t0 = time.perf_counter()
        s.doStep(t, 0.05)
        steps.append(time.perf_counter() - t0)
        t += 0.05
    t_step = statistics.median(steps)
    iters = s.getReal([vr["newton_iterations"]])[0]
    s.terminate()
    s.freeInstance()

    print(f"# bone-cosim FMU exchange benchmark ({platform.node()}, {platform.processor()})")
    print(f"mesh: {args.variant} {args.size}, {tmesh.n_elements} triangles, N = {n} coupling nodes")
    print(
        f"mesh load/generate {t_mesh:.2f} s, build both FMUs {t_build:.2f} s, "
        f"instantiate+initialize {t_init:.2f} s"
    )
    print(f"setReal  rho[1..N]: {1e3 * t_set:9.3f} ms  ({1e9 * t_set / n:.0f} ns/value)")
    print(f"getReal  psi[1..N]: {1e3 * t_get:9.3f} ms  ({1e9 * t_get / n:.0f} ns/value)")
    fast = (
        "off (BONE_COSIM_FAST_EXCHANGE=0)"
        if os.environ.get("BONE_COSIM_FAST_EXCHANGE") == "0"
        else "on"
    )
    print(f"from numpy buffers (the master's calls), shim fast exchange {fast}:")
    print(f"fmi2SetReal rho[1..N]: {1e3 * t_set_np:9.3f} ms  ({1e9 * t_set_np / n:.0f} ns/value)")
    print(f"fmi2GetReal psi[1..N]: {1e3 * t_get_np:9.3f} ms  ({1e9 * t_get_np / n:.0f} ns/value)")
    print(
        f"doStep (median of {args.steps}, {iters:.0f} Newton iterations in the last): "
        f"{1e3 * t_step:9.1f} ms"
    )
    print(f"(set + get) / doStep = {100 * (t_set + t_get) / t_step:.2f} %  (target < 5 %)")


if __name__ == "__main__":
    main()
