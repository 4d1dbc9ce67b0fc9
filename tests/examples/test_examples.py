"""The paper's two examples through ``bone-cosim run`` at the coarse size.

Default tests shorten the time span with ``--set`` (t in [0, 0.1], two steps, for the
growth example; two steps per activity for example 1) so that the whole module runs in a
few minutes on a busy 2-core machine; the full-length growth example (t in [0, 7],
dt = 0.05) with every qualitative finding of the paper is marked ``slow``.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from orchestrator.cli import main
from orchestrator.results import read_csv, read_pvd

pytestmark = pytest.mark.fmu

SHORT_GROWTH = ["--set", "time.t_end=0.1", "--set", "time.output_times=[0.05, 0.1]"]
SHORT_ACTIVITIES = ["--set", "time.dt=0.1", "--set", "time.t_end=0.2"]
#: A resumed FMU run against the uninterrupted one: the FMU state carries the
#: displacement, the factorization anchor and the refresh counters, so the resumed run
#: takes the same path, also with example 2's inexact mechanics solves (where a
#: different start would show at the forcing level, ~1e-8, not at round-off).
RESUMED = 1e-9


def _run(args: list[str]) -> None:
    assert main(["run", *args, "-q"]) == 0


@pytest.fixture(scope="module")
def example2(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ex2") / "run"
    # through the FMUs, HF and FP in two worker processes
    _run(["example2", "--out", str(out), *SHORT_GROWTH, "--jobs", "2"])
    return out


@pytest.fixture(scope="module")
def example1(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ex1") / "run"
    _run(["example1", "--out", str(out), "--in-process", *SHORT_ACTIVITIES])
    return out


def _zone_weights(variant: str, homogeneous: bool) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """zone -> (vertex indices, P1 weights int_zone phi_i), from the mesh alone."""
    from mechanics.geometry import GeometryConfig, load_geometry

    tm = load_geometry(GeometryConfig(variant=variant, size="coarse", homogeneous=homogeneous))
    p, t = tm.mesh.p, tm.mesh.t
    out = {}
    for z, el in tm.zones.items():
        tri = t[:, np.asarray(el)]
        a, b, c = (p[:, tri[i]] for i in range(3))
        area = 0.5 * np.abs((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]))
        w = np.zeros(p.shape[1])
        for i in range(3):
            np.add.at(w, tri[i], area / 3)
        out[z] = (tri, w, area)
    return out


def _png_ok(path: Path) -> None:
    import matplotlib.image as mpimg

    assert path.is_file(), path
    assert path.stat().st_size > 10_000, f"{path} is suspiciously small"
    img = mpimg.imread(path)
    assert img.ndim == 3 and min(img.shape[:2]) > 200
    assert float(np.std(img[..., :3])) > 0.05, f"{path} is nearly uniform"


def test_example2_writes_every_output(example2):
    for name in ("scenario.toml", "zones.csv", "coupling.csv", "summary.json"):
        assert (example2 / name).is_file(), name
    for v in ("hf", "fp"):
        series = read_pvd(example2 / f"{v}.pvd")
        assert [t for t, _ in series] == pytest.approx([0.05, 0.1])
        for _, f in series:
            assert f.is_file()
        assert (example2 / "fmus" / v / "Mechanics.fmu").is_file()
    for fig in ("density_maps.png", "load.png", "zones_growth.png"):
        _png_ok(example2 / "figures" / fig)
    s = json.loads((example2 / "summary.json").read_text())
    assert s["status"] == "complete" and s["fmu"] is True
    assert s["scenario"]["name"] == "example2" and s["scenario"]["time"]["t_end"] == 0.1
    assert {"numpy", "fmpy", "scikit-fem", "python"} <= set(s["versions"])
    assert s["run_time_s"] > 0
    coupling = read_csv(example2 / "coupling.csv")
    assert len(coupling) == 4
    assert all(r["status"] == "converged" for r in coupling)
    assert all(r["rho_measure"] < 1e-6 and r["psi_measure"] < 1e-6 for r in coupling)
    assert s["units"]["hf"]["iterations"]["total"] == sum(
        r["iterations"] for r in coupling if r["femur"] == "hf"
    )


def test_example2_zones_csv_matches_the_fields(example2):
    import meshio

    rows = read_csv(example2 / "zones.csv")
    for v in ("hf", "fp"):
        zw = _zone_weights(v, homogeneous=True)
        for t, f in read_pvd(example2 / f"{v}.pvd"):
            m = meshio.read(f)
            rho = m.point_data["density"]
            vm = m.cell_data["von_mises"][0]
            for z, (tri, w, area) in zw.items():
                (row,) = [
                    r for r in rows if r["femur"] == v and r["zone"] == z and abs(r["t"] - t) < 1e-9
                ]
                assert row["rho"] == pytest.approx(w @ np.nan_to_num(rho) / w.sum(), rel=1e-9)
                vm_zone = _cell_zone_average(m, tri, vm, area)
                # the two differ by the mechanics solve's tolerance (example 2's inexact
                # solves, forcing 0.1, stop where the coupling has converged; the psi
                # floor of the convergence measures ends the first steps, psi < psi*,
                # one iteration earlier): up to 1.7e-6 MPa (1.6e-6 relative, HF zone at
                # t = 0.1); abs 1e-6 MPa for the shielded FP calcar (zone 4 at t = 0.1,
                # 15 mm slice: 0.010 MPa, where 4e-8 MPa is 3.6e-6 relative)
                assert row["von_mises"] == pytest.approx(vm_zone, rel=3e-6, abs=1e-6)


def _cell_zone_average(m, tri: np.ndarray, cell_values: np.ndarray, area: np.ndarray) -> float:
    """Area average of an element field over the zone triangles (matched by vertices)."""
    cells = m.cells_dict["triangle"]
    index = {tuple(sorted(c)): i for i, c in enumerate(cells.tolist())}
    ids = np.array([index[tuple(sorted(c))] for c in tri.T.tolist()])
    return float(cell_values[ids] @ area / area.sum())


def test_example2_summary_matches_zones_csv(example2):
    rows = read_csv(example2 / "zones.csv")
    s = json.loads((example2 / "summary.json").read_text())
    for v, zones in (("hf", ("zone1", "zone3")), ("fp", ("zone2", "zone4"))):
        assert set(s["units"][v]["zones"]) == set(zones)
        for z in zones:
            zr = sorted(
                (r for r in rows if r["femur"] == v and r["zone"] == z), key=lambda r: r["t"]
            )
            assert len(zr) == 3  # t = 0, 0.05, 0.1
            got = s["units"][v]["zones"][z]
            assert got["final_rho"] == zr[-1]["rho"]
            assert got["peak_rho"] == max(r["rho"] for r in zr)
            assert got["final_stimulus"] == zr[-1]["stimulus"]


def test_example2_summary_breaks_down_the_time_before_the_steps(example2):
    """units.<femur>.startup: the mesh, the FMU build and the participants' start, each
    measured in the worker that ran the femur, fit in the run time with its steps."""
    s = json.loads((example2 / "summary.json").read_text())
    steps = read_csv(example2 / "coupling.csv")
    for v in ("hf", "fp"):
        st = s["units"][v]["startup"]
        assert set(st) == {"femur_s", "fmu_build_s", "participants_s"}
        assert all(x >= 0 for x in st.values())
        assert st["fmu_build_s"] > 0 and st["participants_s"] > 0  # built and instantiated
        in_steps = sum(r["time_step_s"] for r in steps if r["femur"] == v)
        assert sum(st.values()) + in_steps < s["run_time_s"]
    assert 0 <= s["readout_s"] < s["run_time_s"]
    # the final density profile did not replace the start-up figures (nor the reverse)
    assert "shaft_profile" in s["units"]["hf"]


def test_example2_short_run_shows_stress_shielding_and_walls(example2):
    s = json.loads((example2 / "summary.json").read_text())
    hf, fp = s["units"]["hf"], s["units"]["fp"]
    # zone 4 (FP calcar) well below the same place in HF (zone 3)
    assert fp["zones"]["zone4"]["final_rho"] < 0.8 * hf["zones"]["zone3"]["final_rho"]
    # the medial and lateral cortical walls are denser than the canal between them
    prof = hf["shaft_profile"]
    assert prof["medial_wall_max_rho"] > 2 * prof["canal_min_rho"]
    assert prof["lateral_wall_max_rho"] > 2 * prof["canal_min_rho"]


def test_example1_writes_every_output_and_peaks_match(example1):
    rows = read_csv(example1 / "zones.csv")
    s = json.loads((example1 / "summary.json").read_text())
    assert s["status"] == "complete" and s["study"] == "activities"
    for v, zones in (("hf", ("zone1", "zone3")), ("fp", ("zone2", "zone4"))):
        for a in ("walking", "stairs_up", "stairs_down"):
            unit = f"{v}_{a}"
            assert read_pvd(example1 / f"{unit}.pvd"), unit
            for z in zones:
                zr = [r for r in rows if r["femur"] == v and r["activity"] == a and r["zone"] == z]
                assert len(zr) == 3
                assert s["units"][unit]["zones"][z]["peak_von_mises"] == max(
                    r["von_mises"] for r in zr
                )
            assert s["units"][unit]["at_peak"]["peak_von_mises_cortical"] > 0
    assert "peak_von_mises_stem" in s["units"]["fp_walking"]["at_peak"]
    for fig in ("von_mises_walking_peak.png", "zones_activities.png"):
        _png_ok(example1 / "figures" / fig)


def test_malformed_scenario_is_rejected_naming_the_key(tmp_path, capsys):
    assert main(["run", "--set", "time.dtt=0.1", "--out", str(tmp_path / "a"), "-q"]) == 2
    assert "dtt" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[time]\nt_end = 1.0\ndt = "fast"\n')
    assert main(["run", str(bad), "--out", str(tmp_path / "b"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "dt" in err and "fast" in err
    assert not (tmp_path / "b" / "zones.csv").exists()


def _kill_when(
    cmd: list[str], ready, poll=None, interval: float = 0.1, sig: int = signal.SIGKILL, done=None
) -> int:
    """Start ``cmd``, send it ``sig`` (SIGKILL) once ``ready()`` is true; returns its pid.

    ``poll(pid)`` is called at every look (and once more just before the kill). With
    ``done`` (a dict), the process's exit code and standard error are put there.
    """
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 600
    try:
        while time.monotonic() < deadline:
            if poll is not None:
                poll(proc.pid)
            if ready():
                break
            if proc.poll() is not None:
                pytest.fail(f"run ended before it was killed: {proc.stderr.read().decode()}")
            time.sleep(interval)
        if poll is not None:
            poll(proc.pid)
        os.kill(proc.pid, sig)
    finally:
        err = proc.communicate(timeout=600)[1]
    if done is not None:
        done.update(returncode=proc.returncode, stderr=err.decode())
    return proc.pid


def _kill_after_first_step(cmd: list[str], out: Path, poll=None) -> int:
    """Start ``cmd``, SIGKILL it once ``out/coupling.csv`` has a row; returns its pid."""
    coupling = out / "coupling.csv"
    return _kill_when(cmd, lambda: coupling.is_file() and len(read_csv(coupling)) >= 1, poll)


def _assert_same_zones(a: list[dict], b: list[dict]) -> None:
    """zones.csv rows of a resumed run against the uninterrupted run's (relative RESUMED)."""
    key = ("femur", "step", "zone")
    assert [tuple(r[k] for k in key) for r in a] == [tuple(r[k] for k in key) for r in b]
    for ra, rb in zip(a, b, strict=True):
        for k in ("rho", "psi", "stimulus", "von_mises", "strain"):
            assert ra[k] == pytest.approx(rb[k], rel=RESUMED, abs=1e-12), (ra, k)


