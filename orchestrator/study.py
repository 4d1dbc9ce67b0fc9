"""Run a scenario: the growth study (example 2) or the activities study (example 1).

- ``growth``: per femur of ``scenario.variants``, the coupled density evolution through
  the master (:func:`orchestrator.coupling.run_coupled`), with the Mechanics and Biology
  FMUs (built into ``DIR/fmus/<femur>/``) or, with ``in_process=True``, the in-process
  participants.
- ``activities``: per femur and activity, the mechanics alone over the load cycle at the
  reference density (no growth), through the Mechanics FMU or in process.

Everything is written as the run goes (:mod:`orchestrator.results`, atomic writes): the
rows of each finished step, the VTU files at the output times, and a checkpoint
``DIR/state/<unit>.npz`` with the participants' serialized states (FMI
``fmi2SerializeFMUstate``, or the in-process state arrays) at a unit's first and last
step and in between at most every ``output.checkpoint_interval`` seconds.
:func:`resume_study` continues an interrupted run from the last checkpoint of each femur
(or activity), redoing the steps after it.

Parallel units (``jobs > 1``, the default when there are several units and cores): the
units (femurs, or femur x activity) run in worker processes (``multiprocessing``, start
method "spawn", one BLAS/OpenMP thread each), one unit at a time per worker, handed out
by the parent. The parent alone owns ``zones.csv``, ``coupling.csv`` and
``summary.json``: a worker sends the rows of each finished step, the parent appends
them, rewrites the files (atomically, rows in the sequential run's order: by unit, then
step) and only then acknowledges; a worker writes a checkpoint only once every row up to
it is acknowledged (a step without one does not wait). A checkpoint is thus never ahead
of the rows (a row ahead of its checkpoint is dropped and redone on resume). The VTU
files and ``.pvd`` series are per unit and written by the worker running it; the FMUs of
a femur are built by the first worker that runs one of its units, the other units of
that femur wait for them. A worker blocked on an acknowledgement exits when the parent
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

import contextlib
import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from .results import (
    OutputDirError,
    atomic_write_json,
    atomic_write_text,
    check_output_dir,
    make_output_dir,
)
from .study_run import InjectedFailure, ProgressEvent, StudyError, _Run
from .summaries import summarize
from .workers import _Parallel

__all__ = [
    "InjectedFailure",
    "ProgressEvent",
    "StudyError",
    "resume_study",
    "run_study",
    "summarize",
]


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


def _check_fmi_version(fmi_version: Any, in_process: bool) -> int:
    """``fmi_version`` as 2 or 3, or a StudyError naming ``--fmi-version``."""
    if isinstance(fmi_version, bool) or fmi_version not in (2, 3):
        raise StudyError(
            f"--fmi-version (fmi_version): the FMUs' FMI version is 2 or 3, got {fmi_version!r}"
        )
    if in_process and fmi_version != 2:
        raise StudyError(
            "--fmi-version 3 selects the FMI 3.0 FMUs; --in-process runs no FMU: give one of them"
        )
    return int(fmi_version)


def _n_workers(jobs: int | None, n_pending: int) -> int:
    """Worker processes for ``n_pending`` units (default: one per core, at most one a unit)."""
    if jobs is None:
        jobs = os.cpu_count() or 1
    return max(0, min(jobs, n_pending))


def _check_kernels(scenario: Any) -> None:
    """StudyError before anything is written if the chosen element kernels are missing."""
    from mechanics import ckernels

    if scenario.mechanics.kernels != "numpy" and not ckernels.available():
        try:
            ckernels.load()
        except ckernels.KernelUnavailable as exc:
            raise StudyError(f"mechanics.kernels = {scenario.mechanics.kernels!r}: {exc}") from None


def _one_blas_thread():
    """The BLAS thread pools on one thread while the units run in this process (as a worker).

    The coupling makes thousands of small BLAS calls (inner products of nodal fields);
    with the library's default thread pool on a 2-core machine that other jobs share,
    a 15k-entry inner product took 32 ms instead of 0.07 ms, and a coarse clinical macro
    step 2.3-2.9 times as long (measured alternately, same iterations). Without
    threadpoolctl nothing is changed.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a declared dependency
        import contextlib

        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _execute(run: _Run) -> dict:
    """Run the pending units: in worker processes when more than one is asked for.

    A run that stops with an error leaves ``summary.json`` saying ``status = "failed"``
    and the error (every finished step is kept); an input error of the model (a mesh, a
    material, a parameter the solvers refuse) becomes a :class:`StudyError`.
    """
    from biology.params import BiologyError
    from mechanics.errors import MechanicsError

    try:
        pending = run.pending_units()
        n_workers = _n_workers(run.jobs, len(pending))
        if getattr(run.sc, "fp_initial", "uniform") == "hf_adapted":
            n_workers = 1  # the FP starts from the HF's result: one after the other
        if n_workers > 1:
            return _Parallel(run, pending, n_workers).run()
        with _one_blas_thread():
            return run.run()
    except InjectedFailure:
        raise  # a test's stand-in for a killed run: left as a kill leaves it
    except Exception as exc:
        _mark_failed(run, exc)
        if isinstance(exc, MechanicsError | BiologyError) and not isinstance(exc, StudyError):
            raise StudyError(
                f"{exc}; every finished step is kept in {run.out}" if run.done_steps else str(exc)
            ) from exc
        raise


