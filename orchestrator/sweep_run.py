"""Run the cases of a sweep on Dask distributed, from a laptop to a cluster.

:func:`run_sweep` starts a :class:`distributed.LocalCluster` of ``workers`` single-threaded
worker processes (the BLAS/OpenMP thread variables set to 1 before a worker imports
numpy), or connects to a running scheduler at ``scheduler`` (a cluster started with
dask-jobqueue, dask-kubernetes, ``dask scheduler`` / ``dask worker``; docs/sweep.md). One
task per case, :func:`run_case`, runs the case through the FMUs in ``DIR/cases/<id>/`` with
the project's run API (:func:`orchestrator.study.run_study`, or
:func:`orchestrator.study.resume_study` when the folder holds checkpoints of an interrupted
attempt), exactly as ``bone-cosim run SCENARIO --set ... --out DIR/cases/<id>``, with one
femur after the other in the worker (``jobs=1``: the parallelism of a sweep is its cases).

Failures are isolated: a case whose run raises is recorded ``failed`` with its error line
(``DIR/cases/<id>/case.json``) and the others go on. A worker that dies (killed, out of
memory, a crash in native code) has its case rescheduled once on another worker by the
scheduler (``distributed.scheduler.allowed-failures`` = 1 for a local cluster; set it in
the scheduler's configuration for a running one); the second attempt resumes from the
checkpoints the first one left. A case whose workers died twice is recorded ``failed``.

``resume=True`` skips complete cases and runs the others again: interrupted and failed
cases continue from their checkpoints. The table ``DIR/sweep.csv`` (and ``sweep.parquet``
with pyarrow) is rewritten after every finished case, the figures at the end.

``DIR`` must be reachable under the same path from the client and every worker (a shared
file system on a cluster).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time as _time
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .sweep import Case, Sweep, SweepError, _one_line, case_row, write_table

__all__ = ["SweepEvent", "SweepResult", "require_dask", "run_case", "run_sweep"]

#: Thread variables of the BLAS / OpenMP libraries, 1 in every worker process.
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
}

KILLED = (
    "KilledWorker: the worker running this case died twice (it was retried once on another "
    "worker); --resume continues it from its last checkpoint"
)


@dataclass(frozen=True, kw_only=True)
class SweepEvent:
    """Progress of a sweep, for progress bars.

    ``kind`` is ``"start"`` (the cluster is up: ``dashboard`` is its address or ``""``,
    ``workers`` their number) or ``"case"`` (case ``case_id`` finished with ``status``).
    ``done`` counts the finished cases (complete or failed, including those of an earlier
    attempt), ``failed`` the failed ones, ``total`` all cases.
    """

    kind: str
    done: int
    total: int
    failed: int
    case_id: str = ""
    status: str = ""
    dashboard: str = ""
    workers: int = 0


@dataclass(frozen=True, kw_only=True)
class SweepResult:
    """What :func:`run_sweep` did: the rows of ``sweep.csv``, cases run, files written."""

    rows: list[dict[str, Any]]
    ran: list[str]
    failed: list[str]
    files: list[Path] = field(default_factory=list)
    dashboard: str = ""


def require_dask() -> None:
    """Raise a one-line :class:`SweepError` when Dask distributed is not importable."""
    try:
        import dask  # noqa: F401
        import distributed  # noqa: F401
    except ImportError as exc:
        raise SweepError(
            "bone-cosim sweep runs on Dask distributed, which is not installed here "
            f"({exc.name or 'distributed'} missing): pip install 'bone-cosim[sweep]' "
            "(or: pip install 'dask[distributed]')"
        ) from exc


# --------------------------------------------------------------------------- the task
def _read_json(path: Path) -> dict | None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def _test_hook(hook: str | None, out: Path) -> int | None:
    """Test hooks that end the worker process (``os._exit``) or fail the case.

    ``die_once``: the first attempt dies before the run; ``die``: every attempt does;
    ``interrupt:N``: the first attempt dies after N + 1 checkpoints, later ones before the
    run (so the case is lost with a checkpoint to resume from); ``raise``: the case fails.
    Returns the ``fail_after`` of ``interrupt:N`` on the first attempt.
    """
    if hook is None:
        return None
    marker = out / ".died"
    first = not marker.exists()
    if hook == "raise":
        raise RuntimeError("injected failure (test hook)")
    if (
        hook == "die"
        or (hook == "die_once" and first)
        or (hook.startswith("interrupt:") and not first)
    ):
        marker.write_text("died\n")
        os._exit(70)
    if hook.startswith("interrupt:"):
        return int(hook.split(":", 1)[1])
    return None


def _host_sys_path() -> list[str]:
    """``sys.path`` without the ``resources/`` folders of FMUs (as :mod:`orchestrator.workers`).

    A pythonfmu slave loaded in a process puts its FMU's ``resources/`` (with copies of
    ``mechanics``, ``biology`` and ``fmus``) first on ``sys.path``, and a process spawned
    from it (a Dask worker started or restarted by its nanny) starts with that path: it
    would import the FMU's copies, whose builder then looks for the project inside the
    FMU. The worker's task drops those folders before it imports any project package.
    """
    import sys

    return [
        p
        for p in sys.path
        if not (Path(p).name == "resources" and (Path(p).parent / "modelDescription.xml").is_file())
    ]


def run_case(case_dir: str, scenario: str, overrides: list[str], hook: str | None = None) -> dict:
    """Run one case in ``case_dir`` (the task of a worker); never raises for a bad run.

    A complete run there is kept (only its figures drawn if missing); a folder with
    checkpoints is resumed (after checking it holds the same scenario); an empty one gets
    a new run. Writes ``case.json`` (status, error line, wall time, worker).

    Returns
    -------
    dict
        ``{"record": <case.json>, "summary": <summary.json without the scenario>}``.
    """
    import sys

    sys.path[:] = _host_sys_path()
    t0 = _time.perf_counter()
    out = Path(case_dir)
    out.mkdir(parents=True, exist_ok=True)
    record: dict[str, Any] = {
        "status": "failed",
        "error": "",
        "worker": _worker_name(),
        # the thread variables the worker process started with (1 each on a local cluster)
        "threads": {k: os.environ.get(k, "") for k in THREAD_ENV},
    }
    summary = None
    try:
        fail_after = _test_hook(hook, out)
        summary = _run_or_resume(out, scenario, overrides, fail_after)
        record["status"] = "complete"
    except Exception as exc:
        if _injected(exc):  # the interrupt:N test hook: a worker that dies inside a run
            (out / ".died").write_text("died\n")
            os._exit(70)
        record["error"] = f"{type(exc).__name__}: {_one_line(exc)}"
    record["wall_time_s"] = _time.perf_counter() - t0
    from .results import atomic_write_json

    atomic_write_json(out / "case.json", record)
    if summary is not None:
        summary = {k: v for k, v in summary.items() if k not in ("scenario", "versions")}
    return {"record": record, "summary": summary}


def _injected(exc: BaseException) -> bool:
    from .study import InjectedFailure

    return isinstance(exc, InjectedFailure)


def _worker_name() -> str:
    import socket

    return f"{socket.gethostname()}:{os.getpid()}"


def _run_or_resume(out: Path, scenario: str, overrides: list[str], fail_after) -> dict:
    from .results import atomic_write_json
    from .scenario import load_scenario
    from .study import resume_study, run_study

    sc = load_scenario(scenario, overrides)
    summary = _read_json(out / "summary.json")
    state = out / "state"
    if summary is not None and summary.get("status") == "complete":
        pass
    elif state.is_dir() and any(state.glob("*.npz")):
        if load_scenario(out / "scenario.toml") != sc:
            raise SweepError(
                f"{out} holds a run of another scenario than this case; remove the folder "
                "to run the case anew"
            )
        summary = resume_study(out, jobs=1, fail_after=fail_after)
    else:
        summary = run_study(sc, out, jobs=1, fail_after=fail_after)
    if sc.output.figures and not summary.get("figures"):
        from .plots import make_figures

        summary["figures"] = [str(p.relative_to(out)) for p in make_figures(out)]
        atomic_write_json(out / "summary.json", summary)
    return summary


# --------------------------------------------------------------------------- the client
def _scenario_digest(sweep: Sweep) -> str:
    """SHA-256 of the sweep's scenario text (a shipped one: its text in this version)."""
    from .scenario import ConfigError, scenario_text, sha256_hex

    try:
        return sha256_hex(scenario_text(sweep.scenario)[0])
    except ConfigError:  # the file is gone
        return "missing"


