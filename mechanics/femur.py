"""Parametric 2D femur (mid-frontal slice) meshed with gmsh's OpenCASCADE kernel.

Two variants share the same bone geometry:

- ``hf`` healthy femur: ``cortical`` (periosteal contour minus the endosteal contour;
  walls of ``FemurParameters.shaft_cortex`` = 7.5 mm at the isthmus, thin shells of
  ``end_cortex`` at the head, trochanters and condyles) and ``spongy`` (epiphyses,
  metaphyses and the medullary canal, one connected region). Zones ``zone1`` (medial
  cortical diaphysis) and ``zone3`` (inferior neck / calcar cortex just below the
  osteotomy level).
- ``fp`` femur with prosthesis: the same femur after a neck osteotomy (perpendicular to
  the neck axis at ``osteotomy_distance`` from the head centre), a Ti6Al4V ``stem``
  (stem body along the shaft axis, 150 mm x 15 mm with a tapered tip, plus the
  prosthesis neck along the neck axis) and a 316L ``head`` (40 mm) centred on the
  anatomical head centre. All parts are fragmented together (bonded, shared nodes).
  Zones ``zone2`` (= zone1's place) and ``zone4`` (= zone3's place).

Boundaries (1D physical groups): ``load``, the arc of +-``load_half_angle`` around
the superior point of the natural (HF) or prosthetic (FP) head; ``fixed``, the distal
articular contour of both condyles (with the intercondylar notch); ``abductors``, the
superolateral contour of the greater trochanter where gluteus medius and minimus insert
(:func:`abductor_arc`), which carries the abductor traction of the daily load sets.

Frame and parameters: :mod:`mechanics.geometry`. gmsh is imported lazily inside the
functions that need it (the PyPI wheel loads libGLU, libGL and libX11 at import).

The bone contour is a closed periodic cubic spline through anatomical landmarks
(:func:`landmarks`); the endosteal contour is its inward offset by a cortical
thickness that depends on the level (:func:`cortical_thickness`). Both are handed to
gmsh as interpolating B-splines through sampled points.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .anatomy import FemurParameters
from .errors import GeometryError
from .mesh import TaggedMesh

#: Target element size h (mm) in the shaft, per mesh size; refined near the head, the
#: neck, the osteotomy and the bone-implant interface by a size field.
SIZE_H = {"coarse": 5.0, "medium": 3.0, "paper": 1.75, "paper4x": 0.875}

REGION_NAMES = ("cortical", "spongy", "stem", "head")
BOUNDARY_NAMES = ("load", "fixed", "abductors")
#: The abductor insertion: the periosteal contour of the greater trochanter above
#: ``top + ABDUCTOR_LEVEL`` (mm below the head top: ``length - 442 + level``) and lateral of
#: ``ABDUCTOR_X * shaft_width / 26`` (the trochanter's lateral face and its tip).
ABDUCTOR_LEVEL = 398.0
ABDUCTOR_X = 16.0
ZONES = {"hf": ("zone1", "zone3"), "fp": ("zone2", "zone4")}
#: Level (fraction of the length) of the line that splits the distal femur off, so that
#: HF and FP have the same distal mesh.
SPLIT_LEVEL = 0.30


# --------------------------------------------------------------------------- contours


@dataclass(frozen=True, kw_only=True)
class Landmarks:
    """Derived points of the femur (mm), all in the frame of :mod:`mechanics.geometry`.

    Attributes
    ----------
    head_center, head_radius
        Centre and radius of the femoral head.
    neck_dir
        Unit vector along the neck axis, from the shaft axis towards the head.
    sup_dir
        Unit vector normal to the neck axis, pointing superiorly.
    neck_base
        Intersection of the neck axis with the shaft axis (x = 0).
    outline
        (n, 2) landmark points of the periosteal contour, counter-clockwise.
    distal
        (i0, i1): the landmarks i0..i1 (inclusive) form the distal ``fixed`` contour.
    """

    head_center: np.ndarray
    head_radius: float
    neck_dir: np.ndarray
    sup_dir: np.ndarray
    neck_base: np.ndarray
    outline: np.ndarray
    distal: tuple[int, int]


def landmarks(p: FemurParameters) -> Landmarks:
    """Landmarks of the periosteal contour for the parameters ``p``.

    The template is drawn for the default femur (length 442 mm, shaft 26 mm, condyles
    80 mm); levels below the proximal femur scale with ``length``, widths of the shaft
    with ``shaft_width`` and of the distal femur with ``condylar_width``; the proximal
    femur is placed from the head centre, the offset and the neck-shaft angle.
    """
    L = p.length
    R = 0.5 * p.head_diameter
    a = math.radians(p.neck_shaft_angle)
    # neck axis: from the neck base on the shaft axis towards the head, at the
    # neck-shaft angle from the distal shaft direction (0, -1), towards medial (-x)
    e_n = np.array([-math.sin(a), -math.cos(a)])
    e_s = np.array([-e_n[1], e_n[0]]) * (-1.0)  # superior normal
    if e_s[1] < 0:
        e_s = -e_s
    C = np.array([-p.femoral_offset, L - R])
    d_base = p.femoral_offset / math.sin(a)
    base = C - d_base * e_n
    w = 0.5 * p.neck_width
    sy = L / 442.0  # level scale of the shaft and distal femur
    sx = p.shaft_width / 26.0
    sc = p.condylar_width / 80.0
    top = L - 442.0  # proximal landmarks keep their distance to the top

    def neck(s: float, side: float, ww: float = w) -> tuple[float, float]:
        q = C - s * e_n + side * ww * e_s
        return (float(q[0]), float(q[1]))

    dist = [  # distal femur: condyles, notch (template for an 80 mm wide femur)
        (-37.0 * sc, 14.0 * sy),
        (-31.0 * sc, 4.0 * sy),
        (-21.0 * sc, 0.0),
        (-11.0 * sc, 4.0 * sy),
        (-5.0 * sc, 12.0 * sy),
        (0.0, 14.5 * sy),
        (5.0 * sc, 12.0 * sy),
        (11.0 * sc, 4.5 * sy),
        (21.0 * sc, 1.0 * sy),
        (31.0 * sc, 5.0 * sy),
        (37.0 * sc, 15.0 * sy),
    ]
    lateral = [  # lateral epicondyle, metaphysis, shaft, greater trochanter
        (40.0 * sc, 32.0 * sy),
        (38.5 * sc, 50.0 * sy),
        (32.0 * sc, 72.0 * sy),
        (22.0 * sc * 0.5 + 11.0 * sx, 100.0 * sy),
        (16.0 * sx, 130.0 * sy),
        (13.6 * sx, 165.0 * sy),
        (13.0 * sx, 210.0 * sy),
        (13.6 * sx, 255.0 * sy),
        (14.7 * sx, 290.0 * sy),
        (16.6 * sx, 320.0 * sy),
        (19.5 * sx, top + 348.0),
        (24.0 * sx, top + 372.0),
        (27.5 * sx, top + 395.0),
        (27.0 * sx, top + 412.0),
        (22.0 * sx, top + 422.5),
        (15.0 * sx, top + 423.0),
        (8.0 * sx, top + 416.0),
        (2.0 * sx, top + 409.0),
    ]
    head_side = [  # superior neck, the neck end inside the head, inferior neck
        neck(34.0, +1.0),
        neck(24.0, +1.0),
        neck(14.0, +1.0),
        neck(2.0, +1.0, 0.45 * R),
        neck(-3.0, 0.0),
        neck(2.0, -1.0, 0.45 * R),
        neck(14.0, -1.0),
        neck(26.0, -1.0),
    ]
    # inferior neck -> calcar -> lesser trochanter -> medial shaft
    ci = np.array(neck(p.osteotomy_distance, -1.0))
    medial = [
        (float(ci[0]) + 3.0, float(ci[1]) - 4.0),
        (float(ci[0]) + 4.5, float(ci[1]) - 12.0),
        (-22.0 * sx, top + 366.5),
        (-26.0 * sx, top + 360.0),
        (-22.5 * sx, top + 352.0),
        (-17.0 * sx, top + 337.0),
        (-15.2 * sx, 300.0 * sy),
        (-13.9 * sx, 255.0 * sy),
        (-13.0 * sx, 210.0 * sy),
        (-14.0 * sx, 165.0 * sy),
        (-15.8 * sx, 130.0 * sy),
        (-9.0 * sc - 10.5 * sx, 100.0 * sy),
        (-31.0 * sc, 72.0 * sy),
        (-38.0 * sc, 50.0 * sy),
        (-39.5 * sc, 32.0 * sy),
    ]
    pts = np.array(dist + lateral + head_side + medial, dtype=float)
    return Landmarks(
        head_center=C,
        head_radius=R,
        neck_dir=e_n,
        sup_dir=e_s,
        neck_base=base,
        outline=pts,
        distal=(0, len(dist) - 1),
    )


def _periodic_spline(pts: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Sample a closed C2 cubic spline through ``pts`` (chord-length parameter).

    Returns the (n, 2) samples and the (len(pts),) sample index of each landmark.
    """
    from scipy.interpolate import CubicSpline

    closed = np.vstack([pts, pts[:1]])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(closed, axis=0), axis=1))])
    cs = CubicSpline(s, closed, bc_type="periodic")
    u = np.linspace(0.0, s[-1], n, endpoint=False)
    idx = np.searchsorted(u, s[:-1])
    u[np.minimum(idx, n - 1)] = s[:-1]  # make the landmarks samples
    return cs(u), np.minimum(idx, n - 1)


