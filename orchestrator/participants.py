"""Participants of the co-simulation behind one small protocol.

A participant is anything with

- ``name`` (str), ``inputs`` and ``outputs`` (tuples of exchanged field names),
  ``bounds`` (field -> (lower, upper) admissible range of an output);
- ``set_inputs(values: dict[str, ndarray])``;
- ``do_step(t, H)``: advance from ``t`` to ``t + H`` with the inputs set;
  raises :class:`StepDiscarded` when the unit refuses the step;
- ``get_outputs() -> dict[str, ndarray]`` (exchanged fields, and optionally
  other nodal fields such as ``u``);
- ``save_state() -> object`` and ``restore_state(state)`` (roll back to the
  saved point: by FMU state for FMUs, by copies for in-process units);
- ``terminate()``.

The master talks only to this protocol, so an FMU, an in-process solver and a
test fake are interchangeable. This module has the in-process participants
for :class:`mechanics.solver.MechanicsSolver` and :func:`biology.step`, and the
FMU participant (fmpy).
"""

from __future__ import annotations

import ctypes
import math
import re
import weakref
from collections.abc import Callable, Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from .host_description import host_description, read_model_description


class CouplingError(RuntimeError):
    """Base class of run-time failures of the coupled run."""

    def __init__(self, message: str, result: Any = None) -> None:
        super().__init__(message)
        #: the partial :class:`orchestrator.coupling.CouplingResult`, when available
        self.result = result


class StepDiscarded(CouplingError):
    """A participant refused a step (FMI ``fmi2Discard``, or a solver failure)."""


class StepFailedError(CouplingError):
    """A step was discarded down to the minimum macro step."""


class ConvergenceError(CouplingError):
    """Coupling iterations reached the maximum without convergence (policy ``error``)."""


class DivergenceError(CouplingError):
    """The coupling iterations diverge (residual non-finite or growing)."""


class FMUCallError(CouplingError):
    """An FMI call returned an error status; names the call and the FMU."""


class ParticipantConfigError(ValueError):
    """A participant was set up with a bad parameter (names it)."""


@runtime_checkable
class Participant(Protocol):
    """The protocol the master uses (see the module docstring)."""

    name: str
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    bounds: dict[str, tuple[float, float]]

    def set_inputs(self, values: Mapping[str, np.ndarray]) -> None: ...  # noqa: D102

    def do_step(self, t: float, H: float) -> None: ...  # noqa: D102

    def get_outputs(self) -> dict[str, np.ndarray]: ...  # noqa: D102

    def save_state(self) -> Any: ...  # noqa: D102

    def restore_state(self, state: Any) -> None: ...  # noqa: D102

    def terminate(self) -> None: ...  # noqa: D102


#: FMU calls under way in this thread's process (see :func:`in_fmu_call`), and a function
#: called when the last one returns (``set_after_fmu_call``)
_IN_FMU_CALL = [0]
_AFTER_FMU_CALL: list[Callable[[], None] | None] = [None]


def in_fmu_call() -> bool:
    """True while an FMU participant's call runs (the FMU's Python code may be running).

    A signal handler that would raise must not do it there: the exception would go up
    through the FMU's own code, which pythonfmu turns into fmi2Fatal. It can defer, and
    act in the function given to :func:`set_after_fmu_call`.
    """
    return _IN_FMU_CALL[0] > 0


def set_after_fmu_call(fn: Callable[[], None] | None) -> None:
    """Call ``fn()`` each time an FMU call returns (None: nothing)."""
    _AFTER_FMU_CALL[0] = fn


def _checked_load(load: Callable[[float], Any], t: float, who: str) -> tuple[float, float]:
    """``load(t)`` as ``(force_N, angle_deg)``, finite; ParticipantConfigError otherwise.

    A bad load is the caller's mistake, not a step to retry with half the size.
    """
    value = load(t)
    try:
        force, angle = value
        force, angle = float(force), float(angle)
    except (TypeError, ValueError):
        raise ParticipantConfigError(
            f"{who}: load(t) must return (force_N, angle_deg), got {value!r} at t={t:g}"
        ) from None
    if not (math.isfinite(force) and math.isfinite(angle)):
        raise ParticipantConfigError(
            f"{who}: load(t={t:g}) = ({force!r}, {angle!r}) is not finite"
        )
    return force, angle


def check_bone_constants(solver: Any, params: Any) -> None:
    """Refuse a mechanics whose bone law has another ``n`` or ``rho_ref`` than the biology.

    The two meet in the coupled equations (the stiffness ``(rho/rho*)^n``, the stimulus
    ``(rho/rho*)^(n-m) psi_neo``); the scenario carries them from ``[biology]`` into every
    bone material, but solvers and parameters built from Python can differ silently.
    ``solver`` needs ``config.materials`` and ``tmesh.regions`` (a ``MechanicsSolver``), and
    ``params`` ``n`` and ``rho_ref``; anything else is not checked.
    """
    from mechanics.config import BONE_REGIONS

    mats = getattr(getattr(solver, "config", None), "materials", None)
    regions = getattr(getattr(solver, "tmesh", None), "regions", None)
    n, rho_ref = getattr(params, "n", None), getattr(params, "rho_ref", None)
    if mats is None or regions is None or n is None or rho_ref is None:
        return
    for region in regions:
        mat = mats.get(region)
        if region in BONE_REGIONS and mat is not None and hasattr(mat, "rho_ref"):
            if mat.n != n or mat.rho_ref != rho_ref:
                raise ParticipantConfigError(
                    f"the mechanics' bone region {region!r} has n = {mat.n!r}, rho_ref = "
                    f"{mat.rho_ref!r}, the biology n = {n!r}, rho_ref = {rho_ref!r}: the "
                    "coupled model needs the same (NeoHookeanBone(..., n=, rho_ref=) as in "
                    "BiologyParams)"
                )