def _check_dir(out: Path, sweep: Sweep, resume: bool) -> None:
    """Refuse a folder that cannot take this sweep (nothing is written here)."""
    from .results import OutputDirError, check_output_dir

    try:
        check_output_dir(out)
    except OutputDirError as exc:
        raise SweepError(str(exc)) from None
    stored = out / "sweep.json"
    if resume:
        if not stored.is_file():
            raise SweepError(
                f"--resume: {out} holds no sweep (no sweep.json); start it without --resume"
            )
        old = _read_json(stored) or {}
        new = json.loads(json.dumps(sweep.to_json()))
        if old.get("scenario") != new["scenario"]:
            raise SweepError(
                f"--resume: the sweep in {out} ran scenario {old.get('scenario')!r}, this sweep "
                f"file names {new['scenario']!r}; resume it with its own sweep file"
            )
        if "scenario_sha256" in old and old["scenario_sha256"] != _scenario_digest(sweep):
            raise SweepError(
                f"--resume: the scenario {new['scenario']!r} changed since the sweep in {out} "
                "started (its cases would mix two models); put it back, or start a new sweep "
                "with another --out"
            )
        old_cases = {c.get("id"): c for c in old.get("cases", [])}
        for c in new["cases"]:
            if old_cases.get(c["id"]) != c:
                raise SweepError(
                    f"--resume: case {c['id']} of this sweep file differs from case {c['id']} "
                    f"in {out}; resume it with the sweep file it was started with, or choose "
                    "another --out"
                )
        if len(old_cases) != len(new["cases"]):
            raise SweepError(
                f"--resume: {out} holds {len(old_cases)} cases, this sweep file has "
                f"{len(new['cases'])}; resume it with the sweep file it was started with"
            )
        return
    if stored.is_file() or ((out / "cases").is_dir() and any((out / "cases").iterdir())):
        raise SweepError(
            f"{out} holds a sweep already; continue it with --resume, or choose another --out"
        )