def cortical_thickness(p: FemurParameters, xy: np.ndarray) -> np.ndarray:
    """Cortical thickness (mm) at periosteal points ``xy`` (n, 2).

    Piecewise linear in the level y (relative to the femur length) on the medial
    (x < 0) and lateral sides: ``end_cortex`` at the condyles, ``shaft_cortex``
    (7.5 mm) in the mid-diaphysis around the isthmus, thinning in the proximal shaft
    (about 4.5 mm), a thicker medial calcar (about 4 mm) and ``end_cortex`` at the
    head, the neck's superior side and the greater trochanter.
    """
    L = p.length
    t_end, t_sh = p.end_cortex, p.shaft_cortex
    y = xy[:, 1] / L
    lev = np.array(
        [0.0, 0.12, 0.22, 0.30, 0.38, 0.48, 0.53, 0.58, 0.62, 0.70, 0.78, 0.84, 0.90, 1.0]
    )
    t_med = np.array(
        [t_end, t_end, 0.45 * t_sh, 0.9 * t_sh, t_sh, t_sh, 0.9 * t_sh, 0.67 * t_sh,
         0.63 * t_sh, 0.6 * t_sh, 0.55 * t_sh, 0.55 * t_sh, 1.3 * t_end, t_end]
    )  # fmt: skip
    t_lat = np.array(
        [t_end, t_end, 0.45 * t_sh, 0.9 * t_sh, t_sh, t_sh, 0.9 * t_sh, 0.67 * t_sh,
         0.63 * t_sh, 0.6 * t_sh, 0.5 * t_sh, 0.3 * t_sh, t_end, t_end]
    )  # fmt: skip
    tm = np.interp(y, lev, t_med)
    tl = np.interp(y, lev, t_lat)
    wlat = np.clip(0.5 + xy[:, 0] / 20.0, 0.0, 1.0)
    return (1.0 - wlat) * tm + wlat * tl


