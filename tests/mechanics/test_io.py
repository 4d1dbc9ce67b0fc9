"""read_mesh / write_mesh: gmsh physical groups to TaggedMesh and back."""

import numpy as np
import pytest

from mechanics import shapes
from mechanics.config import MechanicsConfig
from mechanics.errors import MeshFileError
from mechanics.io import read_mesh, write_mesh
from mechanics.solver import MechanicsSolver

gmsh = pytest.importorskip("gmsh")


def _gmsh_file(path, version, order=1, clockwise=False):
    """Two unit squares (bone | stem), zone1 overlapping stem, fixed left, load right.

    gmsh initialized as the project does (its library resets SIGPIPE to terminate the
    first time: a later test writing to a closed pipe would kill the test process).
    """
    from mechanics.femur import _initialize_gmsh

    _initialize_gmsh(gmsh)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.model.add("two")
        geo = gmsh.model.geo
        pts = [geo.addPoint(x, y, 0) for x, y in [(0, 0), (1, 0), (2, 0), (2, 1), (1, 1), (0, 1)]]
        lines = [geo.addLine(pts[i], pts[(i + 1) % 6]) for i in range(6)]
        mid = geo.addLine(pts[1], pts[4])
        s = -1 if clockwise else 1
        l1 = geo.addCurveLoop(
            [s * lines[0], s * mid, s * lines[4], s * lines[5]][:: 1 if s > 0 else -1]
        )
        l2 = geo.addCurveLoop(
            [s * lines[1], s * lines[2], s * lines[3], -s * mid][:: 1 if s > 0 else -1]
        )
        a, b = geo.addPlaneSurface([l1]), geo.addPlaneSurface([l2])
        geo.synchronize()
        gmsh.model.addPhysicalGroup(2, [a], name="bone")
        gmsh.model.addPhysicalGroup(2, [b], name="stem")
        gmsh.model.addPhysicalGroup(2, [b], name="zone1")
        gmsh.model.addPhysicalGroup(1, [lines[5]], name="fixed")
        gmsh.model.addPhysicalGroup(1, [lines[2]], name="load")
        gmsh.option.setNumber("Mesh.MeshSizeMax", 0.25)
        gmsh.model.mesh.generate(2)
        if order == 2:
            gmsh.model.mesh.setOrder(2)
        gmsh.option.setNumber("Mesh.MshFileVersion", version)
        gmsh.write(str(path))
    finally:
        gmsh.finalize()


@pytest.mark.parametrize(("version", "order"), [(4.1, 1), (2.2, 1), (4.1, 2)])
def test_read_gmsh_physical_groups(tmp_path, version, order):
    path = tmp_path / "two.msh"
    _gmsh_file(path, version, order)
    tm = read_mesh(path)
    assert set(tm.regions) == {"bone", "stem"}
    assert set(tm.zones) == {"zone1"}
    assert set(tm.boundaries) == {"fixed", "load"}
    np.testing.assert_array_equal(tm.zones["zone1"], tm.regions["stem"])
    assert np.all(np.abs(tm.element_areas()) > 0)
    assert tm.mesh.p.shape[1] == np.unique(tm.mesh.t).size  # no unused (P2 mid) nodes
    area = {k: np.abs(tm.element_areas())[v].sum() for k, v in tm.regions.items()}
    assert area["bone"] == pytest.approx(1.0) and area["stem"] == pytest.approx(1.0)
    mid = tm.mesh.p[:, tm.mesh.facets[:, tm.boundaries["load"]]].mean(axis=1)
    assert np.allclose(mid[0], 2.0)
    length = np.linalg.norm(
        np.diff(tm.mesh.p[:, tm.mesh.facets[:, tm.boundaries["fixed"]]], axis=1), axis=0
    ).sum()
    assert length == pytest.approx(1.0)
    s = MechanicsSolver(tm, MechanicsConfig(thickness=1.0))
    assert s.solve(None, 100.0, 0.0).newton.converged


