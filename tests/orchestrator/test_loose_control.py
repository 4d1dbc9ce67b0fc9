"""Loose coupling with error control by step doubling.

The explicit staggering is first order and only conditionally stable (a density node
relaxes with the time constant rho / (5 c psi*); after a load jump far below dt). With
``step_control = "doubling"`` the master estimates each step's error (one pass over H
against two over H/2), shrinks or grows the step and lands on the dt grid; where the
tolerance cannot be met above ``min_macro_step`` it stops at once with one message.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))

from toy import ToyMechanics  # noqa: E402

import biology  # noqa: E402
from orchestrator.cli import main  # noqa: E402
from orchestrator.coupling import (  # noqa: E402
    CouplingConfig,
    CouplingConfigError,
    StepFailedError,
    TimeConfig,
    run_coupled,
)
from orchestrator.participants import BiologyParticipant, MechanicsParticipant  # noqa: E402

PARAMS = biology.BiologyParams(c=8e4)
TIME = TimeConfig(t_end=2.0, dt=0.1, output_times=(1.0, 2.0))
TIGHT = CouplingConfig(
    max_iterations=300,
    measures=({"field": "rho", "tol": 1e-10}, {"field": "psi", "tol": 1e-10}),
)


def load(t):
    """Ramp to 5 on [0, 0.1], +5 just after each unit time (left-continuous, as example 2)."""
    t = float(t)
    return (50.0 * t if t <= 0.1 else 5.0 * (1 + np.floor(t - 1e-9))), -90.0


def run(cfg, time=TIME):
    mech = ToyMechanics()
    rho0 = np.full(mech.n_coupling, 800.0)
    M = MechanicsParticipant(mech, load, rho0)
    B = BiologyParticipant(PARAMS, rho0)
    return run_coupled(M, B, time, cfg, rho0=rho0, psi_ref=PARAMS.psi_ref)


@pytest.fixture(scope="module")
def fine():
    """Iterative (converged) coupling with a 64 times smaller step: time-accurate."""
    return run(TIGHT, TimeConfig(t_end=2.0, dt=0.1 / 64, output_times=(1.0, 2.0)))


def test_step_control_tracks_the_time_accurate_solution(fine):
    errs = []
    for tol in (1e-3, 1e-4):
        r = run(CouplingConfig(mode="loose", step_control="doubling", error_tol=tol))
        est = np.array([s.error_estimate for s in r.steps])
        assert np.all(est <= tol)
        hs = np.array([s.H for s in r.steps])
        assert hs.min() < 0.2 * hs.max()  # the step was shrunk and grown again
        assert r.output_times == pytest.approx([1.0, 2.0])  # on the dt grid
        err = np.max(np.abs(r.final["rho"] - fine.final["rho"])) / 800.0
        # the global error stays below the sum of the per-step estimates
        assert err <= est.sum(), (tol, err, est.sum())
        errs.append(err)
    assert errs[1] < 0.7 * errs[0]
    # the plain loose run with the grid step is less accurate than either
    plain = run(CouplingConfig(mode="loose"))
    assert np.max(np.abs(plain.final["rho"] - fine.final["rho"])) / 800.0 > 2 * errs[0]


def test_step_control_says_at_once_when_the_tolerance_cannot_be_met():
    cfg = CouplingConfig(mode="loose", step_control="doubling", error_tol=1e-6, min_macro_step=0.02)
    with pytest.raises(StepFailedError, match="cannot meet error_tol=1e-06 at t=0") as ei:
        run(cfg)
    assert "largest step that met it" in str(ei.value)
    assert len(ei.value.result.steps) == 0  # the first step: nothing was run for long


@pytest.mark.parametrize(
    "kw, word", [({"step_control": "adaptive"}, "step_control"), ({"error_tol": 0.0}, "error_tol")]
)
def test_bad_step_control_settings_are_named(kw, word):
    with pytest.raises(CouplingConfigError, match=word):
        CouplingConfig(mode="loose", **kw)


def test_loose_coupling_runs_the_shipped_scenario_through_the_load_jump(tmp_path):
    """Example 2, coarse HF, in process, past the 100 -> 350 N jump at t = 0.1 (the case
    that used to fail: the density overshot to rho_min within one step of 0.05)."""
    out = tmp_path / "run"
    args = ["run", "example2", "--in-process", "--out", str(out), "-q", "--no-figures"]
    for kv in (
        'coupling.mode="loose"',
        "time.t_end=0.15",
        "time.output_times=[0.15]",
        'variants=["hf"]',
        "output.vtu=false",
    ):
        args += ["--set", kv]
    assert main(args) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "complete"
    rows = (out / "coupling.csv").read_text().splitlines()[1:]
    hs = [float(r.split(",")[4]) for r in rows]
    assert len(hs) > 3 and min(hs) < 0.05 / 4  # the controller shrank the step
    # the stability bound at rest, 2 rho* / ((3n - m) c psi*), and the steps taken
    assert summary["loose_stability"]["step_at_rest"] == pytest.approx(1600 / 3e4)
    steps = summary["units"]["hf"]["loose_steps"]
    assert steps["accepted"] == len(hs) and steps["H_min"] == pytest.approx(min(hs))
    retries = sum(int(r.split(",")[7]) for r in rows)
    assert steps["rejected"] == retries
    # after the jump the accepted steps stay below the bound at rest (the stimulus is
    # above psi* there, which lowers the bound, and the error estimate limits them too)
    assert max(hs[2:]) < summary["loose_stability"]["step_at_rest"]


def test_a_resumed_controlled_loose_run_takes_the_same_steps(tmp_path):
    """The step controller's next step is part of the master's checkpointed state: a run
    stopped after a few steps and resumed takes the uninterrupted run's steps (before: the
    resume started again at dt, 138 steps against 117 to t = 1, 3e-4 off in psi)."""
    from orchestrator.results import read_csv
    from orchestrator.scenario import load_scenario
    from orchestrator.study import InjectedFailure, resume_study, run_study

    sets = [
        'coupling.mode="loose"',
        "time.t_end=0.3",
        "time.output_times=[0.3]",
        'variants=["hf"]',
        "output.vtu=false",
        "output.figures=false",
        "output.checkpoint_interval=0",
    ]
    whole, part = tmp_path / "whole", tmp_path / "part"
    run_study(load_scenario("example2", sets), whole, in_process=True, jobs=1)
    with pytest.raises(InjectedFailure):
        run_study(load_scenario("example2", sets), part, in_process=True, jobs=1, fail_after=2)
    resume_study(part, jobs=1)
    a, b = read_csv(whole / "coupling.csv"), read_csv(part / "coupling.csv")
    assert len(a) == len(b) > 8
    for ra, rb in zip(a, b, strict=True):
        assert float(ra["H"]) == pytest.approx(float(rb["H"]), rel=1e-9)
    za, zb = read_csv(whole / "zones.csv"), read_csv(part / "zones.csv")
    for ra, rb in zip(za, zb, strict=True):
        assert float(ra["rho"]) == pytest.approx(float(rb["rho"]), rel=1e-8)
