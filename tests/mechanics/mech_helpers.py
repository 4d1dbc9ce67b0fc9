import numpy as np

from mechanics import shapes
from mechanics.config import MechanicsConfig
from mechanics.solver import MechanicsSolver


def mixed_mesh(nx=6, ny=3):
    """2 x 1 rectangle: cortical | spongy | stem (by centroid x), zones over two regions."""
    return shapes.rectangle(
        2.0,
        1.0,
        nx,
        ny,
        region="stem",
        regions={
            "cortical": lambda c: c[0] < 0.7,
            "spongy": lambda c: c[0] < 1.4,
        },
        zones={"zone1": lambda c: c[0] < 0.7, "zone3": lambda c: (c[0] > 0.7) & (c[0] < 1.4)},
        load="right",
        fixed="left",
    )


def mixed_solver(hypothesis="plane_stress", **kw):
    return MechanicsSolver(
        mixed_mesh(), MechanicsConfig(hypothesis=hypothesis, thickness=2.0, **kw)
    )


def nonuniform_density(s):
    x, y = s.mesh.p[:, s.coupling_nodes]
    return 800.0 * (1.0 + 0.4 * np.sin(2.0 * x + 1.0) * np.cos(3.0 * y))


def smooth_displacement(s, amp=0.03, seed=0):
    rng = np.random.default_rng(seed)
    X = s.basis.doflocs
    c = np.arange(s.n_dofs) % 2
    x, y = X[0, np.arange(s.n_dofs)], X[1, np.arange(s.n_dofs)]
    a = rng.uniform(-1, 1, size=(2, 4))
    u = a[c, 0] * x + a[c, 1] * y + a[c, 2] * np.sin(2 * x) * y + a[c, 3] * x * y
    u[s.fixed_dofs] = 0.0
    return amp * u