def test_run_killed_before_its_first_step_resumes_to_the_same_result(example2, tmp_path):
    """Kill a run as soon as its initial checkpoint exists (before step 1 is done): the
    resume starts from the unloaded initial state, which has no factorization, and must
    start its first solve as the live run did (once it factorized there, which changed
    the refresh bookkeeping and, with inexact solves, step 1 by 3e-8)."""
    import shutil

    out = tmp_path / "early"
    shutil.copytree(example2 / "fmus" / "hf", out / "fmus" / "hf")
    cmd = [sys.executable, "-m", "orchestrator.cli", "run", "example2", "--out", str(out)]
    cmd += [*SHORT_GROWTH, "--set", 'variants=["hf"]', "-q", "--no-figures"]
    _kill_when(cmd, (out / "state" / "hf.npz").is_file, interval=0.01)
    done = read_csv(out / "coupling.csv") if (out / "coupling.csv").is_file() else []
    assert len(done) == 0, "the run must be killed before its first step"
    _run(["--resume", str(out), "--no-figures"])
    b = [r for r in read_csv(example2 / "zones.csv") if r["femur"] == "hf"]
    _assert_same_zones(read_csv(out / "zones.csv"), b)


def test_killed_run_resumes_to_the_same_result(example2, tmp_path):
    """Kill a run (SIGKILL) after one step, resume it, compare with the uninterrupted run."""
    import shutil

    out = tmp_path / "killed"
    # the same FMU files as the uninterrupted run (building them again would only cost time)
    shutil.copytree(example2 / "fmus" / "hf", out / "fmus" / "hf")
    cmd = [sys.executable, "-m", "orchestrator.cli", "run", "example2", "--out", str(out)]
    cmd += [*SHORT_GROWTH, "--set", 'variants=["hf"]', "-q", "--no-figures"]
    _kill_after_first_step(cmd, out)
    done = len(read_csv(out / "coupling.csv"))
    assert done == 1, "the run must be killed midway"
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    _run(["--resume", str(out), "--no-figures"])
    b = [r for r in read_csv(example2 / "zones.csv") if r["femur"] == "hf"]
    _assert_same_zones(read_csv(out / "zones.csv"), b)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "complete"
    assert len(read_csv(out / "coupling.csv")) == 2  # no step lost, none repeated


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_interrupted_run_says_so_and_resumes_to_the_same_result(example2, tmp_path, sig):
    """Ctrl-C (SIGINT) or SIGTERM (a batch system's stop) after one step: the run
    finishes the step it is in, exits with code
    130 and one line saying every finished step is kept and how to continue, and
    ``--resume`` gives the uninterrupted run's result.

    Four steps (t_end = 0.2), so that the interrupt lands midway however loaded the
    machine is; the first two equal the module's uninterrupted two-step run.
    """
    import shutil

    out = tmp_path / "interrupted"
    shutil.copytree(example2 / "fmus" / "hf", out / "fmus" / "hf")
    cmd = [sys.executable, "-m", "orchestrator.cli", "run", "example2", "--out", str(out)]
    cmd += ["--set", "time.t_end=0.2", "--set", "time.output_times=[0.05, 0.1]"]
    cmd += ["--set", 'variants=["hf"]', "-q", "--no-figures"]
    coupling = out / "coupling.csv"
    done: dict = {}
    _kill_when(
        cmd,
        lambda: coupling.is_file() and len(read_csv(coupling)) >= 1,
        sig=sig,
        done=done,
    )
    assert done["returncode"] == 130, done
    lines = [ln for ln in done["stderr"].splitlines() if ln.strip()]
    assert lines[-1] == (
        "bone-cosim run: interrupted; every finished step is kept, continue with: "
        f"bone-cosim run --resume {out}"
    ), done["stderr"]
    assert "Traceback" not in done["stderr"]
    assert 1 <= len(read_csv(coupling)) < 4, "the run must be interrupted midway"
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    _run(["--resume", str(out), "--no-figures"])
    assert json.loads((out / "summary.json").read_text())["status"] == "complete"
    assert [int(r["step"]) for r in read_csv(coupling)] == [1, 2, 3, 4]  # none lost or repeated
    b = [r for r in read_csv(example2 / "zones.csv") if r["femur"] == "hf"]
    a = [r for r in read_csv(out / "zones.csv") if int(r["step"]) <= 2]
    _assert_same_zones(a, b)


