"""Read and write tagged triangle meshes (gmsh ``.msh``) through meshio.

Physical groups carry the tags (names as in :mod:`mechanics.mesh`):

- 2D groups named ``zone...`` are zones (they overlap the region groups);
  every other 2D group is a material region;
- 1D groups are boundaries (``load``, ``fixed``, ...).

Both gmsh 4.1 (meshio ``cell_sets``, which keep several physical groups per
entity) and 2.2 files (``gmsh:physical`` with one element copy per group) are
read. Quadratic triangles (``triangle6``) and lines (``line3``) are reduced to
their corner nodes: the geometry is linear, the displacement P2 on it.
"""

from __future__ import annotations

import contextlib
import io
from pathlib import Path

import numpy as np
import skfem

from .errors import MeshFileError
from .mesh import TaggedMesh, facets_of_vertex_pairs

_TRI = {"triangle": 3, "triangle6": 3}
_LINE = {"line": 2, "line3": 2}
#: Known tag names (docs/model.md).
EXPECTED_REGIONS = ("cortical", "spongy", "bone", "stem", "head")
EXPECTED_BOUNDARIES = ("load", "fixed")
#: Known optional boundaries (the abductor insertion of the daily load sets).
OPTIONAL_BOUNDARIES = ("abductors",)


def _groups(m, path: Path) -> dict[str, list[tuple[int, np.ndarray]]]:
    """Group name -> list of (cell block index, cell indices in that block)."""
    out: dict[str, list[tuple[int, np.ndarray]]] = {}
    sets = {k: v for k, v in (m.cell_sets or {}).items() if not k.startswith("gmsh:")}
    if sets:
        for name, per_block in sets.items():
            for bi, idx in enumerate(per_block):
                if idx is not None and len(idx):
                    out.setdefault(name, []).append((bi, np.asarray(idx, dtype=np.int64)))
        return out
    phys = m.cell_data.get("gmsh:physical")
    by_tag = {(int(v[1]), int(v[0])): k for k, v in (m.field_data or {}).items()}
    for bi, block in enumerate(m.cells if phys is not None else ()):
        dim = 2 if block.type in _TRI else 1 if block.type in _LINE else None
        if dim is None:
            continue
        tags = np.asarray(phys[bi], dtype=np.int64)
        for tag in np.unique(tags[tags > 0]):  # gmsh's tag 0: in no physical group
            name = by_tag.get((dim, int(tag)), f"physical_{dim}d_{int(tag)}")
            out.setdefault(name, []).append((bi, np.flatnonzero(tags == tag)))
    if not out:
        raise MeshFileError(
            f"mesh file {str(path)!r} has no physical groups: name the material regions "
            f"(2D, e.g. {list(EXPECTED_REGIONS[:2])}) and the boundaries "
            f"{list(EXPECTED_BOUNDARIES)} (1D) as gmsh physical groups"
        )
    return out


