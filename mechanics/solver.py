"""Finite-strain P2 solver for density-weighted bone and implants (docs/model.md).

:class:`MechanicsSolver` solves quasi-static equilibrium with :mod:`mechanics.newton`
on the discretisation of :class:`mechanics.assembly.ElasticityAssembly` (the dof
layout, the residual and the tangent are described there) and post-processes
solutions with :class:`mechanics.outputs.SolutionOutputs`. It owns the
factorization kept between solves (:class:`mechanics.linalg.FactorCache`) and the
last accepted solve.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np

from .assembly import ElasticityAssembly
from .config import MechanicsConfig
from .errors import ConfigError, NewtonConvergenceError
from .linalg import FactorCache
from .mesh import TaggedMesh
from .newton import NewtonResult, StepFailure, newton_solve
from .outputs import SolutionOutputs
from .sensitivity import DensitySensitivity

#: Linear-solver strategies of :class:`MechanicsSolver` (see ``linear_solver``).
LINEAR_SOLVERS = ("reuse", "newton", "plain")


def _problem_digest(u0: np.ndarray, rho: np.ndarray, f_ext: np.ndarray, fixed: np.ndarray) -> bytes:
    """SHA-1 of a solve's inputs (initial guess, density, force, fixed values), 20 bytes."""
    h = hashlib.sha1()
    for a in (u0, rho, f_ext, fixed):
        a = np.ascontiguousarray(a, dtype=float)
        h.update(np.int64(a.size).tobytes())
        h.update(a)
    return h.digest()


class _Accepted:
    """The last solve accepted on the fast path: its inputs and solution (``u``).

    A solve whose initial guess is that solution, with the same density, force and
    fixed values, is the same problem started at its accepted answer: it returns
    it at once (0 iterations). After a state restore only the digest of the
    problem is known (``arrays`` None); it is compared with a digest of the inputs.
    """

    def __init__(self, arrays: tuple[np.ndarray, ...] | None, digest: bytes | None = None):
        self.arrays = arrays  # (u, rho, f_ext, fixed values)
        self._digest = digest

    @property
    def digest(self) -> bytes:
        if self._digest is None:
            self._digest = _problem_digest(*self.arrays)
        return self._digest

    def matches(self, u0, rho, f_ext, fixed) -> bool:
        if self.arrays is None:
            return _problem_digest(u0, rho, f_ext, fixed) == self._digest
        # the density first: it is what differs from one coupling iteration to the next
        # (13k values against 2 x 177k for u and f at paper FP)
        order = (1, 3, 2, 0)
        new = (u0, rho, f_ext, fixed)
        return all(np.array_equal(self.arrays[i], new[i]) for i in order)


@dataclass(frozen=True, kw_only=True, eq=False)
class MechanicsSolution:
    """Result of :meth:`MechanicsSolver.solve`.

    Attributes
    ----------
    u
        Displacement dofs (n_dofs,), mm (see the module docstring for the layout).
    newton
        The Newton result; check ``newton.converged``.
    """

    u: np.ndarray
    newton: NewtonResult


