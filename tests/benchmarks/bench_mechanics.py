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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nx", type=int, default=200)
    ap.add_argument("--ny", type=int, default=75)
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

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