def checked_density(
    rho0: Any, n: int | None, who: str, error: type[ValueError] = ParticipantConfigError
) -> np.ndarray:
    """An initial density as a finite, positive (n,) array (n None: any length).

    ``error(message)`` otherwise, the message starting with ``who`` (if any) and naming
    ``rho0`` and the first bad node.
    """
    head = f"{who}: " if who else ""
    try:
        rho = np.array(rho0, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f"{head}rho0 is not an array of numbers ({exc})") from None
    if rho.ndim != 1 or (n is not None and rho.shape != (n,)):
        want = f"({n},) (the nodes)" if n is not None else "one value per node (N,)"
        raise error(f"{head}rho0 has shape {rho.shape}, expected {want}")
    bad = np.flatnonzero(~(np.isfinite(rho) & (rho > 0)))
    if bad.size:
        raise error(f"{head}rho0[{bad[0]}] = {float(rho[bad[0]])!r} must be finite and positive")
    return rho


def _vec(values: Mapping[str, np.ndarray], name: str, n: int, who: str) -> np.ndarray:
    if name not in values:
        raise ParticipantConfigError(f"{who}: input {name!r} missing (got {sorted(values)})")
    v = np.asarray(values[name], dtype=float)
    if v.shape != (n,):
        raise ParticipantConfigError(f"{who}: input {name!r} has shape {v.shape}, expected ({n},)")
    return v


class MechanicsParticipant:
    """In-process mechanics: input ``rho`` (N,), outputs ``psi`` (N,) and ``u``.

    Parameters
    ----------
    solver
        A :class:`mechanics.solver.MechanicsSolver` (or anything with the same
        ``solve``, ``psi_nodal`` and ``n_coupling``).
    load
        ``load(t) -> (force_N, angle_deg)``; the step to ``t + H`` is solved
        with ``load(t + H)`` (backward Euler in the load).
    rho0
        Initial density (N,), also the density of the initial state.
    warm_start
        Initial guess of each Newton solve: ``"latest"`` (the last solution
        computed, also across a rollback: fewer Newton iterations inside a
        coupling loop; the result differs only within the Newton tolerance) or
        ``"state"`` (the displacement of the current state, exactly what an FMU
        rolled back by FMU state does). The policy is
        :class:`mechanics.state.SolverState`'s, the same as Mechanics.fmu's with its
        ``warm_start`` parameter (``"latest"`` also turns on the refresh rule of the
        solver's factorization cache, ``"state"`` turns it off).
    load_set
        A :class:`mechanics.loadset.LoadSetSolver` on ``solver``: every step solves all
        its cases (forces ``load_set_forces(t + H)``, (k, 4)) and the output ``psi`` is
        their daily stimulus; ``u`` is the first case's displacement, ``us`` all of
        them (the state). None (default): the single load ``load``.
    load_set_forces
        ``(t) -> (k, 4)`` case forces of ``load_set`` (see
        :meth:`mechanics.loadset.LoadSetSolver.solve`).
    """

    inputs = ("rho",)
    outputs = ("psi",)

    def __init__(
        self,
        solver: Any,
        load: Callable[[float], tuple[float, float]],
        rho0: np.ndarray,
        name: str = "mechanics",
        warm_start: str = "latest",
        load_set: Any = None,
        load_set_forces: Callable[[float], np.ndarray] | None = None,
    ) -> None:
        from mechanics.state import SolverState

        if warm_start not in ("latest", "state"):
            raise ParticipantConfigError(
                f"warm_start={warm_start!r} is not one of 'latest', 'state'"
            )
        if (load_set is None) != (load_set_forces is None):
            raise ParticipantConfigError("load_set and load_set_forces go together")
        self.load_set, self.load_set_forces = load_set, load_set_forces
        k = 1 if load_set is None else int(load_set.k)
        self.name = name
        self.solver = solver
        self.load = load
        self.n = int(solver.n_coupling)
        self.rho = checked_density(rho0, self.n, name)
        #: displacement, latest solution and factorization anchor: the solver's state API,
        #: as in Mechanics.fmu (with a load set: case 1's displacement)
        self.state = SolverState(solver, warm_start)
        self.state.u = np.zeros(int(solver.n_dofs))
        #: every case's displacement (k, n_dofs) of the state, and of the latest solve
        self.us = np.zeros((k, int(solver.n_dofs)))
        self._latest_us = self.us
        self.psi = np.asarray(solver.psi_nodal(self.u), dtype=float)
        cache = getattr(solver, "factor_cache", None)
        if load_set is not None and cache is not None and hasattr(cache, "use_latest"):
            # the load set keeps one factorization per case in the solver's cache (its
            # own eviction): only the refresh rule follows the mode
            cache.use_latest(warm_start == "latest")
        self.bounds = {"psi": (0.0, np.inf)}
        self.last_newton: Any = None

    @property
    def u(self) -> np.ndarray:
        """Displacement of the current state (mm)."""
        return self.state.u

    @property
    def warm_start(self) -> str:
        """``"latest"`` or ``"state"``."""
        return self.state.warm_start

    def set_inputs(self, values: Mapping[str, np.ndarray]) -> None:  # noqa: D102
        self.rho = _vec(values, "rho", self.n, self.name).copy()

    def do_step(self, t: float, H: float) -> None:  # noqa: D102
        if self.load_set is not None:
            self._step_load_set(t, H)
            return
        force, angle = _checked_load(self.load, t + H, self.name)
        try:
            sol = self.state.step(self.rho, force, angle)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            raise StepDiscarded(f"{self.name}: solve at t={t + H:g} failed: {exc}") from exc
        self.last_newton = sol.newton
        if not sol.newton.converged or not np.all(np.isfinite(sol.u)):
            raise StepDiscarded(
                f"{self.name}: Newton did not converge at t={t + H:g}: {sol.newton.message}"
            )
        self.us = self.u[None, :]
        self.psi = np.asarray(self.solver.psi_nodal(self.u), dtype=float)

    def _step_load_set(self, t: float, H: float) -> None:
        """Every case of the load set at ``t + H``; psi is their daily stimulus."""
        try:
            u0 = self._latest_us if self.warm_start == "latest" else self.us
            sol = self.load_set.solve(self.rho, self.load_set_forces(t + H), u0)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
            raise StepDiscarded(f"{self.name}: solve at t={t + H:g} failed: {exc}") from exc
        self.last_newton = sol.newton[-1]
        if not sol.converged or not np.all(np.isfinite(sol.u)):
            raise StepDiscarded(
                f"{self.name}: Newton did not converge at t={t + H:g}: {sol.message()}"
            )
        self.us = np.asarray(sol.u, dtype=float)
        self.state.u = self.state.latest = self.us[0]
        self._latest_us = self.us
        self.psi = np.asarray(sol.psi, dtype=float)

    def get_outputs(self) -> dict[str, np.ndarray]:  # noqa: D102
        return {"psi": self.psi.copy(), "u": self.u.copy()}

    def jacobian_product(self, drho: np.ndarray) -> np.ndarray:
        """Exact ``(d psi / d rho) . drho`` at the last step's solution (N,) or (N, m).

        :meth:`mechanics.solver.MechanicsSolver.density_sensitivity` (with a load set
        the daily stimulus's): one linear solve with the kept factorization per vector.
        """
        if self.load_set is not None:
            return self.load_set.density_sensitivity(self.us, self.rho, drho)
        return self.solver.density_sensitivity(self.u, self.rho, drho)

    def cost_counters(self) -> dict[str, float]:
        """Cumulative ``factorizations`` and ``factorization_time`` (s) of the solver."""
        return self.state.cost_counters()

    def save_state(self) -> Any:
        """``(rho, u, psi)`` and the solver state's factorization anchor (four arrays).

        With a load set ``(rho, us, psi)``: every case's displacement (the Newton
        starts); the factorizations are selected per case by the load set (not part of
        the state).
        """
        if self.load_set is not None:
            return (self.rho.copy(), self.us.copy(), self.psi.copy())
        st = self.state.save()
        anchor = tuple(np.array(st[k], copy=True) for k in _ANCHOR_KEYS)
        return (self.rho.copy(), self.u.copy(), self.psi.copy(), *anchor)

    def restore_state(self, state: Any) -> None:
        """Restore a state of :meth:`save_state` (or of an older version: 3, 5, 6 arrays)."""
        if self.load_set is not None:
            self.rho, us, self.psi = (np.array(a, dtype=float) for a in state[:3])
            self.us = us.reshape(self.load_set.k, -1)
            self.state.u = self.us[0]
            return
        self.rho, u, self.psi = (np.array(a, dtype=float) for a in state[:3])
        arrays = {"u": u}
        if len(state) == 3 + len(_ANCHOR_KEYS):
            arrays.update(zip(_ANCHOR_KEYS, state[3:], strict=True))
        elif len(state) in (5, 6):  # older: (factor.u, factor.rho[, factor.accepted])
            arrays["factor.u"], arrays["factor.rho"] = state[3], state[4]
            if len(state) == 6:
                arrays["factor.accepted"] = state[5]
        try:
            self.state.restore(arrays, self.rho, exact=False)
        except ValueError as exc:
            raise ParticipantConfigError(f"{self.name}: {exc}") from None

    def terminate(self) -> None:  # noqa: D102
        pass


