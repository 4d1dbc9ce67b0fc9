"""Scenarios: shipped files load, overrides apply, bad keys are named, round trip."""

import re
import tomllib
from pathlib import Path

import pytest

from mechanics.config import CORTICAL, SPONGY, TI6AL4V, NeoHookeanBone, SaintVenantKirchhoff
from orchestrator.scenario import (
    ConfigError,
    load_scenario,
    scenario_from_mapping,
    scenario_to_toml,
    shipped_scenarios,
)


def test_shipped_examples_load():
    assert {"example1", "example2"} <= set(shipped_scenarios())
    ex2 = load_scenario()  # default
    assert ex2.name == "example2" and ex2.study == "growth"
    assert ex2.geometry.homogeneous and ex2.variants == ("hf", "fp")
    assert ex2.time.n_steps == 140
    ex1 = load_scenario("example1")
    assert ex1.study == "activities" and ex1.time.n_steps == 149


def test_overrides_apply_and_types_are_checked():
    sc = load_scenario("example2", ["coupling.scheme=jacobi", "time.dt=0.1", "biology.c=2e6"])
    assert sc.coupling.scheme == "jacobi" and sc.time.dt == 0.1 and sc.biology.c == 2e6
    with pytest.raises(ConfigError, match=r"biology\.c: expected a number"):
        load_scenario("example2", ["biology.c=fast"])
    with pytest.raises(ConfigError, match=r"'biology\.cc'"):
        load_scenario("example2", ["biology.cc=1"])
    with pytest.raises(ConfigError, match=r"'geometri'"):
        load_scenario("example2", ["geometri.size=paper"])


def test_bad_values_are_named():
    with pytest.raises(ConfigError, match=r"geometry"):
        load_scenario("example2", ["geometry.size=huge"])
    with pytest.raises(ConfigError, match=r"variants"):
        load_scenario("example2", ['variants=["hf", "xx"]'])
    with pytest.raises(ConfigError, match="no such file"):
        load_scenario("no/such/file.toml")


def test_bone_constants_are_given_once():
    sc = load_scenario("example2", ["biology.n=1.5", "biology.rho_ref=900"])
    bone = sc.mechanics.materials["bone"]
    assert isinstance(bone, NeoHookeanBone) and bone.n == 1.5 and bone.rho_ref == 900
    with pytest.raises(ConfigError, match=r"mechanics\.materials\.bone.*give them once"):
        scenario_from_mapping(
            {"mechanics": {"materials": {"bone": {"lam": 1.0, "mu": 1.0, "n": 3.0}}}}
        )


