"""One macro step of the nodal mass balance, and its residual for a monolithic Newton.

Per node, with psi_neo held constant over the step and ``h = H / substeps``, each
sub-step ``rho_j -> rho_{j+1}`` solves (theta = 1: backward Euler, theta = 1/2:
trapezoidal)::

    g(x) = x - b_j - h theta Gamma(x) = 0,   b_j = rho_j + h (1 - theta) Gamma(rho_j)

**How the bounds enter.** For ``m > n`` and ``psi >= 0``, ``dGamma/drho <= 0``, so
``g`` is strictly increasing (``g' >= 1``) and the sub-step has exactly one
solution of the variational inequality on ``K = [rho_min, rho_max]``:

    x in K,  g(x) (v - x) >= 0  for all v in K,

which (g monotone) is the projection onto ``K`` of the unconstrained root:
``x = rho_min`` if ``g(rho_min) >= 0``, ``x = rho_max`` if ``g(rho_max) <= 0``,
else the root inside. The derivative of the update is zero at an active bound.
The same solution is the zero of the (natural-map) residual::

    r(rho) = rho - P(b + h theta Gamma(P(rho))),   P = clip to K

which is what :func:`residual` returns (``P(rho)`` inside Gamma makes it defined
for any finite iterate rho, also outside the bounds or negative; its zeros are
unchanged because they lie in K), and :func:`residual_jacobian` returns its
(generalized, semismooth-Newton) derivative: ``dr/drho = 1``, ``dr/dpsi = 0`` where
a bound is active; ``dr/drho = 1 - h theta dGamma/drho``, ``dr/dpsi = -db/dpsi - h
theta dGamma/dpsi`` inside. With ``substeps > 1`` the first ``substeps - 1`` sub-steps
are computed by the same solver (they depend on rho_k and psi only) and the
residual is that of the last sub-step; ``db/dpsi`` carries their derivative.

**The local solve** is a safeguarded Newton (``rtsafe``-style) on the bracket
``[rho_min, rho_max]`` of every free node at once (no Python loop over nodes):
a Newton step that leaves the current bracket, or does not halve the step,
is replaced by bisection, so it converges for any ``H >= 0`` (``g`` is concave
and increasing, so Newton alone is monotone after at most one overshoot).
Convergence: Newton step ``|dx| <= tol * x`` or bracket width ``<= tol * x``;
at the result ``r`` is zero up to round-off ``~ eps * H * |Gamma|``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from biology.params import BiologyParams
from biology.source import (
    _source_and_derivatives,
    as_nodal,
    check_inputs,
    check_step_size,
)


@dataclass(frozen=True, kw_only=True, eq=False)
class BiologyStep:
    """Result of :func:`step`.

    Attributes
    ----------
    rho
        New nodal density (N,), kg/m^3, in ``[rho_min, rho_max]``.
    iterations
        Local Newton/bisection iterations: the maximum over nodes, summed over sub-steps.
    converged
        True if every node of every sub-step met the tolerance.
    drho_dpsi
        Derivative of the update ``d rho_{k+1} / d psi_neo`` (N,) (diagonal), zero at
        active bounds; kg/m^3 per MPa.
    drho_drho_k
        Derivative ``d rho_{k+1} / d rho_k`` (N,) (diagonal), zero at active bounds.
    at_lower, at_upper
        Boolean (N,): the bound is active after the last sub-step.
    """

    rho: np.ndarray
    iterations: int
    converged: bool
    drho_dpsi: np.ndarray
    drho_drho_k: np.ndarray
    at_lower: np.ndarray
    at_upper: np.ndarray


def _theta(p: BiologyParams) -> float:
    return 1.0 if p.integrator == "backward_euler" else 0.5


def _base(
    rho_j: np.ndarray, psi: np.ndarray, h: float, p: BiologyParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Explicit part ``b = rho_j + h (1-theta) Gamma(rho_j)`` and ``db/dpsi``, ``db/drho_j``."""
    w = h * (1.0 - _theta(p))
    if w == 0.0:
        return rho_j, np.zeros_like(rho_j), np.ones_like(rho_j)
    gamma, g_rho, g_psi = _source_and_derivatives(rho_j, psi, p)
    return rho_j + w * gamma, w * g_psi, 1.0 + w * g_rho


