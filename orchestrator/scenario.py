"""Scenarios: one TOML file that configures everything, read by everyone.

A scenario composes the configuration dataclasses that each part owns:

===========  ====================================================  ==============
TOML table   dataclass                                             owner
===========  ====================================================  ==============
[geometry]   :class:`mechanics.geometry.GeometryConfig`            mechanics
[mechanics]  :class:`mechanics.config.MechanicsConfig`             mechanics
[biology]    :class:`biology.params.BiologyParams`                 biology
[loads]      :class:`mechanics.activities.LoadConfig`              mechanics
[time]       :class:`orchestrator.coupling_config.TimeConfig`      orchestrator
[coupling]   :class:`orchestrator.coupling_config.CouplingConfig`  orchestrator
[output]     :class:`OutputConfig`                                 orchestrator
===========  ====================================================  ==============

plus top-level keys ``name``, ``description``, ``study`` (``"growth"``: the
coupled density evolution of example 2; ``"activities"``: mechanics only over
load cycles, example 1), ``variants`` (femurs to run, ``"hf"`` and/or ``"fp"``;
``geometry.variant`` is then set per femur), ``activities`` (load curves of
an activities study) and ``fp_initial`` (growth study: the FP's initial density,
``"uniform"`` = ``biology.rho_ref`` as in the paper's example 2, or ``"hf_adapted"`` =
the healthy femur's adapted density carried onto the FP's bone, the pre-operative
bone a DEXA follow-up starts from; the HF then runs first; see
:mod:`orchestrator.clinical`).

The CLI, the FMU builder, the master and the monolithic reference all take a
:class:`Scenario`; no constant is typed twice. The bone exponent ``n`` and
reference density ``rho_ref`` are given once, in ``[biology]``, and carried into
every bone material of ``[mechanics.materials]`` (stating them differently
there is an error).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Literal

from biology.params import BiologyParams
from fmus.config_io import (
    ConfigError,
    apply_override,
    from_mapping,
    parse_override,
    to_mapping,
    toml_dumps,
    toml_loads,
)
from mechanics.activities import LoadConfig
from mechanics.config import MechanicsConfig, NeoHookeanBone, default_materials
from mechanics.geometry import GeometryConfig

from .coupling_config import CouplingConfig, TimeConfig

__all__ = [
    "ConfigError",
    "OutputConfig",
    "Scenario",
    "load_scenario",
    "scenario_from_mapping",
    "scenario_to_toml",
    "shipped_scenarios",
]

ACTIVITIES = ("walking", "stairs_up", "stairs_down")


@dataclass(frozen=True, kw_only=True)
class OutputConfig:
    """What a run writes besides ``zones.csv``, ``coupling.csv`` and ``summary.json``.

    Parameters
    ----------
    vtu
        Write a ParaView time series (VTU files and a ``.pvd``) at the output times.
        False: no series (and, in a growth study through the FMUs, no FMU result files,
        which carry its fields; an activity study still reads its load peaks' stresses
        from them). The Gruen read-out is then at the start and the end (from the final
        checkpoints) and the figures that map fields (the density maps, the stress map of
        example 1) are left out.
    figures
        Draw the figures (PNG) at the end of the run.
    checkpoint_interval
        Seconds of wall time between a unit's checkpoints (``state/<unit>.npz``, what
        ``--resume`` continues from): a finished step writes one when this much time has
        passed since the last, and always the first and last step of a unit and, in a run in
        one process, the step at which Ctrl-C stops it. 0: after every step. The rows of every
        step are written either way; a run killed outright (SIGKILL, power loss) redoes on
        resume at most about this much time of steps, with the same results. Default 1.0:
        at paper size serializing the FMU states after every step costs 2-3 s of a
        1.5-minute run.
    """

    vtu: bool = True
    figures: bool = True
    checkpoint_interval: float = 1.0

    def __post_init__(self) -> None:
        ci = self.checkpoint_interval
        if (
            isinstance(ci, bool)
            or not isinstance(ci, (int, float))
            or not (math.isfinite(ci) and ci >= 0)
        ):
            raise ConfigError(
                f"output.checkpoint_interval: {ci!r} must be a number of seconds >= 0 "
                "(0: a checkpoint after every step)"
            )


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """A whole study: model, loads, time, coupling and outputs (see the module docstring)."""

    name: str = "custom"
    description: str = ""
    study: Literal["growth", "activities"] = "growth"
    variants: tuple[str, ...] = ("hf", "fp")
    activities: tuple[str, ...] = ACTIVITIES
    fp_initial: Literal["uniform", "hf_adapted"] = "uniform"
    geometry: GeometryConfig = field(default_factory=lambda: GeometryConfig(homogeneous=True))
    mechanics: MechanicsConfig = field(default_factory=MechanicsConfig)
    biology: BiologyParams = field(default_factory=BiologyParams)
    loads: LoadConfig = field(default_factory=LoadConfig)
    time: TimeConfig = field(default_factory=lambda: TimeConfig(t_end=7.0, dt=0.05))
    coupling: CouplingConfig = field(default_factory=CouplingConfig)
    output: OutputConfig = field(default_factory=OutputConfig)

    def _check_material_regions(self) -> None:
        """Refuse a material for a region none of the scenario's meshes has.

        Such a value would change nothing (``mechanics.materials.cortical.mu`` on a
        homogeneous femur, whose bone is the one region ``bone``), or names no region at
        all (a typo).
        """
        from mechanics.config import default_materials

        defaults = default_materials()
        for region in self.mechanics.materials:
            if region not in defaults:
                raise ConfigError(
                    f"mechanics.materials.{region}: no such region (the regions: "
                    f"{', '.join(defaults)})"
                )
        if self.geometry.mesh_file:
            return  # the regions are those of the user's mesh
        here = {"bone"} if self.geometry.homogeneous else {"cortical", "spongy"}
        if "fp" in self.variants:
            here |= {"stem", "head"}

        def law(m):  # the law's own constants (bone: n and rho_ref come from [biology])
            return (type(m), getattr(m, "lam", None), getattr(m, "mu", None),
                    getattr(m, "E", None), getattr(m, "nu", None))  # fmt: skip

        for region, mat in self.mechanics.materials.items():
            if region not in here and law(mat) != law(defaults[region]):
                why = (
                    "geometry.homogeneous = true: the bone is the one region 'bone'"
                    if region in ("cortical", "spongy")
                    else "geometry.homogeneous = false: the bone is 'cortical' and 'spongy'"
                    if region == "bone"
                    else "only the femur with prosthesis (variant 'fp') has an implant"
                )
                raise ConfigError(
                    f"mechanics.materials.{region} is changed, but the femurs of this "
                    f"scenario have no region {region!r} ({why}); their regions: "
                    f"{', '.join(sorted(here))}"
                )

    def __post_init__(self) -> None:
        if (
            not isinstance(self.name, str)
            or not self.name.strip()
            or self.name in (".", "..")
            or any(c in self.name for c in "/\\\0")
        ):
            raise ConfigError(
                f"name: {self.name!r} must be a plain folder name (the run goes to "
                "results/<name> without --out): no '/', not empty, not '.' or '..'"
            )
        if self.study not in ("growth", "activities"):
            raise ConfigError(f"study: {self.study!r} is not one of 'growth', 'activities'")
        if not self.variants:
            raise ConfigError("variants: at least one of 'hf', 'fp' is needed")
        for v in self.variants:
            if v not in ("hf", "fp"):
                raise ConfigError(f"variants: {v!r} is not one of 'hf', 'fp'")
        if len(set(self.variants)) != len(self.variants):
            raise ConfigError(f"variants: {list(self.variants)} lists a femur twice")
        if self.study == "activities":
            if not self.activities:
                raise ConfigError(
                    f"activities: at least one of {', '.join(ACTIVITIES)} is needed"
                )
            if len(set(self.activities)) != len(self.activities):
                raise ConfigError(
                    f"activities: {list(self.activities)} lists an activity twice"
                )
        if self.geometry.mesh_file and len(self.variants) > 1:
            raise ConfigError(
                f"geometry.mesh_file gives one mesh, but variants = {list(self.variants)}: "
                "both femurs would run on it; set variants to the one femur it is "
                "(e.g. --set 'variants=[\"hf\"]')"
            )
        if self.study == "activities" and self.loads.kind == "daily":
            raise ConfigError(
                "loads.kind = 'daily' (a daily load set) needs study = 'growth'; an "
                "activities study follows one load curve per activity"
            )
        if self.fp_initial not in ("uniform", "hf_adapted"):
            raise ConfigError(
                f"fp_initial: {self.fp_initial!r} is not one of 'uniform', 'hf_adapted'"
            )
        if self.fp_initial == "hf_adapted" and (
            self.study != "growth" or tuple(self.variants) not in (("hf", "fp"), ("hf",))
        ):
            raise ConfigError(
                "fp_initial = 'hf_adapted' starts the FP from the HF's adapted density: it "
                "needs study = 'growth' and variants = ['hf', 'fp'] (HF first; ['hf'] alone "
                f"runs the HF only), got study = {self.study!r}, "
                f"variants = {list(self.variants)}"
            )
        for a in self.activities:
            if a not in ACTIVITIES:
                raise ConfigError(f"activities: {a!r} is not one of {', '.join(ACTIVITIES)}")
        self._check_material_regions()
        for region, mat in self.mechanics.materials.items():
            if isinstance(mat, NeoHookeanBone) and (
                mat.n != self.biology.n or mat.rho_ref != self.biology.rho_ref
            ):
                raise ConfigError(
                    f"mechanics.materials.{region}: n = {mat.n}, rho_ref = {mat.rho_ref} differ "
                    f"from biology.n = {self.biology.n}, biology.rho_ref = "
                    f"{self.biology.rho_ref}; give them once, in [biology]"
                )

    def geometry_for(self, variant: str) -> GeometryConfig:
        """The geometry of one femur of the study."""
        return replace(self.geometry, variant=variant)

    def loads_for(self, activity: str | None = None) -> LoadConfig:
        """The load history of the study, or of one activity of an activities study."""
        if activity is None:
            return self.loads
        return replace(self.loads, kind=activity)


def _material_tables(given: Mapping[str, Any]) -> dict[str, Any]:
    """The default materials with the given regions merged in, as plain tables.

    A region given with fields of its default material's kind (``cortical.mu = 6000``:
    the neo-Hookean ``lam``, ``mu``, ``n``, ``rho_ref``; ``stem.E``: ``E``, ``nu``) keeps
    the default's other fields; a region given with other fields (``cortical = {E = ...,
    nu = ...}``, another kind) or a new region replaces or adds the whole material.
    """
    import dataclasses

    defaults = default_materials()
    out: dict[str, Any] = {
        k: {f: x for f, x in to_mapping(v).items() if f not in ("n", "rho_ref")}
        for k, v in defaults.items()
    }
    for region, table in given.items():
        base = defaults.get(region)
        if isinstance(table, Mapping) and base is not None:
            kind = {f.name for f in dataclasses.fields(base)}
            if set(table) <= kind:
                out[region] = {**out[region], **table}
                continue
        out[region] = dict(table) if isinstance(table, Mapping) else table
    return out


def _carry_bone_constants(data: dict[str, Any]) -> dict[str, Any]:
    """Merge [mechanics.materials] into the defaults; carry n and rho_ref from [biology].

    A bone material takes ``n`` and ``rho_ref`` of [biology] where the file leaves them
    out. [biology] is read first, so a bad ``biology.n`` or ``biology.rho_ref`` is reported as
    a biology field, not as the bone materials it would be carried into.
    """
    bio = data.get("biology", {})
    mech = data.get("mechanics", {})
    if not isinstance(bio, Mapping) or not isinstance(mech, Mapping):
        return data  # from_mapping reports the wrong type
    from_mapping(BiologyParams, bio, "biology")
    defaults = BiologyParams.__dataclass_fields__
    n = bio.get("n", defaults["n"].default)
    rho_ref = bio.get("rho_ref", defaults["rho_ref"].default)
    given = mech.get("materials", {})
    if not isinstance(given, Mapping):
        return data
    materials = _material_tables(given)
    for mat in materials.values():
        if isinstance(mat, dict) and "lam" in mat:  # a bone (neo-Hookean) material
            mat.setdefault("n", n)
            mat.setdefault("rho_ref", rho_ref)
    return {**data, "mechanics": {**mech, "materials": materials}}


def scenario_from_mapping(data: Mapping[str, Any]) -> Scenario:
    """Build a :class:`Scenario` from plain data; errors name the key."""
    return from_mapping(Scenario, _carry_bone_constants(dict(data)))


def shipped_scenarios() -> list[str]:
    """Names of the scenarios shipped in the package (``example1``, ``example2``, ...)."""
    files = resources.files("orchestrator") / "scenarios"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def _read_source(source: str | Path | None) -> tuple[dict[str, Any], str]:
    text, origin = scenario_text(source)
    return toml_loads(text, f"scenario {origin}"), origin


def scenario_text(source: str | Path | None) -> tuple[str, str]:
    """``(text, origin)`` of a scenario: a shipped one's (by name; None: example2) or a file's."""
    if source is None:
        source = "example2"
    text_source = str(source)
    path = Path(text_source)
    if not text_source.endswith(".toml") and text_source in shipped_scenarios():
        ref = resources.files("orchestrator") / "scenarios" / f"{text_source}.toml"
        text, origin = ref.read_text(), f"shipped scenario {text_source!r}"
    elif path.is_file():
        text, origin = path.read_text(), str(path)
    else:
        raise ConfigError(
            f"scenario {text_source!r}: no such file, and not a shipped scenario "
            f"(shipped: {', '.join(shipped_scenarios())})"
        )
    return text, origin


def sha256_hex(data: str | bytes) -> str:
    """SHA-256 of text (UTF-8) or bytes, as hex: the fingerprints a resume compares."""
    import hashlib

    return hashlib.sha256(data.encode() if isinstance(data, str) else data).hexdigest()


def file_sha256(path: str | Path) -> str:
    """:func:`sha256_hex` of a file's bytes; ``"missing"`` when it cannot be read."""
    try:
        return sha256_hex(Path(path).read_bytes())
    except OSError:
        return "missing"


