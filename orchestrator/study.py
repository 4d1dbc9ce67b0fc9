"""Run a scenario: the growth study (example 2) or the activities study (example 1).

- ``growth``: per femur of ``scenario.variants``, the coupled density evolution through
  the master (:func:`orchestrator.coupling.run_coupled`), with the Mechanics and Biology
  FMUs (built into ``DIR/fmus/<femur>/``) or, with ``in_process=True``, the in-process
  participants.
- ``activities``: per femur and activity, the mechanics alone over the load cycle at the
  reference density (no growth), through the Mechanics FMU or in process.

Everything is written as the run goes (:mod:`orchestrator.results`, atomic writes): the
rows of each finished step, the VTU files at the output times, and after every step a
checkpoint ``DIR/state/<unit>.npz`` with the participants' serialized states (FMI
``fmi2SerializeFMUstate``, or the in-process state arrays). :func:`resume_study` continues
an interrupted run from the last checkpoint of each femur (or activity).

Same result after a resume: the participants are restored bit for bit and the master
restarts on the same time grid, so an interrupted and resumed run repeats the
uninterrupted one exactly when the coupling carries nothing from one step to the next
(IQN-ILS with ``reuse = 0``, constant relaxation, none). With IQN-ILS ``reuse > 0`` or
Aitken, the master's memory of past steps is not part of the checkpoint (the master has no
state hook yet), so the resumed run restarts it empty and agrees to the coupling tolerance.
"""

from __future__ import annotations

import io
import time as _time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .results import (
    COUPLING_COLUMNS,
    ZONE_COLUMNS,
    CsvTable,
    PvdSeries,
    atomic_write_bytes,
    atomic_write_json,
    atomic_write_text,
    software_versions,
    write_vtu,
)

__all__ = [
    "ProgressEvent",
    "StudyError",
    "resume_study",
    "run_study",
    "summarize",
]


class StudyError(ValueError):
    """A study cannot run or resume (bad output directory, failed step, ...)."""


class InjectedFailure(RuntimeError):
    """Raised by the test hook ``fail_after`` once that many steps are checkpointed."""


@dataclass(frozen=True, kw_only=True)
class ProgressEvent:
    """One finished step, for progress bars.

    Attributes
    ----------
    unit
        ``"hf"`` or ``"fp"`` (growth) or ``"hf/walking"`` ... (activities).
    step, n_steps
        Index of the finished step (1-based) and number of steps of the unit.
    t
        Time at the end of the step.
    iterations
        Coupling iterations of the step (1 in an activities study).
    residual
        Last coupling residual (scaled l2 norm; NaN in an activities study).
    done_before
        Steps of all units finished before this one started (for a global bar).
    total
        Steps of the whole study.
    """

    unit: str
    step: int
    n_steps: int
    t: float
    iterations: int
    residual: float
    done_before: int
    total: int


# --------------------------------------------------------------------------- the model
class _Femur:
    """One femur: mesh, in-process solver (coupling nodes, weights, post-processing)."""

    def __init__(self, scenario: Any, variant: str) -> None:
        from mechanics.geometry import load_geometry
        from mechanics.solver import MechanicsSolver

        self.variant = variant
        self.tmesh = load_geometry(scenario.geometry_for(variant))
        self.solver = MechanicsSolver(self.tmesh, scenario.mechanics)
        self.nodes = self.solver.coupling_nodes
        self.weights = {z: np.asarray(w) for z, w in sorted(self.solver.zone_node_weights.items())}
        self.zones = list(self.weights)
        self.params = scenario.biology

    def nodal_full(self, f: np.ndarray) -> np.ndarray:
        """Coupling-node field -> all vertices (NaN off bone)."""
        out = np.full(self.tmesh.mesh.p.shape[1], np.nan)
        out[self.nodes] = f
        return out

    def zone_mean(self, f: np.ndarray) -> dict[str, float]:
        return {z: float(w @ f / w.sum()) for z, w in self.weights.items()}

    def vertex_displacement(self, u: np.ndarray) -> np.ndarray:
        return np.asarray(u)[self.solver.basis.nodal_dofs].T  # (n_vertices, 2)


