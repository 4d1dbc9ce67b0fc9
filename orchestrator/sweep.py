"""Parameter sweeps: the sweep file, its cases, and the table of their results.

A sweep file (TOML) names a scenario and the fields to change::

    scenario = "example2"            # a shipped scenario, or a path (relative to this file)
    [set]                            # fixed overrides, the keys of ``bone-cosim run --set``
    "time.t_end" = 2.0
    [vary]                           # each key a list; the cases are their product
    "mechanics.materials.stem.E" = [110000.0, 210000.0, 18000.0]
    "geometry.femur.stem_length" = [120.0, 150.0]
    [sample]                         # and/or a seeded Latin hypercube over ranges
    n = 8
    seed = 1
    log = ["biology.c"]              # keys sampled uniformly in log10 (lo, hi > 0)
    [sample.ranges]
    "biology.c" = [3e5, 3e6]
    "biology.psi_ref" = [0.008, 0.012]

The cases are the product of the ``[vary]`` lists with the ``n`` sample points (the same
points for every combination of the ``[vary]`` values); with neither table there is one
case, the scenario with ``[set]``. Keys may be quoted dotted keys (as above) or nested
TOML tables; they are the dotted keys of ``--set``. Every case is read into a
:class:`orchestrator.scenario.Scenario` by :func:`load_sweep` before any work starts, so a
bad key or value of any case is one :class:`SweepError` naming the case and the key.

This module is the part of a sweep that needs no Dask: the file, the cases, the headline
results read from a case's ``summary.json`` and the ``sweep.csv`` / ``sweep.parquet``
writers. :mod:`orchestrator.sweep_run` runs the cases on a Dask cluster.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = [
    "Case",
    "Sample",
    "Sweep",
    "SweepError",
    "case_row",
    "headline",
    "load_sweep",
    "shipped_sweeps",
    "sweep_from_mapping",
    "toml_value",
    "write_table",
]

#: Top-level keys of a sweep file.
SWEEP_KEYS = ("scenario", "description", "set", "vary", "sample")
#: Keys of the ``[sample]`` table.
SAMPLE_KEYS = ("n", "seed", "ranges", "log")
#: Summary tables whose numeric leaves are headline results of a case (when present).
HEADLINE_TABLES = ("gruen", "landmarks")


class SweepError(ValueError):
    """A sweep file, one of its cases, or a sweep directory is not usable; one line."""


@dataclass(frozen=True, kw_only=True)
class Sample:
    """A seeded Latin hypercube over ranges (``[sample]`` of a sweep file).

    Parameters
    ----------
    n
        Number of sample points (>= 1).
    seed
        Seed of :class:`scipy.stats.qmc.LatinHypercube`.
    ranges
        Dotted key -> ``(lo, hi)``, lo < hi.
    log
        Keys sampled uniformly in ``log10`` between ``lo`` and ``hi`` (both > 0).
    """

    n: int
    seed: int
    ranges: dict[str, tuple[float, float]]
    log: tuple[str, ...] = ()

    def points(self) -> list[dict[str, float]]:
        """The ``n`` points, one dict ``key -> value`` each, in the sampler's order."""
        import numpy as np
        from scipy.stats import qmc

        keys = list(self.ranges)
        try:  # scipy >= 1.15 takes a Generator as rng
            engine = qmc.LatinHypercube(d=len(keys), rng=np.random.default_rng(self.seed))
        except TypeError:  # pragma: no cover - older scipy
            engine = qmc.LatinHypercube(d=len(keys), seed=self.seed)
        unit = engine.random(self.n)
        lo = np.array([self._scaled(k, self.ranges[k][0]) for k in keys])
        hi = np.array([self._scaled(k, self.ranges[k][1]) for k in keys])
        x = qmc.scale(unit, lo, hi)
        out = []
        for row in x:
            point = {}
            for k, v in zip(keys, row, strict=True):
                point[k] = float(10.0**v) if k in self.log else float(v)
            out.append(point)
        return out

    def _scaled(self, key: str, v: float) -> float:
        return math.log10(v) if key in self.log else v