def load_scenario(
    source: str | Path | Mapping[str, Any] | None = None, overrides: Sequence[str] = ()
) -> Scenario:
    """Read a scenario and apply ``--set KEY=VALUE`` overrides.

    Parameters
    ----------
    source
        A TOML file, the name of a shipped scenario (``"example1"``, ``"example2"``),
        a mapping, or None for ``example2``.
    overrides
        ``"dotted.key=value"`` strings; the value is read as TOML (``3``, ``1e-6``,
        ``true``, ``[1, 2]``, ``"text"``) or else as a bare string.
    """
    if isinstance(source, Mapping):
        data, origin = dict(source), "mapping"
        base = Path.cwd()
    else:
        data, origin = _read_source(source)
        base = Path(str(source)).parent if origin == str(source) else Path.cwd()
    data = _deep_copy(data)
    _absolute_input_paths(data, base)
    paths = []
    for text in overrides:
        path, value = parse_override(text)
        apply_override(data, path, value)
        paths.append(path)
    _absolute_input_paths(data, Path.cwd())
    _fit_output_times(data, paths)
    try:
        return scenario_from_mapping(data)
    except ConfigError as exc:
        raise ConfigError(f"scenario {origin}: {exc}") from exc


#: Scenario keys naming input files: ``(table, key)``.
INPUT_FILE_KEYS = (("loads", "csv_file"), ("geometry", "mesh_file"))


