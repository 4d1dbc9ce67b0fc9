"""Newton-Raphson with load substepping, returning a frozen result (no printing).

The problem is given as a callable ``evaluate(u, s) -> (r, K_free)``: the full
residual vector at load fraction ``s`` in [0, 1] and the tangent restricted to
the free dofs (CSR). ``evaluate`` raises :class:`StepFailure` for an inadmissible
state (J <= 0, non-finite stress). Fixed dofs are prescribed by ``fixed_values(s)``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .config import NewtonConfig


class StepFailure(Exception):
    """Raised by an ``evaluate`` callable when the state is inadmissible (e.g. J <= 0)."""


@dataclass(frozen=True, kw_only=True)
class NewtonResult:
    """Outcome of a (substepped) Newton solve.

    Attributes
    ----------
    converged
        True if the full load was reached with converged Newton iterations.
    iterations
        Total number of Newton iterations (linear solves) over all load steps.
    residual_norms
        Free-dof residual 2-norms (N) of the last Newton run, one per iterate.
    increment_norms
        Increment 2-norms (mm) of the last Newton run, one per iteration.
    message
        Human-readable outcome.
    substeps
        Number of load steps of the successful path (1: solved in one step).
    load_fraction
        Fraction of the load reached (1.0 when converged).
    """

    converged: bool
    iterations: int
    residual_norms: tuple[float, ...]
    increment_norms: tuple[float, ...]
    message: str
    substeps: int = 1
    load_fraction: float = 1.0


#: Relative increment regarded as round-off.
_ROUNDOFF = 1e-12

Evaluate = Callable[[np.ndarray, float], tuple[np.ndarray, sp.csr_matrix]]


def _newton_run(
    evaluate: Evaluate,
    u: np.ndarray,
    s: float,
    free: np.ndarray,
    f_norm: float,
    cfg: NewtonConfig,
    length_scale: float,
) -> tuple[np.ndarray, bool, list[float], list[float], str]:
    """One Newton run at a fixed load fraction; returns (u, ok, res, inc, message)."""
    u = u.copy()
    res_hist: list[float] = []
    inc_hist: list[float] = []
    tol = cfg.atol + cfg.rtol * f_norm
    for it in range(cfg.max_iter + 1):
        try:
            r, K = evaluate(u, s)
        except StepFailure as exc:
            return u, False, res_hist, inc_hist, f"inadmissible state: {exc}"
        rf = r[free]
        res = float(np.linalg.norm(rf))
        res_hist.append(res)
        if not np.isfinite(res):
            return u, False, res_hist, inc_hist, "non-finite residual"
        inc_ok = (
            it == 0
            or inc_hist[-1] <= cfg.inc_atol + cfg.inc_rtol * float(np.linalg.norm(u[free]))
            or res <= cfg.atol
        )
        if res <= tol and inc_ok:
            return u, True, res_hist, inc_hist, f"converged in {it} iteration(s)"
        floor = _ROUNDOFF * (float(np.linalg.norm(u[free])) + length_scale * np.sqrt(free.size))
        if it >= 2 and inc_hist[-1] <= floor:
            # The increment is at round-off: no further progress is possible (the
            # residual floor of a finite-strain formulation is ~eps * mu * area).
            if res <= 1e3 * tol + 1e-6 * res_hist[0]:
                return u, True, res_hist, inc_hist, f"converged to round-off in {it} iteration(s)"
        if it == cfg.max_iter:
            break
        try:
            du = spla.spsolve(K.tocsc(), -rf, permc_spec="MMD_AT_PLUS_A")
        except RuntimeError as exc:  # singular factor
            return u, False, res_hist, inc_hist, f"linear solve failed: {exc}"
        if not np.all(np.isfinite(du)):
            return u, False, res_hist, inc_hist, "non-finite increment (singular tangent?)"
        u[free] += du
        inc_hist.append(float(np.linalg.norm(du)))
    return u, False, res_hist, inc_hist, f"no convergence in {cfg.max_iter} iterations"


def newton_solve(
    evaluate: Evaluate,
    u0: np.ndarray,
    free: np.ndarray,
    fixed: np.ndarray,
    fixed_values: np.ndarray,
    f_norm: float,
    config: NewtonConfig,
    length_scale: float = 1.0,
) -> tuple[np.ndarray, NewtonResult]:
    """Solve ``r(u, 1)[free] = 0`` with ``u[fixed] = fixed_values``.

    First a Newton run from ``u0`` at the full load. If it fails, restart from the
    unloaded state ``u = 0`` and go through load fractions ``s`` with an adaptive
    step (halved on failure, at most ``config.max_substeps`` times; doubled after a
    success), fixed values scaled by ``s``.

    Parameters
    ----------
    evaluate
        ``(u, s) -> (residual (n_dofs,), tangent on free dofs (csr))``.
    u0
        Initial guess (n_dofs,); its fixed entries are overwritten.
    free, fixed
        Free and fixed dof indices.
    fixed_values
        Values of the fixed dofs at the full load.
    f_norm
        Norm of the external force for the relative residual test (N).
    config
        Newton settings.
    length_scale
        Size of the body (mm); with the dof count it sets the round-off level of
        the increment (``1e-12 * (||u|| + L sqrt(n_free))``): when the increment is
        that small and the residual within 1000 x its tolerance, the run is reported
        converged to round-off (the residual floor of a finite-strain formulation
        is ~ eps * mu * area, independent of the load).

    Returns
    -------
    u, result
        The last iterate (the solution if ``result.converged``) and the result.
    """
    u = np.array(u0, dtype=float, copy=True)
    u[fixed] = fixed_values
    u1, ok, res, inc, msg = _newton_run(evaluate, u, 1.0, free, f_norm, config, length_scale)
    iters = len(inc)
    if ok or config.max_substeps == 0:
        return u1, NewtonResult(
            converged=ok,
            iterations=iters,
            residual_norms=tuple(res),
            increment_norms=tuple(inc),
            message=msg,
            substeps=1,
            load_fraction=1.0 if ok else 0.0,
        )
    first_msg = msg
    u = np.zeros_like(u)
    s_done, ds, cuts, steps = 0.0, 0.5, 0, 0
    while s_done < 1.0:
        s_try = min(1.0, s_done + ds)
        u_try = u.copy()
        u_try[fixed] = s_try * np.asarray(fixed_values)
        u_new, ok, res, inc, msg = _newton_run(
            evaluate, u_try, s_try, free, f_norm, config, length_scale
        )
        iters += len(inc)
        if ok:
            u, s_done, steps = u_new, s_try, steps + 1
            ds = min(2.0 * ds, 1.0 - s_done) if s_done < 1.0 else ds
        else:
            cuts += 1
            if cuts > config.max_substeps:
                return u_new, NewtonResult(
                    converged=False,
                    iterations=iters,
                    residual_norms=tuple(res),
                    increment_norms=tuple(inc),
                    message=(
                        f"failed after {config.max_substeps} step halvings at load fraction "
                        f"{s_try:.4g} ({msg}); full step: {first_msg}"
                    ),
                    substeps=steps,
                    load_fraction=s_done,
                )
            ds *= 0.5
    return u, NewtonResult(
        converged=True,
        iterations=iters,
        residual_norms=tuple(res),
        increment_norms=tuple(inc),
        message=f"converged with {steps} load step(s) after the full step failed ({first_msg})",
        substeps=steps,
        load_fraction=1.0,
    )
