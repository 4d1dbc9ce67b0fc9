"""The master algorithm: staggered coupling of mechanics and biology over time.

Per macro step ``[t, t + H]`` the master solves (MODEL.md, "The coupled
discrete problem")::

    psi = M(rho)          mechanics at load(t + H), psi nodal (N,)
    rho = B(psi)          biology integrator from rho(t)

- ``gauss_seidel``, ``mechanics_first``: fixed point on ``rho``:
  ``rho <- B(M(rho))``;
- ``gauss_seidel``, ``biology_first``: fixed point on ``psi``:
  ``psi <- M(B(psi))``;
- ``jacobi``: both participants from the previous iterate, fixed point on
  ``(rho, psi)``;
- ``loose``: one pass per step (first-order splitting); ``iterative``: the
  participants are rolled back to the start of the step (saved state) and the
  pass is repeated, with relaxation or acceleration
  (:mod:`orchestrator.acceleration`) on the fixed-point variable, until the
  convergence measures (:mod:`orchestrator.convergence`) hold.

A step that a participant discards is rolled back and retried with half the
macro step, down to ``min_macro_step`` (then :class:`StepFailedError`); the run
never continues silently past a failure. Growing or non-finite coupling
residuals raise :class:`DivergenceError`. Everything is recorded per step in a
:class:`CouplingResult`.
"""

from __future__ import annotations

import math
import time as _time
import warnings
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .acceleration import make_acceleration
from .convergence import ConvergenceMeasure, ConvergenceMonitor
from .participants import (
    ConvergenceError,
    CouplingError,
    DivergenceError,
    Participant,
    StepDiscarded,
    StepFailedError,
)

__all__ = [
    "CouplingConfig",
    "CouplingConfigError",
    "CouplingResult",
    "StepRecord",
    "TimeConfig",
    "run_coupled",
    "CouplingError",
    "ConvergenceError",
    "DivergenceError",
    "StepDiscarded",
    "StepFailedError",
]

SCHEMES = ("gauss_seidel", "jacobi")
ORDERS = ("mechanics_first", "biology_first")
MODES = ("loose", "iterative")
ON_MAX = ("error", "warn")
ACCELERATIONS = ("none", "constant", "aitken", "iqn_ils")
REFERENCES = ("none", "monolithic")
INITIAL_JACOBIANS = ("none", "local")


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
        object.__setattr__(self, "output_times", tuple(float(x) for x in self.output_times))
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise CouplingConfigError(f"time dt={self.dt!r} must be > 0")
        if not (math.isfinite(self.t_end) and self.t_end > self.t_start):
            raise CouplingConfigError(
                f"time t_end={self.t_end!r} must be > t_start={self.t_start!r}"
            )
        n = (self.t_end - self.t_start) / self.dt
        if abs(n - round(n)) > 1e-9 * max(1.0, n):
            raise CouplingConfigError(
                f"time t_end - t_start = {self.t_end - self.t_start!r} is not a multiple of "
                f"dt={self.dt!r}"
            )
        for to in self.output_times:
            m = (to - self.t_start) / self.dt
            if to < self.t_start - 1e-12 or to > self.t_end + 1e-9 * self.dt:
                raise CouplingConfigError(f"time output_times value {to!r} is outside the run")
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
        Smallest macro step of retries after a discard; ``None`` means dt/64.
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
        without ``jacobian_hint`` (FMU) falls back to ``D = 0`` (the plain
        method). Same fixed point, so the same converged solution.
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

    def __post_init__(self) -> None:
        _choice("coupling initial_jacobian", self.initial_jacobian, INITIAL_JACOBIANS)
        _choice("coupling scheme", self.scheme, SCHEMES)
        _choice("coupling order", self.order, ORDERS)
        _choice("coupling mode", self.mode, MODES)
        _choice("coupling combine", self.combine, ("all", "any"))
        _choice("coupling on_max_iterations", self.on_max_iterations, ON_MAX)
        _choice("coupling acceleration", self.acceleration, ACCELERATIONS)
        _choice("coupling reference", self.reference, REFERENCES)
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


