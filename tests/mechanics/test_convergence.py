"""Small-strain limit: P2 convergence rates against the thick-walled cylinder (Lamé).

The exact field u = (A + B / r^2) x solves linear elasticity without body force
for r > 0. The domain is the straight-sided quadrilateral (1,0), (2,0), (0,2),
(0,1), so there is no geometry error; meshes of 16^2, 32^2, 64^2 cells with
randomly shifted interior nodes. Rollers on the two axes (where the exact
solution has u_y = 0 resp. u_x = 0) and the exact traction sigma n on the two
chords. The nonlinear solver runs at a tiny amplitude, where the neo-Hookean
law is linear elasticity with (lam, mu) in plane strain and
(2 lam mu / (lam + 2 mu), mu) in plane stress.
"""

import numpy as np
import pytest
import skfem

from mechanics import shapes
from mechanics.config import MechanicsConfig, NeoHookeanBone
from mechanics.solver import MechanicsSolver

LAM, MU = 2.0, 1.0
A, B = 1e-8, 2e-8
CORNERS = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 2.0], [0.0, 1.0]])


def _exact(x, lam):
    r2 = x[0] ** 2 + x[1] ** 2
    u = (A + B / r2) * x
    grad = (A + B / r2) * np.eye(2)[:, :, None, None] - 2 * B * np.einsum(
        "i...,j...->ij...", x, x
    ) / r2**2
    sig = 2.0 * MU * grad + lam * (grad[0, 0] + grad[1, 1]) * np.eye(2)[:, :, None, None]
    return u, grad, sig


def _errors(n, hypothesis):
    # Randomly distorted interior nodes: avoids the superconvergence of uniform meshes.
    tm = shapes.perturbed(shapes.quadrilateral(CORNERS, n, n), 0.2, seed=n)
    cfg = MechanicsConfig(
        materials={"bone": NeoHookeanBone(lam=LAM, mu=MU)},
        hypothesis=hypothesis,
        thickness=1.0,
        supports={"bottom": "y", "top": "x"},
        load_boundary="right",
    )
    s = MechanicsSolver(tm, cfg)
    lam = LAM if hypothesis == "plane_strain" else 2 * LAM * MU / (LAM + 2 * MU)
    facets = np.concatenate([tm.boundaries["left"], tm.boundaries["right"]])
    fb = skfem.FacetBasis(
        tm.mesh, skfem.ElementVector(skfem.ElementTriP2()), facets=facets, intorder=6
    )

    @skfem.LinearForm
    def traction(v, w):
        _, _, sig = _exact(w.x, lam)
        return np.einsum("ij...,j...,i...->...", sig, w.n, v)

    f = traction.assemble(fb)
    sol = s.solve_with_force(None, f)
    assert sol.newton.converged, sol.newton.message
    eb = skfem.Basis(tm.mesh, skfem.ElementVector(skfem.ElementTriP2()), intorder=8)
    uh = eb.interpolate(sol.u)
    u, grad, _ = _exact(np.asarray(eb.global_coordinates()), lam)
    du = np.asarray(uh) - u
    dg = uh.grad - grad
    deps = 0.5 * (dg + np.swapaxes(dg, 0, 1))
    energy_density = (
        2 * MU * np.einsum("ij...,ij...->...", deps, deps) + lam * (deps[0, 0] + deps[1, 1]) ** 2
    )
    l2 = np.sqrt(np.sum(np.einsum("i...,i...->...", du, du) * eb.dx))
    en = np.sqrt(np.sum(energy_density * eb.dx))
    return 1.0 / n, l2, en


@pytest.mark.parametrize("hypothesis", ["plane_strain", "plane_stress"])
def test_p2_convergence_rates_thick_cylinder(hypothesis):
    h, l2, en = np.array([_errors(n, hypothesis) for n in (16, 32, 64)]).T
    rate_l2 = np.polyfit(np.log(h), np.log(l2), 1)[0]
    rate_en = np.polyfit(np.log(h), np.log(en), 1)[0]
    assert rate_l2 == pytest.approx(3.0, abs=0.2), (l2, rate_l2)
    assert rate_en == pytest.approx(2.0, abs=0.2), (en, rate_en)