def _mark_failed(run: _Run, exc: BaseException) -> None:
    """Write ``summary.json`` with ``status = "failed"`` and the error (best effort)."""
    try:
        s = run.summary(complete=False)
        s.update(status="failed", error=f"{type(exc).__name__}: {exc}")
        atomic_write_json(run.out / "summary.json", s)
    except Exception:  # the summary must not hide the error that stopped the run
        pass


def _check_out(out: Path, resume: bool) -> None:
    """Refuse an output directory that cannot be one, or that holds another run."""
    flag = "--resume" if resume else "--out"
    try:
        check_output_dir(out, flag)
    except OutputDirError as exc:
        raise StudyError(str(exc)) from None
    existing = next((a for a in (out, *out.parents) if a.exists()), None)
    if existing is not None and not os.access(existing, os.W_OK | os.X_OK):
        raise StudyError(f"{flag} {out}: {existing} is not writable; choose another directory")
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


def _check_measure(scenario: Any) -> None:
    """StudyError if the failure measure of a load set meets the exact interface Jacobian.

    ``loads.measure = "failure"`` has no exact density sensitivity (in process and in
    Mechanics.fmu alike).
    """
    loads = scenario.loads
    if loads.kind != "daily" or loads.measure == "energy":
        return
    if scenario.coupling.initial_jacobian == "exact":
        raise StudyError(
            f"loads.measure = {loads.measure!r} has no exact density sensitivity: "
            "use coupling.initial_jacobian = 'local'"
        )


def _check_model(scenario: Any) -> None:
    """Check what the solvers would refuse only once the run has started, before writing.

    The loaded and supported boundaries must be on the mesh. A user's mesh file is read
    and its solver set up, so a missing, empty, damaged or group-less file, or a region
    without a material, is refused in one line (shipped and generated femurs are checked
    by their parameters).
    """
    from biology.params import BiologyError
    from mechanics.errors import MechanicsError

    mech = scenario.mechanics
    wanted = {"mechanics.load_boundary": [mech.load_boundary]}
    wanted["mechanics.supports"] = list(mech.supports)
    if scenario.geometry.mesh_file is None:
        from mechanics.femur import BOUNDARY_NAMES

        have = {v: set(BOUNDARY_NAMES) for v in scenario.variants}
    else:
        from .study_run import _Femur

        have = {}
        for variant in scenario.variants:
            try:
                have[variant] = set(_Femur(scenario, variant).tmesh.boundaries)
            except (MechanicsError, BiologyError) as exc:
                raise StudyError(f"geometry.mesh_file: {exc}") from exc
    for variant, names in have.items():
        for key, bounds in wanted.items():
            missing = [b for b in bounds if b not in names]
            if missing:
                raise StudyError(
                    f"{key}: boundary {missing[0]!r} is not on the {variant} mesh "
                    f"(its boundaries: {', '.join(sorted(names))})"
                )