def _absolute_input_paths(data: dict[str, Any], base: Path) -> None:
    """Make the relative input file paths of ``data`` absolute, from ``base``.

    A scenario file's paths are relative to its own folder, a ``--set`` value's to the
    current directory; the run's stored ``scenario.toml`` then names the same files from
    wherever it is resumed.
    """
    for table, key in INPUT_FILE_KEYS:
        sect = data.get(table)
        if isinstance(sect, dict) and isinstance(sect.get(key), str) and sect[key]:
            p = Path(sect[key]).expanduser()
            if not p.is_absolute():
                sect[key] = str((base / p).absolute())


def input_files(scenario: Scenario) -> dict[str, str]:
    """``{"loads.csv_file": path, ...}``: the input files the scenario names."""
    out = {}
    for table, key in INPUT_FILE_KEYS:
        value = getattr(getattr(scenario, table), key, None)
        if value:
            out[f"{table}.{key}"] = str(value)
    return out


def _fit_output_times(data: dict[str, Any], paths: list[list[str]]) -> None:
    """Drop the file's output times that an overridden time span no longer contains.

    ``--set time.t_end=1`` on a scenario whose file lists output times up to 7 shortens
    the run; the output times beyond it go with it. Output times given on the command
    line are kept as given (and checked).
    """
    touched = {p[1] for p in paths if len(p) == 2 and p[0] == "time"}
    time = data.get("time")
    if not touched & {"t_start", "t_end"} or "output_times" in touched:
        return
    if not isinstance(time, dict) or not isinstance(time.get("output_times"), list):
        return
    t0, t1 = time.get("t_start", 0.0), time.get("t_end")
    if not all(isinstance(x, int | float) for x in (t0, t1)):
        return
    time["output_times"] = [
        t for t in time["output_times"] if isinstance(t, int | float) and t0 <= t <= t1
    ]


def _deep_copy(data: Any) -> Any:
    if isinstance(data, Mapping):
        return {k: _deep_copy(v) for k, v in data.items()}
    if isinstance(data, list):
        return [_deep_copy(v) for v in data]
    return data


def scenario_to_toml(scenario: Scenario) -> str:
    """The complete scenario (every default written out) as TOML; reads back equal."""
    return toml_dumps(to_mapping(scenario))


def scenario_to_dict(scenario: Scenario) -> dict[str, Any]:
    """The complete scenario as plain data (for ``summary.json``)."""
    return to_mapping(scenario)