def test_malformed_toml_is_reported(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text("[time\nt_end = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(p)


def test_round_trip_through_toml(tmp_path):
    sc = load_scenario("example2", ["coupling.scheme=jacobi"])
    text = scenario_to_toml(sc)
    assert scenario_from_mapping(tomllib.loads(text)) == sc
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert load_scenario(p) == sc


def test_shortened_run_keeps_only_the_output_times_it_contains():
    sc = load_scenario("example2", ["time.t_end=1.0"])
    assert sc.time.t_end == 1.0 and sc.time.output_times == (1.0,)
    with pytest.raises(ConfigError, match="outside the run"):
        load_scenario("example2", ["time.t_end=1.0", "time.output_times=[2.0]"])


def test_one_material_field_override_keeps_the_other_materials():
    base = load_scenario("example2").mechanics.materials
    sc = load_scenario("example2", ["mechanics.materials.stem.E=210000.0"])
    mats = sc.mechanics.materials
    assert mats["stem"].E == 210000.0 and mats["stem"].nu == base["stem"].nu
    assert {k: v for k, v in mats.items() if k != "stem"} == {
        k: v for k, v in base.items() if k != "stem"
    }
    # a scenario that lists its own materials keeps them; the overridden region is filled
    own = {"mechanics": {"materials": {"bone": {"lam": 100.0, "mu": 50.0}}}}
    sc = load_scenario(own, ["mechanics.materials.stem.E=15000.0"])
    assert sc.mechanics.materials["bone"].lam == 100.0
    assert sc.mechanics.materials["stem"].E == 15000.0
    with pytest.raises(ConfigError, match=r"mechanics\.materials\.stem\.Young"):
        load_scenario("example2", ["mechanics.materials.stem.Young=1.0"])


def test_dotted_material_override_merges_into_the_table():
    sc = load_scenario("example2", ["mechanics.materials.bone.mu=6000"])
    mats = sc.mechanics.materials
    assert mats["bone"] == NeoHookeanBone(lam=CORTICAL.lam, mu=6000.0, n=2.0, rho_ref=800.0)
    assert mats["spongy"] == SPONGY and mats["stem"] == TI6AL4V  # the others keep theirs
    sc = load_scenario(
        "example2", ["geometry.homogeneous=false", "mechanics.materials.cortical.mu=6000"]
    )
    assert sc.mechanics.materials["cortical"].mu == 6000.0
    # a region the femurs do not have: it would change nothing
    with pytest.raises(ConfigError, match=r"materials\.cortical is changed, but the femurs"):
        load_scenario("example2", ["mechanics.materials.cortical.mu=6000"])
    with pytest.raises(ConfigError, match=r"only the femur with prosthesis"):
        load_scenario("example2", ["variants=['hf']", "mechanics.materials.stem.E=2e5"])
    with pytest.raises(ConfigError, match=r"materials\.Stem: no such region"):
        load_scenario("example2", ["mechanics.materials.Stem={E=1.0, nu=0.3}"])
    sc = load_scenario("example2", ["mechanics.materials.stem.E=417000.0", "biology.n=1.5"])
    assert sc.mechanics.materials["stem"] == SaintVenantKirchhoff(E=417000.0, nu=TI6AL4V.nu)
    assert sc.mechanics.materials["bone"].n == 1.5  # carried from [biology] as before
    # a table of another kind replaces the region's material (an implant may take either
    # law; a bone region needs the density-weighted one, refused when the scenario is read)
    sc = load_scenario("example2", ["mechanics.materials.stem={lam=50000.0, mu=30000.0}"])
    stem = sc.mechanics.materials["stem"]
    assert isinstance(stem, NeoHookeanBone) and (stem.lam, stem.mu) == (50000.0, 30000.0)
    with pytest.raises(
        ConfigError, match=r"mechanics: bone region 'bone' needs a NeoHookeanBone material"
    ):
        load_scenario("example2", ["mechanics.materials.bone={E=1000.0, nu=0.3}"])
    with pytest.raises(ConfigError, match=r"mechanics\.materials\.bone.*NeoHookeanBone\.mu"):
        load_scenario("example2", ["mechanics.materials.bone.mu=-1"])


@pytest.mark.parametrize(
    "override, message",
    [
        ("biology.rho_ref=0", r"biology: rho_ref = 0\.0 must be positive"),
        ("biology.n=-3", r"biology: n = -3\.0 must be >= 0"),
        ("biology.rho_ref=-5", r"biology: rho_ref"),
        ("biology.n=nan", r"biology\.n: NaN"),
    ],
)
def test_bad_biology_constants_are_named_as_biology(override, message):
    with pytest.raises(ConfigError, match=message) as exc:
        load_scenario("example2", [override])
    assert "mechanics.materials" not in str(exc.value)


def _documented_overrides() -> list[str]:
    """Every concrete ``--set KEY=VALUE`` in the README, the docs and ``run --help``.

    docs/reliability.md is left out: it shows mistakes and what they give.
    """
    import contextlib
    import io

    from orchestrator.cli import main

    root = Path(__file__).resolve().parents[1]
    docs = [p for p in sorted((root / "docs").glob("*.md")) if p.name != "reliability.md"]
    texts = [p.read_text() for p in [root / "README.md", *docs]]
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):
        main(["run", "--help"])
    texts.append(buf.getvalue())
    pat = re.compile(r"--set[ =](?:'([^']*)'|\"([^\"]*)\"|([^\s`'\]),]+))")
    found = set()
    for text in texts:
        for m in pat.finditer(" ".join(text.split())):  # help text wraps lines
            item = next(g for g in m.groups() if g is not None)
            key, _, value = item.partition("=")
            if key.upper() == key or key == "key" or value in ("", "...") or value.isupper():
                continue  # a placeholder (KEY=VALUE, coupling.reuse=R)
            found.add(item)
    return sorted(found)


def test_every_documented_override_is_accepted():
    found = _documented_overrides()
    assert {"time.t_end=2", "geometry.size=medium", "mechanics.materials.bone.mu=6000"} <= set(
        found
    )
    for item in found:
        load_scenario("example2", [item])  # raises ConfigError naming the key otherwise


def test_a_missing_required_key_is_named(tmp_path):
    p = tmp_path / "no_dt.toml"
    p.write_text('name = "x"\n[time]\nt_end = 1.0\n')
    with pytest.raises(ConfigError, match=r"missing required key 'time\.dt' in \[time\]"):
        load_scenario(p)
    with pytest.raises(ConfigError, match=r"missing required key 'time\.t_end'"):
        load_scenario("example2", ["time={dt=0.1}"])


@pytest.mark.parametrize("name", ["../../escaped", "", ".", "a/b"])
def test_a_name_that_is_no_plain_folder_name_is_refused(name):
    with pytest.raises(ConfigError, match="must be a plain folder name"):
        load_scenario("example2", [f'name="{name}"'])
