"""Configurations built from Python: a value of the wrong type is refused naming the field."""

from __future__ import annotations

import pytest

from mechanics.activities import LoadConfig, LoadCurveError
from mechanics.loadset import LoadCase
from orchestrator.coupling import CouplingConfig, CouplingConfigError, TimeConfig
from orchestrator.monolithic import MonolithicConfig, MonolithicConfigError


@pytest.mark.parametrize(
    "make, error, match",
    [
        (lambda: CouplingConfig(omega="0.5"), CouplingConfigError, "CouplingConfig.omega must be a number"),  # noqa: E501
        (lambda: CouplingConfig(max_iterations=float("inf")), CouplingConfigError, "max_iterations must be a whole number, got inf"),  # noqa: E501
        (lambda: CouplingConfig(reuse=2.0), CouplingConfigError, "reuse must be a whole number"),
        (lambda: CouplingConfig(extrapolation=True), CouplingConfigError, "extrapolation must be a whole number, got True"),  # noqa: E501
        (lambda: CouplingConfig(measures=None), CouplingConfigError, "measures must be a list"),
        (lambda: TimeConfig(t_end=1.0, dt="0.1"), CouplingConfigError, "TimeConfig.dt must be a number"),  # noqa: E501
        (lambda: TimeConfig(t_end=1.0, dt=0.1, output_times="0.5"), CouplingConfigError, "output_times must be a list"),  # noqa: E501
        (lambda: TimeConfig(t_end=1.0, dt=0.1, output_times=("x",)), CouplingConfigError, r"output_times\[0\] must be a number"),  # noqa: E501
        (lambda: MonolithicConfig(max_iter="3"), MonolithicConfigError, "max_iter must be a whole number"),  # noqa: E501
        (lambda: LoadConfig(csv_direction="no"), LoadCurveError, "csv_direction must be true or false"),  # noqa: E501
        (lambda: LoadConfig(body_weight=True), LoadCurveError, "body_weight must be a number, got True"),  # noqa: E501
        (lambda: LoadConfig(kind="daily", daily_set="custom", cases=({"name": "a"},)), LoadCurveError, r"cases\[0\] must be a LoadCase"),  # noqa: E501
        (lambda: LoadCase(name=3), ValueError, "LoadCase.name must be a string"),
    ],
)
def test_a_value_of_the_wrong_type_is_refused_naming_the_field(make, error, match):
    """Before: a TypeError, OverflowError or AttributeError, or a value silently kept."""
    with pytest.raises(error, match=match):
        make()


def test_the_measures_may_still_be_given_as_tables():
    c = CouplingConfig(measures=[{"field": "rho", "kind": "relative", "tol": 1e-6}])
    assert c.measures[0].field == "rho"


def test_an_output_time_at_the_start_is_refused():
    """Before: accepted and kept in scenario.toml, but no file was written for it."""
    with pytest.raises(CouplingConfigError, match="output_times value 0.0 is the start time"):
        TimeConfig(t_end=1.0, dt=0.1, output_times=(0.0, 0.5))
