"""TaggedMesh helpers and the coupling node set."""

import numpy as np
import pytest
from mech_helpers import mixed_mesh, mixed_solver

from mechanics.errors import MeshError
from mechanics.mesh import facets_of_vertex_pairs


def test_relabel_merges_regions():
    tm = mixed_mesh()
    merged = tm.relabel({"cortical": "bone", "spongy": "bone"})
    assert set(merged.regions) == {"bone", "stem"}
    np.testing.assert_array_equal(
        merged.regions["bone"], np.union1d(tm.regions["cortical"], tm.regions["spongy"])
    )
    assert merged.zones.keys() == tm.zones.keys() and merged.mesh is tm.mesh
    merged.validate()


def test_coupling_nodes_are_sorted_vertices_of_bone_elements():
    s = mixed_solver()
    bone_vertices = np.unique(s.mesh.t[:, s.bone_elements])
    np.testing.assert_array_equal(s.coupling_nodes, bone_vertices)
    stem = s.tmesh.regions["stem"]
    stem_only = np.setdiff1d(np.unique(s.mesh.t[:, stem]), bone_vertices)
    assert stem_only.size > 0 and not np.isin(stem_only, s.coupling_nodes).any()
    assert s.n_coupling == s.coupling_nodes.size


def test_facets_of_vertex_pairs():
    tm = mixed_mesh()
    fac = tm.boundaries["left"]
    pairs = tm.mesh.facets[::-1, fac]  # reversed order is fine
    np.testing.assert_array_equal(facets_of_vertex_pairs(tm.mesh, pairs), np.sort(fac))
    with pytest.raises(MeshError, match="not edges of the mesh"):
        facets_of_vertex_pairs(tm.mesh, np.array([[0], [int(tm.mesh.p.shape[1]) - 1]]))


def test_region_index_out_of_range():
    tm = mixed_mesh()
    bad = type(tm)(mesh=tm.mesh, regions={**tm.regions, "stem": np.array([10**6])})
    with pytest.raises(MeshError, match="region 'stem' has indices outside"):
        bad.validate()
