"""The clinical read-out of a growth study: the FP from the HF's adapted density, gruen.csv,
the summary's "gruen" and "landmarks", the DEXA figure.

In process, coarse meshes, example 2 with a constant head load, t in [0, 0.3] (six steps
per femur); the FMU path of the same run is the slow test at the end.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mechanics.regions import LANDMARKS
from orchestrator.clinical import GRUEN_COLUMNS, FemurReadout
from orchestrator.results import read_csv
from orchestrator.scenario import ConfigError, load_scenario
from orchestrator.study import run_study

SHORT = [
    'loads.kind="constant"',
    "loads.constant_force=1850.0",
    "time.t_end=0.3",
    "time.output_times=[0.1, 0.3]",
]
ADAPTED = [*SHORT, 'fp_initial="hf_adapted"']


@pytest.fixture(scope="module")
def adapted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("clinical") / "run"
    run_study(load_scenario("example2", ADAPTED), out, in_process=True, jobs=2)
    return out


def test_fp_initial_is_checked():
    with pytest.raises(ConfigError, match="fp_initial"):
        load_scenario("example2", ['fp_initial="post_op"'])
    with pytest.raises(ConfigError, match=r"variants = \['hf', 'fp'\]"):
        load_scenario("example2", ['fp_initial="hf_adapted"', 'variants=["fp"]'])
    with pytest.raises(ConfigError, match="study = 'growth'"):
        load_scenario("example1", ['fp_initial="hf_adapted"'])


def test_fp_starts_from_the_hf_adapted_density(adapted):
    """The FP's step-0 density is the HF's final one carried over, mass-conserving."""
    from mechanics.geometry import load_geometry

    sc = load_scenario("example2", ADAPTED)
    zones = read_csv(adapted / "zones.csv")
    fp0 = [r for r in zones if r["femur"] == "fp" and r["step"] == 0]
    assert fp0 and all(abs(r["rho"] - sc.biology.rho_ref) > 1.0 for r in fp0)
    with np.load(adapted / "state" / "hf.npz") as z:
        rho_hf = np.array(z["rho"])
    hf = FemurReadout(load_geometry(sc.geometry_for("hf")), sc.geometry.femur)
    fp = FemurReadout(load_geometry(sc.geometry_for("fp")), sc.geometry.femur)
    from orchestrator.clinical import fp_initial_density

    rho_fp0 = fp_initial_density(hf.tmesh, hf.nodes, rho_hf, fp.tmesh, fp.nodes)
    # the Gruen zones of the FP at t = 0 hold the HF's zone densities (the baseline)
    rows0 = [r for r in read_csv(adapted / "gruen.csv") if r["t"] == 0.0]
    assert [r["zone"] for r in rows0] == list(range(1, 8))
    for r in rows0:
        assert abs(r["change_percent"]) < 0.5, r
    got = fp.gruen_means(fp.full(rho_fp0))
    np.testing.assert_allclose([r["rho_fp"] for r in rows0], [got[z] for z in range(1, 8)])


def test_gruen_csv_has_every_zone_at_every_output_time(adapted):
    rows = read_csv(adapted / "gruen.csv")
    header = (adapted / "gruen.csv").read_text().splitlines()[0].split(",")
    assert tuple(header) == GRUEN_COLUMNS
    times = sorted({r["t"] for r in rows})
    np.testing.assert_allclose(times, [0.0, 0.1, 0.3])
    for t in times:
        assert [r["zone"] for r in rows if r["t"] == t] == list(range(1, 8))
    for r in rows:
        want = 100.0 * (r["rho_fp"] - r["rho_hf"]) / r["rho_hf"]
        assert r["change_percent"] == pytest.approx(want, rel=1e-12)
    # the baseline is the HF's final density: the same in every row of a zone
    for z in range(1, 8):
        assert len({r["rho_hf"] for r in rows if r["zone"] == z}) == 1
    # stress shielding: the proximal zones lose bone against the baseline, zone 4 does not
    last = {r["zone"]: r["change_percent"] for r in rows if r["t"] == times[-1]}
    assert last[1] < -2.0 and last[2] < -2.0 and last[6] < -2.0
    assert last[4] > last[1]


def test_summary_has_gruen_and_landmarks(adapted):
    s = json.loads((adapted / "summary.json").read_text())
    assert s["status"] == "complete"
    g = s["gruen"]
    assert g["reference"] == "hf_adapted" and g["t"] == pytest.approx(0.3)
    last = {r["zone"]: r for r in read_csv(adapted / "gruen.csv") if r["t"] == g["t"]}
    for z in range(1, 8):
        assert g["zones"][str(z)]["change_percent"] == pytest.approx(last[z]["change_percent"])
    lm = s["landmarks"]
    assert list(lm["hf"]) == list(LANDMARKS) and list(lm["fp"]) == list(LANDMARKS)
    assert all(isinstance(v, float) and 0.0 < v < 2100.0 for v in lm["hf"].values())
    for gone in ("head", "principal_compressive", "wards_triangle"):
        assert lm["fp"][gone] is None  # implant or resected on the FP
    # the diaphyseal cortex is denser than the canal on the adapting HF
    assert lm["hf"]["medial_cortex"] > lm["hf"]["canal"]


def test_the_dexa_figure_is_drawn(adapted):
    from orchestrator.plots import make_figures

    made = make_figures(adapted)
    png = adapted / "figures" / "gruen_dexa.png"
    assert png in made
    assert png.is_file() and png.stat().st_size > 20_000


@pytest.mark.parametrize("kind", ["adapted", "uniform"])
def test_without_the_paraview_series_the_readout_is_at_the_end(adapted, tmp_path, kind):
    from orchestrator.plots import make_figures

    with_vtu = adapted
    if kind == "uniform":
        with_vtu = tmp_path / "with"
        run_study(load_scenario("example2", SHORT), with_vtu, in_process=True, jobs=1)
    out = tmp_path / "without"
    extra = ADAPTED if kind == "adapted" else SHORT
    s = run_study(
        load_scenario("example2", [*extra, "output.vtu=false"]), out, in_process=True, jobs=1
    )
    assert not (out / "vtu").exists() and not list(out.glob("*.pvd"))
    ref = json.loads((with_vtu / "summary.json").read_text())
    assert (
        s["gruen"]["t"] == pytest.approx(0.3)
        and s["gruen"]["reference"] == ref["gruen"]["reference"]
    )
    for z in range(1, 8):
        for k in ("rho_hf", "rho_fp", "change_percent"):
            assert s["gruen"]["zones"][str(z)][k] == pytest.approx(
                ref["gruen"]["zones"][str(z)][k], rel=1e-9
            )
    for v in ("hf", "fp"):
        for name, val in ref["landmarks"][v].items():
            got = s["landmarks"][v][name]
            assert got is val is None or got == pytest.approx(val, rel=1e-9), name
    rows = read_csv(out / "gruen.csv")
    assert sorted({r["t"] for r in rows}) == [0.0, pytest.approx(0.3)]  # the start and the end
    made = {p.name for p in make_figures(out)}
    assert "gruen_dexa.png" in made and "density_maps.png" not in made  # no field to map


def test_uniform_start_compares_the_femurs_at_the_same_time(tmp_path):
    out = tmp_path / "run"
    sc = load_scenario("example2", [*SHORT, "time.t_end=0.1", "time.output_times=[0.1]"])
    s = run_study(sc, out, in_process=True, jobs=1)
    rows = read_csv(out / "gruen.csv")
    assert s["gruen"]["reference"] == "hf_same_time"
    at0 = [r for r in rows if r["t"] == 0.0]
    assert all(r["rho_hf"] == r["rho_fp"] == sc.biology.rho_ref for r in at0)
    hf_zone = {r["zone"]: r["rho_hf"] for r in rows if r["t"] == pytest.approx(0.1)}
    assert len(set(hf_zone.values())) == 7  # the HF's own zone densities at t = 0.1


def test_fp_without_the_hf_result_is_a_clear_error(tmp_path):
    from orchestrator.study import StudyError
    from orchestrator.study_run import _Run

    run = _Run(
        load_scenario("example2", ADAPTED),
        tmp_path / "run",
        in_process=True,
        progress=None,
        resumed=False,
        fail_after=None,
    )

    class _Fp:
        variant = "fp"

    with pytest.raises(StudyError, match="HF has not finished"):
        run.initial_density(_Fp())


@pytest.mark.slow
@pytest.mark.fmu
def test_fmu_path_gives_the_in_process_readout(adapted, tmp_path):
    out = tmp_path / "run"
    run_study(load_scenario("example2", ADAPTED), out, in_process=False, jobs=2)
    a = read_csv(adapted / "gruen.csv")
    b = read_csv(out / "gruen.csv")
    assert len(a) == len(b)
    np.testing.assert_allclose([r["rho_fp"] for r in b], [r["rho_fp"] for r in a], rtol=1e-7)


def test_clinical_scenario_starts_the_fp_from_the_adapted_hf():
    assert load_scenario("clinical").fp_initial == "hf_adapted"
    # the HF alone is still a valid run of the clinical scenario (nothing to map)
    assert load_scenario("clinical", ['variants=["hf"]']).variants == ("hf",)
    with pytest.raises(ConfigError, match=r"variants = \['hf', 'fp'\]"):
        load_scenario("clinical", ['variants=["fp"]'])


def test_readout_prepared_ahead_is_kept_and_equals_a_fresh_one():
    import threading

    from mechanics.geometry import load_geometry
    from orchestrator.clinical import femur_readout, prepare_readout

    sc = load_scenario("example2", SHORT)
    ahead = threading.Thread(target=prepare_readout, args=(sc,))
    ahead.start()
    got = femur_readout(sc, "fp")  # waits for the thread's, or computes it first
    ahead.join()
    assert femur_readout(sc, "fp") is got
    fresh = FemurReadout(load_geometry(sc.geometry_for("fp")), sc.geometry.femur)
    rho = np.random.default_rng(0).uniform(200.0, 1800.0, fresh.tmesh.mesh.p.shape[1])
    assert np.array_equal(got.nodes, fresh.nodes)
    assert got.gruen_means(rho) == fresh.gruen_means(rho)
    assert got.landmark_means(rho) == fresh.landmark_means(rho)


def test_the_readout_ends_at_the_end_of_the_run_with_or_without_the_series(tmp_path):
    """Output times that end before t_end: the read-out's last row is the end (from the
    final checkpoint), as without the ParaView series; before, the summary's Gruen changes
    were those of the last output time with the series and of the end without it."""
    runs = {}
    for vtu in ("true", "false"):
        out = tmp_path / vtu
        sc = load_scenario(
            "example2",
            [*ADAPTED[:3], 'fp_initial="hf_adapted"', "time.output_times=[0.1]",
             f"output.vtu={vtu}"],
        )  # fmt: skip
        runs[vtu] = run_study(sc, out, in_process=True, jobs=1)["gruen"]
        ts = sorted({r["t"] for r in read_csv(out / "gruen.csv")})
        assert ts[-1] == pytest.approx(0.3)
    assert runs["true"]["t"] == runs["false"]["t"] == pytest.approx(0.3)
    for z, row in runs["true"]["zones"].items():
        assert row["change_percent"] == pytest.approx(
            runs["false"]["zones"][z]["change_percent"], abs=1e-7
        )
