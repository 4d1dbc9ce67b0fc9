"""Sparse linear algebra of the Newton solver: factorization backends and the cache.

The free-dof tangent is factorized by SuperLU in symmetric mode (MMD on A^T + A,
diagonal pivots preferred: the tangent of a hyperelastic body under dead loads is
symmetric), or by CHOLMOD (through ``cvxopt``, the ``fast`` extra) when the tangent
is symmetric positive definite. :class:`FactorCache` keeps factorizations between
Newton iterations and between solves, each with its anchor (the displacement and
context it was made at), so that an owner can return to a factorization
bit-identically; :mod:`mechanics.newton` decides when to use and refresh them.
"""

from __future__ import annotations

import hashlib
import time
from collections import OrderedDict

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

#: ``FactorCache.refresh`` of owners that start each solve from the latest solution and
#: need no bit-identical repeats (``MechanicsParticipant(warm_start="latest")``,
#: Mechanics.fmu with ``warm_start = 1``); chosen by measurement (docs/performance.md).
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
    restart_growth
        A chord run that refactorizes because its residual grew does so at the
        current iterate when the residual is less than this factor above the best
        iterate's, else at the best iterate (1: always at the best iterate). A chord
        step from a tangent made at or near the best iterate is about the Newton step
        from there: refactorizing at the best iterate would repeat it (a load jump,
        where nearly void elements make the linear prediction overshoot, then the
        next Newton step converges). Example 2, paper size, through the FMUs: 49 ->
        36 factorizations (HF) and 64 -> 56 (FP) over the 140 steps.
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
    inexact
        Whether solves may stop at the forcing test (``NewtonConfig.forcing > 0``).
        An inexact solve is accurate only to ``forcing`` times its initial residual;
        that error shrinks only when each solve starts from the previous iterate of a
        loop that repeats the step until it converges. So an owner in exact-restore
        mode, whose every solve starts from the step's start, turns it off
        (:meth:`use_latest`); default True.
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
    solves
        Number of triangular solves (:meth:`solve`) made so far.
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
    pinned
        Anchor digests of factorizations that a full cache evicts only when no other
        is left (set by an owner: the other load cases' factorizations while one case
        is solved, :class:`~mechanics.loadset.LoadSetSolver`).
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
        restart_growth: float = 100.0,
        backend: str = "auto",
        refresh: int = 0,
        excess_refresh: int = 0,
        symmetric_per_pattern: bool = False,
        inexact: bool = True,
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
        if not restart_growth >= 1.0:
            raise ValueError(f"FactorCache restart_growth={restart_growth!r} must be >= 1")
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
        self.restart_growth = float(restart_growth)
        self.cold_chord = bool(cold_chord)
        self.pivot_threshold = float(pivot_threshold)
        self.keep = int(keep)
        self.factorizations = 0
        self.solves = 0
        self.factor_seconds = 0.0
        self.fallbacks = 0
        self.refresh = int(refresh)
        self.stale_iterations = 0
        self.excess_refresh = int(excess_refresh)
        self.excess_iterations = 0
        self.inexact = bool(inexact)
        self.context: np.ndarray = np.zeros(0)
        self._lus: OrderedDict[bytes, tuple[_SuperLUFactor | _CholmodFactor, tuple]] = OrderedDict()
        self._key: bytes | None = None
        self._pattern: _CholmodPattern | None = None
        #: anchor digests evicted only when nothing else is left (an owner's other
        #: problems' factorizations, e.g. the other load cases while one is solved)
        self.pinned: frozenset[bytes] = frozenset()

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

    @property
    def current_key(self) -> bytes | None:
        """Anchor digest of the current factorization (None: none selected)."""
        return self._key if self._key in self._lus else None

    def entry(self, key: bytes | None) -> tuple | None:
        """``(factor, (u, context))`` kept under ``key``, or None; selects nothing.

        Read-only access for products with a kept factorization
        (:mod:`mechanics.sensitivity`): the current selection and the eviction order
        are unchanged.
        """
        return None if key is None else self._lus.get(key)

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

    def retain(self, keys: list[bytes]) -> None:
        """Keep only the factorizations with the anchor digests ``keys``, oldest first.

        The others are dropped, and the kept ones are ordered as given, so that the
        next evictions depend on ``keys`` alone and not on the history of selections
        (an owner with several factorizations in its state, e.g. one per load case,
        then repeats a restored step bit for bit). The current one stays selected if
        kept.
        """
        want = [k for k in dict.fromkeys(keys) if k in self._lus]
        for key in [k for k in self._lus if k not in set(want)]:
            fac, _ = self._lus.pop(key)
            if isinstance(fac, _CholmodFactor) and fac.pattern is self._pattern:
                self._pattern.release(fac)
        for key in want:
            self._lus.move_to_end(key)
        if self._key not in self._lus:
            self._key = None

    def use_latest(self, latest: bool) -> None:
        """Set the refresh rule for an owner's rollback mode.

        ``latest`` (each solve starts from the latest solution, no bit-identical
        repeats needed): ``refresh = LATEST_REFRESH``, ``excess_refresh =
        EXCESS_REFRESH`` and inexact solves allowed; otherwise (exact restores: every
        solve of a step starts from the step's start, so an inexact solve's error
        would not shrink as a coupling loop converges) all three off.
        """
        self.refresh = LATEST_REFRESH if latest else 0
        self.excess_refresh = EXCESS_REFRESH if latest else 0
        self.inexact = bool(latest)

    def _evict(self, n_keep: int) -> None:
        """Drop the oldest factorizations down to ``n_keep``, the :attr:`pinned` ones last."""
        while len(self._lus) > n_keep:
            key = next((k for k in self._lus if k not in self.pinned), None)
            if key is None:
                key = next(iter(self._lus))
            fac, _ = self._lus.pop(key)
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
        self.solves += 1
        return lu.solve(b)


