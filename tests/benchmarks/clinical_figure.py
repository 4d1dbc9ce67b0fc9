"""The proximal-femur density maps of docs/model.md ("The clinical study") from VTU files.

Usage (VTU files of finished runs, e.g. ``RUN/vtu/hf_t002p0000.vtu``; a title per file)::

    python tests/benchmarks/clinical_figure.py [--vmax RHO] OUT.png FILE.vtu="title" [...]

Draws the nodal ``density`` of each file above y = 300 mm on one colour scale (0-2000
kg/m3, or 0-RHO), implants grey, and prints the density (mean of the 6 nearest bone nodes) at the
points named in :data:`POINTS`.
"""

from __future__ import annotations

import sys

import numpy as np

#: Probe points (mm, frame of mechanics/geometry.py) of the proximal femur and the shaft.
POINTS = {
    "head, superior": (-42.0, 438.0),
    "head, medial": (-58.0, 422.0),
    "neck centre": (-22.0, 400.0),
    "calcar (medial cortex below the neck)": (-19.0, 372.0),
    "Ward's triangle": (-5.0, 385.0),
    "greater trochanter": (18.0, 410.0),
    "lateral cortex below the trochanter": (24.0, 370.0),
    "canal, mid-shaft": (0.0, 200.0),
    "medial cortex, mid-shaft": (-12.5, 200.0),
}


def main(argv: list[str]) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.tri as mtri
    import meshio
    from matplotlib.collections import PolyCollection

    if not argv or argv[0] in ("-h", "--help") or len(argv) < 2:
        print(__doc__.strip())
        return 0 if argv and argv[0] in ("-h", "--help") else 2
    vmax = 2000.0
    if argv[0] == "--vmax":
        vmax, argv = float(argv[1]), argv[2:]
    out, items = argv[0], [a.split("=", 1) for a in argv[1:]]
    fig, axs = plt.subplots(1, len(items), figsize=(3.6 * len(items) + 1.0, 4.8))
    axs = np.atleast_1d(axs)
    im = None
    for ax, (path, title) in zip(axs, items, strict=True):
        m = meshio.read(path)
        p, t = m.points[:, :2], m.cells_dict["triangle"]
        rho = np.asarray(m.point_data["density"], dtype=float)
        top = p[t][:, :, 1].min(axis=1) > 300.0
        bone = np.all(np.isfinite(rho[t]), axis=1)
        tri = mtri.Triangulation(p[:, 0], p[:, 1], t[bone & top])
        im = ax.tripcolor(tri, np.nan_to_num(rho), shading="gouraud", vmin=0, vmax=vmax)
        ax.add_collection(PolyCollection(p[t[~bone & top]], facecolor="0.65", edgecolor="none"))
        ax.set_aspect("equal")
        ax.set_xlim(-70, 40)
        ax.set_ylim(300, 447)
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x (mm), medial <-  -> lateral", fontsize=8)
        print(title)
        ok = np.isfinite(rho)
        for name, (x, y) in POINTS.items():
            d = np.hypot(p[:, 0] - x, p[:, 1] - y)
            d[~ok] = np.inf
            idx = np.argsort(d)[:6]
            if d[idx[0]] > 3.0:
                continue  # no bone there (an implant)
            print(f"  {name:40s} {np.mean(rho[idx]):7.0f} kg/m3")
    fig.colorbar(im, ax=axs, label="density (kg/m$^3$)", shrink=0.8)
    fig.savefig(out, dpi=110, bbox_inches="tight")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