def contours(p: FemurParameters, n: int = 1600) -> dict[str, np.ndarray]:
    """Sample the contours of the bone (mm).

    Returns
    -------
    dict
        ``outer`` (n, 2) periosteal contour (counter-clockwise, includes a rounded neck
        end inside the head), ``inner`` (n, 2) endosteal contour, ``distal`` (k, 2) the
        part of ``outer`` that is the fixed distal contour, ``body`` (m, 2) the rest of
        ``outer`` (from the end of ``distal`` around to its start).
    """
    lm = landmarks(p)
    outer, idx = _periodic_spline(lm.outline, n)
    i0, i1 = idx[lm.distal[0]], idx[lm.distal[1]]
    # inward normal of a counter-clockwise contour: rotate the tangent by +90 deg
    tan = np.roll(outer, -1, axis=0) - np.roll(outer, 1, axis=0)
    tan /= np.linalg.norm(tan, axis=1, keepdims=True)
    nin = np.column_stack([-tan[:, 1], tan[:, 0]])
    t = cortical_thickness(p, outer)
    # smooth the thickness along the contour (moving average over ~15 mm)
    k = 15
    ker = np.ones(2 * k + 1) / (2 * k + 1)
    t = np.convolve(np.concatenate([t[-k:], t, t[:k]]), ker, mode="valid")
    inner = outer + t[:, None] * nin
    # smooth the offset curve (removes the cusps of offsets in concave parts, e.g. at
    # the lesser trochanter); a periodic moving average over about 10 mm
    m = 7
    ker = np.ones(2 * m + 1) / (2 * m + 1)
    inner = np.column_stack(
        [np.convolve(np.concatenate([v[-m:], v, v[:m]]), ker, mode="valid") for v in inner.T]
    )
    inner = _clear_stem(p, lm, inner)
    distal = outer[i0 : i1 + 1]
    body = np.vstack([outer[i1:], outer[: i0 + 1]])
    return {"outer": outer, "inner": inner, "distal": distal, "body": body}


def abductor_arc(p: FemurParameters, body: np.ndarray) -> tuple[int, int]:
    """First and last index of the ``abductors`` boundary among points of the body contour.

    ``body`` (m, 2) is a sampling of the periosteal contour without the distal part
    (:func:`contours`, in order); the arc is the contiguous run of points on the
    greater trochanter with ``y >= length - 442 + ABDUCTOR_LEVEL`` and
    ``x >= ABDUCTOR_X * shaft_width / 26``: from the trochanter's lateral face over
    its tip (about 30 mm of contour for the default femur), lateral of the neck
    osteotomy of FP.
    """
    top = p.length - 442.0
    m = (body[:, 1] >= top + ABDUCTOR_LEVEL) & (body[:, 0] >= ABDUCTOR_X * p.shaft_width / 26.0)
    idx = np.flatnonzero(m)
    if idx.size < 3 or idx[-1] - idx[0] + 1 != idx.size:
        raise GeometryError(
            "internal: the abductor insertion on the greater trochanter is not one arc of "
            f"the contour for these parameters ({idx.size} points)"
        )
    return int(idx[0]), int(idx[-1])


def _clear_stem(p: FemurParameters, lm: Landmarks, inner: np.ndarray) -> np.ndarray:
    """Widen the canal where needed so that it holds the stem with a 1.5 mm margin.

    The HF and FP bone geometries are the same, so the endosteal contour is shaped to
    receive the stem (as after broaching); with the default parameters this only
    touches the proximal diaphysis slightly.
    """
    y_top, y_tip = stem_levels(p, lm)
    y = inner[:, 1]
    half = stem_half_width(p, lm, y) + 1.5
    inside = (y > y_tip - 3.0) & (y < y_top) & (np.abs(inner[:, 0]) < half)
    out = inner.copy()
    out[inside, 0] = np.sign(inner[inside, 0]) * half[inside]
    return out


def stem_levels(p: FemurParameters, lm: Landmarks) -> tuple[float, float]:
    """Levels (y) of the stem shoulder and of the stem tip."""
    y_top = float(lm.neck_base[1]) + 0.5 * p.implant_neck_width
    return y_top, y_top - p.stem_length


def stem_half_width(p: FemurParameters, lm: Landmarks, y: np.ndarray) -> np.ndarray:
    """Half width of the stem body at levels ``y`` (0 outside the stem)."""
    y_top, y_tip = stem_levels(p, lm)
    r0, r1 = 0.5 * p.stem_diameter, 0.5 * p.stem_tip_diameter
    y_taper = y_tip + p.stem_tip_length
    h = np.where(y >= y_taper, r0, r1 + (r0 - r1) * (y - (y_tip + r1)) / (y_taper - y_tip - r1))
    h = np.where(y < y_tip + r1, np.sqrt(np.clip(r1**2 - (y_tip + r1 - y) ** 2, 0, None)), h)
    return np.where((y > y_tip) & (y <= y_top), h, 0.0)


# --------------------------------------------------------------------------- gmsh model


