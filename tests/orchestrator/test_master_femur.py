"""Converged Gauss-Seidel against the monolithic reference on the shipped coarse femur.

Slow (about a minute on two cores): the coarse homogeneous HF femur has 16754
displacement dofs and 2171 coupling nodes; one growth step of dt = 0.05.
"""

from __future__ import annotations

import numpy as np
import pytest

import biology
from orchestrator.convergence import ConvergenceMeasure
from orchestrator.coupling import CouplingConfig, TimeConfig, run_coupled
from orchestrator.monolithic import MonolithicConfig, MonolithicSolver
from orchestrator.participants import BiologyParticipant, MechanicsParticipant

pytestmark = pytest.mark.slow


def test_gauss_seidel_iqn_equals_monolithic_on_the_coarse_femur():
    from mechanics.activities import LoadConfig, load_at
    from mechanics.config import MechanicsConfig, NewtonConfig
    from mechanics.geometry import GeometryConfig, load_geometry
    from mechanics.solver import MechanicsSolver

    tmesh = load_geometry(GeometryConfig(variant="hf", size="coarse", homogeneous=True))
    solver = MechanicsSolver(tmesh, MechanicsConfig(newton=NewtonConfig(rtol=1e-10, inc_rtol=1e-9)))
    params = biology.BiologyParams()
    lc = LoadConfig(kind="growth")

    def load(t):
        return load_at(t, lc)

    rho0 = np.full(solver.n_coupling, params.rho_ref)
    mono = MonolithicSolver(solver, params, load, rho0, config=MonolithicConfig(tol=1e-9))
    cfg = CouplingConfig(
        acceleration="iqn_ils",
        reference="monolithic",
        measures=(
            ConvergenceMeasure(field="rho", kind="relative", tol=1e-10),
            ConvergenceMeasure(field="psi", kind="relative", tol=1e-10),
        ),
        max_iterations=60,
    )
    res = run_coupled(
        MechanicsParticipant(solver, load, rho0),
        BiologyParticipant(params, rho0),
        TimeConfig(t_end=0.05, dt=0.05),
        cfg,
        rho0=rho0,
        reference=mono,
    )
    d = res.steps[0].reference_diff
    assert d["rho"] < 1e-8 and d["u"] < 1e-8, d
    assert np.ptp(res.final["rho"]) > 50.0
