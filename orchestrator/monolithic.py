"""Monolithic reference: one Newton on displacement and nodal density together.

Per macro step ``[t_k, t_k + H]`` (the same discrete equations as the staggered
runs, docs/model.md)::

    R_u(u, rho; load(t_k + H)) = 0          equilibrium, free dofs
    r(rho, rho_k, psi(u), H)   = 0          biology integrator residual, per node

with ``psi(u)`` the lumped nodal projection of psi_neo. Newton on
``z = (u_free, rho)`` with the full Jacobian::

    [[ K_ff                    , dR_u/drho [free, :] ],
     [ diag(dr/dpsi) dpsi/du[:, free], diag(dr/drho) ]]

assembled with :func:`scipy.sparse.bmat` and solved by sparse LU (SuperLU). The
predictor is one staggered pass (mechanics at the old density, then the
biology step), which keeps the finite-strain Newton inside its basin on the
first step; a backtracking line search on the scaled residual guards the rest.
:func:`jacobian_block_errors` checks every block against central finite
differences.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from mechanics.config import check_field_types

#: Consecutive iterations without decrease after which a Newton run counts as failed
#: (with ``MonolithicConfig.continuation``: the continuation takes over).
STALL = 3


class MonolithicError(RuntimeError):
    """The monolithic Newton failed (names the step and the residuals)."""


class MonolithicConfigError(ValueError):
    """A bad monolithic setting (names it)."""


@dataclass(frozen=True, kw_only=True)
class MonolithicConfig:
    """Newton settings of the monolithic reference.

    Parameters
    ----------
    tol
        Converged when ``|R_u| / max(|load|, 1)`` and ``|r| / rho_ref`` (l2 norms)
        are both below ``tol``.
    max_iter
        Newton iterations per step.
    predictor
        ``"staggered"`` (one staggered pass) or ``"previous"`` (last state).
    line_search
        Backtracking on the scaled residual norm.
    increment_tol
        Also converged when the residual is within 1000 ``tol`` (round-off floor
        of the mechanics residual) and the relative increments of ``u`` and
        ``rho / rho_ref`` are below this.
    continuation
        If Newton fails on a step, solve the step's equations again with the biology
        step ``h = f H`` for ``f`` rising to 1 (0.25, then doubled increments, halved
        on failure down to 1/64), each level started from the last one's solution;
        the last level is the step's own equation.
    """

    tol: float = 1e-10
    max_iter: int = 30
    predictor: str = "staggered"
    line_search: bool = True
    increment_tol: float = 1e-12
    continuation: bool = True

    def __post_init__(self) -> None:
        check_field_types(self, MonolithicConfigError)
        if not (self.tol > 0):
            raise MonolithicConfigError(f"monolithic tol={self.tol!r} must be > 0")
        if self.max_iter < 1:
            raise MonolithicConfigError(f"monolithic max_iter={self.max_iter!r} must be >= 1")
        if self.predictor not in ("staggered", "previous"):
            raise MonolithicConfigError(
                f"monolithic predictor={self.predictor!r} is not 'staggered' or 'previous'"
            )


@dataclass(frozen=True, kw_only=True)
class MonolithicStep:
    """Result of one monolithic step.

    Attributes
    ----------
    u
        Displacement (n_dofs,) at ``t + H``.
    rho, psi
        Nodal density and psi (N,) at ``t + H``.
    iterations
        Newton iterations.
    residual_norms
        Scaled residual norm before each iteration and after the last (with the
        continuation: those of the plain attempt, then of each level in turn).
    converged
        Whether the tolerance was met.
    continuation_levels
        Levels of the continuation in the biology step (0: plain Newton converged).
    """

    u: np.ndarray
    rho: np.ndarray
    psi: np.ndarray
    iterations: int
    residual_norms: tuple[float, ...]
    converged: bool
    continuation_levels: int = 0


class MonolithicSolver:
    """Monolithic time stepping of the coupled problem.

    Parameters
    ----------
    solver
        :class:`mechanics.solver.MechanicsSolver` (hooks ``residual``,
        ``tangent``, ``dresidual_drho``, ``dpsi_du``, ``psi_nodal``, ``solve``,
        ``free_dofs``, ``n_dofs``).
    params
        Biology parameters.
    load
        ``load(t) -> (force_N, angle_deg)``.
    rho0
        Initial nodal density (N,).
    config
        Newton settings.
    residual, residual_jacobian, step
        Biology functions (default :func:`biology.residual`,
        :func:`biology.residual_jacobian`, :func:`biology.step`).
    u0
        Initial displacement (default zero).
    """

    def __init__(
        self,
        solver: Any,
        params: Any,
        load: Callable[[float], tuple[float, float]],
        rho0: np.ndarray,
        *,
        config: MonolithicConfig | None = None,
        residual: Callable[..., np.ndarray] | None = None,
        residual_jacobian: Callable[..., tuple[np.ndarray, np.ndarray]] | None = None,
        step: Callable[..., Any] | None = None,
        u0: np.ndarray | None = None,
    ) -> None:
        if residual is None or residual_jacobian is None or step is None:
            import biology

            residual = residual or biology.residual
            residual_jacobian = residual_jacobian or biology.residual_jacobian
            step = step or biology.step
        from .participants import check_bone_constants

        check_bone_constants(solver, params)
        self.solver = solver
        self.params = params
        self.load = load
        self.config = config or MonolithicConfig()
        self._res = residual
        self._jac = residual_jacobian
        self._step = step
        self.rho = np.array(rho0, dtype=float)
        self.u = np.zeros(int(solver.n_dofs)) if u0 is None else np.array(u0, dtype=float)
        self.psi = np.asarray(solver.psi_nodal(self.u), dtype=float)
        self.free = np.asarray(solver.free_dofs)
        self.rho_ref = float(getattr(params, "rho_ref", 800.0))

    # state --------------------------------------------------------------------------------
    def save_state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Copy of (u, rho, psi)."""
        return (self.u.copy(), self.rho.copy(), self.psi.copy())

    def restore_state(self, state: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
        """Back to a saved state."""
        self.u, self.rho, self.psi = (a.copy() for a in state)

    # the discrete equations ---------------------------------------------------------------
    def residuals(
        self, u: np.ndarray, rho: np.ndarray, H: float, force: float, angle: float
    ) -> tuple[np.ndarray, np.ndarray]:
        """(R_u on free dofs, biology residual per node) at ``(u, rho)``."""
        Ru = np.asarray(self.solver.residual(u, rho, force, angle))[self.free]
        psi = self.solver.psi_nodal(u)
        rb = np.asarray(self._res(rho, self.rho, psi, H, self.params))
        return Ru, rb

    def jacobian(self, u: np.ndarray, rho: np.ndarray, H: float) -> sp.csc_matrix:
        """Assemble the full Jacobian of :meth:`residuals` w.r.t. ``(u_free, rho)``."""
        f = self.free
        K = sp.csr_matrix(self.solver.tangent(u, rho))[f][:, f]
        dRdr = sp.csr_matrix(self.solver.dresidual_drho(u, rho))[f]
        dpdu = sp.csr_matrix(self.solver.dpsi_du(u))[:, f]
        psi = self.solver.psi_nodal(u)
        drr, drp = self._jac(rho, self.rho, psi, H, self.params)
        J = sp.bmat(
            [[K, dRdr], [sp.diags(np.asarray(drp)) @ dpdu, sp.diags(np.asarray(drr))]],
            format="csc",
        )
        return J

    def _norm(self, Ru: np.ndarray, rb: np.ndarray, force: float) -> float:
        a = np.linalg.norm(Ru) / max(abs(force), 1.0)
        b = np.linalg.norm(rb) / self.rho_ref
        return float(max(a, b))

    def advance(self, t: float, H: float) -> MonolithicStep:
        """One step from the current state at ``t`` to ``t + H``; updates the state."""
        cfg = self.config
        force, angle = self.load(t + H)
        u = self.u.copy()
        rho = self.rho.copy()
        if cfg.predictor == "staggered":
            sol = self.solver.solve(rho, force, angle_deg=angle, u0=u)
            if sol.newton.converged:
                u = np.asarray(sol.u, dtype=float).copy()
                rho = np.asarray(
                    self._step(self.rho, self.solver.psi_nodal(u), H, self.params).rho,
                    dtype=float,
                ).copy()
        u_pred = u.copy()  # the mechanics at the old density and the new load
        u, rho, norms, it, converged = self._newton(u, rho, t, H, force, angle)
        levels, f_done = 0, None
        if not converged and cfg.continuation:
            # continuation in the biology step: solve the step's equations with the
            # biology step h = f H for f rising to 1 (h = H is the step's own equation),
            # each level started from the previous one's solution
            u_c, rho_c = u_pred, self.rho.copy()
            f_done, df = 0.0, 0.25
            while f_done < 1.0 and df >= 1.0 / 64.0:
                f = min(1.0, f_done + df)
                u_n, rho_n, nrm, k, ok = self._newton(u_c, rho_c, t, f * H, force, angle)
                it += k
                norms += nrm
                if ok:
                    u_c, rho_c, f_done, levels = u_n, rho_n, f, levels + 1
                    df = min(2.0 * df, 1.0 - f_done) if f_done < 1.0 else df
                else:
                    df *= 0.5
            converged = f_done >= 1.0
            if converged:
                u, rho = u_c, rho_c
        if not converged:
            cont = (
                ""
                if f_done is None
                else f"; the continuation in the biology step reached h = {f_done:.3g} H"
            )
            raise MonolithicError(
                f"monolithic Newton did not converge at t={t + H:g} (H={H:g}) in {it} "
                f"iterations{cont}: scaled residuals {norms}"
            )
        self.u, self.rho = u, rho
        self.psi = np.asarray(self.solver.psi_nodal(u), dtype=float)
        return MonolithicStep(
            u=u.copy(),
            rho=rho.copy(),
            psi=self.psi.copy(),
            iterations=it,
            residual_norms=tuple(norms),
            converged=True,
            continuation_levels=levels,
        )

    def _newton(self, u, rho, t, H, force, angle):
        """Newton with line search on the step's equations with biology step ``H``.

        Returns ``(u, rho, scaled residual norms, iterations, converged)``.
        """
        cfg = self.config
        nf = self.free.size
        u, rho = u.copy(), rho.copy()
        try:
            Ru, rb = self.residuals(u, rho, H, force, angle)
        except (ArithmeticError, ValueError):
            return u, rho, [np.inf], 0, False
        norms = [self._norm(Ru, rb, force)]
        converged = norms[-1] < cfg.tol
        it = stalled = 0
        while not converged and it < cfg.max_iter:
            it += 1
            J = self.jacobian(u, rho, H)
            dz = _solve(J, -np.concatenate([Ru, rb]))
            if not np.all(np.isfinite(dz)):
                raise MonolithicError(f"monolithic step t={t:g}, H={H:g}: singular Jacobian")
            s = 1.0
            Ru_t = rb_t = None
            for _ in range(12):
                u_try = u.copy()
                u_try[self.free] += s * dz[:nf]
                rho_try = rho + s * dz[nf:]
                try:
                    Ru_t, rb_t = self.residuals(u_try, rho_try, H, force, angle)
                    n_t = self._norm(Ru_t, rb_t, force)
                except (ArithmeticError, ValueError):
                    n_t = np.inf
                if not cfg.line_search or (np.isfinite(n_t) and n_t < norms[-1]) or s < 1e-3:
                    break
                s *= 0.5
            if not np.isfinite(n_t):  # no admissible state along the direction
                norms.append(n_t)
                return u, rho, norms, it, False
            # stalled: the line search found no decrease (it takes the last short step)
            # STALL times in a row; the continuation does better than more iterations
            stalled = stalled + 1 if n_t >= norms[-1] else 0
            u, rho, Ru, rb = u_try, rho_try, Ru_t, rb_t
            norms.append(n_t)
            if stalled >= STALL and cfg.continuation:
                return u, rho, norms, it, False
            # converged by residual, or by a round-off-sized increment near the tolerance
            du = np.linalg.norm(s * dz[:nf]) / max(float(np.linalg.norm(u[self.free])), 1e-300)
            dr = np.linalg.norm(s * dz[nf:]) / self.rho_ref
            converged = n_t < cfg.tol or (n_t < 1e3 * cfg.tol and max(du, dr) < cfg.increment_tol)
        return u, rho, norms, it, converged


def _solve(J: sp.csc_matrix, b: np.ndarray, rtol: float = 1e-6) -> np.ndarray:
    """Sparse LU solve of the (structurally symmetric) Jacobian.

    SuperLU with MMD on J^T + J and diagonal pivots preferred (threshold 1e-3):
    the same answer as ``spsolve`` (COLAMD, partial pivoting) to round-off, about
    2 times faster at 50k unknowns (tests/benchmarks/bench_example2.py). The coupled
    Jacobian is not symmetric in its values, so diagonal pivots can be poor: the
    solution is checked (``|J x - b| <= rtol |b|``), refined twice with the same
    factors if needed, and solved again with partial pivoting (COLAMD,
    ``diag_pivot_thresh = 1``) if still inaccurate. A singular factor gives NaNs
    (the caller reports a singular Jacobian).
    """
    J = sp.csc_matrix(J)
    nb = max(float(np.linalg.norm(b)), 1e-300)
    best, best_r = np.full(b.shape, np.nan), np.inf
    attempts = (
        {
            "permc_spec": "MMD_AT_PLUS_A",
            "diag_pivot_thresh": 1e-3,
            "options": {"SymmetricMode": True},
        },
        {"permc_spec": "COLAMD", "diag_pivot_thresh": 1.0},
    )
    for opts in attempts:
        try:
            lu = spla.splu(J, **opts)
        except RuntimeError:
            continue
        x = lu.solve(b)
        for _ in range(3):
            if not np.all(np.isfinite(x)):
                break
            r = b - J @ x
            rn = float(np.linalg.norm(r)) / nb
            if rn < best_r:
                best, best_r = x, rn
            if rn <= rtol:
                return x
            x = x + lu.solve(r)
    return best  # the most accurate finite solution found (NaN if none)


@dataclass(kw_only=True)
class MonolithicResult:
    """A monolithic run: states at every step."""

    times: np.ndarray
    rho: list[np.ndarray]
    psi: list[np.ndarray]
    u: list[np.ndarray]
    steps: list[MonolithicStep]


def run_monolithic(mono: MonolithicSolver, time: Any) -> MonolithicResult:
    """Step ``mono`` over the grid of a :class:`orchestrator.coupling.TimeConfig`."""
    grid = time.grid()
    rho, psi, u, steps = [mono.rho.copy()], [mono.psi.copy()], [mono.u.copy()], []
    for i in range(1, grid.size):
        st = mono.advance(float(grid[i - 1]), float(grid[i] - grid[i - 1]))
        steps.append(st)
        rho.append(st.rho)
        psi.append(st.psi)
        u.append(st.u)
    return MonolithicResult(times=grid, rho=rho, psi=psi, u=u, steps=steps)


def jacobian_block_errors(
    mono: MonolithicSolver,
    u: np.ndarray,
    rho: np.ndarray,
    H: float,
    force: float,
    angle: float,
    *,
    h_u: float | None = None,
    h_rho: float | None = None,
    n_probe: int = 3,
    seed: int = 0,
) -> dict[str, float]:
    """Relative error of each Jacobian block against central finite differences.

    Probes random directions (``n_probe``) in ``u_free`` and ``rho`` and compares
    ``J v`` block by block with ``(F(z + h v) - F(z - h v)) / 2h``.

    Returns
    -------
    dict
        ``"uu"``, ``"urho"``, ``"ru"``, ``"rrho"`` -> max relative error
        ``|J v - FD| / max(|FD|, tiny)``.
    """
    rng = np.random.default_rng(seed)
    f = mono.free
    nf = f.size
    J = mono.jacobian(u, rho, H).tocsr()
    umax = max(float(np.max(np.abs(u))), 1e-3)
    h_u = h_u if h_u is not None else 1e-6 * umax
    h_rho = h_rho if h_rho is not None else 1e-6 * mono.rho_ref
    errs = {"uu": 0.0, "urho": 0.0, "ru": 0.0, "rrho": 0.0}
    for _ in range(n_probe):
        for which, h in (("u", h_u), ("rho", h_rho)):
            vu = rng.standard_normal(nf) if which == "u" else np.zeros(nf)
            vr = rng.standard_normal(rho.size) if which == "rho" else np.zeros(rho.size)
            up, um = u.copy(), u.copy()
            up[f] += h * vu
            um[f] -= h * vu
            Rp, rp = mono.residuals(up, rho + h * vr, H, force, angle)
            Rm, rm = mono.residuals(um, rho - h * vr, H, force, angle)
            Jv = J @ np.concatenate([vu, vr])
            fdu, fdr = (Rp - Rm) / (2 * h), (rp - rm) / (2 * h)
            ku, kr = ("uu", "ru") if which == "u" else ("urho", "rrho")
            errs[ku] = max(errs[ku], _rel(Jv[:nf], fdu))
            errs[kr] = max(errs[kr], _rel(Jv[nf:], fdr))
    return errs


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    nb = float(np.linalg.norm(b))
    return float(np.linalg.norm(a - b) / max(nb, 1e-300)) if nb > 0 else float(np.linalg.norm(a))
