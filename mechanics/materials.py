"""Constitutive laws on arrays: neo-Hookean bone and Saint Venant-Kirchhoff implants.

Axis order: tensors carry their component axes first and then any batch axes,
typically ``(elements, quadrature points)`` as in scikit-fem:
``F`` is ``(2, 2, ...)``, the tangent ``A[a, J, b, L, ...] = dP_aJ / dF_bL`` is
``(2, 2, 2, 2, ...)``. Material parameters are scalars or arrays broadcastable to
the batch shape.

The 3D deformation gradient is ``diag(F2D, lambda3)`` (no out-of-plane shear).
Both laws are isotropic, so in-plane and out-of-plane-shear components decouple
and plane stress only needs the 33 component: lambda3 solves ``P33 = 0`` and the
in-plane tangent is statically condensed,
``A_ps = A_2D - A_ab33 (x) A_33cd / A_3333``, which is exactly the derivative of
the in-plane stress including ``d lambda3 / dF2D``.

Density weighting ``(rho/rho*)^n`` multiplies P, A and psi of neo-Hookean bone; it
does not change lambda3 (P33 = 0 is homogeneous in the factor), so it is applied by
the caller (:mod:`mechanics.solver`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_EYE = np.eye(2)


@dataclass(frozen=True, kw_only=True, eq=False)
class Response:
    """Stress response at a batch of points (see module docstring for axes).

    Attributes
    ----------
    P
        In-plane first Piola-Kirchhoff stress, (2, 2, ...).
    A
        Consistent tangent dP/dF2D, (2, 2, 2, 2, ...), or None if not requested.
    psi
        Strain energy density per reference volume, (...).
    lambda3
        Out-of-plane stretch (1 in plane strain), (...).
    P33
        Out-of-plane stress (0 in plane stress up to round-off), (...).
    J
        3D Jacobian det F2D * lambda3, (...).
    """

    P: np.ndarray
    A: np.ndarray
    psi: np.ndarray
    lambda3: np.ndarray
    P33: np.ndarray
    J: np.ndarray


def det2(F: np.ndarray) -> np.ndarray:
    """Return the determinant of 2x2 tensors ``(2, 2, ...)``."""
    return F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]


def inv2(F: np.ndarray, det: np.ndarray | None = None) -> np.ndarray:
    """Return the inverse of 2x2 tensors ``(2, 2, ...)`` in closed form."""
    d = det2(F) if det is None else det
    out = np.empty_like(F)
    out[0, 0] = F[1, 1] / d
    out[1, 1] = F[0, 0] / d
    out[0, 1] = -F[0, 1] / d
    out[1, 0] = -F[1, 0] / d
    return out


def _neo_hookean_3d(F, l3, lam, mu, tangent=True):
    """In-plane/out-of-plane blocks of the 3D neo-Hookean P and A at diag(F, l3)."""
    J2 = det2(F)
    J = J2 * l3
    lnJ = np.log(J)
    Finv = inv2(F, J2)
    FiT = np.swapaxes(Finv, 0, 1)
    c = lam * lnJ - mu
    P = mu * F + c * FiT
    P33 = mu * l3 + c / l3
    I1 = np.einsum("ab...,ab...->...", F, F) + l3**2
    psi = 0.5 * lam * lnJ**2 + 0.5 * mu * (I1 - 3.0 - 2.0 * lnJ)
    if not tangent:
        return P, P33, None, None, None, None, psi, J
    A = (
        mu * np.einsum("ac,bd->abcd", _EYE, _EYE).reshape((2, 2, 2, 2) + (1,) * (F.ndim - 2))
        + lam * np.einsum("ab...,cd...->abcd...", FiT, FiT)
        - c * np.einsum("bc...,da...->abcd...", Finv, Finv)
    )
    A_ab33 = lam * FiT / l3
    A_3333 = mu + (lam - c) / l3**2
    return P, P33, A, A_ab33, A_ab33, A_3333, psi, J


def _svk_3d(F, l3, lam, mu, tangent=True):
    """In-plane/out-of-plane blocks of the 3D SVK P and A at diag(F, l3)."""
    C = np.einsum("ka...,kb...->ab...", F, F)
    E = 0.5 * (C - _EYE.reshape((2, 2) + (1,) * (F.ndim - 2)))
    E33 = 0.5 * (l3**2 - 1.0)
    trE = E[0, 0] + E[1, 1] + E33
    S = 2.0 * mu * E
    S[0, 0] += lam * trE
    S[1, 1] += lam * trE
    S33 = lam * trE + 2.0 * mu * E33
    P = np.einsum("ak...,kb...->ab...", F, S)
    P33 = l3 * S33
    psi = 0.5 * lam * trE**2 + mu * (np.einsum("ab...,ab...->...", E, E) + E33**2)
    J = det2(F) * l3
    if not tangent:
        return P, P33, None, None, None, None, psi, J
    b = np.einsum("aK...,cK...->ac...", F, F)
    A = (
        np.einsum("ac,bd...->abcd...", _EYE, S)
        + lam * np.einsum("ab...,cd...->abcd...", F, F)
        + mu * np.einsum("ac...,bd->abcd...", b, _EYE)
        + mu * np.einsum("ad...,cb...->abcd...", F, F)
    )
    A_ab33 = lam * l3 * F
    A_3333 = S33 + (lam + 2.0 * mu) * l3**2
    return P, P33, A, A_ab33, A_ab33, A_3333, psi, J


def _condense(P, P33, A, A_ab33, A_33cd, A_3333, psi, J, l3) -> Response:
    if A is None:
        return Response(P=P, A=None, psi=psi, lambda3=l3, P33=P33, J=J)
    A = A - np.einsum("ab...,cd...->abcd...", A_ab33, A_33cd) / A_3333
    return Response(P=P, A=A, psi=psi, lambda3=l3, P33=P33, J=J)


def _neo_hookean_log_lambda3(lnJ2: np.ndarray, lam, mu, max_iter: int = 60) -> np.ndarray:
    """``x = ln lambda3`` of plane-stress neo-Hookean from ``ln J2`` (NaN where ``ln J2`` is).

    Newton on ``g(x) = mu (e^(2x) - 1) + lam (ln J2 + x)`` from the second-order
    start (``e^(2x) ~ 1 + 2x + 2x^2``), which leaves two iterations at small strain.
    """
    c = 2.0 * mu + lam
    x = -lam * lnJ2 / c
    x = np.clip(x - 2.0 * mu * x * x / c, -10.0, 10.0)
    mu2 = 2.0 * mu
    for _ in range(max_iter):
        e2x = np.exp(2.0 * x)
        dx = (mu * (e2x - 1.0) + lam * (lnJ2 + x)) / (mu2 * e2x + lam)
        x = x - dx
        m = np.max(np.abs(dx)) if dx.size else 0.0
        if m <= 1e-15:  # every point converged
            break
        if np.isfinite(m):
            if m <= 1e-13 and np.all(np.abs(dx) <= 1e-15 * (1.0 + np.abs(x))):
                break
        else:  # some points without a solution (NaN): test the others
            fin = np.isfinite(dx)
            if np.all(np.abs(dx[fin]) <= 1e-15 * (1.0 + np.abs(x[fin]))):
                break
    return x


def neo_hookean_lambda3(
    J2: np.ndarray, lam: np.ndarray | float, mu: np.ndarray | float, *, max_iter: int = 60
) -> np.ndarray:
    """Out-of-plane stretch of plane-stress neo-Hookean: ``mu (l3^2 - 1) + lam ln(J2 l3) = 0``.

    Vectorized Newton in ``x = ln l3`` (the function is convex and increasing in x,
    so the iteration converges monotonically after the first step). Points with
    ``J2 <= 0`` or non-finite values return NaN.
    """
    J2 = np.asarray(J2, dtype=float)
    lam = np.broadcast_to(np.asarray(lam, dtype=float), J2.shape)
    mu = np.broadcast_to(np.asarray(mu, dtype=float), J2.shape)
    with np.errstate(invalid="ignore", divide="ignore"):
        lnJ2 = np.where(J2 > 0.0, np.log(np.where(J2 > 0.0, J2, 1.0)), np.nan)
        return np.exp(_neo_hookean_log_lambda3(lnJ2, lam, mu, max_iter))


def neo_hookean_stress(
    F: np.ndarray,
    lam: np.ndarray | float,
    mu: np.ndarray | float,
    hypothesis: str,
    weight: np.ndarray | None = None,
    *,
    energy: bool = False,
) -> tuple[np.ndarray, bool] | tuple[np.ndarray, bool, np.ndarray]:
    """In-plane P of neo-Hookean (times ``weight``) without the tangent: the residual kernel.

    The same stress as :func:`neo_hookean` (``P = mu F + (lam ln J - mu) F^-T``, with
    ``lambda3`` from :func:`neo_hookean_lambda3` in plane stress), in fewer array
    operations: ``ln J = ln J2 + ln lambda3`` from the lambda3 Newton, ``F^-T`` as
    the cofactor over ``J2``, the density weight folded into the two coefficients.

    Returns
    -------
    P, ok[, psi]
        ``P`` (2, 2, ...) times ``weight``; ``ok`` False if some point has
        ``J <= 0`` or no lambda3; with ``energy`` also psi (unweighted).
    """
    F00, F01, F10, F11 = F[0, 0], F[0, 1], F[1, 0], F[1, 1]
    J2 = F00 * F11 - F01 * F10
    with np.errstate(invalid="ignore", divide="ignore"):
        ok = bool(np.all(J2 > 0.0))
        lnJ2 = np.log(J2) if ok else np.where(J2 > 0.0, np.log(np.where(J2 > 0.0, J2, 1.0)), np.nan)
        if hypothesis == "plane_strain":
            x = 0.0
            l3sq = 1.0
        else:
            x = _neo_hookean_log_lambda3(lnJ2, lam, mu)
            l3sq = np.exp(2.0 * x)
            ok = ok and bool(np.all(np.isfinite(x)))
        lnJ = lnJ2 + x
        a = mu if weight is None else mu * weight
        b = (lam * lnJ - mu) / J2
        if weight is not None:
            b = b * weight
    P = np.empty_like(F)
    P[0, 0] = a * F00 + b * F11
    P[0, 1] = a * F01 - b * F10
    P[1, 0] = a * F10 - b * F01
    P[1, 1] = a * F11 + b * F00
    if not energy:
        return P, ok
    I1 = F00 * F00 + F01 * F01 + F10 * F10 + F11 * F11 + l3sq
    psi = 0.5 * lam * lnJ**2 + 0.5 * mu * (I1 - 3.0 - 2.0 * lnJ)
    return P, ok, psi


def svk_lambda3(F: np.ndarray, lam: np.ndarray | float, mu: np.ndarray | float) -> np.ndarray:
    """Out-of-plane stretch of plane-stress SVK in closed form from ``S33 = 0``.

    ``E33 = -lam (E11 + E22) / (lam + 2 mu)``, ``l3 = sqrt(1 + 2 E33)``; NaN where
    the square root does not exist (extreme stretch).
    """
    trE2 = 0.5 * (np.einsum("ka...,ka...->...", F, F) - 2.0)
    E33 = -lam * trE2 / (lam + 2.0 * mu)
    arg = 1.0 + 2.0 * E33
    with np.errstate(invalid="ignore"):
        return np.where(arg > 0.0, np.sqrt(np.where(arg > 0.0, arg, 1.0)), np.nan)


def neo_hookean(
    F: np.ndarray,
    lam: np.ndarray | float,
    mu: np.ndarray | float,
    hypothesis: str,
    *,
    tangent: bool = True,
) -> Response:
    """Compressible neo-Hookean response (without the density factor).

    ``psi = lam/2 ln(J)^2 + mu/2 (I1 - 3 - 2 ln J)``,
    ``P = mu F + (lam ln J - mu) F^-T``.

    Parameters
    ----------
    F
        In-plane deformation gradient, (2, 2, ...).
    lam, mu
        Lamé parameters, scalars or arrays broadcastable to ``F.shape[2:]``.
    hypothesis
        ``"plane_stress"`` or ``"plane_strain"``.
    tangent
        Compute the tangent ``A`` (else ``Response.A`` is None).
    """
    if hypothesis == "plane_strain":
        l3 = np.ones(F.shape[2:])
        with np.errstate(invalid="ignore", divide="ignore"):
            P, P33, A, _, _, _, psi, J = _neo_hookean_3d(F, l3, lam, mu, tangent)
        return Response(P=P, A=A, psi=psi, lambda3=l3, P33=P33, J=J)
    with np.errstate(invalid="ignore", divide="ignore"):
        l3 = neo_hookean_lambda3(det2(F), lam, mu)
        out = _neo_hookean_3d(F, l3, lam, mu, tangent)
    return _condense(*out, l3)


def saint_venant_kirchhoff(
    F: np.ndarray,
    lam: np.ndarray | float,
    mu: np.ndarray | float,
    hypothesis: str,
    *,
    tangent: bool = True,
) -> Response:
    """Saint Venant-Kirchhoff response, ``S = lam tr(E) I + 2 mu E``, ``P = F S``.

    Same arguments as :func:`neo_hookean`.
    """
    if hypothesis == "plane_strain":
        l3 = np.ones(F.shape[2:])
        P, P33, A, _, _, _, psi, J = _svk_3d(F, l3, lam, mu, tangent)
        return Response(P=P, A=A, psi=psi, lambda3=l3, P33=P33, J=J)
    l3 = svk_lambda3(F, lam, mu)
    with np.errstate(invalid="ignore"):
        out = _svk_3d(F, l3, lam, mu, tangent)
    return _condense(*out, l3)
