"""Benchmark: one biology step for 10^6 nodes against one sparse direct solve of ~120k DOF.

Usage: python tests/benchmarks/bench_biology.py [--nodes 1000000] [--repeat 5]

Prints the median wall time of one macro step (H = 0.05, psi_neo spread over the
range of the growth example, density 300..1900 kg/m^3) for each integrator, for a
general exponent (iterative Newton path), of the residual hooks, and of a scipy
``splu`` factorization + solve of a 2D 5-point Laplacian with ~120k unknowns (the
size of the paper's mechanical problem, 118914 DOF) for the ratio.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
import scipy
import scipy.sparse as sp
import scipy.sparse.linalg as spla

import biology


def median_time(func, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        func()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def laplacian_2d(k: int) -> sp.csc_matrix:
    one = sp.diags([-np.ones(k - 1), 2.0 * np.ones(k), -np.ones(k - 1)], [-1, 0, 1])
    eye = sp.identity(k)
    return (sp.kron(one, eye) + sp.kron(eye, one)).tocsc()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--nodes", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    n = args.nodes
    rho_k = rng.uniform(300.0, 1900.0, n)
    psi = rng.uniform(0.0, 0.03, n)
    H = 0.05
    print(f"numpy {np.__version__}, scipy {scipy.__version__}, {platform.processor() or ''}")
    print(f"biology step, N = {n} nodes, H = {H}, median of {args.repeat}:")
    rows = [
        ("backward_euler (default, m-n=1)", biology.BiologyParams()),
        ("trapezoidal", biology.BiologyParams(integrator="trapezoidal")),
        ("backward_euler, 4 substeps", biology.BiologyParams(substeps=4)),
        ("backward_euler, m=3.5 (Newton)", biology.BiologyParams(m=3.5)),
    ]
    for label, params in rows:
        res = biology.step(rho_k, psi, H, params)
        t = median_time(lambda p=params: biology.step(rho_k, psi, H, p), args.repeat)
        print(f"  {label:34s} {t * 1e3:8.1f} ms  ({res.iterations} iterations)")
    params = biology.BiologyParams()
    rho = biology.step(rho_k, psi, H, params).rho
    for form in ("reduced", "natural"):
        t = median_time(
            lambda f=form: (
                biology.residual(rho, rho_k, psi, H, params, form=f),
                biology.residual_jacobian(rho, rho_k, psi, H, params, form=f),
            ),
            args.repeat,
        )
        print(f"  residual + jacobian ({form:7s})      {t * 1e3:8.1f} ms")

    small = 40_000  # about the coupling-node count of a ~120k-DOF P2 mesh
    t_small = median_time(
        lambda: biology.step(rho_k[:small], psi[:small], H, params), 5 * args.repeat
    )
    print(f"  backward_euler, N = {small} nodes       {t_small * 1e3:8.2f} ms")

    k = 346  # 346^2 = 119716 unknowns
    A = laplacian_2d(k)
    b = np.ones(A.shape[0])

    def solve() -> None:
        spla.splu(A).solve(b)

    t_lu = median_time(solve, max(1, args.repeat // 2))
    print(f"scipy splu + solve, 2D Laplacian, {A.shape[0]} unknowns: {t_lu * 1e3:8.1f} ms")
    t_be = median_time(lambda: biology.step(rho_k, psi, H, params), args.repeat)
    print(f"ratio biology step (1e6 nodes, default) / sparse solve: {t_be / t_lu:.3f}")


if __name__ == "__main__":
    main()
