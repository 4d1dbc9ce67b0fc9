"""The parametric femur: tags, areas, anatomy, zones, mesh quality, reproducibility."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mechanics import femur
from mechanics.geometry import (
    DATA_DIR,
    FemurParameters,
    GeometryConfig,
    load_geometry,
    shipped_mesh_path,
)
from mechanics.io import read_mesh
from mechanics.mesh import TaggedMesh

P = FemurParameters()
EXPECTED = {
    "hf": ({"cortical", "spongy"}, {"zone1", "zone3"}),
    "fp": ({"cortical", "spongy", "stem", "head"}, {"zone2", "zone4"}),
}


@pytest.fixture(scope="module", params=[(v, s) for s in ("coarse", "medium") for v in ("hf", "fp")])
def shipped(request):
    variant, size = request.param
    return variant, size, load_geometry(GeometryConfig(variant=variant, size=size))


@pytest.fixture(scope="module")
def coarse():
    return {v: load_geometry(GeometryConfig(variant=v, size="coarse")) for v in ("hf", "fp")}


def centroids(tm):
    return tm.mesh.p[:, tm.mesh.t].mean(axis=1)  # (2, n_el)


def areas(tm):
    return np.abs(tm.element_areas())


min_angles = femur.min_angles


def grid_area(polys_in, polys_out=(), disks=(), h=0.35):
    """Area of (union of polygons and disks) minus polygons_out, on a grid of spacing h."""
    from matplotlib.path import Path

    allp = np.vstack([*polys_in, *[np.array([[c[0] - r, c[1] - r], [c[0] + r, c[1] + r]])
                                   for c, r in disks]])  # fmt: skip
    x = np.arange(allp[:, 0].min() - 1, allp[:, 0].max() + 1, h)
    y = np.arange(allp[:, 1].min() - 1, allp[:, 1].max() + 1, h)
    X, Y = np.meshgrid(x, y)
    pts = np.column_stack([X.ravel(), Y.ravel()])
    inside = np.zeros(len(pts), bool)
    for poly in polys_in:
        inside |= Path(poly).contains_points(pts)
    for c, r in disks:
        inside |= (pts[:, 0] - c[0]) ** 2 + (pts[:, 1] - c[1]) ** 2 < r**2
    for poly in polys_out:
        inside &= ~Path(poly).contains_points(pts)
    return inside.sum() * h * h


def test_every_tag_is_present_and_non_empty(shipped):
    variant, _, tm = shipped
    regions, zones = EXPECTED[variant]
    assert set(tm.regions) == regions
    assert set(tm.zones) == zones
    assert set(tm.boundaries) == {"load", "fixed", "abductors"}
    for group in (tm.regions, tm.zones, tm.boundaries):
        for name, idx in group.items():
            assert len(idx) > 0, name
    tm.validate(required_boundaries=("load", "fixed"))


def test_mesh_quality_min_angle_and_no_inverted_element(shipped):
    variant, size, tm = shipped
    tm.validate()  # raises on degenerate or folded (inverted) elements
    assert min_angles(tm).min() > 15.0
    # no overlap or fold: the element areas add up to the area enclosed by the boundary
    p, f = tm.mesh.p, tm.mesh.facets[:, tm.mesh.boundary_facets()]
    signed = tm.element_areas()
    t = tm.mesh.t
    ccw = np.where(signed[None, :] >= 0, t, t[[0, 2, 1]])
    e = np.concatenate([ccw[[0, 1]], ccw[[1, 2]], ccw[[2, 0]]], axis=1)
    key = np.sort(e, axis=0)
    _, inv, cnt = np.unique(key[0] * p.shape[1] + key[1], return_inverse=True, return_counts=True)
    be = e[:, cnt[inv] == 1]
    shoelace = 0.5 * np.sum(p[0, be[0]] * p[1, be[1]] - p[0, be[1]] * p[1, be[0]])
    assert be.shape[1] == f.shape[1]
    assert shoelace == pytest.approx(areas(tm).sum(), rel=1e-9)


def test_total_and_region_areas_match_the_contours(coarse):
    c = femur.contours(P)
    lm = femur.landmarks(P)
    R = lm.head_radius
    outer = grid_area([c["outer"]], disks=[(lm.head_center, R)])
    inner = grid_area([c["inner"]], disks=[(lm.head_center, R - P.end_cortex)])
    hf = coarse["hf"]
    a = areas(hf)
    assert a.sum() == pytest.approx(outer, rel=5e-3)
    assert a[hf.regions["spongy"]].sum() == pytest.approx(inner, rel=8e-3)
    assert a[hf.regions["cortical"]].sum() == pytest.approx(outer - inner, rel=2e-2)
    fp = coarse["fp"]
    b = areas(fp)
    # implant head: a 40 mm disk; stem area from its outline
    assert b[fp.regions["head"]].sum() == pytest.approx(
        math.pi * (0.5 * P.implant_head_diameter) ** 2, rel=2e-3
    )
    y_top, y_tip = femur.stem_levels(P, lm)
    y = np.linspace(y_tip, y_top, 200001)
    body = np.trapezoid(2 * femur.stem_half_width(P, lm, y), y)
    assert body < b[fp.regions["stem"]].sum() < body + 45.0 * P.implant_neck_width
    # FP bone = HF bone minus the resected head and neck and the stem
    assert b[fp.regions["cortical"]].sum() + b[fp.regions["spongy"]].sum() < a.sum() - body


def test_anatomical_dimensions_follow_the_parameters(coarse):
    hf = coarse["hf"]
    p = hf.mesh.p
    assert p[1].min() == pytest.approx(0.0, abs=0.3)  # chords of the condyles
    assert p[1].max() == pytest.approx(P.length, abs=0.05)
    c = femur.contours(P)
    # mid-shaft width and minimum canal width (isthmus)
    ys = np.linspace(0.35 * P.length, 0.5 * P.length, 60)

    def width(xy, y):
        out = []
        for yy in y:
            near = xy[np.abs(xy[:, 1] - yy) < 1.0]
            out.append(near[:, 0].max() - near[:, 0].min())
        return np.array(out)

    assert width(c["outer"], ys).min() == pytest.approx(P.shaft_width, abs=0.6)
    assert width(c["inner"], ys).min() == pytest.approx(P.canal_width, abs=0.8)
    assert P.shaft_cortex == pytest.approx(7.5)
    # cortex thin at the ends: distal metaphysis and head
    t = femur.cortical_thickness(P, np.array([[-35.0, 30.0], [-42.0, 441.0], [13.0, 200.0]]))
    assert t[0] == pytest.approx(P.end_cortex)
    assert t[1] == pytest.approx(P.end_cortex, rel=0.05)
    assert t[2] == pytest.approx(P.shaft_cortex)
    lm = femur.landmarks(P)
    angle = math.degrees(math.acos(np.dot(lm.neck_dir, [0.0, -1.0])))
    assert angle == pytest.approx(P.neck_shaft_angle)
    assert -lm.head_center[0] == pytest.approx(P.femoral_offset)
    # condyles: bicondylar width
    dist = p[:, p[1] < 60]
    assert np.ptp(dist[0]) == pytest.approx(P.condylar_width, rel=0.03)


@pytest.mark.parametrize("variant", ["hf", "fp"])
def test_load_arc_is_on_top_of_the_head_and_fixed_at_the_distal_end(coarse, variant):
    tm = coarse[variant]
    lm = femur.landmarks(P)
    f = tm.mesh.facets[:, tm.boundaries["load"]]
    mid = tm.mesh.p[:, f].mean(axis=1)
    d = tm.mesh.p[:, f.ravel()] - lm.head_center[:, None]
    r = 0.5 * (P.head_diameter if variant == "hf" else P.implant_head_diameter)
    assert np.allclose(np.hypot(*d), r, atol=1e-6)
    ang = np.degrees(np.arctan2(mid[1] - lm.head_center[1], mid[0] - lm.head_center[0]))
    assert np.all(np.abs(ang - 90.0) < P.load_half_angle)
    span = np.degrees(np.arctan2(d[1], d[0]))
    assert span.min() == pytest.approx(90 - P.load_half_angle, abs=1e-6)
    assert span.max() == pytest.approx(90 + P.load_half_angle, abs=1e-6)
    fx = tm.mesh.p[:, tm.mesh.facets[:, tm.boundaries["fixed"]]]
    assert fx[1].max() < 16.0
    assert np.ptp(fx[0]) > 0.85 * P.condylar_width
    bnd = set(tm.mesh.boundary_facets().tolist())
    assert set(tm.boundaries["load"].tolist()) <= bnd
    assert set(tm.boundaries["fixed"].tolist()) <= bnd


def test_each_zone_lies_inside_its_material_at_its_anatomical_place(coarse):
    zbox = femur._zone_boxes(P, femur.landmarks(P))
    for variant, (z12, z34) in femur.ZONES.items():
        tm = coarse[variant]
        cort = set(tm.regions["cortical"].tolist())
        c = centroids(tm)
        for z, box in ((z12, zbox["z12"]), (z34, zbox["z34"])):
            el = tm.zones[z]
            assert set(el.tolist()) <= cort, z
            x0, y0, x1, y1 = box
            assert np.all((c[0, el] > x0) & (c[0, el] < x1) & (c[1, el] > y0) & (c[1, el] < y1))
            assert np.all(c[0, el] < 0.0)  # medial
    # zone 1 (HF) and zone 2 (FP), zone 3 (HF) and zone 4 (FP): the same place
    hf, fp = coarse["hf"], coarse["fp"]
    for zh, zf in (("zone1", "zone2"), ("zone3", "zone4")):
        ah, af = areas(hf)[hf.zones[zh]], areas(fp)[fp.zones[zf]]
        assert ah.sum() == pytest.approx(af.sum(), rel=0.01)
        ch = (centroids(hf)[:, hf.zones[zh]] * ah).sum(axis=1) / ah.sum()
        cf = (centroids(fp)[:, fp.zones[zf]] * af).sum(axis=1) / af.sum()
        assert np.allclose(ch, cf, atol=0.3)
    # zone 1 sits in the diaphysis below the stem tip, zone 4 below the osteotomy
    _, y_tip = femur.stem_levels(P, femur.landmarks(P))
    assert centroids(fp)[1, fp.zones["zone2"]].max() < y_tip
    stem = fp.regions["stem"]
    assert centroids(fp)[1, fp.zones["zone4"]].min() > 0.8 * P.length
    assert np.min(np.abs(centroids(fp)[0, stem])) < 8.0


def test_hf_and_fp_have_the_same_distal_mesh(coarse):
    ys = femur.SPLIT_LEVEL * P.length
    out = []
    for v in ("hf", "fp"):
        tm = coarse[v]
        p, t = tm.mesh.p, tm.mesh.t
        sel = np.all(p[1, t] <= ys + 1e-9, axis=0)
        tri = np.round(p[:, t[:, sel]], 6).transpose(2, 1, 0).reshape(-1, 6)
        tri = tri.reshape(-1, 3, 2)
        tri = tri[np.arange(len(tri))[:, None], np.lexsort(tri.transpose(2, 0, 1)[::-1])]
        tri = tri.reshape(-1, 6)
        out.append(tri[np.lexsort(tri.T[::-1])])
        regs = {k: int(np.sum(sel[idx])) for k, idx in tm.regions.items()}
        out.append(regs.get("cortical"))
    assert out[0].shape == out[2].shape and out[0].shape[0] > 300
    assert np.allclose(out[0], out[2], atol=1e-6)
    assert out[1] == out[3]


def test_shipped_meshes_match_the_manifest_and_regeneration():
    """A regenerated mesh agrees with the shipped one in what the geometry fixes.

    gmsh's floating point differs between CPUs (the same gmsh regenerates the coarse HF
    mesh with 4040 triangles on one x86-64 machine, 4036 on another), so the check is
    tags, counts, areas, boundary lengths and quality within tolerances, not bit equality.
    """
    gmsh = pytest.importorskip("gmsh")
    manifest = json.loads((DATA_DIR / "meshes.json").read_text())
    for v in ("hf", "fp"):
        name = f"femur_{v}_coarse"
        shipped = read_mesh(shipped_mesh_path(v, "coarse"))
        # the shipped file is what the manifest describes (read, not regenerated: exact)
        assert femur.mesh_checksum(shipped) == manifest["meshes"][name]["sha256"]
        assert shipped.n_elements == manifest["meshes"][name]["triangles"]
        if gmsh.__version__ != manifest["gmsh"]:
            pytest.skip(f"shipped with gmsh {manifest['gmsh']}, have {gmsh.__version__}")
        regen = femur.build_femur(v, "coarse")
        assert femur.mesh_differences(shipped, regen) == [], name


def test_mesh_differences_finds_what_rounding_cannot_explain(coarse):
    hf, fp = coarse["hf"], coarse["fp"]
    assert femur.mesh_differences(hf, hf) == []
    medium = load_geometry(GeometryConfig(variant="hf", size="medium"))
    assert any(d.startswith("triangles") for d in femur.mesh_differences(hf, medium))
    assert any(d.startswith("regions") for d in femur.mesh_differences(hf, fp))
    # a mesh 0.1 % larger: areas and boundary lengths are off, counts are not
    big = TaggedMesh(mesh=type(hf.mesh)(hf.mesh.p * 1.001, hf.mesh.t), regions=hf.regions,
                     boundaries=hf.boundaries, zones=hf.zones)  # fmt: skip
    diff = femur.mesh_differences(hf, big)
    assert any(d.startswith("total area") for d in diff)
    assert any(d.startswith("boundary 'load' length") for d in diff)
    assert not any("triangles" in d or d.startswith("vertices") for d in diff)
    # a few triangles moved from one region to the other: within the count tolerance,
    # but the region areas show it
    sp = hf.regions["spongy"]
    moved = TaggedMesh(mesh=hf.mesh, boundaries=hf.boundaries, zones=hf.zones, regions={
        "spongy": sp[3:], "cortical": np.union1d(hf.regions["cortical"], sp[:3])})  # fmt: skip
    diff = femur.mesh_differences(hf, moved)
    assert any(d.startswith("region 'cortical' area") for d in diff), diff
    assert not any("triangles" in d for d in diff)
    no_zone = TaggedMesh(mesh=hf.mesh, regions=hf.regions, boundaries=hf.boundaries,
                         zones={**hf.zones, "zone1": np.array([], np.int64)})  # fmt: skip
    assert "zone 'zone1' is empty" in femur.mesh_differences(hf, no_zone)


def test_paper_size_reaches_the_dof_count():
    pytest.importorskip("gmsh")
    dofs, n_el = {}, {}
    for v in ("hf", "fp"):
        tm = femur.build_femur(v, "paper")
        n_el[v] = tm.n_elements
        dofs[v] = 2 * (tm.mesh.p.shape[1] + tm.mesh.facets.shape[1])  # P2 vector DOF
    assert min(n_el.values()) >= 28000
    assert dofs["hf"] + dofs["fp"] >= 118914
    assert min(dofs.values()) >= 118914  # even each femur alone


@pytest.mark.slow
def test_paper4x_has_four_times_the_paper_dof():
    pytest.importorskip("gmsh")
    for v in ("hf", "fp"):
        dofs = []
        for size in ("paper", "paper4x"):
            tm = femur.build_femur(v, size)
            dofs.append(2 * (tm.mesh.p.shape[1] + tm.mesh.facets.shape[1]))
        assert 3.5 < dofs[1] / dofs[0] < 4.5, (v, dofs)
        tm.validate(required_boundaries=("load", "fixed"))
        assert min_angles(tm).min() > 15.0


@pytest.mark.slow
@pytest.mark.parametrize("variant", ["hf", "fp"])
def test_paper_size_mesh_quality(variant):
    pytest.importorskip("gmsh")
    tm = femur.build_femur(variant, "paper")
    tm.validate(required_boundaries=("load", "fixed"))
    assert min_angles(tm).min() > 15.0


def test_custom_parameters_change_the_geometry():
    pytest.importorskip("gmsh")
    p = FemurParameters(length=400.0, neck_shaft_angle=125.0, head_diameter=46.0,
                        implant_head_diameter=46.0)  # fmt: skip
    tm = load_geometry(GeometryConfig(variant="fp", size="coarse", femur=p))
    assert tm.mesh.p[1].max() == pytest.approx(400.0, abs=0.05)
    a = areas(tm)[tm.regions["head"]].sum()
    assert a == pytest.approx(math.pi * 23.0**2, rel=3e-3)
    assert set(tm.zones) == {"zone2", "zone4"}


def test_meshing_leaves_sigpipe_ignored_so_a_closed_pipe_is_an_error_not_a_kill():
    """The gmsh library resets SIGPIPE to terminate when first initialized. A study's
    parent that had meshed then died silently (exit status 141) when it told a worker that
    had already exited to stop. In a fresh process: mesh a femur (from a thread too, as the
    read-out does), then write to a pipe without a reader: BrokenPipeError, as Python
    promises, and the process goes on."""
    import subprocess
    import sys

    code = """