def _zone_boxes(p: FemurParameters, lm: Landmarks) -> dict[str, tuple[float, float, float, float]]:
    """Boxes (x0, y0, x1, y1) that cut the zones of interest out of the cortical bone.

    - zones 1/2, medial cortical diaphysis: medial half (x < 0), 20 mm high, centred at
      45 % of the femur length (mid-diaphysis, just below the stem tip of FP);
    - zones 3/4, inferior neck / calcar: medial side, 10 mm high, its top 4 mm below the
      inferior end of the osteotomy line (the calcar that stays after the neck cut).
    """
    yc = 0.45 * p.length
    ci = lm.head_center - p.osteotomy_distance * lm.neck_dir - 0.5 * p.neck_width * lm.sup_dir
    y3 = float(ci[1]) - 4.0
    return {
        "z12": (-80.0, yc - 10.0, 0.0, yc + 10.0),
        "z34": (-80.0, y3 - 10.0, -2.0, y3),
    }


def _subsample(xy: np.ndarray, step: float) -> np.ndarray:
    """Every k-th point of a dense open polyline (keeps both ends), spacing about ``step``."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    k = max(1, int(round(step / max(float(np.mean(seg)), 1e-12))))
    idx = np.arange(0, len(xy), k)
    if idx[-1] != len(xy) - 1:
        if len(xy) - 1 - idx[-1] < k // 2:
            idx[-1] = len(xy) - 1
        else:
            idx = np.append(idx, len(xy) - 1)
    return xy[idx]


def _build_occ(variant: str, p: FemurParameters, h: float) -> dict[str, list[int]]:
    """Build the OCC geometry of one variant in the current gmsh model.

    Returns physical group name -> entity tags (surfaces for regions and zones, curves
    for ``load``, ``fixed`` and ``abductors``).
    """
    import gmsh

    occ = gmsh.model.occ
    lm = landmarks(p)
    c = contours(p)
    C, R = lm.head_center, lm.head_radius

    def pts(xy: np.ndarray) -> list[int]:
        return [occ.addPoint(float(x), float(y), 0.0) for x, y in xy]

    def polygon(xy: list[tuple[float, float]]) -> int:
        tags = pts(np.asarray(xy))
        lines = [occ.addLine(tags[i], tags[(i + 1) % len(tags)]) for i in range(len(tags))]
        return occ.addPlaneSurface([occ.addCurveLoop(lines)])

    # the circle's vertices sit on the load arc ends, at 200 deg and on the neck axis
    # (inside the neck), away from the head-neck junctions (no tiny curves)
    a_neck = math.degrees(math.atan2(-lm.neck_dir[1], -lm.neck_dir[0])) % 360.0

    def disk_with_top_arc(center: np.ndarray, r: float, half: float) -> int:
        cx, cy = float(center[0]), float(center[1])
        ctag = occ.addPoint(cx, cy, 0.0)
        angs = np.radians([90.0 - half, 90.0 + half, 200.0, a_neck])
        ptags = [occ.addPoint(cx + r * math.cos(a), cy + r * math.sin(a), 0.0) for a in angs]
        arcs = [occ.addCircleArc(ptags[i], ctag, ptags[(i + 1) % 4]) for i in range(4)]
        return occ.addPlaneSurface([occ.addCurveLoop(arcs)])

    # periosteal contour: the distal (fixed) spline and the rest
    step = min(3.0, h)
    d = pts(_subsample(c["distal"], step))
    bxy = _subsample(c["body"], step)[1:-1]
    ia, ib = abductor_arc(p, bxy)
    b = pts(bxy)
    c_dist = occ.addSpline(d)
    # the body contour in three splines: to the abductor insertion, the insertion, on
    c_body = [
        occ.addSpline([d[-1], *b[: ia + 1]]),
        occ.addSpline(b[ia : ib + 1]),
        occ.addSpline([*b[ib:], d[0]]),
    ]
    body = occ.addPlaneSurface([occ.addCurveLoop([c_dist, *c_body])])
    head = disk_with_top_arc(C, R, p.load_half_angle)
    outer, _ = occ.fuse([(2, body)], [(2, head)])
    # endosteal contour (closed periodic spline) and the inner head
    inn = _subsample(np.vstack([c["inner"], c["inner"][:1]]), step)[:-1]
    it = pts(inn)
    c_inn = occ.addSpline([*it, it[0]])
    ibody = occ.addPlaneSurface([occ.addCurveLoop([c_inn])])
    ihead = disk_with_top_arc(C, R - p.end_cortex, p.load_half_angle)
    inner, _ = occ.fuse([(2, ibody)], [(2, ihead)])
    boxes = _zone_boxes(p, lm)
    zb = {
        k: occ.addRectangle(x0, y0, 0.0, x1 - x0, y1 - y0) for k, (x0, y0, x1, y1) in boxes.items()
    }
    # a line that splits the distal femur off, so that HF and FP mesh it identically
    ys = SPLIT_LEVEL * p.length
    split = occ.addLine(occ.addPoint(-100.0, ys, 0.0), occ.addPoint(100.0, ys, 0.0))

    parts: dict[str, list[tuple[int, int]]] = {
        "outer": outer,
        "inner": inner,
        "z12": [(2, zb["z12"])],
        "z34": [(2, zb["z34"])],
    }
    if variant == "fp":
        e_n, e_s = lm.neck_dir, lm.sup_dir
        sc = p.osteotomy_distance
        q = [C - sc * e_n - 40 * e_s, C - sc * e_n + 40 * e_s, C + 40 * e_n + 40 * e_s,
             C + 40 * e_n - 40 * e_s]  # fmt: skip
        cut = polygon([tuple(map(float, v)) for v in q])
        parts["outer"], _ = occ.cut(parts["outer"], [(2, cut)], removeTool=False)
        parts["inner"], _ = occ.cut(parts["inner"], [(2, cut)])
        # stem: body with tapered tip and rounded end + prosthesis neck
        y_top, y_tip = stem_levels(p, lm)
        r0, r1 = 0.5 * p.stem_diameter, 0.5 * p.stem_tip_diameter
        y_tp = y_tip + p.stem_tip_length
        ring = pts(np.array([(r0, y_top), (-r0, y_top), (-r0, y_tp), (-r1, y_tip + r1),
                             (0.0, y_tip), (r1, y_tip + r1), (r0, y_tp)]))  # fmt: skip
        ctip = occ.addPoint(0.0, y_tip + r1, 0.0)
        loop = [occ.addLine(ring[0], ring[1]), occ.addLine(ring[1], ring[2]),
                occ.addLine(ring[2], ring[3]), occ.addCircleArc(ring[3], ctip, ring[4]),
                occ.addCircleArc(ring[4], ctip, ring[5]), occ.addLine(ring[5], ring[6]),
                occ.addLine(ring[6], ring[0])]  # fmt: skip
        sbody = occ.addPlaneSurface([occ.addCurveLoop(loop)])
        wn = 0.5 * p.implant_neck_width
        nb = lm.neck_base - 4.0 * e_n
        sneck = polygon([tuple(map(float, v)) for v in
                         (nb - wn * e_s, C - wn * e_s, C + wn * e_s, nb + wn * e_s)])  # fmt: skip
        stem, _ = occ.fuse([(2, sbody)], [(2, sneck)])
        ihead_fp = disk_with_top_arc(C, 0.5 * p.implant_head_diameter, p.load_half_angle)
        stem, _ = occ.cut(stem, [(2, ihead_fp)], removeTool=False)
        parts["stem"] = stem
        parts["head"] = [(2, ihead_fp)]

    names = list(parts)
    objs = [dt for n in names for dt in parts[n]]
    owner = [n for n in names for _ in parts[n]]
    _, omap = occ.fragment(objs, [(1, split)])
    member: dict[int, set[str]] = {}
    for n, outs in zip(owner, omap[: len(objs)], strict=True):
        for dim, tag in outs:
            if dim == 2:
                member.setdefault(tag, set()).add(n)
    occ.synchronize()

    keep = {"hf": {"outer"}, "fp": {"outer", "stem", "head"}}[variant]
    groups: dict[str, list[int]] = {n: [] for n in (*REGION_NAMES, *ZONES[variant])}
    z12, z34 = ZONES[variant]
    drop = []
    for tag in sorted(member):
        m = member[tag]
        if not (m & keep):
            drop.append(tag)
            continue
        if "head" in m:
            reg = "head"
        elif "stem" in m:
            reg = "stem"
        elif "inner" in m:
            reg = "spongy"
        else:
            reg = "cortical"
        groups[reg].append(tag)
        if reg == "cortical" and "z12" in m:
            groups[z12].append(tag)
        if reg == "cortical" and "z34" in m:
            groups[z34].append(tag)
    # surfaces of the fragment that no input owns (none expected) are dropped too
    all_s = {t for _, t in gmsh.model.getEntities(2)}
    drop += sorted(all_s - set(member))
    occ.remove([(2, t) for t in drop], recursive=True)
    occ.synchronize()
    kept = {t for _, t in gmsh.model.getEntities(2)}
    # free curves (pieces of the split line outside the bone)
    for _, ct in gmsh.model.getEntities(1):
        up, _ = gmsh.model.getAdjacencies(1, ct)
        if len(up) == 0:
            occ.remove([(1, ct)], recursive=True)
    occ.synchronize()
    groups = {k: sorted(set(v) & kept) for k, v in groups.items() if set(v) & kept}

    # boundaries: curves adjacent to one kept surface
    rh = R if variant == "hf" else 0.5 * p.implant_head_diameter
    sa = math.sin(math.radians(p.load_half_angle))
    ca = math.cos(math.radians(p.load_half_angle))
    lbox = (C[0] - rh * sa - 1e-3, C[1] + rh * ca - 1e-3, C[0] + rh * sa + 1e-3, C[1] + rh + 1e-3)
    y_fix = float(np.max(c["distal"][:, 1])) + 1e-3
    axy = bxy[ia : ib + 1]
    abox = (*(axy.min(axis=0) - 0.5), *(axy.max(axis=0) + 0.5))
    load, fixed, abductors = [], [], []
    for _, ct in gmsh.model.getEntities(1):
        up, _ = gmsh.model.getAdjacencies(1, ct)
        if len([s for s in up if s in kept]) != 1:
            continue
        x0, y0, _, x1, y1, _ = gmsh.model.getBoundingBox(1, ct)
        if x0 >= lbox[0] and y0 >= lbox[1] and x1 <= lbox[2] and y1 <= lbox[3]:
            load.append(ct)
        elif y1 <= y_fix:
            fixed.append(ct)
        elif x0 >= abox[0] and y0 >= abox[1] and x1 <= abox[2] and y1 <= abox[3]:
            abductors.append(ct)
    groups["load"] = load
    groups["fixed"] = fixed
    groups["abductors"] = abductors
    return groups


def _size_field(variant: str, p: FemurParameters, h: float, groups: dict[str, list[int]]) -> None:
    """Set the element size field.

    ``h`` in the shaft; ``h/2`` in the proximal femur (head, neck, trochanters, down to
    below the lesser trochanter); ``0.6 h`` at the condyles (thin shell, notch);
    ``h/3`` near the bone-implant interface and the implant's head-neck junction (FP).
    """
    import gmsh

    f = gmsh.model.mesh.field
    lm = landmarks(p)
    y_lt = float(lm.head_center[1]) - 80.0
    box = f.add("Box")
    f.setNumber(box, "VIn", 0.5 * h)
    f.setNumber(box, "VOut", h)
    f.setNumber(box, "XMin", -200.0)
    f.setNumber(box, "XMax", 200.0)
    f.setNumber(box, "YMin", y_lt)
    f.setNumber(box, "YMax", 1000.0)
    f.setNumber(box, "Thickness", 40.0)
    # the thin shell of the condyles and the intercondylar notch
    dbox = f.add("Box")
    f.setNumber(dbox, "VIn", 0.6 * h)
    f.setNumber(dbox, "VOut", h)
    f.setNumber(dbox, "XMin", -200.0)
    f.setNumber(dbox, "XMax", 200.0)
    f.setNumber(dbox, "YMin", -100.0)
    f.setNumber(dbox, "YMax", 0.06 * p.length)
    f.setNumber(dbox, "Thickness", 20.0)
    fields = [box, dbox]
    if variant == "fp":
        curves = set()
        for reg in ("stem", "head"):
            for s in groups.get(reg, []):
                _, down = gmsh.model.getAdjacencies(2, s)
                curves.update(int(c) for c in down)
        dist = f.add("Distance")
        f.setNumbers(dist, "CurvesList", sorted(curves))
        f.setNumber(dist, "Sampling", 200)
        thr = f.add("Threshold")
        f.setNumber(thr, "InField", dist)
        f.setNumber(thr, "SizeMin", h / 3.0)
        f.setNumber(thr, "SizeMax", h)
        f.setNumber(thr, "DistMin", 0.5)
        f.setNumber(thr, "DistMax", 12.0)
        fields.append(thr)
    mn = f.add("Min")
    f.setNumbers(mn, "FieldsList", fields)
    f.setAsBackgroundMesh(mn)


#: Seconds gmsh may take to mesh a femur of each size before the meshing is stopped
#: (normally 0.5-2 s coarse, 2-4 s paper, 7 s paper4x on a quiet 2-core machine); the
#: environment variable ``BONE_COSIM_MESH_TIMEOUT`` (seconds) overrides them all.
MESH_TIMEOUT_S = {"coarse": 60.0, "medium": 90.0, "paper": 180.0, "paper4x": 600.0}

#: exit status of the meshing process for a GeometryError (its message on stderr)
_CHILD_GEOMETRY_ERROR = 3


def mesh_timeout(size: str) -> float:
    """The meshing time limit of ``size`` (s): :data:`MESH_TIMEOUT_S` or the environment's."""
    import os

    env = os.environ.get("BONE_COSIM_MESH_TIMEOUT", "").strip()
    if env:
        try:
            value = float(env)
        except ValueError:
            value = float("nan")
        if not (math.isfinite(value) and value > 0):
            raise GeometryError(
                f"BONE_COSIM_MESH_TIMEOUT={env!r} must be a positive number of seconds"
            )
        return value
    return MESH_TIMEOUT_S.get(size, max(MESH_TIMEOUT_S.values()))


