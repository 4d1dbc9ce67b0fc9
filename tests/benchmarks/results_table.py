"""Print the README results table (the paper against our model) from run output directories.

Reads only the files a run writes (``summary.json``, ``zones.csv``, ``coupling.csv``,
``scenario.toml`` and, for the prosthesis neck, the example-1 VTU at the walking peak),
so the table can be regenerated from any pair of runs (the default run, through the FMUs,
or ``--in-process``: the same numbers to the coupling tolerance)::

    bone-cosim run example2 --out runs/ex2 -q
    bone-cosim run example1 --out runs/ex1 -q
    python tests/benchmarks/results_table.py --ex1 runs/ex1 --ex2 runs/ex2
    python tests/benchmarks/results_table.py --ex1 runs/ex1 --ex2 runs/ex2 --check README.md
    python tests/benchmarks/results_table.py --ex1 runs/ex1 --ex2 runs/ex2 --write README.md

``--check FILE`` compares the table between the markers ``<!-- results-table:begin -->``
and ``<!-- results-table:end -->`` of FILE with the one the runs give (exit code 1 and a
diff if they differ); ``--write FILE`` replaces it. ``--ex2`` takes one or more
directories (e.g. HF and FP run separately with ``--set 'variants=["hf"]'``); their femurs
are merged (a femur in a later directory replaces the same femur of an earlier one, so
``--ex2 BASE FP_VARIANT`` compares a modified FP with the base HF). Either option may be
left out. Quantities that need a femur the runs do not have are printed as ``n/a``.
"""

from __future__ import annotations

import argparse
import difflib
import json
import math
import sys
from pathlib import Path

import numpy as np

from orchestrator.results import read_csv, read_pvd

ACTIVITIES = ("walking", "stairs_up", "stairs_down")
YIELD_CORTICAL = (182.0, 115.0)  # compression, tension (MPa), Cowin & Doty 2007


def _f(x: float | None, fmt: str = ".0f") -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:{fmt}}"


# --------------------------------------------------------------------------- example 2
class Growth:
    """The example-2 outputs of one or more run directories, merged by femur."""

    def __init__(self, dirs: list[Path]) -> None:
        self.units: dict[str, dict] = {}
        self.rows: dict[str, list[dict]] = {}
        self.coupling: dict[str, list[dict]] = {}
        self.run_time: dict[str, float] = {}
        self.scenario: dict = {}
        self.fmu: dict[str, bool | None] = {}
        for d in dirs:
            s = json.loads((d / "summary.json").read_text())
            self.scenario = self.scenario or s.get("scenario", {})
            femurs = [u for u in s["units"] if u in ("hf", "fp")]
            for femur in femurs:
                self.units[femur] = s["units"][femur]
                self.run_time[femur] = s.get("run_time_s", float("nan")) / len(femurs)
                self.fmu[femur] = s.get("fmu")
            # a femur found in a later directory replaces the same femur of an earlier one
            for target, name in ((self.rows, "zones.csv"), (self.coupling, "coupling.csv")):
                got: dict[str, list[dict]] = {}
                for r in read_csv(d / name):
                    if r["activity"] == "growth":
                        got.setdefault(r["femur"], []).append(r)
                target.update(got)
            self.status = s.get("status")
        self.psi_ref = float(self.scenario.get("biology", {}).get("psi_ref", 0.01))

    def zone(self, femur: str, zone: str) -> list[dict]:
        """Rows of one zone of one femur, by step."""
        return sorted(
            (r for r in self.rows.get(femur, []) if r["zone"] == zone), key=lambda r: r["step"]
        )

    def at(self, femur: str, zone: str, t: float, key: str = "rho") -> float | None:
        """Value of ``key`` in a zone at the step nearest to ``t``."""
        rows = self.zone(femur, zone)
        if not rows:
            return None
        r = min(rows, key=lambda r: abs(r["t"] - t))
        return r[key] if abs(r["t"] - t) < 1e-6 else None

    def profile(self, femur: str) -> dict:
        return self.units.get(femur, {}).get("shaft_profile", {})

    def relaxation(self) -> list[tuple[str, str, float, float, float, float]]:
        """End of each load plateau: (femur, zone, t, load, |stimulus/psi* - 1|, |drho|/rho).

        The last step of each constant-load plateau (just before the next increase, and
        the last step of the run); ``drho`` is the density change over that last step.
        """
        out = []
        for femur in self.rows:
            for zone in sorted({r["zone"] for r in self.rows[femur]}):
                rows = self.zone(femur, zone)
                for i in range(1, len(rows)):
                    last = i == len(rows) - 1
                    if last or rows[i + 1]["load_N"] > rows[i]["load_N"] + 1e-9:
                        if rows[i]["load_N"] != rows[i - 1]["load_N"]:
                            continue  # a one-step plateau (the ramp)
                        r, p = rows[i], rows[i - 1]
                        out.append(
                            (
                                femur,
                                zone,
                                r["t"],
                                r["load_N"],
                                abs(r["stimulus"] / self.psi_ref - 1.0),
                                abs(r["rho"] - p["rho"]) / r["rho"],
                            )
                        )
        return out

    def iterations(self, femur: str) -> dict:
        rows = self.coupling.get(femur, [])
        if not rows:
            return {}
        it = np.array([r["iterations"] for r in rows], dtype=float)
        return {
            "steps": len(rows),
            "total": int(it.sum()),
            "mean": float(it.mean()),
            "max": int(it.max()),
            "mech_s": float(sum(r["time_mechanics_s"] for r in rows)),
            "bio_s": float(sum(r["time_biology_s"] for r in rows)),
            "not_converged": sum(1 for r in rows if r["status"] != "converged"),
        }


