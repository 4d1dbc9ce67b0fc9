"""Daily load sets: several load cases solved on one density, one cycle-weighted stimulus.

A load set is a list of :class:`LoadCase`: a hip joint force on the head, an abductor
force on the ``abductors`` arc of the greater trochanter (dead tractions over their arcs
and the slice thickness) and a number of cycles per day. The joint force acts on the
head's ``load`` arc as a uniform traction (``contact="arc"``, the arc fixed by the mesh)
or on the part of the head's surface facing it (``contact="facing"``): a traction
parallel to the force, distributed as ``cos(pi/2 * d/beta)`` over the angle ``d`` from the
point where the force's line through the head centre enters the head, zero beyond the
contact half-angle ``beta`` (:func:`facing_shape`), so that each case enters the head
where it points. :class:`LoadSetSolver` solves every case for the same nodal density
with one :class:`~mechanics.solver.MechanicsSolver` (the cases share its sparsity
pattern, its density weights and its factorization cache; each case keeps its own
factorization as the chord / preconditioner of :mod:`mechanics.newton`) and combines the
cases' nodal energies ``psi_neo_i`` into the one per-node stimulus the biology sees:

``"energy"`` (default)
    ``psi = sum_i w_i psi_i`` with ``w_i = n_i / sum_j n_j``: the cycle-weighted
    strain energy of Weinans, Huiskes & Grootenboer (1992) and Jacobs et al. (1997),
    inserted into the mass balance ``Gamma = c [(rho/rho*)^(n-m) psi - psi*]``.
``"stress"``
    Beaupre, Orr & Carter (1990): daily stress stimulus
    ``psi_b = (sum_i n_i sigma_i^m)^(1/m)`` with the effective stress
    ``sigma_i = sqrt(2 E U_i)``. All cases of a node share its density and modulus,
    so ``U_i = (rho/rho*)^n psi_i`` and ``psi_b = (sum n)^(1/m) sqrt(2 E (rho/rho*)^n)
    M^(1/2)`` with the power mean ``M = (sum_i w_i psi_i^(m/2))^(2/m)`` of the case
    energies. ``M`` is what is exchanged: it is an energy, equal to ``psi`` for one
    case, and the constant ``(sum n)^(1/m)`` is absorbed in ``psi*``. Exponent
    ``m = stimulus_exponent`` (4 in Beaupre et al.; 2 gives the "energy" form).
    Only the cycle weighting is taken from Beaupre et al.; the rate law stays the
    mass balance of :mod:`biology`.

With one case both forms return that case's ``psi_neo`` bit for bit, so a one-case
load set is today's single-load model exactly.

Angles (:class:`LoadCase`): degrees from the shaft axis in the frontal plane, the
convention of Carter, Orr & Fyhrie (1989) and the papers that reuse their load set,
in the frame of :mod:`mechanics.geometry` (left femur from the front, x lateral,
medial = -x, y proximal). The joint force presses on the head, pointing distally
(-y); a positive ``joint_angle`` tilts it laterally (+x), i.e. its direction is
``(sin a, -cos a)``. The abductor force pulls the trochanter proximally (+y) towards
the iliac crest; a positive ``abductor_angle`` tilts it medially (-x), direction
``(-sin b, cos b)``. The single-leg stance case (2317 N at 24 deg, abductors 703 N
at 28 deg) therefore pushes the head down and out and pulls the trochanter up and in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import skfem

from .config import check_field_types
from .errors import BoundaryError, ConfigError
from .failure import check_tension_ratio

#: Stimulus forms of a load set (module docstring).
STIMULI = ("energy", "stress")
#: Boundary of the abductor traction (:mod:`mechanics.femur`).
ABDUCTOR_BOUNDARY = "abductors"
#: Where the joint force acts on the head (module docstring).
CONTACTS = ("arc", "facing")
#: The per-case measure: ``psi_neo`` or the failure energy (:mod:`mechanics.failure`).
MEASURES = ("energy", "failure")


@dataclass(frozen=True, kw_only=True)
class LoadCase:
    """One load case of a daily load set (angles: the module docstring).

    Parameters
    ----------
    name
        Label of the case (outputs, figures).
    joint_force
        Hip joint force on the head's ``load`` arc (N, >= 0).
    joint_angle
        Its direction, degrees from the shaft axis, positive lateral, in [-90, 90].
    abductor_force
        Abductor force on the ``abductors`` arc of the greater trochanter (N, >= 0).
    abductor_angle
        Its direction, degrees from the shaft axis, positive medial, in [-90, 90].
    cycles
        Load cycles per day (> 0); the case's weight is ``cycles / sum(cycles)``.
    """

    name: str = "case"
    joint_force: float = 0.0
    joint_angle: float = 0.0
    abductor_force: float = 0.0
    abductor_angle: float = 0.0
    cycles: float = 1.0

    def __post_init__(self) -> None:
        check_field_types(self, ConfigError)
        for f in ("joint_force", "joint_angle", "abductor_force", "abductor_angle", "cycles"):
            v = getattr(self, f)
            if isinstance(v, bool) or not (isinstance(v, int | float) and math.isfinite(v)):
                raise ConfigError(f"LoadCase {self.name!r}: {f} must be a finite number, got {v!r}")
        for f in ("joint_force", "abductor_force"):
            if getattr(self, f) < 0:
                raise ConfigError(
                    f"LoadCase {self.name!r}: {f} must be >= 0 N (the angle gives the "
                    f"direction), got {getattr(self, f)!r}"
                )
        for f in ("joint_angle", "abductor_angle"):
            if not -90.0 <= getattr(self, f) <= 90.0:
                raise ConfigError(
                    f"LoadCase {self.name!r}: {f} must be in [-90, 90] deg from the shaft "
                    f"axis, got {getattr(self, f)!r}"
                )
        if self.cycles <= 0:
            raise ConfigError(
                f"LoadCase {self.name!r}: cycles must be > 0 per day, got {self.cycles!r}"
            )

    def forces(self) -> np.ndarray:
        """``[joint_force, joint_angle, abductor_force, abductor_angle]`` (the FMU inputs)."""
        return np.array(
            [self.joint_force, self.joint_angle, self.abductor_force, self.abductor_angle]
        )


#: The classic 2D proximal-femur load set of Carter, Orr & Fyhrie (1989), reused by
#: Beaupre, Orr & Carter (1990), Weinans et al. (1992) and Jacobs et al. (1997).
CLASSIC_CASES = (
    LoadCase(
        name="single_leg_stance",
        joint_force=2317.0,
        joint_angle=24.0,
        abductor_force=703.0,
        abductor_angle=28.0,
        cycles=6000.0,
    ),
    LoadCase(
        name="extreme_abduction",
        joint_force=1158.0,
        joint_angle=-15.0,
        abductor_force=351.0,
        abductor_angle=-8.0,
        cycles=2000.0,
    ),
    LoadCase(
        name="extreme_adduction",
        joint_force=1548.0,
        joint_angle=56.0,
        abductor_force=468.0,
        abductor_angle=35.0,
        cycles=2000.0,
    ),
)

#: Peak hip contact forces (%BW) of Bergmann et al. (2001), HIP98 averages, and the
#: cycles per day of each activity (order of magnitude from the activity monitoring
#: of hip patients, Morlock et al. 2001: about 6000 walking steps per leg and a few
#: hundred stair steps a day).
ACTIVITY_PEAKS = {
    "walking": (238.0, 6000.0),
    "stairs_up": (251.0, 150.0),
    "stairs_down": (260.0, 150.0),
}
#: Directions of the activity set: the frontal-plane inclination of the peak hip
#: contact force and of the abductors, taken as in the stance case of the classic set
#: (an assumption, see docs/model.md), and the abductor force as 0.30 of the joint
#: force (the ratio of every case of the classic set).
ACTIVITY_JOINT_ANGLE = 24.0
ACTIVITY_ABDUCTOR_ANGLE = 28.0
ACTIVITY_ABDUCTOR_RATIO = 0.30


def activity_cases(body_weight: float) -> tuple[LoadCase, ...]:
    """The activities of example 1 at their peaks as a daily load set (N for ``body_weight``)."""
    out = []
    for name, (pct, cycles) in ACTIVITY_PEAKS.items():
        f = pct / 100.0 * body_weight
        out.append(
            LoadCase(
                name=name,
                joint_force=f,
                joint_angle=ACTIVITY_JOINT_ANGLE,
                abductor_force=ACTIVITY_ABDUCTOR_RATIO * f,
                abductor_angle=ACTIVITY_ABDUCTOR_ANGLE,
                cycles=cycles,
            )
        )
    return tuple(out)


def joint_direction_deg(joint_angle: float) -> float:
    """Direction (deg from +x) of a joint force at ``joint_angle`` from the shaft axis."""
    return joint_angle - 90.0


def abductor_direction_deg(abductor_angle: float) -> float:
    """Direction (deg from +x) of an abductor force at ``abductor_angle`` from the shaft axis."""
    return 90.0 + abductor_angle


def case_weights(cycles: np.ndarray) -> np.ndarray:
    """``w_i = n_i / sum_j n_j`` (k,) from the cycles per day (k,), each > 0."""
    n = np.asarray(cycles, dtype=float)
    if n.ndim != 1 or n.size == 0 or not np.all(np.isfinite(n) & (n > 0)):
        raise ConfigError(f"cycles per day must be k >= 1 finite values > 0, got {n.tolist()}")
    return n / n.sum()


def daily_stimulus(
    psi_cases: np.ndarray,
    weights: np.ndarray,
    stimulus: str = "energy",
    exponent: float = 4.0,
) -> np.ndarray:
    """The per-node stimulus of a load set from the cases' nodal energies.

    Parameters
    ----------
    psi_cases
        (k, N) nodal ``psi_neo`` of each case (MPa, >= 0).
    weights
        (k,) case weights (:func:`case_weights`).
    stimulus
        ``"energy"``: ``sum_i w_i psi_i``; ``"stress"``: ``(sum_i w_i psi_i^(m/2))^(2/m)``
        with ``m = exponent`` (module docstring).

    Returns
    -------
    (N,) stimulus (MPa); for k = 1 the case's energy itself (bit for bit).
    """
    psi_cases = np.asarray(psi_cases, dtype=float)
    w = np.asarray(weights, dtype=float)
    if psi_cases.ndim != 2 or psi_cases.shape[0] != w.size:
        raise ValueError(f"psi_cases must be ({w.size}, N), got {psi_cases.shape}")
    if stimulus not in STIMULI:
        raise ConfigError(f"stimulus must be one of {STIMULI}, got {stimulus!r}")
    if w.size == 1:
        return psi_cases[0].copy()
    if stimulus == "energy":
        return w @ psi_cases
    q = 0.5 * exponent
    return (w @ np.maximum(psi_cases, 0.0) ** q) ** (1.0 / q)


def boundary_shape(solver, boundary: str) -> tuple[np.ndarray, float]:
    """Consistent P2 weights of a uniform traction on ``boundary``: (shape summing to 1, length).

    ``shape[s] = int_boundary phi_s ds / L`` over the scalar P2 dofs ``s``, with ``L``
    the length of the boundary (mm); a total force ``F`` in direction ``a`` is then
    ``f[2 s] = F cos(a) shape[s]``, ``f[2 s + 1] = F sin(a) shape[s]`` (as the
    solver's own ``load`` boundary).
    """
    tm = solver.tmesh
    if boundary not in tm.boundaries:
        raise BoundaryError(
            f"load-set boundary {boundary!r} is missing; the mesh has boundaries "
            f"{sorted(tm.boundaries)} (the shipped femur meshes have 'abductors'; "
            "regenerate a user mesh with it, or set the abductor forces to 0)"
        )
    facets = np.asarray(tm.boundaries[boundary], dtype=np.int64)
    if facets.size == 0:
        raise BoundaryError(f"load-set boundary {boundary!r} is empty")
    fb = skfem.FacetBasis(
        solver.mesh, skfem.ElementTriP2(), facets=facets, intorder=solver.config.intorder
    )
    g = skfem.LinearForm(lambda v, w: v).assemble(fb)
    length = float(g.sum())
    return g / length, length


def head_circle(solver) -> tuple[np.ndarray, float, np.ndarray]:
    """The head's circle and its exposed boundary facets: (centre (2,), radius, facets).

    The centre and radius are the least-squares circle through the vertices of the
    ``load`` arc (which lies on the natural or the prosthetic head); the facets are the
    mesh's boundary facets whose midpoints lie within 2 % of the radius from that circle.
    """
    tm, m = solver.tmesh, solver.mesh
    facets = np.asarray(tm.boundaries.get("load", ()), dtype=np.int64)
    if facets.size == 0:
        raise BoundaryError(
            "contact = 'facing' finds the head from the 'load' boundary, which this mesh "
            f"lacks (boundaries {sorted(tm.boundaries)}); use contact = 'arc' or a mesh "
            "from mechanics.femur"
        )
    nodes = np.unique(m.facets[:, facets])
    x, y = m.p[0, nodes], m.p[1, nodes]
    a = np.c_[2.0 * x, 2.0 * y, np.ones_like(x)]
    sol, *_ = np.linalg.lstsq(a, x**2 + y**2, rcond=None)
    centre = sol[:2]
    r2 = float(sol[2] + centre @ centre)
    span = float(np.ptp(np.arctan2(y - centre[1], x - centre[0])))
    if not (nodes.size >= 3 and r2 > 0.0 and span > 1e-3):
        raise BoundaryError("the 'load' boundary is not an arc of a circle: no head found")
    radius = math.sqrt(r2)
    bf = m.boundary_facets()
    mid = m.p[:, m.facets[:, bf]].mean(axis=1)
    dist = np.linalg.norm(mid - centre[:, None], axis=0)
    return centre, radius, bf[np.abs(dist - radius) < 0.02 * radius]


def facing_shape(
    solver, direction_deg: float, half_angle: float, circle=None
) -> tuple[np.ndarray, float]:
    """P2 weights (summing to 1) of a joint force at ``direction_deg`` on the head facing it.

    The weight density over the head's exposed surface is ``cos(pi/2 * d / beta)`` for
    ``|d| < beta = half_angle`` and 0 beyond, with ``d`` the angle (about the head centre)
    from the entry point ``centre - R (cos a, sin a)`` of the force's line. Returns the
    weights and the fraction of the cosine's full integral that lies on exposed surface
    (1 when the whole contact patch is on the head; less where it runs onto the neck).
    """
    centre, radius, facets = head_circle(solver) if circle is None else circle
    if not (math.isfinite(half_angle) and 0.0 < half_angle <= 90.0):
        raise ConfigError(f"contact half-angle must be in (0, 90] deg, got {half_angle!r}")
    tc = math.radians(direction_deg + 180.0)
    beta = math.radians(half_angle)

    def density(x):
        d = np.angle(np.exp(1j * (np.arctan2(x[1] - centre[1], x[0] - centre[0]) - tc)))
        return np.where(np.abs(d) < beta, np.cos(0.5 * np.pi * d / beta), 0.0)

    fb = skfem.FacetBasis(solver.mesh, skfem.ElementTriP2(), facets=facets, intorder=6)
    g = skfem.LinearForm(lambda v, w: density(w.x) * v).assemble(fb)
    total = float(g.sum())
    full = radius * 4.0 * beta / np.pi  # int cos(pi d / 2 beta) R dd over |d| < beta
    if not total > 0.0:
        raise BoundaryError(
            f"a joint force at {direction_deg:g} deg from +x enters the head where it has no "
            "surface (inside the neck): check the joint angle"
        )
    return g / total, total / full


@dataclass(frozen=True)
class LoadSetSolution:
    """The solution of every case of a load set for one density.

    Attributes
    ----------
    u
        (k, n_dofs) displacements.
    psi_cases
        (k, N) nodal ``psi_neo`` per case.
    psi
        (N,) the daily stimulus (:func:`daily_stimulus`).
    newton
        The k :class:`~mechanics.newton.NewtonResult` (in case order).
    """

    u: np.ndarray
    psi_cases: np.ndarray
    psi: np.ndarray
    newton: tuple

    @property
    def converged(self) -> bool:
        """True if every case converged."""
        return all(r.converged for r in self.newton)

    @property
    def iterations(self) -> int:
        """Newton iterations summed over the cases."""
        return int(sum(r.iterations for r in self.newton))

    def message(self) -> str:
        """The message of the first case that did not converge ('' if all did)."""
        for i, r in enumerate(self.newton):
            if not r.converged:
                return f"load case {i + 1}: {r.message}"
        return ""


class LoadSetSolver:
    """Every case of a daily load set on one :class:`~mechanics.solver.MechanicsSolver`.

    Parameters
    ----------
    solver
        The mechanics solver (its mesh needs the ``abductors`` boundary when an
        abductor force is nonzero).
    cycles
        (k,) cycles per day of the cases.
    stimulus, exponent
        The stimulus form and Beaupre's exponent m (module docstring).
    contact, contact_half_angle
        Where the joint force acts: ``"arc"`` (the solver's ``load`` arc, uniform) or
        ``"facing"`` (:func:`facing_shape`, half-angle in degrees).
    measure, tension_ratio
        Each case's nodal measure: ``"energy"`` (``psi_neo``) or ``"failure"`` (the energy
        of Hoffman's effective stress with ``S_c / S_t = tension_ratio``,
        :mod:`mechanics.failure`; no exact density sensitivity).

    The cases are solved one after the other on the solver's pattern, density
    weights and factorization cache (:class:`~mechanics.linalg.FactorCache`, which
    keeps at least 2k + 1 factorizations and evicts the other cases' current ones last):
    each case selects its own kept factorization (the last one made while solving it)
    as the chord of its next solve, starts Newton from its own previous displacement,
    and runs on its own residual-pass context (``MechanicsSolver.pass_context``), so
    that its first residual there is only re-weighted for the new density and its
    energy at the solution needs no pass (the work of a solver of its own). One
    factorization shared by all cases does not work as a chord: the cases' deformed
    configurations differ by centimetres of bending (finite rotations), and a chord step
    with another case's tangent grows the residual by 10-100 times (measured on the
    coarse femur).
    """

    def __init__(
        self,
        solver,
        cycles: np.ndarray,
        *,
        stimulus: Literal["energy", "stress"] = "energy",
        exponent: float = 4.0,
        contact: Literal["arc", "facing"] = "arc",
        contact_half_angle: float = 45.0,
        measure: Literal["energy", "failure"] = "energy",
        tension_ratio: float = 1.5,
    ) -> None:
        if measure not in MEASURES:
            raise ConfigError(f"load-set measure must be one of {MEASURES}, got {measure!r}")
        if contact not in CONTACTS:
            raise ConfigError(f"load-set contact must be one of {CONTACTS}, got {contact!r}")
        if not (math.isfinite(contact_half_angle) and 0.0 < contact_half_angle <= 90.0):
            raise ConfigError(
                f"load-set contact half-angle must be in (0, 90] deg, got {contact_half_angle!r}"
            )
        if stimulus not in STIMULI:
            raise ConfigError(f"load-set stimulus must be one of {STIMULI}, got {stimulus!r}")
        if not (math.isfinite(exponent) and exponent >= 1.0):
            raise ConfigError(f"load-set stimulus exponent must be >= 1, got {exponent!r}")
        self.solver = solver
        self.weights = case_weights(cycles)
        self.k = int(self.weights.size)
        self.stimulus = stimulus
        self.exponent = float(exponent)
        self.measure = measure
        self.tension_ratio = check_tension_ratio(tension_ratio)
        self.n_coupling = int(solver.n_coupling)
        self.n_dofs = int(solver.n_dofs)
        self._abd_shape: np.ndarray | None = None
        self.contact = contact
        self.contact_half_angle = float(contact_half_angle)
        #: facing contact: the head circle, and the joint-force shape per direction
        self._circle = None
        self._joint_shapes: dict[float, np.ndarray] = {}
        #: facing contact: the smallest fraction of a cosine patch on the head so far
        self.contact_fraction = 1.0
        cache = getattr(solver, "factor_cache", None)
        if cache is not None:
            cache.keep = max(cache.keep, 2 * self.k + 1)
        #: anchor digest of each case's last factorization (None: none yet)
        self.keys: list[bytes | None] = [None] * self.k
        #: each case's own solver context between its solves: the refresh rules'
        #: counters and the last accepted solve (None: a fresh case)
        self._ctx: list[tuple | None] = [None] * self.k
        #: each case's own residual-pass context (``MechanicsSolver.pass_context``: the
        #: stress and energy of its last pass, in its own buffers; None: a fresh one)
        self._pass: list[tuple | None] = [None] * self.k

    def _enter(self, i: int) -> None:
        """Give the solver case ``i``'s context (k > 1)."""
        cache = self.solver.factor_cache
        ctx = self._ctx[i]
        if ctx is None:
            cache.stale_iterations = cache.excess_iterations = 0
            self.solver._accepted = None
        else:
            cache.stale_iterations, cache.excess_iterations, self.solver._accepted = ctx

    def _leave(self, i: int) -> None:
        cache = self.solver.factor_cache
        self._ctx[i] = (cache.stale_iterations, cache.excess_iterations, self.solver._accepted)

    def case_anchors(self) -> list[dict[str, np.ndarray]]:
        """Each case's factorization anchor and context, as ``MechanicsSolver.factor_anchor``.

        ``{"u", "rho"}`` of the case's kept factorization (empty arrays: none),
        ``"counters"`` its refresh counters and ``"accepted"`` the digest of its last
        accepted solve (empty: none). Part of an owner's state, with
        :meth:`set_case_anchors` (a state restored in exact mode then finds the same
        factorization and context for every case and repeats a step bit for bit).
        """
        cache = getattr(self.solver, "factor_cache", None)
        out = []
        for i, key in enumerate(self.keys):
            entry = None if cache is None or key is None else cache._lus.get(key)
            d = {"u": np.zeros(0), "rho": np.zeros(0)}
            if entry is not None:
                d = {"u": entry[1][0].copy(), "rho": entry[1][1].copy()}
            ctx = self._ctx[i]
            d["counters"] = np.zeros(0) if ctx is None else np.array(ctx[:2], dtype=float)
            acc = None if ctx is None else ctx[2]
            d["accepted"] = (
                np.zeros(0, dtype=np.uint8)
                if acc is None
                else np.frombuffer(acc.digest, dtype=np.uint8).copy()
            )
            out.append(d)
        return out

    def set_case_anchors(self, anchors: list[dict[str, np.ndarray]]) -> None:
        """Select (or factorize again) each case's factorization and restore its context.

        ``anchors`` as from :meth:`case_anchors`. The factorization current before the
        call may change: an owner restores its own current anchor afterwards
        (``MechanicsSolver.set_factor_anchor``).
        """
        cache = getattr(self.solver, "factor_cache", None)
        if cache is None:
            return
        if len(anchors) != self.k:
            raise ValueError(f"{len(anchors)} case anchors for {self.k} load cases")
        cache.keep = max(cache.keep, 2 * self.k + 1)
        for i, d in enumerate(anchors):
            u = np.asarray(d.get("u", np.zeros(0)), dtype=float)
            rho = np.asarray(d.get("rho", np.zeros(0)), dtype=float)
            counters = np.asarray(d.get("counters", np.zeros(0)), dtype=float)
            accepted = np.asarray(d.get("accepted", np.zeros(0)))
            fresh = counters.size == 0 and accepted.size == 0
            if counters.size == 0:
                counters = np.zeros(2)
            anchor = {"u": u, "rho": rho, "counters": counters, "accepted": accepted}
            key = None if u.size == 0 else cache.anchor_key(u, rho)
            if key is not None and cache.select(key):
                # the kept factorization: only the context (no new factorization)
                self.solver.set_factor_anchor({**anchor, "u": np.zeros(0)})
                cache.select(key)
            else:
                self.solver.set_factor_anchor(anchor)
            self.keys[i] = key
            self._leave(i)
            if fresh:
                self._ctx[i] = None

    def check_forces(self, forces: np.ndarray) -> np.ndarray:
        """Validate (k, 4) case forces ``[joint_force, joint_angle, abd_force, abd_angle]``."""
        f = np.asarray(forces, dtype=float)
        if f.shape != (self.k, 4):
            raise ValueError(f"load-set forces must have shape ({self.k}, 4), got {f.shape}")
        if not np.all(np.isfinite(f)):
            raise ValueError("load-set forces must be finite")
        if np.any(f[:, [0, 2]] < 0):
            raise ValueError("load-set force magnitudes must be >= 0 N (the angle gives the sign)")
        if np.any(np.abs(f[:, [1, 3]]) > 90.0):
            raise ValueError("load-set angles must be in [-90, 90] deg from the shaft axis")
        return f

    def external_force(self, forces_i: np.ndarray) -> np.ndarray:
        """Nodal force (n_dofs,) of one case ``[joint_force, joint_angle, abd_force, abd_angle]``.

        Angles from the shaft axis (:class:`LoadCase`).
        """
        jf, ja, af, aa = (float(x) for x in forces_i)
        if self.contact == "arc":
            f = self.solver.external_force(jf, joint_direction_deg(ja))
        else:
            f = np.zeros(self.n_dofs)
            if jf != 0.0:
                g = self._facing(joint_direction_deg(ja))
                a = np.deg2rad(joint_direction_deg(ja))
                f[0::2] = jf * np.cos(a) * g
                f[1::2] = jf * np.sin(a) * g
        if af != 0.0:
            if self._abd_shape is None:
                self._abd_shape, _ = boundary_shape(self.solver, ABDUCTOR_BOUNDARY)
            a = np.deg2rad(abductor_direction_deg(aa))
            f[0::2] += af * np.cos(a) * self._abd_shape
            f[1::2] += af * np.sin(a) * self._abd_shape
        return f

    def _facing(self, direction_deg: float) -> np.ndarray:
        """The facing-contact shape of a joint force direction (kept per direction)."""
        g = self._joint_shapes.get(direction_deg)
        if g is None:
            if self._circle is None:
                self._circle = head_circle(self.solver)
            g, frac = facing_shape(
                self.solver, direction_deg, self.contact_half_angle, self._circle
            )
            self.contact_fraction = min(self.contact_fraction, frac)
            if len(self._joint_shapes) > 64:  # forces that vary in time: keep the last ones
                self._joint_shapes.clear()
            self._joint_shapes[direction_deg] = g
        return g

    def case_measure(self, u: np.ndarray) -> np.ndarray:
        """(N,) nodal measure of one case's displacement: ``psi_neo`` or ``psi_f`` (``measure``)."""
        if self.measure == "failure":
            return self.solver.failure_psi_nodal(u, self.tension_ratio)
        return self.solver.psi_nodal(u)

    def psi_cases(self, u: np.ndarray) -> np.ndarray:
        """(k, N) nodal case measures (:meth:`case_measure`) of ``u`` (k, n_dofs)."""
        return np.array([self.case_measure(ui) for ui in u]).reshape(self.k, self.n_coupling)

    def stimulus_of(self, psi_cases: np.ndarray) -> np.ndarray:
        """The daily stimulus (N,) of (k, N) case energies."""
        return daily_stimulus(psi_cases, self.weights, self.stimulus, self.exponent)

    def stimulus_derivative(self, psi_cases: np.ndarray) -> np.ndarray:
        """(k, N) ``d psi / d psi_i`` of the daily stimulus at the case energies (k, N).

        ``"energy"``: ``w_i``; ``"stress"`` (``q = m / 2``):
        ``w_i psi_i^(q-1) psi^(1-q)``, 0 where the stimulus is 0.
        """
        pc = np.asarray(psi_cases, dtype=float).reshape(self.k, self.n_coupling)
        w = self.weights[:, None]
        if self.k == 1:
            return np.ones_like(pc)
        if self.stimulus == "energy":
            return np.broadcast_to(w, pc.shape).copy()
        q = 0.5 * self.exponent
        pc = np.maximum(pc, 0.0)
        psi = self.stimulus_of(pc)
        with np.errstate(divide="ignore", invalid="ignore"):
            d = w * pc ** (q - 1.0) * psi[None, :] ** (1.0 - q)
        return np.where(np.isfinite(d) & (psi[None, :] > 0.0), d, 0.0)

    def density_sensitivity(
        self, u: np.ndarray, rho: np.ndarray | None, drho: np.ndarray
    ) -> np.ndarray:
        """``(d psi / d rho) . drho`` of the daily stimulus at the cases' equilibria.

        ``u`` (k, n_dofs) the converged displacements of every case for ``rho`` (a
        :meth:`solve`'s ``u``); ``drho`` (N,) or (N, m). Each case's exact product
        (:meth:`mechanics.solver.MechanicsSolver.density_sensitivity`, with that case's
        kept factorization) is weighted by :meth:`stimulus_derivative`: k linear solves
        per product. The solver keeps the matrices of all k states for the next
        products.
        """
        u = np.asarray(u, dtype=float)
        if u.shape != (self.k, self.n_dofs):
            raise ValueError(f"u must have shape ({self.k}, {self.n_dofs}), got {u.shape}")
        if self.measure != "energy":
            raise ConfigError(
                f"the exact density sensitivity needs measure = 'energy', not {self.measure!r}"
            )
        s = self.solver
        s.sensitivity_keep = max(getattr(s, "sensitivity_keep", 1), self.k)
        D = self.stimulus_derivative(self.psi_cases(u))
        out = None
        for i in range(self.k):
            key = self.keys[i] if self.k > 1 else None
            di = s.density_sensitivity(u[i], rho, drho, factor_key=key)
            term = (D[i][:, None] * di) if di.ndim == 2 else D[i] * di
            out = term if out is None else out + term
        return out

    def solve(
        self, rho: np.ndarray | None, forces: np.ndarray, u0: np.ndarray | None = None
    ) -> LoadSetSolution:
        """Solve every case for the density ``rho`` (N,), from ``u0`` (k, n_dofs) or zero.

        Returns the cases' solutions; a case that did not converge leaves its start
        in ``u`` and is reported by ``newton`` (``converged`` False).
        """
        forces = self.check_forces(forces)
        if u0 is None:
            u0 = np.zeros((self.k, self.n_dofs))
        u0 = np.asarray(u0, dtype=float)
        if u0.shape != (self.k, self.n_dofs):
            raise ValueError(f"u0 must have shape ({self.k}, {self.n_dofs}), got {u0.shape}")
        rho = self.solver.check_density(rho)
        us, res, pcs = [], [], []
        cache = getattr(self.solver, "factor_cache", None)
        own_pass = self.k > 1 and hasattr(self.solver, "pass_context")
        if own_pass:
            # each case runs on its own pass context; the solver's is given back after
            outer = self.solver.pass_context()
        if cache is not None and self.k > 1:
            # only the cases' factorizations, in case order: what is evicted next then
            # depends on them alone (a restored state repeats a step bit for bit)
            cache.keep = max(cache.keep, 2 * self.k + 1)
            cache.retain([key for key in self.keys if key is not None])
        for i in range(self.k):
            if cache is not None and self.k > 1:
                cache.keep = max(cache.keep, 2 * self.k + 1)
                # the case's own factorization, or none (a fresh one at its start)
                key = self.keys[i]
                if key is None or not cache.select(key):
                    cache.clear()
                # a case that factorizes many times (a cold start) evicts its own older
                # factorizations, not the other cases' current ones
                cache.pinned = frozenset(
                    k for j, k in enumerate(self.keys) if j != i and k is not None
                )
            multi = cache is not None and self.k > 1
            if multi:
                self._enter(i)
            if own_pass:
                self.solver.set_pass_context(self._pass[i])
            try:
                sol = self.solver.solve_with_force(rho, self.external_force(forces[i]), u0[i])
                if cache is not None and cache.current_key is not None:
                    # the digest the cache keeps it under (no new hash of u and rho)
                    self.keys[i] = cache.current_key
                if multi:
                    self._leave(i)
                res.append(sol.newton)
                us.append(sol.u if sol.newton.converged else u0[i].copy())
                if own_pass and sol.newton.converged:
                    # the case's energy while its last pass (at its solution) is current
                    pcs.append(self.case_measure(us[-1]))
            finally:
                if cache is not None:
                    cache.pinned = frozenset()
                if own_pass:
                    self._pass[i] = self.solver.pass_context()
                    self.solver.set_pass_context(outer)
        u = np.array(us)
        if all(r.converged for r in res):
            if own_pass:
                pc = np.array(pcs).reshape(self.k, self.n_coupling)
            else:
                pc = self.psi_cases(u)
            psi = self.stimulus_of(pc)
        else:
            pc = np.full((self.k, self.n_coupling), np.nan)
            psi = np.full(self.n_coupling, np.nan)
        return LoadSetSolution(u=u, psi_cases=pc, psi=psi, newton=tuple(res))
