"""Mechanics.fmu: quasi-static finite-strain femur (``mechanics.MechanicsSolver``) as a slave.

Variables (N coupling nodes, order of ``resources/model/coupling.npz``):

- inputs ``rho[1..N]`` (kg/m3, nodal density, finite and > 0), ``load`` (N, total
  force on the head), ``load_angle`` (deg from +x; -90 is -y);
- outputs ``psi[1..N]`` (MPa, nodal psi_neo, lumped P1 projection), per zone
  ``<zone>.von_mises`` (MPa), ``<zone>.strain`` (1, equivalent Green-Lagrange strain),
  ``<zone>.psi`` (MPa) (area averages), ``head_displacement.x`` / ``.y`` (mm, mean over
  the load boundary), ``max_von_mises`` (MPa), ``newton_iterations`` (1), and the cost
  counters ``factorizations`` (1) and ``factorization_time`` (s): the sparse
  factorizations of the tangent made so far by this instance and their wall time
  (cumulative, not rolled back by ``fmi2SetFMUstate``);
- parameters: every numeric field of :class:`mechanics.config.MechanicsConfig`
  (``materials.<region>.lam`` ..., ``thickness``, ``newton.rtol`` ...; Integers
  ``newton.max_iter``, ``newton.max_substeps``, ``intorder``);
- the FMU-level Integer parameter ``warm_start`` (not a ``MechanicsConfig`` field):
  what ``fmi2SetFMUstate`` does with the Newton start and the factorization, see
  :data:`WARM_START_DESCRIPTION`.
- with a load history in the build that needs no outside file, the Integer parameter
  ``load_history`` (:data:`LOAD_HISTORY_DESCRIPTION`): 1 makes the FMU apply the
  scenario's load at the end of every step itself (for hosts that cannot feed a
  time-varying input, such as an SSP tool);
- the String parameters ``result_dir``, ``result_times`` (:mod:`fmus.results`).

Daily load set (a scenario with ``loads.kind = "daily"``, :mod:`mechanics.loadset`):
the structural Integer parameter ``n_cases`` (k, fixed when the FMU is built), per case
the inputs ``case<i>.joint_force`` (N), ``case<i>.joint_angle`` (deg from the shaft
axis, positive lateral), ``case<i>.abductor_force`` (N), ``case<i>.abductor_angle``
(deg from the shaft axis, positive medial) and the parameter ``case<i>.cycles``
(per day), the Integer parameter ``stimulus`` (0 = energy, 1 = stress) and the Real
parameter ``stimulus_exponent``; with ``loads.measure = "failure"`` in the build also the
Integer parameter ``measure`` (0 = energy, 1 = failure) and the Real parameter
``tension_ratio`` (:mod:`mechanics.failure`). Every ``doStep`` then solves all k cases for the
held density and ``psi`` is their daily stimulus (``load`` and ``load_angle`` are not
used); the zone outputs and ``head_displacement`` are those of case 1, and the FMU
state holds every case's displacement and kept factorization.

``doStep(t, H)`` solves equilibrium for the inputs held (their values at t + H),
starting Newton from the previous displacement (``warm_start`` = 0) or from the
latest solution computed (``warm_start`` = 1; the same displacement unless a state was
restored). ``warm_start`` = 1 also changes the factorization policy of every step (one
kept instead of four, a new factorization after a slow solve), so its results differ from
0 within the Newton tolerance even without any state call. Newton failure: fmi2Discard, state
unchanged.

``fmi2GetDirectionalDerivative`` (unknowns ``psi[i]``, knowns ``rho[j]``) depends on the
Integer parameter ``directional_derivative`` (:data:`DERIVATIVE_DESCRIPTION`): 0 (default)
gives a documented approximation, the diagonal ``d psi_i / d rho_i = -n psi_i / rho_i`` at
the current inputs and outputs
(:meth:`mechanics.outputs.SolutionOutputs.local_psi_density_slope`): what the
coupling's local initial Jacobian needs, not the exact derivative (which is not
diagonal: the load redistributes when one node's density changes); 1 gives the exact
derivative of the last solution (:mod:`mechanics.sensitivity`; with a load set, of the
daily stimulus), one linear solve with the kept factorization per call.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fmus import config_io
from fmus.base import FmuError, VectorCore, VectorSlave
from mechanics.config import INTORDER_RANGE
from mechanics.state import SolverState

#: (minimum, maximum) of the Integer parameters taken from ``MechanicsConfig`` (default
#: (1, None)), as the configuration checks them
INTEGER_BOUNDS = {"intorder": INTORDER_RANGE, "newton.max_substeps": (0, None)}

#: Load kinds whose history the FMU can apply itself (``load_history = 1``): those that
#: need no file outside the FMU.
LOAD_HISTORY_KINDS = ("growth", "walking", "stairs_up", "stairs_down", "constant")
LOAD_HISTORY_DESCRIPTION = (
    "0 = the force is the inputs load and load_angle (default); 1 = the scenario's load "
    "history built into the FMU: every doStep(t, H) sets load and load_angle to their "
    "values at t + H (backward Euler, as bone-cosim's master), the initial equilibrium "
    "to those at the start time"
)

#: ``directional_derivative`` values (the Integer parameter of the FMU).
DERIVATIVE_LOCAL, DERIVATIVE_EXACT = 0, 1
DERIVATIVE_DESCRIPTION = (
    "what fmi2GetDirectionalDerivative of psi[i] with respect to rho[j] returns: 0 = the "
    "local diagonal approximation -n psi_i / rho_i (default; no solve); 1 = the exact "
    "derivative at the last solution (the density it was computed with): one linear solve "
    "with the kept factorization per call (a few triangular solves when that "
    "factorization is stale), no new factorization while one is kept"
)

#: ``warm_start`` values (the Integer parameter of the FMU).
WARM_START_STATE, WARM_START_LATEST = 0, 1
WARM_START_DESCRIPTION = (
    "after fmi2SetFMUstate: 0 = state (default): Newton starts from the displacement of "
    "the restored state with the factorization anchored in it, a restored step repeats "
    "bit for bit; 1 = latest: Newton starts from the latest solution computed and keeps "
    "the current factorization (much cheaper inside a coupling loop that rolls back at "
    "every iteration; the result differs within the Newton tolerance). A state that was "
    "deserialized, or restored with no step computed yet, is always restored as in 0. "
    "1 also acts at every step, restores or not: the solver keeps one factorization "
    "instead of four and factorizes again after a slow solve, so even a run without "
    "state calls differs from 0 within the Newton tolerance; and a solve may stop at "
    "newton.forcing times its initial residual (for a master that repeats each step "
    "until the coupling converges; with 0 every solve is exact)."
)


def load_tagged_mesh(path: Path):
    """Read the mesh container written by :func:`fmus.build.save_tagged_mesh`."""
    import skfem

    from mechanics.mesh import TaggedMesh

    with np.load(path, allow_pickle=False) as z:
        groups: dict[str, dict[str, np.ndarray]] = {"regions": {}, "boundaries": {}, "zones": {}}
        for key in z.files:
            kind, _, name = key.partition(":")
            if kind in groups:
                groups[kind][name] = np.array(z[key], dtype=np.int64)
        mesh = skfem.MeshTri(np.array(z["p"]), np.array(z["t"]))
    return TaggedMesh(mesh=mesh, **groups)


class MechanicsModel(VectorCore):
    """Quasi-static equilibrium of the femur slice for the held density and load."""

    description = "Finite-strain quasi-static femur mechanics (P2, density-weighted neo-Hookean)"
    author = "bone-cosim"
    model_options = {**VectorCore.model_options, "providesDirectionalDerivative": True}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        model = self.resources_dir / "model"
        from mechanics.config import MechanicsConfig

        self._tree = config_io.read_table(model / "fmu_config.toml", "mechanics", MechanicsConfig)
        with np.load(model / "coupling.npz", allow_pickle=False) as c:
            self.n_nodes = int(c["nodes"].size)
            self.zone_names = [str(z) for z in c["zone_names"]]
        leaves = config_io.numeric_leaves(self._tree)
        self._param_starts = dict(leaves)
        self._register_variables(leaves)
        from mechanics.activities import LoadConfig

        self._register_load_set(
            config_io.read_table(model / "fmu_config.toml", "loads", LoadConfig, optional=True)
        )
        # registered after every other Integer: their value references are unchanged
        self.add_integer(
            "directional_derivative",
            description=DERIVATIVE_DESCRIPTION,
            start=DERIVATIVE_LOCAL,
            minimum=DERIVATIVE_LOCAL,
            maximum=DERIVATIVE_EXACT,
            choices="0 = local diagonal, 1 = exact",
        )
        self.add_result_parameters()  # String parameters: value references after the rest
        self.finalize_variables()
        # outputs other than psi and newton_iterations are computed on demand after a
        # step (a coupling iteration reads only psi; the post-processing costs about a
        # quarter of a chord Newton solve at paper size)
        self._lazy = np.ones(self._values.size, dtype=bool)
        for name in ("psi", "newton_iterations", "factorizations", "factorization_time"):
            self._lazy[self._slices[name]] = False
        for spec in self._real_specs:
            if spec.causality != "output":
                self._lazy[self._slices[spec.name]] = False
        # the counters are read from the solver at every get: never served by the shim
        for name in ("factorizations", "factorization_time"):
            self._c_direct[self._slices[name]] = 0
        self._pending: tuple[np.ndarray, np.ndarray] | None = None
        # the zone averages alone are computed on the zones' elements when only they are
        # read (a host reading them after every step pays for the zones, not the body);
        # _zones_for is the pending solution they were computed for
        self._zone_out = np.zeros(self._values.size, dtype=bool)
        for z in self.zone_names:
            for q in ("von_mises", "strain", "psi"):
                self._zone_out[self._slices[f"{z}.{q}"]] = True
        self._zones_for: tuple[np.ndarray, np.ndarray] | None = None
        self.solver = None
        self._solver_key = None
        self._tmesh = None
        #: the displacement of the current state (what the FMU state carries; case 1's
        #: with a load set), the latest solution and the factorization anchor: the
        #: solver's state API
        self.state = SolverState(None)
        #: the load set's solver (built with the mechanics solver) and every case's
        #: displacement (k, n_dofs) of the current state / of the latest solve
        self._ls = None
        self._ls_key = None
        self.us: np.ndarray | None = None
        self._latest_us: np.ndarray | None = None
        #: the density the current state's displacement was computed with
        self._solution_rho: np.ndarray | None = None

    def _register_variables(self, leaves: dict) -> None:
        """The FMU's variables: inputs, outputs, the configuration's parameters, counters."""
        rho_start = next(
            (v for k, v in leaves.items() if k.startswith("materials.") and k.endswith(".rho_ref")),
            800.0,
        )
        n = self.n_nodes
        self.add_real(
            "rho",
            size=n,
            causality="input",
            unit="kg/m3",
            description="nodal apparent bone density",
            start=float(rho_start),
            positive=True,
        )
        self.add_real(
            "load", causality="input", unit="N", description="total force on the head", start=0.0
        )
        self.add_real(
            "load_angle",
            causality="input",
            unit="deg",
            description="direction of the force, degrees from +x (-90 is -y)",
            start=-90.0,
        )
        self.add_real(
            "psi",
            size=n,
            causality="output",
            unit="MPa",
            description="nodal strain energy density psi_neo of the base material",
        )
        for z in self.zone_names:
            self.add_real(
                f"{z}.von_mises", causality="output", unit="MPa", description=f"{z} mean von Mises"
            )
            self.add_real(
                f"{z}.strain",
                causality="output",
                unit="1",
                description=f"{z} mean equivalent Green-Lagrange strain",
            )
            self.add_real(
                f"{z}.psi", causality="output", unit="MPa", description=f"{z} mean psi_neo"
            )
        for c in ("x", "y"):
            self.add_real(
                f"head_displacement.{c}",
                causality="output",
                unit="mm",
                description=f"mean {c} displacement of the loaded boundary",
            )
        self.add_real(
            "max_von_mises", causality="output", unit="MPa", description="maximum von Mises stress"
        )
        self.add_real(
            "newton_iterations",
            causality="output",
            unit="1",
            description="Newton iterations of the last solve",
        )
        self._real_params = [k for k, v in leaves.items() if isinstance(v, float)]
        self._int_params = [k for k, v in leaves.items() if isinstance(v, int)]
        for k in self._real_params:
            self.add_real(
                k,
                causality="parameter",
                unit=_unit(k),
                description=f"MechanicsConfig.{k}",
                start=leaves[k],
            )
        for k in self._int_params:
            lo, hi = INTEGER_BOUNDS.get(k, (1, None))
            self.add_integer(
                k, description=f"MechanicsConfig.{k}", start=leaves[k], minimum=lo, maximum=hi
            )
        # FMU-level option, not a MechanicsConfig field (registered last: the value
        # references of the other Integer parameters are unchanged)
        self.add_integer(
            "warm_start",
            description=WARM_START_DESCRIPTION,
            start=WARM_START_STATE,
            minimum=WARM_START_STATE,
            maximum=WARM_START_LATEST,
            choices="0 = state, 1 = latest",
        )
        # cost counters of the solver's sparse factorizations (cumulative, never rolled
        # back by a state restore: they are read from the solver when read); registered
        # last, so the value references of the variables above are unchanged
        self.add_real(
            "factorizations",
            causality="output",
            unit="1",
            description="sparse factorizations of the tangent made so far (cost counter)",
        )
        self.add_real(
            "factorization_time",
            causality="output",
            unit="s",
            description="wall time spent in those factorizations (cost counter)",
        )

    @property
    def u(self) -> np.ndarray | None:
        """Displacement of the current state (None before initialization)."""
        return self.state.u

    def _register_load_set(self, loads_tree) -> None:
        """The load-set variables (registered last: the other value references stay)."""
        self.n_cases = 0
        self._history = None
        if not loads_tree:
            return
        from mechanics.activities import LoadConfig

        loads = config_io.from_mapping(LoadConfig, loads_tree, "loads")
        if loads.kind in LOAD_HISTORY_KINDS:
            # the scenario's load history, applied by the FMU itself when asked (a host
            # that cannot feed a time-varying input: an SSP tool, fmusim)
            self._history = loads
            self.add_integer(
                "load_history",
                description=LOAD_HISTORY_DESCRIPTION,
                start=0,
                minimum=0,
                maximum=1,
                choices="0 = the inputs, 1 = the scenario's load history",
            )
        if loads.kind != "daily":
            return
        cases = loads.daily_cases()
        k = self.n_cases = len(cases)
        self.add_integer(
            "n_cases",
            description="number of load cases of the daily load set (structural: fixed "
            "when the FMU is built)",
            start=k,
            minimum=k,
            maximum=k,
        )
        self.add_integer(
            "stimulus",
            description="daily stimulus of the load set",
            start=0 if loads.stimulus == "energy" else 1,
            minimum=0,
            maximum=1,
            choices="0 = energy, 1 = stress",
        )
        self.add_real(
            "stimulus_exponent",
            causality="parameter",
            unit="1",
            description="exponent m of the stress stimulus (Beaupre et al. 1990)",
            start=float(loads.stimulus_exponent),
        )
        self.add_integer(
            "contact",
            description="where the joint force acts on the head",
            start=0 if loads.contact == "arc" else 1,
            minimum=0,
            maximum=1,
            choices="0 = the load arc (uniform), 1 = the surface facing the force (cosine)",
        )
        self.add_real(
            "contact_half_angle",
            causality="parameter",
            unit="deg",
            description="half-angle of the facing contact patch (contact = 1)",
            start=float(loads.contact_half_angle),
            positive=True,
        )
        self._measure = loads.measure != "energy"
        if self._measure:  # only when the scenario asks for it: other FMUs are unchanged
            self.add_integer(
                "measure",
                description="per-case measure of the load set",
                start=1,
                minimum=0,
                maximum=1,
                choices="0 = energy psi_neo, 1 = failure energy (Hoffman effective stress)",
            )
            self.add_real(
                "tension_ratio",
                causality="parameter",
                unit="1",
                description="compressive over tensile strength S_c / S_t (measure = 1)",
                start=float(loads.tension_ratio),
                positive=True,
            )
        units = {"joint_force": "N", "joint_angle": "deg", "abductor_force": "N"}
        what = {
            "joint_force": "hip joint force on the head",
            "joint_angle": "joint force direction, deg from the shaft axis (+ lateral)",
            "abductor_force": "abductor force on the greater trochanter",
            "abductor_angle": "abductor force direction, deg from the shaft axis (+ medial)",
        }
        for i, c in enumerate(cases, start=1):
            for q, v in zip(what, c.forces(), strict=True):
                self.add_real(
                    f"case{i}.{q}",
                    causality="input",
                    unit=units.get(q, "deg"),
                    description=f"load case {i} ({c.name}): {what[q]}",
                    start=float(v),
                )
            self.add_real(
                f"case{i}.cycles",
                causality="parameter",
                unit="1",
                description=f"load case {i} ({c.name}): cycles per day",
                start=float(c.cycles),
                positive=True,
            )

    def _load_set(self):
        """The :class:`mechanics.loadset.LoadSetSolver` for the current parameters."""
        import mechanics.errors
        from mechanics.loadset import LoadSetSolver

        k = self.n_cases
        cycles = tuple(self.real(f"case{i}.cycles") for i in range(1, k + 1))
        key = (
            id(self.solver),
            cycles,
            self.integer("stimulus"),
            self.real("stimulus_exponent"),
            self.integer("contact"),
            self.real("contact_half_angle"),
        )
        measure = {}
        if getattr(self, "_measure", False):
            measure = {
                "measure": ("energy", "failure")[self.integer("measure")],
                "tension_ratio": self.real("tension_ratio"),
            }
            key += tuple(measure.values())
        if self._ls is None or key != self._ls_key:
            try:
                self._ls = LoadSetSolver(
                    self.solver,
                    np.array(cycles),
                    stimulus=("energy", "stress")[self.integer("stimulus")],
                    exponent=self.real("stimulus_exponent"),
                    contact=("arc", "facing")[self.integer("contact")],
                    contact_half_angle=self.real("contact_half_angle"),
                    **measure,
                )
            except mechanics.errors.MechanicsError as exc:
                raise FmuError(f"invalid load set: {exc}") from None
            self._ls_key = key
        return self._ls

    def _case_forces(self) -> np.ndarray:
        q = ("joint_force", "joint_angle", "abductor_force", "abductor_angle")
        return np.array(
            [[self.real(f"case{i}.{x}") for x in q] for i in range(1, self.n_cases + 1)]
        )

    def _solve_set(self, u0: np.ndarray | None):
        """Every case for the held inputs from ``u0`` (k, n_dofs) (default: the state's)."""
        import mechanics.errors

        if u0 is None:
            u0 = self.us
        try:
            return self._load_set().solve(self.array("rho").copy(), self._case_forces(), u0)
        except (mechanics.errors.MechanicsError, ValueError) as exc:
            raise FmuError(str(exc)) from None

    # ------------------------------------------------------------------ numerics
    def _parameter_values(self) -> dict:
        values = {k: self.real(k) for k in self._real_params}
        values.update({k: self.integer(k) for k in self._int_params})
        return values

    def _check_material_regions(self, values: dict) -> None:
        """Refuse a changed material parameter of a region this FMU's mesh does not have.

        The configuration carries every material (e.g. ``cortical`` and ``spongy`` for an
        FMU whose homogeneous mesh has the one region ``bone``); such a value would be
        silently without effect.
        """
        regions = set(self._tmesh.regions)
        for k, v in values.items():
            parts = k.split(".")
            if (
                parts[0] == "materials"
                and len(parts) == 3
                and parts[1] not in regions
                and v != self._param_starts.get(k)
            ):
                raise FmuError(
                    f"{k} = {v!r} has no effect: the mesh of this FMU has no region "
                    f"{parts[1]!r} (its regions: {', '.join(sorted(regions))})"
                )

    def _ensure_solver(self) -> bool:
        """(Re)build the solver when the parameters differ from the current one's.

        Returns True if a solver was built.
        """
        from mechanics.config import MechanicsConfig
        from mechanics.solver import MechanicsSolver

        values = self._parameter_values()
        key = tuple(sorted(values.items()))
        if self.solver is not None and key == self._solver_key:
            return False
        try:
            tree = config_io.replace_leaves(self._tree, values)
            config = config_io.from_mapping(MechanicsConfig, tree)
        except config_io.ConfigError as exc:
            raise FmuError(f"invalid parameter: {exc}") from None
        if self._tmesh is None:
            self._tmesh = load_tagged_mesh(self.resources_dir / "model" / "mesh.npz")
        self._check_material_regions(values)
        solver = MechanicsSolver(self._tmesh, config)
        if solver.n_coupling != self.n_nodes:
            raise FmuError(
                f"the mesh has {solver.n_coupling} coupling nodes, the FMU interface {self.n_nodes}"
            )
        self.solver, self._solver_key = solver, key
        self.state.solver = solver
        from mechanics import ckernels

        self.log_info(f"mechanics kernels: {ckernels.describe(config.kernels)}")
        return True

    @property
    def warm_start_latest(self) -> bool:
        """True if ``warm_start`` is 1 (latest)."""
        return self.integer("warm_start") == WARM_START_LATEST

    def _warm_start(self) -> str:
        """The solver state's mode for the ``warm_start`` parameter."""
        return "latest" if self.warm_start_latest else "state"

    def _apply_load_history(self, t: float) -> None:
        """With ``load_history = 1``: the inputs ``load``, ``load_angle`` := the history at t."""
        if self._history is None or self.integer("load_history") != 1:
            return
        from mechanics.activities import load_at

        f, a = load_at(float(t), self._history)
        self.set_array("load", float(f))
        self.set_array("load_angle", float(a))

    def _solve(self, step: bool = False):
        """Solve for the held inputs: a step of the state (``step``) or from the state's u."""
        import mechanics.errors

        args = (self.array("rho").copy(), self.real("load"), self.real("load_angle"))
        try:
            return self.state.step(*args) if step else self.state.solve(*args)
        except mechanics.errors.MechanicsError as exc:
            raise FmuError(str(exc)) from None

    def _set_outputs(
        self,
        u: np.ndarray,
        iterations: int,
        rho: np.ndarray | None = None,
        zones: bool = True,
        out=None,
    ) -> None:
        """The outputs of the solution ``u`` (``out``: its post-processing, if computed).

        ``psi`` is set here only without a load set (with one it is the daily stimulus,
        set by the step); the zone averages only with ``zones``.
        """
        s = self.solver
        if out is None:
            out = s.outputs(u, self.array("rho").copy() if rho is None else rho)
        if not self.n_cases:
            self.set_array("psi", out["psi_nodal"])
        if zones:
            self._set_zone_outputs(out)
        self.set_array("head_displacement.x", out["load_displacement"][0])
        self.set_array("head_displacement.y", out["load_displacement"][1])
        self.set_array("max_von_mises", out["max_von_mises"])
        self.set_array("newton_iterations", float(iterations))

    def _set_zone_outputs(self, out: dict) -> None:
        for z in self.zone_names:
            self.set_array(f"{z}.von_mises", out["zone_von_mises"][z])
            self.set_array(f"{z}.strain", out["zone_strain_eq"][z])
            self.set_array(f"{z}.psi", out["zone_psi"][z])

    def _flush_outputs(self) -> None:
        """Compute the on-demand outputs of the last step, if still pending."""
        if self._pending is not None:
            u, rho = self._pending
            zones_done = self._zones_for is self._pending
            self._pending = self._zones_for = None
            self._set_outputs(u, int(self.real("newton_iterations")), rho=rho, zones=not zones_done)

    def _flush_zone_outputs(self) -> None:
        """Compute only the pending zone averages (the rest stays pending)."""
        if self._pending is not None and self._zones_for is not self._pending:
            u, rho = self._pending
            self._set_zone_outputs(self.solver.zone_outputs(u, rho))
            self._zones_for = self._pending

    def result_fields(self) -> dict[str, np.ndarray]:
        """The fields of a result file (docs/fmus.md, "Result files").

        The mesh (``points`` mm, ``triangles``, ``region`` index into ``region_names``,
        ``coupling_nodes``), ``density`` (kg/m3, the input the solution was computed with)
        and ``psi`` (MPa, the output) at the vertices (NaN off bone), ``displacement``
        (mm, vertices x 2), ``von_mises`` and ``strain`` (MPa, 1: element averages) and
        their lumped projections ``von_mises_nodal``, ``strain_nodal``. With a load set
        also ``n_cases`` and every case's ``displacement_case<i>``, ``von_mises_case<i>``,
        ``strain_case<i>``, ``von_mises_nodal_case<i>``, ``strain_nodal_case<i>`` and
        ``psi_case<i>`` (its psi_neo); the fields without suffix are case 1's.
        """
        if self.solver is None or self.u is None:
            raise FmuError("no solution to write yet")
        s, tm = self.solver, self._tmesh
        u, rho = self._pending if self._pending is not None else (self.u, self.array("rho").copy())
        out = s.outputs(u, rho)
        if self._pending is not None:  # the on-demand outputs of this solution, now computed
            zones_done = self._zones_for is self._pending
            self._pending = self._zones_for = None
            self._set_outputs(
                u, int(self.real("newton_iterations")), rho=rho, zones=not zones_done, out=out
            )
        n_v, n_c = tm.mesh.p.shape[1], tm.mesh.t.shape[1]
        nodes = np.asarray(s.coupling_nodes, dtype=np.int64)

        def full(f: np.ndarray) -> np.ndarray:
            a = np.full(n_v, np.nan)
            a[nodes] = f
            return a

        names = sorted(tm.regions)
        region = np.full(n_c, -1, dtype=np.int64)
        for i, name in enumerate(names):
            region[np.asarray(tm.regions[name], dtype=np.int64)] = i
        fields = {
            "points": np.asarray(tm.mesh.p.T, dtype=float),
            "triangles": np.asarray(tm.mesh.t.T, dtype=np.int64),
            "region": region,
            "region_names": np.array(names, dtype=str),
            "coupling_nodes": nodes,
            "density": full(rho),
            "psi": full(self.array("psi")),
        }

        def solution(o: dict, uu: np.ndarray, suffix: str = "") -> None:
            fields["displacement" + suffix] = np.asarray(uu)[s.basis.nodal_dofs].T
            fields["von_mises" + suffix] = o["von_mises"]
            fields["strain" + suffix] = o["strain_eq"]
            fields["von_mises_nodal" + suffix] = o["von_mises_nodal"]
            fields["strain_nodal" + suffix] = o["strain_eq_nodal"]

        solution(out, u)
        if self.n_cases and self.us is not None:
            fields["n_cases"] = np.int64(self.n_cases)
            for i, ui in enumerate(self.us, start=1):
                oi = out if i == 1 else s.outputs(ui, rho)
                solution(oi, ui, f"_case{i}")
                fields[f"psi_case{i}"] = full(oi["psi_nodal"])
        return fields

    def buffer_current(self) -> bool:
        """Also no post-processing pending (see :meth:`VectorSlave.buffer_current`)."""
        return self._pending is None and super().buffer_current()

    def get_real_array(self, idx: np.ndarray) -> np.ndarray:
        """Values at ``idx``; computes the pending post-processing first if asked for."""
        self.refresh_initial_outputs_for(idx)
        counters = self.state.cost_counters()
        if counters:
            self.set_array("factorizations", counters["factorizations"])
            self.set_array("factorization_time", counters["factorization_time"])
        if self._pending is not None and idx.size:
            lazy = idx[self._lazy[idx]]
            if lazy.size and np.all(self._zone_out[lazy]):
                self._flush_zone_outputs()
            elif lazy.size:
                self._flush_outputs()
        return super().get_real_array(idx)

    def on_initial_outputs(self) -> None:
        """Build the solver from the parameters and solve for the initial inputs.

        Runs in Initialization Mode whenever a host reads an output after setting a
        parameter or input (the solver is rebuilt only if a parameter changed), and at
        its end if needed.
        """
        self._ensure_solver()
        self.state.u = self.state.latest = None
        if self.n_cases:
            self.us = self._latest_us = None
            ls = self._solve_set(None)
            if not ls.converged:
                raise FmuError(f"initial equilibrium failed: {ls.message()}")
            self.us = ls.u
            self.state.accept(self.us[0])
            self._solution_rho = self.array("rho").copy()
            self._set_outputs(self.u, ls.iterations)
            self.set_array("psi", ls.psi)
            return
        self._apply_load_history(self.time)
        sol = self._solve()
        if not sol.newton.converged:
            raise FmuError(f"initial equilibrium failed: {sol.newton.message}")
        self.state.accept(np.array(sol.u, copy=True))
        self._solution_rho = self.array("rho").copy()
        self._set_outputs(self.u, sol.newton.iterations)

    def on_step(self, t: float, h: float) -> tuple[bool, str]:
        """Solve at t + h with the held inputs; discard (state unchanged) on Newton failure.

        With ``warm_start`` = 1 Newton starts from the latest solution; if that fails,
        once more from the state's displacement before the step is discarded
        (:meth:`mechanics.state.SolverState.step`).
        """
        self.state.warm_start = self._warm_start()
        if self.n_cases:
            self.state.apply_mode()
            return self._step_set()
        held = (self.real("load"), self.real("load_angle"))
        self._apply_load_history(t + h)
        sol = self._solve(step=True)
        if not sol.newton.converged:
            self.set_array("load", held[0])  # a discarded step leaves the inputs as they were
            self.set_array("load_angle", held[1])
            return False, f"mechanics Newton failed: {sol.newton.message}"
        self.set_array("psi", self.solver.psi_nodal(self.u))
        self.set_array("newton_iterations", float(sol.newton.iterations))
        self._pending = (self.u, self.array("rho").copy())
        self._solution_rho = self._pending[1]
        return True, ""

    def _step_set(self) -> tuple[bool, str]:
        """``on_step`` with a load set: every case, psi their daily stimulus."""
        latest = self._latest_us if self.warm_start_latest else None
        ls = self._solve_set(latest)
        if not ls.converged and latest is not None:
            ls = self._solve_set(None)
        if not ls.converged:
            return False, f"mechanics Newton failed: {ls.message()}"
        self.us = ls.u
        self.state.u = self.us[0]
        self._latest_us = self.us
        self.state.latest = self.state.u
        self.set_array("psi", ls.psi)
        self.set_array("newton_iterations", float(ls.iterations))
        self._pending = (self.u, self.array("rho").copy())
        self._solution_rho = self._pending[1]
        return True, ""

    def directional_derivative(self, unknown, known, dv) -> np.ndarray:
        """The diagonal approximation ``-n psi / rho`` times ``dv`` (see the module)."""
        psi_sl, rho_sl = self._slices["psi"], self._slices["rho"]
        for vrs, sl, what in ((unknown, psi_sl, "unknown"), (known, rho_sl, "known")):
            out = (vrs < sl.start) | (vrs >= sl.stop)
            if np.any(out):
                raise FmuError(
                    f"directional derivative {what} with {self.variable_name(int(vrs[out][0]))}"
                    ": only psi[i] with respect to rho[j] is provided"
                )
        drho = np.zeros(self.n_nodes)
        np.add.at(drho, known - rho_sl.start, dv)
        i = unknown - psi_sl.start
        if self.integer("directional_derivative") == DERIVATIVE_EXACT:
            return self._exact_derivative(drho)[i]
        slope = self.solver.local_psi_density_slope(self.array("psi"), self.array("rho"))
        return slope[i] * drho[i]

    def _exact_derivative(self, drho: np.ndarray) -> np.ndarray:
        """``(d psi / d rho) . drho`` at the last solution (:mod:`mechanics.sensitivity`)."""
        if self.solver is None or self.u is None:
            raise FmuError("no solution yet: the exact derivative needs a solved state")
        rho = self._solution_rho if self._solution_rho is not None else self.array("rho")
        try:
            if self.n_cases:
                return self._load_set().density_sensitivity(self.us, rho.copy(), drho)
            return self.solver.density_sensitivity(self.u, rho.copy(), drho)
        except ValueError as exc:
            raise FmuError(f"exact directional derivative: {exc}") from None

    def extra_state(self) -> dict:
        """The solver state's arrays (:meth:`mechanics.state.SolverState.save`).

        ``u``, the last displacement (empty before initialization), and the anchor of
        the solver's current factorization (``factor.u``, ``factor.rho``,
        ``factor.counters``, ``factor.accepted``), so that a step after a restore uses
        the same factorization and repeats bit for bit. Also ``pending.rho``: on-demand
        outputs not computed yet keep the density they are computed with (with ``u``),
        not the outputs (a state is taken at every macro step; the post-processing
        costs about a quarter of a chord solve).
        """
        state = self.state.save()
        state["pending.rho"] = np.zeros(0) if self._pending is None else self._pending[1]
        sr = self._solution_rho
        state["solution.rho"] = np.zeros(0) if sr is None else sr
        if self.n_cases:
            # every case's displacement (``u`` is case 1's) and kept factorization
            state["u.cases"] = np.zeros(0) if self.us is None else self.us.ravel()
            empty = {"u": np.zeros(0), "rho": np.zeros(0), "counters": np.zeros(0)}
            empty["accepted"] = np.zeros(0, dtype=np.uint8)
            anchors = self._ls.case_anchors() if self._ls is not None else [empty] * self.n_cases
            for i, d in enumerate(anchors, start=1):
                for q in ("u", "rho", "counters", "accepted"):
                    state[f"factor.case{i}.{q}"] = d[q]
        return state

    def restore_extra_state(self, state) -> None:
        """Restore the displacement and select the factorization (see ``warm_start``).

        :meth:`mechanics.state.SolverState.restore`: the state's displacement is always
        restored; with ``warm_start`` = 1 and a latest solution of the same model from
        an in-memory state, the latest solution stays the Newton start and the current
        factorization is kept. A deserialized state (a checkpoint, maybe from another
        process), a restore before any step, or one that rebuilt the solver, is always
        restored exactly.
        """
        u = np.asarray(state["u"], dtype=float)
        pending = np.asarray(state.get("pending.rho", np.zeros(0)), dtype=float)
        self._pending = None
        sr = np.asarray(state.get("solution.rho", np.zeros(0)), dtype=float)
        if sr.size and sr.shape != (self.n_nodes,):
            raise FmuError(f"state solution density has {sr.size} values, not {self.n_nodes}")
        # older states without it: the held density (the state's inputs)
        self._solution_rho = sr.copy() if sr.size else self.array("rho").copy()
        if self.mode not in ("step", "terminated") or (self.mode == "terminated" and not u.size):
            # (also a terminated FMU that never left initialization: it has no solver,
            # and its parameters may be ones that exitInitializationMode refused)
            self.state.u = u if u.size else None  # the base class hands over fresh copies
            self.state.latest = None
            return
        rebuilt = self._ensure_solver()
        if pending.size and (u.size == 0 or pending.shape != (self.n_nodes,)):
            raise FmuError(f"state pending density has {pending.size} values, not {self.n_nodes}")
        cases = self._restore_cases(state) if self.n_cases else None
        self.state.warm_start = self._warm_start()
        try:
            self.state.restore(
                state,
                self.array("rho"),
                exact=rebuilt or self.restoring_deserialized,
                before_select=cases,
            )
        except ValueError as exc:
            raise FmuError(str(exc)) from None
        if pending.size:
            # the state's outputs other than psi are computed when read, as after a step
            self._pending = (self.u.copy(), pending.copy())

    def _restore_cases(self, state):
        """A load set's case displacements from ``state``; returns the exact-restore step.

        That step (called by :meth:`mechanics.state.SolverState.restore` on an exact
        restore) forgets the latest case solutions and selects every case's kept
        factorization.
        """
        n_dofs = self.solver.n_dofs
        uc = np.asarray(state.get("u.cases", np.zeros(0)), dtype=float)
        if uc.size and uc.size != self.n_cases * n_dofs:
            raise FmuError(
                f"state case displacements have {uc.size} values, the model "
                f"{self.n_cases} x {n_dofs}"
            )
        self.us = uc.reshape(self.n_cases, n_dofs) if uc.size else None
        anchors = [
            {
                q: np.asarray(state.get(f"factor.case{i}.{q}", np.zeros(0)))
                for q in ("u", "rho", "counters", "accepted")
            }
            for i in range(1, self.n_cases + 1)
        ]

        def exact() -> None:
            self._latest_us = None
            self._load_set().set_case_anchors(anchors)

        return exact


def _unit(path: str) -> str:
    leaf = path.rsplit(".", 1)[-1]
    if leaf in ("lam", "mu", "E"):
        return "MPa"
    if leaf in ("thickness", "y_max"):
        return "mm"
    if leaf == "rho_ref":
        return "kg/m3"
    if leaf in ("atol", "inc_atol"):
        return "N" if leaf == "atol" else "mm"
    return "1"


class Mechanics(MechanicsModel, VectorSlave):
    """Mechanics.fmu, FMI 2.0 co-simulation (pythonfmu); FMI 3.0: :mod:`fmus.mechanics_fmu3`."""