def _start_dir(out: Path, sweep: Sweep) -> None:
    """Create the sweep folder and write ``sweep.json`` (a new sweep, once it can run)."""
    from .results import OutputDirError, atomic_write_json, make_output_dir

    try:
        make_output_dir(out)
    except OutputDirError as exc:
        raise SweepError(str(exc)) from None
    if not (out / "sweep.json").is_file():
        atomic_write_json(
            out / "sweep.json", {**sweep.to_json(), "scenario_sha256": _scenario_digest(sweep)}
        )
    (out / "cases").mkdir(exist_ok=True)


def _check_workers(workers: Any, scheduler: Any) -> int | None:
    if workers is not None and scheduler is not None:
        raise SweepError(
            "--workers N starts a local cluster, --scheduler ADDRESS uses a running one: "
            "give one of them"
        )
    if workers is None:
        return None
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise SweepError(f"--workers: expected a whole number >= 1, got {workers!r}")
    return workers


def run_sweep(
    sweep: Sweep,
    out_dir: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    progress: Callable[[SweepEvent], None] | None = None,
    figures: bool = True,
    hooks: Mapping[str, str] | None = None,
) -> SweepResult:
    """Run (or resume) a sweep into ``out_dir``.

    Parameters
    ----------
    sweep
        :class:`orchestrator.sweep.Sweep` (from :func:`orchestrator.sweep.load_sweep`).
    out_dir
        The sweep folder: ``sweep.json`` (the cases), ``cases/<id>/`` (one run each),
        ``sweep.csv``, ``figures/``.
    workers
        Worker processes of the local cluster (default: one per core, at most one per
        case to run); not with ``scheduler``.
    scheduler
        Address of a running Dask scheduler (``tcp://host:8786``) to use instead.
    resume
        Continue the sweep in ``out_dir``: complete cases are kept, the others run again
        from their checkpoints.
    progress
        Called with a :class:`SweepEvent` when the cluster is up and after every case.
    figures
        Draw the figures of the headline results against each varied field.
    hooks
        Test hooks, case id -> ``"die_once"``, ``"die"``, ``"interrupt:N"`` or ``"raise"``
        (see :func:`_test_hook`).

    Returns
    -------
    SweepResult
    """
    workers = _check_workers(workers, scheduler)
    out = Path(out_dir).resolve()
    _check_dir(out, sweep, resume)
    cases_dir = out / "cases"
    rows: dict[str, dict] = {}
    pending: list[Case] = []
    for case in sweep.cases:
        record = _read_json(cases_dir / case.id / "case.json")
        summary = _read_json(cases_dir / case.id / "summary.json")
        complete = (record or {}).get("status") == "complete" and (summary or {}).get(
            "status"
        ) == "complete"
        rows[case.id] = case_row(case, record, summary if complete else None)
        if not complete:
            pending.append(case)

    def prepare() -> None:  # the cluster is up (or not needed): the folder can be written
        _start_dir(out, sweep)
        write_table(list(rows.values()), sweep.varied, out)

    failed = {c.id for c in pending if rows[c.id]["status"] == "failed"}
    total = len(sweep.cases)
    state = {"done": total - len(pending), "failed": 0}

    def finished(case: Case, result: dict) -> None:
        rows[case.id] = case_row(case, result["record"], result["summary"])
        state["done"] += 1
        if result["record"]["status"] != "complete":
            failed.add(case.id)
            state["failed"] += 1
        else:
            failed.discard(case.id)
        write_table(list(rows.values()), sweep.varied, out)
        if progress is not None:
            progress(
                SweepEvent(
                    kind="case",
                    done=state["done"],
                    total=total,
                    failed=state["failed"],
                    case_id=case.id,
                    status=result["record"]["status"],
                )
            )

    dashboard = ""
    if pending:
        dashboard = _execute(
            sweep,
            pending,
            cases_dir,
            workers,
            scheduler,
            hooks or {},
            prepare,
            finished,
            progress,
            state,
        )
    else:
        prepare()
    ordered = [rows[c.id] for c in sweep.cases]
    files = write_table(ordered, sweep.varied, out)
    if figures:
        from .sweep_plots import sweep_figures

        files += sweep_figures(ordered, sweep.varied, out / "figures", log_keys=sweep.log_keys)
    return SweepResult(
        rows=ordered,
        ran=[c.id for c in pending],
        failed=[c.id for c in sweep.cases if c.id in failed],
        files=files,
        dashboard=dashboard,
    )