@dataclass(frozen=True, kw_only=True)
class Case:
    """One case of a sweep.

    Attributes
    ----------
    id
        ``c000``, ``c001``, ... (its folder ``DIR/cases/<id>/``).
    values
        Varied key -> value of this case (``[vary]`` and ``[sample]`` keys).
    overrides
        The ``--set KEY=VALUE`` strings of the case: ``[set]`` first, then ``values``.
    """

    id: str
    values: dict[str, Any]
    overrides: tuple[str, ...]


@dataclass(frozen=True, kw_only=True)
class Sweep:
    """A sweep: the scenario, fixed and varied fields, the cases (see the module docstring).

    Attributes
    ----------
    scenario
        Shipped scenario name, or the absolute path of a scenario file.
    fixed
        ``[set]``: dotted key -> value.
    vary
        ``[vary]``: dotted key -> list of values.
    sample
        ``[sample]`` or None.
    cases
        Every case, validated.
    description
        Free text.
    """

    scenario: str
    fixed: dict[str, Any]
    vary: dict[str, list[Any]]
    sample: Sample | None
    cases: tuple[Case, ...]
    description: str = ""
    log_keys: tuple[str, ...] = field(default=())

    @property
    def varied(self) -> tuple[str, ...]:
        """The varied keys, ``[vary]`` first, in file order."""
        return tuple(self.vary) + (tuple(self.sample.ranges) if self.sample else ())

    def to_json(self) -> dict[str, Any]:
        """Plain data for ``DIR/sweep.json`` (compared by ``--resume``)."""
        return {
            "scenario": self.scenario,
            "description": self.description,
            "varied": list(self.varied),
            "log": list(self.log_keys),
            "cases": [
                {"id": c.id, "values": c.values, "overrides": list(c.overrides)} for c in self.cases
            ],
        }