def _children(pid: int) -> dict[int, str]:
    """Processes whose parent is ``pid`` (from /proc): pid -> command line."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmdline = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out[int(d.name)] = cmdline
    return out


def _running(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def test_killed_parallel_run_resumes_to_the_same_result(example2, tmp_path):
    """Kill a ``--jobs 2`` run (SIGKILL to the parent) midway: the workers end, and
    ``--resume --jobs 2`` gives the uninterrupted run's zones.csv, for both femurs."""
    import shutil

    out = tmp_path / "killed"
    for v in ("hf", "fp"):  # the same FMU files as the uninterrupted run
        shutil.copytree(example2 / "fmus" / v, out / "fmus" / v)
    cmd = [sys.executable, "-m", "orchestrator.cli", "run", "example2", "--out", str(out)]
    cmd += [*SHORT_GROWTH, "--jobs", "2", "-q", "--no-figures"]
    children: dict[int, str] = {}
    _kill_after_first_step(cmd, out, poll=lambda pid: children.update(_children(pid)))
    done = read_csv(out / "coupling.csv")
    assert 1 <= len(done) < 4, "the run must be killed midway"
    assert json.loads((out / "summary.json").read_text())["status"] == "running"
    # the workers (and multiprocessing's resource tracker) notice that the parent is gone
    workers = [p for p, c in children.items() if "spawn_main" in c]
    assert len(workers) == 2, children
    end = time.monotonic() + 30
    while time.monotonic() < end and any(_running(p) for p in children):
        time.sleep(0.2)
    assert not any(_running(p) for p in children), "processes outlived their parent"
    _run(["--resume", str(out), "--no-figures", "--jobs", "2"])
    _assert_same_zones(read_csv(out / "zones.csv"), read_csv(example2 / "zones.csv"))
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "complete"
    coupling = read_csv(out / "coupling.csv")  # no step lost, none repeated
    assert sorted((r["femur"], r["step"]) for r in coupling) == [
        (v, k) for v in ("fp", "hf") for k in (1, 2)
    ]


