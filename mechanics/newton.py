"""Newton-Raphson with load substepping, returning a frozen result (no printing).

The problem is given as a callable ``evaluate(u, s) -> (r, K_free)``: the full
residual vector at load fraction ``s`` in [0, 1] and the tangent restricted to
the free dofs (CSR). ``evaluate`` raises :class:`StepFailure` for an inadmissible
state (J <= 0, non-finite stress). Fixed dofs are prescribed by ``fixed_values(s)``.

Linear solves. Without a :class:`FactorCache` every iteration solves with
``scipy.sparse.linalg.spsolve`` (SuperLU, MMD on A^T + A with partial pivoting:
the plain reference path). With a cache (``newton_solve(..., cache=, residual=)``)
the tangent is factorized by SuperLU in symmetric mode (MMD on A^T + A, diagonal
pivots preferred: the tangent of a hyperelastic body under dead loads is
symmetric), about 20 times faster at ~120k dofs than with partial pivoting, and
the factorization is kept between Newton iterations and between solves:

- a run that starts without a factorization factorizes at its initial guess
  (``cache.cold_chord``; otherwise full Newton, a new factorization every iteration);
- a run with a factorization does modified Newton (chord) iterations with it,
  computing only residuals, accelerated by Anderson mixing of depth
  ``cache.anderson`` (GMRES-like in the linear limit, preconditioned by the kept
  factorization); it refactorizes at the best iterate so far when the residual
  grows, or when two iterations reduced it by less than ``cache.rate**2`` and the
  tolerance is more than ``cache.max_chord`` iterations away at that rate
  (``_slow``);
- a chord run that fails is repeated as full Newton before load substepping.

With ``NewtonConfig.forcing > 0`` a run from a warm start (not from u = 0) also stops,
after at least one iteration, when the residual fell below ``forcing`` times its
initial value (inexact solves inside a coupling loop).

Converged results agree with the plain path within the Newton tolerance; the
result reports iterations (linear solves) and residuals as before, and the
number of factorizations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .config import NewtonConfig
from .linalg import (  # noqa: F401  (re-exported: the public names of the linear algebra)
    EXCESS_REFRESH,
    FACTORIZATIONS,
    LATEST_REFRESH,
    FactorCache,
    _norm,
    cholmod_available,
)


class StepFailure(Exception):
    """Raised by an ``evaluate`` callable when the state is inadmissible (e.g. J <= 0)."""


#: What an inadmissible state is (the messages of :class:`StepFailure` and of the
#: post-processing's ``ValueError``)
INADMISSIBLE_STRETCH = "J <= 0 or no out-of-plane stretch at some quadrature point"
NONFINITE_STRESS = "non-finite stress"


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
    factorizations
        Tangent factorizations made by this solve on the fast path (0 on the
        plain path, which factorizes once per iteration inside ``spsolve``).
    """

    converged: bool
    iterations: int
    residual_norms: tuple[float, ...]
    increment_norms: tuple[float, ...]
    message: str
    substeps: int = 1
    load_fraction: float = 1.0
    factorizations: int = 0


#: Relative increment regarded as round-off.
_ROUNDOFF = 1e-12

Evaluate = Callable[[np.ndarray, float], tuple[np.ndarray, sp.csr_matrix]]


