"""Sweeps: the sweep file and its cases, and real sweeps on a Dask LocalCluster.

The cluster tests share one 4-case sweep (2 worker processes, 2 coarse HF steps per case,
through the FMUs) and keep every case small; together they run well under two minutes on
an idle two-core machine.
"""

import json
import math
import sys

import numpy as np
import pytest

from fmus.config_io import parse_override
from orchestrator.results import read_csv
from orchestrator.sweep import (
    SweepError,
    headline,
    load_sweep,
    read_table,
    sweep_from_mapping,
    toml_value,
)

BASE = {
    "time.t_end": 0.1,
    "variants": ["hf"],
    "output.figures": False,
    "output.vtu": False,
}


def _toml(data: dict) -> str:
    lines = [f"scenario = {toml_value(data['scenario'])}"]
    for table in ("set", "vary"):
        if table in data:
            lines.append(f"[{table}]")
            lines += [f"{json.dumps(k)} = {toml_value(v)}" for k, v in data[table].items()]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- the file
def test_vary_cases_are_the_product_in_file_order():
    sw = sweep_from_mapping(
        {
            "scenario": "example2",
            "set": {"time.t_end": 0.1},
            "vary": {"mechanics.thickness": [10.0, 15.0, 20.0], "biology.c": [1e6, 2e6]},
        }
    )
    assert [c.id for c in sw.cases] == [f"c{i:03d}" for i in range(6)]
    assert [tuple(c.values.values()) for c in sw.cases] == [
        (t, c) for t in (10.0, 15.0, 20.0) for c in (1e6, 2e6)
    ]
    assert sw.varied == ("mechanics.thickness", "biology.c")
    # the overrides are --set strings that read back to the same values
    assert sw.cases[3].overrides == (
        "time.t_end=0.1",
        "mechanics.thickness=15.0",
        "biology.c=2000000.0",
    )
    for text in sw.cases[3].overrides:
        key, value = parse_override(text)
        assert value == {**sw.fixed, **sw.cases[3].values}[".".join(key)]


def test_nested_tables_are_dotted_keys():
    sw = sweep_from_mapping(
        {"scenario": "example2", "vary": {"geometry": {"femur": {"stem_length": [120.0, 150.0]}}}}
    )
    assert sw.varied == ("geometry.femur.stem_length",)


def test_latin_hypercube_is_seeded_stratified_and_log_scaled():
    data = {
        "scenario": "example2",
        "vary": {"mechanics.thickness": [10.0, 15.0]},
        "sample": {
            "n": 5,
            "seed": 3,
            "log": ["biology.c"],
            "ranges": {"biology.c": [1e5, 1e7], "biology.psi_ref": [0.008, 0.012]},
        },
    }
    sw = sweep_from_mapping(data)
    assert len(sw.cases) == 10  # 2 vary values x 5 points, the same points for each
    first = [c.values for c in sw.cases[:5]]
    assert [c.values["biology.psi_ref"] for c in sw.cases[5:]] == [
        v["biology.psi_ref"] for v in first
    ]
    c = np.array([v["biology.c"] for v in first])
    psi = np.array([v["biology.psi_ref"] for v in first])
    # one point in each of the n strata of every dimension (log10 for c)
    assert sorted(np.floor((np.log10(c) - 5.0) / 2.0 * 5).astype(int)) == [0, 1, 2, 3, 4]
    assert sorted(np.floor((psi - 0.008) / 0.004 * 5).astype(int)) == [0, 1, 2, 3, 4]
    assert sweep_from_mapping(data).cases == sw.cases  # seeded: the same sample again
    other = sweep_from_mapping({**data, "sample": {**data["sample"], "seed": 4}})
    assert other.cases != sw.cases


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"vary": {"mechanics.thickness": [10.0, -1.0]}}, r"case c001 \(mechanics\.thickness="),
        ({"vary": {"mechanics.thicknes": [10.0]}}, r"case c000.*unknown key 'mechanics\.thicknes'"),
        ({"vary": {"biology.c": 1e6}}, r"\[vary\] biology\.c: expected a non-empty list"),
        ({"vary": {"biology.c": []}}, r"\[vary\] biology\.c: expected a non-empty list"),
        ({"set": {"biology.c": 1.0}, "vary": {"biology.c": [1.0]}}, "both fixed and varied"),
        ({"sample": {"n": 0, "seed": 1, "ranges": {"biology.c": [1, 2]}}}, r"\.n: the number"),
        ({"sample": {"n": 2, "ranges": {"biology.c": [1, 2]}}}, r"\.seed: a seed"),
        ({"sample": {"n": 2, "seed": 1, "ranges": {"biology.c": [2, 1]}}}, "lo must be below"),
        (
            {"sample": {"n": 2, "seed": 1, "log": ["biology.c"], "ranges": {"biology.c": [0, 1]}}},
            "log-scale range needs lo > 0",
        ),
        ({"sweep": 1}, "unknown key 'sweep'"),
        # a fixed field of a varied table was dropped from every case
        (
            {"set": {"geometry.femur.stem_length": 120.0},
             "vary": {"geometry.femur": [{"neck_shaft_angle": 128.0}]}},
            r"'geometry\.femur\.stem_length' and the varied 'geometry\.femur' overlap",
        ),
        # 1e12 cases: a traceback (7 TiB) before, or an hour of checking
        (
            {"sample": {"n": 10**12, "seed": 1, "ranges": {"biology.c": [1, 2]}}},
            "more than the limit",
        ),
    ],
)  # fmt: skip
def test_bad_sweep_files_are_one_line_naming_the_case_and_key(data, match):
    with pytest.raises(SweepError, match=match) as info:
        sweep_from_mapping({"scenario": "example2", **data})
    assert "\n" not in str(info.value)


