"""Relaxation and acceleration of the coupling fixed point ``x = H(x)``.

In every coupling iteration the master sends ``x_k`` into the participants and
gets ``x~_k = H(x_k)`` back; the residual is ``r_k = x~_k - x_k``. An
acceleration turns ``(x_k, x~_k)`` into the next input ``x_{k+1}``:

- :class:`NoAcceleration`: ``x_{k+1} = x~_k`` (plain fixed point);
- :class:`ConstantRelaxation`: ``x_{k+1} = x_k + omega r_k``;
- :class:`AitkenRelaxation`: constant relaxation with the dynamic factor
  ``omega_k = -omega_{k-1} r_{k-1}.(r_k - r_{k-1}) / |r_k - r_{k-1}|^2``; the
  first iteration of a step uses the last factor of the previous step, capped
  at the initial factor (as preCICE);
- :class:`IQNILS`: interface quasi-Newton with inverse least squares
  (Degroote et al. 2009): ``x_{k+1} = x~_k + W alpha`` with
  ``alpha = argmin |V alpha + r_k|``, ``V`` the residual differences and ``W``
  the output differences, newest first, optionally with the columns of the
  last ``reuse`` macro steps; linearly dependent columns are dropped by a QR
  filter (a column is dropped when its part orthogonal to the newer columns is
  below ``filter_eps`` times its norm). The first iteration of a step uses
  constant relaxation unless reused columns exist. With an initial diagonal
  Jacobian ``J0`` of the residual (``gain = -J0^-1``, set by the master) the
  update is the multi-secant one with that initial guess,
  ``x_{k+1} = x_k + gain (r_k + V alpha) + (W - V) alpha`` (``gain = 1`` is
  plain IQN-ILS), and the first iteration is ``x_k + gain r_k``.

Every acceleration clips its result to the bounds given by the master (density
in ``[rho_min, rho_max]``, strain energy ``>= 0``), so a quasi-Newton step never
sends a participant an inadmissible value. IQN-ILS works on the vector scaled
entry by entry by ``scaling`` (set by the master per field) so that fields of
different magnitudes weigh alike.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
from scipy.linalg import solve_triangular


class Acceleration:
    """Base class: the plain fixed point with bounds.

    Attributes
    ----------
    omega
        Relaxation factor used in the last update (``nan`` for quasi-Newton
        updates).
    """

    def __init__(self) -> None:
        self.lower: np.ndarray | None = None
        self.upper: np.ndarray | None = None
        self.scaling: np.ndarray | None = None
        self.omega: float = 1.0
        self._k = 0

    def set_bounds(self, lower: np.ndarray | None, upper: np.ndarray | None) -> None:
        """Entry-wise bounds applied to every update (None = unbounded)."""
        self.lower = None if lower is None else np.asarray(lower, dtype=float)
        self.upper = None if upper is None else np.asarray(upper, dtype=float)

    def set_scaling(self, scaling: np.ndarray | None) -> None:
        """Entry-wise positive scaling of the vector (used by quasi-Newton)."""
        self.scaling = None if scaling is None else np.asarray(scaling, dtype=float)

    def start_step(self) -> None:
        """Start a new macro step."""
        self._k = 0

    def end_step(self, converged: bool = True, reusable: bool = True) -> None:
        """End of a macro step (quasi-Newton keeps its columns for reuse if ``reusable``)."""

    def get_state(self) -> dict[str, np.ndarray]:
        """What this acceleration carries from one macro step to the next.

        Flat dict of arrays (``np.savez``-ready), taken between steps; restoring
        it with :meth:`set_state` in a fresh object continues exactly as this one
        would. Empty for the memoryless ones.
        """
        return {}

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore what :meth:`get_state` returned (between steps)."""

    def _clip(self, x: np.ndarray) -> np.ndarray:
        if self.lower is not None or self.upper is not None:
            x = np.clip(x, self.lower, self.upper)
        return x

    def update(self, x_in: np.ndarray, x_out: np.ndarray) -> np.ndarray:
        """Next input from the input ``x_in`` and output ``x_out`` of this iteration."""
        x = self._update(np.asarray(x_in, dtype=float), np.asarray(x_out, dtype=float))
        self._k += 1
        return self._clip(x)

    def _update(self, x_in: np.ndarray, x_out: np.ndarray) -> np.ndarray:
        self.omega = 1.0
        return x_out.copy()


class NoAcceleration(Acceleration):
    """``x_{k+1} = x~_k``."""