def generate_msh(
    variant: str,
    size: str,
    path: str | Path,
    p: FemurParameters | None = None,
    *,
    timeout: float | None = None,
) -> Path:
    """Generate the femur mesh with gmsh and write it to ``path`` (gmsh 4.1, binary).

    gmsh runs in a child process with a time limit: for some parameter combinations
    (a degenerate strip of bone, e.g. cortices as thick as half the neck) its mesher
    never finishes and cannot be interrupted; then the child is stopped and a
    GeometryError names the parameters. Ctrl-C stops the child too.

    Parameters
    ----------
    variant
        ``"hf"`` or ``"fp"``.
    size
        ``"coarse"``, ``"medium"``, ``"paper"`` or ``"paper4x"`` (:data:`SIZE_H`).
    path
        Output ``.msh`` file.
    p
        Anatomical parameters (defaults of :class:`FemurParameters`).
    timeout
        Seconds (default :func:`mesh_timeout` of ``size``).
    """
    import dataclasses
    import json
    import os
    import subprocess
    import sys

    if variant not in ZONES:
        raise GeometryError(f"variant must be 'hf' or 'fp', got {variant!r}")
    if size not in SIZE_H:
        raise GeometryError(f"size must be one of {tuple(SIZE_H)}, got {size!r}")
    p = p or FemurParameters()
    limit = mesh_timeout(size) if timeout is None else float(timeout)
    path = Path(path)
    args = json.dumps(
        {"variant": variant, "size": size, "path": str(path), "p": dataclasses.asdict(p)}
    )
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p_ for p_ in sys.path if p_)
    code = "import sys; from mechanics.femur import _mesh_child; _mesh_child(sys.argv[1])"
    try:
        proc = subprocess.run(
            [sys.executable, "-c", code, args],
            env=env,
            capture_output=True,
            text=True,
            timeout=limit,
            check=False,
        )
    except subprocess.TimeoutExpired:
        changed = {
            f.name: getattr(p, f.name)
            for f in dataclasses.fields(p)
            if getattr(p, f.name) != f.default
        }
        raise GeometryError(
            f"gmsh did not finish meshing the femur ({variant}, {size}) in {limit:g} s "
            f"and was stopped: the parameters probably make a degenerate strip of bone "
            f"(changed from the defaults: {changed or 'none'}); change them, or set "
            "BONE_COSIM_MESH_TIMEOUT=SECONDS on a very slow machine"
        ) from None
    if proc.returncode == _CHILD_GEOMETRY_ERROR:
        raise GeometryError(proc.stderr.strip().splitlines()[-1])
    if proc.returncode != 0:
        tail = "\n".join(proc.stderr.strip().splitlines()[-5:])
        raise GeometryError(
            f"meshing the femur ({variant}, {size}) failed (exit status {proc.returncode}):"
            f"\n{tail}"
        )
    return path


