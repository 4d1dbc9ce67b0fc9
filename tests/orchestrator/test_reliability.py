"""Ordinary mistakes and damaged files: one clear line, exit code 2, nothing half-written."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from orchestrator.results import atomic_write_bytes, atomic_write_json, write_vtu


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_outputs_honour_the_umask(tmp_path, umask):
    old = os.umask(umask)
    try:
        a = atomic_write_bytes(tmp_path / "a.bin", b"x")
        j = atomic_write_json(tmp_path / "sub" / "s.json", {"x": 1})
        v = write_vtu(tmp_path / "m.vtu", np.eye(3)[:, :2], np.array([[0, 1, 2]]), {}, {})
    finally:
        os.umask(old)
    for p in (a, j, v):
        assert stat.S_IMODE(p.stat().st_mode) == 0o666 & ~umask, p
    assert sorted(q.name for q in tmp_path.iterdir()) == ["a.bin", "m.vtu", "sub"]  # no tmp


# --------------------------------------------------------------------------- the CLI
QUICK = ["--set", "time.t_end=0.05", "--set", 'variants=["hf"]', "--in-process", "-q"]


def _cli(args, capsys) -> tuple[int, str]:
    from orchestrator.cli import main

    capsys.readouterr()  # only what the command says
    code = main(["run", *args])
    err = capsys.readouterr().err.strip()
    return code, err


def _one_error_line(err: str, *words: str) -> None:
    assert len(err.splitlines()) == 1 and err.startswith("bone-cosim run: error: "), err
    assert "Traceback" not in err
    for w in words:
        assert w in err, (w, err)


def test_out_naming_a_file_or_a_path_below_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    for out, says in ((f, "is a file, not a directory"), (f / "run", f"{f} is a file")):
        code, err = _cli(["--out", str(out), *QUICK], capsys)
        assert code == 2
        _one_error_line(err, f"--out {out}", says)
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == [
        "notes.txt"
    ]
    code, err = _cli(["--resume", str(f), "-q"], capsys)
    assert code == 2
    _one_error_line(err, f"--resume {f}")


def test_an_out_the_system_cannot_create_is_one_line(tmp_path, capsys):
    # a name longer than any file system allows (ENAMETOOLONG): refused by mkdir itself
    out = tmp_path / ("x" * 300)
    code, err = _cli(["--out", str(out), *QUICK], capsys)
    assert code == 2
    _one_error_line(err, f"--out {out}", "File name too long")
    assert list(tmp_path.iterdir()) == []


def test_an_out_on_a_read_only_file_system_is_one_line(tmp_path, capsys, monkeypatch):
    import errno
    import pathlib

    out = tmp_path / "ro" / "run"
    real = pathlib.Path.mkdir

    def mkdir(self, *a, **k):
        if self == out:
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(self))
        return real(self, *a, **k)

    monkeypatch.setattr(pathlib.Path, "mkdir", mkdir)
    code, err = _cli(["--out", str(out), *QUICK], capsys)
    assert code == 2
    _one_error_line(err, f"--out {out}", "cannot create the directory (Read-only file system)")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("command", ["sweep", "build-fmus"])
def test_other_commands_refuse_a_file_as_out_in_one_line(tmp_path, capsys, command):
    from orchestrator.cli import main

    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    head = ["sweep", "implant_stem"] if command == "sweep" else ["build-fmus", "--variant", "hf"]
    for out, says in ((f, "is a file, not a directory"), (f / "fmus", f"{f} is a file")):
        capsys.readouterr()
        assert main([*head, "--out", str(out), "-q"][: None if command == "sweep" else -1]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "Traceback" not in err, err
        assert err.startswith(f"bone-cosim {command}: error: --out {out}: {says}"), err
    assert f.read_text() == "keep me" and [p.name for p in tmp_path.iterdir()] == ["notes.txt"]


def _group_less_mesh(path) -> None:
    import meshio

    meshio.write_points_cells(path, [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [("triangle", [[0, 1, 2]])],
                              file_format="gmsh22")  # fmt: skip


@pytest.mark.parametrize("case", ["missing", "empty", "truncated", "group-less", "a directory"])
def test_a_bad_mesh_file_is_refused_before_anything_is_written(tmp_path, capsys, case):
    from mechanics.geometry import shipped_mesh_path

    mesh = tmp_path / "femur.msh"
    if case == "empty":
        mesh.write_bytes(b"")
    elif case == "truncated":
        data = shipped_mesh_path("hf", "coarse").read_bytes()
        mesh.write_bytes(data[: len(data) // 3])
    elif case == "group-less":
        _group_less_mesh(mesh)
    elif case == "a directory":
        mesh.mkdir()
    out = tmp_path / "run"
    code, err = _cli(["--out", str(out), "--set", f'geometry.mesh_file="{mesh}"', *QUICK], capsys)
    assert code == 2
    _one_error_line(err, "geometry.mesh_file: ", str(mesh))
    assert not out.exists()  # no run folder whose summary.json says "running"


@pytest.mark.parametrize("key", ['mechanics.load_boundary="top"', 'mechanics.supports={top="xy"}'])
def test_a_boundary_not_on_the_mesh_is_refused_before_anything_is_written(tmp_path, capsys, key):
    out = tmp_path / "run"
    code, err = _cli(["--out", str(out), "--set", key, *QUICK], capsys)
    assert code == 2
    _one_error_line(err, key.split("=")[0], "'top' is not on the hf mesh", "fixed, load")
    assert not out.exists()


def test_a_scenario_without_a_required_key_is_refused(tmp_path, capsys):
    sc = tmp_path / "s.toml"
    sc.write_text('name = "s"\nvariants = ["hf"]\n[time]\nt_end = 0.1\n')
    out = tmp_path / "run"
    code, err = _cli([str(sc), "--out", str(out), "-q"], capsys)
    assert code == 2
    _one_error_line(err, "missing required key 'time.dt' in [time]")
    assert not out.exists()


# --------------------------------------------------------------------------- checkpoints
class _Fake:
    """An in-process participant's state: two arrays."""

    def __init__(self, k: int) -> None:
        self.k = k

    def save_state(self):
        return (np.full(4, float(self.k)), np.arange(3))