class ConstantRelaxation(Acceleration):
    """``x_{k+1} = x_k + omega (x~_k - x_k)`` with a fixed ``omega``."""

    def __init__(self, omega: float) -> None:
        super().__init__()
        self.omega = float(omega)
        self._omega0 = float(omega)

    def _update(self, x_in: np.ndarray, x_out: np.ndarray) -> np.ndarray:
        self.omega = self._omega0
        return x_in + self._omega0 * (x_out - x_in)


class AitkenRelaxation(Acceleration):
    """Dynamic (Aitken) under-relaxation; ``omega`` is the initial factor."""

    def __init__(self, omega: float) -> None:
        super().__init__()
        self._omega0 = float(omega)
        self.omega = float(omega)
        self._r_prev: np.ndarray | None = None

    def start_step(self) -> None:  # noqa: D102
        super().start_step()
        self.omega = float(np.sign(self.omega) * min(abs(self.omega), abs(self._omega0)))
        if self.omega == 0.0:
            self.omega = self._omega0
        self._r_prev = None

    def _update(self, x_in: np.ndarray, x_out: np.ndarray) -> np.ndarray:
        r = x_out - x_in
        if self.scaling is not None:
            rs = r / self.scaling
        else:
            rs = r
        if self._r_prev is not None:
            dr = rs - self._r_prev
            den = float(dr @ dr)
            if den > 0.0:
                self.omega = -self.omega * float(self._r_prev @ dr) / den
        self._r_prev = rs
        return x_in + self.omega * r

    def get_state(self) -> dict[str, np.ndarray]:  # noqa: D102
        return {"aitken.omega": np.array(self.omega, dtype=float)}

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:  # noqa: D102
        if "aitken.omega" in state:
            w = float(np.asarray(state["aitken.omega"]))
            if not np.isfinite(w):
                raise ValueError(f"master state aitken.omega={w!r} is not finite")
            self.omega = w