#: The factorization anchor of a mechanics state (:meth:`mechanics.state.SolverState.save`).
_ANCHOR_KEYS = ("factor.u", "factor.rho", "factor.counters", "factor.accepted")


class BiologyParticipant:
    """In-process biology: input ``psi`` (N,), output ``rho`` (N,).

    Parameters
    ----------
    params
        :class:`biology.params.BiologyParams`.
    rho0
        Initial density (N,).
    step
        The integrator ``step(rho_k, psi, H, params) -> obj with .rho``;
        defaults to :func:`biology.step`.
    """

    inputs = ("psi",)
    outputs = ("rho",)

    def __init__(
        self,
        params: Any,
        rho0: np.ndarray,
        step: Callable[..., Any] | None = None,
        name: str = "biology",
    ) -> None:
        if step is None:
            import biology

            step = biology.step
        self.name = name
        self.params = params
        self._step = step
        self.rho_k = checked_density(rho0, None, name)  # state at the start of the step
        self.rho = self.rho_k.copy()  # output
        self.n = self.rho.size
        self.psi = np.zeros(self.n)
        self._drho_dpsi: np.ndarray | None = None
        lo = float(getattr(params, "rho_min", 0.0))
        hi = float(getattr(params, "rho_max", np.inf))
        bad = np.flatnonzero((self.rho_k < lo) | (self.rho_k > hi))
        if bad.size:  # as Biology.fmu refuses its start density
            raise ParticipantConfigError(
                f"{name}: rho0[{bad[0]}] = {float(self.rho_k[bad[0]])!r} is outside "
                f"[rho_min, rho_max] = [{lo!r}, {hi!r}] ({bad.size} nodes)"
            )
        self.bounds = {"rho": (lo, hi)}

    def set_inputs(self, values: Mapping[str, np.ndarray]) -> None:  # noqa: D102
        self.psi = _vec(values, "psi", self.n, self.name).copy()

    def do_step(self, t: float, H: float) -> None:  # noqa: D102
        try:
            res = self._step(self.rho_k, self.psi, H, self.params)
        except (ArithmeticError, ValueError) as exc:
            raise StepDiscarded(f"{self.name}: step at t={t:g}, H={H:g} failed: {exc}") from exc
        rho = np.asarray(res.rho, dtype=float)
        if not np.all(np.isfinite(rho)) or not getattr(res, "converged", True):
            raise StepDiscarded(f"{self.name}: local update failed at t={t + H:g}")
        self.rho = rho
        self.rho_k = rho.copy()
        d = getattr(res, "drho_dpsi", None)
        self._drho_dpsi = None if d is None else np.array(d, dtype=float)

    def get_outputs(self) -> dict[str, np.ndarray]:  # noqa: D102
        return {"rho": self.rho.copy()}

    def jacobian_hint(self) -> dict[str, Any] | None:
        """Local derivative of the last step, for the master's local Jacobian.

        Returns
        -------
        dict or None
            ``{"drho_dpsi": (N,), "n": float}``: the exact diagonal derivative
            ``d rho / d psi`` of the last :meth:`do_step` (zero at active
            bounds) and the density exponent ``n`` of the parameters; None if
            the integrator gives no derivative or no step was taken.
        """
        if self._drho_dpsi is None:
            return None
        return {"drho_dpsi": self._drho_dpsi.copy(), "n": float(getattr(self.params, "n", 2.0))}

    def save_state(self) -> Any:  # noqa: D102
        return (self.rho_k.copy(), self.rho.copy(), self.psi.copy())

    def restore_state(self, state: Any) -> None:  # noqa: D102
        self.rho_k, self.rho, self.psi = (a.copy() for a in state)
        self._drho_dpsi = None

    def terminate(self) -> None:  # noqa: D102
        pass


