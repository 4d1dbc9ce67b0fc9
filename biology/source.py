"""Stimulus, mass source and its derivatives, equilibrium density, zone averages.

All functions work on nodal arrays of shape (N,) (the coupling nodes,
docs/model.md) and validate their inputs: a bad value raises
:class:`biology.params.BiologyInputError` naming the array, the index and the value.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from biology.params import BiologyInputError, BiologyParams

#: psi_neo values in ``[-PSI_ROUNDOFF, 0)`` (MPa) are round-off of the mechanics, read as 0.
PSI_ROUNDOFF = 1.0e-12


def _first_bad(name: str, arr: np.ndarray, bad: np.ndarray, what: str) -> None:
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise BiologyInputError(f"{name}[{i}] = {float(arr.flat[i])!r} {what}")


def as_nodal(
    name: str,
    value: object,
    *,
    n: int | None = None,
    positive: bool = False,
    nonnegative: bool = False,
) -> np.ndarray:
    """Return ``value`` as a finite float64 array of shape (N,), checked.

    Parameters
    ----------
    name
        Name used in error messages (e.g. ``"psi"``).
    value
        Array-like of shape (N,).
    n
        Expected length, or None for any.
    positive, nonnegative
        Require ``> 0`` or ``>= 0`` entries.

    Raises
    ------
    BiologyInputError
        Wrong shape, non-finite, non-positive or negative entries (names the index).
    """
    raw = np.asarray(value)
    if raw.dtype.kind not in "biuf":
        # complex values would lose their imaginary part, strings would be parsed
        raise BiologyInputError(
            f"{name} must be real numbers, got an array of {raw.dtype} ({raw.dtype.kind!r})"
        )
    arr = np.asarray(raw, dtype=float)
    if arr.ndim != 1:
        raise BiologyInputError(f"{name} must be a 1-D nodal array, got shape {arr.shape}")
    if n is not None and arr.shape[0] != n:
        raise BiologyInputError(f"{name} has shape {arr.shape}, expected ({n},)")
    _first_bad(name, arr, ~np.isfinite(arr), "is not finite")
    if positive:
        _first_bad(name, arr, arr <= 0.0, "is not positive")
    if nonnegative:
        _first_bad(name, arr, arr < 0.0, "is negative")
    return arr


def check_inputs(
    rho: object, psi: object, *, rho_name: str = "rho"
) -> tuple[np.ndarray, np.ndarray]:
    """Validate a density (> 0, finite, 1-D) and a psi_neo (>= 0, finite, same shape).

    Round-off negatives of psi_neo down to ``-PSI_ROUNDOFF`` (1e-12 MPa, about machine
    epsilon times the cortical shear modulus) are read as 0; below that is an error.
    """
    r = as_nodal(rho_name, rho, positive=True)
    p = as_nodal("psi", psi, n=r.shape[0])
    if np.any(p < 0.0):
        _first_bad("psi", p, p < -PSI_ROUNDOFF, "is negative")
        p = np.maximum(p, 0.0)
    return r, p


def check_step_size(H: object) -> float:
    """Validate a step size ``H >= 0`` (finite real)."""
    if isinstance(H, bool | str | bytes):
        raise BiologyInputError(f"H = {H!r} is not a real number")
    try:
        h = float(H)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise BiologyInputError(f"H = {H!r} is not a real number") from None
    if not np.isfinite(h):
        raise BiologyInputError(f"H = {H!r} is not finite")
    if h < 0.0:
        raise BiologyInputError(f"H = {H!r} is negative")
    return h


def fast_power(x: np.ndarray, e: float) -> np.ndarray:
    """``x ** e`` with fast paths for the exponents of the default model (1, -1, 2, -2, 0.5)."""
    if e == 1.0:
        return x
    if e == -1.0:
        return 1.0 / x
    if e == 2.0:
        return x * x
    if e == -2.0:
        return 1.0 / (x * x)
    if e == 0.5:
        return np.sqrt(x)
    return np.power(x, e)


def _stimulus(rho: np.ndarray, psi: np.ndarray, p: BiologyParams) -> tuple[np.ndarray, np.ndarray]:
    """Return ``(x^(n-m), x^(n-m) psi)`` with ``x = rho/rho*``, unchecked."""
    xa = fast_power(rho / p.rho_ref, p.exponent)
    return xa, xa * psi


def stimulus(rho: object, psi: object, params: BiologyParams) -> np.ndarray:
    """Stimulus ``(rho/rho*)^(-m) psi = (rho/rho*)^(n-m) psi_neo``, MPa, shape (N,).

    Parameters
    ----------
    rho
        Nodal density (N,), kg/m^3, > 0.
    psi
        Nodal psi_neo (N,), MPa, >= 0.
    params
        Biology parameters.
    """
    r, q = check_inputs(rho, psi)
    return _stimulus(r, q, params)[1]


def _lazy(s: np.ndarray, p: BiologyParams) -> tuple[np.ndarray, np.ndarray]:
    """Stimulus error with the dead band ``s psi*`` removed, and where it is nonzero."""
    e = s - p.psi_ref
    band = p.lazy_zone * p.psi_ref
    out = np.where(e > band, e - band, np.where(e < -band, e + band, 0.0))
    return out, np.abs(e) > band


def mass_source(rho: object, psi: object, params: BiologyParams) -> np.ndarray:
    """Mass source ``Gamma = c [(rho/rho*)^(n-m) psi_neo - psi*]``, kg/m^3 per time, (N,).

    With ``params.lazy_zone = s`` the error ``S - psi*`` is shrunk by ``s psi*`` towards
    0 and is 0 inside the band (:class:`biology.params.BiologyParams`).
    """
    r, q = check_inputs(rho, psi)
    if params.lazy_zone is not None:
        return params.c * _lazy(_stimulus(r, q, params)[1], params)[0]
    return params.c * (_stimulus(r, q, params)[1] - params.psi_ref)


def _source_and_derivatives(
    rho: np.ndarray, psi: np.ndarray, p: BiologyParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    xa, s = _stimulus(rho, psi, p)
    if p.lazy_zone is not None:
        e, on = _lazy(s, p)
        return p.c * e, np.where(on, p.c * p.exponent * s / rho, 0.0), np.where(on, p.c * xa, 0.0)
    gamma = p.c * (s - p.psi_ref)
    return gamma, p.c * p.exponent * s / rho, p.c * xa


def mass_source_derivatives(
    rho: object, psi: object, params: BiologyParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return ``(Gamma, dGamma/drho, dGamma/dpsi)``, each (N,).

    ``dGamma/drho = c (n-m) S / rho <= 0`` and ``dGamma/dpsi = c (rho/rho*)^(n-m) > 0``
    with the stimulus ``S``.
    """
    r, q = check_inputs(rho, psi)
    return _source_and_derivatives(r, q, params)