# --------------------------------------------------------------------------- entry points
def run_study(
    scenario: Any,
    out_dir: str | Path,
    *,
    in_process: bool = False,
    progress: Callable[[ProgressEvent], None] | None = None,
    fail_after: int | None = None,
    jobs: int | None = None,
    fail_unit: tuple[str, int] | None = None,
    fmi_version: int = 2,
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
    fmi_version
        The FMUs' FMI version on the FMU path: 2 (default) or 3 (docs/fmus.md, "FMI 3.0");
        the post-processing reads the result files of either.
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
    jobs = _check_jobs(jobs)
    fmi_version = _check_fmi_version(fmi_version, in_process)
    out = Path(out_dir)
    _check_out(out, resume=False)
    _check_kernels(scenario)
    _check_model(scenario)
    _check_measure(scenario)
    try:
        make_output_dir(out)
    except OutputDirError as exc:
        raise StudyError(str(exc)) from None
    with _run_lock(out):
        return _start(scenario, out, in_process, fmi_version, progress, fail_after, jobs, fail_unit)


@contextlib.contextmanager
def _run_lock(out: Path) -> Iterator[None]:
    """Hold ``out/.lock`` (an exclusive ``flock``) while a run or a resume writes ``out``.

    A second ``bone-cosim run --resume`` of a directory whose run is still going would
    write the same files beside it; it gets a StudyError naming the process instead.
    """
    import fcntl

    with open(out / ".lock", "a+") as f:  # closing it releases the lock
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            who = f.read().strip() or "another process"
            raise StudyError(
                f"{out} is in use by another bone-cosim run ({who}): wait until it ends, or "
                "stop it, before running or resuming it"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"pid {os.getpid()}\n")
        f.flush()
        yield


def _start(scenario, out, in_process, fmi_version, progress, fail_after, jobs, fail_unit):
    """The part of :func:`run_study` after the output directory is made and locked."""
    from .scenario import scenario_to_toml

    text = scenario_to_toml(scenario)
    atomic_write_text(out / "scenario.toml", text)
    atomic_write_json(
        out / "run.json",
        {
            "in_process": bool(in_process),
            "fmi_version": fmi_version,
            "inputs": _input_fingerprint(text, scenario),
        },
    )
    run = _Run(
        scenario,
        out,
        in_process=in_process,
        fmi_version=fmi_version,
        progress=progress,
        resumed=False,
        fail_after=fail_after,
        jobs=jobs,
        fail_unit=fail_unit,
    )
    return _execute(run)


def _input_fingerprint(scenario_text: str, scenario: Any) -> dict[str, str]:
    """SHA-256 of the stored scenario and of each input file it names (``missing``: none)."""
    from .scenario import file_sha256, input_files, sha256_hex

    prints = {"scenario.toml": sha256_hex(scenario_text)}
    for key, path in input_files(scenario).items():
        prints[f"{key} ({path})"] = file_sha256(path)
    return prints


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
    jobs = _check_jobs(jobs)
    out = Path(out_dir)
    _check_out(out, resume=True)
    with _run_lock(out):
        return _resume(out, progress, fail_after, jobs, fail_unit)


def _resume(out, progress, fail_after, jobs, fail_unit) -> dict:
    """The part of :func:`resume_study` after the output directory is locked."""
    import json

    from .scenario import ConfigError, load_scenario

    try:
        scenario = load_scenario(out / "scenario.toml")
    except (ConfigError, ValueError) as exc:
        raise StudyError(f"--resume {out}: {exc}") from None
    _check_kernels(scenario)
    opts = json.loads((out / "run.json").read_text()) if (out / "run.json").is_file() else {}
    if "inputs" in opts:
        now = _input_fingerprint((out / "scenario.toml").read_text(), scenario)
        changed = [k for k in opts["inputs"] if opts["inputs"][k] != now.get(k)]
        changed += [k for k in now if k not in opts["inputs"]]
        if changed:
            raise StudyError(
                f"--resume {out}: {', '.join(sorted(set(changed)))} changed since the run "
                "started; a resumed run continues with the inputs it started with: put "
                "them back, or start a new run"
            )
    run = _Run(
        scenario,
        out,
        in_process=bool(opts.get("in_process", False)),
        fmi_version=int(opts.get("fmi_version", 2)),
        progress=progress,
        resumed=True,
        fail_after=fail_after,
        jobs=jobs,
        fail_unit=fail_unit,
    )
    return _execute(run)


def load_run_scenario(out_dir: str | Path) -> Any:
    """The scenario of an output directory."""
    from .scenario import load_scenario

    return load_scenario(Path(out_dir) / "scenario.toml")