_INDEXED = re.compile(r"^(?P<base>[A-Za-z_][\w.]*)\[(?P<i>\d+)\]$")


def indexed_value_references(model_description: Any) -> dict[str, np.ndarray]:
    """Arrays of value references of the indexed variables ``name[i]`` of an FMU.

    Returns
    -------
    dict
        base name -> value references ordered by index (``name[1..n]`` as FMI
        structured naming, or ``name[0..n-1]``; an index gap is an error).
    """
    found: dict[str, dict[int, int]] = {}
    for v in model_description.modelVariables:
        m = _INDEXED.match(v.name)
        if m:
            found.setdefault(m["base"], {})[int(m["i"])] = int(v.valueReference)
    out = {}
    for base, d in found.items():
        n = len(d)
        idx = sorted(d)
        if idx == list(range(1, n + 1)):  # FMI structured naming: name[1..n]
            first = 1
        elif idx == list(range(n)):
            first = 0
        else:
            raise ParticipantConfigError(
                f"FMU variables {base}[i] are not indexed 1..{n} (or 0..{n - 1})"
            )
        out[base] = np.array([d[i + first] for i in range(n)], dtype=np.uint32)
    return out


def _pin_host_packages() -> None:
    """Import this host's own ``pythonfmu`` and project packages before an FMU loads.

    A pythonfmu FMU loaded in this process runs its slave in this interpreter: the
    slave's imports put the FMU's ``resources/`` (its own copies of ``pythonfmu``,
    ``mechanics``, ``biology``, ``fmus``) first on ``sys.path``. A package not yet
    imported here would then come from the FMU's temporary directory for the rest of
    the process. For ``pythonfmu`` that breaks later FMU builds in the same process:
    the copy in an FMU has no ``resources/binaries``, so the builder made FMUs without
    ``pythonfmu-export.so`` (seen after a resumed run in a test run). Importing the
    host's packages first makes every later import find them in ``sys.modules``.
    """
    import importlib

    for name in (
        "pythonfmu",
        "pythonfmu.builder",
        "pythonfmu3",
        "pythonfmu3.builder",
        "mechanics",
        "biology",
        "fmus",
    ):
        try:
            importlib.import_module(name)
        except ImportError:  # a host without the package: the FMU brings its own
            pass


