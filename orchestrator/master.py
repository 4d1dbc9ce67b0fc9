"""One macro step of the staggered coupling: the fixed-point iteration and its record.

:class:`_Master` holds the coupling state between steps (the last fields, the
acceleration, the extrapolation history) and iterates one macro step
(:meth:`_Master.step`) with rollback of the participants; :class:`StepRecord` is what
one accepted step leaves behind. :func:`orchestrator.coupling.run_coupled` drives it
over time.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .acceleration import make_acceleration
from .convergence import ConvergenceMonitor
from .coupling_config import CouplingConfig, CouplingConfigError
from .participants import (
    DivergenceError,
    Participant,
    StepDiscarded,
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
        Number of discarded attempts before this step was accepted (with loose step
        control also the attempts whose error estimate was above ``error_tol``).
    discards
        The message of each discarded or rejected attempt (which unit, why, at which H).
    reference_diff
        Difference to the monolithic reference at ``t + H``: ``rho``
        (max |drho| / rho_ref), ``psi`` (max |dpsi| / max |psi_m|), ``u``
        (max |du| / max |u_m|).
    error_estimate
        Loose coupling with step control: the estimated error of the step,
        ``max |rho_(H/2,H/2) - rho_H| / rho_ref`` (step doubling); NaN otherwise.
    jacobian_products
        Exact Jacobian products of the accepted attempt (``initial_jacobian =
        "exact"``; 0 otherwise).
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
    error_estimate: float = float("nan")
    jacobian_products: int = 0


#: ``initial_jacobian = "exact"``: a Newton step that would put more than this share of
#: the densities newly onto a bound is not taken (the rest of the macro step is the
#: local-Jacobian IQN-ILS): on the coarse femur the first steps' Newton steps clipped
#: 584 of the 2179 nodes of the coarse HF and the mechanics could not solve the density
#: they gave
_EXACT_CLIP_SHARE = 0.01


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


def _finite_output(out: Mapping[str, Any], name: str, who: Any, t: float, H: float) -> np.ndarray:
    """A participant's output field, refused (the step discarded) where it is not finite.

    The other participant would refuse it too, but its message would blame itself.
    """
    x = np.asarray(out[name], dtype=float)
    bad = np.flatnonzero(~np.isfinite(x))
    if bad.size:
        raise StepDiscarded(
            f"{getattr(who, 'name', type(who).__name__)}: output {name}[{bad[0]}] = "
            f"{float(x[bad[0]])!r} is not finite ({bad.size} nodes) at t={t + H:g}"
        )
    return x


class _Master:
    def __init__(
        self,
        mech: Participant,
        bio: Participant,
        cfg: CouplingConfig,
        rho: np.ndarray,
        psi: np.ndarray,
        scales: Mapping[str, float] | None = None,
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
        #: every coupling iteration an inexact Newton step with the exact Jacobian
        self.exact_jac = cfg.initial_jacobian == "exact" and cfg.mode == "iterative"
        if self.exact_jac and not callable(getattr(mech, "jacobian_product", None)):
            raise CouplingConfigError(
                f"coupling initial_jacobian='exact' needs a mechanics participant with "
                f"exact Jacobian products; {getattr(mech, 'name', mech)!r} has none"
            )
        #: Jacobian products of the current step (exact Jacobian)
        self.n_products = 0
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
        self.monitor = ConvergenceMonitor(cfg.measures, cfg.combine, scales=scales)
        self._x_prev: np.ndarray | None = None
        self._h_prev = 0.0
        #: the input of the last iteration of the previous step, if it converged: the
        #: first iterate of the next step (see :meth:`step`)
        self._x_last: np.ndarray | None = None
        #: the next step is the first of the run (from the initial condition)
        self._initial = True
        self._rlo, self._rhi = rlo, rhi
        self._plo, self._phi = plo, phi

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
        # the mechanics' own diagonal d psi / d rho if it gives one (Mechanics.fmu through
        # fmi2GetDirectionalDerivative); else the load-control estimate -n psi / rho
        mech_fn = getattr(self.mech, "jacobian_hint", None)
        mech_hint = mech_fn() if callable(mech_fn) else None
        with np.errstate(divide="ignore", invalid="ignore"):
            if mech_hint:
                D = d * np.asarray(mech_hint["dpsi_drho"], dtype=float)
            else:
                n_exp = float(hint.get("n", 2.0))
                D = d * (-n_exp * psi / rho_in)
        active = (rho_in <= self._rlo) | (rho_in >= self._rhi) | ~np.isfinite(D)
        D = np.where(active, 0.0, np.minimum(D, 0.5))
        return np.minimum(1.0 / (1.0 - D), self.cfg.omega)

    def _exact_gain(self, timer: _Timer, x: np.ndarray, psi: np.ndarray, rho: np.ndarray):
        """``r -> -J^-1 r`` (scaled vectors): the Newton step with the exact Jacobian.

        ``J`` is the Jacobian of the residual ``r(x) = B(M(x)) - x``,
        ``J v = diag(drho/dpsi) (dpsi/drho) (P v) - v``, with ``P`` the projection onto
        the densities strictly inside the bounds (the master clips the mechanics' input
        there) and ``drho/dpsi`` the biology's exact diagonal (``jacobian_hint``), at the
        current iterate (the participants' last step). Applied by GMRES,
        right-preconditioned by the local diagonal model ``-1 / (1 - D)``, to the
        relative residual ``krylov_tol`` (tighter near convergence: a tenth of the
        coupling tolerance in the scaled norm), with at most ``krylov_max`` products
        (each one exact mechanics sensitivity product, ``jacobian_product``).
        """
        from mechanics.linalg import gmres

        cfg = self.cfg
        mech = self.mech
        hint_fn = getattr(self.bio, "jacobian_hint", None)
        hint = hint_fn() if callable(hint_fn) else None
        n = self.n
        d = np.asarray(hint["drho_dpsi"], dtype=float) if hint else np.zeros(n)
        inside = (x > self._rlo) & (x < self._rhi)
        g = self._local_gain(x, psi)
        g = np.ones(n) if g is None else g
        s = self.acc.scaling if self.acc.scaling is not None else np.ones(n)
        target = 0.1 * self._newton_tol(rho)

        def apply(v: np.ndarray) -> np.ndarray:
            self.n_products += 1
            dv = np.where(inside, v * s, 0.0)
            jp = np.asarray(timer.call(mech, mech.jacobian_product, dv), dtype=float)
            return d * jp / s - v

        def inverse(b: np.ndarray) -> np.ndarray:
            bn = float(np.sqrt(np.einsum("i,i->", b, b)))
            if bn == 0.0:
                return np.zeros_like(b)
            rtol = min(cfg.krylov_tol, max(1e-12, target / bn))
            # J y = -b: y = -J^-1 b, the gain's product
            y, _ = gmres(
                apply, -b, precondition=lambda v: -g * v, rtol=rtol, max_iter=cfg.krylov_max
            )
            return y

        return inverse

    def _newton_tol(self, rho: np.ndarray) -> float:
        """The coupling tolerance as a scaled 2-norm of the density residual.

        The smallest tolerance of the measures times ``|rho| / scale`` (the relative
        l2 measure's threshold in the master's scaled norm).
        """
        tol = min(m.tol for m in self.cfg.measures)
        s = self.acc.scaling
        sc = float(s[0]) if s is not None and s.size else 1.0
        return tol * float(np.sqrt(np.einsum("i,i->", rho, rho))) / sc

    # one pass of the participants ---------------------------------------------------------
    def _mech(self, timer: _Timer, t: float, H: float, rho: np.ndarray) -> np.ndarray:
        m = self.mech
        # never send what the receiver must reject: the density projected onto the
        # biology's admissible range (an accelerated or extrapolated iterate may leave it)
        rho = np.clip(rho, self._rlo, self._rhi)
        timer.call(m, m.set_inputs, {"rho": rho})
        timer.call(m, m.do_step, t, H)
        out = timer.call(m, m.get_outputs)
        self._last_mech_out = out
        return _finite_output(out, "psi", m, t, H)

    def _bio(self, timer: _Timer, t: float, H: float, psi: np.ndarray) -> np.ndarray:
        b = self.bio
        # psi >= 0 (an energy): the projection of round-off below zero (e.g. -1e-12 MPa
        # from the nodal projection where psi ~ 0) and of accelerated iterates
        psi = np.clip(psi, self._plo, self._phi)
        timer.call(b, b.set_inputs, {"psi": psi})
        timer.call(b, b.do_step, t, H)
        out = timer.call(b, b.get_outputs)
        return _finite_output(out, "rho", b, t, H)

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
        self.n_products = 0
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
        exact_on = self.exact_jac
        best: tuple[float, np.ndarray, np.ndarray, np.ndarray] | None = None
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
            if exact_on and best is not None and rn > best[0]:
                # the residual grew under the exact Newton step: it crossed the kinks of
                # the density bounds (the density collapses at many nodes in the first
                # steps of a run), where the linear model at the iterate says nothing.
                # The rest of the step is the local-Jacobian IQN-ILS from the best
                # iterate (its pass is known: no participant call)
                exact_on = False
                self.acc.start_step()
                x, x_out, psi = best[1], best[2], best[3]
            elif exact_on:
                if best is None or rn < best[0]:
                    best = (rn, x, x_out, psi)
                inverse = self._exact_gain(timer, x, psi, rho)
                s = self.acc.scaling
                x_new = self.acc._clip(x + inverse((x_out - x) / s) * s)
                clipped = ((x_new <= self._rlo) & (x > self._rlo)) | (
                    (x_new >= self._rhi) & (x < self._rhi)
                )
                if np.count_nonzero(clipped) <= _EXACT_CLIP_SHARE * n:
                    x = x_new
                    omegas.append(float("nan"))
                    continue
                # the step would push many densities onto a bound: the linear model
                # extrapolates across the bounds' kinks (the density collapses at many
                # nodes in the first steps of a run); the step goes on with the local
                # Jacobian instead, from this iterate
                exact_on = False
            if self.local_jac or self.exact_jac:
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
            jacobian_products=self.n_products,
        )


_SNAPSHOT = ("rho", "psi", "extra", "_x_prev", "_h_prev", "_x_last", "_initial")


def _snapshot(master: _Master) -> dict[str, Any]:
    return {k: getattr(master, k) for k in _SNAPSHOT}


def _restore_snapshot(master: _Master, snap: Mapping[str, Any]) -> None:
    for k, v in snap.items():
        setattr(master, k, v)


def controlled_loose_step(
    master: _Master,
    t: float,
    h: float,
    timer: _Timer,
    *,
    tol: float,
    rho_ref: float,
    min_h: float,
    discarded: Callable[[Exception], bool],
) -> tuple[StepRecord, float, float]:
    """One loose step with error control by step doubling (as MasterSim does).

    From the state at ``t``: one pass over ``h`` gives ``rho_H``; rolled back, two
    passes over ``h/2`` give ``rho_h2``. The splitting error of the first-order loose
    scheme is about ``e = max|rho_h2 - rho_H| / rho_ref`` (the error of ``rho_h2`` is
    ``e`` to leading order). ``e <= tol``: the two half steps are accepted; else the
    participants are rolled back and the step retried with a smaller ``h``. The next
    step is ``h * min(2, max(0.2, 0.9 sqrt(tol / e)))`` (local error ~ h^2). A discarded
    pass counts as ``e = inf``.

    Returns
    -------
    record, h_used, h_next
        The record of the accepted step (of size ``h_used`` <= ``h``) and the proposal
        for the next step.

    Raises
    ------
    StepFailedError
        When ``h`` would fall below ``min_h``: the message names the time, the
        tolerance and the largest step that met it so far in the run.
    """
    from .participants import StepFailedError

    mech, bio = master.mech, master.bio
    rejected: list[str] = []
    while True:
        saved = (timer.call(mech, mech.save_state), timer.call(bio, bio.save_state))
        snap = _snapshot(master)
        err, why = np.inf, ""
        try:
            master.step(t, h, timer)
            rho_big = master.rho.copy()
            timer.call(mech, mech.restore_state, saved[0])
            timer.call(bio, bio.restore_state, saved[1])
            _restore_snapshot(master, snap)
            r1 = master.step(t, h / 2, timer)
            rec = master.step(t + h / 2, h / 2, timer)
            err = float(np.max(np.abs(master.rho - rho_big))) / rho_ref
        except Exception as exc:  # noqa: BLE001 - only discards are retried
            if not discarded(exc):
                raise
            why = f": {exc}"
        if err <= tol:
            rec.t, rec.H, rec.iterations = t, h, 3
            rec.residual_norms = r1.residual_norms + rec.residual_norms
            rec.error_estimate = err
            rec.retries, rec.discards = len(rejected), rejected
            master.largest_ok = max(getattr(master, "largest_ok", 0.0), h)
            factor = 2.0 if err == 0 else min(2.0, max(0.2, 0.9 * np.sqrt(tol / err)))
            return rec, h, h * factor
        timer.call(mech, mech.restore_state, saved[0])
        timer.call(bio, bio.restore_state, saved[1])
        _restore_snapshot(master, snap)
        h_new = h * (0.5 if not np.isfinite(err) else max(0.2, min(0.9, 0.9 * np.sqrt(tol / err))))
        rejected.append(f"H={h:g}: " + (f"discarded{why}" if why else f"error estimate {err:.3g}"))
        if h_new < min_h * (1 - 1e-12):
            best = getattr(master, "largest_ok", 0.0)
            raise StepFailedError(
                f"loose coupling cannot meet error_tol={tol:g} at t={t:g}: the step would "
                f"fall below min_macro_step={min_h:g} (estimated error {err:.3g} at "
                f"H={h:g}{why}); the largest step that met it in this run was "
                + (f"H={best:g}" if best else "none")
                + '; use mode = "iterative", a larger error_tol or a smaller '
                "min_macro_step"
            )
        h = h_new
