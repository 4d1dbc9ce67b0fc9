"""Load histories: growth steps, activity curves (peaks, period, double peak), CSV reader."""

from __future__ import annotations

import numpy as np
import pytest

from mechanics.activities import (
    GAIT_KNOTS,
    PEAK_PERCENT_BW,
    LoadConfig,
    LoadCurveError,
    load_at,
    peak_force,
    peak_time,
    read_load_csv,
)


def test_growth_load_reaches_1850_N_in_7_steps_of_250_N():
    cfg = LoadConfig(kind="growth")
    t = np.array([0.0, 0.05, 0.1, 0.1001, 0.5, 1.0, 1.0001, 2.5, 6.0, 6.0001, 7.0, 9.0])
    f, a = load_at(t, cfg)
    expect = [0, 50, 100, 350, 350, 350, 600, 850, 1600, 1850, 1850, 1850]
    assert np.allclose(f, expect)
    assert np.all(a == -90.0)
    levels = np.unique(load_at(np.arange(0.15, 7.0, 0.05), cfg)[0])
    assert np.allclose(np.diff(levels), 250.0) and len(levels) == 7


def test_growth_step_ramp_is_continuous():
    cfg = LoadConfig(kind="growth", growth_step_ramp=0.05)
    f, _ = load_at(np.linspace(0, 7, 70001), cfg)
    assert np.max(np.abs(np.diff(f))) < 1.0
    assert f[-1] == pytest.approx(1850.0)


@pytest.mark.parametrize("kind", ["walking", "stairs_up", "stairs_down"])
def test_activity_curves_have_the_published_peak_and_period(kind):
    bw = 800.0
    cfg = LoadConfig(kind=kind, body_weight=bw)
    t = np.linspace(0.0, cfg.period, 14901)
    f, ang = load_at(t, cfg)
    assert f.max() == pytest.approx(PEAK_PERCENT_BW[kind] * bw / 100.0, rel=1e-9)
    assert peak_force(cfg) == pytest.approx(f.max())
    assert load_at(peak_time(cfg), cfg)[0] == pytest.approx(f.max())
    assert np.allclose(load_at(t + 3 * cfg.period, cfg)[0], f)  # periodic, period 1.49 s
    assert cfg.period == 1.49
    assert f.min() > 0.0 and np.all(ang == -90.0)
    # double peak of stance: two local maxima above 150 %BW with a valley in between
    g = f / bw * 100
    peaks = np.flatnonzero((g[1:-1] > g[:-2]) & (g[1:-1] >= g[2:]) & (g[1:-1] > 150)) + 1
    assert len(peaks) == 2
    assert g[peaks[0] : peaks[1]].min() < min(g[peaks]) - 15
    assert t[peaks[1]] < 0.6 * cfg.period  # both in stance
    assert g[int(0.8 * len(g))] < 40  # swing


def test_stairs_peaks_order_and_published_values():
    assert PEAK_PERCENT_BW == {"walking": 238.0, "stairs_up": 251.0, "stairs_down": 260.0}
    for kind in GAIT_KNOTS:
        assert max(v for _, v in GAIT_KNOTS[kind]) == PEAK_PERCENT_BW[kind]


def test_angle_parameter_and_scalar_or_array_input():
    cfg = LoadConfig(kind="constant", constant_force=500.0, angle_deg=-80.0)
    f, a = load_at(0.3, cfg)
    assert isinstance(f, float) and f == 500.0 and a == -80.0
    f, a = load_at(np.zeros((2, 3)), cfg)
    assert f.shape == (2, 3) and a.shape == (2, 3)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"kind": "running"}, "kind"),
        ({"body_weight": -1.0}, "body_weight"),
        ({"period": 0.0}, "period"),
        ({"kind": "csv"}, "csv_file"),
        ({"csv_units": "kN"}, "csv_units"),
        ({"growth_steps": -2}, "growth_steps"),
        ({"angle_deg": float("nan")}, "angle_deg"),
    ],
)
def test_load_config_rejects_bad_values(kwargs, match):
    with pytest.raises(LoadCurveError, match=match):
        LoadConfig(**kwargs)