class FMUParticipant:
    """An FMI 2.0 co-simulation FMU through fmpy (FMI 3.0: :func:`open_fmu_participant`).

    Parameters
    ----------
    path
        The ``.fmu`` file.
    inputs, outputs
        Exchanged field name -> base name of the FMU's indexed variables
        (``{"rho": "rho"}`` means variables ``rho[0]``..``rho[N-1]``).
    parameters
        Start values (name -> float, int, bool or str; or base name -> 1-D array for
        the indexed Reals ``name[i]``, e.g. an initial nodal field) set before
        initialization.
    bounds
        Admissible range of each output field.
    extra_outputs
        Other indexed outputs to read in :meth:`get_outputs` (field -> base).
    step_inputs
        ``step_inputs(t, H) -> {name: float}``: scalar Real inputs set before
        each ``doStep`` (e.g. the mechanics' ``load`` and ``load_angle`` at
        ``t + H``).
    name
        Instance name, used in messages.
    t0
        Start time of the experiment.
    derivative
        ``(output field, input field)`` whose diagonal derivative
        :meth:`jacobian_hint` reads through ``fmi2GetDirectionalDerivative`` (FMUs that
        declare ``providesDirectionalDerivative``); None: no hint.
    """

    def __init__(
        self,
        path: str,
        *,
        inputs: Mapping[str, str],
        outputs: Mapping[str, str],
        parameters: Mapping[str, Any] | None = None,
        bounds: Mapping[str, tuple[float, float]] | None = None,
        extra_outputs: Mapping[str, str] | None = None,
        step_inputs: Callable[[float, float], Mapping[str, float]] | None = None,
        name: str | None = None,
        t0: float = 0.0,
        derivative: tuple[str, str] | None = None,
    ) -> None:
        import fmpy

        self.path = str(path)
        #: what the participant reads of the modelDescription (FMI 2.0: the lean
        #: :class:`orchestrator.host_description.HostDescription`; FMI 3.0: fmpy's)
        self.desc = host_description(self.path)
        self.name = name or self.desc.modelName
        self.inputs = tuple(inputs)
        self.outputs = tuple(outputs)
        self.bounds = dict(bounds or {})
        vrs = self._indexed = self._field_references()
        self._in_vr = {f: self._lookup(vrs, b) for f, b in inputs.items()}
        self._out_vr = {f: self._lookup(vrs, b) for f, b in outputs.items()}
        self._extra_vr = {f: self._lookup(vrs, b) for f, b in (extra_outputs or {}).items()}
        self._byname = {v.name: v for v in self.desc.modelVariables}
        self._c_vrs: dict[int, Any] = {}
        self.step_inputs = step_inputs
        self._unzipdir = fmpy.extract(self.path)
        cs = self.desc.coSimulation
        if cs is None:
            raise ParticipantConfigError(f"{self.path}: not a co-simulation FMU")
        self.can_save_state = bool(getattr(cs, "canGetAndSetFMUstate", False))
        self.derivative = (
            derivative
            if derivative is not None and getattr(cs, "providesDirectionalDerivative", False)
            else None
        )
        if self.derivative is not None:
            out_f, in_f = self.derivative
            self._seed = np.ones(self._in_vr[in_f].size)
        self.fmu = self._make_slave(cs)
        _pin_host_packages()
        self._call("instantiate")
        self._initialize(t0, parameters or {})
        self._states: list[weakref.finalize] = []

    #: fmpy's names of the state calls (FMI 3.0 spells them ``...FMUState``)
    _STATE_CALLS = ("getFMUstate", "setFMUstate", "freeFMUstate")
    #: fmpy's names of the serialization calls
    _SERIAL_CALLS = ("serializeFMUstate", "deSerializeFMUstate")

    @property
    def md(self) -> Any:
        """The FMU's full model description, fmpy's (parsed on first use, kept)."""
        return read_model_description(self.path)

    def _field_references(self) -> dict[str, Any]:
        """Base name -> value references of each indexed variable ``name[i]``."""
        return indexed_value_references(self.desc)

    def _make_slave(self, cs: Any) -> Any:
        from fmpy.fmi2 import FMU2Slave

        return FMU2Slave(
            guid=self.desc.guid,
            unzipDirectory=self._unzipdir,
            modelIdentifier=cs.modelIdentifier,
            instanceName=self.name,
        )

    def _initialize(self, t0: float, parameters: Mapping[str, Any]) -> None:
        self._call("setupExperiment", startTime=t0)
        self._set_parameters(parameters)
        self._call("enterInitializationMode")
        self._call("exitInitializationMode")

    def _get_scalars(self, vr: list[int]) -> list[float]:
        """Real scalars (``fmi2GetReal``)."""
        return self._call("getReal", vr)

    def _set_scalars(self, vr: list[int], values: list[float]) -> None:
        """Real scalars (``fmi2SetReal``)."""
        self._call("setReal", vr, values)

    def _lookup(self, vrs: dict[str, np.ndarray], base: str) -> np.ndarray:
        if base not in vrs:
            raise ParticipantConfigError(
                f"FMU {self.path}: no indexed variables {base}[i] (have {sorted(vrs)})"
            )
        return vrs[base]

    def _call(self, fname: str, *args: Any, **kwargs: Any) -> Any:
        from fmpy.fmi1 import FMICallException

        _IN_FMU_CALL[0] += 1
        try:
            return getattr(self.fmu, fname)(*args, **kwargs)
        except FMICallException as exc:
            if fname == "doStep" and exc.status == 2:
                raise StepDiscarded(f"FMU {self.name}: doStep discarded ({exc})") from exc
            raise FMUCallError(f"FMU {self.name}: {fname} failed: {exc}") from exc
        finally:
            _IN_FMU_CALL[0] -= 1
            if _IN_FMU_CALL[0] == 0 and _AFTER_FMU_CALL[0] is not None:
                _AFTER_FMU_CALL[0]()

    def _set_parameters(self, parameters: Mapping[str, Any]) -> None:
        byname = self._byname
        for key, value in parameters.items():
            if np.ndim(value) == 1:  # an indexed Real variable name[i], all its elements
                vr = self._lookup(self._indexed, key)
                arr = np.asarray(value, dtype=float)
                if arr.shape != vr.shape:
                    raise ParticipantConfigError(
                        f"FMU {self.name}: {key} has {vr.size} elements, got {arr.size} values"
                    )
                self._call("setReal", vr.tolist(), arr.tolist())
                continue
            if key not in byname:
                raise ParticipantConfigError(f"FMU {self.name}: no variable {key!r}")
            v = byname[key]
            vr = [v.valueReference]
            if v.type == "Real":
                self._call("setReal", vr, [float(value)])
            elif v.type in ("Integer", "Enumeration"):
                self._call("setInteger", vr, [int(value)])
            elif v.type == "Boolean":
                self._call("setBoolean", vr, [bool(value)])
            else:
                self._call("setString", vr, [str(value)])

    def _vr_array(self, vr: np.ndarray) -> Any:
        """Return the C array of ``vr``, made once (fmpy's getReal makes one per call)."""
        entry = self._c_vrs.get(id(vr))
        if entry is None or entry[0] is not vr:
            from fmpy.fmi2 import fmi2ValueReference

            entry = self._c_vrs[id(vr)] = (vr, (fmi2ValueReference * vr.size)(*vr.tolist()))
        return entry[1]

    def _get_reals(self, vr: np.ndarray) -> np.ndarray:
        """``fmi2GetReal`` straight into a numpy buffer (same call as fmpy's getReal)."""
        import ctypes

        from fmpy.fmi2 import fmi2Real

        out = np.empty(vr.size)
        ptr = out.ctypes.data_as(ctypes.POINTER(fmi2Real))
        self._call("fmi2GetReal", self.fmu.component, self._vr_array(vr), vr.size, ptr)
        return out

    def _set_reals(self, vr: np.ndarray, values: np.ndarray) -> None:
        """``fmi2SetReal`` from a numpy buffer (same call as fmpy's setReal)."""
        import ctypes

        from fmpy.fmi2 import fmi2Real

        a = np.ascontiguousarray(values, dtype=np.float64)
        ptr = a.ctypes.data_as(ctypes.POINTER(fmi2Real))
        self._call("fmi2SetReal", self.fmu.component, self._vr_array(vr), vr.size, ptr)

    def directional_derivative(
        self, unknown: np.ndarray, known: np.ndarray, seed: np.ndarray
    ) -> np.ndarray:
        """``fmi2GetDirectionalDerivative``: ``J seed`` at the value references given."""
        import ctypes

        from fmpy.fmi2 import fmi2Real

        out = np.empty(unknown.size)
        dv = np.ascontiguousarray(seed, dtype=np.float64)
        self._call(
            "fmi2GetDirectionalDerivative",
            self.fmu.component,
            self._vr_array(unknown),
            unknown.size,
            self._vr_array(known),
            known.size,
            dv.ctypes.data_as(ctypes.POINTER(fmi2Real)),
            out.ctypes.data_as(ctypes.POINTER(fmi2Real)),
        )
        return out

    #: the FMU's directional derivative of the ``derivative`` fields is the exact one
    #: (Mechanics.fmu with ``directional_derivative = 1``): :meth:`jacobian_product`
    #: serves it and :meth:`jacobian_hint` gives none (it is not diagonal)
    exact_derivative = False

    def jacobian_product(self, v: np.ndarray) -> np.ndarray:
        """``J v`` of the ``derivative`` fields through ``fmi2GetDirectionalDerivative``.

        Only for an FMU whose derivative is exact (:attr:`exact_derivative`); ``v``
        (N,) or (N, m) (one call per column).
        """
        if self.derivative is None or not self.exact_derivative:
            raise ParticipantConfigError(
                f"FMU {self.name} gives no exact directional derivative (open Mechanics.fmu "
                "with mechanics_fmu(..., derivative='exact'))"
            )
        out_f, in_f = self.derivative
        V = np.asarray(v, dtype=float)
        cols = V.reshape(V.shape[0], -1)
        out = np.column_stack(
            [self.directional_derivative(self._out_vr[out_f], self._in_vr[in_f], c) for c in cols.T]
        )
        return out[:, 0] if V.ndim == 1 else out

    def jacobian_hint(self) -> dict[str, Any] | None:
        """``{"d<out>_d<in>": diagonal}`` of the FMU's directional derivative, or None.

        The FMU's derivative of its ``derivative`` fields is diagonal (both FMUs of this
        project say so in their documentation), so ``J 1`` is its diagonal: one
        ``fmi2GetDirectionalDerivative`` call with a seed of ones. None when the
        derivative is the exact, non-diagonal one (:attr:`exact_derivative`).
        """
        if self.derivative is None or self.exact_derivative:
            return None
        out_f, in_f = self.derivative
        d = self.directional_derivative(self._out_vr[out_f], self._in_vr[in_f], self._seed)
        return {f"d{out_f}_d{in_f}": d}

    def set_inputs(self, values: Mapping[str, np.ndarray]) -> None:  # noqa: D102
        for f, vr in self._in_vr.items():
            self._set_reals(vr, _vec(values, f, vr.size, self.name))

    def do_step(self, t: float, H: float) -> None:  # noqa: D102
        if self.step_inputs is not None:
            vals = dict(self.step_inputs(t, H))
            for k in vals:
                if k not in self._byname:
                    raise ParticipantConfigError(f"FMU {self.name}: no variable {k!r}")
            vr = [self._byname[k].valueReference for k in vals]
            self._set_scalars(vr, [float(v) for v in vals.values()])
        self._call("doStep", currentCommunicationPoint=t, communicationStepSize=H)

    def get_outputs(self) -> dict[str, np.ndarray]:  # noqa: D102
        out = {}
        for f, vr in {**self._out_vr, **self._extra_vr}.items():
            out[f] = self._get_reals(vr)
        return out

    def cost_counters(self) -> dict[str, float]:
        """The FMU's scalar cost counters (``factorizations``, ``factorization_time``).

        Read when the FMU has them (Mechanics.fmu); an FMU without them gives {}.
        """
        names = [k for k in ("factorizations", "factorization_time") if k in self._byname]
        if not names:
            return {}
        vr = [self._byname[k].valueReference for k in names]
        return dict(zip(names, (float(x) for x in self._get_scalars(vr)), strict=True))

    def save_state(self) -> Any:  # noqa: D102
        if not self.can_save_state:
            raise ParticipantConfigError(
                f"FMU {self.name} cannot get and set its state (canGetAndSetFMUstate=false); "
                "iterative coupling and step retries need it"
            )
        get, _, free = self._STATE_CALLS
        raw = self._call(get)
        state = _SavedFMUState(raw)
        # the FMU state lives as long as the master holds the returned object (the step
        # control rolls back to a state saved before several later saves); freed with the
        # FMU's free-state call when the last reference goes, the rest at terminate
        fin = weakref.finalize(state, _free_fmu_state, getattr(self.fmu, free), raw)
        fin.atexit = False
        self._states = [f for f in self._states if f.alive] + [fin]
        return state

    def restore_state(self, state: Any) -> None:  # noqa: D102
        raw = state.raw if isinstance(state, _SavedFMUState) else state
        self._call(self._STATE_CALLS[1], raw)

    def flush_results(self) -> None:
        """Have the FMU write the result file it holds back (``result_when = 1``).

        Such an FMU writes the file of a wanted time when it leaves that time; taking an
        FMU state is one way to leave it (the state is freed at once).
        """
        get, _, free = self._STATE_CALLS
        raw = self._call(get)
        self._call(free, raw)

    def serialized_state(self) -> bytes:
        """The FMU's serialized state now (get, serialize and free an FMU state)."""
        get, _, free = self._STATE_CALLS
        raw = self._call(get)
        try:
            return bytes(self._call(self._SERIAL_CALLS[0], raw))
        finally:
            self._call(free, raw)

    def restore_serialized_state(self, data: bytes) -> None:
        """Set the FMU to a state of :meth:`serialized_state` (deserialize, set, free)."""
        _, set_, free = self._STATE_CALLS
        raw = self._call(self._SERIAL_CALLS[1], data)
        try:
            self._call(set_, raw)
        finally:
            self._call(free, raw)

    def real_values(self, names: list[str]) -> list[float]:
        """Scalar Real (FMI 3.0: Float64) values by variable name, in one get call."""
        missing = [k for k in names if k not in self._byname]
        if missing:
            raise ParticipantConfigError(f"FMU {self.name}: no variable {missing[0]!r}")
        return [
            float(x) for x in self._get_scalars([self._byname[k].valueReference for k in names])
        ]

    def terminate(self) -> None:  # noqa: D102
        import contextlib

        with contextlib.suppress(Exception):
            for fin in self._states:
                fin()
        self._states = []
        self._call("terminate")
        self.fmu.freeInstance()


