"""Load histories on the femoral head: growth steps, daily activities, measured CSV data.

``load_at(t, cfg) -> (force_N, angle_deg)`` gives the magnitude (N) and the direction
(degrees from +x; -90 is -y, downwards) of the resultant force on the ``load`` arc,
vectorized in ``t``. The mechanics spreads it as a uniform dead traction over the arc
and the slice thickness (``MechanicsSolver.solve(rho, load, angle_deg)``).

Kinds of load (:class:`LoadConfig`):

``growth``
    Growth example of the paper (docs/model.md, example 2). Interpretation implemented:
    a linear ramp 0 -> ``growth_ramp_force`` (100 N) over t in [0, ``growth_ramp_end``]
    (0.1); then ``growth_steps`` (7) increments of ``growth_step`` (250 N): the first
    right after the ramp (t > 0.1, so 350 N on (0.1, 1]), the next ones after each unit
    time (600 N on (1, 2], ..., 1850 N on (6, 7]); constant 1850 N after t = 7. This
    reaches the paper's "1850 N in 7 steps of 250 N" (100 + 7 x 250 = 1850) and keeps
    "100 N ramp over [0, 0.1], 250 N (more) to t = 1". The force is left-continuous at
    the jumps (the value at t = k is that of the step ending at k). With
    ``growth_step_ramp`` > 0 each increment is a linear ramp of that duration instead
    of a jump.
``walking``, ``stairs_up``, ``stairs_down``
    Hip contact force over one cycle (``period`` = 1.49 s, repeated periodically):
    representative curves with the characteristic double peak of stance (heel strike /
    weight acceptance, then push-off), stance about 60 % of the cycle and a low swing
    phase force, after the average HIP98 curves of Bergmann et al. (2001), "Hip
    contact forces and gait patterns from routine activities", J Biomech 34:859-871.
    The peaks are exactly the published averages: 238 %BW (walking), 251 %BW (stairs
    up, the second peak is the higher), 260 %BW (stairs down, the first peak is the
    higher), times ``body_weight``. Shape: a periodic monotone cubic (PCHIP) through
    knots (:data:`GAIT_KNOTS`, phase -> %BW) read approximately from the published
    curves; between knots the curve is monotone, so the peak is the largest knot.
``constant``
    ``constant_force`` at all times.
``csv``
    A measured curve, OrthoLoad style, read by :func:`read_load_csv` (format there);
    repeated periodically over its time span.
``daily``
    A daily load set (:mod:`mechanics.loadset`): several load cases, each a joint
    force and an abductor force with a number of cycles per day, solved together for
    one cycle-weighted stimulus (``daily_set``, ``cases``, ``stimulus``,
    ``stimulus_exponent``); constant in time. :func:`load_at` gives the first case's
    joint force and direction (what ``zones.csv`` reports as the load).

The direction is ``angle_deg`` (default -90, i.e. -y as in the paper) for every kind;
for ``csv`` with ``csv_direction=True`` it is the in-plane direction of the measured
(Fx, Fz) components instead.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Literal

import numpy as np

from .config import check_field_types
from .errors import MechanicsError
from .loadset import (
    CLASSIC_CASES,
    CONTACTS,
    MEASURES,
    STIMULI,
    LoadCase,
    activity_cases,
    joint_direction_deg,
)

KINDS = ("growth", "walking", "stairs_up", "stairs_down", "constant", "csv", "daily")
#: Named daily load sets of ``kind = "daily"``.
DAILY_SETS = ("classic", "activities", "custom")

#: Published peak hip contact forces (%BW), Bergmann et al. 2001, HIP98 averages.
PEAK_PERCENT_BW = {"walking": 238.0, "stairs_up": 251.0, "stairs_down": 260.0}

#: Knots (phase in [0, 1), %BW) of the representative activity curves; phase 0 is heel
#: strike (walking) or foot contact on the step; stance ends near 0.6.
GAIT_KNOTS: dict[str, tuple[tuple[float, float], ...]] = {
    "walking": (
        (0.00, 35.0), (0.05, 130.0), (0.15, 238.0), (0.24, 185.0), (0.32, 160.0),
        (0.45, 215.0), (0.52, 165.0), (0.60, 55.0), (0.68, 25.0), (0.80, 18.0),
        (0.92, 22.0),
    ),
    "stairs_up": (
        (0.00, 30.0), (0.05, 120.0), (0.14, 225.0), (0.24, 190.0), (0.33, 180.0),
        (0.47, 251.0), (0.55, 180.0), (0.63, 50.0), (0.72, 25.0), (0.85, 20.0),
        (0.94, 22.0),
    ),
    "stairs_down": (
        (0.00, 35.0), (0.05, 160.0), (0.13, 260.0), (0.23, 195.0), (0.33, 175.0),
        (0.46, 225.0), (0.54, 170.0), (0.62, 50.0), (0.70, 25.0), (0.84, 18.0),
        (0.94, 24.0),
    ),
}  # fmt: skip


class LoadCurveError(MechanicsError):
    """A load configuration value or a load-curve file is invalid."""


@dataclass(frozen=True, kw_only=True)
class LoadConfig:
    """Load history on the head (see the module docstring for each kind).

    Parameters
    ----------
    kind
        ``"growth"``, ``"walking"``, ``"stairs_up"``, ``"stairs_down"``, ``"constant"``
        or ``"csv"``.
    angle_deg
        Direction of the force, degrees from +x (-90 = -y, as in the paper).
    body_weight
        Body weight (N) for the activity curves and for CSV data in %BW; default
        750 N (a 76 kg adult; the HIP98 patients weighed 702-980 N).
    period
        Duration (s) of one activity cycle; 1.49 s as in the paper.
    growth_ramp_force, growth_ramp_end
        Growth example: the initial linear ramp to 100 N over [0, 0.1].
    growth_step, growth_steps
        Growth example: 7 increments of 250 N (after the ramp, then at t = 1, ..., 6).
    growth_step_ramp
        Duration of a linear ramp for each increment (0 = jump).
    constant_force
        Force (N) of ``kind="constant"``.
    csv_file
        Path of the CSV curve for ``kind="csv"``.
    csv_units
        ``"N"`` or ``"%BW"`` (multiplied by ``body_weight / 100``).
    csv_direction
        Use the measured in-plane direction of (Fx, Fz) instead of ``angle_deg``.
    daily_set
        ``kind="daily"``: ``"classic"`` (Carter, Orr & Fyhrie 1989:
        :data:`mechanics.loadset.CLASSIC_CASES`), ``"activities"`` (walking, stairs up,
        stairs down at their peaks for ``body_weight``:
        :func:`mechanics.loadset.activity_cases`) or ``"custom"`` (``cases``).
    cases
        ``kind="daily"``, ``daily_set="custom"``: the load cases
        (:class:`mechanics.loadset.LoadCase`; TOML ``[[loads.cases]]`` tables).
    stimulus, stimulus_exponent
        ``kind="daily"``: the daily stimulus, ``"energy"`` (cycle-weighted psi_neo) or
        ``"stress"`` (Beaupre, Orr & Carter 1990, exponent m), see
        :mod:`mechanics.loadset`.
    contact, contact_half_angle
        ``kind="daily"``: where each case's joint force acts on the head, ``"arc"`` (the
        mesh's ``load`` arc, uniform; the default) or ``"facing"`` (the part of the head
        facing the force, a cosine distribution over +-``contact_half_angle`` degrees),
        see :mod:`mechanics.loadset`.
    measure, tension_ratio
        ``kind="daily"``: each case's measure, ``"energy"`` (``psi_neo``; the default) or
        ``"failure"`` (the energy of Hoffman's effective stress, compressive over tensile
        strength ``tension_ratio`` in [1, 10]), see :mod:`mechanics.failure`.
    """

    kind: Literal["growth", "walking", "stairs_up", "stairs_down", "constant", "csv", "daily"] = (
        "growth"
    )
    angle_deg: float = -90.0
    body_weight: float = 750.0
    period: float = 1.49
    growth_ramp_force: float = 100.0
    growth_ramp_end: float = 0.1
    growth_step: float = 250.0
    growth_steps: int = 7
    growth_step_ramp: float = 0.0
    constant_force: float = 1000.0
    csv_file: str | None = None
    csv_units: Literal["N", "%BW"] = "N"
    csv_direction: bool = False
    daily_set: Literal["classic", "activities", "custom"] = "classic"
    cases: tuple[LoadCase, ...] = ()
    stimulus: Literal["energy", "stress"] = "energy"
    stimulus_exponent: float = 4.0
    contact: Literal["arc", "facing"] = "arc"
    contact_half_angle: float = 45.0
    measure: Literal["energy", "failure"] = "energy"
    tension_ratio: float = 1.5

    def __post_init__(self) -> None:
        check_field_types(self, LoadCurveError)
        if self.kind not in KINDS:
            raise LoadCurveError(f"LoadConfig.kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("angle_deg", "constant_force", "growth_ramp_force", "growth_step"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v)):
                raise LoadCurveError(f"LoadConfig.{name} must be a finite number, got {v!r}")
        for name in ("body_weight", "period", "growth_ramp_end"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise LoadCurveError(f"LoadConfig.{name} must be finite and > 0, got {v!r}")
        if not (isinstance(self.growth_steps, int) and self.growth_steps >= 0):
            raise LoadCurveError(
                f"LoadConfig.growth_steps must be an integer >= 0, got {self.growth_steps!r}"
            )
        if not (math.isfinite(self.growth_step_ramp) and 0.0 <= self.growth_step_ramp < 0.9):
            raise LoadCurveError(
                f"LoadConfig.growth_step_ramp must be in [0, 0.9), got {self.growth_step_ramp!r}"
            )
        if self.csv_units not in ("N", "%BW"):
            raise LoadCurveError(
                f"LoadConfig.csv_units must be 'N' or '%BW', got {self.csv_units!r}"
            )
        if self.kind == "csv" and not self.csv_file:
            raise LoadCurveError("LoadConfig.csv_file is required when kind='csv'")
        if self.daily_set not in DAILY_SETS:
            raise LoadCurveError(
                f"LoadConfig.daily_set must be one of {DAILY_SETS}, got {self.daily_set!r}"
            )
        if self.stimulus not in STIMULI:
            raise LoadCurveError(
                f"LoadConfig.stimulus must be one of {STIMULI}, got {self.stimulus!r}"
            )
        if not (math.isfinite(self.stimulus_exponent) and self.stimulus_exponent >= 1.0):
            raise LoadCurveError(
                f"LoadConfig.stimulus_exponent must be >= 1, got {self.stimulus_exponent!r}"
            )
        if self.measure not in MEASURES:
            raise LoadCurveError(
                f"LoadConfig.measure must be one of {MEASURES}, got {self.measure!r}"
            )
        v = self.tension_ratio
        if isinstance(v, bool) or not (
            isinstance(v, int | float) and math.isfinite(v) and 1.0 <= v <= 10.0
        ):
            raise LoadCurveError(
                f"LoadConfig.tension_ratio must be in [1, 10] (S_c / S_t), got {v!r}"
            )
        if self.contact not in CONTACTS:
            raise LoadCurveError(
                f"LoadConfig.contact must be one of {CONTACTS}, got {self.contact!r}"
            )
        v = self.contact_half_angle
        if not (isinstance(v, int | float) and math.isfinite(v) and 0.0 < v <= 90.0):
            raise LoadCurveError(f"LoadConfig.contact_half_angle must be in (0, 90] deg, got {v!r}")
        for i, c in enumerate(self.cases):
            if not isinstance(c, LoadCase):
                raise LoadCurveError(
                    f"LoadConfig.cases[{i}] must be a LoadCase (mechanics.loadset.LoadCase), "
                    f"got {c!r}"
                )
        if self.cases and self.daily_set != "custom":
            raise LoadCurveError(
                f"LoadConfig.cases are given but daily_set = {self.daily_set!r}: set "
                "daily_set = 'custom' to use them"
            )
        if self.kind == "daily" and self.daily_set == "custom" and not self.cases:
            raise LoadCurveError(
                "LoadConfig.daily_set = 'custom' needs at least one [[loads.cases]] table"
            )

    def daily_cases(self) -> tuple[LoadCase, ...]:
        """The load cases of ``kind="daily"`` (the named set or ``cases``)."""
        if self.daily_set == "custom":
            return self.cases
        if self.daily_set == "activities":
            return activity_cases(self.body_weight)
        return CLASSIC_CASES


def growth_force(t: np.ndarray, cfg: LoadConfig) -> np.ndarray:
    """Force (N) of the growth example at times ``t`` (any shape)."""
    t = np.asarray(t, dtype=float)
    f = cfg.growth_ramp_force * np.clip(t / cfg.growth_ramp_end, 0.0, 1.0)
    starts = np.concatenate([[cfg.growth_ramp_end], np.arange(1.0, cfg.growth_steps)])
    starts = starts[: cfg.growth_steps]
    dt = t[..., None] - starts  # (..., n_steps)
    if cfg.growth_step_ramp > 0.0:
        frac = np.clip(dt / cfg.growth_step_ramp, 0.0, 1.0)
    else:
        # a jump acts just after its start time; grid times that miss an integer by
        # round-off (k * 0.05 for k = 20) must not move the jump by one step
        frac = (dt > 1e-9 * np.maximum(1.0, np.abs(starts))).astype(float)
    return f + cfg.growth_step * frac.sum(axis=-1)


@lru_cache(maxsize=8)
def _gait_interpolant(kind: str):
    from scipy.interpolate import PchipInterpolator

    k = np.array(GAIT_KNOTS[kind])
    ph = np.concatenate([k[:, 0] - 1.0, k[:, 0], k[:, 0] + 1.0])
    val = np.tile(k[:, 1], 3)
    return PchipInterpolator(ph, val)


def activity_percent_bw(phase: np.ndarray, kind: str) -> np.ndarray:
    """Hip contact force (%BW) of an activity at cycle phases ``phase`` (periodic, any shape)."""
    if kind not in GAIT_KNOTS:
        raise LoadCurveError(f"activity must be one of {tuple(GAIT_KNOTS)}, got {kind!r}")
    ph = np.mod(np.asarray(phase, dtype=float), 1.0)
    return _gait_interpolant(kind)(ph)


@dataclass(frozen=True, kw_only=True)
class LoadTable:
    """A measured load curve.

    Attributes
    ----------
    time
        (n,) strictly increasing times (s).
    force
        (n,) resultant force (in the file's units).
    fx, fz
        (n,) in-plane components (file units) if the file has them, else None.
    """

    time: np.ndarray
    force: np.ndarray
    fx: np.ndarray | None = None
    fz: np.ndarray | None = None


_TIME_NAMES = ("time", "t", "time_s", "time(s)", "t(s)")
_F_NAMES = ("f", "fres", "f_res", "fr", "force", "resultant")


def _split(line: str, sep: str | None) -> list[str]:
    return [c.strip() for c in (line.split(sep) if sep else line.split())]


def read_load_csv(path: str | Path) -> LoadTable:
    """Read an OrthoLoad-style load curve.

    Format: a text file; lines starting with ``#`` and blank lines are ignored. The
    first other line is a header naming the columns (case-insensitive): a time column
    ``time`` (or ``t``; seconds) and either the resultant ``F`` (or ``Fres``,
    ``force``) or the components ``Fx``, ``Fy``, ``Fz`` (``Fy``, antero-posterior, is
    out of the frontal plane and only enters the resultant). Other columns are
    ignored. Separators: comma, semicolon, tab or spaces (detected from the header).
    Then one row of numbers per time, strictly increasing in time, at least two rows.
    Components are in the project's frame: Fx along +x (lateral), Fz along +y
    (superior), so a downward force has Fz < 0.

    Raises
    ------
    LoadCurveError
        Missing file, no header, missing columns, a row with the wrong number of
        fields, a non-numeric or non-finite value, time not strictly increasing, fewer
        than two rows; the message gives the file, the line number and what is wrong.
    """
    path = Path(path)
    if not path.is_file():
        raise LoadCurveError(f"load curve file {str(path)!r} does not exist")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise LoadCurveError(f"cannot read load curve file {str(path)!r}: {exc}") from exc
    lines = [
        (i + 1, ln.strip())
        for i, ln in enumerate(text.splitlines())
        if ln.strip() and not ln.lstrip().startswith("#")
    ]
    where = f"load curve file {str(path)!r}"
    if not lines:
        raise LoadCurveError(f"{where}: empty (no header line)")
    hline, header = lines[0]
    sep = next((s for s in (",", ";", "\t") if s in header), None)
    names = [n.lower().replace(" ", "") for n in _split(header, sep)]
    try:
        [float(n) for n in names]
        numeric_header = True
    except ValueError:
        numeric_header = False
    if numeric_header:
        raise LoadCurveError(
            f"{where}, line {hline}: expected a header naming the columns "
            "(time and F, or time, Fx, Fy, Fz), got numbers"
        )

    def col(cands: tuple[str, ...]) -> int | None:
        for c in cands:
            if c in names:
                return names.index(c)
        return None

    it = col(_TIME_NAMES)
    if it is None:
        raise LoadCurveError(
            f"{where}, line {hline}: no time column (expected one of {list(_TIME_NAMES)}); "
            f"columns found: {names}"
        )
    jf = col(_F_NAMES)
    jx, jy, jz = col(("fx",)), col(("fy",)), col(("fz",))
    if jf is None and None in (jx, jy, jz):
        raise LoadCurveError(
            f"{where}, line {hline}: need a resultant column (one of {list(_F_NAMES)}) or all "
            f"of Fx, Fy, Fz; columns found: {names}"
        )
    rows = []
    for lno, ln in lines[1:]:
        fields_ = _split(ln, sep)
        if len(fields_) != len(names):
            raise LoadCurveError(
                f"{where}, line {lno}: {len(fields_)} fields, expected {len(names)} "
                f"(columns {names})"
            )
        vals = []
        for name, v in zip(names, fields_, strict=True):
            try:
                x = float(v)
            except ValueError:
                raise LoadCurveError(
                    f"{where}, line {lno}: column {name!r}: {v!r} is not a number"
                ) from None
            if not math.isfinite(x):
                raise LoadCurveError(f"{where}, line {lno}: column {name!r}: {v!r} is not finite")
            vals.append(x)
        rows.append((lno, vals))
    if len(rows) < 2:
        raise LoadCurveError(f"{where}: {len(rows)} data row(s), need at least 2")
    data = np.array([r[1] for r in rows])
    t = data[:, it]
    bad = np.flatnonzero(np.diff(t) <= 0.0)
    if bad.size:
        k = int(bad[0]) + 1
        raise LoadCurveError(
            f"{where}, line {rows[k][0]}: time {float(t[k])!r} is not greater than the previous "
            f"time {float(t[k - 1])!r} (time must increase strictly)"
        )
    if None not in (jx, jy, jz):
        fx, fy, fz = data[:, jx], data[:, jy], data[:, jz]
        force = data[:, jf] if jf is not None else np.sqrt(fx**2 + fy**2 + fz**2)
        return LoadTable(time=t, force=force, fx=fx, fz=fz)
    return LoadTable(time=t, force=data[:, jf])


@lru_cache(maxsize=8)
def _cached_table(path: str, mtime: float) -> LoadTable:
    return read_load_csv(path)


def _csv_table(cfg: LoadConfig) -> LoadTable:
    p = Path(str(cfg.csv_file))
    try:
        mtime = p.stat().st_mtime
    except OSError:
        mtime = -1.0
    return _cached_table(str(p), mtime)


def load_at(t: float | np.ndarray, cfg: LoadConfig) -> tuple:
    """Force magnitude (N) and direction (deg from +x) at times ``t``.

    Parameters
    ----------
    t
        Time(s): dimensionless for the growth example, seconds for activities and
        CSV data; scalar or array of any shape.
    cfg
        The load history.

    Returns
    -------
    force_N, angle_deg
        Floats for a scalar ``t``, else arrays of the shape of ``t``. For
        ``kind="daily"`` the first case's joint force (the load set itself is
        :func:`daily_forces`).
    """
    ta = np.asarray(t, dtype=float)
    if not np.all(np.isfinite(ta)):
        raise LoadCurveError("load_at: times must be finite")
    ang = np.full(ta.shape, float(cfg.angle_deg))
    if cfg.kind == "growth":
        f = growth_force(ta, cfg)
    elif cfg.kind in GAIT_KNOTS:
        f = activity_percent_bw(ta / cfg.period, cfg.kind) * (cfg.body_weight / 100.0)
    elif cfg.kind == "constant":
        f = np.full(ta.shape, float(cfg.constant_force))
    elif cfg.kind == "daily":
        first = cfg.daily_cases()[0]
        f = np.full(ta.shape, float(first.joint_force))
        ang = np.full(ta.shape, joint_direction_deg(first.joint_angle))
    else:
        tab = _csv_table(cfg)
        t0, span = tab.time[0], tab.time[-1] - tab.time[0]
        tt = t0 + np.mod(ta - t0, span)
        scale = cfg.body_weight / 100.0 if cfg.csv_units == "%BW" else 1.0
        if cfg.csv_direction:
            if tab.fx is None:
                raise LoadCurveError(
                    f"LoadConfig.csv_direction=True needs Fx and Fz columns in {cfg.csv_file!r}"
                )
            fx = np.interp(tt, tab.time, tab.fx)
            fz = np.interp(tt, tab.time, tab.fz)
            f = np.hypot(fx, fz) * scale
            ang = np.degrees(np.arctan2(fz, fx))
        else:
            f = np.interp(tt, tab.time, tab.force) * scale
    if ta.ndim == 0:
        return float(f), float(ang)
    return f, ang


def daily_forces(cfg: LoadConfig) -> np.ndarray:
    """(k, 4) forces of the daily load set (:meth:`mechanics.loadset.LoadCase.forces`)."""
    return np.array([c.forces() for c in cfg.daily_cases()])


def peak_force(cfg: LoadConfig) -> float:
    """Peak force (N) of an activity curve (``body_weight`` x published %BW peak)."""
    if cfg.kind not in PEAK_PERCENT_BW:
        raise LoadCurveError(f"peak_force: kind must be one of {tuple(PEAK_PERCENT_BW)}")
    return PEAK_PERCENT_BW[cfg.kind] * cfg.body_weight / 100.0


def peak_time(cfg: LoadConfig) -> float:
    """Time (s) of the peak of an activity curve within the first cycle."""
    if cfg.kind not in GAIT_KNOTS:
        raise LoadCurveError(f"peak_time: kind must be one of {tuple(GAIT_KNOTS)}")
    k = np.array(GAIT_KNOTS[cfg.kind])
    return float(k[np.argmax(k[:, 1]), 0] * cfg.period)