def _g(
    x: np.ndarray, b: np.ndarray, psi: np.ndarray, ht: float, p: BiologyParams
) -> tuple[np.ndarray, np.ndarray]:
    gamma, g_rho, _ = _source_and_derivatives(x, psi, p)
    return x - b - ht * gamma, 1.0 - ht * g_rho


def _solve(
    b: np.ndarray, x0: np.ndarray, psi: np.ndarray, ht: float, p: BiologyParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int, bool]:
    """Solve the variational inequality of ``g(x) = x - b - ht Gamma(x)`` on the bounds.

    Returns ``(x, at_lower, at_upper, iterations, converged)``.
    """
    n = b.shape[0]
    lo = np.full(n, p.rho_min)
    hi = np.full(n, p.rho_max)
    g_lo, _ = _g(lo, b, psi, ht, p)
    g_hi, _ = _g(hi, b, psi, ht, p)
    at_lower = g_lo >= 0.0
    at_upper = (g_hi <= 0.0) & ~at_lower
    x = np.clip(x0, p.rho_min, p.rho_max)
    x[at_lower] = p.rho_min
    x[at_upper] = p.rho_max
    idx = np.flatnonzero(~(at_lower | at_upper))
    if idx.size == 0:
        return x, at_lower, at_upper, 0, True
    # work arrays on the free nodes; shrink as nodes converge
    xf = x[idx]
    a = lo[idx]
    c = hi[idx]
    bf = b[idx]
    qf = psi[idx]
    dx_old = c - a
    iterations = 0
    converged = False
    for it in range(1, p.max_iter + 1):
        iterations = it
        g, dg = _g(xf, bf, qf, ht, p)
        a = np.where(g < 0.0, xf, a)
        c = np.where(g > 0.0, xf, c)
        newton = g / dg
        xn = xf - newton
        small = (g == 0.0) | (np.abs(newton) <= p.tol * xf)
        bisect = ~small & ((xn <= a) | (xn >= c) | (np.abs(2.0 * newton) > np.abs(dx_old)))
        mid = 0.5 * (a + c)
        x_new = np.where(bisect, mid, np.clip(xn, a, c))
        dx = np.where(bisect, 0.5 * (c - a), newton)
        done = small | ((c - a) <= p.tol * x_new)
        x[idx] = x_new
        keep = ~done
        if not keep.any():
            converged = True
            break
        idx, xf, a, c, bf, qf = idx[keep], x_new[keep], a[keep], c[keep], bf[keep], qf[keep]
        dx_old = dx[keep]
    return x, at_lower, at_upper, iterations, converged


def _check(rho_k: object, psi: object, H: object) -> tuple[np.ndarray, np.ndarray, float]:
    r, q = check_inputs(rho_k, psi, rho_name="rho_k")
    return r, q, check_step_size(H)


def _advance(
    rho_k: np.ndarray, psi: np.ndarray, h: float, count: int, p: BiologyParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, bool]:
    """Run ``count`` sub-steps with chained diagonal derivatives."""
    rho = rho_k
    d_psi = np.zeros_like(rho_k)
    d_rk = np.ones_like(rho_k)
    at_lower = np.zeros(rho_k.shape, dtype=bool)
    at_upper = np.zeros(rho_k.shape, dtype=bool)
    iterations = 0
    converged = True
    ht = h * _theta(p)
    for _ in range(count):
        b, db_dpsi, db_drho = _base(rho, psi, h, p)
        x, at_lower, at_upper, its, ok = _solve(b, rho, psi, ht, p)
        iterations += its
        converged = converged and ok
        _, g_rho, g_psi = _source_and_derivatives(x, psi, p)
        free = ~(at_lower | at_upper)
        inv = np.where(free, 1.0 / (1.0 - ht * g_rho), 0.0)
        d_psi = inv * (ht * g_psi + db_dpsi + db_drho * d_psi)
        d_rk = inv * db_drho * d_rk
        rho = x
    return rho, d_psi, d_rk, at_lower, at_upper, iterations, converged