def _dashboard(client) -> str:
    try:
        services = client.scheduler_info().get("services", {})
    except Exception:  # pragma: no cover - a scheduler that does not answer
        return ""
    return client.dashboard_link if "dashboard" in services else ""


def _execute(
    sweep, pending, cases_dir, workers, scheduler, hooks, prepare, finished, progress, state
):
    """Connect, call ``prepare``, submit the pending cases, call ``finished`` as they end.

    Returns the dashboard address (``""`` when there is none).
    """
    import dask
    from distributed import Client, KilledWorker, LocalCluster, as_completed

    cluster = None
    with dask.config.set(
        {
            "distributed.scheduler.allowed-failures": 1,
            # one case at a time per worker thread: no case waits in a worker's own queue
            # (where it would count as lost, and be retried, when that worker dies)
            "distributed.scheduler.worker-saturation": 1.0,
            "distributed.nanny.pre-spawn-environ": THREAD_ENV,
        }
    ):
        if scheduler is not None:
            try:
                client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError, ValueError) as exc:
                raise SweepError(
                    f"--scheduler {scheduler}: no Dask scheduler answers there ({_one_line(exc)})"
                ) from exc
        else:
            n = workers or max(1, min(os.cpu_count() or 1, len(pending)))
            import sys

            saved_path = list(sys.path)
            try:
                sys.path[:] = _host_sys_path()  # the workers start with this path
                cluster = LocalCluster(
                    n_workers=n,
                    threads_per_worker=1,
                    processes=True,
                    env=THREAD_ENV,
                    dashboard_address=":8787",  # another free port when that one is taken
                    silence_logs=logging.ERROR,
                )
                client = Client(cluster)
            except Exception as exc:
                if cluster is not None:
                    cluster.close()
                raise SweepError(
                    f"could not start a local Dask cluster of {n} worker processes: "
                    f"{type(exc).__name__}: {_one_line(exc)}"
                ) from exc
            finally:
                sys.path[:] = saved_path
        try:
            prepare()
            dashboard = _dashboard(client)
            if progress is not None:
                n_workers = len(client.scheduler_info().get("workers", {}))
                progress(
                    SweepEvent(
                        kind="start",
                        done=state["done"],
                        total=len(sweep.cases),
                        failed=0,
                        dashboard=dashboard,
                        workers=n_workers,
                    )
                )
            tag = uuid.uuid4().hex[:8]
            futures = {}
            for case in pending:
                fut = client.submit(
                    run_case,
                    str(cases_dir / case.id),
                    sweep.scenario,
                    list(case.overrides),
                    hooks.get(case.id),
                    key=f"bone-cosim-case-{case.id}-{tag}",
                    pure=False,
                )
                futures[fut] = case
            for fut in as_completed(futures):
                case = futures[fut]
                try:
                    result = fut.result()
                except KilledWorker:
                    result = _lost(cases_dir / case.id, KILLED)
                except Exception as exc:  # a task that could not run (unpickling, ...)
                    result = _lost(cases_dir / case.id, f"{type(exc).__name__}: {_one_line(exc)}")
                finished(case, result)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    return dashboard


def _lost(case_dir: Path, error: str) -> dict:
    """The record of a case whose task did not return (written here, by the client)."""
    from .results import atomic_write_json

    record = {"status": "failed", "error": error, "wall_time_s": math.nan, "worker": ""}
    case_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_json(case_dir / "case.json", record)
    return {"record": record, "summary": None}
