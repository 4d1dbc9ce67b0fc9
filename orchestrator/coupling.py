"""The master algorithm: staggered coupling of mechanics and biology over time.

Per macro step ``[t, t + H]`` the master solves (docs/model.md, "The coupled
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

from .coupling_config import (  # noqa: F401  (re-exported: the configuration's public names)
    ACCELERATIONS,
    INITIAL_JACOBIANS,
    MODES,
    ON_MAX,
    ORDERS,
    REFERENCES,
    SCHEMES,
    CouplingConfig,
    CouplingConfigError,
    TimeConfig,
)
from .master import StepRecord, _Master, _Timer, controlled_loose_step
from .participants import (
    ConvergenceError,
    CouplingError,
    DivergenceError,
    Participant,
    StepDiscarded,
    StepFailedError,
    check_bone_constants,
    checked_density,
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


def _zone_avg(w: np.ndarray, f: np.ndarray) -> float:
    sw = float(np.sum(w))
    return float(np.dot(w, f) / sw) if sw > 0 else float("nan")


def _checked_start(mechanics, biology, rho0, psi0, zone_weights):
    """The start of a run, checked: ``(rho0, psi0, zone_weights)`` as float arrays.

    The participants must be the right way round, ``rho0`` the biology's initial density
    (a different one would be silently the first step's input in loose coupling), ``psi0``
    one finite value per node, the zone weights too; otherwise CouplingConfigError naming
    what is wrong.
    """
    m_out, b_out = mechanics.get_outputs(), biology.get_outputs()
    if "psi" not in m_out or "rho" not in b_out:
        raise CouplingConfigError(
            "run_coupled(mechanics, biology, ...): the mechanics participant must output "
            f"'psi' (its outputs: {sorted(m_out)}) and the biology 'rho' (its outputs: "
            f"{sorted(b_out)}); are they swapped?"
        )
    if hasattr(mechanics, "solver") and hasattr(biology, "params"):
        check_bone_constants(mechanics.solver, biology.params)
    psi_now = np.asarray(m_out["psi"], dtype=float)
    n = psi_now.size
    rho0 = checked_density(rho0, n, "", CouplingConfigError)
    rho_bio = np.asarray(b_out["rho"], dtype=float)
    if rho_bio.shape != (n,) or not np.allclose(rho_bio, rho0, rtol=1e-12, atol=0.0):
        at = ""
        if rho_bio.shape == (n,):
            i = int(np.argmax(np.abs(rho_bio - rho0)))
            at = f": node {i}, {float(rho0[i])!r} against {float(rho_bio[i])!r}"
        raise CouplingConfigError(
            "rho0 must be the biology participant's initial density (its output 'rho')" + at
        )
    psi0 = psi_now if psi0 is None else np.array(psi0, dtype=float)
    if psi0.shape != (n,) or not np.all(np.isfinite(psi0)):
        raise CouplingConfigError(f"psi0 must be {n} finite values (shape {psi0.shape} given)")
    weights = {}
    for z, w in dict(zone_weights or {}).items():
        w = np.asarray(w, dtype=float)
        if w.shape != (n,) or not np.all(np.isfinite(w) & (w >= 0)) or not w.sum() > 0:
            raise CouplingConfigError(
                f"zone_weights[{z!r}] must be {n} finite, non-negative weights with a "
                f"positive sum (shape {w.shape} given)"
            )
        weights[z] = w
    return rho0, psi0, weights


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
    psi_ref: float = 0.0,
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
        Density scale of the recorded reference difference, and the absolute floor of
        the relative convergence measures on ``rho`` (:mod:`orchestrator.convergence`).
    psi_ref
        The absolute floor of the relative measures on ``psi`` (the biology's psi*,
        MPa); 0: none.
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
    rho0, psi0, zone_weights = _checked_start(mechanics, biology, rho0, psi0, zone_weights)
    master = _Master(
        mechanics,
        biology,
        coupling,
        rho0,
        np.asarray(psi0, dtype=float),
        scales={"rho": float(rho_ref), "psi": float(psi_ref)},
    )
    master.extra = {k: np.asarray(v) for k, v in mechanics.get_outputs().items() if k != "psi"}
    if master_state:
        master.set_state(master_state)
    res = CouplingResult(coupling=coupling, time=time)
    zw = zone_weights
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
    controlled = coupling.mode == "loose" and coupling.step_control == "doubling"
    h_ctrl = time.dt
    if controlled and master_state and "loose.h_next" in master_state:
        # the step controller's next step: a resumed run goes on with the same steps
        h_ctrl = float(np.asarray(master_state["loose.h_next"]))
        if not (math.isfinite(h_ctrl) and h_ctrl > 0):
            raise CouplingConfigError(f"master state loose.h_next = {h_ctrl!r} is not a step")
    if controlled and coupling.min_macro_step is None:
        # the explicit staggering resolves the fastest density relaxation: after a load
        # jump far below dt/64 (example 2 at t = 0.1: about 1e-4)
        min_h = time.dt * 1e-4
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
                    if controlled:
                        h = min(h_ctrl, t_target - t)
                        rec, h, h_ctrl = controlled_loose_step(
                            master,
                            t,
                            h,
                            timer,
                            tol=coupling.error_tol,
                            rho_ref=rho_ref,
                            min_h=min_h,
                            discarded=lambda e: isinstance(e, StepDiscarded),
                        )
                        h_ctrl = min(h_ctrl, time.dt)
                    else:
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
            rec.retries += retries
            rec.discards = discards + rec.discards
            rec.master_state = master.get_state()
            if controlled:
                rec.master_state["loose.h_next"] = np.array(h_ctrl, dtype=float)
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
    """Relative differences to the reference step ``ms``: max and l2 norms.

    ``rho``: max |drho| / rho_ref; ``rho_l2``: ||drho|| / ||rho_m||; ``psi``:
    max |dpsi| / max |psi_m|; ``psi_l2``: ||dpsi|| / ||psi_m|| (1 for a zero psi_m);
    ``u``: max |du| / max |u_m| when the mechanics outputs u.
    """
    d_rho, d_psi = master.rho - ms.rho, master.psi - ms.psi
    out = {"rho": float(np.max(np.abs(d_rho)) / rho_ref)}
    rn = float(np.linalg.norm(ms.rho))
    out["rho_l2"] = float(np.linalg.norm(d_rho) / (rn if rn > 0 else 1.0))
    pm = float(np.max(np.abs(ms.psi)))
    out["psi"] = float(np.max(np.abs(d_psi)) / (pm if pm > 0 else 1.0))
    pn = float(np.linalg.norm(ms.psi))
    out["psi_l2"] = float(np.linalg.norm(d_psi) / (pn if pn > 0 else 1.0))
    if "u" in master.extra and getattr(ms, "u", None) is not None:
        um = float(np.max(np.abs(ms.u)))
        out["u"] = float(np.max(np.abs(master.extra["u"] - ms.u)) / (um if um > 0 else 1.0))
    return out