@dataclass(kw_only=True)
class StepRecord:
    """What happened in one accepted macro step.

    Attributes
    ----------
    t, H
        Start and size of the step (the step ends at ``t + H``).
    iterations
        Coupling iterations (participant passes) of the accepted attempt.
    status
        ``"converged"``, ``"max_iterations"`` (policy ``warn``) or ``"loose"``.
    measures
        measure label (``field:kind``) -> value per iteration.
    residual_norms
        Scaled l2 norm of the fixed-point residual per iteration.
    omegas
        Relaxation factor per update (``nan`` for quasi-Newton updates).
    time_in
        participant name -> wall time in it during this step (s), retries
        included.
    wall_time
        Wall time of the whole step (s): every coupling iteration of both units and
        the master's own work, retries included.
    retries
        Number of discarded attempts before this step was accepted.
    discards
        The message of each discarded attempt (which unit, why, at which H).
    reference_diff
        Difference to the monolithic reference at ``t + H``: ``rho``
        (max |drho| / rho_ref), ``psi`` (max |dpsi| / max |psi_m|), ``u``
        (max |du| / max |u_m|).
    master_state
        What the master carries into the next step (IQN-ILS columns kept for
        reuse, the Aitken factor, the extrapolation history): flat dict of
        arrays, ``np.savez``-ready. Pass it as ``run_coupled(master_state=...)``
        to continue from this step exactly (see :meth:`_Master.get_state`).
    """

    t: float
    H: float
    iterations: int
    status: str
    measures: dict[str, list[float]]
    residual_norms: list[float]
    omegas: list[float]
    time_in: dict[str, float]
    wall_time: float = 0.0
    retries: int = 0
    discards: list[str] = field(default_factory=list)
    reference_diff: dict[str, float] = field(default_factory=dict)
    master_state: dict[str, np.ndarray] = field(default_factory=dict, repr=False)


@dataclass(kw_only=True)
class CouplingResult:
    """Everything recorded in a coupled run.

    Attributes
    ----------
    coupling, time
        The configurations of the run.
    steps
        One :class:`StepRecord` per accepted step.
    times
        End time of each accepted step, with ``t_start`` first (n_steps + 1,).
    zone_series
        ``"<zone>.rho"`` / ``"<zone>.psi"`` -> zone average at each entry of
        ``times``.
    output_times
        Times at which nodal fields were stored.
    fields
        ``"rho"``, ``"psi"`` (and ``"u"`` when the mechanics outputs it) ->
        list of nodal arrays, one per output time.
    final
        The fields at the end time.
    warnings
        Messages of steps that went on without convergence.
    """

    coupling: CouplingConfig
    time: TimeConfig
    steps: list[StepRecord] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    zone_series: dict[str, list[float]] = field(default_factory=dict)
    output_times: list[float] = field(default_factory=list)
    fields: dict[str, list[np.ndarray]] = field(default_factory=dict)
    final: dict[str, np.ndarray] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def iterations(self) -> np.ndarray:
        """Coupling iterations per accepted step."""
        return np.array([s.iterations for s in self.steps], dtype=int)

    @property
    def mean_iterations(self) -> float:
        """Mean coupling iterations per accepted step."""
        return float(np.mean(self.iterations)) if self.steps else 0.0

    def total_time_in(self) -> dict[str, float]:
        """Wall time in each participant over the run (s)."""
        out: dict[str, float] = {}
        for s in self.steps:
            for k, v in s.time_in.items():
                out[k] = out.get(k, 0.0) + v
        return out

    def max_reference_diff(self) -> dict[str, float]:
        """Largest recorded difference to the monolithic reference per field."""
        out: dict[str, float] = {}
        for s in self.steps:
            for k, v in s.reference_diff.items():
                out[k] = max(out.get(k, 0.0), v)
        return out

    def field_at(self, name: str, t: float) -> np.ndarray:
        """Return the nodal field ``name`` stored at output time ``t``."""
        for i, to in enumerate(self.output_times):
            if abs(to - t) <= 1e-9 * max(1.0, abs(t)):
                return self.fields[name][i]
        raise KeyError(f"no output at t={t!r} (have {self.output_times})")


class _Timer:
    def __init__(self) -> None:
        self.acc: dict[str, float] = {}

    def call(self, p: Participant, fn: Callable[..., Any], *args: Any) -> Any:
        t0 = _time.perf_counter()
        try:
            return fn(*args)
        finally:
            self.acc[p.name] = self.acc.get(p.name, 0.0) + _time.perf_counter() - t0


