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

Parallel units (``jobs > 1``, the default when there are several units and cores): the
units (femurs, or femur x activity) run in worker processes (``multiprocessing``, start
method "spawn", one BLAS/OpenMP thread each), one unit at a time per worker, handed out by
the parent. The parent alone owns ``zones.csv``, ``coupling.csv`` and ``summary.json``: a
worker sends the rows of each finished step, the parent appends them, rewrites the files
(atomically, rows in the sequential run's order: by unit, then step) and only then
acknowledges, after which the worker writes that step's checkpoint. A checkpoint is thus
never ahead of the rows (a row ahead of its checkpoint is dropped and redone on resume).
The VTU files and ``.pvd`` series are per unit and written by the worker running it; the
FMUs of a femur are built by the first worker that runs one of its units, the other units
of that femur wait for them. A worker blocked on an acknowledgement exits when the parent
is gone (broken pipe), and a watchdog thread ends it within a second if the parent dies
(SIGKILL) while it computes.

Same result after a resume: the participants are restored bit for bit from their
serialized states, and the checkpoint also holds the coupling master's memory of past
steps (``StepRecord.master_state``: IQN-ILS columns kept for ``reuse > 0``, the Aitken
factor, the extrapolation history), which the resumed master starts from. The resumed run
therefore repeats the uninterrupted one, up to round-off in the time grid (the resumed grid
is ``t_k + j dt`` instead of ``(k + j) dt``).
"""

from __future__ import annotations

import io
import os
import signal
import sys
import threading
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


def _check_jobs(jobs: Any) -> int | None:
    """``jobs`` as given (None: choose), or a StudyError naming ``--jobs``."""
    if jobs is None:
        return None
    if isinstance(jobs, bool) or not isinstance(jobs, int | np.integer) or jobs < 1:
        raise StudyError(
            f"--jobs (jobs): the number of worker processes must be a whole number >= 1, "
            f"got {jobs!r}"
        )
    return int(jobs)


def _n_workers(jobs: int | None, n_pending: int) -> int:
    """Worker processes for ``n_pending`` units (default: one per core, at most one a unit)."""
    if jobs is None:
        jobs = os.cpu_count() or 1
    return max(0, min(jobs, n_pending))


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
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)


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
        jobs: int | None = 1,
        fail_unit: tuple[str, int] | None = None,
        tables: bool = True,
    ) -> None:
        self.sc, self.out = scenario, out
        self.in_process = in_process
        self.progress = progress
        self.fail_after = fail_after
        self.fail_unit = fail_unit
        self.jobs = jobs
        self.n_checkpoints = 0
        self.state_dir = out / "state"
        self.state_dir.mkdir(parents=True, exist_ok=True)
        (out / "vtu").mkdir(exist_ok=True)
        if not tables:  # a worker: the parent owns the tables
            pass
        elif resumed:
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
        #: (femur, activity column) -> position of the unit (the order of the rows)
        self.unit_pos = {(v, a or "growth"): i for i, (v, a) in enumerate(self.units)}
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
            "master": {k[len("master:") :]: v for k, v in d.items() if k.startswith("master:")},
        }

    def ckpt_meta(self, unit: str) -> dict | None:
        """Step, done flag, extra metrics and run time of a checkpoint (not the states)."""
        p = self.ckpt_path(unit)
        if not p.is_file():
            return None
        with np.load(p, allow_pickle=False) as z:
            return {
                "step": int(z["step"]),
                "done": bool(z["done"]),
                "elapsed": float(z["elapsed"]),
                "extra": str(z["extra"]),
            }

    def take_ckpt_meta(self, unit: str, meta: dict | None) -> bool:
        """Take a checkpoint's extra metrics and run time; True if its unit is done."""
        import json

        if meta is None:
            return False
        self.extra[unit] = json.loads(meta["extra"])
        self.elapsed_before = max(self.elapsed_before, meta["elapsed"])
        if meta["done"]:
            self.done_steps += self.n_steps
            return True
        return False

    def save_ckpt(self, unit, step, t, done, rho, psi, mech, bio, u_post, master=None) -> None:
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
            # the coupling master's memory of past steps (IQN-ILS reuse columns, ...)
            **{f"master:{k}": np.asarray(v) for k, v in (master or {}).items()},
        )
        atomic_write_bytes(self.ckpt_path(unit), buf.getvalue())
        self.n_checkpoints += 1

    def elapsed(self) -> float:
        return self.elapsed_before + _time.perf_counter() - self.t_start

    def maybe_fail(self) -> None:
        if self.fail_after is not None and self.n_checkpoints > self.fail_after:
            raise InjectedFailure(f"injected failure after {self.fail_after} checkpoints")

    def maybe_fail_unit(self, unit: str, step: int) -> None:
        """Test hook ``fail_unit``: a coupling failure in that unit after that step."""
        if self.fail_unit is not None and unit == self.fail_unit[0] and step >= self.fail_unit[1]:
            from .participants import CouplingError

            raise CouplingError(f"injected coupling failure after step {step}")

    def coupling_failed(self, unit: str, exc: BaseException) -> StudyError:
        return StudyError(
            f"{unit}: {exc}; every finished step is kept in {self.out} (change the "
            "coupling settings and start a new run)"
        )

    # writing -----------------------------------------------------------------------------
    def sort_rows(self) -> None:
        """Rows in the sequential run's order: by unit (stable: steps stay in order)."""
        n = len(self.unit_pos)
        for table in (self.zones, self.coupling):
            table.rows.sort(key=lambda r: self.unit_pos.get((r["femur"], r["activity"]), n))

    def flush(self) -> None:
        self.sort_rows()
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
        pending = []
        for variant, activity in self.units:
            meta = self.ckpt_meta(self.unit_name(variant, activity))
            if meta is None or not meta["done"]:
                pending.append((variant, activity))
        n_workers = _n_workers(self.jobs, len(pending))
        if n_workers > 1:
            return _Parallel(self, pending, n_workers).run()
        femurs: dict[str, _Femur] = {}
        for variant, activity in self.units:
            unit = self.unit_name(variant, activity)
            ck = self.load_ckpt(unit)
            if self.take_ckpt_meta(unit, ck):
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
                raise self.coupling_failed(unit, exc) from exc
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
                self.flush()  # rows first: a checkpoint is never ahead of the rows
                self.save_ckpt(unit, 0, self.grid[0], False, rho, psi, mech, bio, None)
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
            state = {"step": step0, "u_post": u_post, "cost": _counters(mech)}
            dt = sc.time.dt

            def on_step(rec) -> None:
                t_end = rec.t + rec.H
                k = int(round((t_end - sc.time.t_start) / dt))
                on_grid = abs(t_end - self.grid[min(k, self.n_steps)]) <= 1e-9 * max(1.0, dt)
                ms = {m.split(":")[0]: v[-1] for m, v in rec.measures.items() if v}
                cost = _counters(mech)
                d_fact = [a - b for a, b in zip(cost, state["cost"], strict=True)]
                state["cost"] = cost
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
                            "time_step_s": rec.wall_time,
                            "factorizations": d_fact[0],
                            "time_factorization_s": d_fact[1],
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
                self.save_ckpt(
                    unit,
                    k,
                    t,
                    k == self.n_steps,
                    rho,
                    psi,
                    mech,
                    bio,
                    state["u_post"],
                    master=rec.master_state,
                )
                self.emit(femur.variant, k, t, rec.iterations, rec.residual_norms[-1])
                self.maybe_fail()
                self.maybe_fail_unit(unit, k)

            run_coupled(
                mech,
                bio,
                tc,
                sc.coupling,
                rho0=rho,
                psi0=psi,
                rho_ref=float(sc.biology.rho_ref),
                progress=on_step,
                master_state=ck["master"] if ck is not None else None,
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
                self.flush()  # rows first: a checkpoint is never ahead of the rows
                self.save_ckpt(unit, 0, self.grid[0], False, rho, psi, mech, None, None)
            else:
                step0 = ck["step"]
                _restore_bytes(mech, ck["mech"])
            self.done_steps += step0
            u_post = None
            for k in range(step0 + 1, self.n_steps + 1):
                t_prev, t = float(self.grid[k - 1]), float(self.grid[k])
                t0 = _time.perf_counter()
                cost0 = _counters(mech)
                mech.set_inputs({"rho": rho})
                try:
                    mech.do_step(t_prev, t - t_prev)
                except StepDiscarded as exc:
                    raise StudyError(f"{unit}: mechanics failed at t={t:g}: {exc}") from exc
                dt_mech = _time.perf_counter() - t0
                d_fact = [a - b for a, b in zip(_counters(mech), cost0, strict=True)]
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
                            "time_step_s": dt_mech,
                            "factorizations": d_fact[0],
                            "time_factorization_s": d_fact[1],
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
                self.maybe_fail_unit(unit, k)
        finally:
            mech.terminate()


# --------------------------------------------------------------------------- parallel units
#: Thread pools of the numerical libraries, one thread in each worker (set before numpy
#: is imported there: the spawned worker inherits the environment of its start).
_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def _host_sys_path() -> list[str]:
    """``sys.path`` without the ``resources/`` folders of FMUs loaded in this process.

    A pythonfmu slave runs in the host's interpreter and puts its FMU's ``resources/``
    first on ``sys.path``; the host's own packages are pinned in ``sys.modules``
    (``orchestrator.participants._pin_host_packages``), but a spawned process starts with
    the path alone.
    """
    return [
        p
        for p in sys.path
        if not (Path(p).name == "resources" and (Path(p).parent / "modelDescription.xml").is_file())
    ]


class _Stop(BaseException):
    """A worker is told to stop (not an Exception: no step or retry logic catches it)."""


_STOPPING = False


def _on_sigterm(signum, frame) -> None:  # pragma: no cover - runs in the worker
    global _STOPPING
    if not _STOPPING:
        _STOPPING = True
        raise _Stop()


def _watch_parent(parent_pid: int) -> None:  # pragma: no cover - runs in the worker
    """End the worker process when its parent is gone (killed): nobody would take its rows."""
    while True:
        _time.sleep(0.5)
        if os.getppid() != parent_pid:
            os._exit(3)


class _RemoteTraceback(Exception):
    """The traceback of an exception raised in a worker process (as its ``__cause__``)."""

    def __str__(self) -> str:
        return "\n" + str(self.args[0]) if self.args else ""


def _send(conn, msg) -> None:
    """Send to the parent; a closed pipe (the parent is gone) stops the worker."""
    try:
        conn.send(msg)
    except (OSError, EOFError) as exc:
        raise _Stop() from exc


def _recv(conn) -> tuple:
    try:
        return conn.recv()
    except (OSError, EOFError) as exc:
        raise _Stop() from exc


class _Outbox:
    """The rows a worker has produced since its last flush."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def append(self, rows) -> None:
        self.rows.extend(dict(r) for r in rows)

    def take(self) -> list[dict]:
        rows, self.rows = self.rows, []
        return rows


class _WorkerRun(_Run):
    """The run of one unit inside a worker: rows go to the parent, which acknowledges them.

    ``flush`` sends the rows of the finished step (and the unit's extra metrics) and waits
    for the parent's acknowledgement (the rows are on disk); only then does the caller
    write the step's checkpoint (:meth:`_Run.save_ckpt`).
    """

    def __init__(self, scenario: Any, out: Path, *, in_process: bool, fail_unit, conn) -> None:
        super().__init__(
            scenario,
            out,
            in_process=in_process,
            progress=None,
            resumed=False,
            fail_after=None,
            fail_unit=fail_unit,
            tables=False,
        )
        self.zones = _Outbox()
        self.coupling = _Outbox()
        self.conn = conn
        self.unit = ""
        self._elapsed = 0.0
        self._femur: _Femur | None = None

    def run_unit(self, variant: str, activity: str | None, build: bool, elapsed: float) -> None:
        import json

        unit = self.unit_name(variant, activity)
        self.unit, self._elapsed = unit, float(elapsed)
        self.zones.take()
        self.coupling.take()
        ck = self.load_ckpt(unit)
        self.extra = {} if ck is None else {unit: json.loads(ck["extra"])}
        if self._femur is None or self._femur.variant != variant:
            self._femur = None  # one femur in memory at a time
            self._femur = _Femur(self.sc, variant)
        femur = self._femur
        fmu_dir = None
        if not self.in_process:
            fmu_dir = self.out / "fmus" / variant
            if build:
                _build_fmus(self.sc, femur, fmu_dir)
                _send(self.conn, ("built", variant))
        if activity is None:
            self._growth(femur, unit, fmu_dir, ck)
        else:
            self._activity(femur, activity, unit, fmu_dir, ck)

    def flush(self) -> None:
        global _STOPPING
        if _STOPPING:
            raise _Stop()
        extra = self.extra.get(self.unit)
        _send(self.conn, ("rows", self.unit, self.zones.take(), self.coupling.take(), extra))
        reply = _recv(self.conn)
        if reply[0] != "ack":  # told to stop: no checkpoint for this step
            _STOPPING = True
            raise _Stop()
        self._elapsed = float(reply[1])

    def elapsed(self) -> float:
        return self._elapsed

    def save_ckpt(self, unit, step, t, done, rho, psi, mech, bio, u_post, master=None) -> None:
        super().save_ckpt(unit, step, t, done, rho, psi, mech, bio, u_post, master=master)
        _send(self.conn, ("ckpt", unit))

    def emit(self, unit, step, t, iterations, residual) -> None:
        msg = ("progress", self.unit, unit, int(step), float(t), int(iterations), residual)
        _send(self.conn, msg)

    def maybe_fail(self) -> None:  # fail_after counts the checkpoints of all units: parent
        pass


def _send_error(conn, unit: str, exc: BaseException) -> None:  # pragma: no cover - worker
    import pickle
    import traceback

    tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
    if hasattr(exc, "result"):
        exc.result = None  # the partial coupling result: large, and not needed by the parent
    try:
        payload = pickle.dumps(exc)
        pickle.loads(payload)
    except Exception:
        payload = None
    conn.send(("error", unit, payload, type(exc).__name__, str(exc), tb))


def _worker_main(conn, scenario, out: str, in_process: bool, fail_unit, parent_pid: int) -> None:
    """A worker process: run the units the parent sends, one at a time, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, _on_sigterm)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    unit = "worker"
    try:
        run = _WorkerRun(scenario, Path(out), in_process=in_process, fail_unit=fail_unit, conn=conn)
        while True:
            msg = _recv(conn)
            if msg[0] != "unit":
                return
            _, variant, activity, build, elapsed = msg
            unit = _Run.unit_name(variant, activity)
            run.run_unit(variant, activity, build, elapsed)
            _send(conn, ("done", unit))
    except _Stop:
        return
    except BaseException as exc:
        _report(conn, unit, exc)


def _report(conn, unit: str, exc: BaseException) -> None:  # pragma: no cover - worker
    try:
        _send_error(conn, unit, exc)
    except (OSError, EOFError):
        pass


class _Worker:
    def __init__(self, proc, conn) -> None:
        self.proc, self.conn = proc, conn
        self.unit: str | None = None  # the unit it runs
        self.stopping = False  # told to stop (nothing left to run)


class _Parallel:
    """The parent of a parallel run: hands out units, owns the tables, acknowledges rows."""

    def __init__(self, run: _Run, pending: list[tuple[str, str | None]], n_workers: int) -> None:
        self.r = run
        self.n_workers = n_workers
        self.queue = list(pending)
        self.todo = {run.unit_name(v, a) for v, a in pending}
        variants = {v for v, _ in pending}
        fmus = run.out / "fmus"
        self.fmu_state = {  # femur -> "built" / "building" / "missing"
            v: "built"
            if run.in_process
            or ((fmus / v / "Mechanics.fmu").is_file() and (fmus / v / "Biology.fmu").is_file())
            else "missing"
            for v in variants
        }
        self.workers: list[_Worker] = []

    # setup --------------------------------------------------------------------------------
    def _prepare(self) -> None:
        r = self.r
        for variant, activity in r.units:
            unit = r.unit_name(variant, activity)
            meta = r.ckpt_meta(unit)
            if r.take_ckpt_meta(unit, meta):
                continue
            r._drop_rows(variant, activity, meta["step"] if meta else -1)
            r.done_steps += meta["step"] if meta else 0
        r.flush()

    def _start(self) -> None:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        saved = {k: os.environ.get(k) for k in _THREAD_VARS}
        old_int = None
        if threading.current_thread() is threading.main_thread():
            # SIG_IGN is inherited through exec: a Ctrl-C during the start cannot reach
            # the worker before it ignores SIGINT itself
            old_int = signal.signal(signal.SIGINT, signal.SIG_IGN)
        saved_path = list(sys.path)
        try:
            os.environ.update({k: "1" for k in _THREAD_VARS})
            # spawned workers start with this sys.path: without the resources folders
            # of FMUs loaded in this process, or they would import the FMU's copies of
            # the project packages (an FMU builder from such a copy looks for the
            # project inside the FMU)
            sys.path[:] = _host_sys_path()
            for i in range(self.n_workers):
                parent_conn, child_conn = ctx.Pipe(duplex=True)
                proc = ctx.Process(
                    target=_worker_main,
                    args=(
                        child_conn,
                        self.r.sc,
                        str(self.r.out),
                        self.r.in_process,
                        self.r.fail_unit,
                        os.getpid(),
                    ),
                    name=f"bone-cosim-worker-{i + 1}",
                    daemon=True,
                )
                proc.start()
                child_conn.close()
                self.workers.append(_Worker(proc, parent_conn))
        finally:
            sys.path[:] = saved_path
            for k, v in saved.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
            if old_int is not None:
                signal.signal(signal.SIGINT, old_int)

    # scheduling ---------------------------------------------------------------------------
    def _dispatch(self) -> None:
        for w in self.workers:
            if w.unit is not None or w.stopping or not w.proc.is_alive():
                continue
            task = None
            for i, (v, _a) in enumerate(self.queue):
                if self.fmu_state[v] != "building":
                    task = self.queue.pop(i)
                    break
            if task is None:
                if not self.queue:
                    w.stopping = True
                    _send_quietly(w.conn, ("stop",))
                continue
            v, a = task
            build = self.fmu_state[v] == "missing"
            if build:
                self.fmu_state[v] = "building"
            w.unit = self.r.unit_name(v, a)
            w.conn.send(("unit", v, a, build, self.r.elapsed()))

    def _on_message(self, w: _Worker, msg: tuple) -> None:
        r = self.r
        kind = msg[0]
        if kind == "rows":
            _, unit, zone_rows, coupling_rows, extra = msg
            r.zones.append(zone_rows)
            r.coupling.append(coupling_rows)
            if extra is not None:
                r.extra[unit] = extra
            r.flush()  # the rows are on disk: now the worker may write the checkpoint
            w.conn.send(("ack", r.elapsed()))
        elif kind == "ckpt":
            r.n_checkpoints += 1
        elif kind == "progress":
            _, _unit, label, step, t, iterations, residual = msg
            r.emit(label, step, t, iterations, residual)
            r.maybe_fail()
        elif kind == "built":
            self.fmu_state[msg[1]] = "built"
            self._dispatch()
        elif kind == "done":
            self.todo.discard(msg[1])
            w.unit = None
            self._dispatch()
        elif kind == "error":
            raise self._remote_error(*msg[1:])
        else:  # pragma: no cover
            raise RuntimeError(f"unknown message from a worker: {kind!r}")

    def _remote_error(self, unit, payload, name, text, tb) -> BaseException:
        import pickle

        from .participants import CouplingError

        exc = None
        if payload is not None:
            try:
                exc = pickle.loads(payload)
            except Exception:
                exc = None
        if exc is None:
            exc = RuntimeError(f"{name}: {text}")
        exc.__cause__ = _RemoteTraceback(tb)
        if isinstance(exc, CouplingError):
            err = self.r.coupling_failed(unit, exc)
            err.__cause__ = exc
            return err
        return exc

    def _died(self, w: _Worker) -> StudyError:
        out = self.r.out
        return StudyError(
            f"{w.unit}: its worker process ended unexpectedly (exit code {w.proc.exitcode}); "
            f"every finished step is kept in {out} (continue with --resume {out})"
        )

    # the loop ----------------------------------------------------------------------------
    def run(self) -> dict:
        from multiprocessing.connection import wait

        r = self.r
        self._prepare()
        self._start()
        try:
            self._dispatch()
            while self.todo:
                live = [w for w in self.workers if w.conn is not None]
                if not live:
                    raise StudyError(f"{sorted(self.todo)}: no worker process left to run them")
                objs = {}
                for w in live:
                    objs[w.conn] = w
                    objs[w.proc.sentinel] = w
                for obj in wait(list(objs), timeout=1.0):
                    w = objs[obj]
                    if w.conn is None:
                        continue
                    if obj is w.conn:
                        try:
                            msg = w.conn.recv()
                        except (EOFError, OSError):
                            self._gone(w)
                            continue
                        self._on_message(w, msg)
                    elif not w.conn.poll():  # the process ended, nothing left to read
                        self._gone(w)
        except BaseException:
            self._stop()
            raise
        self._stop()
        r.flush()
        s = r.summary(complete=True)
        atomic_write_json(r.out / "summary.json", s)
        return s

    def _gone(self, w: _Worker) -> None:
        w.proc.join(timeout=5.0)
        w.conn.close()
        w.conn = None
        if w.unit is not None:
            raise self._died(w)

    def _stop(self, grace: float = 10.0) -> None:
        """Stop every worker: told to stop, SIGTERM (unwinds at once), then SIGKILL."""
        for w in self.workers:
            if w.conn is not None:
                _send_quietly(w.conn, ("stop",))
            if w.proc.is_alive() and w.unit is not None:
                w.proc.terminate()
        deadline = _time.monotonic() + grace
        for w in self.workers:
            w.proc.join(timeout=max(0.1, deadline - _time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join()
            if w.conn is not None:
                w.conn.close()
                w.conn = None


def _send_quietly(conn, msg) -> None:
    try:
        conn.send(msg)
    except (OSError, EOFError):
        pass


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
        cost = u.setdefault(
            "cost",
            {
                "time_mechanics_s": 0.0,
                "time_step_s": 0.0,
                "factorizations": 0,
                "time_factorization_s": 0.0,
            },
        )
        cost["time_mechanics_s"] += _number(r.get("time_mechanics_s"))
        ts = _number(r.get("time_step_s"))
        if not np.isfinite(ts):  # a row of an older run (resumed): no whole-step time
            cost["time_step_s"] = None
        elif cost["time_step_s"] is not None:
            cost["time_step_s"] += ts
        nf, tf = _number(r.get("factorizations")), _number(r.get("time_factorization_s"))
        if np.isfinite(nf) and np.isfinite(tf):
            cost["factorizations"] += int(round(nf))
            cost["time_factorization_s"] += tf
            if nf > 0:
                u.setdefault("_per_step_factorization", []).append(tf / nf)
    for u in units.values():
        per_step = u.pop("_per_step_factorization", [])
        it = u.get("iterations")
        if it and it["steps"]:
            it["mean"] = it["total"] / it["steps"]
        cost = u.get("cost")
        if cost and it and it["steps"] and cost["factorizations"]:
            # the cost target of issue 8: mechanics time per step in units of one
            # factorization of the same mesh, both measured in this run
            one = cost["time_factorization_s"] / cost["factorizations"]
            cost["mean_factorization_s"] = one
            cost["factorizations_per_step"] = cost["factorizations"] / it["steps"]
            cost["mechanics_per_step_in_factorizations"] = (
                cost["time_mechanics_s"] / it["steps"] / one
            )
            # the whole macro step (both units, the master, retries)
            if cost["time_step_s"] is not None:
                cost["step_in_factorizations"] = cost["time_step_s"] / it["steps"] / one
            # a yardstick the one-time symbolic analysis (in the first factorization)
            # and the rare slow SuperLU fallbacks do not move: the median over the
            # steps that factorized of their mean factorization time
            med = float(np.median(per_step)) if per_step else 0.0
            if med > 0:
                cost["median_factorization_s"] = med
                cost["mechanics_per_step_in_median_factorizations"] = (
                    cost["time_mechanics_s"] / it["steps"] / med
                )
                if cost["time_step_s"] is not None:
                    cost["step_in_median_factorizations"] = cost["time_step_s"] / it["steps"] / med
    return {"units": units}


def _number(x: Any) -> float:
    """A CSV cell as a float (NaN if empty or not a number)."""
    try:
        return float(x)
    except (TypeError, ValueError):
        return float("nan")


def _counters(mech: Any) -> tuple[float, float]:
    """Cumulative (factorizations, factorization seconds) of a mechanics participant."""
    c = mech.cost_counters() if hasattr(mech, "cost_counters") else {}
    return float(c.get("factorizations", np.nan)), float(c.get("factorization_time", np.nan))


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
    jobs: int | None = None,
    fail_unit: tuple[str, int] | None = None,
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
        Test hook: raise :class:`InjectedFailure` after that many checkpoints (of all
        units together).
    jobs
        Worker processes running the units (femurs, or femur x activity) at the same
        time; ``None``: one per core, at most one per unit; ``1``: the units one after the
        other in this process.
    fail_unit
        Test hook ``(unit, step)``: a coupling failure in that unit once it has finished
        that step.

    Returns
    -------
    dict
        The summary (also written to ``summary.json``).
    """
    from .scenario import scenario_to_toml

    jobs = _check_jobs(jobs)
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
        jobs=jobs,
        fail_unit=fail_unit,
    )
    return run.run()


def resume_study(
    out_dir: str | Path,
    *,
    progress: Callable[[ProgressEvent], None] | None = None,
    fail_after: int | None = None,
    jobs: int | None = None,
    fail_unit: tuple[str, int] | None = None,
) -> dict:
    """Continue an interrupted run from its checkpoints (same scenario, same participants).

    ``progress``, ``fail_after``, ``jobs`` and ``fail_unit`` as in :func:`run_study`; the
    number of worker processes need not be the one of the interrupted run.

    Returns
    -------
    dict
        The summary of the whole run.
    """
    import json

    from .scenario import load_scenario

    jobs = _check_jobs(jobs)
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
        jobs=jobs,
        fail_unit=fail_unit,
    )
    return run.run()


def load_run_scenario(out_dir: str | Path) -> Any:
    """The scenario of an output directory."""
    from .scenario import load_scenario

    return load_scenario(Path(out_dir) / "scenario.toml")
