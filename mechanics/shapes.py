"""Simple tagged meshes made in code: rectangles and mapped quadrilaterals.

Every shape tags its straight sides as boundaries ``left``, ``right``, ``bottom``,
``top`` (for a quadrilateral: the sides between corners 0-1, 1-2, 2-3, 3-0 are
``bottom``, ``right``, ``top``, ``left``), plus the aliases ``load`` and ``fixed``
chosen by the caller.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import skfem

from .errors import MeshError
from .mesh import TaggedMesh

Predicate = Callable[[np.ndarray], np.ndarray]


def _tag(
    mesh: skfem.MeshTri,
    sides: Mapping[str, Predicate],
    *,
    region: str,
    regions: Mapping[str, Predicate] | None,
    zones: Mapping[str, Predicate] | None,
    load: str | None,
    fixed: str | None,
) -> TaggedMesh:
    bfac = mesh.boundary_facets()
    mid = mesh.p[:, mesh.facets[:, bfac]].mean(axis=1)
    boundaries = {name: np.sort(bfac[pred(mid)]).astype(np.int64) for name, pred in sides.items()}
    if load is not None:
        boundaries["load"] = boundaries[load]
    if fixed is not None:
        boundaries["fixed"] = boundaries[fixed]
    cent = mesh.p[:, mesh.t].mean(axis=1)
    owner = np.full(mesh.t.shape[1], region, dtype=object)
    assigned = np.zeros(mesh.t.shape[1], dtype=bool)
    for name, pred in (regions or {}).items():
        m = pred(cent) & ~assigned
        owner[m] = name
        assigned |= m
    names = dict.fromkeys(owner.tolist())
    reg = {n: np.flatnonzero(owner == n).astype(np.int64) for n in names}
    zon = {n: np.flatnonzero(pred(cent)).astype(np.int64) for n, pred in (zones or {}).items()}
    return TaggedMesh(mesh=mesh, regions=reg, boundaries=boundaries, zones=zon)


def rectangle(
    width: float = 1.0,
    height: float = 1.0,
    nx: int = 4,
    ny: int = 4,
    *,
    origin: tuple[float, float] = (0.0, 0.0),
    region: str = "bone",
    regions: Mapping[str, Predicate] | None = None,
    zones: Mapping[str, Predicate] | None = None,
    load: str | None = "right",
    fixed: str | None = "left",
) -> TaggedMesh:
    """Make a structured triangle mesh of ``[x0, x0+width] x [y0, y0+height]``.

    Parameters
    ----------
    width, height
        Side lengths (mm).
    nx, ny
        Number of cells along x and y (each cell is split into two triangles).
    origin
        Lower-left corner.
    region
        Region name of all elements not claimed by ``regions``.
    regions, zones
        Optional name -> predicate on element centroids ``(2, n)`` returning a
        boolean mask (regions: first match wins).
    load, fixed
        Side names aliased as ``load`` and ``fixed`` (None: no alias).
    """
    if nx < 1 or ny < 1:
        raise MeshError(f"rectangle needs nx, ny >= 1, got nx={nx}, ny={ny}")
    if not (width > 0 and height > 0):
        raise MeshError(f"rectangle needs width, height > 0, got {width}, {height}")
    x0, y0 = origin
    mesh = skfem.MeshTri.init_tensor(
        np.linspace(x0, x0 + width, nx + 1), np.linspace(y0, y0 + height, ny + 1)
    )
    tol = 1e-9 * max(width, height)
    sides = {
        "left": lambda m: np.abs(m[0] - x0) < tol,
        "right": lambda m: np.abs(m[0] - x0 - width) < tol,
        "bottom": lambda m: np.abs(m[1] - y0) < tol,
        "top": lambda m: np.abs(m[1] - y0 - height) < tol,
    }
    return _tag(mesh, sides, region=region, regions=regions, zones=zones, load=load, fixed=fixed)


def quadrilateral(
    corners: np.ndarray,
    nx: int,
    ny: int,
    *,
    region: str = "bone",
    regions: Mapping[str, Predicate] | None = None,
    zones: Mapping[str, Predicate] | None = None,
    load: str | None = None,
    fixed: str | None = None,
) -> TaggedMesh:
    """Make a structured mesh of a convex quadrilateral (bilinear map of a tensor grid).

    ``corners`` is (4, 2), counter-clockwise. Sides 0-1, 1-2, 2-3, 3-0 are tagged
    ``bottom``, ``right``, ``top``, ``left``.
    """
    c = np.asarray(corners, dtype=float)
    if c.shape != (4, 2):
        raise MeshError(f"quadrilateral corners must be (4, 2), got {c.shape}")
    ref = skfem.MeshTri.init_tensor(np.linspace(0, 1, nx + 1), np.linspace(0, 1, ny + 1))
    s, t = ref.p
    shape = np.array([(1 - s) * (1 - t), s * (1 - t), s * t, (1 - s) * t])
    p = c.T @ shape
    mesh = skfem.MeshTri(p, ref.t)
    # Same connectivity, so the facets of ``mesh`` are those of ``ref``: classify
    # the boundary facets by their midpoints in the reference square.
    ref_mid = ref.p[:, ref.facets].mean(axis=1)
    phys_mid = mesh.p[:, mesh.facets].mean(axis=1)

    def side(k: int, v: float) -> Predicate:
        on = phys_mid[:, np.abs(ref_mid[k] - v) < 1e-9]
        scale = 1e-9 * max(np.abs(c).max(), 1.0)

        def pred(m: np.ndarray) -> np.ndarray:
            if on.size == 0:
                return np.zeros(m.shape[1], dtype=bool)
            return np.abs(m[:, :, None] - on[:, None, :]).sum(axis=0).min(axis=1) < scale

        return pred

    sides = {
        "bottom": side(1, 0.0),
        "right": side(0, 1.0),
        "top": side(1, 1.0),
        "left": side(0, 0.0),
    }
    return _tag(mesh, sides, region=region, regions=regions, zones=zones, load=load, fixed=fixed)


def perturbed(tmesh: TaggedMesh, amount: float, *, seed: int = 0) -> TaggedMesh:
    """Move interior vertices randomly by up to ``amount`` x local edge length.

    Tags are kept (facet and element numbering do not change). Used for patch tests
    on distorted meshes; keep ``amount`` below ~0.25 to avoid folding.
    """
    mesh = tmesh.mesh
    rng = np.random.default_rng(seed)
    h = np.min(np.linalg.norm(np.diff(mesh.p[:, mesh.facets], axis=1)[:, 0], axis=0))
    interior = np.setdiff1d(np.arange(mesh.p.shape[1]), mesh.boundary_nodes())
    p = mesh.p.copy()
    p[:, interior] += amount * h * rng.uniform(-1, 1, size=(2, interior.size))
    new = skfem.MeshTri(p, mesh.t)
    return TaggedMesh(
        mesh=new,
        regions=dict(tmesh.regions),
        boundaries=dict(tmesh.boundaries),
        zones=dict(tmesh.zones),
    )