# --------------------------------------------------------------------------- participants
def _is_fmu(p: Any) -> bool:
    return hasattr(p, "fmu") and hasattr(p, "md")


def _state_bytes(p: Any) -> bytes:
    """Serialized state of a participant (FMI serialized FMU state, or the state arrays)."""
    if _is_fmu(p):
        s = p.fmu.getFMUstate()
        try:
            return bytes(p.fmu.serializeFMUstate(s))
        finally:
            p.fmu.freeFMUstate(s)
    st = p.save_state()
    buf = io.BytesIO()
    np.savez(buf, *[np.asarray(a) for a in st])
    return buf.getvalue()


def _restore_bytes(p: Any, data: bytes) -> None:
    if _is_fmu(p):
        s = p.fmu.deSerializeFMUstate(data)
        try:
            p.fmu.setFMUstate(s)
        finally:
            p.fmu.freeFMUstate(s)
        return
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = tuple(np.array(z[f"arr_{i}"]) for i in range(len(z.files)))
    p.restore_state(arrays)


def _u_from_state(data: bytes, n_dofs: int) -> np.ndarray | None:
    """The displacement stored in a Mechanics FMU state (None if it is not there)."""
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            u = np.array(z["u"], dtype=float) if "u" in z.files else None
    except (ValueError, OSError, KeyError):
        return None
    return u if u is not None and u.shape == (n_dofs,) else None


class _ZoneProbe:
    """Zone von Mises and strain of the mechanics participant's current solution."""

    def __init__(self, femur: _Femur, mech: Any) -> None:
        self.femur, self.mech = femur, mech
        if _is_fmu(mech):
            byname = {v.name: v.valueReference for v in mech.md.modelVariables}
            self._vr = {
                (z, q): byname[f"{z}.{q}"] for z in femur.zones for q in ("von_mises", "strain")
            }

    def __call__(self, rho: np.ndarray) -> tuple[dict, dict, dict | None]:
        """(zone von Mises, zone strain, solver outputs or None)."""
        if _is_fmu(self.mech):
            keys = list(self._vr)
            vals = self.mech.fmu.getReal([self._vr[k] for k in keys])
            d = dict(zip(keys, vals, strict=True))
            return (
                {z: float(d[z, "von_mises"]) for z in self.femur.zones},
                {z: float(d[z, "strain"]) for z in self.femur.zones},
                None,
            )
        out = self.femur.solver.outputs(self.mech.u, rho)
        return out["zone_von_mises"], out["zone_strain_eq"], out


def _participants(scenario: Any, femur: _Femur, load, fmu_dir: Path | None, mech_only: bool):
    from .participants import (
        BiologyParticipant,
        MechanicsParticipant,
        biology_fmu,
        mechanics_fmu,
    )

    rho0 = np.full(femur.solver.n_coupling, float(scenario.biology.rho_ref))
    if fmu_dir is None:
        mech = MechanicsParticipant(femur.solver, load, rho0)
        bio = None if mech_only else BiologyParticipant(scenario.biology, rho0)
    else:
        mech = mechanics_fmu(str(fmu_dir / "Mechanics.fmu"), load)
        bio = None if mech_only else biology_fmu(str(fmu_dir / "Biology.fmu"))
    return mech, bio, rho0


def _build_fmus(scenario: Any, femur: _Femur, fmu_dir: Path) -> None:
    from fmus.build import build_model_fmus

    from .scenario import scenario_to_toml

    if (fmu_dir / "Mechanics.fmu").is_file() and (fmu_dir / "Biology.fmu").is_file():
        return
    tmp = fmu_dir.with_name(fmu_dir.name + ".building")
    paths = build_model_fmus(
        femur.tmesh,
        scenario.mechanics,
        scenario.biology,
        tmp,
        scenario_toml=scenario_to_toml(scenario),
    )
    fmu_dir.mkdir(parents=True, exist_ok=True)
    for p in paths.values():  # os.replace: a file is there complete or not at all
        Path(p).replace(fmu_dir / Path(p).name)