class _SavedFMUState:
    """An FMU state of :meth:`FMUParticipant.save_state` (``raw``: fmpy's state pointer)."""

    __slots__ = ("raw", "__weakref__")

    def __init__(self, raw: Any) -> None:
        self.raw = raw


def _free_fmu_state(free: Callable[[Any], Any], raw: Any) -> None:
    import contextlib

    with contextlib.suppress(Exception):
        free(raw)


def _start_value(md: Any, name: str, default: float) -> float:
    for v in md.modelVariables:
        if v.name == name and v.start is not None:
            return float(v.start)
    return default


#: ``warm_start`` keyword of :func:`mechanics_fmu` -> value of the FMU parameter
_MECHANICS_WARM_START = {"state": 0, "latest": 1}


def mechanics_fmu(
    path: str,
    load: Callable[[float], tuple[float, float]],
    *,
    parameters: Mapping[str, Any] | None = None,
    name: str = "mechanics",
    warm_start: str = "latest",
    load_set_forces: Callable[[float], np.ndarray] | None = None,
    rho_initial: np.ndarray | None = None,
    derivative: str = "local",
) -> FMUParticipant:
    """Open the Mechanics FMU as a participant: input ``rho[i]``, output ``psi[i]``.

    Before every ``doStep(t, H)`` the scalar inputs ``load`` and ``load_angle``
    are set to ``load(t + H)`` (the same backward-Euler load as
    :class:`MechanicsParticipant`).

    Parameters
    ----------
    warm_start
        ``"latest"`` (default, as :class:`MechanicsParticipant`): sets the FMU
        parameter ``warm_start = 1``, so after each rollback by FMU state Newton
        starts from the latest solution and keeps the current factorization (the
        result differs within the Newton tolerance). ``"state"``: ``warm_start =
        0``, a restored step repeats bit for bit (the FMU's own default). A
        ``parameters["warm_start"]`` given explicitly wins.
    load_set_forces
        For an FMU built with a daily load set: ``(t) -> (k, 4)`` case forces, set
        before every ``doStep`` as the inputs ``case<i>.joint_force``, ``.joint_angle``,
        ``.abductor_force``, ``.abductor_angle`` at ``t + H`` (instead of ``load``).
    rho_initial
        (N,) nodal density for the initial equilibrium (the input ``rho[i]`` set
        before initialization; default: the FMU's start value, ``rho_ref``).
    derivative
        ``"local"`` (default): the FMU's directional derivative is its local diagonal
        approximation, read as the master's ``jacobian_hint``; ``"exact"``: sets the
        FMU parameter ``directional_derivative = 1`` and serves the exact derivative
        as ``jacobian_product`` (the master's ``initial_jacobian = "exact"``).
    """
    if derivative not in ("local", "exact"):
        raise ParticipantConfigError(
            f"mechanics_fmu: derivative={derivative!r} is not one of 'local', 'exact'"
        )
    if warm_start not in _MECHANICS_WARM_START:
        raise ParticipantConfigError(
            f"mechanics_fmu: warm_start={warm_start!r} is not one of "
            f"{', '.join(repr(k) for k in _MECHANICS_WARM_START)}"
        )
    p = dict(parameters or {})
    if "warm_start" not in p:
        md = host_description(str(path))
        if any(v.name == "warm_start" for v in md.modelVariables):
            p["warm_start"] = _MECHANICS_WARM_START[warm_start]
        elif warm_start != "state":
            raise ParticipantConfigError(
                f"mechanics_fmu: warm_start={warm_start!r} needs the FMU parameter "
                f"'warm_start', which {path} does not have (built by an older "
                "bone-cosim: rebuild it, or pass warm_start='state')"
            )
    if rho_initial is not None:
        p["rho"] = np.asarray(rho_initial, dtype=float)
    if derivative == "exact":
        md = host_description(str(path))
        if not any(v.name == "directional_derivative" for v in md.modelVariables):
            raise ParticipantConfigError(
                f"mechanics_fmu: derivative='exact' needs the FMU parameter "
                f"'directional_derivative', which {path} does not have (built by an older "
                "bone-cosim: rebuild it)"
            )
        p["directional_derivative"] = 1

    def step_inputs(t: float, H: float) -> dict[str, float]:
        if load_set_forces is not None:
            q = ("joint_force", "joint_angle", "abductor_force", "abductor_angle")
            forces = np.asarray(load_set_forces(t + H), dtype=float)
            return {
                f"case{i + 1}.{x}": float(forces[i, j])
                for i in range(forces.shape[0])
                for j, x in enumerate(q)
            }
        f, a = load(t + H)
        return {"load": float(f), "load_angle": float(a)}

    fmu = open_fmu_participant(
        path,
        inputs={"rho": "rho"},
        outputs={"psi": "psi"},
        parameters=p,
        bounds={"psi": (0.0, np.inf)},
        step_inputs=step_inputs,
        name=name,
        derivative=("psi", "rho"),
    )
    fmu.exact_derivative = derivative == "exact" and fmu.derivative is not None
    return fmu


