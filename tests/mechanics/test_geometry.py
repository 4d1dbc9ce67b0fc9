"""GeometryConfig, load_geometry (shipped, generated, user mesh, homogeneous), CLI command."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from mechanics.errors import MechanicsError, MeshFileError
from mechanics.geometry import (
    FemurParameters,
    GeometryConfig,
    GeometryError,
    load_geometry,
    shipped_mesh_path,
)


@pytest.mark.parametrize("variant", ["hf", "fp"])
@pytest.mark.parametrize("size", ["coarse", "medium"])
def test_default_meshes_are_shipped(variant, size):
    assert shipped_mesh_path(variant, size).is_file()


@pytest.mark.parametrize("variant", ["hf", "fp"])
def test_homogeneous_relabels_cortical_and_spongy_as_bone_on_the_same_mesh(variant):
    het = load_geometry(GeometryConfig(variant=variant))
    hom = load_geometry(GeometryConfig(variant=variant, homogeneous=True))
    assert np.array_equal(het.mesh.t, hom.mesh.t)
    assert np.array_equal(het.mesh.p, hom.mesh.p)
    assert "cortical" not in hom.regions and "spongy" not in hom.regions
    bone = np.union1d(het.regions["cortical"], het.regions["spongy"])
    assert np.array_equal(hom.regions["bone"], bone)
    assert set(hom.regions) == {"bone"} | ({"stem", "head"} if variant == "fp" else set())
    for z in het.zones:
        assert np.array_equal(het.zones[z], hom.zones[z])
    for b in het.boundaries:
        assert np.array_equal(het.boundaries[b], hom.boundaries[b])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"variant": "xx"}, "variant"),
        ({"size": "huge"}, "size"),
        ({"homogeneous": "yes"}, "homogeneous"),
        ({"femur": 3}, "femur"),
    ],
)
def test_geometry_config_rejects_bad_values(kwargs, match):
    with pytest.raises(GeometryError, match=match):
        GeometryConfig(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"length": -1.0}, "length"),
        ({"neck_shaft_angle": 170.0}, "neck_shaft_angle"),
        ({"canal_width": 25.0}, "canal_width"),
        ({"stem_tip_diameter": 20.0}, "stem_tip_diameter"),
        ({"osteotomy_distance": 5.0}, "osteotomy_distance"),
    ],
)
def test_femur_parameters_reject_bad_values(kwargs, match):
    with pytest.raises(GeometryError, match=match):
        FemurParameters(**kwargs)
    assert issubclass(GeometryError, MechanicsError) and issubclass(GeometryError, ValueError)


def test_user_mesh_file_roundtrip_and_missing_groups(tmp_path):
    from mechanics.io import write_mesh

    tm = load_geometry(GeometryConfig(variant="fp"))
    path = tmp_path / "mine.msh"
    write_mesh(tm, path)
    back = load_geometry(GeometryConfig(mesh_file=str(path)))
    assert back.n_elements == tm.n_elements
    assert set(back.regions) == set(tm.regions) and set(back.zones) == set(tm.zones)
    # a mesh without the fixed boundary: the error lists what was found and expected
    from dataclasses import replace

    bad = tmp_path / "bad.msh"
    write_mesh(replace(tm, boundaries={"load": tm.boundaries["load"]}), bad)
    with pytest.raises(MeshFileError, match="fixed"):
        load_geometry(GeometryConfig(mesh_file=str(bad)))


def test_geometry_command_writes_mesh_and_png(tmp_path):
    pytest.importorskip("gmsh")
    from orchestrator.commands import geometry as cmd

    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    args = parser.parse_args(["--variant", "fp", "--size", "coarse", "--out", str(tmp_path)])
    assert cmd.run(args) == 0
    msh = tmp_path / "femur_fp_coarse.msh"
    png = tmp_path / "femur_fp_coarse.png"
    assert msh.is_file() and png.is_file() and png.stat().st_size > 10000
    tm = load_geometry(GeometryConfig(mesh_file=str(msh)))
    assert set(tm.regions) == {"cortical", "spongy", "stem", "head"}