# --------------------------------------------------------------------------- the run
class _Run:
    def __init__(
        self,
        scenario: Any,
        out: Path,
        *,
        in_process: bool,
        progress: Callable[[ProgressEvent], None] | None,
        resumed: bool,
        fail_after: int | None,
    ) -> None:
        self.sc, self.out = scenario, out
        self.in_process = in_process
        self.progress = progress
        self.fail_after = fail_after
        self.n_checkpoints = 0
        self.state_dir = out / "state"
        self.state_dir.mkdir(parents=True, exist_ok=True)
        (out / "vtu").mkdir(exist_ok=True)
        if resumed:
            self.zones = CsvTable.resume(out / "zones.csv", ZONE_COLUMNS)
            self.coupling = CsvTable.resume(out / "coupling.csv", COUPLING_COLUMNS)
        else:
            self.zones = CsvTable(out / "zones.csv", ZONE_COLUMNS)
            self.coupling = CsvTable(out / "coupling.csv", COUPLING_COLUMNS)
        self.extra: dict[str, dict] = {}  # unit -> field metrics for the summary
        self.t_start = _time.perf_counter()
        self.elapsed_before = 0.0
        self.grid = scenario.time.grid()
        self.n_steps = scenario.time.n_steps
        self.units = self._units()
        self.done_steps = 0

    def _units(self) -> list[tuple[str, str | None]]:
        if self.sc.study == "growth":
            return [(v, None) for v in self.sc.variants]
        return [(v, a) for v in self.sc.variants for a in self.sc.activities]

    @staticmethod
    def unit_name(variant: str, activity: str | None) -> str:
        return variant if activity is None else f"{variant}_{activity}"

    # checkpoints ---------------------------------------------------------------------------
    def ckpt_path(self, unit: str) -> Path:
        return self.state_dir / f"{unit}.npz"

    def load_ckpt(self, unit: str) -> dict | None:
        p = self.ckpt_path(unit)
        if not p.is_file():
            return None
        with np.load(p, allow_pickle=False) as z:
            d = {k: z[k] for k in z.files}
        return {
            "step": int(d["step"]),
            "t": float(d["t"]),
            "done": bool(d["done"]),
            "rho": d["rho"],
            "psi": d["psi"],
            "mech": d["mech"].tobytes(),
            "bio": d["bio"].tobytes(),
            "u_post": d["u_post"],
            "elapsed": float(d["elapsed"]),
            "extra": str(d["extra"]),
        }

    def save_ckpt(self, unit, step, t, done, rho, psi, mech, bio, u_post) -> None:
        import json

        buf = io.BytesIO()
        np.savez(
            buf,
            step=np.int64(step),
            t=np.float64(t),
            done=np.bool_(done),
            rho=np.asarray(rho, dtype=float),
            psi=np.asarray(psi, dtype=float),
            mech=np.frombuffer(_state_bytes(mech), dtype=np.uint8),
            bio=np.frombuffer(_state_bytes(bio) if bio is not None else b"", dtype=np.uint8),
            u_post=np.zeros(0) if u_post is None else np.asarray(u_post, dtype=float),
            elapsed=np.float64(self.elapsed()),
            extra=np.str_(json.dumps(self.extra.get(unit, {}))),
        )
        atomic_write_bytes(self.ckpt_path(unit), buf.getvalue())
        self.n_checkpoints += 1

    def elapsed(self) -> float:
        return self.elapsed_before + _time.perf_counter() - self.t_start

    def maybe_fail(self) -> None:
        if self.fail_after is not None and self.n_checkpoints > self.fail_after:
            raise InjectedFailure(f"injected failure after {self.fail_after} checkpoints")

    # writing -----------------------------------------------------------------------------
    def flush(self) -> None:
        self.zones.flush()
        self.coupling.flush()
        atomic_write_json(self.out / "summary.json", self.summary(complete=False))

    def summary(self, complete: bool) -> dict:
        from .scenario import scenario_to_dict

        s = summarize(self.zones.rows, self.coupling.rows, self.sc.study)
        for unit, extra in self.extra.items():
            s["units"].setdefault(unit, {}).update(extra)
        s.update(
            status="complete" if complete else "running",
            scenario_name=self.sc.name,
            study=self.sc.study,
            fmu=not self.in_process,
            run_time_s=self.elapsed(),
            versions=software_versions(),
            scenario=scenario_to_dict(self.sc),
        )
        return s

    def zone_rows(self, femur, activity, step, t, load, rho, psi, vm, strain) -> list[dict]:
        import biology

        zr = femur.zone_mean(rho)
        zp = femur.zone_mean(psi)
        zs = femur.zone_mean(biology.stimulus(rho, np.maximum(psi, 0.0), femur.params))
        return [
            {
                "femur": femur.variant,
                "activity": activity or "growth",
                "step": step,
                "t": float(t),
                "load_N": float(load),
                "zone": z,
                "rho": zr[z],
                "psi": zp[z],
                "stimulus": zs[z],
                "von_mises": vm[z],
                "strain": strain[z],
            }
            for z in femur.zones
        ]

    def write_fields(self, femur, unit, t, rho, psi, u, outputs) -> None:
        import biology

        mesh = femur.tmesh.mesh
        stim = biology.stimulus(rho, np.maximum(psi, 0.0), femur.params)
        region = np.full(mesh.t.shape[1], -1.0)
        for i, (_, el) in enumerate(sorted(femur.tmesh.regions.items())):
            region[np.asarray(el, dtype=np.int64)] = i
        name = f"{unit}_t{t:08.4f}.vtu".replace(".", "p", 1)
        path = self.out / "vtu" / name
        write_vtu(
            path,
            mesh.p.T,
            mesh.t.T,
            point_data={
                "density": femur.nodal_full(rho),
                "psi": femur.nodal_full(psi),
                "stimulus": femur.nodal_full(stim),
                "displacement": femur.vertex_displacement(u),
                "von_mises": outputs["von_mises_nodal"],
                "strain": outputs["strain_eq_nodal"],
            },
            cell_data={
                "von_mises": outputs["von_mises"],
                "strain": outputs["strain_eq"],
                "region": region,
            },
        )
        PvdSeries(self.out / f"{unit}.pvd").add(t, path)

    def emit(self, unit, step, t, iterations, residual) -> None:
        self.done_steps += 1
        if self.progress is not None:
            self.progress(
                ProgressEvent(
                    unit=unit,
                    step=step,
                    n_steps=self.n_steps,
                    t=float(t),
                    iterations=int(iterations),
                    residual=float(residual),
                    done_before=self.done_steps,
                    total=self.n_steps * len(self.units),
                )
            )

    # units -------------------------------------------------------------------------------
    def run(self) -> dict:
        femurs: dict[str, _Femur] = {}
        for variant, activity in self.units:
            unit = self.unit_name(variant, activity)
            ck = self.load_ckpt(unit)
            if ck is not None:
                import json

                self.extra[unit] = json.loads(ck["extra"])
                self.elapsed_before = max(self.elapsed_before, ck["elapsed"])
            if ck is not None and ck["done"]:
                self.done_steps += self.n_steps
                continue
            self._drop_rows(variant, activity, ck["step"] if ck else -1)
            if variant not in femurs:
                femurs = {variant: _Femur(self.sc, variant)}
            femur = femurs[variant]
            fmu_dir = None
            if not self.in_process:
                fmu_dir = self.out / "fmus" / variant
                _build_fmus(self.sc, femur, fmu_dir)
            from .participants import CouplingError

            try:
                if activity is None:
                    self._growth(femur, unit, fmu_dir, ck)
                else:
                    self._activity(femur, activity, unit, fmu_dir, ck)
            except CouplingError as exc:
                raise StudyError(
                    f"{unit}: {exc}; every finished step is kept in {self.out} (change the "
                    "coupling settings and start a new run)"
                ) from exc
        self.flush()
        s = self.summary(complete=True)
        atomic_write_json(self.out / "summary.json", s)
        return s

    def _drop_rows(self, variant: str, activity: str | None, last_step: int) -> None:
        act = activity or "growth"

        def stale(r: dict) -> bool:
            return r["femur"] == variant and r["activity"] == act and int(r["step"]) > last_step

        self.zones.drop(stale)
        self.coupling.drop(stale)

    def _load_fn(self, activity: str | None):
        from mechanics.activities import load_at

        cfg = self.sc.loads_for(activity)

        def load(t: float) -> tuple[float, float]:
            f, a = load_at(t, cfg)
            return float(f), float(a)

        return load

    def _post(self, femur, mech, rho, load, t, u_prev):
        """Displacement and solver outputs at time t.

        The Mechanics FMU has no displacement output: its displacement is read from its
        serialized FMU state (``.npz`` with the slave's ``u``, see :mod:`fmus.base`), or,
        if that fails, solved again in process from the last known displacement.
        """
        if _is_fmu(mech):
            u = _u_from_state(_state_bytes(mech), femur.solver.n_dofs)
            if u is None:
                f, a = load(t)
                sol = femur.solver.solve(rho, f, angle_deg=a, u0=u_prev)
                u = np.asarray(sol.u)
        else:
            u = mech.u
        return u, femur.solver.outputs(u, rho)

    def _growth(self, femur: _Femur, unit: str, fmu_dir: Path | None, ck: dict | None) -> None:
        from .coupling import TimeConfig, run_coupled

        sc = self.sc
        load = self._load_fn(None)
        mech, bio, rho0 = _participants(sc, femur, load, fmu_dir, mech_only=False)
        probe = _ZoneProbe(femur, mech)
        outs = list(sc.time.output_times) or [sc.time.t_end]
        try:
            if ck is None:
                step0 = 0
                rho = np.asarray(bio.get_outputs()["rho"], dtype=float)
                psi = np.asarray(mech.get_outputs()["psi"], dtype=float)
                vm, st, _ = probe(rho)
                self.zones.append(
                    self.zone_rows(
                        femur, None, 0, self.grid[0], load(self.grid[0])[0], rho, psi, vm, st
                    )
                )
                u_post = None
                self.save_ckpt(unit, 0, self.grid[0], False, rho, psi, mech, bio, None)
                self.flush()
            else:
                step0 = ck["step"]
                _restore_bytes(mech, ck["mech"])
                _restore_bytes(bio, ck["bio"])
                rho, psi = ck["rho"], ck["psi"]
                u_post = ck["u_post"] if ck["u_post"].size else None
            self.done_steps += step0
            if step0 >= self.n_steps:
                self.save_ckpt(unit, step0, self.grid[-1], True, rho, psi, mech, bio, u_post)
                return
            t0 = float(self.grid[step0])
            tc = TimeConfig(
                t_start=t0,
                t_end=sc.time.t_end,
                dt=sc.time.dt,
                output_times=tuple(x for x in sc.time.output_times if x > t0 + 1e-12),
            )
            state = {"step": step0, "u_post": u_post}
            dt = sc.time.dt

            def on_step(rec) -> None:
                t_end = rec.t + rec.H
                k = int(round((t_end - sc.time.t_start) / dt))
                on_grid = abs(t_end - self.grid[min(k, self.n_steps)]) <= 1e-9 * max(1.0, dt)
                ms = {m.split(":")[0]: v[-1] for m, v in rec.measures.items() if v}
                self.coupling.append(
                    [
                        {
                            "femur": femur.variant,
                            "activity": "growth",
                            "step": k if on_grid else state["step"] + 1,
                            "t": float(self.grid[k]) if on_grid else t_end,
                            "H": rec.H,
                            "iterations": rec.iterations,
                            "status": rec.status,
                            "retries": rec.retries,
                            "residual_first": rec.residual_norms[0],
                            "residual_last": rec.residual_norms[-1],
                            "rho_measure": ms.get("rho", float("nan")),
                            "psi_measure": ms.get("psi", float("nan")),
                            "time_mechanics_s": rec.time_in.get(mech.name, 0.0),
                            "time_biology_s": rec.time_in.get(bio.name, 0.0),
                            "residual_norms": " ".join(f"{x:.6e}" for x in rec.residual_norms),
                        }
                    ]
                )
                if not on_grid:
                    return
                t = float(self.grid[k])
                rho = np.asarray(bio.get_outputs()["rho"], dtype=float)
                psi = np.asarray(mech.get_outputs()["psi"], dtype=float)
                vm, st, outputs = probe(rho)
                self.zones.append(self.zone_rows(femur, None, k, t, load(t)[0], rho, psi, vm, st))
                if any(abs(t - x) <= 1e-9 * max(1.0, abs(t)) for x in outs):
                    u, outputs = self._post(femur, mech, rho, load, t, state["u_post"])
                    if _is_fmu(mech):
                        state["u_post"] = u
                    self.write_fields(femur, unit, t, rho, psi, u, outputs)
                    if k == self.n_steps:
                        self.extra[unit] = _density_profile(femur, rho)
                state["step"] = k
                self.flush()
                self.save_ckpt(unit, k, t, k == self.n_steps, rho, psi, mech, bio, state["u_post"])
                self.emit(femur.variant, k, t, rec.iterations, rec.residual_norms[-1])
                self.maybe_fail()

            run_coupled(
                mech,
                bio,
                tc,
                sc.coupling,
                rho0=rho,
                psi0=psi,
                rho_ref=float(sc.biology.rho_ref),
                progress=on_step,
            )
        finally:
            mech.terminate()
            bio.terminate()

    def _activity(
        self, femur: _Femur, activity: str, unit: str, fmu_dir: Path | None, ck: dict | None
    ) -> None:
        from .participants import StepDiscarded

        sc = self.sc
        load = self._load_fn(activity)
        mech, _, rho = _participants(sc, femur, load, fmu_dir, mech_only=True)
        probe = _ZoneProbe(femur, mech)
        forces = np.array([load(t)[0] for t in self.grid])
        k_peak = int(np.argmax(forces))
        outs = set(int(round((x - sc.time.t_start) / sc.time.dt)) for x in sc.time.output_times)
        outs.add(k_peak)
        extra = self.extra.setdefault(unit, {})
        extra.update(peak_load_N=float(forces[k_peak]), peak_load_t=float(self.grid[k_peak]))
        try:
            if ck is None:
                step0 = 0
                psi = np.asarray(mech.get_outputs()["psi"], dtype=float)
                vm, st, _ = probe(rho)
                self.zones.append(
                    self.zone_rows(femur, activity, 0, self.grid[0], forces[0], rho, psi, vm, st)
                )
                self.save_ckpt(unit, 0, self.grid[0], False, rho, psi, mech, None, None)
                self.flush()
            else:
                step0 = ck["step"]
                _restore_bytes(mech, ck["mech"])
            self.done_steps += step0
            u_post = None
            for k in range(step0 + 1, self.n_steps + 1):
                t_prev, t = float(self.grid[k - 1]), float(self.grid[k])
                t0 = _time.perf_counter()
                mech.set_inputs({"rho": rho})
                try:
                    mech.do_step(t_prev, t - t_prev)
                except StepDiscarded as exc:
                    raise StudyError(f"{unit}: mechanics failed at t={t:g}: {exc}") from exc
                dt_mech = _time.perf_counter() - t0
                psi = np.asarray(mech.get_outputs()["psi"], dtype=float)
                vm, st, outputs = probe(rho)
                self.zones.append(
                    self.zone_rows(femur, activity, k, t, forces[k], rho, psi, vm, st)
                )
                self.coupling.append(
                    [
                        {
                            "femur": femur.variant,
                            "activity": activity,
                            "step": k,
                            "t": t,
                            "H": t - t_prev,
                            "iterations": 1,
                            "status": "mechanics_only",
                            "retries": 0,
                            "time_mechanics_s": dt_mech,
                            "time_biology_s": 0.0,
                        }
                    ]
                )
                if k in outs:
                    u, outputs = self._post(femur, mech, rho, load, t, u_post)
                    u_post = u
                    self.write_fields(femur, unit, t, rho, psi, u, outputs)
                    if k == k_peak:
                        extra.update(_stress_metrics(femur, outputs))
                self.flush()
                self.save_ckpt(unit, k, t, k == self.n_steps, rho, psi, mech, None, None)
                self.emit(unit.replace("_", "/", 1), k, t, 1, float("nan"))
                self.maybe_fail()
        finally:
            mech.terminate()