def equilibrium_density(psi: object, params: BiologyParams) -> np.ndarray:
    """Density where Gamma vanishes for a fixed psi_neo, clipped to the bounds, (N,).

    ``rho* (psi_neo / psi*)^(1/(m-n))``, clipped to ``[rho_min, rho_max]`` (psi = 0
    gives ``rho_min``). This is the limit of :func:`biology.step` for constant psi.
    """
    q = as_nodal("psi", psi, nonnegative=True)
    with np.errstate(divide="ignore"):
        rho = params.rho_ref * np.power(q / params.psi_ref, 1.0 / (params.m - params.n))
    return np.clip(rho, params.rho_min, params.rho_max)


def zone_averages(field: object, weights: Mapping[str, object]) -> dict[str, float]:
    """Weighted averages ``sum(w f) / sum(w)`` of a nodal field per zone.

    Parameters
    ----------
    field
        Nodal field, shape (N,), finite.
    weights
        Zone name -> node weights (N,), finite, >= 0, positive sum; from the mechanics
        (``MechanicsSolver.zone_node_weights``: ``w_i = int_zone phi_i dA``, so the result
        is the area average of the P1 interpolant over the zone).

    Returns
    -------
    dict
        Zone name -> average (float), in the order of ``weights``.
    """
    f = as_nodal("field", field)
    out: dict[str, float] = {}
    for zone, w in weights.items():
        wz = as_nodal(f"weights[{zone!r}]", w, n=f.shape[0], nonnegative=True)
        total = float(wz.sum())
        if total <= 0.0:
            raise BiologyInputError(f"weights[{zone!r}] sum to {total!r}; zone has no nodes")
        # an elementwise product and numpy's pairwise sum, not a BLAS dot: a threaded BLAS
        # on a loaded machine made this wait for a second thread (tens of ms per call).
        # The weights normalized first: every partial sum is then a partial convex
        # combination, bounded by max |f|, so finite inputs give a finite average
        out[zone] = float(np.multiply(wz / total, f).sum())
    return out