class _Anderson:
    """Anderson mixing (type II, depth ``m``) of the chord map ``x -> x + f(x)``.

    ``f(x) = -K_a^-1 r(x)`` is the chord increment with the kept factorization.
    The accelerated increment is ``f_k - (dX + dF) gamma`` with ``gamma`` the
    least-squares fit ``min ||f_k - dF gamma||`` over the last ``m`` differences of
    iterates (``dX``) and chord increments (``dF``). In the linear limit this is
    GMRES preconditioned by the kept factorization; it costs a few dot products
    of free-dof vectors per iteration (no BLAS: einsum), and is deterministic.
    """

    def __init__(self, depth: int) -> None:
        self.depth = depth
        self.reset()

    def reset(self) -> None:
        self.dX: list[np.ndarray] = []
        self.dF: list[np.ndarray] = []
        self.x: np.ndarray | None = None
        self.f: np.ndarray | None = None

    def step(self, x: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Increment for the iterate ``x`` (free dofs) whose chord increment is ``f``."""
        if self.depth == 0:
            return f
        if self.x is not None:
            self.dX.append(x - self.x)
            self.dF.append(f - self.f)
            if len(self.dF) > self.depth:
                del self.dX[0], self.dF[0]
        self.x, self.f = x, f  # x: a fresh gather of the iterate's free dofs (not a view)
        if not self.dF:
            return f
        D = np.array(self.dF)  # (m, n)
        G = np.einsum("in,jn->ij", D, D)
        d = np.sqrt(np.diag(G))
        if not np.all(np.isfinite(G)) or np.any(d == 0.0):
            self.reset()
            return f
        Gn = G / np.outer(d, d)
        bn = np.einsum("in,n->i", D, f) / d
        gamma = np.linalg.lstsq(Gn, bn, rcond=1e-10)[0] / d
        out = f.copy()
        for g, dx, df in zip(gamma, self.dX, self.dF, strict=True):
            out -= g * (dx + df)
        return out


def _slow(res_hist: list[float], r: np.ndarray | None, cache: FactorCache, target: float) -> bool:
    """Refactorization test of a chord run at the latest residual ``res_hist[-1]``.

    Refactorize if the last step was inadmissible (``r`` None) or increased the
    residual. Otherwise, without acceleration, if the last step reduced the
    residual by less than ``rate``; with acceleration (its first step is a plain
    chord step, Anderson needs a second one to act), if the last two steps
    together reduced it by less than ``rate**2`` *and*, at the rate of those two
    steps, reaching ``target`` would take more than ``cache.max_chord`` further
    iterations (a chord iteration is a residual and a triangular solve, a
    refactorization costs a tangent assembly and a factorization).
    """
    if r is None:
        return True
    if res_hist[-1] > res_hist[-2]:
        # growth; after the first (plain chord) step, Anderson may still recover
        return not (
            cache.anderson and len(res_hist) == 2 and res_hist[-1] < cache.growth * res_hist[0]
        )
    if cache.anderson == 0:
        return res_hist[-1] > cache.rate * res_hist[-2]
    if len(res_hist) < 3 or res_hist[-1] <= cache.rate**2 * res_hist[-3]:
        return False
    q = np.sqrt(res_hist[-1] / res_hist[-3])
    if q >= 1.0:
        return True
    remaining = np.log(res_hist[-1] / target) / -np.log(q)
    return bool(remaining > cache.max_chord)


def _bookkeep(cache: FactorCache, fresh: bool, stale: int, n_solves: int) -> None:
    """Counters of the refresh rules at the end of a converged run."""
    cache.stale_iterations = 0 if fresh else stale
    cache.excess_iterations = 0 if fresh else cache.excess_iterations + max(0, n_solves - 1)


def _newton_run(
    evaluate: Evaluate,
    u: np.ndarray,
    s: float,
    free: np.ndarray,
    f_norm: float,
    cfg: NewtonConfig,
    length_scale: float,
    cache: FactorCache | None = None,
    residual: Callable[[np.ndarray, float], np.ndarray] | None = None,
    full: bool = False,
) -> tuple[np.ndarray, bool, list[float], list[float], str]:
    """One Newton run at a fixed load fraction; returns (u, ok, res, inc, message).

    With ``cache`` and ``residual``: chord iterations (Anderson-accelerated) with the
    kept factorization, refactorized on slow contraction at the best iterate so
    far; without a kept factorization the first tangent is factorized at ``u``
    (``cache.cold_chord``) or every iteration is full Newton (``full``, or
    ``cold_chord=False``). See the module docstring.
    """
    u = u.copy()
    res_hist: list[float] = []
    inc_hist: list[float] = []
    tol = cfg.atol + cfg.rtol * f_norm
    fast = cache is not None and residual is not None
    # the forcing stop only for warm starts (from a previous solution); a solve from
    # u = 0 (a cold start: the first solve of a run, a restored unloaded state) is
    # exact. Decided from the start itself, so a restored state repeats the same way
    # (and only where the cache's owner allows it: FactorCache.inexact)
    inexact = cfg.forcing > 0.0 and fast and cache.inexact and bool(np.any(u[free] != 0.0))
    if fast and full:
        cache.clear()
    chord = fast and not full and (cache.lu is not None or cache.cold_chord)
    acc = _Anderson(cache.anderson if chord else 0)
    best_u, best_res = None, np.inf
    newton_step = False  # the last increment used a factorization made at its start
    # refresh across solves: the previous solve needed many iterations with an old
    # factorization, so factorize again at the initial guess
    refresh = bool(
        chord
        and cache.lu is not None
        and (
            (cache.refresh and cache.stale_iterations > cache.refresh)
            or (
                cfg.forcing > 0.0
                and cache.excess_refresh
                and cache.excess_iterations > cache.excess_refresh
            )
        )
    )
    stale = 0  # iterations of this run with a factorization made before the run
    factored_at: set[bytes] = set()  # iterates of this run with a factorization
    fresh = False  # a factorization was made in this run
    for it in range(cfg.max_iter + 1):
        K = None
        try:
            if chord and cache.lu is not None and not (refresh and it == 0):
                r = residual(u, s)
            else:
                r, K = evaluate(u, s)
        except StepFailure as exc:
            if chord and best_u is not None:
                # an accelerated/chord step left the admissible set: refactorize at the
                # best iterate (below) instead of failing the run
                r, res = None, np.inf
            else:
                return u, False, res_hist, inc_hist, f"inadmissible state: {exc}"
        if r is not None:
            rf = r[free]
            res = _norm(rf)
            res_hist.append(res)
            if not np.isfinite(res):
                return u, False, res_hist, inc_hist, "non-finite residual"
            if res <= tol and (
                it == 0
                or res <= cfg.atol
                or inc_hist[-1] <= cfg.inc_atol + cfg.inc_rtol * _norm(u[free])
            ):
                if fast:
                    _bookkeep(cache, fresh, stale, it)
                return u, True, res_hist, inc_hist, f"converged in {it} iteration(s)"
            if inexact and it >= 1 and res <= cfg.forcing * res_hist[0]:
                if fast:
                    _bookkeep(cache, fresh, stale, it)
                return u, True, res_hist, inc_hist, f"converged (forcing) in {it} iteration(s)"
            if it >= 2 and inc_hist[-1] <= _ROUNDOFF * (
                _norm(u[free]) + length_scale * np.sqrt(free.size)
            ):
                # The increment is at round-off: no further progress is possible (the
                # residual floor of a finite-strain formulation is ~eps * mu * area).
                if res <= 1e3 * tol + 1e-6 * res_hist[0]:
                    if fast:
                        _bookkeep(cache, fresh, stale, it)
                    return (
                        u,
                        True,
                        res_hist,
                        inc_hist,
                        f"converged to round-off in {it} iteration(s)",
                    )
        if it == cfg.max_iter:
            break
        try:
            if not fast:
                du = spla.spsolve(K.tocsc(), -rf, permc_spec="MMD_AT_PLUS_A")
            else:
                if (
                    chord
                    and K is None
                    and it >= 1
                    and res > tol
                    and _slow(res_hist, r, cache, max(tol, inexact * cfg.forcing * res_hist[0]))
                ):
                    # slow chord contraction: new tangent at the best iterate so far
                    # (unless the last step was already a Newton step from it, or it
                    # raised the residual less than ``restart_growth`` times: a chord
                    # step from an older tangent is then about the Newton step from the
                    # best iterate, and refactorizing there would repeat it)
                    if (
                        res > best_res
                        and not newton_step
                        and not (r is not None and res < cache.restart_growth * best_res)
                    ):
                        u = best_u.copy()
                    r, K = evaluate(u, s)
                    rf = r[free]
                    acc.reset()
                if res < best_res and r is not None:
                    best_u, best_res = u.copy(), res
                newton_step = K is not None
                if newton_step:
                    if chord:
                        # a chord run that comes back to an iterate it factorized at
                        # cycles (the best-iterate restarts repeat themselves): give it
                        # up for full Newton from the start (the caller's fallback)
                        key = FactorCache.anchor_key(u, np.zeros(0))
                        if key in factored_at:
                            return u, False, res_hist, inc_hist, "chord iterations cycle"
                        factored_at.add(key)
                    cache.factor(K, u)
                    fresh = True
                elif not fresh:
                    stale += 1
                du = cache.solve(-rf)
                if chord:
                    du = acc.step(u[free], du)
        except StepFailure as exc:
            return u, False, res_hist, inc_hist, f"inadmissible state: {exc}"
        except RuntimeError as exc:  # singular factor
            if fast:
                cache.clear()
            return u, False, res_hist, inc_hist, f"linear solve failed: {exc}"
        du_norm = _norm(du)  # not finite if an entry is not (or the squares overflow)
        if not np.isfinite(du_norm):
            return u, False, res_hist, inc_hist, "non-finite increment (singular tangent?)"
        u[free] += du
        inc_hist.append(du_norm)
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
    *,
    cache: FactorCache | None = None,
    residual: Callable[[np.ndarray, float], np.ndarray] | None = None,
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
    cache, residual
        Fast path (both or neither): a :class:`FactorCache` kept by the caller
        between solves and ``residual(u, s) -> r (n_dofs,)`` (the residual alone,
        cheaper than ``evaluate``); see the module docstring.

    Returns
    -------
    u, result
        The last iterate (the solution if ``result.converged``) and the result.
    """
    if (cache is None) != (residual is None):
        raise ValueError("newton_solve: give both cache and residual, or neither")
    n_fact0 = cache.factorizations if cache is not None else 0

    def n_fact() -> int:
        return cache.factorizations - n_fact0 if cache is not None else 0

    def run(u_start: np.ndarray, s: float):
        chord = cache is not None and (cache.lu is not None or cache.cold_chord)
        u_end, ok, res, inc, msg = _newton_run(
            evaluate, u_start, s, free, f_norm, config, length_scale, cache, residual
        )
        n_solves = len(inc)
        if not ok and chord:
            # the chord run (stale factorization) did not make it: full Newton from the
            # same start
            u_end, ok, res, inc, msg = _newton_run(
                evaluate, u_start, s, free, f_norm, config, length_scale, cache, residual, True
            )
            n_solves += len(inc)
        return u_end, ok, res, inc, msg, n_solves

    u = np.array(u0, dtype=float, copy=True)
    u[fixed] = fixed_values
    u1, ok, res, inc, msg, iters = run(u, 1.0)
    if ok or config.max_substeps == 0:
        return u1, NewtonResult(
            converged=ok,
            iterations=iters,
            residual_norms=tuple(res),
            increment_norms=tuple(inc),
            message=msg,
            substeps=1,
            load_fraction=1.0 if ok else 0.0,
            factorizations=n_fact(),
        )
    first_msg = msg
    u = np.zeros_like(u)
    s_done, ds, cuts, steps = 0.0, 0.5, 0, 0
    while s_done < 1.0:
        s_try = min(1.0, s_done + ds)
        u_try = u.copy()
        u_try[fixed] = s_try * np.asarray(fixed_values)
        u_new, ok, res, inc, msg, n = run(u_try, s_try)
        iters += n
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
                    factorizations=n_fact(),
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
        factorizations=n_fact(),
    )