import os, threading
from mechanics.femur import build_femur

def ignored():
    for line in open("/proc/self/status"):
        if line.startswith("SigIgn"):
            return bool(int(line.split()[1], 16) & (1 << 12))

assert ignored()
t = threading.Thread(target=build_femur, args=("fp", "coarse"))
t.start()
t.join()
assert ignored(), "SIGPIPE no longer ignored after meshing"
r, w = os.pipe()
os.close(r)
try:
    os.write(w, b"x")
except BrokenPipeError:
    print("alive")
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, (out.returncode, out.stderr[-2000:])
    assert out.stdout.strip() == "alive"


def test_meshing_that_does_not_finish_is_stopped_with_an_error_naming_the_parameters(
    monkeypatch,
):
    """gmsh runs in a child process with a time limit: for some valid parameter sets
    (end_cortex 5, neck_width 12.6, head_diameter 25) its mesher never returns and
    ignores Ctrl-C. A limit too short for any mesh shows the stop here, in a second."""
    from mechanics.errors import GeometryError

    pytest.importorskip("gmsh")
    monkeypatch.setenv("BONE_COSIM_MESH_TIMEOUT", "0.05")
    p = FemurParameters(end_cortex=3.0)
    with pytest.raises(GeometryError, match=r"did not finish meshing the femur \(hf, coarse\)"):
        femur.build_femur("hf", "coarse", p)
    with pytest.raises(GeometryError, match=r"changed from the defaults: \{'end_cortex': 3.0\}"):
        femur.build_femur("hf", "coarse", p)
    monkeypatch.setenv("BONE_COSIM_MESH_TIMEOUT", "soon")
    with pytest.raises(GeometryError, match="BONE_COSIM_MESH_TIMEOUT='soon' must be a positive"):
        femur.build_femur("hf", "coarse", p)
    monkeypatch.delenv("BONE_COSIM_MESH_TIMEOUT")
    assert femur.mesh_timeout("coarse") == femur.MESH_TIMEOUT_S["coarse"]


def test_a_femur_whose_parameters_leave_a_zone_without_bone_is_refused():
    """A wide, short neck at 150 degrees moves the calcar zone out of the bone; the mesh
    used to come out without zone3 (and the run wrote a zones.csv without it)."""
    from mechanics.errors import GeometryError

    pytest.importorskip("gmsh")
    p = FemurParameters(head_diameter=60.0, neck_width=56.0, femoral_offset=25.0,
                        neck_shaft_angle=150.0, implant_head_diameter=60.0)  # fmt: skip
    with pytest.raises(GeometryError, match="the femur \\(hf\\) has no bone in zone3"):
        load_geometry(GeometryConfig(variant="hf", size="coarse", femur=p))