@pytest.mark.slow
def test_example2_full_length_qualitative_findings(tmp_path):
    """Full example 2 (coarse, t in [0, 7], dt = 0.05): the paper's findings."""
    out = tmp_path / "full"
    _run(["example2", "--out", str(out), "--in-process"])
    s = json.loads((out / "summary.json").read_text())
    rows = read_csv(out / "zones.csv")
    hf, fp = s["units"]["hf"], s["units"]["fp"]
    # stress shielding in the FP calcar: strong after the first load step (zone 4 / zone 3
    # = 0.40 in our run, 15 mm slice), weaker but still present at t = 7 (0.87)
    assert fp["zones"]["zone4"]["final_rho"] < hf["zones"]["zone3"]["final_rho"]
    at1 = {(r["femur"], r["zone"]): r["rho"] for r in rows if abs(r["t"] - 1.0) < 1e-9}
    assert at1["fp", "zone4"] < 0.7 * at1["hf", "zone3"]
    # cortical walls medially and laterally, well above the initial 800 kg/m^3 and much
    # denser than the canal (15 mm slice: lateral walls 1433 HF / 1424 FP, medial 1693 /
    # 1678; densities scale as (F / thickness)^(2/5), 1690-1990 with the former 10 mm)
    for u in (hf, fp):
        p = u["shaft_profile"]
        assert p["medial_wall_max_rho"] > 1300 and p["lateral_wall_max_rho"] > 1300
        assert p["canal_min_rho"] < 0.6 * min(p["medial_wall_max_rho"], p["lateral_wall_max_rho"])
    # relaxation to equilibrium at the end of each unit load step: the stimulus of the
    # loaded zones is back near psi* and the density has stopped changing
    psi_ref = s["scenario"]["biology"]["psi_ref"]
    for z in ("zone1", "zone3"):
        zr = {round(r["t"], 6): r for r in rows if r["femur"] == "hf" and r["zone"] == z}
        for k in range(2, 8):
            end, before = zr[float(k)], zr[round(k - 0.05, 6)]
            assert abs(end["stimulus"] - psi_ref) < 0.05 * psi_ref, (z, k, end["stimulus"])
            assert abs(end["rho"] - before["rho"]) < 0.005 * end["rho"], (z, k)