# --------------------------------------------------------------------------- metrics
def _stress_metrics(femur: _Femur, outputs: dict) -> dict:
    """Largest element von Mises stress in bone and in the implant (at the walking peak)."""
    vm = np.asarray(outputs["von_mises"])
    out: dict[str, Any] = {}
    bone = [r for r in femur.tmesh.regions if r in ("cortical", "spongy", "bone")]
    for r in bone + [r for r in femur.tmesh.regions if r in ("stem", "head")]:
        el = np.asarray(femur.tmesh.regions[r], dtype=np.int64)
        if el.size:
            out[f"peak_von_mises_{r}"] = float(vm[el].max())
    return {"at_peak": out}


def _density_profile(femur: _Femur, rho: np.ndarray) -> dict:
    """Density across the shaft at the height of the medial diaphysis zone (zone 1 or 2).

    Returns the largest density on the medial and lateral halves of the bone section
    (the cortical walls) and the smallest in the middle third of the section (the canal),
    from the P1 interpolant of the nodal density sampled along the horizontal line.
    """
    import matplotlib.tri as mtri

    zone = next((z for z in ("zone1", "zone2") if z in femur.tmesh.zones), None)
    if zone is None:
        return {}
    mesh = femur.tmesh.mesh
    zel = np.asarray(femur.tmesh.zones[zone], dtype=np.int64)
    y = float(mesh.p[1, mesh.t[:, zel]].mean())
    bone = femur.solver.bone_elements
    tri = mtri.Triangulation(mesh.p[0], mesh.p[1], mesh.t[:, bone].T)
    full = np.nan_to_num(femur.nodal_full(rho), nan=0.0)
    interp = mtri.LinearTriInterpolator(tri, full)
    xs = np.linspace(mesh.p[0].min(), mesh.p[0].max(), 2001)
    vals = np.ma.filled(interp(xs, np.full_like(xs, y)), np.nan)
    ok = np.isfinite(vals)
    if ok.sum() < 10:
        return {}
    x_in = xs[ok]
    # outer contour of the bone section at this height (the FP stem leaves a gap)
    x0, x1 = float(x_in.min()), float(x_in.max())
    w = x1 - x0
    med = ok & (xs < x0 + w / 3)
    lat = ok & (xs > x1 - w / 3)
    mid = ok & (xs >= x0 + w / 3) & (xs <= x1 - w / 3)
    prof = {
        "height_mm": y,
        "medial_wall_max_rho": float(np.nanmax(vals[med])) if med.any() else float("nan"),
        "lateral_wall_max_rho": float(np.nanmax(vals[lat])) if lat.any() else float("nan"),
        "canal_min_rho": float(np.nanmin(vals[mid])) if mid.any() else float("nan"),
        "canal_mean_rho": float(np.nanmean(vals[mid])) if mid.any() else float("nan"),
    }
    return {"shaft_profile": prof, "max_rho": float(np.max(rho)), "min_rho": float(np.min(rho))}