# --------------------------------------------------------------------------- example 1
class Activities:
    """The example-1 outputs of one run directory."""

    def __init__(self, d: Path) -> None:
        self.dir = d
        s = json.loads((d / "summary.json").read_text())
        self.units = s["units"]
        self.run_time = s.get("run_time_s", float("nan"))
        self.status = s.get("status")
        self.scenario = s.get("scenario", {})
        self.coupling = read_csv(d / "coupling.csv")
        self.fmu = s.get("fmu")

    def zone_peak(self, femur: str, activity: str, zone: str) -> float | None:
        z = self.units.get(f"{femur}_{activity}", {}).get("zones", {}).get(zone)
        return z["peak_von_mises"] if z else None

    def at_peak(self, femur: str, activity: str, region: str) -> float | None:
        u = self.units.get(f"{femur}_{activity}", {})
        return u.get("at_peak", {}).get(f"peak_von_mises_{region}")

    def neck(self, activity: str = "walking") -> dict | None:
        """Von Mises stress in the prosthesis neck (FP) at the load peak of ``activity``.

        Stem cells between the head and the shoulder of the stem body (distance s from
        the head centre along the neck axis in [R + 3, s_shoulder - 3] mm); the mid-neck
        band is s within +-4 mm of the middle of that span. Returns max and mean of the
        neck and the mean of the mid-neck band (MPa).
        """
        from mechanics.femur import landmarks
        from mechanics.geometry import FemurParameters

        pvd = self.dir / f"fp_{activity}.pvd"
        if not pvd.is_file():
            return None
        import meshio

        tp = self.units.get(f"fp_{activity}", {}).get("peak_load_t")
        series = read_pvd(pvd)
        t, path = min(series, key=lambda x: abs(x[0] - (tp if tp is not None else x[0])))
        m = meshio.read(path)
        geo = self.scenario.get("geometry", {}).get("femur", {})
        p = FemurParameters(**geo)
        lm = landmarks(p)
        names = sorted(["cortical", "spongy", "stem", "head"])  # FP regions, sorted
        region = m.cell_data["region"][0]
        vm = m.cell_data["von_mises"][0]
        tri = m.cells_dict["triangle"]
        cen = m.points[tri, :2].mean(axis=1)
        d = cen - lm.head_center
        s = -(d @ lm.neck_dir)  # distance from the head centre towards the shaft
        # shoulder: where the neck axis meets the medial face of the stem body
        x_face = -0.5 * p.stem_diameter
        s_sh = abs((x_face - lm.head_center[0]) / lm.neck_dir[0])
        r = 0.5 * p.implant_head_diameter  # the implant head is centred on the head centre
        stem = region == names.index("stem")
        neck = stem & (s > r + 3.0) & (s < s_sh - 3.0) & (cen[:, 0] < x_face)
        mid = 0.5 * (r + 3.0 + s_sh - 3.0)
        band = neck & (np.abs(s - mid) < 4.0)
        if not neck.any():
            return None
        return {
            "t": t,
            "max": float(vm[neck].max()),
            "mean": float(vm[neck].mean()),
            "mid_mean": float(vm[band].mean()) if band.any() else float("nan"),
            "stem_max": float(vm[stem].max()),
        }


