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

import hashlib
import time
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


#: ``FactorCache.refresh`` of owners that start each solve from the latest solution and
#: need no bit-identical repeats (``MechanicsParticipant(warm_start="latest")``,
#: Mechanics.fmu with ``warm_start = 1``); chosen by measurement, see the README.
LATEST_REFRESH = 4

#: The same for inexact solves (``NewtonConfig.forcing > 0``), whose ideal is one chord
#: iteration per solve: a solve factorizes again at its initial guess when the solves
#: since the current factorization made more than this many iterations beyond their
#: first (``FactorCache.excess_iterations``). A chord iteration (residual and
#: triangular solve) costs about 1/7 of a tangent assembly plus factorization at 17k
#: to 124k dofs, so this pays the extra iterations up to about the price of a new
#: factorization and then buys one (the rent-or-buy rule).
EXCESS_REFRESH = 7

#: Factorization backends of :class:`FactorCache` (``NewtonConfig.factorization``).
FACTORIZATIONS = ("auto", "cholmod", "superlu")


def cholmod_available() -> bool:
    """True if CHOLMOD (through ``cvxopt``, the ``fast`` extra) can be imported."""
    try:
        from cvxopt import cholmod  # noqa: F401
    except ImportError:
        return False
    return True


class _SuperLUFactor:
    """SuperLU in symmetric mode (MMD on A^T + A, diagonal pivots preferred)."""

    kind = "superlu"

    def __init__(self, K: sp.csc_matrix, pivot_threshold: float) -> None:
        self.lu = spla.splu(
            K,
            permc_spec="MMD_AT_PLUS_A",
            diag_pivot_thresh=pivot_threshold,
            options={"SymmetricMode": True},
        )
        self.nnz = int(self.lu.L.nnz + self.lu.U.nnz)

    def solve(self, b: np.ndarray) -> np.ndarray:
        return self.lu.solve(b)


class _CholmodFactor:
    """One numeric CHOLMOD factorization (a symbolic factor object, recycled)."""

    kind = "cholmod"

    def __init__(self, F, pattern: _CholmodPattern) -> None:
        self.F, self.pattern = F, pattern
        self.nnz = None  # not reported by cvxopt

    def solve(self, b: np.ndarray) -> np.ndarray:
        from cvxopt import cholmod, matrix

        X = matrix(np.ascontiguousarray(b, dtype=float))
        cholmod.solve(self.F, X)
        return np.asarray(X).reshape(-1)


class _CholmodPattern:
    """The sparsity pattern of a tangent with its CHOLMOD symbolic analysis.

    The lower triangle of the (sorted) CSC pattern is copied once into a ``cvxopt``
    sparse matrix; a new tangent of the same pattern only replaces its values (a few
    ms at 160k dofs, against 0.4 s for building it). The symbolic analysis (AMD
    ordering, supernodes: about 0.2 s at 160k dofs) is done once per factor object,
    and factor objects of evicted factorizations are recycled (the numeric
    factorization overwrites them), so the analysis is not repeated while the
    pattern stays the same.
    """

    def __init__(self, K: sp.csc_matrix) -> None:
        from cvxopt import amd, spmatrix

        self.indptr = K.indptr.copy()
        self.indices = K.indices.copy()
        n = K.shape[0]
        col = np.repeat(np.arange(n, dtype=np.int64), np.diff(K.indptr))
        self.mask = K.indices >= col
        rows = K.indices[self.mask].astype(np.int64)
        self.A = spmatrix(K.data[self.mask], rows, col[self.mask], (n, n), "d")
        colptr, rowind, _ = self.A.CCS
        if not (
            np.array_equal(
                np.asarray(colptr).ravel(),
                np.r_[0, np.cumsum(np.bincount(col[self.mask], minlength=n))],
            )
            and np.array_equal(np.asarray(rowind).ravel(), rows)
        ):  # pragma: no cover - cvxopt keeps the sorted CSC order; checked, not assumed
            raise RuntimeError("cvxopt reordered the tangent pattern")
        self.perm = amd.order(self.A)
        self.free: list = []  # recycled factor objects
        #: the index arrays of the matrix this pattern was made from (``same_arrays``)
        self._src: tuple[np.ndarray, np.ndarray] | None = (K.indptr, K.indices)
        #: whether tangents of this pattern passed the symmetry test (None: not tested)
        self.symmetric: bool | None = None

    def matches(self, K: sp.csc_matrix) -> bool:
        if self.same_arrays(K):
            return True
        if np.array_equal(K.indptr, self.indptr) and np.array_equal(K.indices, self.indices):
            self._src = (K.indptr, K.indices)
            return True
        return False

    def same_arrays(self, K: sp.spmatrix) -> bool:
        """True if ``K``'s index arrays are the memory last found equal to this pattern.

        The solver builds every tangent on the same (sorted) index arrays (scipy wraps
        them in new views), so a new tangent of the mesh is recognized without
        comparing 4 M indices or checking their order again. The arrays of that match
        are referenced here, so their memory stays theirs; their owner never writes
        into them.
        """
        src = self._src
        return (
            src is not None and _same_memory(K.indptr, src[0]) and _same_memory(K.indices, src[1])
        )

    def factor(self, K: sp.csc_matrix) -> _CholmodFactor:
        """Numeric factorization of ``K``; ArithmeticError if not positive definite."""
        from cvxopt import cholmod, matrix

        self.A.V = matrix(np.ascontiguousarray(K.data[self.mask]))
        F = self.free.pop() if self.free else cholmod.symbolic(self.A, p=self.perm)
        try:
            cholmod.numeric(self.A, F)
        except ArithmeticError:
            self.free.append(F)
            raise
        return _CholmodFactor(F, self)

    def release(self, fac: _CholmodFactor) -> None:
        self.free.append(fac.F)