def test_scenario_path_is_read_from_the_sweep_files_folder(tmp_path):
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "mine.toml").write_text('name = "mine"\nvariants = ["hf"]\n')
    f = tmp_path / "sub" / "s.toml"
    f.write_text(_toml({"scenario": "mine.toml", "vary": {"biology.c": [1e6]}}))
    assert load_sweep(f).scenario == str((tmp_path / "sub" / "mine.toml").resolve())
    f.write_text('scenario = "nowhere.toml"\n')
    with pytest.raises(SweepError, match="'nowhere.toml' is no file"):
        load_sweep(f)


def test_headline_reads_zones_iterations_and_gruen_generically():
    summary = {
        "study": "growth",
        "units": {
            "fp": {
                "zones": {"zone2": {"final_rho": 500.0}, "zone4": {"final_rho": 400.0}},
                "iterations": {"mean": 5.5, "max": 9},
            }
        },
        "gruen": {"1": {"rho_fp": 900.0, "change_percent": -12.5}},
        "versions": {"numpy": "2"},
    }
    assert headline(summary) == {
        "fp.zone2.rho": 500.0,
        "fp.zone4.rho": 400.0,
        "fp.iterations_per_step": 5.5,
        "fp.iterations_max": 9.0,
        "gruen.1.rho_fp": 900.0,
        "gruen.1.change_percent": -12.5,
    }


# --------------------------------------------------------------------------- on a cluster
RESULT_COLUMNS = ("hf.zone1.rho", "hf.zone3.rho", "hf.iterations_per_step")


def _write_sweep(path, vary, fixed=None):
    path.write_text(_toml({"scenario": "example2", "set": {**BASE, **(fixed or {})}, "vary": vary}))
    return path


@pytest.fixture(scope="module")
def four(tmp_path_factory):
    """A complete 4-case sweep on a LocalCluster of 2 worker processes."""
    pytest.importorskip("distributed")
    from orchestrator.sweep_run import run_sweep

    d = tmp_path_factory.mktemp("sweep4")
    f = _write_sweep(
        d / "four.toml", {"mechanics.thickness": [10.0, 15.0], "biology.c": [5e5, 1e6]}
    )
    sweep = load_sweep(f)
    events = []
    # as after an FMU was loaded in this process: its resources/ (with copies of the
    # project packages) first on sys.path; the workers must not import from there
    fake = d / "fake_fmu"
    (fake / "resources" / "fmus").mkdir(parents=True)
    (fake / "modelDescription.xml").write_text("<fmiModelDescription/>\n")
    (fake / "resources" / "fmus" / "__init__.py").write_text(
        "raise ImportError('the copy of fmus inside an FMU was imported')\n"
    )
    sys.path.insert(0, str(fake / "resources"))
    try:
        result = run_sweep(sweep, d / "out", workers=2, progress=events.append)
    finally:
        sys.path.remove(str(fake / "resources"))
    return sweep, d / "out", result, events


@pytest.mark.fmu
def test_four_case_sweep_gathers_four_rows(four):
    sweep, out, result, events = four
    rows = read_table(out / "sweep.csv")
    assert [r["id"] for r in rows] == ["c000", "c001", "c002", "c003"]
    assert [r["status"] for r in rows] == ["complete"] * 4, [r["error"] for r in rows]
    assert [float(r["mechanics.thickness"]) for r in rows] == [10.0, 10.0, 15.0, 15.0]
    for r in rows:
        for col in (*RESULT_COLUMNS, "run_time_s", "wall_time_s"):
            assert math.isfinite(float(r[col])) and float(r[col]) > 0.0
    # the thicker slice carries the same load with less strain: less density
    by = {(float(r["mechanics.thickness"]), float(r["biology.c"])): r for r in rows}
    assert float(by[15.0, 1e6]["hf.zone1.rho"]) < float(by[10.0, 1e6]["hf.zone1.rho"])
    assert result.ran == ["c000", "c001", "c002", "c003"] and result.failed == []
    assert [e.kind for e in events] == ["start"] + ["case"] * 4 and events[0].workers == 2
    assert [e.done for e in events[1:]] == [1, 2, 3, 4]
    for cid in ("c000", "c003"):
        case = json.loads((out / "cases" / cid / "case.json").read_text())
        assert case["status"] == "complete"
        assert set(case["threads"].values()) == {"1"}  # one BLAS thread per worker
        assert (out / "cases" / cid / "state" / "hf.npz").is_file()
    workers = {
        json.loads((out / "cases" / c.id / "case.json").read_text())["worker"] for c in sweep.cases
    }
    assert len(workers) == 2  # both worker processes ran cases
    assert {p.name for p in (out / "figures").iterdir()} == {
        "sweep_mechanics.thickness.png",
        "sweep_biology.c.png",
    }