# --------------------------------------------------------------------------- table
def table(ex1: Activities | None, ex2: Growth | None) -> str:
    L: list[str] = ["| quantity | paper | ours |", "|---|---|---|"]

    def row(q: str, paper: str, ours: str) -> None:
        L.append(f"| {q} | {paper} | {ours} |")

    if ex2 is not None:
        walls = []
        canal = []
        for f in ("hf", "fp"):
            p = ex2.profile(f)
            if p:
                walls.append(
                    f"{f.upper()} {_f(p['medial_wall_max_rho'])} / {_f(p['lateral_wall_max_rho'])}"
                )
                canal.append(f"{f.upper()} {_f(p['canal_min_rho'])}-{_f(p['canal_mean_rho'])}")
        row(
            "cortical wall density, medial / lateral (ex. 2, t = 7, shaft at zone 1 height)",
            "about 1800 kg/m³ both",
            ", ".join(walls) or "n/a",
        )
        row(
            "medullary canal density (same section, min-mean)",
            "about 800 kg/m³",
            ", ".join(canal) or "n/a",
        )
        z1 = ex2.units.get("hf", {}).get("zones", {}).get("zone1", {})
        z2 = ex2.units.get("fp", {}).get("zones", {}).get("zone2", {})
        hf_max = ex2.units.get("hf", {}).get("max_rho")
        row(
            "zone 1 peak density",
            "1915 kg/m³",
            f"{_f(z1.get('peak_rho'))} at t = {_f(z1.get('peak_rho_t'), 'g')} (zone-area average;"
            f" zone 2 (FP) {_f(z2.get('peak_rho'))}; HF maximum nodal density {_f(hf_max)})",
        )
        parts = []
        for t in (7.0, 1.0):
            a, b = ex2.at("fp", "zone4", t), ex2.at("hf", "zone3", t)
            ratio = f"{a / b:.2f}" if a is not None and b else "n/a"
            parts.append(f"t = {t:g}: {_f(a)} against {_f(b)} (ratio {ratio})")
        row(
            "zone 4 (FP) against the same place in HF (zone 3)",
            "about 1000 against 1550 (t = 7)",
            "; ".join(parts),
        )
        rel = ex2.relaxation()
        if rel:
            st = max(rel, key=lambda x: x[4])
            dr = max(rel, key=lambda x: x[5])
            t_last = max(x[2] for x in rel)
            ok = [x for x in rel if x[2] < t_last - 1e-6]
            st_ok = max(ok, key=lambda x: x[4]) if ok else st
            row(
                "relaxation after each load step (end of each unit step)",
                "density settles, stimulus = psi*",
                f"max abs(stimulus/psi* - 1) = {st_ok[4]:.1e} before t = {t_last:g} "
                f"(worst {st_ok[1]} {st_ok[0].upper()} t = {st_ok[2]:g}); overall worst "
                f"{st[4]:.1e} ({st[1]} {st[0].upper()} t = {st[2]:g}); "
                f"max abs(drho)/rho over the last step = {dr[5]:.1e} "
                f"({dr[1]} {dr[0].upper()} t = {dr[2]:g})",
            )
    if ex1 is not None:
        parts = []
        for a in ACTIVITIES:
            parts.append(
                f"{_f(ex1.zone_peak('hf', a, 'zone1'))} / {_f(ex1.zone_peak('fp', a, 'zone2'))}"
                f" {a.replace('_', ' ')}"
            )
        row(
            "zone 1 / zone 2 von Mises (ex. 1, peak over the cycle, MPa)",
            "similar, highest for stairs down",
            ", ".join(parts),
        )
        parts = [
            f"{_f(ex1.zone_peak('hf', a, 'zone3'))} / {_f(ex1.zone_peak('fp', a, 'zone4'))}"
            f" {a.replace('_', ' ')}"
            for a in ACTIVITIES
        ]
        row("zone 3 above zone 4 (ex. 1, MPa)", "yes", ", ".join(parts))
        parts = []
        for f in ("hf", "fp"):
            vals = [ex1.at_peak(f, a, "cortical") for a in ACTIVITIES]
            sp = [ex1.at_peak(f, a, "spongy") for a in ACTIVITIES]
            if any(v is not None for v in vals):
                parts.append(
                    f"{f.upper()} cortical {'/'.join(_f(v) for v in vals)}, spongy "
                    f"{'/'.join(_f(v) for v in sp)}"
                )
        row(
            "peak element von Mises in bone at each activity's load peak "
            "(walking/stairs up/stairs down, MPa) against yield (182 compression, 115 tension)",
            "all below yield",
            "; ".join(parts) or "n/a",
        )
        head = [ex1.at_peak("fp", a, "head") for a in ACTIVITIES]
        stem = [ex1.at_peak("fp", a, "stem") for a in ACTIVITIES]
        necks = {a: ex1.neck(a) for a in ACTIVITIES}
        neck_s = "/".join(_f(n["mid_mean"]) if n else "n/a" for n in necks.values())
        neck_m = "/".join(_f(n["max"]) if n else "n/a" for n in necks.values())
        row(
            "prosthesis neck stress (walking/stairs up/stairs down, MPa)",
            "70-97 MPa",
            f"Ti neck, mid-neck section mean {neck_s}, neck max {neck_m}; steel head peak "
            f"{'/'.join(_f(v) for v in head)}; Ti stem peak {'/'.join(_f(v) for v in stem)}"
            " (neck-shoulder corner)",
        )
    return "\n".join(L)


