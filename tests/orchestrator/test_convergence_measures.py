import numpy as np
import pytest

from orchestrator.convergence import ConvergenceConfigError, ConvergenceMeasure, ConvergenceMonitor


def test_absolute_relative_and_residual_relative_measures():
    mon = ConvergenceMonitor(
        [
            ConvergenceMeasure(field="rho", kind="absolute", tol=1e-3),
            ConvergenceMeasure(field="rho", kind="relative", tol=1e-3, norm="max"),
            ConvergenceMeasure(field="psi", kind="residual_relative", tol=0.5),
        ]
    )
    x = np.array([3.0, 4.0])
    ok, vals = mon.evaluate(
        {"rho": np.array([0.0, 1e-4]), "psi": np.array([2.0])}, {"rho": x, "psi": np.array([1.0])}
    )
    assert [v.value for v in vals] == pytest.approx([1e-4, 1e-4 / 4.0, 1.0])
    assert not ok  # the residual-relative measure is 1 at the first iteration
    ok, vals = mon.evaluate(
        {"rho": np.array([0.0, 1e-4]), "psi": np.array([0.5])}, {"rho": x, "psi": np.array([1.0])}
    )
    assert vals[2].value == pytest.approx(0.25) and ok
    mon.reset()
    ok, vals = mon.evaluate(
        {"rho": np.zeros(2), "psi": np.array([0.5])}, {"rho": x, "psi": np.array([1.0])}
    )
    assert vals[2].value == 1.0


def test_combine_any_and_errors():
    ms = [
        ConvergenceMeasure(field="rho", kind="absolute", tol=1.0),
        ConvergenceMeasure(field="psi", kind="absolute", tol=1e-9),
    ]
    res = {"rho": np.zeros(2), "psi": np.ones(2)}
    assert ConvergenceMonitor(ms, "any").evaluate(res, res)[0]
    assert not ConvergenceMonitor(ms, "all").evaluate(res, res)[0]
    with pytest.raises(ConvergenceConfigError, match="combine"):
        ConvergenceMonitor(ms, "most")
    with pytest.raises(ConvergenceConfigError, match="norm"):
        ConvergenceMeasure(field="rho", norm="l1")
    with pytest.raises(ConvergenceConfigError, match="not an exchanged field"):
        ConvergenceMonitor([ConvergenceMeasure(field="u")]).evaluate(res, res)


def test_nan_residual_never_converges():
    mon = ConvergenceMonitor([ConvergenceMeasure(field="rho", kind="absolute", tol=1.0)])
    ok, _ = mon.evaluate({"rho": np.array([np.nan])}, {"rho": np.array([1.0])})
    assert not ok