@pytest.mark.fmu
def test_a_case_equals_the_same_scenario_run_alone(four, tmp_path):
    from orchestrator.cli import main

    sweep, out, _, _ = four
    case = sweep.cases[1]
    argv = ["run", "example2", "--out", str(tmp_path / "alone"), "-q", "--no-figures"]
    for o in case.overrides:
        argv += ["--set", o]
    assert main(argv) == 0
    for name in ("zones.csv", "coupling.csv"):
        a = read_csv(out / "cases" / case.id / name)
        b = read_csv(tmp_path / "alone" / name)
        assert len(a) == len(b) > 0
        for ra, rb in zip(a, b, strict=True):
            for k, va in ra.items():
                if k.startswith("time_") or k == "residual_norms":
                    continue  # timings; the norms are compared through residual_last
                if isinstance(va, float):
                    assert va == pytest.approx(rb[k], rel=1e-9, abs=1e-12), (name, k)
                else:
                    assert va == rb[k], (name, k)
    assert (out / "cases" / case.id / "scenario.toml").read_text() == (
        tmp_path / "alone" / "scenario.toml"
    ).read_text()


@pytest.mark.fmu
def test_resume_after_a_complete_sweep_redoes_nothing(four):
    from orchestrator.sweep_run import run_sweep

    sweep, out, _, _ = four
    before = {
        c.id: (out / "cases" / c.id / "state" / "hf.npz").stat().st_mtime_ns for c in sweep.cases
    }
    table = (out / "sweep.csv").read_text()
    events = []
    result = run_sweep(sweep, out, resume=True, progress=events.append, figures=False)
    assert result.ran == [] and events == []  # no cluster started, no case run
    assert (out / "sweep.csv").read_text() == table
    assert before == {
        c.id: (out / "cases" / c.id / "state" / "hf.npz").stat().st_mtime_ns for c in sweep.cases
    }
    with pytest.raises(SweepError, match="holds a sweep already; continue it with --resume"):
        run_sweep(sweep, out, workers=1)


@pytest.mark.fmu
def test_dead_workers_and_failures_are_isolated_and_resume_finishes_the_table(four, tmp_path):
    """c000's worker dies once (retried elsewhere); c001 is interrupted by a worker death
    after its first step and its retry dies too (lost); c002 raises. Resume finishes both
    from their checkpoints, and the table equals the uninterrupted sweep's rows."""
    from orchestrator.sweep_run import run_sweep

    _, out4, _, _ = four
    f = _write_sweep(
        tmp_path / "s.toml",
        {"mechanics.thickness": [10.0, 15.0, 12.5]},
        # a checkpoint after every step: c001 is stopped after its first
        {"biology.c": 1e6, "output.checkpoint_interval": 0.0},
    )
    sweep = load_sweep(f)
    hooks = {"c000": "die_once", "c001": "interrupt:0", "c002": "raise"}
    out = tmp_path / "out"
    result = run_sweep(sweep, out, workers=2, hooks=hooks, figures=False)
    rows = {r["id"]: r for r in read_table(out / "sweep.csv")}
    assert rows["c000"]["status"] == "complete"
    assert rows["c001"]["status"] == "failed" and "KilledWorker" in rows["c001"]["error"]
    assert rows["c002"]["status"] == "failed"
    assert rows["c002"]["error"] == "RuntimeError: injected failure (test hook)"
    assert result.failed == ["c001", "c002"]
    ck = np.load(out / "cases" / "c001" / "state" / "hf.npz")
    assert int(ck["step"]) == 1 and not bool(ck["done"])  # interrupted after step 1 of 2

    result = run_sweep(sweep, out, resume=True, workers=2, figures=False)
    assert result.ran == ["c001", "c002"] and result.failed == []
    rows = {r["id"]: r for r in read_table(out / "sweep.csv")}
    assert [r["status"] for r in rows.values()] == ["complete"] * 3
    ref = {
        float(r["mechanics.thickness"]): r
        for r in read_table(out4 / "sweep.csv")
        if float(r["biology.c"]) == 1e6
    }
    for cid, thickness in (("c000", 10.0), ("c001", 15.0)):
        for col in RESULT_COLUMNS:
            assert float(rows[cid][col]) == pytest.approx(float(ref[thickness][col]), rel=1e-9)
    zones = read_csv(out / "cases" / "c001" / "zones.csv")
    assert [int(r["step"]) for r in zones if r["zone"] == "zone1"] == [0, 1, 2]