def run_info(ex1: Activities | None, ex2: Growth | None) -> str:
    L = []
    if ex2 is not None:
        sc = ex2.scenario
        L.append(
            f"ex. 2: status {ex2.status}; geometry {sc.get('geometry', {}).get('size')}, "
            f"{sc.get('mechanics', {}).get('hypothesis')}, thickness "
            f"{sc.get('mechanics', {}).get('thickness')} mm, c = {sc.get('biology', {}).get('c')}"
            f", dt = {sc.get('time', {}).get('dt')}, t_end = {sc.get('time', {}).get('t_end')}"
        )
        for f in ("hf", "fp"):
            it = ex2.iterations(f)
            if it:
                L.append(
                    f"  {f.upper()}: {it['steps']} steps, {it['total']} coupling iterations "
                    f"(mean {it['mean']:.2f}, max {it['max']}, not converged "
                    f"{it['not_converged']}), mechanics {it['mech_s']:.0f} s, biology "
                    f"{it['bio_s']:.1f} s"
                )
        ratios = []
        for t in range(1, 8):
            a, b = ex2.at("fp", "zone4", t, "strain"), ex2.at("hf", "zone3", t, "strain")
            ratios.append(f"{a / b:.2f}" if a is not None and b else "n/a")
        L.append(f"  zone 4 (FP) / zone 3 (HF) strain at t = 1..7: {' '.join(ratios)}")
        how = {True: "FMUs", False: "in process", None: "?"}
        L.append(
            f"  run time (summary.json) {sum(ex2.run_time.values()):.0f} s; participants: "
            + ", ".join(f"{f.upper()} {how[v]}" for f, v in ex2.fmu.items())
        )
    if ex1 is not None:
        sc = ex1.scenario
        steps = len(ex1.coupling)
        it = sum(int(r["iterations"]) for r in ex1.coupling)
        L.append(
            f"ex. 1: status {ex1.status}; thickness {sc.get('mechanics', {}).get('thickness')} "
            f"mm, dt = {sc.get('time', {}).get('dt')}; {steps} steps, {it} solves; run time "
            f"{ex1.run_time:.0f} s; participants: "
            f"{ {True: 'FMUs', False: 'in process'}.get(ex1.fmu, '?') }"
        )
    return "\n".join(L)