def _mesh_child(args: str) -> None:
    """The meshing process of :func:`generate_msh`: mesh, write, exit."""
    import json
    import sys

    a = json.loads(args)
    try:
        _generate_msh_here(a["variant"], a["size"], a["path"], FemurParameters(**a["p"]))
    except GeometryError as exc:
        print(str(exc).replace("\n", " "), file=sys.stderr)
        sys.exit(_CHILD_GEOMETRY_ERROR)


def _generate_msh_here(
    variant: str, size: str, path: str | Path, p: FemurParameters
) -> Path:
    """:func:`generate_msh` in this process (no time limit: gmsh may not return)."""
    import gmsh

    h = SIZE_H[size]
    path = Path(path)
    was_init = gmsh.isInitialized()
    if not was_init:
        _initialize_gmsh(gmsh)
    try:
        gmsh.option.setNumber("General.Terminal", 0)
        gmsh.option.setNumber("General.NumThreads", 1)
        gmsh.option.setNumber("Geometry.OCCUnionUnify", 0)
        gmsh.model.add(f"femur_{variant}_{size}")
        groups = _build_occ(variant, p, h)
        for name in ZONES[variant]:
            if not groups.get(name):
                raise GeometryError(
                    f"the femur ({variant}) has no bone in {name}, the zone where the "
                    "read-out compares the femurs: the parameters move that place out of "
                    "the bone (e.g. a neck too short or too wide for the calcar zone)"
                )
        for name in (*REGION_NAMES, *ZONES[variant]):
            if groups.get(name):
                gmsh.model.addPhysicalGroup(2, groups[name], name=name)
        for name in BOUNDARY_NAMES:
            if not groups.get(name):
                raise GeometryError(f"internal: boundary {name!r} not found in the geometry")
            gmsh.model.addPhysicalGroup(1, groups[name], name=name)
        _size_field(variant, p, h, groups)
        for opt, val in (
            ("Mesh.MeshSizeFromPoints", 0),
            ("Mesh.MeshSizeFromCurvature", 0),
            ("Mesh.MeshSizeExtendFromBoundary", 0),
            ("Mesh.Algorithm", 6),
            ("Mesh.ElementOrder", 1),
            ("Mesh.RandomSeed", 1),
            ("Mesh.MshFileVersion", 4.1),
            ("Mesh.Binary", 1),
            ("Mesh.SaveAll", 0),
        ):
            gmsh.option.setNumber(opt, val)
        gmsh.model.mesh.generate(2)
        path.parent.mkdir(parents=True, exist_ok=True)
        gmsh.write(str(path))
    finally:
        gmsh.model.remove()
        if not was_init:
            gmsh.finalize()
    return path