def test_in_process_run_gives_the_fmu_runs_zone_values_and_fields(example2, tmp_path):
    """Same scenario in process: every zones.csv value and VTU field equals the FMU run's.

    The zone stress is the mechanics' solution's at the density it was solved with on
    both paths (in process it used to be evaluated at the biology's output density,
    which differs within the coupling tolerance: von Mises 4.6e-6 relative apart). The
    FMU run's VTU fields come from the files the FMUs wrote (``result_dir``), the in-process
    run's from the host's solver: equal to 1e-9 (relative to each field's largest value).
    """
    out = tmp_path / "in_process"
    _run(["example2", "--out", str(out), *SHORT_GROWTH, "--in-process", "--no-figures"])
    fmu = {(r["femur"], r["step"], r["zone"]): r for r in read_csv(example2 / "zones.csv")}
    inp = {(r["femur"], r["step"], r["zone"]): r for r in read_csv(out / "zones.csv")}
    assert list(inp) == list(fmu)
    for key, r in inp.items():
        for k in ("rho", "psi", "stimulus", "von_mises", "strain"):
            assert r[k] == pytest.approx(fmu[key][k], rel=1e-9, abs=1e-300), (key, k)
    for v in ("hf", "fp"):
        _assert_same_fields(read_pvd(example2 / f"{v}.pvd"), read_pvd(out / f"{v}.pvd"), 1e-9)
        # the FMUs' own files are kept beside the run's outputs
        assert sorted(q.name for q in (example2 / "fmu_results" / v).iterdir()) == [
            "Biology_t0.05.npz",
            "Biology_t0.1.npz",
            "Mechanics_t0.05.npz",
            "Mechanics_t0.1.npz",
        ]