BEGIN = "<!-- results-table:begin -->"
END = "<!-- results-table:end -->"


class TableMarkerError(ValueError):
    """The document has no (or a malformed) pair of results-table markers."""


def _span(text: str, name: str = "the document") -> tuple[int, int]:
    """Start and end offsets of the text between the two markers of ``text``."""
    if text.count(BEGIN) != 1 or text.count(END) != 1:
        raise TableMarkerError(
            f"{name} must hold exactly one {BEGIN} and one {END} line around the results "
            f"table (found {text.count(BEGIN)} and {text.count(END)})"
        )
    i, j = text.index(BEGIN) + len(BEGIN), text.index(END)
    if j < i:
        raise TableMarkerError(f"{name}: {END} comes before {BEGIN}")
    return i, j


def extract_table(text: str, name: str = "the document") -> str:
    """The table between the markers (without surrounding blank lines)."""
    i, j = _span(text, name)
    return text[i:j].strip("\n")


def splice_table(text: str, table_md: str, name: str = "the document") -> str:
    """``text`` with the table between the markers replaced by ``table_md``."""
    i, j = _span(text, name)
    return text[:i] + "\n" + table_md.strip("\n") + "\n" + text[j:]


def check_table(text: str, table_md: str, name: str = "the document") -> list[str]:
    """Unified diff between the table of ``text`` and ``table_md`` (empty: they match)."""
    have = extract_table(text, name).splitlines()
    want = table_md.strip("\n").splitlines()
    return list(difflib.unified_diff(have, want, f"{name} (table)", "the runs", lineterm="", n=0))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ex1", type=Path, help="output directory of an example-1 run")
    ap.add_argument("--ex2", type=Path, nargs="+", help="output directories of example-2 runs")
    what = ap.add_mutually_exclusive_group()
    what.add_argument(
        "--check",
        type=Path,
        metavar="FILE",
        help="compare the table between the results-table markers of FILE with the runs'",
    )
    what.add_argument(
        "--write",
        type=Path,
        metavar="FILE",
        help="replace the table between the results-table markers of FILE by the runs'",
    )
    a = ap.parse_args(argv)
    if not (a.ex1 or a.ex2):
        ap.error("give --ex1 and/or --ex2 run directories")
    for d in [a.ex1, *(a.ex2 or [])]:
        if d is not None and not (d / "summary.json").is_file():
            ap.error(f"{d}: not the output directory of a finished run (no summary.json)")
    ex1 = Activities(a.ex1) if a.ex1 else None
    ex2 = Growth(a.ex2) if a.ex2 else None
    t_end = float((ex2.scenario.get("time", {}) if ex2 else {}).get("t_end", 7.0))
    if ex2 is not None and t_end < 7.0 - 1e-9:
        print(
            f"results_table.py: warning: the rows name the paper's times (up to t = 7); these "
            f"runs end at t = {t_end:g}, so the later rows hold their last step",
            file=sys.stderr,
        )
    md = table(ex1, ex2)
    doc = a.check or a.write
    if doc is not None:
        try:
            text = doc.read_text()
            if a.check:
                diff = check_table(text, md, str(doc))
                if diff:
                    print("\n".join(diff))
                    print(f"{doc}: the results table differs from the runs' (lines above)")
                    return 1
                print(f"{doc}: the results table matches the runs")
                return 0
            doc.write_text(splice_table(text, md, str(doc)))
            print(f"{doc}: results table written")
            return 0
        except (OSError, TableMarkerError) as e:
            print(f"results_table.py: error: {e}", file=sys.stderr)
            return 2
    print(md)
    print()
    print(run_info(ex1, ex2))
    if ex2 is not None:
        print(
            "\nrelaxation at the end of each load plateau (femur zone t load |stim/psi*-1|"
            " |drho|/rho):"
        )
        for x in ex2.relaxation():
            print(f"  {x[0]} {x[1]} t={x[2]:g} F={x[3]:g} {x[4]:.2e} {x[5]:.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