def read_mesh(
    path: str | Path,
    *,
    required_regions: tuple[str, ...] = (),
    required_boundaries: tuple[str, ...] = EXPECTED_BOUNDARIES,
    required_zones: tuple[str, ...] = (),
) -> TaggedMesh:
    """Read a gmsh ``.msh`` file with physical groups into a :class:`TaggedMesh`.

    Parameters
    ----------
    path
        The ``.msh`` file (gmsh 2.2 or 4.1, ASCII or binary).
    required_regions, required_boundaries, required_zones
        Group names that must exist and be non-empty.

    Raises
    ------
    MeshFileError
        Unreadable file, no triangles, no physical groups, missing required group
        (the message lists the groups found and expected), non-planar points, or
        triangles without a region.
    """
    import meshio

    if not isinstance(path, str | Path):
        raise MeshFileError(f"read_mesh needs a file path, got {type(path).__name__}")
    path = Path(path)
    if not path.is_file():
        what = "is not a file" if path.exists() else "does not exist"
        raise MeshFileError(f"mesh file {str(path)!r} {what}")
    if path.stat().st_size == 0:
        raise MeshFileError(f"mesh file {str(path)!r} is empty")
    # meshio guesses .msh as ansys first, prints what failed and exits: read gmsh files
    # with its gmsh reader (which raises), and keep any printing out of the terminal.
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured), contextlib.redirect_stderr(captured):
            if path.suffix.lower() == ".msh":
                m = meshio.gmsh.read(str(path))
            else:
                m = meshio.read(path)
    except (Exception, SystemExit) as exc:  # meshio raises many types, even SystemExit
        said = " ".join(captured.getvalue().split())
        detail = str(exc) if not isinstance(exc, SystemExit) and str(exc) else said
        raise MeshFileError(
            f"cannot read mesh file {str(path)!r} ({detail or type(exc).__name__}); is it a "
            "complete mesh file in a format meshio reads (gmsh .msh 2.2 or 4.1)?"
        ) from exc
    tri_blocks = [i for i, c in enumerate(m.cells) if c.type in _TRI]
    if not tri_blocks:
        raise MeshFileError(
            f"mesh file {str(path)!r} has no triangles (cell types: "
            f"{sorted({c.type for c in m.cells})})"
        )
    groups = _groups(m, path)
    dim_of = {name: (2 if m.cells[g[0][0]].type in _TRI else 1) for name, g in groups.items()}
    found2 = sorted(n for n, d in dim_of.items() if d == 2)
    found1 = sorted(n for n, d in dim_of.items() if d == 1)

    def missing_error(kind: str, names: list[str]) -> MeshFileError:
        return MeshFileError(
            f"mesh file {str(path)!r}: missing {kind} group(s) {names}; found 2D groups "
            f"{found2} and 1D groups {found1}; expected regions from "
            f"{list(EXPECTED_REGIONS)}, boundaries {list(EXPECTED_BOUNDARIES)} (optional "
            f"{list(OPTIONAL_BOUNDARIES)}), zones zone1..zone4"
        )

    for kind, req, found in (
        ("region", required_regions, found2),
        ("boundary", required_boundaries, found1),
        ("zone", required_zones, found2),
    ):
        miss = [r for r in req if r not in found]
        if miss:
            raise missing_error(kind, miss)

    pts = np.asarray(m.points, dtype=float)
    if pts.shape[1] == 3 and np.ptp(pts[:, 2]) > 1e-9 * max(np.ptp(pts[:, :2]), 1.0):
        raise MeshFileError(f"mesh file {str(path)!r} is not planar (z varies)")
    corners = {bi: np.asarray(m.cells[bi].data[:, :3], dtype=np.int64) for bi in tri_blocks}
    all_tri = np.concatenate([corners[bi] for bi in tri_blocks])
    n_pts = pts.shape[0]

    def keys(tri: np.ndarray) -> np.ndarray:
        s = np.sort(tri, axis=1)
        return (s[:, 0] * n_pts + s[:, 1]) * n_pts + s[:, 2]

    ukeys, first = np.unique(keys(all_tri), return_index=True)
    # Elements in order of first appearance in the file; rank maps sorted key -> element.
    order = np.argsort(first)
    rank = np.empty_like(order)
    rank[order] = np.arange(order.size)
    t_orig = all_tri[first[order]].T  # (3, n_el), original point numbering
    used = np.unique(t_orig)
    remap = np.full(n_pts, -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    p = pts[used, :2].T.copy()
    t = remap[t_orig]
    # Orientation is irrelevant (scikit-fem sorts t and uses |det J|).
    mesh = skfem.MeshTri(np.ascontiguousarray(p), np.ascontiguousarray(t))

    regions: dict[str, np.ndarray] = {}
    zones: dict[str, np.ndarray] = {}
    boundaries: dict[str, np.ndarray] = {}
    for name, parts in groups.items():
        if dim_of[name] == 2:
            tri = np.concatenate([corners[bi][idx] for bi, idx in parts])
            el = np.unique(rank[np.searchsorted(ukeys, keys(tri))])
            (zones if name.startswith("zone") else regions)[name] = el.astype(np.int64)
        else:
            seg = np.concatenate([np.asarray(m.cells[bi].data[idx, :2]) for bi, idx in parts])
            seg = remap[seg.T]
            if np.any(seg < 0):
                raise MeshFileError(f"boundary group {name!r} has nodes outside the triangles")
            try:
                boundaries[name] = facets_of_vertex_pairs(mesh, seg).astype(np.int64)
            except ValueError as exc:
                raise MeshFileError(f"boundary group {name!r}: {exc}") from exc
    if not regions:
        raise missing_error("region", ["<any material region>"])
    tm = TaggedMesh(mesh=mesh, regions=regions, boundaries=boundaries, zones=zones)
    try:
        tm.validate(
            required_regions=required_regions,
            required_boundaries=required_boundaries,
            required_zones=required_zones,
        )
    except ValueError as exc:
        raise MeshFileError(f"mesh file {str(path)!r}: {exc}") from exc
    return tm


def write_mesh(tmesh: TaggedMesh, path: str | Path) -> None:
    """Write a :class:`TaggedMesh` as a gmsh 2.2 ASCII ``.msh`` with physical groups.

    Regions and zones become 2D physical groups (zone elements are written once
    more per zone, as gmsh does for overlapping groups), boundaries 1D groups.
    :func:`read_mesh` reads the file back to the same tags (an empty zone has no elements
    to write and is not read back). ``path`` must end in ``.msh`` and its folder exist;
    otherwise MeshFileError.
    """
    import meshio

    if not isinstance(tmesh, TaggedMesh):
        raise MeshFileError(f"write_mesh needs a TaggedMesh, got {type(tmesh).__name__}")
    path = Path(path)
    if path.suffix.lower() != ".msh":
        raise MeshFileError(
            f"write_mesh writes gmsh .msh files: {str(path)!r} has another extension"
        )
    if not path.parent.is_dir():
        raise MeshFileError(f"write_mesh: the folder of {str(path)!r} does not exist")
    mesh = tmesh.mesh
    pts = np.column_stack([mesh.p.T, np.zeros(mesh.p.shape[1])])
    cells, phys, field_data = [], [], {}
    tag = 0
    for name, fac in tmesh.boundaries.items():
        tag += 1
        field_data[name] = np.array([tag, 1])
        cells.append(("line", mesh.facets[:, np.asarray(fac, dtype=np.int64)].T))
        phys.append(np.full(len(fac), tag))
    # One block for all elements in mesh order (region tag per element), so that
    # read_mesh restores the element numbering; then one extra block per zone.
    region_tag = np.zeros(tmesh.n_elements, dtype=np.int64)
    for name, el in tmesh.regions.items():
        tag += 1
        field_data[name] = np.array([tag, 2])
        region_tag[np.asarray(el, dtype=np.int64)] = tag
    cells.append(("triangle", mesh.t.T))
    phys.append(region_tag)
    for name, el in tmesh.zones.items():
        tag += 1
        field_data[name] = np.array([tag, 2])
        cells.append(("triangle", mesh.t[:, np.asarray(el, dtype=np.int64)].T))
        phys.append(np.full(len(el), tag))
    out = meshio.Mesh(
        pts,
        cells,
        cell_data={"gmsh:physical": phys, "gmsh:geometrical": [p.copy() for p in phys]},
        field_data=field_data,
    )
    try:
        meshio.write(path, out, file_format="gmsh22", binary=False)
    except OSError as exc:
        raise MeshFileError(f"write_mesh: cannot write {str(path)!r} ({exc.strerror})") from None
