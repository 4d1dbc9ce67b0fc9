"""Geometry configuration: anatomical parameters of the femur and the implant, and loading.

:class:`FemurParameters` (:mod:`mechanics.anatomy`) holds the anatomical and implant
dimensions (mm, degrees), :class:`GeometryConfig` selects the variant (``hf`` healthy
femur, ``fp`` femur with prosthesis), the mesh size, the homogeneous relabelling and an
optional user mesh, and :func:`load_geometry` turns a configuration into a
:class:`mechanics.mesh.TaggedMesh` (shipped mesh when one matches, otherwise gmsh,
imported lazily).

Frame: 2D mid-frontal slice of a **left femur seen from the front**; x is the
medio-lateral axis (medial = -x, the head points to -x), y the proximo-distal axis
(the lowest point of the condyles at y = 0, the top of the head at y = ``length``);
the anatomical shaft axis is x = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from .anatomy import FemurParameters
from .config import check_field_types
from .errors import GeometryError
from .mesh import TaggedMesh

__all__ = [
    "DATA_DIR",
    "SHIPPED_SIZES",
    "SIZES",
    "VARIANTS",
    "FemurParameters",
    "GeometryConfig",
    "GeometryError",
    "TaggedMesh",
    "homogenize",
    "load_geometry",
    "shipped_mesh_path",
]

#: Directory of the shipped meshes.
DATA_DIR = Path(__file__).resolve().parent / "data"
VARIANTS = ("hf", "fp")
SIZES = ("coarse", "medium", "paper", "paper4x")
#: Sizes shipped inside the package (``paper`` and ``paper4x`` are generated on demand).
SHIPPED_SIZES = ("coarse", "medium")


@dataclass(frozen=True, kw_only=True)
class GeometryConfig:
    """Which femur mesh to use.

    Parameters
    ----------
    variant
        ``"hf"`` healthy femur (cortical, spongy; zones 1 and 3) or ``"fp"`` femur with
        prosthesis (cortical, spongy, stem, head; zones 2 and 4).
    size
        ``"coarse"`` (h = 5 mm: about 4k triangles HF, 5.6k FP), ``"medium"`` (h = 3 mm:
        10.7k / 14.3k) or ``"paper"`` (h = 1.75 mm: 30.6k / 40.4k triangles, 124k / 164k
        P2 displacement DOF, each above the paper's 27712 elements and 118914 DOF) or
        ``"paper4x"`` (h = 0.875 mm: 120k / 158k triangles, 483k / 638k displacement DOF,
        3.9 times the paper size; for scaling studies).
    homogeneous
        Relabel ``cortical`` and ``spongy`` as one region ``bone`` (growth example);
        same mesh, same zones.
    mesh_file
        A user mesh (any format meshio reads, physical groups named as in
        :mod:`mechanics.mesh`); overrides ``variant``/``size``/``femur``.
    femur
        Anatomical parameters; a shipped mesh is used only with the defaults.
    """

    variant: Literal["hf", "fp"] = "hf"
    size: Literal["coarse", "medium", "paper", "paper4x"] = "coarse"
    homogeneous: bool = False
    mesh_file: str | None = None
    femur: FemurParameters = field(default_factory=FemurParameters)

    def __post_init__(self) -> None:
        check_field_types(self, GeometryError)
        if self.variant not in VARIANTS:
            raise GeometryError(
                f"GeometryConfig.variant must be one of {VARIANTS}, got {self.variant!r}"
            )
        if self.size not in SIZES:
            raise GeometryError(f"GeometryConfig.size must be one of {SIZES}, got {self.size!r}")
        if not isinstance(self.homogeneous, bool):
            raise GeometryError(
                f"GeometryConfig.homogeneous must be a bool, got {self.homogeneous!r}"
            )
        if self.mesh_file is not None and not isinstance(self.mesh_file, str | Path):
            raise GeometryError(
                f"GeometryConfig.mesh_file must be a path or None, got {self.mesh_file!r}"
            )
        if not isinstance(self.femur, FemurParameters):
            raise GeometryError("GeometryConfig.femur must be a FemurParameters")


def shipped_mesh_path(variant: str, size: str) -> Path:
    """Path of the shipped mesh file for ``variant`` and ``size`` (may not exist)."""
    return DATA_DIR / f"femur_{variant}_{size}.msh"


def homogenize(tmesh: TaggedMesh) -> TaggedMesh:
    """Relabel ``cortical`` and ``spongy`` as one region ``bone`` (same mesh and zones)."""
    return tmesh.relabel({"cortical": "bone", "spongy": "bone"})


def load_geometry(cfg: GeometryConfig) -> TaggedMesh:
    """Return the tagged femur mesh described by ``cfg``.

    Uses, in order: ``cfg.mesh_file`` (read by :func:`mechanics.io.read_mesh`, which
    lists the groups found and expected when a tag is missing); the shipped mesh
    ``mechanics/data/femur_<variant>_<size>.msh`` when ``cfg.femur`` has the default
    values; otherwise generates it with gmsh (imported lazily; needs the system
    libraries libGLU, libGL, libX11). ``cfg.homogeneous`` relabels cortical + spongy
    as ``bone``.
    """
    from .io import read_mesh

    if cfg.mesh_file is not None:
        tmesh = read_mesh(cfg.mesh_file, required_boundaries=("load", "fixed"))
    else:
        path = shipped_mesh_path(cfg.variant, cfg.size)
        if cfg.femur == FemurParameters() and path.exists():
            tmesh = read_mesh(path, required_boundaries=("load", "fixed"))
        else:
            from . import femur

            tmesh = femur.build_femur(cfg.variant, cfg.size, cfg.femur)
    return homogenize(tmesh) if cfg.homogeneous else tmesh
