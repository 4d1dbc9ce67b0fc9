"""Post-processing of a mechanics solution: the coupling field psi and the outputs.

:class:`SolutionOutputs` is a base of :class:`mechanics.solver.MechanicsSolver`:
the base energy psi_neo at bone quadrature points and its lumped P1 projection to
the coupling nodes (with its exact derivative), and the stress, strain and zone
averages of a solution (:meth:`SolutionOutputs.outputs`).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .failure import failure_energy
from .materials import neo_hookean, neo_hookean_stress
from .newton import INADMISSIBLE_STRETCH, NONFINITE_STRESS
from .projection import NodalP1


class SolutionOutputs:
    """Fields computed from a displacement (a base of the solver, on its assembly)."""

    def psi_quadrature(self, u: np.ndarray) -> np.ndarray:
        """Return the base energy psi_neo (MPa) at bone quadrature points, (Eb, Q)."""
        u = self._check_u(u)
        be = self.bone_elements
        if self._ck is not None:
            last = self._psi_last
            if last is not None and np.array_equal(last[0], u):
                return last[1][be]
            psi, st = self._ck.energy(u, be)
            if st:
                raise ValueError("inadmissible displacement: J <= 0 at some bone quadrature point")
            return psi
        F = self._grad(u) if be.size == self.tmesh.n_elements else self._grad(u, be)
        _, ok, psi = neo_hookean_stress(
            F, self._lam_bone, self._mu_bone, self.hypothesis, energy=True
        )
        if not ok:
            raise ValueError("inadmissible displacement: J <= 0 at some bone quadrature point")
        return psi

    def psi_nodal(self, u: np.ndarray) -> np.ndarray:
        """Nodal psi_neo (N,), MPa, by the lumped P1 L2 projection over bone elements."""
        if self.n_coupling == 0:
            return np.zeros(0)
        return self.p1.project(self.psi_quadrature(u))

    def failure_psi_nodal(self, u: np.ndarray, ratio: float) -> np.ndarray:
        """Nodal failure energy psi_f (N,), MPa (:mod:`mechanics.failure`), projected as psi.

        ``ratio`` = S_c / S_t; the base neo-Hookean stress at the bone quadrature points.
        """
        u = self._check_u(u)
        if self.n_coupling == 0:
            return np.zeros(0)
        be = self.bone_elements
        F = self._grad(u) if be.size == self.tmesh.n_elements else self._grad(u, be)
        psi = failure_energy(F, self._lam_bone, self._mu_bone, self.hypothesis, ratio)
        if not np.all(np.isfinite(psi)):
            raise ValueError("inadmissible displacement: J <= 0 at some bone quadrature point")
        return self.p1.project(psi)

    def local_psi_density_slope(self, psi: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Diagonal approximation of ``d psi_i / d rho_i`` at the coupling nodes: ``-n psi / rho``.

        Under load control psi at a node scales roughly like ``(rho/rho*)^-n`` (n: the
        node's density exponent, :attr:`coupling_n`); this neglects how the load
        redistributes when one node's density changes. It is the mechanics half of the
        coupling's local initial Jacobian, not the exact derivative.
        """
        return -self.coupling_n * np.asarray(psi, dtype=float) / np.asarray(rho, dtype=float)

    def dpsi_du(self, u: np.ndarray) -> sp.csr_matrix:
        """Exact d psi_nodal / d u, csr (N, n_dofs) (d psi_neo / dF = P without density)."""
        u = self._check_u(u)
        if self.n_coupling == 0:
            return sp.csr_matrix((0, self.n_dofs))
        be = self.bone_elements
        r = self._bone_response(self._grad(u)[:, :, be])
        G = np.einsum("kq,ajeq,sjeq,eq->kesa", self.phi1, r.P, self.dN[:, :, be], self.dx[be])
        inv_w = 1.0 / self.p1.weights
        G = G * inv_w[self.p1.local][:, :, None, None]
        vals = G.reshape(3, be.size, 12).transpose(0, 2, 1)
        return self._dpsidu.assemble(np.ascontiguousarray(vals))

    # ------------------------------------------------------------------ outputs
    def outputs(self, u: np.ndarray, rho: np.ndarray | None = None) -> dict:
        """Post-processed fields of a solution.

        Returns
        -------
        dict with
            ``cauchy`` (n_elements, 3, 3) Cauchy stress (MPa), element average;
            ``von_mises`` (n_elements,) element average of the quadrature values
            (sigma_zz included; it is 0 in plane stress);
            ``green_lagrange`` (n_elements, 3, 3) Green-Lagrange strain (E33 from
            lambda3);
            ``strain_eq`` (n_elements,) equivalent strain sqrt(2/3 dev E : dev E);
            ``lambda3`` (n_elements,); ``psi_neo`` (n_elements,) base energy (MPa,
            NaN outside bone); ``psi_nodal`` (N,);
            ``von_mises_nodal``, ``strain_eq_nodal`` (n_vertices,) lumped P1
            projections over all elements;
            ``zone_von_mises``, ``zone_strain_eq``, ``zone_psi``, ``zone_density``:
            zone -> area average (quadrature) of the field;
            ``load_displacement`` (2,) mean displacement over the load boundary (mm)
            (NaN if there is none); ``max_von_mises`` float.
        """
        u, rho = self._check_u(u), self.check_density(rho)
        F = self._grad(u)
        n_el, Q = F.shape[2], self.n_qp
        # one evaluation of each material group's law gives the density-weighted stress,
        # the out-of-plane stretch and stress, and the bone's base energy psi_neo
        P = np.empty((2, 2, n_el, Q))
        l3 = np.empty((n_el, Q))
        P33 = np.empty((n_el, Q))
        psi = np.full((n_el, Q), np.nan)
        is_bone = np.zeros(n_el, dtype=bool)
        is_bone[self.bone_elements] = True
        weights = (
            self._group_weights(rho) if self.bone_elements.size else [None] * len(self._groups)
        )
        admissible = True
        for (law, el, lam, mu), w in zip(self._groups, weights, strict=True):
            r = law(F[:, :, el], lam, mu, self.hypothesis, tangent=False)
            admissible &= bool(np.all(r.J > 0.0) and np.all(np.isfinite(r.lambda3)))
            P[:, :, el] = r.P if w is None else r.P * w
            l3[el] = r.lambda3
            P33[el] = r.P33
            bone = is_bone[el]
            if bone.any():
                psi[el[bone]] = r.psi[bone]
        if not admissible:
            raise ValueError(f"inadmissible displacement: {INADMISSIBLE_STRETCH}")
        if not np.isfinite(np.sum(P)):
            raise ValueError(f"inadmissible displacement: {NONFINITE_STRESS}")
        sig = np.zeros((3, 3, n_el, Q))
        J = (F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]) * l3
        sig[:2, :2] = np.einsum("aJeq,bJeq->abeq", P, F) / J
        if self.hypothesis == "plane_strain":
            if self.bone_elements.size:
                P33[self.bone_elements] *= self._density_factor(rho)[0]
            sig[2, 2] = P33 * l3 / J
        s = sig
        vm = np.sqrt(
            0.5 * ((s[0, 0] - s[1, 1]) ** 2 + (s[1, 1] - s[2, 2]) ** 2 + (s[2, 2] - s[0, 0]) ** 2)
            + 3.0 * s[0, 1] ** 2
        )
        E = np.zeros((3, 3, n_el, Q))
        E[:2, :2] = 0.5 * (np.einsum("kaeq,kbeq->abeq", F, F) - np.eye(2)[:, :, None, None])
        E[2, 2] = 0.5 * (l3**2 - 1.0)
        trE = E[0, 0] + E[1, 1] + E[2, 2]
        dev = E - trE / 3.0 * np.eye(3)[:, :, None, None]
        eq = np.sqrt(2.0 / 3.0 * np.einsum("abeq,abeq->eq", dev, dev))
        dx = self.dx
        area = dx.sum(axis=1)

        def emean(f):
            return np.einsum("...eq,eq->...e", f, dx) / area

        all_p1 = self._all_p1()
        out = {
            "cauchy": np.moveaxis(emean(sig), (0, 1), (1, 2)),
            "von_mises": emean(vm),
            "green_lagrange": np.moveaxis(emean(E), (0, 1), (1, 2)),
            "strain_eq": emean(eq),
            "lambda3": emean(l3),
            "psi_neo": emean(psi),
            "psi_nodal": self.psi_nodal(u),
            "von_mises_nodal": all_p1.project(vm),
            "strain_eq_nodal": all_p1.project(eq),
            "max_von_mises": float(vm.max()),
        }
        rho_q = np.full((n_el, Q), np.nan)
        if self.bone_elements.size:
            rho_q[self.bone_elements] = self.p1.to_quadrature(rho)

        def zavg(f):
            res = {}
            for z, zel in self.tmesh.zones.items():
                zel = np.asarray(zel, dtype=np.int64)
                res[z] = float((f[zel] * dx[zel]).sum() / dx[zel].sum()) if zel.size else np.nan
            return res

        out["zone_von_mises"] = zavg(vm)
        out["zone_strain_eq"] = zavg(eq)
        out["zone_psi"] = zavg(psi)
        out["zone_density"] = zavg(rho_q)
        if self._load_shape is not None:
            out["load_displacement"] = np.array(
                [self._load_shape @ u[0::2], self._load_shape @ u[1::2]]
            )
        else:
            out["load_displacement"] = np.full(2, np.nan)
        return out

    def zone_outputs(self, u: np.ndarray, rho: np.ndarray | None = None) -> dict:
        """The zone averages of :meth:`outputs`, computed on the zones' elements only.

        ``zone_von_mises``, ``zone_strain_eq``, ``zone_psi``: zone -> area average, the
        same quantities as :meth:`outputs` (equal to round-off). A host that reads the
        zone values after every step (the study's ``zones.csv``) pays for the few
        hundred zone elements, not for every field on every element (at the coarse FP
        femur 1.4 ms against 46 ms).
        """
        u, rho = self._check_u(u), self.check_density(rho)
        zones = {z: np.asarray(zel, dtype=np.int64) for z, zel in self.tmesh.zones.items()}
        nonempty = [zel for zel in zones.values() if zel.size]
        zel_all = np.unique(np.concatenate(nonempty)) if nonempty else np.zeros(0, np.int64)
        n, Q = zel_all.size, self.n_qp
        F = self._grad(u, zel_all)
        P = np.empty((2, 2, n, Q))
        l3 = np.empty((n, Q))
        P33 = np.empty((n, Q))
        bad = False
        for law, el, lam, mu in self._groups:
            pos = np.searchsorted(el, zel_all)
            pos = np.minimum(pos, el.size - 1)
            mine = el[pos] == zel_all
            if not mine.any():
                continue
            r = law(F[:, :, mine], lam[pos[mine]], mu[pos[mine]], self.hypothesis)
            P[:, :, mine], l3[mine], P33[mine] = r.P, r.lambda3, r.P33
            bad = bad or not (np.all(r.J > 0.0) and np.all(np.isfinite(r.lambda3)))
        if bad:
            raise ValueError("inadmissible displacement: J <= 0 or no out-of-plane stretch")
        w = self._density_cache(rho)[4][zel_all] if self.bone_elements.size else 1.0
        P = P * w  # the density weight (1 off bone), as the residual's stress
        sig = np.zeros((3, 3, n, Q))
        J = (F[0, 0] * F[1, 1] - F[0, 1] * F[1, 0]) * l3
        sig[:2, :2] = np.einsum("aJeq,bJeq->abeq", P, F) / J
        if self.hypothesis == "plane_strain":
            sig[2, 2] = P33 * w * l3 / J
        s = sig
        vm = np.sqrt(
            0.5 * ((s[0, 0] - s[1, 1]) ** 2 + (s[1, 1] - s[2, 2]) ** 2 + (s[2, 2] - s[0, 0]) ** 2)
            + 3.0 * s[0, 1] ** 2
        )
        E = np.zeros((3, 3, n, Q))
        E[:2, :2] = 0.5 * (np.einsum("kaeq,kbeq->abeq", F, F) - np.eye(2)[:, :, None, None])
        E[2, 2] = 0.5 * (l3**2 - 1.0)
        trE = E[0, 0] + E[1, 1] + E[2, 2]
        dev = E - trE / 3.0 * np.eye(3)[:, :, None, None]
        eq = np.sqrt(2.0 / 3.0 * np.einsum("abeq,abeq->eq", dev, dev))
        psi = np.full((n, Q), np.nan)
        in_bone = np.isin(zel_all, self.bone_elements)
        if in_bone.any():
            bpos = np.searchsorted(self.bone_elements, zel_all[in_bone])
            lam, mu = (a[bpos] if np.ndim(a) else a for a in (self._lam_bone, self._mu_bone))
            r = neo_hookean(F[:, :, in_bone], lam, mu, self.hypothesis, tangent=False)
            psi[in_bone] = r.psi
        dx = self.dx[zel_all]
        out: dict = {"zone_von_mises": {}, "zone_strain_eq": {}, "zone_psi": {}}
        for z, zel in zones.items():
            k = np.searchsorted(zel_all, zel)
            for key, f in (("zone_von_mises", vm), ("zone_strain_eq", eq), ("zone_psi", psi)):
                out[key][z] = float((f[k] * dx[k]).sum() / dx[k].sum()) if zel.size else np.nan
        return out

    def _all_p1(self) -> NodalP1:
        if not hasattr(self, "_p1_all"):
            allv = np.arange(self.mesh.p.shape[1])
            self._p1_all = NodalP1(
                self.mesh.t, np.arange(self.tmesh.n_elements), allv, self.phi1, self.dx
            )
        return self._p1_all