def _initialize_gmsh(gmsh) -> None:
    """``gmsh.initialize`` that leaves the process's SIGPIPE disposition as it was.

    The gmsh library sets SIGPIPE back to its default action, terminate, the first time it
    is initialized in a process. Python ignores SIGPIPE (a write to a closed pipe raises
    ``BrokenPipeError``, which the study's parent catches when it tells a worker that has
    already exited to stop). Without this, a process that had meshed a femur could be
    killed silently, exit status 141, by such a write. The disposition is read and put
    back through the C library's ``signal`` (process-wide, from any thread, unlike
    ``signal.signal``, which only the main thread may call).
    """
    import ctypes
    import signal

    sigpipe = getattr(signal, "SIGPIPE", None)
    try:
        libc = ctypes.CDLL(None)
        set_handler = libc.signal
        set_handler.restype = ctypes.c_void_p
        set_handler.argtypes = (ctypes.c_int, ctypes.c_void_p)
    except (OSError, AttributeError):  # pragma: no cover - no C library signal()
        sigpipe = None
    if sigpipe is None:  # pragma: no cover - a platform without SIGPIPE
        gmsh.initialize(interruptible=False)
        return
    # read the disposition (setting SIG_IGN meanwhile), initialize, put it back
    previous = set_handler(int(sigpipe), ctypes.c_void_p(1))  # SIG_IGN = (void *) 1
    try:
        gmsh.initialize(interruptible=False)
    finally:
        set_handler(int(sigpipe), ctypes.c_void_p(previous))


def build_femur(variant: str, size: str, p: FemurParameters | None = None) -> TaggedMesh:
    """Generate the femur with gmsh and return it as a :class:`TaggedMesh`.

    The mesh goes through a temporary ``.msh`` file and
    :func:`mechanics.io.read_mesh`, so a generated mesh and a shipped one are numbered
    the same way.
    """
    import tempfile

    from .io import read_mesh

    with tempfile.TemporaryDirectory() as tmp:
        path = generate_msh(variant, size, Path(tmp) / "femur.msh", p)
        return read_mesh(path)


# --------------------------------------------------------------------------- checksum


