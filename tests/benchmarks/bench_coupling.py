"""Converged Gauss-Seidel + IQN-ILS against the monolithic Newton: same model, same steps.

Model: growth example on the shipped coarse femur (homogeneous bone, HF by default),
stepwise head load, backward Euler biology with the default rate constant, t in
[0, T] with dt = 0.05. Reports wall time of both, their ratio, mean coupling
iterations per step, mean monolithic Newton iterations and the largest density
difference between the two.

Usage: python tests/benchmarks/bench_coupling.py [--mesh femur|rectangle] [--variant hf|fp]
       [--t-end 0.2] [--dt 0.05] [--tol 1e-6] [--reuse 4] [--extrapolation 1] [--c 1e6]
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

import biology
from mechanics.activities import LoadConfig, load_at
from mechanics.config import MechanicsConfig
from mechanics.geometry import GeometryConfig, load_geometry
from mechanics.solver import MechanicsSolver
from orchestrator.convergence import ConvergenceMeasure
from orchestrator.coupling import CouplingConfig, TimeConfig, run_coupled
from orchestrator.monolithic import MonolithicConfig, MonolithicSolver
from orchestrator.participants import BiologyParticipant, MechanicsParticipant


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="hf", choices=("hf", "fp"))
    ap.add_argument("--mesh", default="femur", choices=("femur", "rectangle"))
    ap.add_argument("--t-end", type=float, default=0.2)
    ap.add_argument("--dt", type=float, default=0.05)
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--reuse", type=int, default=4)
    ap.add_argument("--extrapolation", type=int, default=1, choices=(0, 1))
    ap.add_argument("--c", type=float, default=biology.DEFAULT_C)
    a = ap.parse_args(argv)

    if a.mesh == "femur":
        tmesh = load_geometry(GeometryConfig(variant=a.variant, size="coarse", homogeneous=True))
    else:  # the 40 x 10 mm cantilever of tests/orchestrator/test_master_rectangle.py
        from mechanics.shapes import rectangle

        tmesh = rectangle(40.0, 10.0, 12, 3)
    solver = MechanicsSolver(tmesh, MechanicsConfig())
    params = biology.BiologyParams(c=a.c)
    lc = LoadConfig(kind="growth")

    def load(t):
        return load_at(t, lc)

    rho0 = np.full(solver.n_coupling, params.rho_ref)
    tc = TimeConfig(t_end=a.t_end, dt=a.dt)
    cfg = CouplingConfig(
        scheme="gauss_seidel",
        mode="iterative",
        acceleration="iqn_ils",
        reuse=a.reuse,
        extrapolation=a.extrapolation,
        measures=(
            ConvergenceMeasure(field="rho", kind="relative", tol=a.tol),
            ConvergenceMeasure(field="psi", kind="relative", tol=a.tol),
        ),
        max_iterations=100,
    )
    name = f"{a.variant} coarse femur" if a.mesh == "femur" else "rectangle"
    print(f"mesh: {name}, {solver.n_dofs} dofs, {solver.n_coupling} coupling nodes")
    print(f"steps: {tc.n_steps} x dt={a.dt}, c={a.c:g}, coupling rel tol {a.tol:g}")
    machine = platform.processor() or platform.machine()
    print(f"machine: {machine}, {os.cpu_count()} cpus, python {platform.python_version()}")

    M = MechanicsParticipant(solver, load, rho0)
    B = BiologyParticipant(params, rho0)
    t0 = time.perf_counter()
    res = run_coupled(M, B, tc, cfg, rho0=rho0)
    t_gs = time.perf_counter() - t0

    # the monolithic Newton on exactly the accepted steps of the staggered run (a step
    # that a unit discarded was retried there with half the step)
    mono = MonolithicSolver(solver, params, load, rho0, config=MonolithicConfig(tol=1e-8))
    t0 = time.perf_counter()
    msteps = [mono.advance(s.t, s.H) for s in res.steps]
    t_mono = time.perf_counter() - t0
    mr_rho = msteps[-1].rho

    d = np.max(np.abs(res.final["rho"] - mr_rho)) / params.rho_ref
    newton = np.mean([s.iterations for s in msteps])
    retries = sum(s.retries for s in res.steps)
    inside = res.total_time_in()
    print(f"monolithic:        {t_mono:8.2f} s, {newton:.2f} Newton iterations per step")
    print(
        f"GS + IQN-ILS:      {t_gs:8.2f} s, {res.mean_iterations:.2f} coupling iterations per "
        f"step (max {res.iterations.max()}); in mechanics {inside.get('mechanics', 0):.2f} s, "
        f"in biology {inside.get('biology', 0):.2f} s"
    )
    print(f"accepted steps: {len(res.steps)} ({retries} discarded attempts retried)")
    for s in res.steps:
        for msg in s.discards:
            print(f"  discarded at t={s.t:g}: {msg[:200]}")
    print(f"time ratio GS/monolithic: {t_gs / t_mono:.2f}")
    print(f"max |rho_GS - rho_mono| / rho* at t_end: {d:.2e}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