def step(rho_k: object, psi: object, H: float, params: BiologyParams) -> BiologyStep:
    """Advance nodal density over one macro step ``H`` with psi_neo held constant.

    Parameters
    ----------
    rho_k
        Density at the start of the step (N,), kg/m^3, finite and > 0 (may lie
        outside the bounds; the result does not).
    psi
        Nodal psi_neo (N,), MPa, finite and >= 0.
    H
        Macro step size (time units of ``c``), finite and >= 0.
    params
        Biology parameters (integrator, sub-steps, bounds, tolerance).

    Returns
    -------
    BiologyStep
        New density in ``[rho_min, rho_max]``: per sub-step the projection onto
        the bounds of the implicit-step solution (module docstring), and the
        diagonal derivatives of the update.

    Raises
    ------
    BiologyInputError
        Bad shapes, non-finite, non-positive density, negative psi or H.
    """
    r, q, h = _check(rho_k, psi, H)
    rho, d_psi, d_rk, lo, hi, its, ok = _advance(r, q, h / params.substeps, params.substeps, params)
    return BiologyStep(
        rho=rho,
        iterations=its,
        converged=ok,
        drho_dpsi=d_psi,
        drho_drho_k=d_rk,
        at_lower=lo,
        at_upper=hi,
    )


def _last_substep(rho: object, rho_k: object, psi: object, H: object, p: BiologyParams):
    r_k, q, h_macro = _check(rho_k, psi, H)
    x = as_nodal("rho", rho, n=r_k.shape[0])
    h = h_macro / p.substeps
    rho_b, d_b_psi, _, _, _, _, _ = _advance(r_k, q, h, p.substeps - 1, p)
    b, db_dpsi, db_drho = _base(rho_b, q, h, p)
    db_dpsi = db_dpsi + db_drho * d_b_psi
    ht = h * _theta(p)
    y = np.clip(x, p.rho_min, p.rho_max)
    gamma, g_rho, g_psi = _source_and_derivatives(y, q, p)
    z = b + ht * gamma
    return x, z, ht, g_rho, g_psi, db_dpsi


def residual(
    rho: object, rho_k: object, psi: object, H: float, params: BiologyParams
) -> np.ndarray:
    """Residual of the discrete mass balance, zero at the result of :func:`step`.

    ``r = rho - P(b + h theta Gamma(P(rho), psi))`` per node (module docstring), with
    ``P`` the clip to ``[rho_min, rho_max]``; for backward Euler with one sub-step
    ``r = rho - P(rho_k + H Gamma(P(rho), psi))``.

    Parameters
    ----------
    rho
        Iterate for the density at the end of the step (N,), finite (any sign).
    rho_k, psi, H, params
        As in :func:`step`.

    Returns
    -------
    ndarray
        Residual (N,), kg/m^3.
    """
    x, z, *_ = _last_substep(rho, rho_k, psi, H, params)
    return x - np.clip(z, params.rho_min, params.rho_max)


def residual_jacobian(
    rho: object, rho_k: object, psi: object, H: float, params: BiologyParams
) -> tuple[np.ndarray, np.ndarray]:
    """Diagonal derivatives ``(dr/drho, dr/dpsi)`` of :func:`residual`, each (N,).

    Inside the bounds (``rho_min < rho < rho_max`` and ``rho_min < z < rho_max`` with
    ``z`` the unprojected update): ``dr/drho = 1 - h theta dGamma/drho >= 1`` and
    ``dr/dpsi = -(db/dpsi + h theta dGamma/dpsi)``. Where ``z`` is at or beyond a bound
    (active): ``dr/drho = 1``, ``dr/dpsi = 0``. Where only ``rho`` is outside
    the bounds: ``dr/drho = 1``. On a kink the one-sided value of the active side is
    used. Units: dr/drho dimensionless, dr/dpsi kg/m^3 per MPa.
    """
    p = params
    x, z, ht, g_rho, g_psi, db_dpsi = _last_substep(rho, rho_k, psi, H, p)
    chi_z = (z > p.rho_min) & (z < p.rho_max)
    chi_r = (x > p.rho_min) & (x < p.rho_max)
    dr_drho = 1.0 - np.where(chi_z & chi_r, ht * g_rho, 0.0)
    dr_dpsi = -np.where(chi_z, ht * g_psi + db_dpsi, 0.0)
    return dr_drho, dr_dpsi