def write(tmp_path, text, name="load.csv"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_csv_with_components_and_percent_bw(tmp_path):
    p = write(
        tmp_path,
        "# OrthoLoad-style export\nTime,Fx,Fy,Fz\n"
        "0.0,-30,10,-200\n0.5,-60,20,-300\n1.0,-30,10,-200\n",
    )
    tab = read_load_csv(p)
    assert np.allclose(tab.force[1], np.sqrt(60**2 + 20**2 + 300**2))
    cfg = LoadConfig(kind="csv", csv_file=str(p), csv_units="%BW", body_weight=700.0)
    f, a = load_at(np.array([0.25, 1.25]), cfg)
    mid = 0.5 * (tab.force[0] + tab.force[1]) * 7.0
    assert np.allclose(f, mid)  # interpolated, and periodic over the 1 s span
    assert np.all(a == -90.0)
    cfg = LoadConfig(kind="csv", csv_file=str(p), csv_direction=True)
    f, a = load_at(0.5, cfg)
    assert f == pytest.approx(np.hypot(60, 300))
    assert a == pytest.approx(np.degrees(np.arctan2(-300, -60)))


def test_csv_resultant_tab_separated(tmp_path):
    p = write(tmp_path, "t\tF\n0\t100\n1\t300\n", "load.txt")
    cfg = LoadConfig(kind="csv", csv_file=str(p))
    assert load_at(0.5, cfg)[0] == pytest.approx(200.0)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty"),
        ("# only a comment\n", "empty"),
        ("0,1,2\n1,2,3\n", "line 1: expected a header"),
        ("Fx,Fy,Fz\n1,2,3\n2,3,4\n", "no time column"),
        ("time,Fx,Fz\n0,1,2\n1,2,3\n", "need a resultant column"),
        ("time,F\n0,100\n0.5,abc\n", "line 3: column 'f': 'abc' is not a number"),
        ("time,F\n0,100\n0.5,200,3\n", "line 3: 3 fields, expected 2"),
        ("time,F\n0,100\n\n0.5,200\n0.5,300\n", "line 5: time 0.5 is not greater"),
        ("time,F\n0,100\n0.5,inf\n", "line 3: column 'f': 'inf' is not finite"),
        ("time,F\n0,100\n", "1 data row"),
    ],
)
def test_csv_reader_rejects_malformed_files_with_a_clear_message(tmp_path, text, match):
    p = write(tmp_path, text)
    with pytest.raises(LoadCurveError, match=match) as exc:
        read_load_csv(p)
    assert "load.csv" in str(exc.value)


def test_csv_reader_missing_file(tmp_path):
    with pytest.raises(LoadCurveError, match="does not exist"):
        read_load_csv(tmp_path / "nope.csv")
    with pytest.raises(LoadCurveError, match="does not exist"):
        load_at(0.0, LoadConfig(kind="csv", csv_file=str(tmp_path / "nope.csv")))


def test_csv_direction_needs_components(tmp_path):
    p = write(tmp_path, "time,F\n0,100\n1,200\n")
    with pytest.raises(LoadCurveError, match="Fx and Fz"):
        load_at(0.2, LoadConfig(kind="csv", csv_file=str(p), csv_direction=True))


def test_growth_jumps_do_not_move_with_round_off_of_the_time_grid():
    from mechanics.activities import LoadConfig, growth_force

    cfg = LoadConfig(kind="growth")
    grid = np.arange(141) * 0.05  # 20 * 0.05 = 1.0000000000000002
    f = growth_force(grid, cfg)
    assert f[20] == 350.0 and f[21] == 600.0  # t = 1 is still the 350 N step
    assert f[120] == 1600.0 and f[121] == 1850.0
    np.testing.assert_array_equal(growth_force(np.array([1.0 - 1e-12, 1.0 + 1e-12]), cfg), 350.0)