def _same_memory(a: np.ndarray, b: np.ndarray) -> bool:
    """``a`` and ``b`` view the same elements of the same buffer (same start, layout)."""
    return (
        a is b
        or a.__array_interface__["data"][0] == b.__array_interface__["data"][0]
        and a.shape == b.shape
        and a.strides == b.strides
        and a.dtype == b.dtype
    )


def _asymmetry(K: sp.csc_matrix) -> float:
    """||K x - K^T x|| / ||K x|| for a fixed pseudo-random x (two products)."""
    x = np.sin(np.arange(K.shape[0], dtype=float) * 0.7 + 0.3)
    a, b = K @ x, K.T @ x
    return _norm(a - b) / max(_norm(a), 1e-300)


class FactorCache:
    """Sparse factorizations of the free-dof tangent kept between Newton solves.

    Each factorization is recorded with its *anchor*: the displacement and the
    context (the density, set by the owner in :attr:`context`) at which the tangent
    was assembled, so that an owner that rolls back its state can select the same
    factorization again (bit-identical repeats; see
    :meth:`mechanics.solver.MechanicsSolver.set_factor_anchor`). The last ``keep``
    factorizations are kept.

    Backends (``backend``): ``"cholmod"``, the supernodal sparse Cholesky of
    CHOLMOD through ``cvxopt`` (the optional ``fast`` extra; 6-7 times faster than
    SuperLU at the paper's 124k-163k dofs), with the symbolic analysis kept for the
    mesh's pattern; ``"superlu"``, SuperLU in symmetric mode (the default install);
    ``"auto"`` (default), CHOLMOD when cvxopt is installed, else SuperLU. The
    tangent of a hyperelastic body under dead loads is symmetric and, at a stable
    equilibrium, positive definite. A tangent that is not symmetric (checked with
    two products, relative 1e-8) or not positive definite (CHOLMOD stops) is
    factorized by SuperLU instead, counted in :attr:`fallbacks`.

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
    anderson
        Depth of the Anderson acceleration of the chord iterations (0: plain chord
        iterations, refactorized by the ``rate`` test alone).
    cold_chord
        A solve without a kept factorization factorizes once at its initial guess
        and continues with chord iterations (False: full Newton, a factorization
        per iteration, until the first solve converged).
    max_chord
        With acceleration, refactorize on slow contraction only when reaching the
        tolerance at the observed rate would take more than this many further
        chord iterations (a factorization plus tangent costs about 20 chord
        iterations at 17k-124k dofs).
    growth
        With acceleration, a first chord step that increases the residual by less
        than this factor is left to Anderson's second step instead of refactorizing.
    backend
        ``"auto"``, ``"cholmod"`` or ``"superlu"`` (above).
    refresh
        Across solves (0: off): a solve whose previous solve needed more than this
        many iterations with a factorization made before it factorizes again at its
        initial guess. The per-solve rule (``max_chord``) weighs a refactorization
        against the rest of one solve only; inside a coupling loop a fresh
        factorization also serves the next solves, so a stale one that makes every
        solve slow is replaced. The decision depends on the previous solve, so an
        owner that needs bit-identical repeats after restoring an older state keeps
        it off (Mechanics.fmu with ``warm_start = 0``).
    excess_refresh
        Across inexact solves (``NewtonConfig.forcing > 0``; 0: off): a solve
        factorizes again at its initial guess when the solves since the current
        factorization made more than this many iterations beyond their first
        (:data:`EXCESS_REFRESH`). Off in exact-restore mode, as ``refresh``.
    symmetric_per_pattern
        Test the symmetry (two sparse products, about 11 ms at paper FP) only for the
        first tangent of each sparsity pattern, and take the answer for the later
        tangents built on the same index arrays. For an owner whose tangents are
        symmetric or not by construction (:class:`~mechanics.solver.MechanicsSolver`:
        hyperelastic laws under dead loads); False (default): every tangent is tested.

    Attributes
    ----------
    factorizations
        Number of factorizations made so far.
    factor_seconds
        Wall time spent in them (the numeric factorizations, with the symbolic
        analysis when the pattern is new), for cost ratios measured in the same run.
    fallbacks
        Factorizations done by SuperLU although the backend is CHOLMOD.
    stale_iterations
        Iterations of the last solve made with a factorization from before that
        solve (the ``refresh`` test).
    excess_iterations
        Iterations beyond the first of each solve since the current factorization
        (the ``excess_refresh`` test).
    backend
        The backend in use (``"cholmod"`` or ``"superlu"``; ``"auto"`` resolved).
    context
        Array the owner sets before a solve (the density); stored in the anchor.
    anchor
        ``(u, context)`` of the current factorization, or None.
    """

    def __init__(
        self,
        rate: float = 0.3,
        pivot_threshold: float = 1e-3,
        keep: int = 4,
        anderson: int = 5,
        cold_chord: bool = True,
        max_chord: float = 10.0,
        growth: float = 10.0,
        backend: str = "auto",
        refresh: int = 0,
        excess_refresh: int = 0,
        symmetric_per_pattern: bool = False,
    ) -> None:
        if not 0.0 < rate < 1.0:
            raise ValueError(f"FactorCache rate={rate!r} must be in (0, 1)")
        if keep < 1:
            raise ValueError(f"FactorCache keep={keep!r} must be >= 1")
        if anderson < 0:
            raise ValueError(f"FactorCache anderson={anderson!r} must be >= 0")
        if refresh < 0 or excess_refresh < 0:
            raise ValueError(
                f"FactorCache refresh={refresh!r} and excess_refresh={excess_refresh!r} "
                "must be >= 0"
            )
        if backend not in FACTORIZATIONS:
            raise ValueError(f"FactorCache backend={backend!r} is not one of {FACTORIZATIONS}")
        if backend == "auto":
            backend = "cholmod" if cholmod_available() else "superlu"
        elif backend == "cholmod" and not cholmod_available():
            raise ImportError(
                "factorization 'cholmod' needs cvxopt (CHOLMOD): "
                "pip install 'bone-cosim[fast]', or choose factorization = 'superlu'"
            )
        self.backend = backend
        self.symmetric_per_pattern = bool(symmetric_per_pattern)
        self.rate = float(rate)
        self.anderson = int(anderson)
        self.max_chord = float(max_chord)
        self.growth = float(growth)
        self.cold_chord = bool(cold_chord)
        self.pivot_threshold = float(pivot_threshold)
        self.keep = int(keep)
        self.factorizations = 0
        self.factor_seconds = 0.0
        self.fallbacks = 0
        self.refresh = int(refresh)
        self.stale_iterations = 0
        self.excess_refresh = int(excess_refresh)
        self.excess_iterations = 0
        self.context: np.ndarray = np.zeros(0)
        self._lus: OrderedDict[bytes, tuple[_SuperLUFactor | _CholmodFactor, tuple]] = OrderedDict()
        self._key: bytes | None = None
        self._pattern: _CholmodPattern | None = None

    @staticmethod
    def anchor_key(u: np.ndarray, context: np.ndarray) -> bytes:
        """Digest of an anchor (exact bytes of both arrays)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(np.ascontiguousarray(u, dtype=float).tobytes())
        h.update(b"|")
        h.update(np.ascontiguousarray(context, dtype=float).tobytes())
        return h.digest()

    @property
    def lu(self) -> _SuperLUFactor | _CholmodFactor | None:
        """The current factorization (None: none selected); ``.solve(b)``, ``.kind``."""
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

    def use_latest(self, latest: bool) -> None:
        """Set the refresh rule for an owner's rollback mode.

        ``latest`` (each solve starts from the latest solution, no bit-identical
        repeats needed): ``refresh = LATEST_REFRESH`` and ``excess_refresh =
        EXCESS_REFRESH``; otherwise (exact restores) both off.
        """
        self.refresh = LATEST_REFRESH if latest else 0
        self.excess_refresh = EXCESS_REFRESH if latest else 0

    def _evict(self, n_keep: int) -> None:
        while len(self._lus) > n_keep:
            _, (fac, _) = self._lus.popitem(last=False)
            if isinstance(fac, _CholmodFactor) and fac.pattern is self._pattern:
                self._pattern.release(fac)

    def _symmetric(self, K: sp.spmatrix) -> bool:
        """The symmetry test of the CHOLMOD path (see ``symmetric_per_pattern``)."""
        if self.symmetric_per_pattern and self._pattern is not None:
            pat = self._pattern
            if pat.same_arrays(K) and pat.symmetric is not None:
                return pat.symmetric
        return _asymmetry(K) <= 1e-8

    def _factorize(self, K: sp.spmatrix) -> _SuperLUFactor | _CholmodFactor:
        if self.backend == "cholmod" and self._symmetric(K):
            # symmetric: the CSC arrays of K^T (the CSR arrays of K, no conversion)
            Kc = K.T.tocsc() if K.format == "csr" else K.tocsc()
            known = self._pattern is not None and self._pattern.same_arrays(Kc)
            if not known and not Kc.has_sorted_indices:
                Kc = Kc.sorted_indices()
            if not known and (self._pattern is None or not self._pattern.matches(Kc)):
                self._evict(0)  # factor objects of the old pattern are not recycled
                self._pattern = _CholmodPattern(Kc)
            if self._pattern.symmetric is None:
                self._pattern.symmetric = True
            try:
                return self._pattern.factor(Kc)
            except ArithmeticError:
                pass  # not positive definite
        if self.backend == "cholmod":
            self.fallbacks += 1
        return _SuperLUFactor(sp.csc_matrix(K), self.pivot_threshold)

    def factor(self, K: sp.spmatrix, u: np.ndarray | None = None) -> None:
        """Factorize ``K`` (free dofs); anchor ``(u, context)``."""
        self._key = None
        # the new factorization replaces the oldest one when the cache is full: its
        # factor object is recycled (CHOLMOD) before the new one is made
        self._evict(self.keep - 1)
        t0 = time.perf_counter()
        fac = self._factorize(K if sp.issparse(K) else sp.csc_matrix(K))
        self.factor_seconds += time.perf_counter() - t0
        self.factorizations += 1
        ua = np.zeros(0) if u is None else np.array(u, dtype=float, copy=True)
        anchor = (ua, np.array(self.context, dtype=float, copy=True))
        key = self.anchor_key(*anchor)
        old = self._lus.pop(key, None)
        if isinstance(old and old[0], _CholmodFactor) and old[0].pattern is self._pattern:
            self._pattern.release(old[0])
        self._lus[key] = (fac, anchor)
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
    inexact = cfg.forcing > 0.0 and fast and bool(np.any(u[free] != 0.0))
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
                    # (unless the last step was already a Newton step from it)
                    if res > best_res and not newton_step:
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