class IQNILS(Acceleration):
    """Interface quasi-Newton, inverse least squares (IQN-ILS).

    Parameters
    ----------
    omega
        Relaxation of the first iteration of a step (when no columns exist).
    reuse
        Number of past macro steps whose columns are kept (0: none). If the
        residual grows above the step's best while such columns are in the
        model, they are dropped (they describe the past steps, not this one)
        and the step restarts from its best iterate, as with ``reuse = 0``.
    filter_eps
        QR filter threshold (relative), in (0, 1).
    max_columns
        At most this many columns (newest kept).
    """

    def __init__(
        self, omega: float, reuse: int = 0, filter_eps: float = 1e-1, max_columns: int = 100
    ) -> None:
        super().__init__()
        self._omega0 = float(omega)
        self.omega = float(omega)
        self.reuse = int(reuse)
        self.filter_eps = float(filter_eps)
        self.max_columns = int(max_columns)
        self._V: list[np.ndarray] = []  # this step, newest first
        self._W: list[np.ndarray] = []
        self._old: list[tuple[list[np.ndarray], list[np.ndarray]]] = []  # newest first
        self._r_prev: np.ndarray | None = None
        self._xt_prev: np.ndarray | None = None
        #: number of columns used in the last update, after filtering
        self.n_columns = 0
        #: number of columns dropped by the filter in the last update
        self.n_filtered = 0
        #: how often the reused columns were dropped because the residual grew
        self.n_dropped_reuse = 0
        #: (residual norm, (x, r, x~) scaled) of the best iterate of this step
        self._best: tuple[float, tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None
        #: entry-wise ``-J0^-1`` of an initial diagonal Jacobian ``J0`` of the
        #: residual (None: ``J0 = -I``, plain IQN-ILS); set by the master
        self.gain: np.ndarray | None = None
        self._dots = _GramCache()

    def start_step(self) -> None:  # noqa: D102
        super().start_step()
        self._V, self._W = [], []
        self._r_prev = None
        self._xt_prev = None
        self._best = None

    def end_step(self, converged: bool = True, reusable: bool = True) -> None:  # noqa: D102
        if self.reuse > 0 and self._V and reusable:
            self._old.insert(0, (self._V, self._W))
            del self._old[self.reuse :]
        self._V, self._W = [], []

    def get_state(self) -> dict[str, np.ndarray]:  # noqa: D102
        out: dict[str, np.ndarray] = {"iqn.n_old": np.array(len(self._old), dtype=np.int64)}
        for i, (Vo, Wo) in enumerate(self._old):
            out[f"iqn.old{i}.V"] = np.column_stack(Vo) if Vo else np.zeros((0, 0))
            out[f"iqn.old{i}.W"] = np.column_stack(Wo) if Wo else np.zeros((0, 0))
        return out

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:  # noqa: D102
        n_old = int(np.asarray(state.get("iqn.n_old", 0)))
        old = []
        for i in range(n_old):
            try:
                V = np.asarray(state[f"iqn.old{i}.V"], dtype=float)
                W = np.asarray(state[f"iqn.old{i}.W"], dtype=float)
            except KeyError as exc:
                raise ValueError(f"master state lacks IQN-ILS columns {exc.args[0]!r}") from None
            if V.shape != W.shape or V.ndim != 2:
                raise ValueError(f"master state iqn.old{i}: V {V.shape} and W {W.shape} differ")
            old.append(
                (
                    [V[:, j].copy() for j in range(V.shape[1])],
                    [W[:, j].copy() for j in range(W.shape[1])],
                )
            )
        self._old = old[: self.reuse] if self.reuse > 0 else []

    def _columns(self) -> tuple[list[np.ndarray], list[np.ndarray]]:
        V = list(self._V)
        W = list(self._W)
        for Vo, Wo in self._old:
            V.extend(Vo)
            W.extend(Wo)
        return V[: self.max_columns], W[: self.max_columns]

    def _update(self, x_in: np.ndarray, x_out: np.ndarray) -> np.ndarray:
        s = self.scaling if self.scaling is not None else np.ones_like(x_in)
        r = (x_out - x_in) / s
        xt = x_out / s
        if self._r_prev is not None:
            self._V.insert(0, r - self._r_prev)
            self._W.insert(0, xt - self._xt_prev)
        self._r_prev = r
        self._xt_prev = xt
        rn = _norm(r)
        base = (x_in / s, r, xt)  # the iterate the update starts from
        if self._old and self._best is not None and rn > self._best[0]:
            # the residual grew with columns of past steps in the model: they do not
            # describe this step (e.g. the second step of a run, after the load ramp).
            # Drop them and restart from the best iterate of the step, without the
            # columns to the rejected iterate (far off, where bounds switch: a poor
            # secant): from there on the step runs as with reuse = 0.
            self._old = []
            self._V, self._W = [], []
            self.n_dropped_reuse += 1
            base = self._best[1]
            self._r_prev, self._xt_prev = base[1], base[2]
        elif self._best is None or rn <= self._best[0]:
            self._best = (rn, base)
        xb, rb, xtb = base
        V, W = self._columns()
        g = self.gain
        if not V:
            self.n_columns = 0
            self.n_filtered = 0
            if g is not None:
                self.omega = float("nan")
                return (xb + g * rb) * s
            self.omega = self._omega0
            return (xb + self._omega0 * rb) * s
        if self.filter_eps >= _GRAM_EPS:
            alpha, keep = self._dots.least_squares(V, -rb, self.filter_eps)
        else:
            alpha, keep = _filtered_least_squares(np.column_stack(V), -rb, self.filter_eps)
        self.n_columns = int(keep.size)
        self.n_filtered = len(V) - int(keep.size)
        # drop filtered columns from this step's history as preCICE does
        n_cur = len(self._V)
        dropped = sorted(set(range(n_cur)) - set(keep.tolist()), reverse=True)
        for j in dropped:
            del self._V[j]
            del self._W[j]
        Wa = np.zeros_like(r)  # W alpha, column by column (no n x m copies)
        Va = np.zeros_like(r)
        for a, j in zip(alpha, keep, strict=True):
            Wa += a * W[j]
            if g is not None:
                Va += a * V[j]
        self.omega = float("nan")
        if g is not None:
            # multi-secant inverse Jacobian with initial guess J0^-1:
            # dx = -J0^-1 (r + V alpha) + (W - V) alpha
            return (xb + g * (rb + Va) + (Wa - Va)) * s
        return (xtb + Wa) * s


#: Filter thresholds from this one up use the cached Gram matrix
#: (:class:`_GramCache`); below it the QR filter, whose Gram-Schmidt resolves
#: near-dependence the squared quantities of the Gram matrix cannot.
_GRAM_EPS = 1e-4


def _norm(x: np.ndarray) -> float:
    """2-norm without BLAS (its threads cost milliseconds per call on a busy machine)."""
    return float(np.sqrt(np.einsum("i,i->", x, x)))


class _GramCache:
    """The filtered least squares of :func:`_filtered_least_squares` from inner products.

    The columns of IQN-ILS are arrays that never change once made, and from one
    coupling iteration to the next one column is new: the inner products of the
    others are kept (keyed by the arrays' identity; each entry keeps its arrays
    alive, so an identity cannot be reused while its entry exists, and entries of
    columns no longer in the model are dropped). The QR filter then runs on the
    Gram matrix ``G = V^T V`` as a Cholesky factorization ``R^T R`` taken column by
    column in the same order: column ``j`` is dropped when the part of it
    orthogonal to the kept columns, ``sqrt(G_jj - |R_K^-T G_Kj|^2)``, is below
    ``eps`` times its norm, the same test as the Gram-Schmidt one. Per update this
    costs ``m + 1`` inner products of length ``n`` instead of the ``O(n m^2)`` of a
    Gram-Schmidt pass (at paper size, ``n`` = 6e4 nodes and ``m`` ~ 20 columns:
    about 1 ms instead of 15). Valid for ``eps >= 1e-4``, whose squares are far
    above round-off.
    """

    def __init__(self) -> None:
        self._dots: dict[tuple[int, int], tuple[float, np.ndarray, np.ndarray]] = {}

    def _dot(self, a: np.ndarray, b: np.ndarray) -> float:
        key = (id(a), id(b)) if id(a) <= id(b) else (id(b), id(a))
        hit = self._dots.get(key)
        if hit is None:
            hit = (float(np.einsum("i,i->", a, b)), a, b)
            self._dots[key] = hit
        return hit[0]

    def least_squares(
        self, V: list[np.ndarray], b: np.ndarray, eps: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(alpha, keep)`` as :func:`_filtered_least_squares` for the columns ``V``."""
        live = {id(v) for v in V}
        self._dots = {k: e for k, e in self._dots.items() if k[0] in live and k[1] in live}
        m = len(V)
        R = np.zeros((m, m))
        keep: list[int] = []
        for j in range(m):
            gjj = self._dot(V[j], V[j])
            if gjj == 0.0:
                continue
            k = len(keep)
            g = np.array([self._dot(V[i], V[j]) for i in keep])
            rk = solve_triangular(R[:k, :k], g, trans="T") if k else g
            rest = gjj - float(rk @ rk)
            if rest < (eps * eps) * gjj:
                continue
            R[:k, k] = rk
            R[k, k] = np.sqrt(rest)
            keep.append(j)
        k = len(keep)
        if k == 0:
            return np.zeros(0), np.zeros(0, dtype=int)
        c = np.array([float(np.einsum("i,i->", V[j], b)) for j in keep])
        y = solve_triangular(R[:k, :k], c, trans="T")
        return solve_triangular(R[:k, :k], y), np.asarray(keep, dtype=int)


def _filtered_least_squares(
    V: np.ndarray, b: np.ndarray, eps: float
) -> tuple[np.ndarray, np.ndarray]:
    """``argmin |V alpha - b|`` over the columns of ``V`` that pass the QR filter.

    Columns are taken in order (newest first); a column whose part orthogonal to
    the kept ones is below ``eps`` times its norm is dropped (modified
    Gram-Schmidt, one pass per column; the number of columns is small).

    Returns
    -------
    alpha, keep
        Coefficients for the kept columns and their indices into ``V``.
    """
    n, m = V.shape
    Q = np.zeros((n, m))
    R = np.zeros((m, m))
    keep: list[int] = []
    for j in range(m):
        v = V[:, j].copy()
        nv = np.linalg.norm(v)
        if nv == 0.0:
            continue
        kq = len(keep)
        for _ in range(2):  # re-orthogonalize once for stability
            c = Q[:, :kq].T @ v
            v -= Q[:, :kq] @ c
            R[:kq, kq] += c
        rn = np.linalg.norm(v)
        if rn < eps * nv:
            R[:kq, kq] = 0.0
            continue
        Q[:, kq] = v / rn
        R[kq, kq] = rn
        keep.append(j)
    k = len(keep)
    if k == 0:
        return np.zeros(0), np.zeros(0, dtype=int)
    alpha = solve_triangular(R[:k, :k], Q[:, :k].T @ b)
    return alpha, np.asarray(keep, dtype=int)


def make_acceleration(
    kind: str, omega: float = 0.5, reuse: int = 0, filter_eps: float = 1e-1
) -> Acceleration:
    """Build the acceleration ``kind``: ``none``, ``constant``, ``aitken`` or ``iqn_ils``."""
    if kind == "none":
        return NoAcceleration()
    if kind == "constant":
        return ConstantRelaxation(omega)
    if kind == "aitken":
        return AitkenRelaxation(omega)
    if kind == "iqn_ils":
        return IQNILS(omega, reuse=reuse, filter_eps=filter_eps)
    raise ValueError(f"acceleration={kind!r} is not one of none, constant, aitken, iqn_ils")