def _bounds_vec(p: Participant, fld: str, n: int) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = getattr(p, "bounds", {}).get(fld, (-np.inf, np.inf))
    return np.full(n, float(lo)), np.full(n, float(hi))


class _Master:
    def __init__(
        self,
        mech: Participant,
        bio: Participant,
        cfg: CouplingConfig,
        rho: np.ndarray,
        psi: np.ndarray,
    ) -> None:
        self.mech, self.bio, self.cfg = mech, bio, cfg
        self.rho = np.array(rho, dtype=float)
        self.psi = np.array(psi, dtype=float)
        self.n = self.rho.size
        if self.psi.shape != self.rho.shape:
            raise CouplingConfigError(
                f"psi has shape {self.psi.shape} but rho has shape {self.rho.shape}"
            )
        self.extra: dict[str, np.ndarray] = {}
        self.local_jac = (
            cfg.initial_jacobian == "local"
            and cfg.mode == "iterative"
            and cfg.scheme == "gauss_seidel"
            and cfg.order == "mechanics_first"
        )
        self.acc = make_acceleration(
            cfg.acceleration if cfg.mode == "iterative" else "none",
            omega=cfg.omega,
            reuse=cfg.reuse,
            filter_eps=cfg.filter_eps,
        )
        n = self.n
        rlo, rhi = _bounds_vec(bio, "rho", n)
        plo, phi = _bounds_vec(mech, "psi", n)
        if cfg.scheme == "jacobi":
            self.acc.set_bounds(np.concatenate([rlo, plo]), np.concatenate([rhi, phi]))
        elif cfg.order == "mechanics_first":
            self.acc.set_bounds(rlo, rhi)
        else:
            self.acc.set_bounds(plo, phi)
        self.monitor = ConvergenceMonitor(cfg.measures, cfg.combine)
        self._x_prev: np.ndarray | None = None
        self._h_prev = 0.0
        #: the input of the last iteration of the previous step, if it converged: the
        #: first iterate of the next step (see :meth:`step`)
        self._x_last: np.ndarray | None = None
        #: the next step is the first of the run (from the initial condition)
        self._initial = True
        self._rlo, self._rhi = rlo, rhi

    def get_state(self) -> dict[str, np.ndarray]:
        """What this master carries from one step to the next (between steps).

        The acceleration's memory (IQN-ILS columns of past steps with ``reuse > 0``,
        the Aitken factor) and the extrapolation history. With the participants'
        states and ``rho``/``psi``, a run restarted from it repeats the
        uninterrupted one exactly.
        """
        d = dict(self.acc.get_state())
        d["master.h_prev"] = np.array(self._h_prev, dtype=float)
        d["master.x_prev"] = np.zeros(0) if self._x_prev is None else self._x_prev.copy()
        d["master.x_last"] = np.zeros(0) if self._x_last is None else self._x_last.copy()
        d["master.initial"] = np.array(int(self._initial), dtype=np.int64)
        return d

    def set_state(self, state: Mapping[str, np.ndarray]) -> None:
        """Restore :meth:`get_state` (before the first step of a continued run)."""
        try:
            self.acc.set_state(state)
        except ValueError as exc:
            raise CouplingConfigError(str(exc)) from None
        self._h_prev = float(np.asarray(state.get("master.h_prev", 0.0)))
        xp = np.asarray(state.get("master.x_prev", np.zeros(0)), dtype=float)
        self._x_prev = xp.copy() if xp.size else None
        # the next step is the run's first only if the state says so (a checkpoint
        # taken before the first step); a state without the entry continues a run
        self._initial = bool(int(np.asarray(state.get("master.initial", 0))))
        xl = np.asarray(state.get("master.x_last", np.zeros(0)), dtype=float)
        if xl.size and not np.all(np.isfinite(xl)):
            raise CouplingConfigError("master state master.x_last is not finite")
        self._x_last = xl.copy() if xl.size else None

    def _local_gain(self, rho_in: np.ndarray, psi: np.ndarray) -> np.ndarray | None:
        """``min(1 / (1 - D), omega)`` of the local diagonal Jacobian (None: no hint)."""
        hint_fn = getattr(self.bio, "jacobian_hint", None)
        hint = hint_fn() if callable(hint_fn) else None
        if not hint:
            return None
        d = np.asarray(hint["drho_dpsi"], dtype=float)
        n_exp = float(hint.get("n", 2.0))
        with np.errstate(divide="ignore", invalid="ignore"):
            D = d * (-n_exp * psi / rho_in)
        active = (rho_in <= self._rlo) | (rho_in >= self._rhi) | ~np.isfinite(D)
        D = np.where(active, 0.0, np.minimum(D, 0.5))
        return np.minimum(1.0 / (1.0 - D), self.cfg.omega)

    # one pass of the participants ---------------------------------------------------------
    def _mech(self, timer: _Timer, t: float, H: float, rho: np.ndarray) -> np.ndarray:
        m = self.mech
        timer.call(m, m.set_inputs, {"rho": rho})
        timer.call(m, m.do_step, t, H)
        out = timer.call(m, m.get_outputs)
        self._last_mech_out = out
        return np.asarray(out["psi"], dtype=float)

    def _bio(self, timer: _Timer, t: float, H: float, psi: np.ndarray) -> np.ndarray:
        b = self.bio
        timer.call(b, b.set_inputs, {"psi": psi})
        timer.call(b, b.do_step, t, H)
        out = timer.call(b, b.get_outputs)
        return np.asarray(out["rho"], dtype=float)

    def _scale(self, x: np.ndarray) -> np.ndarray:
        """Per-field scaling: max |x| of each field (1 where zero)."""
        n = self.n
        s = np.empty_like(x)
        for j in range(x.size // n):
            a = float(np.max(np.abs(x[j * n : (j + 1) * n]))) if n else 1.0
            s[j * n : (j + 1) * n] = a if a > 0 else 1.0
        return s

    def step(self, t: float, H: float, timer: _Timer) -> StepRecord:
        cfg = self.cfg
        mech, bio = self.mech, self.bio
        saved = (timer.call(mech, mech.save_state), timer.call(bio, bio.save_state))
        self._saved = saved
        self.acc.start_step()
        self.monitor.reset()
        iterative = cfg.mode == "iterative"
        gs = cfg.scheme == "gauss_seidel"
        mf = cfg.order == "mechanics_first"
        if not gs:
            x = np.concatenate([self.rho, self.psi])
        elif mf:
            x = self.rho.copy()
        else:
            x = self.psi.copy()
        if iterative and cfg.extrapolation == 0 and self._x_last is not None:
            # the previous step converged at the input x_last: start this one there
            # rather than at its output (the two differ within the tolerance). With
            # mechanics first at an unchanged load, the first mechanics solve is then
            # the last one repeated, which the solver answers without work
            if self._x_last.shape == x.shape:
                x = self._x_last.copy()
        if iterative and cfg.extrapolation == 1 and self._x_prev is not None:
            if self._x_prev.shape == x.shape and self._h_prev:
                x = self.acc._clip(x + (H / self._h_prev) * (x - self._x_prev))
        x_start = np.concatenate([self.rho, self.psi])
        prev_rho, prev_psi = self.rho.copy(), self.psi.copy()
        measures: dict[str, list[float]] = {m.label: [] for m in cfg.measures}
        rnorms: list[float] = []
        omegas: list[float] = []
        max_it = cfg.max_iterations if iterative else 1
        status = "loose"
        r1 = None
        n = self.n
        for k in range(1, max_it + 1):
            if k > 1:
                timer.call(mech, mech.restore_state, saved[0])
                timer.call(bio, bio.restore_state, saved[1])
            if gs and mf:
                psi = self._mech(timer, t, H, x)
                rho = self._bio(timer, t, H, psi)
                x_out = rho
                res = {"rho": rho - x, "psi": psi - prev_psi}
            elif gs:
                rho = self._bio(timer, t, H, x)
                psi = self._mech(timer, t, H, rho)
                x_out = psi
                res = {"psi": psi - x, "rho": rho - prev_rho}
            else:
                psi = self._mech(timer, t, H, x[:n])
                rho = self._bio(timer, t, H, x[n:])
                x_out = np.concatenate([rho, psi])
                res = {"rho": rho - x[:n], "psi": psi - x[n:]}
            prev_rho, prev_psi = rho, psi
            ok, mvals = self.monitor.evaluate(res, {"rho": rho, "psi": psi})
            for mv in mvals:
                measures[mv.label].append(mv.value)
            if k == 1:
                self.acc.set_scaling(self._scale(np.maximum(np.abs(x_out), np.abs(x))))
            s = self.acc.scaling
            rn = float(np.linalg.norm((x_out - x) / s))
            rnorms.append(rn)
            if not iterative:
                break
            if not np.isfinite(rn) or not np.all(np.isfinite(x_out)):
                raise DivergenceError(
                    f"coupling diverged at t={t:g}, H={H:g}, iteration {k}: non-finite "
                    f"residual (norms {rnorms})"
                )
            if r1 is None:
                r1 = rn
            if ok and k >= cfg.min_iterations:
                status = "converged"
                break
            if r1 > 0 and (
                rn > cfg.divergence_factor * r1 or (k >= cfg.divergence_window and rn > r1)
            ):
                raise DivergenceError(
                    f"coupling diverged at t={t:g}, H={H:g}, iteration {k}: residual grew "
                    f"from {r1:.3e} to {rn:.3e} (scheme={cfg.scheme}, "
                    f"acceleration={cfg.acceleration}, omega={cfg.omega})"
                )
            if k == max_it:
                status = "max_iterations"
                break
            if self.local_jac:
                gain = self._local_gain(x, psi)
                if hasattr(self.acc, "gain"):  # quasi-Newton: initial inverse Jacobian
                    self.acc.gain = gain
                elif gain is not None:  # relaxation: on the preconditioned map
                    x_out = x + gain * (x_out - x)
            x = self.acc.update(x, x_out)
            omegas.append(self.acc.omega)
        self.acc.end_step(
            status == "converged", reusable=cfg.reuse_initial_step or not self._initial
        )
        self._initial = False
        self._x_last = x.copy() if iterative and status == "converged" else None
        if not gs:
            self._x_prev = x_start
        elif mf:
            self._x_prev = x_start[:n]
        else:
            self._x_prev = x_start[n:]
        self._h_prev = H
        self.rho, self.psi = rho, psi
        self.extra = {
            k2: np.asarray(v) for k2, v in self._last_mech_out.items() if k2 not in ("psi",)
        }
        return StepRecord(
            t=t,
            H=H,
            iterations=k,
            status=status,
            measures=measures,
            residual_norms=rnorms,
            omegas=omegas,
            time_in={},
        )


def _zone_avg(w: np.ndarray, f: np.ndarray) -> float:
    sw = float(np.sum(w))
    return float(np.dot(w, f) / sw) if sw > 0 else float("nan")


def run_coupled(
    mechanics: Participant,
    biology: Participant,
    time: TimeConfig,
    coupling: CouplingConfig,
    *,
    rho0: np.ndarray,
    psi0: np.ndarray | None = None,
    zone_weights: Mapping[str, np.ndarray] | None = None,
    reference: Any = None,
    rho_ref: float = 800.0,
    progress: Callable[[StepRecord], None] | None = None,
    master_state: Mapping[str, np.ndarray] | None = None,
) -> CouplingResult:
    """Run the coupled simulation from ``time.t_start`` to ``time.t_end``.

    Parameters
    ----------
    mechanics
        Participant with input ``rho`` and output ``psi`` (and optionally ``u``).
    biology
        Participant with input ``psi`` and output ``rho``.
    time, coupling
        The configurations.
    rho0
        Initial nodal density (N,); must be the participants' initial density.
    psi0
        Initial nodal psi (N,), used by the first step of Jacobi and
        biology-first Gauss-Seidel; default: the mechanics' current output.
    zone_weights
        zone name -> nodal weights (N,) for the zone series.
    reference
        A monolithic reference with ``advance(t, H) -> MonolithicStep`` (see
        :class:`orchestrator.monolithic.MonolithicSolver`), required when
        ``coupling.reference == "monolithic"``.
    rho_ref
        Density scale of the recorded reference difference.
    progress
        Called with each accepted :class:`StepRecord`.
    master_state
        ``StepRecord.master_state`` of the step this run continues from (a
        resumed run): restores the master's memory of past steps, so the
        continued run repeats the uninterrupted one exactly.

    Returns
    -------
    CouplingResult

    Raises
    ------
    ConvergenceError, DivergenceError, StepFailedError
        With the partial result in ``.result``.
    """
    if coupling.reference == "monolithic" and reference is None:
        raise CouplingConfigError(
            "coupling reference='monolithic' needs a monolithic reference object"
        )
    rho0 = np.array(rho0, dtype=float)
    if psi0 is None:
        psi0 = np.asarray(mechanics.get_outputs()["psi"], dtype=float)
    master = _Master(mechanics, biology, coupling, rho0, np.asarray(psi0, dtype=float))
    master.extra = {k: np.asarray(v) for k, v in mechanics.get_outputs().items() if k != "psi"}
    if master_state:
        master.set_state(master_state)
    res = CouplingResult(coupling=coupling, time=time)
    zw = dict(zone_weights or {})
    grid = time.grid()
    outs = list(time.output_times) or [time.t_end]
    min_h = coupling.min_macro_step if coupling.min_macro_step is not None else time.dt / 64

    def record_state(tnow: float) -> None:
        res.times.append(tnow)
        for z, w in zw.items():
            res.zone_series.setdefault(f"{z}.rho", []).append(_zone_avg(w, master.rho))
            res.zone_series.setdefault(f"{z}.psi", []).append(_zone_avg(w, master.psi))
        for to in outs:
            if abs(to - tnow) <= 1e-9 * max(1.0, abs(tnow)) + 1e-12:
                res.output_times.append(tnow)
                res.fields.setdefault("rho", []).append(master.rho.copy())
                res.fields.setdefault("psi", []).append(master.psi.copy())
                for k, v in master.extra.items():
                    res.fields.setdefault(k, []).append(np.array(v, copy=True))

    record_state(float(grid[0]))
    t = float(grid[0])
    for i in range(1, grid.size):
        t_target = float(grid[i])
        h_cur = t_target - t
        while t < t_target - 1e-12 * max(1.0, abs(t_target)):
            h = min(h_cur, t_target - t)
            retries = 0
            discards: list[str] = []
            timer = _Timer()
            t_wall = _time.perf_counter()
            while True:
                try:
                    rec = master.step(t, h, timer)
                    break
                except StepDiscarded as exc:
                    timer.call(mechanics, mechanics.restore_state, master._saved[0])
                    timer.call(biology, biology.restore_state, master._saved[1])
                    h_new = h / 2
                    if h_new < min_h * (1 - 1e-12):
                        raise StepFailedError(
                            f"step at t={t:g} discarded down to H={h:g} "
                            f"(min_macro_step={min_h:g}): {exc}",
                            result=res,
                        ) from exc
                    retries += 1
                    discards.append(f"H={h:g}: {exc}")
                    h = h_cur = h_new
                except CouplingError as exc:
                    exc.result = res
                    raise
            rec.retries = retries
            rec.discards = discards
            rec.master_state = master.get_state()
            rec.time_in = dict(timer.acc)
            rec.wall_time = _time.perf_counter() - t_wall
            if rec.status == "max_iterations":
                msg = (
                    f"coupling did not converge in {coupling.max_iterations} iterations at "
                    f"t={t:g}, H={h:g}: "
                    + ", ".join(f"{k}={v[-1]:.3e}" for k, v in rec.measures.items())
                )
                res.steps.append(rec)
                if coupling.on_max_iterations == "error":
                    raise ConvergenceError(msg, result=res)
                warnings.warn(msg, RuntimeWarning, stacklevel=2)
                res.warnings.append(msg)
            else:
                res.steps.append(rec)
            if reference is not None:
                ms = reference.advance(t, h)
                rec.reference_diff = _diffs(master, ms, rho_ref)
            t = t + h if abs(t + h - t_target) > 1e-12 * max(1.0, abs(t_target)) else t_target
            if t == t_target:
                record_state(t)
            elif zw:
                pass
            if progress is not None:
                progress(rec)
    res.final = {"rho": master.rho.copy(), "psi": master.psi.copy()}
    res.final.update({k: np.array(v, copy=True) for k, v in master.extra.items()})
    return res


def _diffs(master: _Master, ms: Any, rho_ref: float) -> dict[str, float]:
    out = {"rho": float(np.max(np.abs(master.rho - ms.rho)) / rho_ref)}
    pm = float(np.max(np.abs(ms.psi)))
    out["psi"] = float(np.max(np.abs(master.psi - ms.psi)) / (pm if pm > 0 else 1.0))
    if "u" in master.extra and getattr(ms, "u", None) is not None:
        um = float(np.max(np.abs(ms.u)))
        out["u"] = float(np.max(np.abs(master.extra["u"] - ms.u)) / (um if um > 0 else 1.0))
    return out