def mesh_checksum(tmesh: TaggedMesh) -> str:
    """SHA-256 of the vertex coordinates (rounded to 1e-9 mm), triangles and tags."""
    hsh = hashlib.sha256()
    hsh.update(np.round(tmesh.mesh.p, 9).tobytes())
    hsh.update(np.ascontiguousarray(tmesh.mesh.t, dtype=np.int64).tobytes())
    for group in (tmesh.regions, tmesh.boundaries, tmesh.zones):
        for k in sorted(group):
            hsh.update(k.encode())
            hsh.update(np.asarray(group[k], dtype=np.int64).tobytes())
    return hsh.hexdigest()


# --------------------------------------------------------------------------- agreement

#: Tolerances of :func:`mesh_differences`. gmsh's meshing is deterministic on one machine,
#: but its floating point differs between CPUs, so a regenerated mesh may move a few
#: interior vertices and add or drop a few triangles (measured: the coarse HF mesh
#: 4036 / 4040 triangles on two x86-64 CPUs with the same gmsh). The boundary curves and
#: the physical groups come from the geometry, so tags, areas and boundary lengths agree
#: closely; counts agree to about a percent.
COUNT_RTOL = 0.01
COUNT_ATOL = 4
AREA_RTOL = 1e-4
ZONE_AREA_RTOL = 0.1
LENGTH_RTOL = 1e-4
MIN_ANGLE_DEG = 15.0


def _facet_lengths(tmesh: TaggedMesh, idx: np.ndarray) -> float:
    p, f = tmesh.mesh.p, tmesh.mesh.facets[:, np.asarray(idx, dtype=np.int64)]
    return float(np.linalg.norm(p[:, f[1]] - p[:, f[0]], axis=0).sum())


def min_angles(tmesh: TaggedMesh) -> np.ndarray:
    """Smallest interior angle (degrees) of every triangle, shape (n_elements,)."""
    P = tmesh.mesh.p[:, tmesh.mesh.t]  # (2, 3, n_elements)
    out = []
    for i in range(3):
        a = P[:, (i + 1) % 3] - P[:, i]
        b = P[:, (i + 2) % 3] - P[:, i]
        c = np.sum(a * b, axis=0) / np.linalg.norm(a, axis=0) / np.linalg.norm(b, axis=0)
        out.append(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))
    return np.min(out, axis=0)


def mesh_differences(ref: TaggedMesh, other: TaggedMesh) -> list[str]:
    """What makes ``other`` differ from ``ref`` beyond what CPUs' rounding explains.

    Checks, with the module's tolerances: the same region, zone and boundary names, each
    non-empty; vertex, triangle and per-tag counts within ``COUNT_RTOL`` (at least
    ``COUNT_ATOL``); total, region and zone areas; boundary lengths; ``other`` valid
    (:meth:`TaggedMesh.validate`) with a smallest angle above ``MIN_ANGLE_DEG``. Returns
    one line per difference (empty when the meshes agree).
    """
    from .errors import MeshError

    out: list[str] = []

    def close_count(what: str, a: int, b: int) -> None:
        if abs(a - b) > max(COUNT_ATOL, COUNT_RTOL * a):
            out.append(f"{what}: {b} against {a}")

    def close(what: str, a: float, b: float, rtol: float) -> None:
        if not abs(a - b) <= rtol * abs(a):
            out.append(f"{what}: {b:.9g} against {a:.9g} (relative tolerance {rtol:g})")

    close_count("vertices", ref.mesh.p.shape[1], other.mesh.p.shape[1])
    close_count("triangles", ref.n_elements, other.n_elements)
    a_ref, a_oth = np.abs(ref.element_areas()), np.abs(other.element_areas())
    close("total area", float(a_ref.sum()), float(a_oth.sum()), AREA_RTOL)
    for kind, rtol in (("regions", AREA_RTOL), ("zones", ZONE_AREA_RTOL)):
        g_ref, g_oth = getattr(ref, kind), getattr(other, kind)
        if set(g_ref) != set(g_oth):
            out.append(f"{kind}: {sorted(g_oth)} against {sorted(g_ref)}")
        for name in sorted(set(g_ref) & set(g_oth)):
            i_ref, i_oth = np.asarray(g_ref[name]), np.asarray(g_oth[name])
            if i_oth.size == 0:
                out.append(f"{kind[:-1]} {name!r} is empty")
                continue
            close_count(f"{kind[:-1]} {name!r} triangles", i_ref.size, i_oth.size)
            close(f"{kind[:-1]} {name!r} area", float(a_ref[i_ref].sum()),
                  float(a_oth[i_oth].sum()), rtol)  # fmt: skip
    if set(ref.boundaries) != set(other.boundaries):
        out.append(f"boundaries: {sorted(other.boundaries)} against {sorted(ref.boundaries)}")
    for name in sorted(set(ref.boundaries) & set(other.boundaries)):
        i_ref, i_oth = ref.boundaries[name], other.boundaries[name]
        if np.asarray(i_oth).size == 0:
            out.append(f"boundary {name!r} is empty")
            continue
        close_count(f"boundary {name!r} edges", len(i_ref), len(i_oth))
        close(f"boundary {name!r} length", _facet_lengths(ref, i_ref),
              _facet_lengths(other, i_oth), LENGTH_RTOL)  # fmt: skip
    try:
        other.validate()
    except MeshError as exc:
        out.append(f"invalid mesh: {exc}")
    else:
        worst = float(min_angles(other).min()) if other.n_elements else 0.0
        if worst <= MIN_ANGLE_DEG:
            out.append(f"smallest angle {worst:.2f} deg, at most {MIN_ANGLE_DEG:g}")
    return out
