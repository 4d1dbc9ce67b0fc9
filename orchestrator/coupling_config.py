"""Configuration of the coupling master: the time grid and the coupling scheme.

:class:`TimeConfig` (start, end, macro step, output times) and :class:`CouplingConfig`
(scheme, order, mode, relaxation or acceleration, convergence measures, step control),
validated when made (:class:`CouplingConfigError` names the field and what to do).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from mechanics.config import check_field_types

from .convergence import ConvergenceMeasure

SCHEMES = ("gauss_seidel", "jacobi")
ORDERS = ("mechanics_first", "biology_first")
MODES = ("loose", "iterative")
ON_MAX = ("error", "warn")
ACCELERATIONS = ("none", "constant", "aitken", "iqn_ils")
REFERENCES = ("none", "monolithic")
INITIAL_JACOBIANS = ("none", "local", "exact")
STEP_CONTROLS = ("none", "doubling")
#: Most macro steps of one run: more is a mistyped dt (1e-9 over t_end = 7 would be 7e9
#: steps and their arrays), refused before anything is built or written
MAX_STEPS = 1_000_000


class CouplingConfigError(ValueError):
    """An invalid coupling or time configuration (names the parameter and value)."""


def _choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise CouplingConfigError(f"{name}={value!r} is not one of {allowed}")


@dataclass(frozen=True, kw_only=True)
class TimeConfig:
    """Time grid of the coupled run.

    Parameters
    ----------
    t_end
        End time (> t_start).
    dt
        Macro step; ``(t_end - t_start) / dt`` must be an integer (to 1e-9).
    output_times
        Times at which nodal fields are stored; each on the grid. Empty: only
        ``t_end``.
    t_start
        Start time.
    """

    t_end: float
    dt: float
    output_times: tuple[float, ...] = ()
    t_start: float = 0.0

    def __post_init__(self) -> None:
        check_field_types(self, CouplingConfigError)
        object.__setattr__(self, "output_times", tuple(float(x) for x in self.output_times))
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise CouplingConfigError(f"time dt={self.dt!r} must be > 0")
        if not (math.isfinite(self.t_end) and self.t_end > self.t_start):
            raise CouplingConfigError(
                f"time t_end={self.t_end!r} must be > t_start={self.t_start!r}"
            )
        n = (self.t_end - self.t_start) / self.dt
        if n > MAX_STEPS:
            raise CouplingConfigError(
                f"(t_end - t_start) / dt = {n:.3g} macro steps is more than the limit "
                f"of {MAX_STEPS:.0e}: choose a larger dt (the coupling is robust from "
                "dt = 1e-4) or a shorter run"
            )
        if abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise CouplingConfigError(
                f"time t_end - t_start = {self.t_end - self.t_start!r} is not a multiple of "
                f"dt={self.dt!r}"
            )
        for to in self.output_times:
            m = (to - self.t_start) / self.dt
            if to < self.t_start - 1e-12 or to > self.t_end + 1e-9 * self.dt:
                raise CouplingConfigError(f"time output_times value {to!r} is outside the run")
            if abs(m) < 1e-6:
                raise CouplingConfigError(
                    f"time output_times value {to!r} is the start time: the output times "
                    "are the times after it at which fields are written (the start state "
                    "is the first row of zones.csv and gruen.csv)"
                )
            if abs(m - round(m)) > 1e-6:
                raise CouplingConfigError(
                    f"time output_times value {to!r} is not on the dt={self.dt!r} grid"
                )

    @property
    def n_steps(self) -> int:
        """Number of macro steps."""
        return int(round((self.t_end - self.t_start) / self.dt))

    def grid(self) -> np.ndarray:
        """Return the macro-step times ``t_start, ..., t_end`` (n_steps + 1,)."""
        return self.t_start + self.dt * np.arange(self.n_steps + 1)


def _default_measures() -> tuple[ConvergenceMeasure, ...]:
    return (
        ConvergenceMeasure(field="rho", kind="relative", tol=1e-6),
        ConvergenceMeasure(field="psi", kind="relative", tol=1e-6),
    )


@dataclass(frozen=True, kw_only=True)
class CouplingConfig:
    """How the master couples mechanics and biology.

    Parameters
    ----------
    scheme
        ``"gauss_seidel"`` or ``"jacobi"``.
    order
        Gauss-Seidel order, ``"mechanics_first"`` or ``"biology_first"``.
    mode
        ``"loose"`` (one pass per step) or ``"iterative"``.
    measures
        Convergence measures (:class:`ConvergenceMeasure`, or dicts with its
        fields as read from TOML).
    combine
        ``"all"`` or ``"any"`` of the measures.
    min_iterations, max_iterations
        Bounds on the coupling iterations per step (iterative mode).
    on_max_iterations
        ``"error"`` (raise :class:`ConvergenceError`) or ``"warn"`` (warn, record
        and go on).
    acceleration
        ``"none"``, ``"constant"``, ``"aitken"`` or ``"iqn_ils"``.
    omega
        Constant relaxation factor; initial factor of Aitken; first-iteration
        relaxation of IQN-ILS. In (0, 2).
    reuse
        IQN-ILS: number of past steps whose columns are reused.
    reuse_initial_step
        IQN-ILS with ``reuse > 0``: whether the columns of the first step of a run
        (from the initial condition; not the first step of a continued run) are
        reused. The growth study starts from a uniform density that the biology
        leaves at once (the density of many nodes collapses in the first steps):
        the first step's secants describe states the next steps do not visit.
    filter_eps
        IQN-ILS QR filter threshold (relative, like preCICE's QR2 filter): a
        column whose part orthogonal to the newer ones is below ``filter_eps``
        times its norm is dropped. Default 0.1: on the test rectangle it gave the
        fewest iterations with and without reuse (1e-2 and 1e-3 keep nearly
        dependent columns and with reuse can stall).
    extrapolation
        Initial guess of the fixed-point variable in a step: 0 = the value at
        the end of the previous step; 1 = linear extrapolation
        ``2 x_n - x_{n-1}`` (clipped to the bounds; iterative mode).
    min_macro_step
        Smallest macro step of retries after a discard; ``None`` means dt/64 (dt/1e4
        for loose coupling with step control).
    divergence_factor
        Divergence if a step's fixed-point residual exceeds this multiple of
        its first residual.
    divergence_window
        Divergence if after this many iterations the residual is still above
        its first value.
    reference
        ``"none"`` or ``"monolithic"`` (record the difference to a monolithic
        reference every step).
    initial_jacobian
        ``"none"`` or ``"local"`` (Gauss-Seidel, mechanics first, iterative):
        precondition the fixed point ``rho <- G(rho) = B(M(rho))`` with the
        local diagonal Jacobian ``D = drho/dpsi * (-n psi / rho)`` (load
        control: ``psi ~ rho^-n`` at a node; ``drho/dpsi`` exact from the
        biology participant's ``jacobian_hint()``, zero at active bounds,
        recomputed every iteration). IQN-ILS uses ``J0 = -max(1 - D, 1/omega)``
        (diagonal) as the initial Jacobian of the residual ``G(rho) - rho``:
        the first update of a step is the damped local Newton step
        ``rho + g (G(rho) - rho)``, ``g = min(1 / (1 - D), omega)`` (``omega``
        caps it where the local model says little, as the plain first step),
        and the multi-secant updates correct it; the relaxations are applied
        to the map ``rho <- rho + g (G(rho) - rho)``. A biology
        without ``jacobian_hint`` falls back to ``D = 0`` (the plain
        method). Same fixed point, so the same converged solution.
        ``"exact"`` (Gauss-Seidel, mechanics first, IQN-ILS; ignored in loose
        mode): every coupling iteration is an inexact Newton step on the residual
        ``r(rho) = B(M(rho)) - rho`` with its exact Jacobian at the iterate,
        ``J = diag(drho/dpsi) (dpsi/drho) - I``, solved by GMRES to ``krylov_tol``
        relative with at most ``krylov_max`` products, each one exact mechanics
        sensitivity product (the mechanics participant's ``jacobian_product``: in
        process ``MechanicsSolver.density_sensitivity``, through Mechanics.fmu
        ``fmi2GetDirectionalDerivative`` with ``directional_derivative = 1``),
        preconditioned by the local diagonal Jacobian. When the residual grows
        (a step across the kinks of the density bounds), the rest of the macro
        step is the local-Jacobian IQN-ILS from the best iterate. Same fixed
        point, so the same converged solution.
    krylov_tol
        ``initial_jacobian = "exact"``: relative residual of the GMRES solve of a
        Newton step, in (0, 1); tightened near convergence so that the linear
        error stays below a tenth of the coupling tolerance.
    krylov_max
        ``initial_jacobian = "exact"``: at most this many Jacobian products per
        coupling iteration (an integer >= 1).
    step_control
        Loose mode: ``"none"`` (fixed macro steps) or ``"doubling"``: the master
        estimates each step's splitting error by step doubling (one pass over H
        against two over H/2) and shrinks or grows the step to keep it below
        ``error_tol`` (:func:`orchestrator.master.controlled_loose_step`); the run
        still lands on every multiple of dt. Ignored in iterative mode.
    error_tol
        Step control: the largest accepted error estimate per step,
        ``max |drho| / rho_ref`` (in (0, 1)).
    """

    scheme: str = "gauss_seidel"
    order: str = "mechanics_first"
    mode: str = "iterative"
    measures: tuple[ConvergenceMeasure, ...] = field(default_factory=_default_measures)
    combine: str = "all"
    min_iterations: int = 1
    max_iterations: int = 50
    on_max_iterations: str = "error"
    acceleration: str = "iqn_ils"
    omega: float = 0.5
    reuse: int = 0
    reuse_initial_step: bool = True
    filter_eps: float = 1e-1
    extrapolation: int = 0
    min_macro_step: float | None = None
    divergence_factor: float = 1e3
    divergence_window: int = 10
    reference: str = "none"
    initial_jacobian: str = "none"
    step_control: str = "none"
    error_tol: float = 1e-3
    krylov_tol: float = 1e-2
    krylov_max: int = 20

    def __post_init__(self) -> None:
        check_field_types(self, CouplingConfigError)
        _choice("coupling initial_jacobian", self.initial_jacobian, INITIAL_JACOBIANS)
        _choice("coupling step_control", self.step_control, STEP_CONTROLS)
        if not (
            isinstance(self.krylov_tol, int | float)
            and not isinstance(self.krylov_tol, bool)
            and 0.0 < self.krylov_tol < 1.0
        ):
            raise CouplingConfigError(
                f"coupling krylov_tol={self.krylov_tol!r} must be a number in (0, 1)"
            )
        if (
            isinstance(self.krylov_max, bool)
            or not isinstance(self.krylov_max, int)
            or self.krylov_max < 1
        ):
            raise CouplingConfigError(
                f"coupling krylov_max={self.krylov_max!r} must be an integer >= 1"
            )
        if not (isinstance(self.error_tol, int | float) and 0.0 < self.error_tol < 1.0):
            raise CouplingConfigError(
                f"coupling error_tol={self.error_tol!r} must be a number in (0, 1)"
            )
        _choice("coupling scheme", self.scheme, SCHEMES)
        _choice("coupling order", self.order, ORDERS)
        _choice("coupling mode", self.mode, MODES)
        _choice("coupling combine", self.combine, ("all", "any"))
        _choice("coupling on_max_iterations", self.on_max_iterations, ON_MAX)
        _choice("coupling acceleration", self.acceleration, ACCELERATIONS)
        _choice("coupling reference", self.reference, REFERENCES)
        if self.initial_jacobian == "exact" and (
            self.scheme != "gauss_seidel"
            or self.order != "mechanics_first"
            or self.acceleration != "iqn_ils"
        ):
            raise CouplingConfigError(
                "coupling initial_jacobian='exact' needs scheme='gauss_seidel', "
                "order='mechanics_first' and acceleration='iqn_ils' (got "
                f"scheme={self.scheme!r}, order={self.order!r}, "
                f"acceleration={self.acceleration!r})"
            )
        ms = []
        for m in self.measures:
            if isinstance(m, Mapping):
                m = ConvergenceMeasure(**m)
            if not isinstance(m, ConvergenceMeasure):
                raise CouplingConfigError(f"coupling measures entry {m!r} is not a measure")
            if m.field not in ("rho", "psi"):
                raise CouplingConfigError(
                    f"coupling measures field={m.field!r} is not an exchanged field (rho, psi)"
                )
            ms.append(m)
        if not ms:
            raise CouplingConfigError("coupling measures is empty")
        object.__setattr__(self, "measures", tuple(ms))
        if int(self.min_iterations) != self.min_iterations or self.min_iterations < 1:
            raise CouplingConfigError(f"coupling min_iterations={self.min_iterations!r} < 1")
        if int(self.max_iterations) != self.max_iterations or (
            self.max_iterations < self.min_iterations
        ):
            raise CouplingConfigError(
                f"coupling max_iterations={self.max_iterations!r} must be an integer "
                f">= min_iterations={self.min_iterations!r}"
            )
        if not (0.0 < self.omega < 2.0):
            raise CouplingConfigError(f"coupling omega={self.omega!r} must be in (0, 2)")
        if int(self.reuse) != self.reuse or self.reuse < 0:
            raise CouplingConfigError(f"coupling reuse={self.reuse!r} must be an integer >= 0")
        if not isinstance(self.reuse_initial_step, bool):
            raise CouplingConfigError(
                f"coupling reuse_initial_step={self.reuse_initial_step!r} must be true or false"
            )
        if not (0.0 < self.filter_eps < 1.0):
            raise CouplingConfigError(f"coupling filter_eps={self.filter_eps!r} not in (0, 1)")
        if self.extrapolation not in (0, 1):
            raise CouplingConfigError(
                f"coupling extrapolation={self.extrapolation!r} is not 0 or 1"
            )
        if self.min_macro_step is not None and not (self.min_macro_step > 0):
            raise CouplingConfigError(
                f"coupling min_macro_step={self.min_macro_step!r} must be > 0"
            )
        if not (self.divergence_factor > 1.0):
            raise CouplingConfigError(
                f"coupling divergence_factor={self.divergence_factor!r} must be > 1"
            )
        if int(self.divergence_window) != self.divergence_window or self.divergence_window < 2:
            raise CouplingConfigError(
                f"coupling divergence_window={self.divergence_window!r} must be >= 2"
            )