def biology_fmu(
    path: str,
    *,
    parameters: Mapping[str, Any] | None = None,
    name: str = "biology",
    rho_initial: np.ndarray | None = None,
) -> FMUParticipant:
    """Open the Biology FMU as a participant: input ``psi[i]``, output ``rho[i]``.

    The density bounds of the accelerated field are the FMU's ``rho_min`` and
    ``rho_max`` (overridden by ``parameters`` when given there). ``rho_initial``
    (N,): the nodal density at the start time, through the FMU parameters
    ``rho_initial_field[i]`` and ``rho_initial_source = 1``.
    """
    md = host_description(str(path))
    p = dict(parameters or {})
    if rho_initial is not None:
        if not any(v.name == "rho_initial_source" for v in md.modelVariables):
            raise ParticipantConfigError(
                f"biology_fmu: {path} has no parameter 'rho_initial_source' for an initial "
                "nodal density (built by an older bone-cosim: rebuild it)"
            )
        p["rho_initial_field"] = np.asarray(rho_initial, dtype=float)
        p["rho_initial_source"] = 1
        parameters = p
    lo = float(p.get("rho_min", _start_value(md, "rho_min", 0.0)))
    hi = float(p.get("rho_max", _start_value(md, "rho_max", np.inf)))
    return open_fmu_participant(
        path,
        biology=True,
        inputs={"psi": "psi"},
        outputs={"rho": "rho"},
        parameters=parameters,
        bounds={"rho": (lo, hi)},
        name=name,
    )


class BiologyFMUParticipant(FMUParticipant):
    """The Biology FMU, with the local derivative hint of :class:`BiologyParticipant`.

    ``d rho / d psi`` of the FMU's last step comes from the FMU itself through
    ``fmi2GetDirectionalDerivative`` (exact and diagonal, see :mod:`fmus.biology_fmu`),
    and the density exponent ``n`` is the FMU's parameter of that name, read with
    ``fmi2GetReal``. An FMU without directional derivatives gives no hint (the master
    falls back to plain IQN-ILS).
    """

    def __init__(self, path: str, **kwargs: Any) -> None:
        super().__init__(path, derivative=("rho", "psi"), **kwargs)
        v = self._byname.get("n")
        self._n = float(self._get_scalars([v.valueReference])[0]) if v is not None else None

    def jacobian_hint(self) -> dict[str, Any] | None:
        """``{"drho_dpsi": (N,), "n": float}`` from the FMU (None without derivatives)."""
        hint = super().jacobian_hint()
        if hint is None:
            return None
        if self._n is not None:
            hint["n"] = self._n
        return hint


