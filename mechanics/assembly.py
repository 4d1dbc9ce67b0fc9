"""Assembly and material kernels of the finite-strain P2 solver (docs/model.md).

Displacement: P2 vector field (``skfem.ElementVector(skfem.ElementTriP2())``) on
the linear triangles of a :class:`~mechanics.mesh.TaggedMesh`. The dof layout is
scikit-fem's: ``u[2*s + c]`` is component ``c`` (0 = x, 1 = y) of scalar P2 dof
``s`` (vertices first, then edge midpoints), so vertex ``v`` carries
``u[2*v : 2*v + 2]``.

scikit-fem provides the bases (values, gradients), quadrature, dofs and facet
bases; the residual and the consistent tangent are assembled here with
``einsum`` on arrays ``(..., elements, quadrature points)`` into a CSR sparsity
pattern built once (COO -> CSR index map reused by every assembly), because a
per-call ``BilinearForm`` is too slow for Newton at ~120k dofs.

The residual is ``r(u) = t * int P(F) : grad(v) dA - f_ext`` (N), with ``t`` the
thickness and ``f_ext`` the applied force spread as a uniform dead traction over
the load boundary: ``int_load t * (load / (t * L)) (cos a, sin a) . v ds``.

:class:`ElasticityAssembly` holds the discretisation of one tagged mesh (bases,
materials per element, coupling nodes, sparsity patterns, Dirichlet dofs, the
compiled or NumPy element kernels, the load boundary) and evaluates the residual,
the tangent and d residual / d rho on it. :class:`mechanics.solver.MechanicsSolver`
adds the Newton solves, :class:`mechanics.outputs.SolutionOutputs` the
post-processing.
"""

from __future__ import annotations

import numbers

import numpy as np
import scipy.sparse as sp
import skfem

from .ckernels import ElementKernels, KernelUnavailable
from .config import MechanicsConfig, NeoHookeanBone, SaintVenantKirchhoff
from .errors import BoundaryError, ConfigError, DensityError, MaterialError, MeshError
from .materials import Response, neo_hookean, neo_hookean_stress, saint_venant_kirchhoff
from .mesh import BONE_REGIONS, TaggedMesh
from .newton import INADMISSIBLE_STRETCH, NONFINITE_STRESS, StepFailure
from .projection import NodalP1, p1_at_quadrature


class _Pattern:
    """A sparsity pattern built once from COO (rows, cols); assembles values into CSR."""

    def __init__(self, rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> None:
        keys = rows.astype(np.int64).ravel() * shape[1] + cols.astype(np.int64).ravel()
        ukeys, inverse = np.unique(keys, return_inverse=True)
        self._set(inverse, ukeys // shape[1], ukeys % shape[1], shape)

    @classmethod
    def of_blocks(cls, node_rows: np.ndarray, node_cols: np.ndarray, n_nodes: int, k: int):
        """The pattern of the COO entries of k x k blocks of node pairs, built on the nodes.

        ``node_rows``, ``node_cols`` (L, M, ...): node pairs; the dofs of a node ``a`` are
        ``k a + i`` (i < k), the matrix is ``(k n_nodes, k n_nodes)`` and the COO entries
        are ordered ``(L, k, M, k, ...)``: the same pattern as ``_Pattern(rows, cols)``
        with ``rows[l, i, m, j, ...] = k node_rows[l, m, ...] + i`` (and the columns
        alike), from a sort of the k*k times fewer node pairs.
        """
        node = cls(node_rows, node_cols, (n_nodes, n_nodes))
        start = node.indptr[:-1].astype(np.int64)  # first node pair of each node's row
        deg = np.diff(node.indptr).astype(np.int64)
        i = np.arange(k, dtype=np.int64)
        # dof-level position of node pair n (row a, col b) and components (i, j): the rows
        # of the nodes before a (k*k per pair), i rows of a (k*deg[a] each), the k columns
        # of each pair of a before n, and j
        a, b = node.rows.astype(np.int64), node.cols.astype(np.int64)
        n = np.arange(node.nnz, dtype=np.int64)
        pos = (
            (k * (k - 1) * start[a] + k * n)[:, None, None]
            + (k * i[None, :] * deg[a][:, None])[:, :, None]
            + i[None, None, :]
        )
        rows = np.empty(k * k * node.nnz, dtype=np.int64)
        cols = np.empty_like(rows)
        per_pair = (node.nnz, k, k)
        rows[pos] = np.broadcast_to(k * a[:, None, None] + i[None, :, None], per_pair)
        cols[pos] = np.broadcast_to(k * b[:, None, None] + i[None, None, :], per_pair)
        # the same position for every COO entry, from its node pair's position
        L, M = node_rows.shape[0], node_rows.shape[1]
        rest = node_rows.shape[2:]
        ninv = node.inverse.astype(np.int64).reshape(L, 1, M, 1, *rest)
        ra = np.asarray(node_rows, dtype=np.int64).reshape(L, 1, M, 1, *rest)
        ex = (None,) * len(rest)
        ii = i[(None, slice(None), None, None, *ex)]
        jj = i[(None, None, None, slice(None), *ex)]
        inverse = k * (k - 1) * start[ra] + k * ninv + k * ii * deg[ra] + jj
        self = cls.__new__(cls)
        self._set(inverse.ravel(), rows, cols, (k * n_nodes, k * n_nodes))
        return self

    def _set(self, inverse, rows, cols, shape: tuple[int, int]) -> None:
        nnz = rows.size
        # int32 where the nonzeros allow it: half the memory (35 MB at paper HF)
        self.inverse = inverse.astype(np.int32) if nnz < 2**31 else inverse
        self.rows = rows
        self.cols = cols
        self.nnz = nnz
        self.shape = shape
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(self.rows, minlength=shape[0]))])
        self.indices = self.cols.astype(np.int32 if shape[1] < 2**31 else np.int64)

    def data(self, values: np.ndarray) -> np.ndarray:
        return np.bincount(self.inverse, weights=values.ravel(), minlength=self.nnz)

    def assemble(self, values: np.ndarray) -> sp.csr_matrix:
        return sp.csr_matrix((self.data(values), self.indices, self.indptr), shape=self.shape)

    def restrict(self, row_keep: np.ndarray, col_keep: np.ndarray):
        """Sub-pattern on kept rows/cols: returns (selector into data, indices, indptr, shape)."""
        rmap = np.full(self.shape[0], -1, dtype=np.int64)
        rmap[row_keep] = np.arange(row_keep.size)
        cmap = np.full(self.shape[1], -1, dtype=np.int64)
        cmap[col_keep] = np.arange(col_keep.size)
        r, c = rmap[self.rows], cmap[self.cols]
        sel = np.flatnonzero((r >= 0) & (c >= 0))
        indptr = np.concatenate([[0], np.cumsum(np.bincount(r[sel], minlength=row_keep.size))])
        return sel, c[sel].astype(np.int32), indptr, (row_keep.size, col_keep.size)


