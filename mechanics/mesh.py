"""A triangle mesh with material regions, boundary tags and zones of interest.

Naming convention (shared by generated femur meshes and user meshes):

- material regions: ``cortical``, ``spongy``, ``bone`` (homogeneous bone),
  ``stem`` (Ti6Al4V), ``head`` (316L); a region name maps to a material in
  :class:`mechanics.config.MechanicsConfig`;
- boundaries: ``load`` (loaded arc of the head), ``fixed`` (distal end, u = 0);
- zones of interest: ``zone1`` ... ``zone4`` (MODEL.md), sets of elements.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import skfem

#: Region names that are bone (carry density); others are implants.
BONE_REGIONS = ("cortical", "spongy", "bone")
IMPLANT_REGIONS = ("stem", "head")


@dataclass(frozen=True, kw_only=True, eq=False)
class TaggedMesh:
    """A linear-geometry triangle mesh (displacement is P2 on it) and its tags.

    Attributes
    ----------
    mesh
        scikit-fem triangle mesh, coordinates in mm, ``mesh.p`` of shape (2, n_vertices),
        ``mesh.t`` of shape (3, n_elements).
    regions
        material region name -> sorted element indices (int64). Every element
        belongs to exactly one region.
    boundaries
        boundary name -> sorted facet indices into ``mesh.facets``.
    zones
        zone name -> sorted element indices (a zone lies inside one region).
    """

    mesh: skfem.MeshTri
    regions: dict[str, np.ndarray]
    boundaries: dict[str, np.ndarray] = field(default_factory=dict)
    zones: dict[str, np.ndarray] = field(default_factory=dict)