def test_clockwise_surfaces_read(tmp_path):
    path = tmp_path / "cw.msh"
    _gmsh_file(path, 4.1, clockwise=True)
    tm = read_mesh(path)
    assert np.abs(tm.element_areas()).sum() == pytest.approx(2.0)


def test_missing_group_lists_found_and_expected(tmp_path):
    path = tmp_path / "two.msh"
    _gmsh_file(path, 4.1)
    with pytest.raises(
        MeshFileError,
        match=r"missing zone group\(s\) \['zone2'\]; found 2D groups \['bone', 'stem', 'zone1'\]",
    ):
        read_mesh(path, required_zones=("zone2",))
    with pytest.raises(MeshFileError, match="expected regions from"):
        read_mesh(path, required_regions=("cortical",))


def test_missing_empty_truncated_and_group_less_files_are_named(tmp_path, capfd):
    with pytest.raises(MeshFileError, match="does not exist"):
        read_mesh(tmp_path / "nope.msh")
    with pytest.raises(MeshFileError, match="is not a file"):
        read_mesh(tmp_path)
    bad = tmp_path / "bad.msh"
    bad.write_text("not a mesh")
    with pytest.raises(MeshFileError, match="cannot read"):
        read_mesh(bad)
    empty = tmp_path / "empty.msh"
    empty.write_bytes(b"")
    with pytest.raises(MeshFileError, match=r"empty\.msh' is empty"):
        read_mesh(empty)
    whole = tmp_path / "whole.msh"
    _gmsh_file(whole, 2.2)
    cut = tmp_path / "cut.msh"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size // 2])  # a truncated copy
    with pytest.raises(MeshFileError, match=r"cannot read mesh file .*cut\.msh.*complete mesh"):
        read_mesh(cut)
    import meshio

    plain = tmp_path / "plain.msh"  # triangles, no physical groups
    meshio.write_points_cells(plain, [[0, 0, 0], [1, 0, 0], [0, 1, 0]], [("triangle", [[0, 1, 2]])],
                              file_format="gmsh22")  # fmt: skip
    capfd.readouterr()
    with pytest.raises(MeshFileError, match=r"plain\.msh' has no physical groups: name the"):
        read_mesh(plain)
    out, err = capfd.readouterr()
    assert out == "" and err == ""  # meshio's own messages kept out of the terminal


def test_write_read_roundtrip(tmp_path):
    tm = shapes.rectangle(
        2.0,
        1.0,
        4,
        2,
        region="stem",
        regions={"bone": lambda c: c[0] < 1.0},
        zones={"zone1": lambda c: c[0] < 0.5},
    )
    path = tmp_path / "rt.msh"
    write_mesh(tm, path)
    back = read_mesh(path)
    assert np.allclose(back.mesh.p, tm.mesh.p)
    for a, b in (
        (tm.regions, back.regions),
        (tm.zones, back.zones),
        (tm.boundaries, back.boundaries),
    ):
        assert set(a) == set(b)
        for k in a:
            np.testing.assert_array_equal(np.sort(a[k]), np.sort(b[k]))


def test_write_mesh_and_read_mesh_name_a_bad_path_or_object(tmp_path):
    from mechanics import shapes
    from mechanics.errors import MeshFileError

    tm = shapes.rectangle(2.0, 1.0, 2, 1)
    with pytest.raises(MeshFileError, match="the folder of .* does not exist"):
        write_mesh(tm, tmp_path / "nodir" / "x.msh")
    with pytest.raises(MeshFileError, match="writes gmsh .msh files"):
        write_mesh(tm, tmp_path / "out.vtk")  # was: a gmsh file under a .vtk name
    with pytest.raises(MeshFileError, match="needs a TaggedMesh"):
        write_mesh("foo", tmp_path / "x.msh")
    with pytest.raises(MeshFileError, match="needs a file path"):
        read_mesh(None)