def _assert_same_fields(a: list, b: list, rtol: float) -> None:
    """Two VTU series: same times, meshes and fields (max difference / max |field|)."""
    import meshio

    assert [t for t, _ in a] == pytest.approx([t for t, _ in b])
    for (_, fa), (_, fb) in zip(a, b, strict=True):
        ma, mb = meshio.read(fa), meshio.read(fb)
        np.testing.assert_array_equal(ma.points, mb.points)
        np.testing.assert_array_equal(ma.cells_dict["triangle"], mb.cells_dict["triangle"])
        pairs = [(ma.point_data, mb.point_data)]
        pairs.append(
            ({k: v[0] for k, v in ma.cell_data.items()}, {k: v[0] for k, v in mb.cell_data.items()})
        )
        for da, db in pairs:
            assert sorted(da) == sorted(db)
            for k in da:
                x, y = np.asarray(da[k]), np.asarray(db[k])
                np.testing.assert_array_equal(np.isnan(x), np.isnan(y))
                ok = ~np.isnan(x)
                scale = max(float(np.abs(y[ok]).max()), 1e-300)
                assert float(np.abs(x[ok] - y[ok]).max()) <= rtol * scale, (fa.name, k)


def test_fmi3_run_gives_the_fmi2_runs_zone_values_and_fields(example2, tmp_path, capsys):
    """``--fmi-version 3``: the study through the FMI 3.0 FMUs, post-processed from their
    result files, equals the FMI 2.0 run within 10 x the coupling tolerance (1e-6) in every
    zones.csv value and VTU field; so does a run interrupted after its first step and
    resumed from its checkpoints (the FMI 3.0 serialized FMU states)."""
    from fmpy import read_model_description

    from orchestrator.scenario import load_scenario
    from orchestrator.study import InjectedFailure, resume_study, run_study

    tol = 10 * 1e-6
    out = tmp_path / "fmi3"
    hf = ["--set", 'variants=["hf"]', "--no-figures"]
    _run(["example2", "--out", str(out), *SHORT_GROWTH, *hf, "--fmi-version", "3"])
    for name in ("Mechanics", "Biology"):
        assert read_model_description(str(out / "fmus" / "hf" / f"{name}.fmu")).fmiVersion == "3.0"
    assert json.loads((out / "summary.json").read_text())["fmi_version"] == 3
    assert json.loads((example2 / "summary.json").read_text())["fmi_version"] == 2

    overrides = [a for a in SHORT_GROWTH if a != "--set"] + ['variants=["hf"]']
    overrides.append("output.checkpoint_interval=0")  # a checkpoint after every step
    resumed = tmp_path / "fmi3_resumed"
    with pytest.raises(InjectedFailure):
        run_study(
            load_scenario("example2", overrides), resumed, jobs=1, fmi_version=3, fail_after=1
        )
    assert len(read_csv(resumed / "coupling.csv")) == 1  # interrupted after step 1
    resume_study(resumed, jobs=1)
    assert json.loads((resumed / "run.json").read_text())["fmi_version"] == 3

    fmi2 = {(r["femur"], r["step"], r["zone"]): r for r in read_csv(example2 / "zones.csv")}
    for run in (out, resumed):
        rows = {(r["femur"], r["step"], r["zone"]): r for r in read_csv(run / "zones.csv")}
        assert list(rows) == [k for k in fmi2 if k[0] == "hf"]
        for key, r in rows.items():
            for k in ("rho", "psi", "stimulus", "von_mises", "strain"):
                assert r[k] == pytest.approx(fmi2[key][k], rel=tol, abs=1e-300), (run, key, k)
        _assert_same_fields(read_pvd(example2 / "hf.pvd"), read_pvd(run / "hf.pvd"), tol)
        assert sorted(q.name for q in (run / "fmu_results" / "hf").iterdir()) == [
            "Biology_t0.05.npz",
            "Biology_t0.1.npz",
            "Mechanics_t0.05.npz",
            "Mechanics_t0.1.npz",
        ]
    assert main(["run", "example2", "--in-process", "--fmi-version", "3", "-q"]) != 0
    assert "--in-process runs no FMU" in capsys.readouterr().err
    assert main(["run", "--resume", str(out), "--fmi-version", "3", "-q"]) != 0
    assert "--fmi-version" in capsys.readouterr().err


