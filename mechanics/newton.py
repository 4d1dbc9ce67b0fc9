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

- a run that starts without a factorization is full Newton (a new tangent and
  factorization every iteration, quadratic convergence);
- a run that starts with one does modified Newton (chord) iterations with it,
  computing only residuals, and refactorizes at the current iterate when an
  iteration reduces the residual by less than ``cache.rate``;
- a chord run that fails is repeated as full Newton before load substepping.

Converged results agree with the plain path within the Newton tolerance; the
result reports iterations (linear solves) and residuals as before, and the
number of factorizations.
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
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


class FactorCache:
    """Sparse LU factorizations of the free-dof tangent kept between Newton solves.

    Each factorization is recorded with its *anchor*: the displacement and the
    context (the density, set by the owner in :attr:`context`) at which the tangent
    was assembled, so that an owner that rolls back its state can select the same
    factorization again (bit-identical repeats; see
    :meth:`mechanics.solver.MechanicsSolver.set_factor_anchor`). The last ``keep``
    factorizations are kept.

    Parameters
    ----------
    rate
        Refactorize when a chord iteration reduces the residual norm by less than
        this factor (``r_k > rate * r_{k-1}``). A chord iteration costs one residual
        and one triangular solve, a refactorization one tangent assembly and one
        factorization (about 30 times more at ~120k dofs), so a slow chord rate
        still pays.
    pivot_threshold
        SuperLU ``diag_pivot_thresh`` (0: always the diagonal pivot).
    keep
        Number of factorizations kept (memory: about 12 bytes per LU nonzero each).

    Attributes
    ----------
    factorizations
        Number of factorizations made so far.
    context
        Array the owner sets before a solve (the density); stored in the anchor.
    anchor
        ``(u, context)`` of the current factorization, or None.
    """

    def __init__(self, rate: float = 0.3, pivot_threshold: float = 1e-3, keep: int = 4) -> None:
        if not 0.0 < rate < 1.0:
            raise ValueError(f"FactorCache rate={rate!r} must be in (0, 1)")
        if keep < 1:
            raise ValueError(f"FactorCache keep={keep!r} must be >= 1")
        self.rate = float(rate)
        self.pivot_threshold = float(pivot_threshold)
        self.keep = int(keep)
        self.factorizations = 0
        self.context: np.ndarray = np.zeros(0)
        self._lus: OrderedDict[bytes, tuple[spla.SuperLU, tuple[np.ndarray, np.ndarray]]] = (
            OrderedDict()
        )
        self._key: bytes | None = None

    @staticmethod
    def anchor_key(u: np.ndarray, context: np.ndarray) -> bytes:
        """Digest of an anchor (exact bytes of both arrays)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(np.ascontiguousarray(u, dtype=float).tobytes())
        h.update(b"|")
        h.update(np.ascontiguousarray(context, dtype=float).tobytes())
        return h.digest()

    @property
    def lu(self) -> spla.SuperLU | None:
        """The current factorization (None: none selected)."""
        entry = self._lus.get(self._key) if self._key is not None else None
        return None if entry is None else entry[0]

    @property
    def anchor(self) -> tuple[np.ndarray, np.ndarray] | None:  # noqa: D102
        entry = self._lus.get(self._key) if self._key is not None else None
        return None if entry is None else entry[1]

    def clear(self) -> None:
        """Deselect the current factorization (the next solve starts with full Newton)."""
        self._key = None

    def select(self, key: bytes) -> bool:
        """Make the kept factorization with anchor digest ``key`` current; False if none."""
        if key in self._lus:
            self._key = key
            self._lus.move_to_end(key)
            return True
        return False

    def factor(self, K: sp.spmatrix, u: np.ndarray | None = None) -> None:
        """Factorize ``K`` (free dofs) with SuperLU in symmetric mode; anchor ``(u, context)``."""
        self._key = None
        lu = spla.splu(
            sp.csc_matrix(K),
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=self.pivot_threshold,
            options={"SymmetricMode": True},
        )
        self.factorizations += 1
        ua = np.zeros(0) if u is None else np.array(u, dtype=float, copy=True)
        anchor = (ua, np.array(self.context, dtype=float, copy=True))
        key = self.anchor_key(*anchor)
        self._lus[key] = (lu, anchor)
        self._lus.move_to_end(key)
        while len(self._lus) > self.keep:
            self._lus.popitem(last=False)
        self._key = key

    def solve(self, b: np.ndarray) -> np.ndarray:
        """Solve with the current factorization."""
        lu = self.lu
        if lu is None:
            raise RuntimeError("FactorCache.solve called before factor")
        return lu.solve(b)


def _norm(x: np.ndarray) -> float:
    """2-norm without BLAS.

    ``np.linalg.norm`` calls BLAS ``dot``, whose threads cost milliseconds per call
    on a busy two-core machine (measured: most of a coarse-mesh coupling run).
    """
    return float(np.sqrt(np.einsum("i,i->", x, x)))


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
    cache: FactorCache | None = None,
    residual: Callable[[np.ndarray, float], np.ndarray] | None = None,
) -> tuple[np.ndarray, bool, list[float], list[float], str]:
    """One Newton run at a fixed load fraction; returns (u, ok, res, inc, message).

    With ``cache`` and ``residual``: full Newton if the cache is empty at the start,
    else chord iterations with refactorization on slow contraction (module docstring).
    """
    u = u.copy()
    res_hist: list[float] = []
    inc_hist: list[float] = []
    tol = cfg.atol + cfg.rtol * f_norm
    fast = cache is not None and residual is not None
    chord = fast and cache.lu is not None
    for it in range(cfg.max_iter + 1):
        K = None
        try:
            if chord:
                r = residual(u, s)
            else:
                r, K = evaluate(u, s)
        except StepFailure as exc:
            return u, False, res_hist, inc_hist, f"inadmissible state: {exc}"
        rf = r[free]
        res = _norm(rf)
        res_hist.append(res)
        if not np.isfinite(res):
            return u, False, res_hist, inc_hist, "non-finite residual"
        inc_ok = (
            it == 0
            or inc_hist[-1] <= cfg.inc_atol + cfg.inc_rtol * _norm(u[free])
            or res <= cfg.atol
        )
        if res <= tol and inc_ok:
            return u, True, res_hist, inc_hist, f"converged in {it} iteration(s)"
        floor = _ROUNDOFF * (_norm(u[free]) + length_scale * np.sqrt(free.size))
        if it >= 2 and inc_hist[-1] <= floor:
            # The increment is at round-off: no further progress is possible (the
            # residual floor of a finite-strain formulation is ~eps * mu * area).
            if res <= 1e3 * tol + 1e-6 * res_hist[0]:
                return u, True, res_hist, inc_hist, f"converged to round-off in {it} iteration(s)"
        if it == cfg.max_iter:
            break
        try:
            if not fast:
                du = spla.spsolve(K.tocsc(), -rf, permc_spec="MMD_AT_PLUS_A")
            else:
                if chord and it >= 1 and res > tol and res > cache.rate * res_hist[-2]:
                    # slow chord contraction: new tangent at the current iterate
                    _, K = evaluate(u, s)
                if K is not None:
                    cache.factor(K, u)
                du = cache.solve(-rf)
        except StepFailure as exc:
            return u, False, res_hist, inc_hist, f"inadmissible state: {exc}"
        except RuntimeError as exc:  # singular factor
            if fast:
                cache.clear()
            return u, False, res_hist, inc_hist, f"linear solve failed: {exc}"
        if not np.all(np.isfinite(du)):
            return u, False, res_hist, inc_hist, "non-finite increment (singular tangent?)"
        u[free] += du
        inc_hist.append(_norm(du))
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
        chord = cache is not None and cache.lu is not None
        u_end, ok, res, inc, msg = _newton_run(
            evaluate, u_start, s, free, f_norm, config, length_scale, cache, residual
        )
        n_solves = len(inc)
        if not ok and chord:
            # the stale factorization did not carry the run: full Newton from the same start
            cache.clear()
            u_end, ok, res, inc, msg = _newton_run(
                evaluate, u_start, s, free, f_norm, config, length_scale, cache, residual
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