def _norm(x: np.ndarray) -> float:
    """2-norm without BLAS.

    ``np.linalg.norm`` calls BLAS ``dot``, whose threads cost milliseconds per call
    on a busy two-core machine (measured: most of a coarse-mesh coupling run).
    """
    return float(np.sqrt(np.einsum("i,i->", x, x)))


class GmresInfo:
    """Outcome of :func:`gmres`.

    ``converged``, ``iterations``, ``preconditioner_calls`` and ``residual`` (the final
    residual norm estimate relative to ``|b|``).
    """

    __slots__ = ("converged", "iterations", "preconditioner_calls", "residual")

    def __init__(self, converged: bool, iterations: int, calls: int, residual: float) -> None:
        self.converged, self.iterations = converged, iterations
        self.preconditioner_calls, self.residual = calls, residual


def gmres(
    apply,
    b: np.ndarray,
    *,
    precondition=None,
    rtol: float = 1e-10,
    atol: float = 0.0,
    max_iter: int = 40,
) -> tuple[np.ndarray, GmresInfo]:
    """Right-preconditioned GMRES from ``x = 0``, without restarts.

    Solves ``A x = b`` for ``A`` given as ``apply(v) -> A v``, preconditioned by
    ``precondition(v) -> M^-1 v`` (the identity if None), until the residual norm is
    below ``max(rtol |b|, atol)`` or ``max_iter`` iterations. The preconditioned
    vectors are kept (flexible GMRES: one preconditioner call per iteration, none to
    form the solution). Hand-written rather than ``scipy.sparse.linalg.gmres``: the
    preconditioner calls are counted (each is a triangular solve of the caller's
    factorization) and the stopping rule is the same across scipy versions.
    """
    b = np.asarray(b, dtype=float)
    beta = _norm(b)
    if beta == 0.0:
        return np.zeros_like(b), GmresInfo(True, 0, 0, 0.0)
    P = precondition if precondition is not None else (lambda v: v)
    target = max(rtol * beta, atol)
    Q = [b / beta]
    Z: list[np.ndarray] = []
    H = np.zeros((max_iter + 1, max_iter))
    y = np.zeros(0)
    res = beta
    k = 0
    for k in range(max_iter):
        z = np.asarray(P(Q[k]), dtype=float)
        Z.append(z)
        w = np.asarray(apply(z), dtype=float).copy()
        for _ in range(2):  # modified Gram-Schmidt, re-orthogonalized once
            for i in range(k + 1):
                h = float(np.einsum("i,i->", Q[i], w))
                w -= h * Q[i]
                H[i, k] += h
        hn = _norm(w)
        H[k + 1, k] = hn
        e1 = np.zeros(k + 2)
        e1[0] = beta
        Hk = H[: k + 2, : k + 1]
        y = np.linalg.lstsq(Hk, e1, rcond=None)[0]
        res = _norm(Hk @ y - e1)
        if res <= target or hn <= 1e-14 * beta or not np.isfinite(res):
            break
        Q.append(w / hn)
    x = np.zeros_like(b)
    for yi, zi in zip(y, Z, strict=False):
        x += yi * zi
    ok = bool(np.isfinite(res) and res <= max(target, 1e-13 * beta) * (1 + 1e-12))
    return x, GmresInfo(ok, k + 1, len(Z), res / beta)