def _write(p, step: int) -> None:
    from orchestrator.checkpoints import write_checkpoint

    write_checkpoint(p, step=step, t=0.05 * step, done=False, rho=np.ones(3), psi=np.zeros(3),
                     mech=_Fake(step), bio=None, u_post=None, elapsed=lambda: 1.0,
                     extra={})  # fmt: skip


def _damage(p, how: str = "truncate") -> bytes:
    data = p.read_bytes()
    p.write_bytes(data[: len(data) // 2] if how == "truncate" else b"PK\x03\x04garbage")
    return p.read_bytes()


def test_a_checkpoint_written_in_the_background_is_the_one_written_at_once(tmp_path):
    from orchestrator.checkpoints import CheckpointWriter, capture_states, read_checkpoint

    rho, psi, extra = np.linspace(1.0, 2.0, 3), np.zeros(3), {"a": {"b": 1.0}}
    master = {"iqn.V": np.ones((3, 1))}
    kw = dict(step=4, t=0.2, done=True, u_post=None, elapsed=lambda: 7.5)
    from orchestrator.checkpoints import write_checkpoint

    write_checkpoint(tmp_path / "now.npz", rho=rho, psi=psi, mech=_Fake(4), bio=_Fake(5),
                     extra=extra, master=master, **kw)  # fmt: skip
    writer = CheckpointWriter()
    states = capture_states(_Fake(4), _Fake(5))
    writer.submit(tmp_path / "bg.npz", states=states, rho=rho, psi=psi, extra=extra,
                  master=master, **kw)  # fmt: skip
    rho[:] = -1.0  # the next step changes the run's arrays and metrics: the copy is kept
    extra["a"]["b"] = 2.0
    master["iqn.V"][:] = 0.0
    writer.wait()
    now, bg = read_checkpoint(tmp_path / "now.npz"), read_checkpoint(tmp_path / "bg.npz")
    assert sorted(now) == sorted(bg)
    for k in ("rho", "psi", "u_post"):
        assert np.array_equal(now[k], bg[k]), k
    for k in ("step", "t", "done", "mech", "bio", "elapsed", "extra"):
        assert now[k] == bg[k], k
    assert np.array_equal(now["master"]["iqn.V"], bg["master"]["iqn.V"])
    assert bg["extra"] == '{"a": {"b": 1.0}}' and np.all(bg["rho"] > 0)
    # a failed write (here: under a file) is raised by the next wait (or submit), once
    writer.submit(tmp_path / "now.npz" / "x.npz", states=states, rho=rho, psi=psi, extra={},
                  master=None, **kw)  # fmt: skip
    with pytest.raises(OSError):
        writer.wait()
    writer.wait()
    # other writes (a step's VTU) run in order with the checkpoints; none after a failure
    done: list[int] = []
    writer.submit_call(done.append, 1)
    with pytest.raises(OSError):  # by the next submit if the write failed already, or wait
        writer.submit(tmp_path / "now.npz" / "y.npz", states=states, rho=rho, psi=psi,
                      extra={}, master=None, **kw)  # fmt: skip
        writer.submit_call(done.append, 3)
        writer.wait()
    assert done == [1]
    import threading

    for k in range(5):
        writer.submit_call(done.append, k)
    writer.wait()
    assert done == [1, 0, 1, 2, 3, 4]
    # the thread ends with every wait (a process running many units keeps none)
    assert not any(t.name == "run-writer" for t in threading.enumerate())


def test_the_last_two_checkpoints_are_kept_and_a_damaged_one_is_set_aside(tmp_path):
    import warnings

    from orchestrator.checkpoints import (
        CheckpointError,
        CheckpointWarning,
        choose_checkpoint,
        read_checkpoint,
    )

    p = tmp_path / "hf.npz"
    assert choose_checkpoint(p) is None  # no checkpoint yet
    for k in (1, 2, 3):
        _write(p, k)
    prev = tmp_path / "hf.prev.npz"
    assert read_checkpoint(p)["step"] == 3 and read_checkpoint(prev)["step"] == 2
    assert choose_checkpoint(p) == p
    bad = _damage(p)
    with pytest.warns(CheckpointWarning, match=r"hf\.npz is damaged \(BadZipFile.*hf\.prev\.npz"):
        assert choose_checkpoint(p) == prev
    assert (tmp_path / "hf.damaged.npz").read_bytes() == bad  # kept, not deleted
    assert not p.exists()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # killed between keeping the old and writing the new
        assert choose_checkpoint(p) == prev
    _write(p, 3)  # the resumed run redoes step 3; the good step 2 stays kept
    assert read_checkpoint(prev)["step"] == 2 and read_checkpoint(p)["step"] == 3
    _damage(p, "garbage")
    _damage(prev)
    with pytest.raises(CheckpointError, match=r"hf\.npz .* and .*hf\.prev\.npz .* cannot be read"):
        choose_checkpoint(p)
    only = tmp_path / "fp.npz"
    _write(only, 1)
    _damage(only)
    with pytest.raises(CheckpointError, match="damaged .* no earlier checkpoint is kept"):
        choose_checkpoint(only)


def test_a_resume_from_a_damaged_checkpoint_uses_the_kept_one(tmp_path, capsys):
    from orchestrator.results import read_csv

    out = tmp_path / "run"
    args = ["--set", "time.t_end=0.1", "--set", 'variants=["hf"]', "-q", "--no-figures"]
    code, err = _cli(["--out", str(out), "--in-process", "--jobs", "1", *args], capsys)
    assert code == 0, err
    whole = read_csv(out / "zones.csv")
    _damage(out / "state" / "hf.npz")
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 0, err
    assert err.startswith("bone-cosim run: warning: checkpoint") and len(err.splitlines()) == 1
    assert "damaged" in err and "hf.prev.npz" in err
    again = read_csv(out / "zones.csv")
    assert [(r["step"], r["zone"]) for r in again] == [(r["step"], r["zone"]) for r in whole]
    for a, b in zip(again, whole, strict=True):  # step 2 redone (in process: to the tolerance)
        assert a["rho"] == pytest.approx(b["rho"], rel=1e-6)
    assert (out / "state" / "hf.damaged.npz").is_file()
    _damage(out / "state" / "hf.npz")
    _damage(out / "state" / "hf.prev.npz")
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 2
    _one_error_line(err, "cannot be read", "start a new run")


def test_a_run_stopped_by_an_error_says_failed_in_its_summary(tmp_path):
    import json

    from orchestrator.scenario import load_scenario
    from orchestrator.study import StudyError, run_study

    out = tmp_path / "run"
    sc = load_scenario("example2", ["time.t_end=0.1", 'variants=["hf"]'])
    with pytest.raises(StudyError, match="injected coupling failure"):
        run_study(sc, out, in_process=True, jobs=1, fail_unit=("hf", 1))
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and "injected coupling failure" in s["error"]


def test_telling_an_fmu_participant_does_not_parse_its_model_description():
    """The checkpoint's test for an FMU participant asks the class, not ``md``.

    ``FMUParticipant.md`` parses fmpy's full modelDescription on first use (about 1 s
    per paper-size FMU in every worker); the test must not touch it.
    """
    from orchestrator.checkpoints import _is_fmu
    from orchestrator.participants import BiologyFMUParticipant, FMUParticipant

    class Fmu(FMUParticipant):
        def __init__(self) -> None:  # no FMU file: only what _is_fmu may look at
            self.fmu = object()

        @property
        def md(self):
            pytest.fail("_is_fmu parsed the model description")

    class InProcess:
        def save_state(self):
            return ()

    assert _is_fmu(Fmu())
    assert not _is_fmu(InProcess())
    assert callable(BiologyFMUParticipant.serialized_state)


def test_checkpoints_follow_the_interval_and_a_pending_interrupt(tmp_path, monkeypatch):
    """``output.checkpoint_interval``: a unit's first and last step always, the steps
    between once the interval has passed (0: every step), and the step at which Ctrl-C is
    pending, so that an interrupted run resumes from the step it stopped at."""
    import orchestrator.study_run as sr
    from orchestrator.checkpoints import read_checkpoint
    from orchestrator.results import read_csv
    from orchestrator.scenario import load_scenario
    from orchestrator.study import resume_study, run_study

    saved: list[int] = []
    save = sr._Run.save_ckpt

    def record(self, unit, step, *args, **kwargs):
        saved.append(int(step))
        return save(self, unit, step, *args, **kwargs)

    monkeypatch.setattr(sr._Run, "save_ckpt", record)
    base = ["time.t_end=0.2", "time.output_times=[0.1, 0.2]", 'variants=["hf"]']

    def scenario(interval):
        return load_scenario("example2", [*base, f"output.checkpoint_interval={interval}"])

    run_study(scenario(0), tmp_path / "every", in_process=True, jobs=1)
    assert saved == [0, 1, 2, 3, 4]
    saved.clear()
    run_study(scenario(1e6), tmp_path / "long", in_process=True, jobs=1)
    assert saved == [0, 4]
    assert len(read_csv(tmp_path / "long" / "coupling.csv")) == 4  # every step's rows

    # Ctrl-C pending from step 1 on; the run stops after step 2 (check raises there)
    saved.clear()
    monkeypatch.setattr(sr, "interrupt_pending", lambda: True)

    def check():
        if saved and saved[-1] >= 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(sr, "check_interrupt", check)
    out = tmp_path / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        run_study(scenario(1e6), out, in_process=True, jobs=1)
    assert saved == [0, 1, 2]
    assert read_checkpoint(out / "state" / "hf.npz")["step"] == 2
    assert len(read_csv(out / "coupling.csv")) == 2
    monkeypatch.setattr(sr, "interrupt_pending", lambda: False)
    monkeypatch.setattr(sr, "check_interrupt", lambda: None)
    resume_study(out)
    assert [int(r["step"]) for r in read_csv(out / "coupling.csv")] == [1, 2, 3, 4]
    whole = read_csv(tmp_path / "every" / "zones.csv")
    again = read_csv(out / "zones.csv")
    assert [(r["step"], r["zone"]) for r in again] == [(r["step"], r["zone"]) for r in whole]
    for a, b in zip(again, whole, strict=True):  # resumed in process: to the tolerance
        assert a["rho"] == pytest.approx(b["rho"], rel=1e-6)


@pytest.mark.parametrize("value", ["-1.0", "nan", "inf", '"often"', "true"])
def test_a_bad_checkpoint_interval_is_named(value):
    from orchestrator.scenario import ConfigError, load_scenario

    with pytest.raises(ConfigError, match="output.checkpoint_interval") as info:
        load_scenario("example2", [f"output.checkpoint_interval={value}"])
    assert "seconds >= 0" in str(info.value) or "checkpoint_interval" in str(info.value)


def test_without_the_paraview_series_the_fmus_write_no_result_files(tmp_path):
    from orchestrator.scenario import load_scenario
    from orchestrator.study import run_study

    sc = load_scenario(
        "example2",
        ['variants=["hf"]', "time.t_end=0.1", "time.output_times=[0.05, 0.1]", "output.vtu=false"],
    )
    out = tmp_path / "run"
    s = run_study(sc, out, in_process=False, jobs=1)
    assert s["status"] == "complete" and s["fmu"]
    for gone in ("vtu", "hf.pvd", "fmu_results"):
        assert not (out / gone).exists(), gone
    assert s["landmarks"]["hf"]["medial_cortex"] > 0.0


# --------------------------------------------------------------------------- inputs of a resume
def test_a_resume_uses_the_inputs_the_run_started_with_or_refuses(tmp_path, capsys, monkeypatch):
    """A CSV load curve named relative to its scenario file is stored as an absolute path
    (a resume from another directory used to read another file there, silently, or fail
    with a traceback); a changed scenario.toml or CSV is refused in one line."""
    from orchestrator.scenario import load_scenario

    scen = tmp_path / "scen"
    scen.mkdir()
    (scen / "load.csv").write_text("time,F\n0.0,0\n0.1,350\n10.0,600\n")
    text = (
        'name = "csv"\nstudy = "growth"\nvariants = ["hf"]\n'
        '[geometry]\nhomogeneous = true\n[mechanics]\nthickness = 15.0\n'
        '[biology]\nn = 2.0\nm = 3.0\nrho_ref = 800.0\npsi_ref = 0.01\n'
        '[loads]\nkind = "csv"\ncsv_file = "load.csv"\n'
        '[time]\nt_end = 0.1\ndt = 0.05\n'
    )
    (scen / "csv.toml").write_text(text)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / "load.csv").write_text("time,F\n0.0,0\n0.1,700\n10.0,1200\n")
    monkeypatch.chdir(elsewhere)  # the scenario's own folder decides, not the current one
    sc = load_scenario(scen / "csv.toml")
    assert sc.loads.csv_file == str(scen / "load.csv")
    out = tmp_path / "run"
    code, err = _cli([str(scen / "csv.toml"), "--out", str(out), "--in-process", "-q",
                      "--no-figures"], capsys)  # fmt: skip
    assert code == 0, err
    assert str(scen / "load.csv") in (out / "scenario.toml").read_text()
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 0, err  # unchanged inputs: the (finished) run resumes
    (scen / "load.csv").write_text("time,F\n0.0,0\n0.1,700\n10.0,1200\n")
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 2
    _one_error_line(err, "loads.csv_file", "changed since the run started")
    (scen / "load.csv").write_text("time,F\n0.0,0\n0.1,350\n10.0,600\n")
    stored = (out / "scenario.toml").read_text()
    (out / "scenario.toml").write_text(stored.replace("c = 1000000.0", "c = 2000000.0"))
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 2
    _one_error_line(err, "scenario.toml changed since the run started")
    (out / "scenario.toml").write_text(stored + "garbage [[[\n")
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 2
    _one_error_line(err, "not valid TOML")
    code, err = _cli(["--resume", str(out), "--out", str(tmp_path / "x")], capsys)
    assert code == 2
    _one_error_line(err, "--out")


def test_duplicate_or_no_activities_and_one_mesh_for_two_femurs_are_refused(tmp_path, capsys):
    for args, words in (
        (["example1", "--set", 'activities=["walking", "walking"]'], ("lists an activity twice",)),
        (["example1", "--set", "activities=[]"], ("at least one of walking",)),
        (["--set", 'geometry.mesh_file="femur.msh"'], ("gives one mesh", "variants")),
    ):
        code, err = _cli([*args, "--out", str(tmp_path / "r"), "-q"], capsys)
        assert code == 2
        _one_error_line(err, *words)
        assert not (tmp_path / "r").exists()


def test_ctrl_c_while_the_figures_are_drawn_is_the_interrupted_line(tmp_path, capsys, monkeypatch):
    import orchestrator.plots

    def interrupted(out):
        raise KeyboardInterrupt

    monkeypatch.setattr(orchestrator.plots, "make_figures", interrupted)
    out = tmp_path / "run"
    code, err = _cli(["--out", str(out), *QUICK], capsys)
    assert code == 130 and "Traceback" not in err
    assert err == f"bone-cosim run: interrupted; every finished step is kept, continue with: bone-cosim run --resume {out}"  # noqa: E501


def test_a_directory_a_run_is_writing_cannot_be_resumed_beside_it(tmp_path, capsys):
    from orchestrator.study import _run_lock

    out = tmp_path / "run"
    code, err = _cli(["--out", str(out), *QUICK, "--no-figures"], capsys)
    assert code == 0, err
    with _run_lock(out):  # as the run still going holds it
        code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
        assert code == 2
        _one_error_line(err, f"{out} is in use by another bone-cosim run (pid {os.getpid()})")
    code, err = _cli(["--resume", str(out), "-q", "--no-figures"], capsys)
    assert code == 0, err  # released when the run ends


def test_a_local_jacobian_that_does_not_act_is_said(capsys, tmp_path):
    """Example 2's local initial Jacobian acts only with Gauss-Seidel, mechanics first;
    with Jacobi it was dropped without a word."""
    from orchestrator.commands.run import _jacobian_note
    from orchestrator.coupling import CouplingConfig

    _jacobian_note(CouplingConfig(initial_jacobian="local", scheme="jacobi"))
    assert "initial_jacobian = 'local' acts only with" in capsys.readouterr().err
    _jacobian_note(CouplingConfig(initial_jacobian="local"))
    assert capsys.readouterr().err == ""