class MechanicsSolver(DensitySensitivity, SolutionOutputs, ElasticityAssembly):
    """Quasi-static finite-strain solver on a tagged triangle mesh.

    Parameters
    ----------
    tmesh
        Mesh with material regions and boundaries (``config.supports`` boundaries
        are required; the load boundary is required when a load is applied).
    config
        Materials, plane stress/strain, thickness, Newton settings.

    Attributes
    ----------
    coupling_nodes
        (N,) sorted vertex indices of bone elements (regions in ``BONE_REGIONS``):
        where the nodal density and psi live.
    n_coupling
        N.
    n_dofs
        Number of displacement dofs.
    free_dofs, fixed_dofs
        Dof indices without / with a Dirichlet condition (u = 0).
    zone_node_weights
        zone -> (N,) ``int_zone phi_i dA`` (mm^2; vertices outside bone get none).
    factor_cache
        The :class:`~mechanics.linalg.FactorCache` kept between solves (``None``
        with ``linear_solver="plain"``).
    sensitivity_counts
        Cumulative work of :meth:`density_sensitivity` (the exact ``d psi / d rho``
        products with the kept factorization, :mod:`mechanics.sensitivity`).

    Other Parameters
    ----------------
    linear_solver
        ``"reuse"`` (default): symmetric-mode SuperLU factorization kept between
        Newton iterations and solves (chord iterations, refactorized when they
        contract slowly; the first solve is full Newton); ``"newton"``: full
        Newton with the symmetric-mode factorization, a new one every iteration;
        ``"plain"``: full Newton with ``spsolve`` (partial pivoting), the reference.
        All three converge to the same tolerance (:mod:`mechanics.newton`).
    layout_only
        Check the mesh and configuration and set up the coupling layout
        (``coupling_nodes``, ``zone_node_weights``, the supports) but not the tangent's
        sparsity patterns and kernels: the solver then cannot solve (what an FMU build
        needs, in a third of the time at paper size).
    """

    def __init__(
        self,
        tmesh: TaggedMesh,
        config: MechanicsConfig | None = None,
        *,
        linear_solver: str = "reuse",
        layout_only: bool = False,
    ) -> None:
        if linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver={linear_solver!r} is not one of {LINEAR_SOLVERS}")
        self.linear_solver = linear_solver
        config = MechanicsConfig() if config is None else config
        if not isinstance(config, MechanicsConfig):
            raise ConfigError(
                f"the solver needs a mechanics.config.MechanicsConfig, got {type(config).__name__}"
            )
        self.factor_cache = (
            None
            if linear_solver == "plain"
            else FactorCache(
                cold_chord=linear_solver == "reuse",
                backend=config.newton.factorization,
                # the tangent's symmetry follows from the material laws and the dead
                # loads, fixed for this solver: tested on the mesh's first tangent
                symmetric_per_pattern=True,
            )
        )
        #: the last solve accepted on the fast path (see :class:`_Accepted`)
        self._accepted: _Accepted | None = None
        self._sensitivity_init()
        super().__init__(tmesh, config, layout_only=layout_only)

    # ------------------------------------------------------------------ solve
    def solve(
        self,
        rho: np.ndarray | None,
        load: float,
        angle_deg: float = -90.0,
        u0: np.ndarray | None = None,
        *,
        raise_on_failure: bool = False,
    ) -> MechanicsSolution:
        """Solve for static equilibrium under a total force ``load`` (N) at ``angle_deg`` from +x.

        Parameters
        ----------
        rho
            Nodal density (N,) on ``coupling_nodes`` (None: reference density).
        load
            Total force (N), spread uniformly (dead traction) over the load boundary
            and the thickness.
        angle_deg
            Direction in degrees from +x (-90: -y).
        u0
            Initial guess (e.g. the previous solution); fixed dofs are set to 0.
        raise_on_failure
            Raise :class:`~mechanics.errors.NewtonConvergenceError` instead of
            returning a non-converged result.
        """
        f = self.external_force(load, angle_deg)
        return self.solve_with_force(rho, f, u0, raise_on_failure=raise_on_failure)

    def solve_with_force(
        self,
        rho: np.ndarray | None,
        f_ext: np.ndarray,
        u0: np.ndarray | None = None,
        *,
        u_fixed: np.ndarray | None = None,
        raise_on_failure: bool = False,
    ) -> MechanicsSolution:
        """Equilibrium ``f_int(u) = f_ext`` for a given nodal force vector.

        ``u_fixed`` (n_dofs,) optionally prescribes nonzero values on the fixed
        dofs (default 0). Substepping scales ``f_ext`` and ``u_fixed`` together.
        """
        if self.layout_only:
            raise RuntimeError(
                "this MechanicsSolver was set up with layout_only=True: it cannot solve"
            )
        rho = self.check_density(rho)
        f_ext = np.asarray(f_ext, dtype=float)
        if f_ext.shape != (self.n_dofs,):
            raise ValueError(f"f_ext must have shape ({self.n_dofs},), got {f_ext.shape}")
        u0 = np.zeros(self.n_dofs) if u0 is None else self._check_u(u0)
        fixed_vals = (
            np.zeros(self.fixed_dofs.size)
            if u_fixed is None
            else self._check_u(u_fixed)[self.fixed_dofs]
        )
        free = self.free_dofs

        def evaluate(u: np.ndarray, s: float):
            f, K = self._force_and_free_tangent(u, rho)
            return f - s * f_ext, K

        def residual(u: np.ndarray, s: float) -> np.ndarray:
            r = self._force(u, rho)  # a fresh array: subtract in place
            r -= f_ext if s == 1.0 else s * f_ext
            return r

        cache = self.factor_cache
        if cache is not None:
            acc = self._accepted
            if acc is not None and acc.matches(u0, rho, f_ext, fixed_vals):
                # the same problem again, started at its accepted solution (e.g. the
                # first coupling iteration of a step that repeats the last input of
                # the previous one at the same load): no work, the same answer
                res = NewtonResult(
                    converged=True,
                    iterations=0,
                    residual_norms=(),
                    increment_norms=(),
                    message="initial guess is the accepted solution of the same problem",
                )
                return MechanicsSolution(u=u0.copy(), newton=res)
            self._accepted = None
            cache.context = rho
            if self.linear_solver == "newton":
                cache.clear()

        f_norm = float(np.linalg.norm(f_ext[free]))
        if u_fixed is not None:
            # Scale of the reactions of the prescribed motion for the relative test.
            f_norm = max(f_norm, float(np.linalg.norm(self._reaction_scale(fixed_vals, rho))))
        u, res = newton_solve(
            evaluate,
            u0,
            free,
            self.fixed_dofs,
            fixed_vals,
            f_norm,
            self.config.newton,
            length_scale=float(np.ptp(self.mesh.p, axis=1).max()),
            cache=cache,
            residual=None if cache is None else residual,
        )
        if cache is not None and res.converged:
            self._accepted = _Accepted((u.copy(), rho.copy(), f_ext.copy(), fixed_vals.copy()))
        if raise_on_failure and not res.converged:
            raise NewtonConvergenceError(f"mechanics Newton failed: {res.message}", res)
        return MechanicsSolution(u=u, newton=res)

    def factor_anchor(self) -> dict[str, np.ndarray]:
        """Anchor of the current tangent factorization: ``{"u", "rho"}`` (empty if none).

        Part of a state that must repeat bit for bit after a rollback (the FMU
        state): give it back to :meth:`set_factor_anchor`. ``"counters"`` holds the
        refresh rules' counters (``FactorCache.stale_iterations``,
        ``excess_iterations``), on which the next solve's refresh depends;
        ``"accepted"`` the 20-byte digest (uint8) of the last accepted solve's problem
        (empty if none), whose repetition from its solution does no work.
        """
        cache = self.factor_cache
        a = None if cache is None else cache.anchor
        counters = (
            np.zeros(0)
            if cache is None
            else np.array([cache.stale_iterations, cache.excess_iterations], dtype=float)
        )
        acc = self._accepted
        accepted = (
            np.zeros(0, dtype=np.uint8)
            if acc is None
            else np.frombuffer(acc.digest, dtype=np.uint8).copy()
        )
        if a is None:
            return {
                "u": np.zeros(0),
                "rho": np.zeros(0),
                "counters": counters,
                "accepted": accepted,
            }
        return {"u": a[0].copy(), "rho": a[1].copy(), "counters": counters, "accepted": accepted}

    def set_factor_anchor(self, anchor: dict[str, np.ndarray] | None) -> None:
        """Select the factorization at ``anchor`` (from :meth:`factor_anchor`).

        A kept factorization with that anchor is selected; otherwise the tangent is
        assembled and factorized there. An empty anchor deselects (the next solve is
        full Newton). ``"accepted"`` restores the digest of the last accepted solve
        (none when absent or empty). No effect with ``linear_solver="plain"``.
        """
        cache = self.factor_cache
        if cache is None:
            return
        accepted = np.asarray(anchor.get("accepted", []) if anchor else [])
        if accepted.size not in (0, 20) or not np.all(
            np.isfinite(accepted) & (accepted >= 0) & (accepted <= 255) & (accepted % 1 == 0)
        ):
            raise ValueError(
                f"factor anchor 'accepted' must be a 20-byte digest, got {accepted.size} values"
            )
        u = np.asarray(anchor["u"], dtype=float) if anchor else np.zeros(0)
        rho = np.asarray(anchor["rho"], dtype=float) if anchor else np.zeros(0)
        counters = np.asarray(anchor.get("counters", np.zeros(0)) if anchor else [], dtype=float)
        if counters.size:
            if counters.shape != (2,) or not np.all(np.isfinite(counters) & (counters >= 0)):
                raise ValueError(
                    f"factor anchor counters must be two counts >= 0, got {counters.tolist()}"
                )
            cache.stale_iterations, cache.excess_iterations = (int(c) for c in counters)
        self._accepted = (
            _Accepted(None, bytes(accepted.astype(np.uint8))) if accepted.size else None
        )
        if u.size == 0:
            cache.clear()
            return
        u, rho = self._check_u(u), self.check_density(rho)
        if cache.select(cache.anchor_key(u, rho)):
            return
        try:
            _, K = self._force_and_free_tangent(u, rho)
        except StepFailure as exc:
            raise ValueError(f"inadmissible displacement: {exc}") from None
        cache.context = rho
        cache.factor(K, u)

    def _reaction_scale(self, fixed_vals: np.ndarray, rho: np.ndarray) -> np.ndarray:
        u = np.zeros(self.n_dofs)
        u[self.fixed_dofs] = fixed_vals
        K0 = self.tangent(np.zeros(self.n_dofs), rho)
        return (K0 @ u)[self.fixed_dofs]