def summarize(zone_rows: list[dict], coupling_rows: list[dict], study: str) -> dict:
    """Summary of zones.csv and coupling.csv rows: per unit and zone, final and peak values.

    Growth: ``units[femur]["zones"][zone]`` has ``final_rho``, ``peak_rho``, ``peak_rho_t``,
    ``final_stimulus``, ``final_strain``, ``final_von_mises``. Activities:
    ``units["<femur>_<activity>"]["zones"][zone]`` has ``peak_von_mises``,
    ``peak_von_mises_t``, ``peak_strain``. Iterations per unit from coupling.csv.
    """
    units: dict[str, dict] = {}
    by: dict[tuple[str, str], dict[str, list[dict]]] = {}
    for r in zone_rows:
        unit = r["femur"] if r["activity"] == "growth" else f"{r['femur']}_{r['activity']}"
        by.setdefault((unit, r["femur"]), {}).setdefault(r["zone"], []).append(r)
    for (unit, femur), zones in by.items():
        u = units.setdefault(unit, {"femur": femur, "zones": {}})
        for z, rows in zones.items():
            rows = sorted(rows, key=lambda r: int(r["step"]))
            last = rows[-1]
            if study == "growth":
                ip = int(np.argmax([r["rho"] for r in rows]))
                u["zones"][z] = {
                    "final_t": last["t"],
                    "final_rho": last["rho"],
                    "peak_rho": rows[ip]["rho"],
                    "peak_rho_t": rows[ip]["t"],
                    "final_stimulus": last["stimulus"],
                    "final_strain": last["strain"],
                    "final_von_mises": last["von_mises"],
                    "peak_von_mises": max(r["von_mises"] for r in rows),
                }
            else:
                ip = int(np.argmax([r["von_mises"] for r in rows]))
                u["zones"][z] = {
                    "peak_von_mises": rows[ip]["von_mises"],
                    "peak_von_mises_t": rows[ip]["t"],
                    "peak_strain": max(r["strain"] for r in rows),
                }
        u["steps"] = len(next(iter(zones.values()))) - 1
    for r in coupling_rows:
        unit = r["femur"] if r["activity"] == "growth" else f"{r['femur']}_{r['activity']}"
        u = units.setdefault(unit, {"femur": r["femur"], "zones": {}})
        it = u.setdefault("iterations", {"total": 0, "max": 0, "steps": 0})
        it["total"] += int(r["iterations"])
        it["max"] = max(it["max"], int(r["iterations"]))
        it["steps"] += 1
    for u in units.values():
        it = u.get("iterations")
        if it and it["steps"]:
            it["mean"] = it["total"] / it["steps"]
    return {"units": units}


