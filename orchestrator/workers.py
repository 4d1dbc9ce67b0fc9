"""Parallel units: worker processes that run the units of a study, and their parent.

The units (femurs, or femur x activity) run in worker processes (``multiprocessing``,
start method "spawn", one BLAS/OpenMP thread each), one unit at a time per worker,
handed out by the parent (:class:`_Parallel`). The parent alone owns ``zones.csv``,
``coupling.csv`` and ``summary.json``: a worker sends the rows of each finished step, the
parent appends them, rewrites the files and only then acknowledges, after which the
worker writes that step's checkpoint (see :mod:`orchestrator.study`).
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time as _time
from pathlib import Path
from typing import Any

from .results import atomic_write_json
from .study_run import StudyError, _build_fmus, _Femur, _Run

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
_STOP_PENDING = False


def _on_sigterm(signum, frame) -> None:  # pragma: no cover - runs in the worker
    """Stop the worker; inside an FMU call, as soon as the call returns.

    Raised inside the call, the exception would go up through the FMU's Python code,
    which pythonfmu reports as fmi2Fatal ("[FATAL] Fatal py exception", and the instance
    unusable) before the worker stops.
    """
    global _STOPPING, _STOP_PENDING
    from .participants import in_fmu_call

    if _STOPPING:
        return
    if in_fmu_call():
        _STOP_PENDING = True
        return
    _STOPPING = True
    raise _Stop()


def _stop_if_pending() -> None:  # pragma: no cover - runs in the worker
    global _STOPPING, _STOP_PENDING
    if _STOP_PENDING and not _STOPPING:
        _STOP_PENDING, _STOPPING = False, True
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
    write the step's checkpoint (:meth:`_Run.save_ckpt`). A step without a checkpoint does
    not wait: it takes the acknowledgements that have arrived, and the next checkpoint
    waits for the rest.
    """

    def __init__(
        self, scenario: Any, out: Path, *, in_process: bool, fail_unit, conn, fmi_version: int = 2
    ) -> None:
        super().__init__(
            scenario,
            out,
            in_process=in_process,
            fmi_version=fmi_version,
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
        self._unacked = 0  # rows sent whose acknowledgement has not been read

    def run_unit(self, variant: str, activity: str | None, build: bool, elapsed: float) -> None:
        import json

        unit = self.unit_name(variant, activity)
        self.unit, self._elapsed = unit, float(elapsed)
        self.zones.take()
        self.coupling.take()
        ck = self.load_ckpt(unit)
        self.extra = {} if ck is None else {unit: json.loads(ck["extra"])}
        t_unit = _time.perf_counter()
        if self._femur is None or self._femur.variant != variant:
            self._femur = None  # one femur in memory at a time
            self._femur = _Femur(self.sc, variant, solver=self.in_process)
        femur = self._femur
        fmu_dir = None
        t_build = _time.perf_counter()
        if not self.in_process:
            fmu_dir = self.out / "fmus" / variant
            if build:
                _build_fmus(self.sc, femur, fmu_dir, self.fmi_version)
                _send(self.conn, ("built", variant))
            femur.attach_fmu(fmu_dir / "Mechanics.fmu")
        self.startup_times(t_unit, t_build)
        if activity is None:
            self._growth(femur, unit, fmu_dir, ck)
        else:
            self._activity(femur, activity, unit, fmu_dir, ck)

    def flush(self) -> None:
        self.flush_begin()
        self.flush_end()

    def flush_begin(self) -> None:
        """Send the rows to the parent, which writes them and acknowledges."""
        if _STOPPING:
            raise _Stop()
        extra = self.extra.get(self.unit)
        _send(self.conn, ("rows", self.unit, self.zones.take(), self.coupling.take(), extra))
        self._unacked += 1

    def flush_end(self, wait: bool = True) -> None:
        """Wait until the parent has written the rows sent (told to stop instead: stop).

        ``wait=False``: take only the acknowledgements that have arrived.
        """
        global _STOPPING
        while self._unacked and (wait or self.conn.poll()):
            reply = _recv(self.conn)
            self._unacked -= 1
            if reply[0] != "ack":  # told to stop: no checkpoint for this step
                _STOPPING = True
                raise _Stop()
            self._elapsed = float(reply[1])

    def elapsed(self) -> float:
        return self._elapsed

    def save_ckpt(
        self, unit, step, t, done, rho, psi, mech, bio, u_post, master=None, states=None
    ) -> None:
        super().save_ckpt(unit, step, t, done, rho, psi, mech, bio, u_post, master, states)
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


def _worker_main(
    conn, scenario, out: str, in_process: bool, fail_unit, parent_pid: int, fmi_version: int = 2
) -> None:
    """A worker process: run the units the parent sends, one at a time, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    signal.signal(signal.SIGTERM, _on_sigterm)
    from .participants import set_after_fmu_call

    set_after_fmu_call(_stop_if_pending)
    threading.Thread(target=_watch_parent, args=(parent_pid,), daemon=True).start()
    unit = "worker"
    try:
        run = _WorkerRun(
            scenario,
            Path(out),
            in_process=in_process,
            fail_unit=fail_unit,
            conn=conn,
            fmi_version=fmi_version,
        )
        while True:
            msg = _recv(conn)
            if msg[0] != "unit":
                return
            _, variant, activity, build, elapsed = msg
            unit = _Run.unit_name(variant, activity)
            run.run_unit(variant, activity, build, elapsed)
            run.flush_end()  # every acknowledgement read before the next message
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
        self._ahead: threading.Thread | None = None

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
                        self.r.fmi_version,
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
            if self.todo and self._ahead is None:  # a core is free: work ahead
                self._ahead = threading.Thread(target=_prepare_tail, args=(r.sc,), daemon=True)
                self._ahead.start()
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
        try:  # every worker is told to stop (_dispatch): they exit while this is written
            r.flush()
            s = r.summary(complete=True)
            atomic_write_json(r.out / "summary.json", s)
        finally:
            self._stop()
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


def _prepare_tail(sc) -> None:
    """What the run's tail needs, prepared while a core is free (the others step).

    The read-out's regions (:func:`orchestrator.clinical.prepare_readout`) and, when the
    scenario draws figures, matplotlib and pyplot imported (:func:`orchestrator.plots.
    prepare_figures`): after the last step the parent only averages and draws.
    """
    from .clinical import prepare_readout

    _quietly(prepare_readout, sc)
    if sc.output.figures:
        from .plots import prepare_figures

        _quietly(prepare_figures)


def _quietly(fn, *args) -> None:
    """Work done ahead in a thread: a failure is left to the call that needs the result."""
    try:
        fn(*args)
    except Exception:  # noqa: BLE001, S110 - the summary computes it again and reports
        pass


def _send_quietly(conn, msg) -> None:
    try:
        conn.send(msg)
    except (OSError, EOFError):
        pass
