"""Cost figures of finished growth-study runs (``bone-cosim run`` output directories).

Reads each run's ``coupling.csv`` (per step: coupling iterations, time in the
mechanics, factorizations and their wall time, all measured in that run) and
``scenario.toml`` (mesh size), and prints per femur:

- mechanics time per step and per coupling iteration,
- factorizations per step and the mean time of one factorization *in the same run*,
- the cost ratio: mechanics time per step / one factorization (the run's mean,
  and the median over the steps of their mean factorization time, which the one-time
  symbolic analysis and rare SuperLU fallbacks do not move), and the same for the whole
  macro step (``time_step_s``: both units and the master),

and, given runs at several mesh sizes, the fitted exponents of the mechanics time per step
and of the whole macro step against the number of DOF (displacement + density), per femur.

Usage::

    bone-cosim run example2 --set geometry.size=coarse --out runs/coarse -q
    bone-cosim run example2 --set geometry.size=medium --out runs/medium -q
    bone-cosim run example2 --set geometry.size=paper  --out runs/paper  -q
    python tests/benchmarks/study_cost.py runs/coarse runs/medium runs/paper
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from orchestrator.results import read_csv
from orchestrator.scenario import load_scenario
from orchestrator.study import summarize


def _dofs(sc, variant: str) -> int:
    """Displacement DOF (P2, 2 per node) + density DOF (bone vertices) of a femur mesh."""
    from mechanics.geometry import load_geometry
    from mechanics.solver import MechanicsSolver

    sv = replace(sc, geometry=replace(sc.geometry, variant=variant))
    s = MechanicsSolver(load_geometry(sv.geometry), sv.mechanics)
    return int(s.n_dofs + s.n_coupling)


def run_cost(out: Path) -> list[dict]:
    """Per femur cost figures of one run directory."""
    sc = load_scenario(out / "scenario.toml")
    rows = read_csv(out / "coupling.csv")
    summary = (
        json.loads((out / "summary.json").read_text()) if (out / "summary.json").is_file() else {}
    )
    res = []
    for variant in sc.variants:
        r = [x for x in rows if x["femur"] == variant and x["activity"] == "growth"]
        if not r:
            continue
        steps = len(r)
        its = sum(int(x["iterations"]) for x in r)
        mech = sum(float(x["time_mechanics_s"]) for x in r)
        # the run's own figures, as summary.json has them (mean and median factorization,
        # whole-step time); recomputed from the rows, so older runs work too
        cost = summarize([], r, "growth")["units"][variant].get("cost", {})
        one = cost.get("mean_factorization_s")
        median = cost.get("median_factorization_s")
        step_s = cost.get("time_step_s")
        res.append(
            {
                "run": str(out),
                "size": sc.geometry.size,
                "femur": variant,
                "dofs": _dofs(sc, variant),
                "steps": steps,
                "iterations": its,
                "mech_s": mech,
                "mech_per_step": mech / steps,
                "mech_per_iteration": mech / its,
                "factorizations": cost.get("factorizations") if one else None,
                "one_factorization_s": one,
                "ratio": cost.get("mechanics_per_step_in_factorizations"),
                "median_factorization_s": median,
                "ratio_median": cost.get("mechanics_per_step_in_median_factorizations"),
                "step_s": step_s,
                "step_per_step": step_s / steps if step_s is not None else None,
                "step_ratio": cost.get("step_in_factorizations"),
                "step_ratio_median": cost.get("step_in_median_factorizations"),
                "run_time_s": summary.get("run_time_s"),
            }
        )
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    a = ap.parse_args(argv)
    all_rows = []
    for out in a.runs:
        if not (out / "coupling.csv").is_file() or not (out / "scenario.toml").is_file():
            ap.error(f"{out}: not the output directory of a run (no coupling.csv, scenario.toml)")
        rows = run_cost(out)
        if not rows:
            print(f"{out}: no coupled growth units (an activities study has no coupling cost)")
        all_rows += rows
        for c in rows:
            parts = [
                f"{c['run']}: {c['femur']} {c['size']}, {c['dofs']} DOF, {c['steps']} steps, "
                f"{c['iterations'] / c['steps']:.2f} coupling it/step; mechanics "
                f"{c['mech_s']:.1f} s = {c['mech_per_step']:.3f} s/step, "
                f"{c['mech_per_iteration']:.3f} s/iteration"
            ]
            if c["factorizations"] is not None:
                n = c["factorizations"]
                parts.append(f"; {n} factorizations ({n / c['steps']:.2f}/step)")
            if c["ratio"] is not None:
                parts.append(
                    f", one factorization {c['one_factorization_s']:.3f} s (same run); "
                    f"mechanics per step = {c['ratio']:.2f} factorizations"
                )
            if c["ratio_median"] is not None:
                parts.append(
                    f"; against the median step's factorization "
                    f"({c['median_factorization_s']:.3f} s): {c['ratio_median']:.2f}"
                )
            if c["step_ratio"] is not None:
                parts.append(
                    f"; whole step (both units and the master) {c['step_s'] / c['steps']:.3f} s"
                    f" = {c['step_ratio']:.2f} factorizations"
                )
                if c["step_ratio_median"] is not None:
                    parts.append(f" ({c['step_ratio_median']:.2f} against the median)")
            if c["run_time_s"] is not None:
                parts.append(f"; run {c['run_time_s']:.0f} s")
            line = "".join(parts)
            print(line)
    for femur in sorted({c["femur"] for c in all_rows}):
        # one point per mesh size (the mean of repeated runs of that size)
        for key, what in (("mech_per_step", "mechanics"), ("step_per_step", "whole macro step")):
            by_dofs: dict[int, list[float]] = {}
            for c in all_rows:
                if c["femur"] == femur and c[key] is not None:
                    by_dofs.setdefault(c["dofs"], []).append(c[key])
            pts = sorted((d, float(np.mean(v))) for d, v in by_dofs.items())
            if len(pts) >= 2:
                x, y = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
                k = np.polyfit(x, y, 1)[0]
                print(
                    f"{femur}: {what} time per step ~ DOF^{k:.2f} "
                    f"({', '.join(f'{d} DOF {t:.3f} s' for d, t in pts)})"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