# --------------------------------------------------------------------------- entry points
def _check_out(out: Path, resume: bool) -> None:
    if resume:
        if not (out / "scenario.toml").is_file() or not (out / "state").is_dir():
            raise StudyError(
                f"--resume {out}: not the output directory of a run (no scenario.toml and state/)"
            )
    elif (out / "state").is_dir() and any((out / "state").iterdir()):
        raise StudyError(
            f"output directory {out} holds a previous run; use --resume {out} to continue it, "
            "or choose another --out"
        )


def run_study(
    scenario: Any,
    out_dir: str | Path,
    *,
    in_process: bool = False,
    progress: Callable[[ProgressEvent], None] | None = None,
    fail_after: int | None = None,
) -> dict:
    """Run a scenario and write its outputs into ``out_dir``.

    Parameters
    ----------
    scenario
        :class:`orchestrator.scenario.Scenario`.
    out_dir
        Output directory (created; must not hold another run's checkpoints).
    in_process
        Use the in-process participants instead of the FMUs.
    progress
        Called with a :class:`ProgressEvent` after every step.
    fail_after
        Test hook: raise :class:`InjectedFailure` after that many checkpoints.

    Returns
    -------
    dict
        The summary (also written to ``summary.json``).
    """
    from .scenario import scenario_to_toml

    out = Path(out_dir)
    _check_out(out, resume=False)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "scenario.toml", scenario_to_toml(scenario))
    atomic_write_json(out / "run.json", {"in_process": bool(in_process)})
    run = _Run(
        scenario,
        out,
        in_process=in_process,
        progress=progress,
        resumed=False,
        fail_after=fail_after,
    )
    return run.run()


def resume_study(
    out_dir: str | Path,
    *,
    progress: Callable[[ProgressEvent], None] | None = None,
    fail_after: int | None = None,
) -> dict:
    """Continue an interrupted run from its checkpoints (same scenario, same participants).

    Returns
    -------
    dict
        The summary of the whole run.
    """
    import json

    from .scenario import load_scenario

    out = Path(out_dir)
    _check_out(out, resume=True)
    scenario = load_scenario(out / "scenario.toml")
    opts = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
    run = _Run(
        scenario,
        out,
        in_process=bool(opts.get("in_process", False)),
        progress=progress,
        resumed=True,
        fail_after=fail_after,
    )
    return run.run()


def load_run_scenario(out_dir: str | Path) -> Any:
    """The scenario of an output directory."""
    from .scenario import load_scenario

    return load_scenario(Path(out_dir) / "scenario.toml")