def test_an_invalid_case_is_refused_before_anything_runs(tmp_path):
    from orchestrator.cli import main

    f = _write_sweep(tmp_path / "bad.toml", {"mechanics.thickness": [10.0, -2.0]})
    with pytest.raises(SweepError, match=r"case c001 \(mechanics\.thickness=-2\.0\).*thickness"):
        load_sweep(f)
    assert main(["sweep", str(f), "--out", str(tmp_path / "out"), "-q"]) == 2
    assert not (tmp_path / "out").exists()


def test_the_shipped_implant_sweep_is_valid():
    sw = load_sweep("implant_stem")
    assert sw.varied == (
        "mechanics.materials.stem.E",
        "geometry.femur.stem_length",
        "loads.growth_step",
    )
    assert len(sw.cases) == 12
    assert {c.values["mechanics.materials.stem.E"] for c in sw.cases} == {
        110000.0,
        210000.0,
        18000.0,
    }


def test_an_unreachable_scheduler_is_one_line_and_writes_nothing(tmp_path):
    pytest.importorskip("distributed")
    from orchestrator.sweep_run import run_sweep

    sweep = load_sweep(_write_sweep(tmp_path / "s.toml", {"mechanics.thickness": [10.0]}))
    with pytest.raises(SweepError, match="--scheduler nonsense: no Dask scheduler answers"):
        run_sweep(sweep, tmp_path / "out", scheduler="nonsense")
    with pytest.raises(SweepError, match="give one of them"):
        run_sweep(sweep, tmp_path / "out", scheduler="tcp://127.0.0.1:8786", workers=2)
    assert not (tmp_path / "out").exists()


def test_table_is_csv_and_parquet_with_every_column(tmp_path):
    from orchestrator.sweep import Case, case_row, write_table

    cases = [
        Case(id="c000", values={"biology.c": 1e6}, overrides=("biology.c=1000000.0",)),
        Case(id="c001", values={"biology.c": 2e6}, overrides=("biology.c=2000000.0",)),
    ]
    summary = {
        "status": "complete",
        "run_time_s": 3.0,
        "units": {
            "hf": {"zones": {"zone1": {"final_rho": 500.0}}, "iterations": {"mean": 4.0, "max": 6}}
        },
    }
    rows = [
        case_row(cases[0], {"status": "complete", "wall_time_s": 4.0}, summary),
        case_row(
            cases[1], {"status": "failed", "error": "StudyError: x", "wall_time_s": None}, None
        ),
    ]
    paths = write_table(rows, ["biology.c"], tmp_path)
    table = read_table(tmp_path / "sweep.csv")
    assert list(table[0]) == [
        "id",
        "biology.c",
        "status",
        "error",
        "hf.zone1.rho",
        "hf.iterations_per_step",
        "hf.iterations_max",
        "run_time_s",
        "wall_time_s",
    ]
    assert table[0]["hf.zone1.rho"] == "500.0" and table[1]["hf.zone1.rho"] == ""
    assert table[1]["error"] == "StudyError: x" and table[1]["wall_time_s"] == ""
    pq = pytest.importorskip("pyarrow.parquet")
    assert paths[-1].name == "sweep.parquet"
    back = pq.read_table(paths[-1]).to_pylist()
    assert back[0]["hf.zone1.rho"] == 500.0 and back[1]["status"] == "failed"
    assert back[1]["hf.zone1.rho"] is None


def test_a_resume_with_a_changed_scenario_file_is_refused(tmp_path):
    """Before: the cases not yet run took the edited file, and the table mixed two models."""
    from orchestrator.sweep_run import _check_dir, _start_dir

    (tmp_path / "my.toml").write_text('name = "mine"\nvariants = ["hf"]\n')
    f = tmp_path / "s.toml"
    f.write_text(_toml({"scenario": "my.toml", "vary": {"biology.c": [9e5, 1e6]}}))
    sweep, out = load_sweep(f), tmp_path / "out"
    _start_dir(out, sweep)
    _check_dir(out, sweep, resume=True)  # unchanged: fine
    (tmp_path / "my.toml").write_text('name = "mine"\nvariants = ["fp"]\n')
    with pytest.raises(SweepError, match="the scenario .* changed since the sweep"):
        _check_dir(out, load_sweep(f), resume=True)