def open_fmu_participant(path: str, *, biology: bool = False, **kwargs: Any) -> FMUParticipant:
    """The participant for an FMU of either FMI version (``fmiVersion`` of its description).

    FMI 2.0: :class:`FMUParticipant` (:class:`BiologyFMUParticipant` with ``biology``);
    FMI 3.0: :class:`FMU3Participant` (:class:`Biology3Participant`), which exchange
    ``rho`` and ``psi`` as Float64 arrays (one value reference each).
    """
    version = str(host_description(str(path)).fmiVersion)
    if version.startswith("3"):
        cls: type[FMUParticipant] = Biology3Participant if biology else FMU3Participant
    elif version.startswith("2"):
        cls = BiologyFMUParticipant if biology else FMUParticipant
    else:
        raise ParticipantConfigError(
            f"{path}: FMI version {version} is not supported (FMI 2.0 or 3.0 co-simulation)"
        )
    return cls(path, **kwargs)


# ---------------------------------------------------------------------- FMI 3.0
# The FMU participant with the FMI 3.0 calls: a field (rho, psi) is one Float64 array
# variable, so an exchange is one fmi3GetFloat64 / fmi3SetFloat64 with one value reference
# and N values, and fmi3GetDirectionalDerivative takes one value reference per side with an
# N-element seed. Everything else (bounds, step inputs, states, the derivative hint) is the
# FMI 2.0 participant's. open_fmu_participant picks the class from the FMU's fmiVersion.


class ArrayField:
    """The value references of one exchanged field and its number of elements."""

    def __init__(self, vrs: list[int], size: int) -> None:
        self.vrs = np.asarray(vrs, dtype=np.uint32)
        self.size = int(size)
        self.shape = (self.size,)
        from fmpy.fmi3 import fmi3ValueReference

        self.c_vrs = (fmi3ValueReference * self.vrs.size)(*self.vrs.tolist())


def array_value_references(model_description: Any) -> dict[str, ArrayField]:
    """Base name -> :class:`ArrayField` of every 1-D Float64 array of an FMI 3.0 FMU.

    An array needs a fixed size (``<Dimension start="N"/>``); one with a size given by a
    structural parameter is refused with a message.
    """
    out = {}
    for v in model_description.modelVariables:
        dims = getattr(v, "dimensions", None) or []
        if v.type != "Float64" or not dims:
            continue
        if len(dims) != 1 or dims[0].start is None:
            raise ParticipantConfigError(
                f"FMU variable {v.name}: only 1-D arrays of a fixed size (Dimension start) "
                "can be exchanged"
            )
        out[v.name] = ArrayField([v.valueReference], int(dims[0].start))
    return out


class FMU3Participant(FMUParticipant):
    """An FMI 3.0 co-simulation FMU through fmpy (parameters as :class:`FMUParticipant`)."""

    _STATE_CALLS = ("getFMUState", "setFMUState", "freeFMUState")
    _SERIAL_CALLS = ("serializeFMUState", "deserializeFMUState")

    def _field_references(self) -> dict[str, Any]:
        return array_value_references(self.md)

    def _make_slave(self, cs: Any) -> Any:
        from fmpy.fmi3 import FMU3Slave

        return FMU3Slave(
            guid=self.md.guid,
            unzipDirectory=self._unzipdir,
            modelIdentifier=cs.modelIdentifier,
            instanceName=self.name,
        )

    def _initialize(self, t0: float, parameters: Mapping[str, Any]) -> None:
        # FMI 3.0: parameters are set in Instantiated mode too; the start time comes
        # with fmi3EnterInitializationMode
        self._set_parameters(parameters)
        self._call("enterInitializationMode", startTime=t0)
        self._call("exitInitializationMode")

    def _set_parameters(self, parameters: Mapping[str, Any]) -> None:
        fields = array_value_references(self.md)
        for key, value in parameters.items():
            if np.ndim(value) == 1:  # a Float64 array, all its elements
                field = self._lookup(fields, key)
                arr = np.asarray(value, dtype=float)
                if arr.shape != field.shape:
                    raise ParticipantConfigError(
                        f"FMU {self.name}: {key} has {field.size} elements, got {arr.size} values"
                    )
                self._set_reals(field, arr)
                continue
            if key not in self._byname:
                raise ParticipantConfigError(f"FMU {self.name}: no variable {key!r}")
            v = self._byname[key]
            vr = [v.valueReference]
            if v.type in ("Float64", "Float32"):
                self._call("setFloat64", vr, [float(value)])
            elif v.type in ("Int32", "Enumeration"):
                self._call("setInt32", vr, [int(value)])
            elif v.type == "Boolean":
                self._call("setBoolean", vr, [bool(value)])
            elif v.type == "String":
                self._call("setString", vr, [str(value)])
            else:
                raise ParticipantConfigError(
                    f"FMU {self.name}: variable {key!r} of type {v.type} cannot be set here"
                )

    def _get_scalars(self, vr: list[int]) -> list[float]:
        return self._call("getFloat64", vr)

    def _set_scalars(self, vr: list[int], values: list[float]) -> None:
        self._call("setFloat64", vr, values)

    def _get_reals(self, field: ArrayField) -> np.ndarray:
        """``fmi3GetFloat64`` of a field straight into a numpy buffer."""
        out = np.empty(field.size)
        ptr = out.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self._call(
            "fmi3GetFloat64", self.fmu.component, field.c_vrs, field.vrs.size, ptr, field.size
        )
        return out

    def _set_reals(self, field: ArrayField, values: np.ndarray) -> None:
        """``fmi3SetFloat64`` of a field from a numpy buffer."""
        a = np.ascontiguousarray(values, dtype=np.float64)
        ptr = a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))
        self._call("fmi3SetFloat64", self.fmu.component, field.c_vrs, field.vrs.size, ptr, a.size)

    def directional_derivative(
        self, unknown: ArrayField, known: ArrayField, seed: np.ndarray
    ) -> np.ndarray:
        """``fmi3GetDirectionalDerivative``: ``J seed`` for the fields given."""
        out = np.empty(unknown.size)
        dv = np.ascontiguousarray(seed, dtype=np.float64)
        dbl = ctypes.POINTER(ctypes.c_double)
        self._call(
            "fmi3GetDirectionalDerivative",
            self.fmu.component,
            unknown.c_vrs,
            unknown.vrs.size,
            known.c_vrs,
            known.vrs.size,
            dv.ctypes.data_as(dbl),
            dv.size,
            out.ctypes.data_as(dbl),
            out.size,
        )
        return out


class Biology3Participant(BiologyFMUParticipant, FMU3Participant):
    """Biology.fmu (FMI 3.0) with the derivative hint of :class:`BiologyFMUParticipant`."""
