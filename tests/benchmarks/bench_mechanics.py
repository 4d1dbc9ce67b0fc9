"""Benchmark of the mechanics solver at the paper's scale (~120k displacement dofs).

Times, on a refined rectangle made in code (200 mm x 80 mm, 200 x 75 cells,
30000 P2 triangles, 121102 dofs; cortical bone, non-uniform nodal density,
plane stress, clamped left side, 2000 N on the right side in -y):

- solver set-up (bases, sparsity pattern, projections),
- one assembly of residual + consistent tangent (into the fixed CSR pattern),
- one sparse LU factorization of the free-dof tangent (scipy SuperLU,
  ``permc_spec="MMD_AT_PLUS_A"``, the ordering the Newton solver uses),
- one full Newton solve from u = 0,

and prints assembly time / factorization time (aim: <= 0.5).

Run: ``python tests/benchmarks/bench_mechanics.py [--nx 200 --ny 75]``.

``--coupled SIZE`` instead runs example 2 (HF, in process, ``--steps`` macro steps,
``coupling.max_iterations=100``, ``--set key=value`` scenario overrides such as
``mechanics.newton.forcing=1e-2``) and prints, per coupling iteration, the counts of
factorizations, tangents, triangular solves, residuals and psi projections, the unit
cost of each (minimum of repeats, measured at the end of the same run) and the
modeled mechanics cost in factorizations; the counts do not depend on the machine
load, the wall time does::

    python tests/benchmarks/bench_mechanics.py --coupled paper --steps 2
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import scipy
import scipy.sparse.linalg as spla
import skfem

from mechanics import shapes
from mechanics.config import MechanicsConfig
from mechanics.solver import MechanicsSolver


def best_of(fn, repeat):
    times, out = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return min(times), out


def coupled_counts(size: str, steps: int, overrides: list[str]) -> None:
    """Counts and modeled cost per coupling iteration of example 2 (HF, in process)."""
    from dataclasses import replace

    import scipy.sparse as sp

    from mechanics import newton
    from mechanics.activities import load_at
    from mechanics.geometry import load_geometry
    from orchestrator.coupling import TimeConfig, run_coupled
    from orchestrator.participants import BiologyParticipant, MechanicsParticipant
    from orchestrator.scenario import load_scenario

    sc = load_scenario(
        "example2", [f"geometry.size={size}", "coupling.max_iterations=100", *overrides]
    )
    sv = replace(sc, geometry=replace(sc.geometry, variant="hf"))
    s = MechanicsSolver(load_geometry(sv.geometry), sv.mechanics)
    rho0 = np.full(s.n_coupling, float(sv.biology.rho_ref))
    counts = dict.fromkeys(("factor", "tangent", "trisolve", "residual", "psi"), 0)
    originals = []

    def count(obj, name, key, pred=None):
        fn = getattr(obj, name)
        originals.append((obj, name, fn))

        def wrapped(*a, **k):
            if pred is None or pred(a):
                counts[key] += 1
            return fn(*a, **k)

        setattr(obj, name, wrapped)

    count(newton.FactorCache, "factor", "factor")
    count(newton.FactorCache, "solve", "trisolve")
    count(MechanicsSolver, "_stress", "residual", lambda a: not a[3])
    count(MechanicsSolver, "_stress", "tangent", lambda a: a[3])
    count(MechanicsSolver, "psi_nodal", "psi")

    def load(t: float) -> tuple[float, float]:
        f, ang = load_at(t, sv.loads)
        return float(f), float(ang)

    mech = MechanicsParticipant(s, load, rho0)
    bio = BiologyParticipant(sv.biology, rho0)
    t0 = time.perf_counter()
    res = run_coupled(
        mech,
        bio,
        TimeConfig(t_end=steps * sv.time.dt, dt=sv.time.dt),
        sv.coupling,
        rho0=rho0,
        rho_ref=float(sv.biology.rho_ref),
    )
    wall = time.perf_counter() - t0
    for obj, name, fn in originals:
        setattr(obj, name, fn)
    its = int(res.iterations.sum())
    u, rho = mech.u, mech.rho
    f_ext = s.external_force(*load(steps * sv.time.dt))
    ind, ptr, shp = s._free_csr

    def tangent():
        _, A = s._stress(u, rho, True)
        data = s._K.data(s._element_stiffness(A))[s._free_sel]
        return sp.csr_matrix((data, ind, ptr), shape=shp)

    unit = {}
    unit["tangent"], K = best_of(tangent, 3)
    cache = newton.FactorCache()
    unit["factor"], _ = best_of(lambda: cache.factor(K, u), 3)
    b = np.ones(K.shape[0])
    unit["trisolve"], _ = best_of(lambda: cache.solve(b), 10)
    unit["residual"], _ = best_of(
        lambda: s._assemble_vector(s._stress(u, rho, False)[0]) - f_ext, 10
    )
    unit["psi"], _ = best_of(lambda: s.psi_nodal(u), 10)
    per = {k: v / its for k, v in counts.items()}
    cost = sum(per[k] * unit[k] for k in per)
    print(f"example 2 HF {size}, {steps} steps, {s.n_dofs} dofs; overrides {overrides}")
    print(f"coupling iterations {res.iterations.tolist()} ({its})")
    print("per coupling iteration: " + ", ".join(f"{k} {v:.2f}" for k, v in per.items()))
    print(
        "unit costs (min of repeats): "
        + ", ".join(f"{k} {v * 1e3:.1f} ms" for k, v in unit.items())
    )
    print(
        f"modeled mechanics cost per coupling iteration {cost:.3f} s = "
        f"{cost / unit['factor']:.2f} factorizations; per step "
        f"{cost * its / steps / unit['factor']:.1f} factorizations"
    )
    print(
        f"wall {wall / its:.3f} s per coupling iteration = "
        f"{wall / its / unit['factor']:.2f} factorizations"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nx", type=int, default=200)
    ap.add_argument("--ny", type=int, default=75)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--coupled", choices=("coarse", "medium", "paper"), default=None)
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    args = ap.parse_args()
    if args.coupled:
        coupled_counts(args.coupled, args.steps, args.set)
        return

    t0 = time.perf_counter()
    tm = shapes.rectangle(200.0, 80.0, args.nx, args.ny, load="right", fixed="left")
    s = MechanicsSolver(tm, MechanicsConfig(hypothesis="plane_stress", thickness=10.0))
    t_setup = time.perf_counter() - t0
    x, y = s.mesh.p[:, s.coupling_nodes]
    rho = 800.0 * (1.0 + 0.5 * np.sin(x / 30.0) * np.cos(y / 20.0))
    u = np.zeros(s.n_dofs)
    u[0::2] = 1e-3 * s.basis.doflocs[1, 0::2]
    u[s.fixed_dofs] = 0.0

    def assemble():
        P, A = s._stress(u, rho, True)
        r = s._assemble_vector(P)
        K = s._K.assemble(s._element_stiffness(A))
        return r, K

    t_asm, (_, K) = best_of(assemble, args.repeat)
    t_res, _ = best_of(lambda: s.internal_force(u, rho), args.repeat)
    Kf = K[s.free_dofs][:, s.free_dofs].tocsc()
    t_fact, lu = best_of(lambda: spla.splu(Kf, permc_spec="MMD_AT_PLUS_A"), 1)
    t0 = time.perf_counter()
    sol = s.solve(rho, 2000.0, -90.0)
    t_newton = time.perf_counter() - t0
    t_psi, _ = best_of(lambda: s.psi_nodal(sol.u), args.repeat)
    t_drho, _ = best_of(lambda: s.dresidual_drho(sol.u, rho), 1)

    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"scikit-fem {skfem.__version__}"
    )
    print(
        f"mesh: {tm.n_elements} P2 triangles, {s.n_dofs} dofs ({s.free_dofs.size} free), "
        f"tangent nnz {K.nnz}, LU nnz {lu.L.nnz + lu.U.nnz}"
    )
    print(f"setup                      {t_setup:8.3f} s")
    print(f"residual only              {t_res:8.3f} s")
    print(f"assembly residual+tangent  {t_asm:8.3f} s")
    print(f"factorization (SuperLU)    {t_fact:8.3f} s")
    print(
        f"Newton solve               {t_newton:8.3f} s  ({sol.newton.iterations} iterations, "
        f"converged={sol.newton.converged}, max |u| = {np.abs(sol.u).max():.4g} mm)"
    )
    print(f"psi_nodal                  {t_psi:8.3f} s")
    print(f"dresidual_drho             {t_drho:8.3f} s")
    print(f"assembly / factorization   {t_asm / t_fact:8.3f}  (aim <= 0.5)")


if __name__ == "__main__":
    main()