class ElasticityAssembly:
    """Discretisation of a tagged mesh: residual, tangent and density derivative.

    The base of :class:`mechanics.solver.MechanicsSolver` (see there for the
    attributes); it validates the mesh against ``config`` (materials of every
    region, support boundaries) and builds everything that is reused by every
    assembly.
    """

    def __init__(
        self, tmesh: TaggedMesh, config: MechanicsConfig, *, layout_only: bool = False
    ) -> None:
        if not isinstance(tmesh, TaggedMesh):
            raise MeshError(
                f"the solver needs a mechanics.mesh.TaggedMesh (mesh with regions, boundaries "
                f"and zones), got {type(tmesh).__name__}"
            )
        if not isinstance(config, MechanicsConfig):
            raise ConfigError(
                f"the solver needs a mechanics.config.MechanicsConfig, got {type(config).__name__}"
            )
        self.tmesh, self.config = tmesh, config
        self._check_model(tmesh, config)
        self.mesh = tmesh.mesh
        self.hypothesis = config.hypothesis
        self.thickness = float(config.thickness)
        #: set up for the checks and the coupling layout only (see ``layout_only``)
        self.layout_only = bool(layout_only)
        self._setup_bases()
        lam, mu, is_svk = self._setup_materials()
        self._setup_coupling()
        if self.layout_only:
            # every check, the coupling nodes, zone weights and supports, without the
            # tangent's sparsity patterns and the compiled kernels: nothing to solve with
            self._ck = None
            self._setup_fixed_dofs()
        else:
            self._setup_patterns()
            self._setup_dirichlet()
            self._setup_kernels(lam, mu, is_svk)
        self._setup_side_plate()
        self._setup_load()

    @staticmethod
    def _check_model(tmesh: TaggedMesh, config: MechanicsConfig) -> None:
        """A valid mesh with a material for every region and non-empty supports."""
        tmesh.validate()
        missing = [r for r in tmesh.regions if r not in config.materials]
        if missing:
            raise MaterialError(
                f"region(s) {missing} have no material; materials are given for "
                f"{sorted(config.materials)}"
            )
        for name in config.supports:
            if name not in tmesh.boundaries:
                raise BoundaryError(
                    f"support boundary {name!r} is missing; the mesh has boundaries "
                    f"{sorted(tmesh.boundaries)}"
                )
            if np.asarray(tmesh.boundaries[name]).size == 0:
                raise BoundaryError(f"support boundary {name!r} is empty")

    def _setup_bases(self) -> None:
        """Bases and quadrature (scikit-fem), element dofs, shape-function gradients."""
        mesh, config, n_el = self.mesh, self.config, self.tmesh.n_elements
        self.basis = skfem.Basis(
            mesh, skfem.ElementVector(skfem.ElementTriP2()), intorder=config.intorder
        )
        self.sbasis = skfem.Basis(mesh, skfem.ElementTriP2(), intorder=config.intorder)
        sdofs = self.sbasis.element_dofs  # (6, E)
        edofs = (2 * sdofs[:, None, :] + np.arange(2)[None, :, None]).reshape(12, n_el)
        assert np.array_equal(edofs, self.basis.element_dofs)
        self.edofs = edofs.astype(np.int64)
        self.n_dofs = int(self.basis.N)
        self.dN = np.array([self.sbasis.basis[i][0].grad for i in range(6)])  # (6, 2, E, Q)
        self.dx = self.sbasis.dx  # (E, Q)
        self.n_qp = self.dx.shape[1]
        self.phi1 = p1_at_quadrature(self.sbasis.X)  # (3, Q)

    def _setup_materials(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Materials per element: law groups, Lame parameters, the bone's density weights."""
        tmesh, config, n_el = self.tmesh, self.config, self.tmesh.n_elements
        region_of = tmesh.element_region_names()
        lam = np.empty(n_el)
        mu = np.empty(n_el)
        is_svk = np.zeros(n_el, dtype=bool)
        is_bone = np.zeros(n_el, dtype=bool)
        n_exp = np.zeros(n_el)
        rho_ref = np.ones(n_el)
        for name, idx in tmesh.regions.items():
            mat = config.materials[name]
            if name in BONE_REGIONS and not isinstance(mat, NeoHookeanBone):
                raise MaterialError(
                    f"bone region {name!r} needs a NeoHookeanBone material, got "
                    f"{type(mat).__name__}"
                )
            lam[idx], mu[idx] = mat.lam, mat.mu
            if isinstance(mat, SaintVenantKirchhoff):
                is_svk[idx] = True
            if name in BONE_REGIONS:
                is_bone[idx] = True
                n_exp[idx], rho_ref[idx] = mat.n, mat.rho_ref
        self.region_of = region_of
        self.bone_elements = np.flatnonzero(is_bone)
        self._groups = []
        for law, mask in ((saint_venant_kirchhoff, is_svk), (neo_hookean, ~is_svk)):
            el = np.flatnonzero(mask)
            if el.size:
                self._groups.append((law, el, lam[el, None], mu[el, None]))
        # the shape-function gradients laid out per element for batched matmuls
        # (E, 6, 2 Q), and the element dofs in (E, 12) order: the gradient and the assembly of the
        # residual are then (2 x 6) @ (6 x 2Q) and (6 x 2Q) @ (2Q x 2) per element,
        # 3-4 times faster than the einsum contractions at paper size
        # (the C kernels use _dN_e in place; _B_e = t dx _dN_e, of the numpy residual,
        # is made when first needed)
        n_q = self.dN.shape[3]
        self._dN_e = np.ascontiguousarray(self.dN.transpose(2, 0, 1, 3).reshape(n_el, 6, 2 * n_q))
        self._B_e_cache: np.ndarray | None = None
        self._edofs_e = np.ascontiguousarray(self.edofs.T).ravel()
        # per group: all elements (no gather/scatter) and the group's bone elements
        bone_pos = np.full(n_el, -1, dtype=np.int64)
        bone_pos[self.bone_elements] = np.arange(self.bone_elements.size)
        self._group_all = [el.size == n_el for _, el, _, _ in self._groups]
        self._group_bone = [bone_pos[el] for _, el, _, _ in self._groups]
        self._w_cache: tuple | None = None
        self._n_bone = n_exp[self.bone_elements, None]
        self._lam_bone = lam[self.bone_elements, None]
        self._mu_bone = mu[self.bone_elements, None]
        self._rho_ref_bone = rho_ref[self.bone_elements, None]
        # one exponent and one reference density for all bone (every scenario so far):
        # scalar arithmetic in the density weights (a square for n = 2) instead of an
        # elementwise power with an array exponent (0.9 ms at paper FP)
        nb, rb = self._n_bone, self._rho_ref_bone
        self._n_scalar = float(nb.flat[0]) if nb.size and np.all(nb == nb.flat[0]) else None
        self._rho_ref_scalar = float(rb.flat[0]) if rb.size and np.all(rb == rb.flat[0]) else None
        return lam, mu, is_svk

    def _setup_coupling(self) -> None:
        """Coupling nodes, density interpolation, psi projection, zone weights."""
        mesh, tmesh = self.mesh, self.tmesh
        self.coupling_nodes = np.unique(mesh.t[:, self.bone_elements]).astype(np.int64)
        self.n_coupling = int(self.coupling_nodes.size)
        # density exponent at each coupling node: the largest of its bone elements' (one
        # value for all bone in every scenario so far)
        tb = mesh.t[:, self.bone_elements]
        node_n = np.zeros(mesh.p.shape[1])
        np.maximum.at(node_n, tb.ravel(), np.broadcast_to(self._n_bone[:, 0], tb.shape).ravel())
        self.coupling_n = node_n[self.coupling_nodes]
        self.p1 = NodalP1(
            mesh.t, self.bone_elements, self.coupling_nodes, self.phi1, self.dx[self.bone_elements]
        )
        self.zone_node_weights: dict[str, np.ndarray] = {}
        vmap = np.full(mesh.p.shape[1], -1, dtype=np.int64)
        vmap[self.coupling_nodes] = np.arange(self.n_coupling)
        for zname, zel in tmesh.zones.items():
            zel = np.asarray(zel, dtype=np.int64)
            loc = vmap[mesh.t[:, zel]]  # (3, nz)
            w = self.phi1[:, None, :] * self.dx[zel][None]  # (3, nz, Q)
            w = w.sum(axis=2)
            keep = loc >= 0
            self.zone_node_weights[zname] = np.bincount(
                loc[keep], weights=w[keep], minlength=self.n_coupling
            )

    def _setup_patterns(self) -> None:
        """Sparsity patterns of the tangent, d r / d rho and d psi / d u."""
        edofs, n_el = self.edofs, self.tmesh.n_elements
        # the 2 x 2 blocks of the 6 x 6 node pairs of each element (edofs = 2 node + i)
        sdofs = self.sbasis.element_dofs
        self._K = _Pattern.of_blocks(
            np.broadcast_to(sdofs[:, None, :], (6, 6, n_el)),
            np.broadcast_to(sdofs[None, :, :], (6, 6, n_el)),
            self.n_dofs // 2,
            2,
        )
        eb = edofs[:, self.bone_elements]
        loc = self.p1.local
        self._dRdrho = _Pattern(
            np.broadcast_to(eb[:, None, :], (12, 3, eb.shape[1])),
            np.broadcast_to(loc[None, :, :], (12, 3, eb.shape[1])),
            (self.n_dofs, self.n_coupling),
        )
        self._dpsidu = _Pattern(
            np.broadcast_to(loc[:, None, :], (3, 12, eb.shape[1])),
            np.broadcast_to(eb[None, :, :], (3, 12, eb.shape[1])),
            (self.n_coupling, self.n_dofs),
        )

    def _setup_dirichlet(self) -> None:
        """Dirichlet dofs (the supports) and the free-dof sub-pattern of the tangent."""
        self._setup_fixed_dofs()
        self._free_sel, ind, ptr, shp = self._K.restrict(self.free_dofs, self.free_dofs)
        self._free_csr = (ind, ptr, shp)

    def _setup_fixed_dofs(self) -> None:
        """Dirichlet dofs (the supports): ``fixed_dofs`` and ``free_dofs``."""
        tmesh, config = self.tmesh, self.config
        fixed = []
        for name, spec in config.supports.items():
            d = self.basis.get_dofs(facets=np.asarray(tmesh.boundaries[name], dtype=np.int64))
            comps = MechanicsConfig.support_components(spec)
            fixed.append(_component_dofs(d, comps))
        self.fixed_dofs = np.unique(np.concatenate(fixed)).astype(np.int64)
        self.free_dofs = np.setdiff1d(np.arange(self.n_dofs), self.fixed_dofs).astype(np.int64)
        self._check_rigid_motion()

    def _check_rigid_motion(self) -> None:
        """Refuse supports that leave a rigid-body motion free (no equilibrium to find).

        The rigid motions of the plane, ``u = (a - c y, b + c x)``, evaluated at the fixed
        dofs (x at even, y at odd dofs) must have rank 3: else Newton would only fail on a
        singular tangent, reported as an inadmissible state after every halving.
        """
        xy = self.basis.doflocs[:, self.fixed_dofs]
        comp = self.fixed_dofs % 2
        c = xy.mean(axis=1, keepdims=True)
        d = xy - c
        scale = max(float(np.abs(d).max()), 1e-300)
        modes = np.column_stack(
            [comp == 0, comp == 1, np.where(comp == 0, -d[1], d[0]) / scale]
        ).astype(float)
        s = np.linalg.svd(modes, compute_uv=False) if modes.shape[0] else np.zeros(1)
        if s.size < 3 or s[-1] <= 1e-9 * s[0]:
            free = []
            if not np.any(comp == 0):
                free.append("translation in x")
            if not np.any(comp == 1):
                free.append("translation in y")
            if not free:
                free.append("a rotation")
            raise BoundaryError(
                f"the supports {dict(self.config.supports)} leave {' and '.join(free)} free: "
                "no equilibrium under a load; support both components somewhere, and a "
                "second point or a line against the rotation"
            )

    def _setup_kernels(self, lam: np.ndarray, mu: np.ndarray, is_svk: np.ndarray) -> None:
        """The compiled kernels (:mod:`mechanics.ckernels`); numpy only when chosen."""
        config, n_el = self.config, self.tmesh.n_elements
        self._ck: ElementKernels | None = None
        self._psi_last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._pass_bufs: list[tuple[np.ndarray, np.ndarray]] | None = None
        self.kernels = "numpy"
        if config.kernels != "numpy":
            try:
                self._ck = ElementKernels(
                    self._edofs_e.reshape(n_el, 12),
                    self._dN_e.reshape(n_el, 6, 2, self.n_qp),
                    self.dx * self.thickness,
                    is_svk.astype(np.int8),
                    lam,
                    mu,
                    self.hypothesis == "plane_stress",
                    self.n_dofs,
                )
                self.kernels = "c"
            except KernelUnavailable as exc:
                raise ConfigError(f"MechanicsConfig.kernels = {config.kernels!r}: {exc}") from None
        if self._ck is not None:
            # element matrix entry (e, i, j) -> position in the free-dof CSR data (-1: a
            # fixed row or column)
            to_free = np.full(self._K.nnz, -1, dtype=np.int32)
            to_free[self._free_sel] = np.arange(self._free_sel.size, dtype=np.int32)
            self._kmap = np.ascontiguousarray(
                to_free[self._K.inverse].reshape(12, 12, n_el).transpose(2, 0, 1)
            )

    def _setup_side_plate(self) -> None:
        """The side plate (``config.side_plate``): its elements and kernels, or nothing.

        ``side_elements`` are the bone elements whose centroid lies at ``y <= y_max``;
        the plate's stress at the frontal plate's F is added by :meth:`_side_force` and
        :meth:`_side_stiffness` (compiled kernels on the plate's elements, with unit
        density weights and ``thickness`` in place of the slice's).
        """
        cfg = self.config.side_plate
        n_el = self.tmesh.n_elements
        self.side_elements = np.zeros(0, dtype=np.int64)
        self._side_cfg = cfg
        self._side_ck: ElementKernels | None = None
        self._side_last: tuple[np.ndarray, np.ndarray] | None = None
        if cfg is None:
            return
        be = self.bone_elements
        yc = self.mesh.p[1][self.mesh.t[:, be]].mean(axis=0)
        el = be[yc <= cfg.y_max]
        if el.size == 0:
            lowest = f"{float(yc.min()):.1f} mm" if be.size else "nowhere (no bone)"
            raise ConfigError(
                f"MechanicsConfig.side_plate.y_max = {cfg.y_max!r} mm covers no bone element "
                f"(the lowest bone element centroid is at y = {lowest})"
            )
        self.side_elements = el
        self._side_wdx = self.dx[el] * float(cfg.thickness)
        if self._ck is not None:
            self._side_ck = ElementKernels(
                self._edofs_e.reshape(n_el, 12)[el],
                self._dN_e.reshape(n_el, 6, 2, self.n_qp)[el],
                self._side_wdx,
                np.zeros(el.size, dtype=np.int8),
                np.full(el.size, cfg.lam),
                np.full(el.size, cfg.mu),
                self.hypothesis == "plane_stress",
                self.n_dofs,
            )
            self._side_w = np.ones((el.size, self.n_qp))
            self._side_kmap = np.ascontiguousarray(self._kmap[el])

    def _side_response(self, u: np.ndarray, tangent: bool) -> Response:
        r = neo_hookean(
            self._grad(u, self.side_elements),
            self._side_cfg.lam,
            self._side_cfg.mu,
            self.hypothesis,
            tangent=tangent,
        )
        if not (np.all(r.J > 0.0) and np.all(np.isfinite(r.lambda3))):
            raise StepFailure(INADMISSIBLE_STRETCH)
        return r

    def _side_force(self, u: np.ndarray) -> np.ndarray | None:
        """The side plate's internal force (n_dofs,) at ``u`` (None without a plate); kept."""
        if self._side_cfg is None:
            return None
        last = self._side_last
        if last is not None and np.array_equal(last[0], u):
            return last[1]
        if self._side_ck is not None:
            f, st = self._side_ck.internal_force(u, self._side_w)
            self._ck_status(st)
        else:
            el = self.side_elements
            P = self._side_response(u, False).P
            re = np.einsum("sjeq,ajeq,eq->esa", self.dN[:, :, el], P, self._side_wdx)
            f = np.bincount(self.edofs[:, el].T.ravel(), weights=re.ravel(), minlength=self.n_dofs)
        self._side_last = (u.copy(), f)
        return f

    def _side_stiffness(self, u: np.ndarray) -> np.ndarray:
        """The side plate's element matrices (12, 12, n_side) at ``u`` (NumPy)."""
        A = self._side_response(u, True).A
        return self._element_stiffness(A, self.side_elements, self._side_wdx)

    def _setup_load(self) -> None:
        """The load boundary's consistent force shape (required only when a load is applied)."""
        mesh, tmesh, config = self.mesh, self.tmesh, self.config
        self._load_shape: np.ndarray | None = None
        self._f_ext_last: tuple[float, float, np.ndarray] | None = None
        self._load_error: str | None = None
        lb = config.load_boundary
        if lb not in tmesh.boundaries:
            self._load_error = (
                f"load boundary {lb!r} is missing; the mesh has boundaries "
                f"{sorted(tmesh.boundaries)}"
            )
        elif np.asarray(tmesh.boundaries[lb]).size == 0:
            self._load_error = f"load boundary {lb!r} is empty"
        else:
            fb = skfem.FacetBasis(
                mesh,
                skfem.ElementTriP2(),
                facets=np.asarray(tmesh.boundaries[lb], dtype=np.int64),
                intorder=config.intorder,
            )
            g = skfem.LinearForm(lambda v, w: v).assemble(fb)  # int phi_s ds
            self.load_length = float(g.sum())
            self._load_shape = g / self.load_length  # sums to 1
            nodes = np.flatnonzero(g != 0.0)
            held = np.zeros(self.n_dofs, dtype=bool)
            held[self.fixed_dofs] = True
            if nodes.size and held[2 * nodes].all() and held[2 * nodes + 1].all():
                raise BoundaryError(
                    f"the load boundary {lb!r} is held in both directions by the supports "
                    f"{dict(config.supports)}: a load there moves nothing"
                )

    # ------------------------------------------------------------------ checks
    def check_density(self, rho: np.ndarray | None) -> np.ndarray:
        """Validate a nodal density (N,) and return it as float array.

        ``None`` means the reference density of each bone material.
        """
        if rho is None:
            return self._default_rho()
        rho = np.asarray(rho, dtype=float)
        if rho.shape != (self.n_coupling,):
            raise DensityError(
                f"density must have shape ({self.n_coupling},) (one value per coupling node), "
                f"got {rho.shape}"
            )
        bad = ~np.isfinite(rho)
        if bad.any():
            raise DensityError(
                f"density has {int(bad.sum())} non-finite value(s) (first at coupling node "
                f"{int(np.flatnonzero(bad)[0])})"
            )
        bad = rho <= 0.0
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise DensityError(
                f"density must be > 0; {int(bad.sum())} value(s) <= 0 (first: rho[{i}] = {rho[i]})"
            )
        return rho

    def _default_rho(self) -> np.ndarray:
        if self.n_coupling == 0:
            return np.zeros(0)
        # Reference density at each node (first bone material touching it).
        r = np.zeros(self.n_coupling)
        r[self.p1.local.ravel()] = np.broadcast_to(
            self._rho_ref_bone[:, 0][None, :], self.p1.local.shape
        ).ravel()
        return r

    def _check_u(self, u: np.ndarray) -> np.ndarray:
        u = np.asarray(u, dtype=float)
        if u.shape != (self.n_dofs,):
            raise ValueError(f"u must have shape ({self.n_dofs},), got {u.shape}")
        return u

    # ------------------------------------------------------------------ kernels
    def _grad(self, u: np.ndarray, elements: np.ndarray | None = None) -> np.ndarray:
        """Deformation gradient at quadrature points, (2, 2, E, Q) (or of ``elements``)."""
        if elements is None:
            n_el, n_q = self.dN.shape[2], self.dN.shape[3]
            ue = u[self._edofs_e].reshape(n_el, 6, 2).transpose(0, 2, 1)  # (E, a, s)
            Fe = np.matmul(ue, self._dN_e)  # (E, a, j q)
            F = np.ascontiguousarray(Fe.reshape(n_el, 2, 2, n_q).transpose(1, 2, 0, 3))
        else:
            ue = u[self.edofs[:, elements]].reshape(6, 2, -1)
            F = np.einsum("sae,sjeq->ajeq", ue, self.dN[:, :, elements])
        F[0, 0] += 1.0
        F[1, 1] += 1.0
        return F

    def _density_cache(self, rho: np.ndarray):
        """(rho, w, dw/drho, group weights, w on all elements), recomputed when ``rho`` changes.

        ``w = (rho/rho*)^n`` and ``dw/drho`` at bone quadrature points (Eb, Q). The
        group weights (item 3, a list filled by :meth:`_group_weights` on first use: only
        the NumPy residual path needs them) are ``w`` on each material group's elements
        (None for a group without bone). The cache is keyed on the values of ``rho`` (a
        copy is kept), so a caller that modifies its array in place still gets fresh
        weights.
        """
        c = self._w_cache
        if c is not None and c[0].shape == rho.shape and np.array_equal(c[0], rho):
            return c
        rq = self.p1.to_quadrature(rho)
        n, r0 = self._n_scalar, self._rho_ref_scalar
        # an absurd density (e.g. 1e300) overflows to inf here: the residual then reports
        # a non-finite stress, the error the caller sees, without numpy's warning
        with np.errstate(over="ignore", invalid="ignore"):
            if n is not None and r0 is not None:
                x = rq / r0
                w = x * x if n == 2.0 else x**n
                dw = (n * w) / rq
            else:
                w = (rq / self._rho_ref_bone) ** self._n_bone
                dw = self._n_bone * w / rq
        wfull = np.ones((self.tmesh.n_elements, self.n_qp))
        wfull[self.bone_elements] = w
        for a in (w, dw, wfull):
            a.setflags(write=False)
        self._w_cache = (np.array(rho, dtype=float, copy=True), w, dw, [], wfull)
        return self._w_cache

    def _group_weights(self, rho: np.ndarray) -> list:
        """``w`` on each material group's elements (None: no bone), cached with the density."""
        c = self._density_cache(rho)
        gw = c[3]
        if gw:
            return gw
        w = c[1]
        for pos, is_all in zip(self._group_bone, self._group_all, strict=True):
            if is_all and self.bone_elements.size == pos.size:
                gw.append(w)
            elif np.all(pos < 0):
                gw.append(None)
            else:
                g = np.ones((pos.size, self.n_qp))
                g[pos >= 0] = w[pos[pos >= 0]]
                g.setflags(write=False)
                gw.append(g)
        return gw

    def _density_factor(self, rho: np.ndarray):
        """Density factor w = (rho/rho*)^n at bone quadrature points and dw/drho, (Eb, Q)."""
        _, w, dw, _, _ = self._density_cache(rho)
        return w, dw

    def _responses(self, F: np.ndarray, tangent: bool = False) -> list[tuple[np.ndarray, Response]]:
        out = []
        for law, el, lam, mu in self._groups:
            out.append((el, law(F[:, :, el], lam, mu, self.hypothesis, tangent=tangent)))
        return out

    def _pk1(self, u: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Density-weighted P (2, 2, E, Q) without the tangent (the residual kernel)."""
        F = self._grad(u)
        gw = self._group_weights(rho) if self.bone_elements.size else [None] * len(self._groups)
        P = None
        bad = False
        for (law, el, lam, mu), is_all, w in zip(self._groups, self._group_all, gw, strict=True):
            Fg = F if is_all else F[:, :, el]
            if law is neo_hookean:
                Pg, ok = neo_hookean_stress(Fg, lam, mu, self.hypothesis, w)
            else:
                r = law(Fg, lam, mu, self.hypothesis, tangent=False)
                ok = bool(np.all(r.J > 0.0) and np.all(np.isfinite(r.lambda3)))
                Pg = r.P if w is None else r.P * w
            bad = bad or not ok
            if is_all:
                P = Pg
            else:
                if P is None:
                    P = np.empty_like(F)
                P[:, :, el] = Pg
        if bad:
            raise StepFailure(INADMISSIBLE_STRETCH)
        if not np.isfinite(np.sum(P)):
            raise StepFailure(NONFINITE_STRESS)
        return P

    def _stress(self, u: np.ndarray, rho: np.ndarray, tangent: bool):
        """P (2,2,E,Q), A (2,2,2,2,E,Q) or None, with density weighting; checks J."""
        if not tangent:
            return self._pk1(u, rho), None
        F = self._grad(u)
        n_el = F.shape[2]
        P = np.empty((2, 2, n_el, self.n_qp))
        A = np.empty((2, 2, 2, 2, n_el, self.n_qp)) if tangent else None
        bad = False
        for el, r in self._responses(F, tangent):
            P[:, :, el] = r.P
            if tangent:
                A[:, :, :, :, el] = r.A
            if not np.all(r.J > 0.0) or not np.all(np.isfinite(r.lambda3)):
                bad = True
        if bad:
            raise StepFailure(INADMISSIBLE_STRETCH)
        if self.bone_elements.size:
            w, _ = self._density_factor(rho)
            be = self.bone_elements
            P[:, :, be] *= w
            if tangent:
                A[:, :, :, :, be] *= w
        if not np.all(np.isfinite(P)):
            raise StepFailure(NONFINITE_STRESS)
        return P, A

    @property
    def _B_e(self) -> np.ndarray:
        """``t dx dN`` per element, (E, 6, 2Q), for the numpy residual assembly."""
        if self._B_e_cache is None:
            n_el, n_q = self.dx.shape
            w = (self.dx * self.thickness).reshape(n_el, 1, 1, n_q)
            B = self._dN_e.reshape(n_el, 6, 2, n_q) * w
            self._B_e_cache = B.reshape(n_el, 6, 2 * n_q)
        return self._B_e_cache

    def _assemble_vector(self, P: np.ndarray) -> np.ndarray:
        n_el, n_q = P.shape[2], P.shape[3]
        Pe = P.transpose(2, 1, 3, 0).reshape(n_el, 2 * n_q, 2)  # (E, j q, a)
        re = np.matmul(self._B_e, Pe)  # (E, s, a): local index 2 s + a
        return np.bincount(self._edofs_e, weights=re.ravel(), minlength=self.n_dofs)

    def _ck_status(self, st: int) -> None:
        if st == 1:
            raise StepFailure(INADMISSIBLE_STRETCH)
        if st == 2:
            raise StepFailure(NONFINITE_STRESS)

    def pass_context(self) -> tuple:
        """The kept results of the last residual pass and their buffers (an opaque tuple).

        An owner that solves several problems on this solver one after the other (the
        cases of a load set) gives each its own context with :meth:`set_pass_context`:
        a solve that starts from its problem's previous solution then finds that
        solution's stress and energy (the first residual is only re-weighted for the new
        density, ``psi`` at the solution costs nothing), and no problem's passes write
        into another's buffers. ``set_pass_context(None)`` gives a fresh context.
        """
        return (self._psi_last, self._pass_bufs, self._side_last)

    def set_pass_context(self, ctx: tuple | None) -> None:
        """Install a context of :meth:`pass_context` (None: a fresh one, own buffers)."""
        self._psi_last, self._pass_bufs, self._side_last = (
            (None, None, None) if ctx is None else ctx
        )

    def _force(self, u: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Internal force (n_dofs,) at a checked ``u``, ``rho``; StepFailure if inadmissible.

        A fresh array: the frontal plate's force plus the side plate's, if any.
        """
        f = self._front_force(u, rho)
        fs = self._side_force(u)
        if fs is not None:
            f += fs
        return f

    def _front_force(self, u: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """The frontal plate's internal force (n_dofs,), a fresh array."""
        if self._ck is None:
            P, _ = self._stress(u, rho, False)
            return self._assemble_vector(P)
        w = self._density_cache(rho)[4]
        last = self._psi_last
        if last is not None and np.array_equal(last[0], u):
            # the same u as the last evaluation, another density: P is linear in the
            # weight, so only the assembly is redone (the first residual of a solve
            # that starts from the previous solution)
            f, st = self._ck.reweighted_force(last[2], w)
            self._ck_status(st)
            return f
        # psi and P of the same pass are kept: psi_quadrature at this u (the last
        # residual of a Newton run is at its solution, whose psi the coupling asks
        # for next) and the next residual at this u with another density
        psi, P = self._pass_buffers(last)
        f, st = self._ck.internal_force(u, w, psi, P)
        self._ck_status(st)
        self._psi_last = (u.copy(), psi, P)
        return f

    def _pass_buffers(self, last) -> tuple[np.ndarray, np.ndarray]:
        """(psi, P) arrays for a residual pass: of two kept pairs, the one ``last`` does not hold.

        Fresh arrays of this size (10 MB at paper FP) cost the kernel page faults and
        zeroing at every residual (a fifth of its time); the pair the last pass filled
        stays intact (its psi and P are still asked for).
        """
        bufs = self._pass_bufs
        if bufs is None:
            shape = (self.tmesh.n_elements, self.n_qp)
            bufs = self._pass_bufs = [(np.empty(shape), np.empty((*shape, 4))) for _ in range(2)]
        return bufs[1] if last is not None and last[1] is bufs[0][0] else bufs[0]

    def _force_and_free_tangent(self, u: np.ndarray, rho: np.ndarray):
        """Internal force (n_dofs,) and the tangent on the free dofs (csr)."""
        ind, ptr, shp = self._free_csr
        if self._ck is None:
            P, A = self._stress(u, rho, True)
            ke = self._element_stiffness(A)
            if self._side_cfg is not None:
                ke[:, :, self.side_elements] += self._side_stiffness(u)
            data = self._K.data(ke)[self._free_sel]
            f = self._assemble_vector(P)
            fs = self._side_force(u)
            if fs is not None:
                f += fs
        else:
            f, data, st = self._ck.force_and_tangent(
                u, self._density_cache(rho)[4], self._kmap, self._free_sel.size
            )
            self._ck_status(st)
            if self._side_ck is not None:
                fs, ds, st = self._side_ck.force_and_tangent(
                    u, self._side_w, self._side_kmap, self._free_sel.size
                )
                self._ck_status(st)
                self._side_last = (u.copy(), fs)
                f += fs
                data += ds
        return f, sp.csr_matrix((data, ind, ptr), shape=shp)

    def _element_stiffness(
        self,
        A: np.ndarray,
        elements: np.ndarray | None = None,
        wdx: np.ndarray | None = None,
    ) -> np.ndarray:
        """Element matrices (12, 12, E), local index ``2 s + a``.

        ``k_e = sum_q G^T (A dx t) G`` with the gradient operator
        ``G[(a, J), (s, b)] = delta_ab dN_s/dX_J``, as batched 4x4 @ 4x12 matmuls.
        With ``elements``, A is on those elements and ``wdx`` (their ``dx`` times a
        thickness) replaces ``dx t``.
        """
        dN = self.dN if elements is None else self.dN[:, :, elements]
        if wdx is None:
            wdx = self.dx * self.thickness
        n_el, Q = wdx.shape
        C = (A * wdx).reshape(4, 4, n_el, Q).transpose(2, 3, 0, 1)
        G = np.zeros((n_el, Q, 4, 12))
        d = dN.transpose(2, 3, 1, 0)  # (E, Q, J, s)
        G[:, :, 0:2, 0::2] = d
        G[:, :, 2:4, 1::2] = d
        return np.einsum("eqki,eqkj->ije", G, C @ G, optimize=True)

    # ------------------------------------------------------------------ hooks
    def external_force(self, load: float, angle_deg: float = -90.0) -> np.ndarray:
        """Consistent nodal forces (n_dofs,) of a total force ``load`` (N) at ``angle_deg``."""
        values = []
        for name, v in (("load", load), ("angle_deg", angle_deg)):
            if isinstance(v, bool) or not isinstance(v, numbers.Real | np.ndarray) or np.ndim(v):
                raise ConfigError(f"{name} must be one number, got {v!r}")
            values.append(float(v))
        load, angle_deg = values
        if not (np.isfinite(load) and np.isfinite(angle_deg)):
            raise ValueError(f"load and angle must be finite, got {load!r}, {angle_deg!r}")
        last = self._f_ext_last
        if last is not None and last[0] == load and last[1] == angle_deg:
            return last[2].copy()  # the same force as the last call (every coupling iteration)
        f = np.zeros(self.n_dofs)
        if load == 0.0:
            return f
        if self._load_shape is None:
            raise BoundaryError(self._load_error)
        a = np.deg2rad(angle_deg)
        f[0::2] = load * np.cos(a) * self._load_shape
        f[1::2] = load * np.sin(a) * self._load_shape
        self._f_ext_last = (float(load), float(angle_deg), f.copy())
        return f

    def internal_force(self, u: np.ndarray, rho: np.ndarray | None = None) -> np.ndarray:
        """``t * int P : grad v dA`` (n_dofs,), N."""
        u, rho = self._check_u(u), self.check_density(rho)
        try:
            return self._force(u, rho)
        except StepFailure as exc:
            raise ValueError(f"inadmissible displacement: {exc}") from None

    def _stress_or_raise(self, u, rho, tangent):
        try:
            return self._stress(u, rho, tangent)
        except StepFailure as exc:
            raise ValueError(f"inadmissible displacement: {exc}") from None

    def residual(
        self, u: np.ndarray, rho: np.ndarray | None, load: float, angle_deg: float = -90.0
    ) -> np.ndarray:
        """Full residual ``f_int(u, rho) - f_ext(load, angle)`` (n_dofs,), N.

        Rows of fixed dofs hold the reactions; restrict to ``free_dofs`` for the
        equations.
        """
        return self.internal_force(u, rho) - self.external_force(load, angle_deg)

    def tangent(self, u: np.ndarray, rho: np.ndarray | None = None) -> sp.csr_matrix:
        """Consistent tangent d residual / d u, csr (n_dofs, n_dofs), no BCs applied."""
        u, rho = self._check_u(u), self.check_density(rho)
        _, A = self._stress_or_raise(u, rho, True)
        ke = self._element_stiffness(A)
        if self._side_cfg is not None:
            try:
                ke[:, :, self.side_elements] += self._side_stiffness(u)
            except StepFailure as exc:
                raise ValueError(f"inadmissible displacement: {exc}") from None
        return self._K.assemble(ke)

    def dresidual_drho(self, u: np.ndarray, rho: np.ndarray | None = None) -> sp.csr_matrix:
        """Exact d residual / d rho, csr (n_dofs, N)."""
        u, rho = self._check_u(u), self.check_density(rho)
        if self.n_coupling == 0:
            return sp.csr_matrix((self.n_dofs, 0))
        be = self.bone_elements
        F = self._grad(u)[:, :, be]
        r = self._bone_response(F)
        _, dw = self._density_factor(rho)
        G = np.einsum(
            "sjeq,ajeq,eq,kq->saek",
            self.dN[:, :, be],
            r.P,
            dw * self.dx[be] * self.thickness,
            self.phi1,
        )
        # (s, a, E, k) -> (12, 3, E)
        vals = G.reshape(12, be.size, 3).transpose(0, 2, 1)
        return self._dRdrho.assemble(np.ascontiguousarray(vals))

    def _bone_response(self, F_bone: np.ndarray) -> Response:
        lam, mu = self._lam_bone, self._mu_bone
        r = neo_hookean(F_bone, lam, mu, self.hypothesis, tangent=False)
        if not (np.all(r.J > 0) and np.all(np.isfinite(r.lambda3))):
            raise ValueError("inadmissible displacement: J <= 0 at some bone quadrature point")
        return r


def _component_dofs(dofs: skfem.assembly.DofsView, comps: tuple[int, ...]) -> np.ndarray:
    names = {0: "u^1", 1: "u^2"}
    return np.concatenate([dofs.all(names[c]) for c in comps])
