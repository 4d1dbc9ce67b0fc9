"""Biology.fmu: nodal bone mass balance (``biology.step``) as an FMI 2.0 co-simulation slave.

Variables (N coupling nodes, order of ``resources/model/coupling.npz``):

- inputs ``psi[1..N]`` (MPa), nodal psi_neo from the mechanics, finite and >= 0
  (round-off down to -1e-12 MPa accepted, as in :mod:`biology`);
- outputs ``rho[1..N]`` (kg/m3), ``<zone>.rho`` (kg/m3, zone average density) and
  ``<zone>.stimulus`` (MPa, zone average of (rho/rho*)^(n-m) psi_neo) per zone;
- parameters: every numeric field of :class:`biology.BiologyParams` (``c``, ``n``, ``m``,
  ``rho_ref``, ``psi_ref``, ``rho_min``, ``rho_max``, ``tol``; Integers ``substeps``,
  ``max_iter``), ``integrator`` (Integer: 0 backward_euler, 1 trapezoidal),
  ``rho_initial`` (kg/m3, the uniform density at the start time, default ``rho_ref``),
  ``rho_initial_field[1..N]`` (kg/m3, a nodal density at the start time, > 0) and the
  Integer ``rho_initial_source`` that picks one of them (0 = the uniform ``rho_initial``,
  default; 1 = ``rho_initial_field``, e.g. a density adapted in another run).

``doStep(t, H)`` advances ``rho`` over ``H`` with ``psi`` held (``biology.step``).

``fmi2GetDirectionalDerivative`` (unknowns ``rho[i]``, knowns ``psi[j]``) gives the exact
derivative of the last step's result with respect to the ``psi`` held during it, which is
diagonal (``biology.step_derivative``: d rho_i / d psi_i, zero at an active bound); zero
before the first step (``rho = rho_initial``). The last step's start density, ``psi`` and
``H`` are part of the FMU state.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from fmus import config_io
from fmus.base import FmuError, VectorCore, VectorSlave


def _load_model(resources: Path, params_class: type) -> tuple[dict, np.lib.npyio.NpzFile]:
    model = resources / "model"
    tree = config_io.read_table(model / "fmu_config.toml", "biology", params_class)
    return tree, np.load(model / "coupling.npz", allow_pickle=False)


class BiologyModel(VectorCore):
    """Bone density growth and reabsorption at the coupling nodes."""

    description = "Nodal bone mass balance d rho/dt = c [(rho/rho*)^(n-m) psi_neo - psi*]"
    author = "bone-cosim"
    model_options = {**VectorCore.model_options, "providesDirectionalDerivative": True}

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        import biology

        self._biology = biology
        self._tree, coupling = _load_model(self.resources_dir, biology.BiologyParams)
        self.n_nodes = int(coupling["nodes"].size)
        self.coupling_nodes = np.array(coupling["nodes"], dtype=np.int64)
        self.zone_names = [str(z) for z in coupling["zone_names"]]
        self.zone_weights = {z: np.array(coupling[f"w_{z}"]) for z in self.zone_names}
        leaves = config_io.numeric_leaves(self._tree)
        self._integrators = list(biology.INTEGRATORS)
        n = self.n_nodes
        self.add_real(
            "psi",
            size=n,
            causality="input",
            unit="MPa",
            description="nodal strain energy density psi_neo of the base material",
            start=0.0,
            nonnegative=True,
            nonnegative_tol=biology.source.PSI_ROUNDOFF,
        )
        self.add_real(
            "rho",
            size=n,
            causality="output",
            unit="kg/m3",
            description="nodal apparent bone density",
        )
        for z in self.zone_names:
            self.add_real(
                f"{z}.rho", causality="output", unit="kg/m3", description=f"{z} mean density"
            )
            self.add_real(
                f"{z}.stimulus",
                causality="output",
                unit="MPa",
                description=f"{z} mean stimulus (rho/rho*)^(n-m) psi_neo",
            )
        self._real_params = [k for k, v in leaves.items() if isinstance(v, float)]
        self._int_params = [k for k, v in leaves.items() if isinstance(v, int)]
        for k in self._real_params:
            self.add_real(
                k,
                causality="parameter",
                unit=_UNITS.get(k, ""),
                description=f"BiologyParams.{k}",
                start=leaves[k],
            )
        self.add_real(
            "rho_initial",
            causality="parameter",
            unit="kg/m3",
            description="density at the start time (all nodes)",
            start=float(leaves["rho_ref"]),
            positive=True,
        )
        self.add_real(
            "rho_initial_field",
            size=n,
            causality="parameter",
            unit="kg/m3",
            description="nodal density at the start time (used with rho_initial_source = 1)",
            start=float(leaves["rho_ref"]),
            positive=True,
        )
        for k in self._int_params:
            self.add_integer(k, description=f"BiologyParams.{k}", start=leaves[k], minimum=1)
        self.add_integer(
            "rho_initial_source",
            description="density at the start time: 0 = uniform rho_initial, "
            "1 = nodal rho_initial_field",
            start=0,
            minimum=0,
            maximum=1,
        )
        self.add_integer(
            "integrator",
            description="0 = backward_euler, 1 = trapezoidal",
            start=self._integrators.index(self._tree["integrator"]),
            minimum=0,
            maximum=len(self._integrators) - 1,
        )
        self.add_result_parameters()  # String parameters: value references after the rest
        self.finalize_variables()
        self.params = None
        #: (rho at the start, psi held, H) of the last step; None before the first
        self._last_step: tuple[np.ndarray, np.ndarray, float] | None = None
        self._derivative: np.ndarray | None = None  # its diagonal, when computed

    # ------------------------------------------------------------------ numerics
    def _build_params(self):
        values = {k: self.real(k) for k in self._real_params}
        values.update({k: self.integer(k) for k in self._int_params})
        values["integrator"] = self._integrators[self.integer("integrator")]
        tree = config_io.replace_leaves(self._tree, values)
        try:
            return config_io.from_mapping(self._biology.BiologyParams, tree)
        except config_io.ConfigError as exc:
            raise FmuError(f"invalid parameter: {exc}") from None

    def _update_outputs(self) -> None:
        rho, psi = self.array("rho"), self.array("psi")
        dens = self._biology.zone_averages(rho, self.zone_weights)
        stim = self._biology.zone_averages(
            self._biology.stimulus(rho, psi, self.params), self.zone_weights
        )
        for z in self.zone_names:
            self.set_array(f"{z}.rho", dens[z])
            self.set_array(f"{z}.stimulus", stim[z])

    def on_initial_outputs(self) -> None:
        """Validate the parameters, set the initial rho and compute the zone outputs.

        Runs in Initialization Mode whenever a host reads an output after setting a
        parameter or input, and at its end if needed.
        """
        params = self._build_params()
        field = self.integer("rho_initial_source") == 1
        rho0 = self.array("rho_initial_field") if field else np.array([self.real("rho_initial")])
        lo, hi = params.rho_min, params.rho_max
        bad = np.flatnonzero((rho0 < lo) | (rho0 > hi))
        if bad.size:
            name = f"rho_initial_field[{bad[0] + 1}]" if field else "rho_initial"
            raise FmuError(
                f"{name} = {float(rho0[bad[0]])!r} kg/m3 is outside [rho_min, rho_max] = "
                f"[{lo!r}, {hi!r}]" + (f" ({bad.size} nodes)" if field and bad.size > 1 else "")
            )
        self.params = params
        if field:
            self.set_array("rho", self.array("rho_initial_field"))
        else:
            self.set_array("rho", self.real("rho_initial"))
        self._last_step, self._derivative = None, None
        self._update_outputs()

    def on_inputs_changed(self) -> None:
        """Keep the stimulus outputs consistent with the held psi."""
        if self.params is not None:
            self._update_outputs()

    def on_step(self, t: float, h: float) -> tuple[bool, str]:
        """Advance rho over h with psi held; discard (state unchanged) if not converged."""
        rho_k, psi = self.array("rho").copy(), self.array("psi").copy()
        try:
            # an overflow (a step or a psi far out of range) must not become a silently
            # wrong density: refuse the step instead (state unchanged)
            with np.errstate(over="raise", invalid="raise"):
                res = self._biology.step(rho_k, psi, h, self.params)
        except self._biology.BiologyError as exc:
            raise FmuError(str(exc)) from None
        except FloatingPointError as exc:
            return False, (
                f"floating-point {exc} in the biology update (h={h!r}, max psi="
                f"{float(np.max(self.array('psi'), initial=0.0))!r} MPa): the step or the "
                "input is out of range"
            )
        if not res.converged:
            return False, f"biology update did not converge ({res.iterations} iterations)"
        self.set_array("rho", res.rho)
        self._last_step, self._derivative = (rho_k, psi, float(h)), None
        self._update_outputs()
        return True, ""

    def result_fields(self) -> dict[str, np.ndarray]:
        """The fields of a result file (docs/fmus.md, "Result files").

        At the coupling nodes (``coupling_nodes``: their mesh vertex indices): ``rho``
        (kg/m3, the output), ``psi`` (MPa, the input held in the last step) and
        ``stimulus`` (MPa, (rho/rho*)^(n-m) psi_neo of the two).
        """
        if self.params is None:
            raise FmuError("no biology parameters yet")
        rho, psi = self.array("rho").copy(), self.array("psi").copy()
        return {
            "coupling_nodes": self.coupling_nodes,
            "rho": rho,
            "psi": psi,
            "stimulus": self._biology.stimulus(rho, psi, self.params),
        }

    def directional_derivative(self, unknown, known, dv) -> np.ndarray:
        """``d rho / d psi`` of the last step times ``dv`` (diagonal, see the module)."""
        rho_sl, psi_sl = self._slices["rho"], self._slices["psi"]
        if np.any((unknown < rho_sl.start) | (unknown >= rho_sl.stop)):
            bad = int(unknown[(unknown < rho_sl.start) | (unknown >= rho_sl.stop)][0])
            raise FmuError(
                f"directional derivative of {self.variable_name(bad)}: only rho[i] with "
                "respect to psi[j] is provided"
            )
        dpsi = np.zeros(self.n_nodes)
        np.add.at(dpsi, known - psi_sl.start, dv)  # psi is the only input
        i = unknown - rho_sl.start
        if self._last_step is None:
            return np.zeros(i.size)
        if self._derivative is None:
            rho_k, psi, h = self._last_step
            try:
                d = self._biology.step_derivative(rho_k, psi, h, self.array("rho"), self.params)
            except (ValueError, self._biology.BiologyError) as exc:
                raise FmuError(f"d rho / d psi of the last step: {exc}") from None
            self._derivative = np.asarray(d, dtype=float)
        return self._derivative[i] * dpsi[i]

    def extra_state(self) -> dict:
        """The last step's start density, psi and H (for the directional derivative)."""
        if self._last_step is None:
            return {"last.rho": np.zeros(0), "last.psi": np.zeros(0), "last.h": np.zeros(0)}
        rho_k, psi, h = self._last_step
        return {"last.rho": rho_k, "last.psi": psi, "last.h": np.array([h])}

    def restore_extra_state(self, state) -> None:
        """Parameters live in the value buffer: rebuild the params object from it."""
        self.params = self._build_params() if self.mode in ("step", "terminated") else None
        rho_k = np.asarray(state.get("last.rho", np.zeros(0)), dtype=float)
        psi = np.asarray(state.get("last.psi", np.zeros(0)), dtype=float)
        h = np.asarray(state.get("last.h", np.zeros(0)), dtype=float)
        self._derivative = None
        if rho_k.size == 0:
            self._last_step = None
        elif rho_k.shape == psi.shape == (self.n_nodes,) and h.size == 1:
            self._last_step = (rho_k, psi, float(h[0]))
        else:
            raise FmuError(f"state of the last step has {rho_k.size} values, not {self.n_nodes}")


_UNITS = {
    "c": "kg/m3/(MPa.s)",
    "rho_ref": "kg/m3",
    "rho_min": "kg/m3",
    "rho_max": "kg/m3",
    "psi_ref": "MPa",
    "n": "1",
    "m": "1",
    "tol": "1",
}


class Biology(BiologyModel, VectorSlave):
    """Biology.fmu, FMI 2.0 co-simulation (pythonfmu); FMI 3.0: :mod:`fmus.biology_fmu3`."""