def test_activities_through_the_fmus_give_the_in_process_fields(tmp_path):
    """An activity through Mechanics.fmu: zones.csv and VTU fields as in process (1e-9)."""
    one = ["--set", 'variants=["hf"]', "--set", 'activities=["walking"]', "--no-figures"]
    a, b = tmp_path / "fmu", tmp_path / "inp"
    _run(["example1", "--out", str(a), *SHORT_ACTIVITIES, *one])
    _run(["example1", "--out", str(b), *SHORT_ACTIVITIES, *one, "--in-process"])
    ra, rb = read_csv(a / "zones.csv"), read_csv(b / "zones.csv")
    assert len(ra) == len(rb) > 0
    for x, y in zip(ra, rb, strict=True):
        for k in ("rho", "psi", "stimulus", "von_mises", "strain"):
            assert x[k] == pytest.approx(y[k], rel=1e-9, abs=1e-300), (x, k)
    _assert_same_fields(read_pvd(a / "hf_walking.pvd"), read_pvd(b / "hf_walking.pvd"), 1e-9)
    sa = json.loads((a / "summary.json").read_text())["units"]["hf_walking"]["at_peak"]
    sb = json.loads((b / "summary.json").read_text())["units"]["hf_walking"]["at_peak"]
    assert sa == pytest.approx(sb, rel=1e-9)
