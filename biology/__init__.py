"""Nodal bone density evolution by mass balance (pure numerics).

d rho / dt = c [ (rho/rho*)^(n-m) psi_neo - psi* ], node by node; no files,
no printing, no FMI. See :mod:`biology.integrators` for how the bounds enter.
"""

from biology.integrators import BiologyStep, residual, residual_jacobian, step, step_derivative
from biology.params import (
    DEFAULT_C,
    INTEGRATORS,
    BiologyError,
    BiologyInputError,
    BiologyParameterError,
    BiologyParams,
)
from biology.source import (
    equilibrium_density,
    mass_source,
    mass_source_derivatives,
    stimulus,
    zone_averages,
)

__all__ = [
    "DEFAULT_C",
    "INTEGRATORS",
    "BiologyError",
    "BiologyInputError",
    "BiologyParameterError",
    "BiologyParams",
    "BiologyStep",
    "equilibrium_density",
    "mass_source",
    "mass_source_derivatives",
    "residual",
    "residual_jacobian",
    "step",
    "step_derivative",
    "stimulus",
    "zone_averages",
]