# --------------------------------------------------------------------------- the file
def toml_value(v: Any) -> str:
    """A value as a TOML inline value (what ``--set KEY=VALUE`` reads back equal)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):
        return (
            "{ " + ", ".join(f"{json.dumps(str(k))} = {toml_value(x)}" for k, x in v.items()) + " }"
        )
    raise SweepError(f"cannot write {v!r} as a --set value")


def _flatten(table: Mapping[str, Any], where: str, leaf) -> dict[str, Any]:
    """Nested TOML tables -> dotted keys, down to the values ``leaf(value)`` accepts."""
    out: dict[str, Any] = {}

    def walk(prefix: str, node: Mapping[str, Any]) -> None:
        for k, v in node.items():
            key = f"{prefix}.{k}" if prefix else str(k)
            if isinstance(v, Mapping) and not leaf(v):
                walk(key, v)
            else:
                if key in out:
                    raise SweepError(f"{where}: key {key!r} is given twice")
                out[key] = v

    walk("", table)
    return out


def _check_key(key: str, where: str) -> None:
    parts = key.split(".")
    if not key or any(not p.strip() for p in parts):
        raise SweepError(f"{where}: {key!r} is not a dotted scenario key (e.g. 'time.t_end')")


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


#: The largest number of cases a sweep file may give (its cases are built and checked in
#: memory before the first runs, about 5 ms each).
MAX_CASES = 100_000


def _read_sample(data: Any, where: str) -> Sample:
    if not isinstance(data, Mapping):
        raise SweepError(f"{where}: expected a table with n, seed and [sample.ranges]")
    unknown = sorted(set(data) - set(SAMPLE_KEYS))
    if unknown:
        raise SweepError(
            f"{where}: unknown key {', '.join(map(repr, unknown))} "
            f"(known: {', '.join(SAMPLE_KEYS)})"
        )
    n, seed = data.get("n"), data.get("seed")
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise SweepError(
            f"{where}.n: the number of sample points must be an integer >= 1, got {n!r}"
        )
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepError(
            f"{where}.seed: a seed (an integer >= 0) is needed so the sample can be repeated, "
            f"got {seed!r}"
        )
    raw = data.get("ranges")
    if not isinstance(raw, Mapping) or not raw:
        raise SweepError(f"{where}.ranges: expected a table of key = [lo, hi]")
    ranges: dict[str, tuple[float, float]] = {}
    for key, r in _flatten(raw, f"{where}.ranges", lambda v: False).items():
        _check_key(key, f"{where}.ranges")
        if not (isinstance(r, list) and len(r) == 2 and all(_number(x) for x in r)):
            raise SweepError(f"{where}.ranges.{key}: expected [lo, hi] (two numbers), got {r!r}")
        lo, hi = float(r[0]), float(r[1])
        if not lo < hi:
            raise SweepError(f"{where}.ranges.{key}: lo must be below hi, got [{lo!r}, {hi!r}]")
        ranges[key] = (lo, hi)
    log = data.get("log", [])
    if not isinstance(log, list) or not all(isinstance(k, str) for k in log):
        raise SweepError(f"{where}.log: expected a list of keys of [sample.ranges], got {log!r}")
    for k in log:
        if k not in ranges:
            raise SweepError(f"{where}.log: {k!r} is not a key of [sample.ranges]")
        if ranges[k][0] <= 0.0:
            raise SweepError(f"{where}.ranges.{k}: a log-scale range needs lo > 0, got {ranges[k]}")
    return Sample(n=n, seed=seed, ranges=ranges, log=tuple(log))


def _resolve_scenario(name: Any, base: Path | None, where: str) -> str:
    from .scenario import shipped_scenarios

    if not isinstance(name, str) or not name:
        raise SweepError(
            f"{where}: 'scenario' must name a shipped scenario or a file, got {name!r}"
        )
    if not name.endswith(".toml") and name in shipped_scenarios():
        return name
    path = Path(name)
    if not path.is_absolute() and base is not None:
        path = base / path
    if not path.is_file():
        raise SweepError(
            f"{where}: scenario {name!r} is no file (relative paths are read from the sweep "
            f"file's folder) and not a shipped scenario ({', '.join(shipped_scenarios())})"
        )
    return str(path.resolve())


def sweep_from_mapping(data: Mapping[str, Any], *, where: str = "sweep", base: Path | None = None):
    """Read a sweep from plain data (a parsed sweep file) and validate every case.

    Parameters
    ----------
    data
        The parsed TOML.
    where
        Name of the file, for messages.
    base
        Folder that relative scenario paths are read from.

    Returns
    -------
    Sweep
    """
    from .scenario import ConfigError, load_scenario

    unknown = sorted(set(data) - set(SWEEP_KEYS))
    if unknown:
        raise SweepError(
            f"{where}: unknown key {', '.join(map(repr, unknown))} (known: {', '.join(SWEEP_KEYS)})"
        )
    if "scenario" not in data:
        raise SweepError(f"{where}: 'scenario' is missing (a shipped scenario name or a file)")
    scenario = _resolve_scenario(data["scenario"], base, where)
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SweepError(f"{where}: 'description' must be a string")
    for table in ("set", "vary"):
        if table in data and not isinstance(data[table], Mapping):
            raise SweepError(f"{where}: [{table}] must be a table of key = value")
    fixed = _flatten(data.get("set", {}), f"{where} [set]", lambda v: False)
    vary = _flatten(data.get("vary", {}), f"{where} [vary]", lambda v: False)
    for key in fixed:
        _check_key(key, f"{where} [set]")
    for key, values in vary.items():
        _check_key(key, f"{where} [vary]")
        if not isinstance(values, list) or not values:
            raise SweepError(f"{where} [vary] {key}: expected a non-empty list, got {values!r}")
    sample = _read_sample(data["sample"], f"{where} [sample]") if "sample" in data else None
    keys = list(vary) + (list(sample.ranges) if sample else [])
    twice = sorted(set(fixed) & set(keys)) or sorted(k for k in set(keys) if keys.count(k) > 1)
    if twice:
        raise SweepError(f"{where}: {twice[0]!r} is both fixed and varied (or varied twice)")
    for f in fixed:  # a fixed key inside a varied table, or the reverse: one would be lost
        for k in keys:
            if f.startswith(k + ".") or k.startswith(f + "."):
                raise SweepError(
                    f"{where}: [set] {f!r} and the varied {k!r} overlap (a table value "
                    "replaces the whole table): fix or vary the table's fields one by one"
                )

    n_cases = math.prod(len(v) for v in vary.values()) * (sample.n if sample else 1)
    if n_cases > MAX_CASES:
        raise SweepError(
            f"{where}: {n_cases:,} cases is more than the limit of {MAX_CASES:,}; split the "
            "sweep into several files"
        )
    points = sample.points() if sample else [{}]
    combos = [dict(zip(vary, c, strict=True)) for c in itertools.product(*vary.values())]
    n = len(combos) * len(points)
    width = max(3, len(str(n - 1)))
    cases = []
    for i, (combo, point) in enumerate(itertools.product(combos, points)):
        values = {**combo, **point}
        overrides = tuple(f"{k}={toml_value(v)}" for k, v in {**fixed, **values}.items())
        case = Case(id=f"c{i:0{width}d}", values=values, overrides=overrides)
        try:
            load_scenario(scenario, overrides)
        except (ConfigError, ValueError) as exc:
            shown = ", ".join(f"{k}={toml_value(v)}" for k, v in values.items())
            raise SweepError(
                f"{where}: case {case.id}{f' ({shown})' if shown else ''}: {_one_line(exc)}"
            ) from exc
        cases.append(case)
    return Sweep(
        scenario=scenario,
        fixed=fixed,
        vary=vary,
        sample=sample,
        cases=tuple(cases),
        description=description,
        log_keys=sample.log if sample else (),
    )


def shipped_sweeps() -> list[str]:
    """Names of the sweep files shipped in the package (``implant_stem``, ...)."""
    from importlib import resources

    files = resources.files("orchestrator") / "sweeps"
    return sorted(p.name[:-5] for p in files.iterdir() if p.name.endswith(".toml"))


def load_sweep(path: str | Path) -> Sweep:
    """Read a sweep file (or a shipped sweep by name) and validate every case.

    Raises
    ------
    SweepError
        One line naming the file, and the case and key when a case is bad.
    """
    from importlib import resources

    p = Path(path)
    name = str(path)
    if not p.is_file() and not name.endswith(".toml") and name in shipped_sweeps():
        text = (resources.files("orchestrator") / "sweeps" / f"{name}.toml").read_text()
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:  # pragma: no cover - shipped files are tested
            raise SweepError(f"shipped sweep {name!r}: not valid TOML: {exc}") from exc
        return sweep_from_mapping(data, where=f"shipped sweep {name!r}", base=None)
    if not p.is_file():
        raise SweepError(
            f"sweep file {name!r}: no such file, and not a shipped sweep "
            f"(shipped: {', '.join(shipped_sweeps())})"
        )
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise SweepError(f"sweep file {p}: not valid TOML: {exc}") from exc
    except UnicodeDecodeError as exc:
        raise SweepError(f"sweep file {p}: not a text file ({exc.reason})") from exc
    return sweep_from_mapping(data, where=f"sweep file {p}", base=p.parent)


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text or type(exc).__name__


# --------------------------------------------------------------------------- results
def _leaves(prefix: str, node: Any, out: dict[str, float]) -> None:
    if isinstance(node, Mapping):
        for k, v in node.items():
            _leaves(f"{prefix}.{k}", v, out)
    elif isinstance(node, list):
        for i, v in enumerate(node):
            _leaves(f"{prefix}.{i}", v, out)
    elif isinstance(node, int | float) and not isinstance(node, bool):
        out[prefix] = float(node)


def headline(summary: Mapping[str, Any]) -> dict[str, float]:
    """The headline results of a run's ``summary.json``, as flat ``column -> value``.

    Per unit (femur) and zone: ``<unit>.<zone>.rho`` the final zone density of a growth
    study (``<unit>.<zone>.peak_von_mises`` in an activities study); per unit:
    ``<unit>.iterations_per_step`` (mean) and ``<unit>.iterations_max``; and every
    numeric leaf of the summary's ``gruen`` and ``landmarks`` tables where the scenario
    writes them (``gruen.<...>``, ``landmarks.<...>``, read generically).
    """
    out: dict[str, float] = {}
    growth = summary.get("study", "growth") == "growth"
    for unit, u in sorted((summary.get("units") or {}).items()):
        if not isinstance(u, Mapping):
            continue
        for zone, z in sorted((u.get("zones") or {}).items()):
            key = "final_rho" if growth else "peak_von_mises"
            if isinstance(z, Mapping) and key in z:
                out[f"{unit}.{zone}.{'rho' if growth else key}"] = float(z[key])
        it = u.get("iterations")
        if isinstance(it, Mapping) and "mean" in it:
            out[f"{unit}.iterations_per_step"] = float(it["mean"])
            out[f"{unit}.iterations_max"] = float(it.get("max", math.nan))
    for table in HEADLINE_TABLES:
        if table in summary:
            _leaves(table, summary[table], out)
    return out


def case_row(case: Case, record: Mapping[str, Any] | None, summary: Mapping | None) -> dict:
    """One row of ``sweep.csv``: id, varied values, status, error, headline results, times.

    ``record`` is the case's ``case.json`` (status, error, wall time of its last attempt),
    ``summary`` its ``summary.json`` (None when there is none).
    """
    row: dict[str, Any] = {"id": case.id, **case.values}
    status = (record or {}).get("status", "pending")
    row["status"] = status
    row["error"] = (record or {}).get("error", "")
    if summary is not None and status == "complete":
        row.update(headline(summary))
        row["run_time_s"] = _float(summary.get("run_time_s"))
    row["wall_time_s"] = _float((record or {}).get("wall_time_s"))
    return row


def _float(v: Any) -> float:
    """A number read back from JSON (NaN is written as null)."""
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _columns(rows: Sequence[Mapping[str, Any]], varied: Sequence[str]) -> list[str]:
    first = ["id", *varied, "status", "error"]
    last = ["run_time_s", "wall_time_s"]
    middle: list[str] = []
    for r in rows:
        for k in r:
            if k not in first and k not in last and k not in middle:
                middle.append(k)
    return first + middle + last


def write_table(
    rows: Sequence[Mapping[str, Any]], varied: Sequence[str], out_dir: Path
) -> list[Path]:
    """Write ``sweep.csv`` (and ``sweep.parquet`` when pyarrow is importable), atomically.

    Returns the paths written.
    """
    from .results import atomic_write_bytes, atomic_write_text

    cols = _columns(rows, varied)
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({c: _cell(r.get(c)) for c in cols})
    paths = [out_dir / "sweep.csv"]
    atomic_write_text(paths[0], buf.getvalue())
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        return paths
    table = pa.Table.from_pylist([{c: _parquet_cell(r.get(c)) for c in cols} for r in rows])
    sink = pa.BufferOutputStream()
    pq.write_table(table, sink)
    paths.append(out_dir / "sweep.parquet")
    atomic_write_bytes(paths[1], sink.getvalue().to_pybytes())
    return paths


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, list | tuple | Mapping):
        return json.dumps(v)
    return str(v)


def _parquet_cell(v: Any) -> Any:
    if isinstance(v, list | tuple | Mapping):
        return json.dumps(v)
    return v


def read_table(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``sweep.csv`` as strings (for tests and scripts)."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))
