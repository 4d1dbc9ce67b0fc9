"""A pythonfmu slave base with vectorized get/set, real state and checked calls.

pythonfmu 0.7.0 facts this module is built around (read from its sources):

- The C wrapper calls ``get_real(vrs)`` / ``set_real(vrs, values)`` with Python lists
  and reads the result with ``PyList_GetItem``: ``get_real`` must return a ``list``.
  The stock implementation loops over per-variable getters; here all Real values live
  in one float64 buffer and a call is one fancy-indexing operation.
- ``do_step`` returning false becomes ``fmi2Discard``; returning true ``fmi2OK``.
- Any Python exception that escapes a slave method becomes ``fmi2Fatal`` *and* the
  wrapper releases the Python instance while keeping its pointer (later calls on that
  instance, including ``fmi2FreeInstance``, touch freed memory). So no method of
  :class:`VectorSlave` lets an exception escape: failures are logged with status
  ``error`` and a safe value is returned. The status shim compiled into the FMU
  (``fmus/fmi2_status_shim.c``) turns "an error was logged during this call" into the
  return status ``fmi2Error``; without the shim the same call returns ``fmi2OK`` with
  the error in the log.
- The default ``_get_fmu_state`` stores only registered getter values; here the state
  is the whole value buffer, the mode, the time and whatever the subclass declares in
  :meth:`VectorSlave.extra_state` (copied, never aliased). Serialized states are ``.npz``
  bytes (no pickle), so a state from a master cannot execute code.
- ``modelDescription.xml`` is written here (:meth:`VectorSlave.to_xml`) with units,
  descriptions, ``ModelStructure/Outputs`` and ``InitialUnknowns`` and the capability
  flags, instead of pythonfmu's generator, which has no units and no InitialUnknowns.

Variables
---------
Arrays ``name[1..n]`` (FMI structured naming) get contiguous value references, in
registration order; scalars one each. Integer variables have their own value
references after all Real ones (unique across types).
"""

from __future__ import annotations

import ctypes
import datetime
import functools
import io
import os
import traceback
import uuid
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pythonfmu import Fmi2Slave
from pythonfmu.enums import Fmi2Status

__all__ = [
    "FmuError",
    "RealSpec",
    "IntegerSpec",
    "StringSpec",
    "VectorCore",
    "VectorSlave",
    "guarded",
]

STATE_FORMAT = "bone-cosim-fmu-state-1"

#: [state, bytes]: the FMU state serialized last and its bytes (see _fmu_state_to_bytes)
_LAST_SERIALIZED: list[Any] = [None, b""]

# Interface modes (FMI 2.0 co-simulation state machine, reduced).
#: ``result_when``: a result file written at the ``do_step`` that reaches a wanted time,
#: or when the FMU leaves that time (a step undone by a state restore writes none)
RESULT_AT_STEP, RESULT_ON_LEAVE = 0, 1
RESULT_WHEN_DESCRIPTION = (
    "when the result file of a wanted time is written: 0 = at the end of the doStep that "
    "reaches it; 1 = when the FMU leaves that time (the next doStep, an input set, a state "
    "taken, terminate), so a step undone by a state restore writes none"
)

INSTANTIATED = "instantiated"
INITIALIZATION = "initialization"
STEP = "step"
TERMINATED = "terminated"


class FmuError(ValueError):
    """A call the FMU refuses (bad value, wrong mode, wrong time); becomes fmi2Error."""


@dataclass(frozen=True, kw_only=True)
class RealSpec:
    """One Real variable or one array of them, as registered.

    Attributes
    ----------
    name
        scalar name, or array base name (elements are ``name[1]`` ... ``name[size]``).
    size
        None for a scalar, else the number of elements.
    causality
        ``input``, ``output``, ``parameter`` or ``local``.
    unit, description
        written to ``modelDescription.xml``.
    start
        start value(s) (inputs and parameters); outputs start at ``start`` too
        (NaN if not given) until the slave computes them.
    positive, nonnegative, finite
        checks applied by ``set_real`` before anything is stored (``nonnegative``
        accepts values down to ``-nonnegative_tol``, round-off of the sender).
    """

    name: str
    size: int | None
    causality: str
    unit: str
    description: str
    start: float | np.ndarray = float("nan")
    positive: bool = False
    nonnegative: bool = False
    nonnegative_tol: float = 0.0
    finite: bool = True


@dataclass(frozen=True, kw_only=True)
class IntegerSpec:
    """One Integer parameter (e.g. an enumeration-like choice)."""

    name: str
    description: str
    start: int
    minimum: int | None = None
    maximum: int | None = None
    #: meaning of the values, for error messages (e.g. ``"0 = state, 1 = latest"``)
    choices: str | None = None


@dataclass(frozen=True, kw_only=True)
class StringSpec:
    """One String parameter (fixed: set before the end of initialization only)."""

    name: str
    description: str
    start: str = ""


#: ``int (const fmi2ValueReference*, size_t, fmi2Real*, char* msg, size_t cap)``
_FAST_GET = ctypes.CFUNCTYPE(
    ctypes.c_int,
    ctypes.c_void_p,
    ctypes.c_size_t,
    ctypes.c_void_p,
    ctypes.c_void_p,
    ctypes.c_size_t,
)
_FAST_SET = _FAST_GET
#: ``int (const vr* unknown, size_t, const vr* known, size_t, const fmi2Real* dv_known,
#: fmi2Real* dv_unknown, char* msg, size_t cap)``
_DERIVATIVE = ctypes.CFUNCTYPE(
    ctypes.c_int,
    ctypes.c_void_p,
    ctypes.c_size_t,
    ctypes.c_void_p,
    ctypes.c_size_t,
    ctypes.c_void_p,
    ctypes.c_void_p,
    ctypes.c_void_p,
    ctypes.c_size_t,
)

#: ``bone_cosim_refuse_state`` of every status shim loaded in this process (each acts only
#: inside its own running ``fmi2DeSerializeFMUstate``)
_REFUSE_STATE: list[Callable[[bytes], None]] = []
_REFUSE_ADDRS: set[int] = set()


def guarded(default: Callable[..., Any] | None = None):
    """Decorate a slave entry point so that no exception reaches pythonfmu's wrapper.

    An :class:`FmuError` is logged as it is; any other exception with its type and a
    short traceback. ``default(self, *args)`` gives the value returned after a failure.
    """

    def deco(fn):
        @functools.wraps(fn)
        def wrapper(self, *args, **kwargs):
            try:
                return fn(self, *args, **kwargs)
            except FmuError as exc:
                self.log_error(f"{fn.__name__}: {exc}")
            except Exception as exc:  # noqa: BLE001 - must not escape to the C wrapper
                tb = "".join(traceback.format_exception(exc, limit=-3))
                self.log_error(f"{fn.__name__}: {type(exc).__name__}: {exc}\n{tb}")
            finally:
                self.sync_buffer_flag()
            return None if default is None else default(self, *args, **kwargs)

        return wrapper

    return deco


class VectorCore:
    """The project's slaves without the FMI version: one value buffer, checked calls, state.

    Subclasses call :meth:`add_real` / :meth:`add_integer` in ``__init__`` then
    :meth:`finalize_variables`, and implement :meth:`on_initial_outputs`,
    :meth:`on_step` and optionally :meth:`on_exit_initialization`,
    :meth:`directional_derivative`, :meth:`extra_state` / :meth:`restore_extra_state`.

    A model class derives from this core only; the FMU classes combine it with an FMI
    interface and pythonfmu's base: :class:`VectorSlave` (FMI 2.0, pythonfmu) or
    :class:`fmus.fmi3_slave.Fmi3Interface` with ``pythonfmu3.Fmi3Slave`` (FMI 3.0). The
    value buffer is indexed by the FMI 2.0 value references (one per array element);
    the FMI 3.0 interface maps its own value references (one per array) onto it.
    """

    #: Whether the slave may be asked for several instances in one process.
    model_options: Mapping[str, bool] = {
        "needsExecutionTool": True,
        "canHandleVariableCommunicationStepSize": True,
        "canInterpolateInputs": False,
        "canBeInstantiatedOnlyOncePerProcess": False,
        "canGetAndSetFMUstate": True,
        "canSerializeFMUstate": True,
    }

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self._real_specs: list[RealSpec] = []
        self._int_specs: list[IntegerSpec] = []
        self._str_specs: list[StringSpec] = []
        self._finalized = False
        self.mode = INSTANTIATED
        #: True while the outputs do not reflect the parameters and inputs of
        #: Initialization Mode (see :meth:`on_initial_outputs`)
        self._initial_stale = True
        self.time = 0.0
        self.start_time = 0.0
        #: the stop time of the experiment, when the host defined one (None: none)
        self.stop_time: float | None = None
        #: the wanted time whose result file is written when the FMU leaves it
        #: (``result_when = 1``; None: none due)
        self._pending_result: float | None = None
        #: True while :meth:`restore_extra_state` restores a state that came from
        #: ``fmi2DeSerializeFMUstate`` (a checkpoint, possibly of another process)
        self.restoring_deserialized = False
        self.resources_dir = Path(self.resources) if self.resources else None
        #: The builder writes one guid per build to ``resources/model/guid.txt``.
        guid_file = self.resources_dir / "model" / "guid.txt" if self.resources_dir else None
        if guid_file is not None and guid_file.is_file():
            self.guid = uuid.UUID(guid_file.read_text().strip())
        #: ``DefaultExperiment`` of the modelDescription, from the builder's
        #: ``resources/model/default_experiment.json`` (the scenario's time grid)
        de_file = self.resources_dir / "model" / "default_experiment.json" if guid_file else None
        if de_file is not None and de_file.is_file():
            import json

            from pythonfmu import DefaultExperiment

            de = json.loads(de_file.read_text())
            self.default_experiment = DefaultExperiment(
                start_time=de["startTime"], stop_time=de["stopTime"], step_size=de["stepSize"]
            )
        #: True when the FMU's status shim serves fmi2GetReal/fmi2SetReal through
        #: :meth:`_fast_get` / :meth:`_fast_set` (C arrays, no Python lists)
        self.fast_exchange = self._register_fast_exchange()

    # ------------------------------------------------------------------ fast exchange
    def _register_fast_exchange(self) -> bool:
        """Offer the status shim two ctypes callbacks for the Real get/set (see the shim).

        Only inside an FMU built by this project (``binaries/<platform>/<id>.so`` next to
        ``resources/`` exports ``bone_cosim_register_fast``) and only while that shim's
        ``fmi2Instantiate`` runs; anywhere else (a slave constructed in process, another
        wrapper) nothing happens and the wrapper's list path stays. The environment
        variable ``BONE_COSIM_FAST_EXCHANGE=0`` at instantiation keeps the list path.
        """
        if os.environ.get("BONE_COSIM_FAST_EXCHANGE") == "0":
            return False
        for lib in self._shim_libraries():
            try:
                register = lib.bone_cosim_register_fast
            except AttributeError:
                continue
            register.restype = ctypes.c_int
            register.argtypes = [_FAST_GET, _FAST_SET]
            self._fast_callbacks = (_FAST_GET(self._fast_get), _FAST_SET(self._fast_set))
            if register(*self._fast_callbacks):
                self._register_derivative(lib)
                self._shim_lib = lib  # the value buffer is registered by finalize_variables
                return True
        self._fast_callbacks = None
        return False

    def _shim_libraries(self):
        """The FMU binaries next to ``resources/`` (status shims), refusal hook registered.

        Each library's ``bone_cosim_refuse_state`` is recorded once per process (see
        :meth:`_fmu_state_from_bytes`); pythonfmu's wrapper ``pythonfmu-export.so`` is
        skipped.
        """
        if self.resources_dir is None:
            return
        bindir = self.resources_dir.parent / "binaries"
        try:
            libs = sorted(q for q in bindir.glob("*/*.so") if q.name != "pythonfmu-export.so")
        except OSError:
            return
        for lib_path in libs:
            try:
                lib = ctypes.CDLL(str(lib_path), mode=ctypes.RTLD_LOCAL)
            except OSError:
                continue
            refuse = getattr(lib, "bone_cosim_refuse_state", None)
            addr = ctypes.cast(refuse, ctypes.c_void_p).value if refuse is not None else None
            if addr is not None and addr not in _REFUSE_ADDRS:
                _REFUSE_ADDRS.add(addr)
                refuse.restype = None
                refuse.argtypes = [ctypes.c_char_p]
                _REFUSE_STATE.append(refuse)
            yield lib

    def _register_buffer(self, lib) -> None:
        """Let the shim answer fmi2GetReal from the value buffer while it is current.

        The shim reads ``self._values`` (never reallocated) for value references whose
        :attr:`_c_direct` entry is 1, and only while :attr:`_c_current` is 1; the slave
        clears it whenever an output may be stale (Initialization Mode after a change, a
        pending post-processing) and sets it again once it is not (see
        :meth:`sync_buffer_flag`). Every other get goes through :meth:`_fast_get`.
        """
        try:
            register = lib.bone_cosim_register_buffer
        except AttributeError:
            return
        register.restype = ctypes.c_int
        register.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_void_p, ctypes.c_void_p]
        register(
            self._values.ctypes.data,
            self._values.size,
            self._c_direct.ctypes.data,
            self._c_current.ctypes.data,
        )

    def buffer_current(self) -> bool:
        """True if every value with :attr:`_c_direct` set is up to date in the buffer."""
        return not (self.mode == INITIALIZATION and self._initial_stale)

    def sync_buffer_flag(self) -> None:
        """Publish :meth:`buffer_current` to the shim (after every entry point)."""
        flag = getattr(self, "_c_current", None)
        if flag is not None:
            flag[0] = 1 if self.buffer_current() else 0

    def _register_derivative(self, lib) -> None:
        """Offer the shim the directional-derivative callback (subclasses that provide one)."""
        if not self.model_options.get("providesDirectionalDerivative", False):
            return
        try:
            register = lib.bone_cosim_register_derivative
        except AttributeError:  # an FMU binary of an older build
            return
        register.restype = ctypes.c_int
        register.argtypes = [_DERIVATIVE]
        self._derivative_callback = _DERIVATIVE(self._fast_derivative)
        register(self._derivative_callback)

    def _fast_derivative(self, z_ptr, nz, v_ptr, nv, dv_ptr, dz_ptr, msg_ptr, cap) -> int:
        """fmi2GetDirectionalDerivative from the shim: 0, or 1 with a message."""
        dz = None
        try:
            z = np.frombuffer((ctypes.c_uint32 * nz).from_address(z_ptr), dtype=np.uint32)
            dz = np.frombuffer((ctypes.c_double * nz).from_address(dz_ptr), dtype=float)
            if nv:
                v = np.frombuffer((ctypes.c_uint32 * nv).from_address(v_ptr), dtype=np.uint32)
                dv = np.frombuffer((ctypes.c_double * nv).from_address(dv_ptr), dtype=float)
            else:
                v, dv = np.zeros(0, dtype=np.uint32), np.zeros(0)
            dz[:] = self.get_directional_derivative_array(z, v, dv)
            self.sync_buffer_flag()
            return 0
        except FmuError as exc:
            text = f"get_directional_derivative: {exc}"
        except Exception as exc:  # noqa: BLE001 - must not escape into C
            text = f"get_directional_derivative: {type(exc).__name__}: {exc}"
        if dz is not None:
            dz[:] = np.nan
        self.sync_buffer_flag()
        return self._fast_error(msg_ptr, cap, text)

    def get_directional_derivative_array(self, unknown, known, dv_known) -> np.ndarray:
        """Checked ``dv_unknown = J dv_known`` (value references of Real variables).

        ``unknown`` must be outputs, ``known`` inputs (FMI 2.0 co-simulation); the
        subclass computes the product in :meth:`directional_derivative`.
        """
        if self.mode not in (INITIALIZATION, STEP):
            raise FmuError(f"directional derivative in {self.mode} mode")
        z = self._checked_vrs(unknown, self.n_real, "Real")
        v = self._checked_vrs(known, self.n_real, "Real")
        dv = np.asarray(dv_known, dtype=float)
        if dv.shape != v.shape:
            raise FmuError(f"{v.size} known value references but {dv.size} seed values")
        if not np.all(np.isfinite(dv)):
            raise FmuError("the seed dv_known is not finite")
        # the causality once per variable block (a loop over the 2 N value references
        # of a whole-field derivative ran in Python at every coupling iteration)
        for vrs_k, kind in ((z, "output"), (v, "input")):
            blocks = self._vr_block[vrs_k]
            for b in np.unique(blocks):
                spec = self._real_specs[int(b)]
                if spec.causality != kind:
                    vr = int(vrs_k[blocks == b][0])
                    raise FmuError(
                        f"{self.variable_name(vr)} ({spec.causality}) cannot be "
                        f"{'an unknown' if kind == 'output' else 'a known'} of a directional "
                        f"derivative (need an {kind})"
                    )
        self.refresh_initial_outputs()
        return np.asarray(self.directional_derivative(z, v, dv), dtype=float)

    @staticmethod
    def _fast_error(msg_ptr: int, cap: int, text: str) -> int:
        data = text.encode("utf-8", "replace")[: max(cap - 1, 0)]
        if cap > 0:
            ctypes.memmove(msg_ptr, data + b"\0", len(data) + 1)
        return 1

    def _fast_get(self, vr_ptr, nvr, value_ptr, msg_ptr, cap) -> int:
        """fmi2GetReal from the shim: the C arrays as numpy views; 0, or 1 with a message."""
        out = None
        try:
            vrs = np.frombuffer((ctypes.c_uint32 * nvr).from_address(vr_ptr), dtype=np.uint32)
            out = np.frombuffer((ctypes.c_double * nvr).from_address(value_ptr), dtype=float)
            out[:] = self.get_real_array(self._checked_vrs(vrs, self.n_real, "Real"))
            self.sync_buffer_flag()
            return 0
        except FmuError as exc:
            text = f"get_real: {exc}"
        except Exception as exc:  # noqa: BLE001 - must not escape into C
            text = f"get_real: {type(exc).__name__}: {exc}"
        if out is not None:
            out[:] = np.nan
        self.sync_buffer_flag()
        return self._fast_error(msg_ptr, cap, text)

    def _fast_set(self, vr_ptr, nvr, value_ptr, msg_ptr, cap) -> int:
        """fmi2SetReal from the shim: the same checks as :meth:`set_real`; 0, or 1."""
        try:
            vrs = np.frombuffer((ctypes.c_uint32 * nvr).from_address(vr_ptr), dtype=np.uint32)
            vals = np.frombuffer((ctypes.c_double * nvr).from_address(value_ptr), dtype=float)
            self._set_real_checked(vrs, vals)
            self.sync_buffer_flag()
            return 0
        except FmuError as exc:
            text = f"set_real: {exc}"
        except Exception as exc:  # noqa: BLE001 - must not escape into C
            text = f"set_real: {type(exc).__name__}: {exc}"
        self.sync_buffer_flag()
        return self._fast_error(msg_ptr, cap, text)

    # ------------------------------------------------------------------ registration
    def add_real(self, name: str, *, size: int | None = None, **spec: Any) -> None:
        """Register a Real scalar (``size=None``) or the array ``name[1..size]``."""
        if self._finalized:
            raise RuntimeError("add_real after finalize_variables")
        self._real_specs.append(RealSpec(name=name, size=size, **spec))

    def add_integer(self, name: str, **spec: Any) -> None:
        """Register an Integer parameter."""
        if self._finalized:
            raise RuntimeError("add_integer after finalize_variables")
        self._int_specs.append(IntegerSpec(name=name, **spec))

    def add_string(self, name: str, **spec: Any) -> None:
        """Register a String parameter (value references after all Integers)."""
        if self._finalized:
            raise RuntimeError("add_string after finalize_variables")
        self._str_specs.append(StringSpec(name=name, **spec))

    def finalize_variables(self) -> None:
        """Allocate the value buffer and the per-value-reference tables."""
        sizes = [1 if s.size is None else s.size for s in self._real_specs]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.intp)
        n = int(offsets[-1])
        self.n_real = n
        self._values = np.empty(n)
        self._slices: dict[str, slice] = {}
        self._spec_by_name: dict[str, RealSpec] = {}
        self._vr_block = np.empty(n, dtype=np.intp)
        self._settable_init = np.zeros(n, dtype=bool)  # before/at initialization
        self._settable_step = np.zeros(n, dtype=bool)  # in step mode
        self._check_pos = np.zeros(n, dtype=bool)
        self._check_nonneg = np.zeros(n, dtype=bool)
        self._nonneg_floor = np.zeros(n)
        self._check_finite = np.zeros(n, dtype=bool)
        for b, (spec, lo, hi) in enumerate(
            zip(self._real_specs, offsets[:-1], offsets[1:], strict=True)
        ):
            if spec.name in self._slices:
                raise RuntimeError(f"variable {spec.name!r} registered twice")
            sl = slice(int(lo), int(hi))
            self._slices[spec.name] = sl
            self._spec_by_name[spec.name] = spec
            self._values[sl] = spec.start
            self._vr_block[sl] = b
            self._settable_init[sl] = spec.causality in ("input", "parameter")
            self._settable_step[sl] = spec.causality == "input"
            self._check_pos[sl] = spec.positive
            self._check_nonneg[sl] = spec.nonnegative
            self._nonneg_floor[sl] = -abs(spec.nonnegative_tol)
            self._check_finite[sl] = spec.finite
        self._block_offsets = offsets
        #: value references the shim may read from the buffer itself (1) when
        #: ``_c_current[0]`` is 1; subclasses clear values computed when read
        self._c_direct = np.ones(n, dtype=np.uint8)
        self._c_current = np.zeros(1, dtype=np.int32)
        if getattr(self, "_shim_lib", None) is not None:
            self._register_buffer(self._shim_lib)
        self._int_values = np.array([s.start for s in self._int_specs], dtype=np.int64)
        self._int_index = {s.name: i for i, s in enumerate(self._int_specs)}
        self._str_values = [s.start for s in self._str_specs]
        self._str_index = {s.name: i for i, s in enumerate(self._str_specs)}
        self._finalized = True

    # ------------------------------------------------------------------ access
    def array(self, name: str) -> np.ndarray:
        """Return the live view of an array (one-element view for a scalar) in the buffer."""
        return self._values[self._slices[name]]

    def real(self, name: str) -> float:
        """Return the value of a Real scalar."""
        return float(self._values[self._slices[name].start])

    def set_array(self, name: str, value) -> None:
        """Copy ``value`` into the buffer slot of ``name`` (array or scalar)."""
        self._values[self._slices[name]] = value

    def integer(self, name: str) -> int:
        """Return the value of an Integer parameter."""
        return int(self._int_values[self._int_index[name]])

    def string(self, name: str) -> str:
        """Return the value of a String parameter."""
        return self._str_values[self._str_index[name]]

    @property
    def _str_vr0(self) -> int:
        """Value reference of the first String variable (after all Reals and Integers)."""
        return self.n_real + len(self._int_specs)

    def value_reference(self, name: str) -> int:
        """Value reference of a scalar or of ``array[i]`` (1-based, FMI naming)."""
        if name.endswith("]") and "[" in name:
            base, idx = name[:-1].split("[")
            sl = self._slices[base]
            i = int(idx)
            if not 1 <= i <= sl.stop - sl.start:
                raise KeyError(name)
            return sl.start + i - 1
        if name in self._int_index:
            return self.n_real + self._int_index[name]
        if name in self._str_index:
            return self._str_vr0 + self._str_index[name]
        return self._slices[name].start

    def variable_name(self, vr: int) -> str:
        """Return the FMI name of a Real or Integer value reference."""
        if 0 <= vr < self.n_real:
            spec = self._real_specs[self._vr_block[vr]]
            if spec.size is None:
                return spec.name
            return f"{spec.name}[{vr - self._slices[spec.name].start + 1}]"
        j = vr - self.n_real
        if 0 <= j < len(self._int_specs):
            return self._int_specs[j].name
        j -= len(self._int_specs)
        if 0 <= j < len(self._str_specs):
            return self._str_specs[j].name
        return f"<unknown value reference {vr}>"

    # ------------------------------------------------------------------ logging
    def log_error(self, msg: str) -> None:
        """Log with status error (the status shim then returns fmi2Error)."""
        self.log(msg.replace("%", "%%"), Fmi2Status.error)

    def log_discard(self, msg: str) -> None:
        """Log with status discard."""
        self.log(msg.replace("%", "%%"), Fmi2Status.discard)

    def log_info(self, msg: str) -> None:
        """Log with status ok (category logAll)."""
        self.log(msg.replace("%", "%%"), Fmi2Status.ok, category="logAll")

    # ------------------------------------------------------------------ FMI: get/set
    def _nan_list(self, vrs, *_):
        return [float("nan")] * len(vrs)

    def _zero_list(self, vrs, *_):
        return [0] * len(vrs)

    def _checked_vrs(self, vrs, n: int, kind: str, offset: int = 0) -> np.ndarray:
        """Indices ``vrs - offset`` of the ``n`` variables of ``kind``; FmuError names a bad one."""
        idx = np.asarray(vrs, dtype=np.intp) - offset
        if idx.size and (idx.min() < 0 or idx.max() >= n):
            bad = idx[(idx < 0) | (idx >= n)][0]
            article = "an" if kind[0] in "AEIOU" else "a"
            raise FmuError(f"value reference {int(bad) + offset} is not {article} {kind} variable")
        return idx

    @guarded(default=_nan_list)
    def get_real(self, vrs) -> list[float]:
        """Values for ``vrs`` (list of value references), vectorized."""
        return self.get_real_array(self._checked_vrs(vrs, self.n_real, "Real")).tolist()

    def get_real_array(self, idx: np.ndarray) -> np.ndarray:
        """Values at the checked value references ``idx`` (the hook subclasses extend).

        In Initialization Mode the outputs (the InitialUnknowns) are computed from the
        parameters and inputs set so far before they are read, and again after any of
        those changes (FMI 2.0 lets a host read them there). Reading back only
        parameters and inputs computes nothing (so a parameter the computation would refuse
        can still be read, and the refusal comes when an output is read).
        """
        self.refresh_initial_outputs_for(idx)
        return self._values[idx]

    def refresh_initial_outputs_for(self, idx: np.ndarray) -> None:
        """:meth:`refresh_initial_outputs` if ``idx`` holds an output (or a calculated value)."""
        if idx.size and not self._settable_init[idx].all():
            self.refresh_initial_outputs()

    def refresh_initial_outputs(self) -> None:
        """In Initialization Mode, compute the outputs if a parameter or input changed."""
        if self.mode == INITIALIZATION and self._initial_stale:
            self.on_initial_outputs()
            self._initial_stale = False

    @guarded()
    def set_real(self, vrs, values) -> None:
        """Check then store ``values`` at ``vrs``; nothing is stored if one is bad."""
        self._set_real_checked(vrs, values)

    def _set_real_checked(self, vrs, values) -> None:
        if self.mode == TERMINATED:
            raise FmuError("set_real after terminate")
        if self._pending_result is not None:
            self._flush_result()  # an input changes: the FMU leaves its time
        idx = self._checked_vrs(vrs, self.n_real, "Real")
        vals = np.asarray(values, dtype=float)
        settable = self._settable_step if self.mode == STEP else self._settable_init
        ok = settable[idx]
        if not ok.all():
            vr = int(idx[~ok][0])
            spec = self._real_specs[self._vr_block[vr]]
            raise FmuError(
                f"{self.variable_name(vr)} ({spec.causality}) cannot be set in {self.mode} mode"
            )
        bad = (self._check_finite[idx] & ~np.isfinite(vals)) | (self._check_pos[idx] & ~(vals > 0))
        bad |= self._check_nonneg[idx] & ~(vals >= self._nonneg_floor[idx])
        if bad.any():
            k = int(np.flatnonzero(bad)[0])
            vr = int(idx[k])
            spec = self._real_specs[self._vr_block[vr]]
            need = "positive" if spec.positive else "non-negative" if spec.nonnegative else ""
            raise FmuError(
                f"{self.variable_name(vr)} = {float(vals[k])!r} [{spec.unit}] is invalid: it "
                f"must be finite{' and ' + need if need else ''} "
                f"({int(bad.sum())} bad value(s) in this call, none stored)"
            )
        self._values[idx] = vals
        if self.mode != STEP:
            self._initial_stale = True
        self.on_inputs_changed()

    @guarded(default=_zero_list)
    def get_integer(self, vrs) -> list[int]:
        """Integer values (value references after the Real ones)."""
        idx = self._checked_vrs(vrs, len(self._int_specs), "Integer", self.n_real)
        return self._int_values[idx].tolist()

    @guarded()
    def set_integer(self, vrs, values) -> None:
        """Set Integer parameters (before the end of initialization only)."""
        idx = self._checked_vrs(vrs, len(self._int_specs), "Integer", self.n_real)
        if self.mode not in (INSTANTIATED, INITIALIZATION):
            raise FmuError(f"parameters cannot be set in {self.mode} mode")
        vals = np.asarray(values, dtype=np.int64)
        for i, v in zip(idx.tolist(), vals.tolist(), strict=True):
            spec = self._int_specs[i]
            if (spec.minimum is not None and v < spec.minimum) or (
                spec.maximum is not None and v > spec.maximum
            ):
                hint = f" ({spec.choices})" if spec.choices else ""
                if spec.maximum is None:
                    allowed = f"below the minimum {spec.minimum}"
                elif spec.minimum is None:
                    allowed = f"above the maximum {spec.maximum}"
                else:
                    allowed = f"outside [{spec.minimum}, {spec.maximum}]"
                raise FmuError(f"{spec.name} = {v} is {allowed}{hint}; nothing stored")
        self._int_values[idx] = vals
        self._initial_stale = True

    def _empty_list(self, vrs, *_):
        return [False if isinstance(vrs, list) else ""] * len(vrs)

    @guarded(default=lambda self, vrs, *a: [False] * len(vrs))
    def get_boolean(self, vrs) -> list[bool]:  # noqa: D102
        raise FmuError("this FMU has no Boolean variables")

    @guarded(default=lambda self, vrs, *a: [""] * len(vrs))
    def get_string(self, vrs) -> list[str]:
        """String values (value references after the Integer ones)."""
        idx = self._checked_vrs(vrs, len(self._str_specs), "String", self._str_vr0)
        return [self._str_values[i] for i in idx.tolist()]

    @guarded()
    def set_boolean(self, vrs, values) -> None:  # noqa: D102
        raise FmuError("this FMU has no Boolean variables")

    @guarded()
    def set_string(self, vrs, values) -> None:
        """Set String parameters (before the end of initialization only)."""
        idx = self._checked_vrs(vrs, len(self._str_specs), "String", self._str_vr0)
        if self.mode not in (INSTANTIATED, INITIALIZATION):
            raise FmuError(f"parameters cannot be set in {self.mode} mode")
        values = list(values)
        for i, v in zip(idx.tolist(), values, strict=False):
            if v is None:  # a NULL fmi2String / fmi3String (the wrappers pass None)
                raise FmuError(f"{self._str_specs[i].name}: the value is a NULL string")
        vals = [v.decode("utf-8") if isinstance(v, bytes) else str(v) for v in values]
        if len(vals) != idx.size:
            raise FmuError(f"{idx.size} value references but {len(vals)} values")
        for i, v in zip(idx.tolist(), vals, strict=True):
            self.check_string(self._str_specs[i].name, v)
        for i, v in zip(idx.tolist(), vals, strict=True):
            self._str_values[i] = v

    # ------------------------------------------------------------------ FMI: modes
    @guarded()
    def setup_experiment(self, start_time: float, stop_time=None, tolerance=None) -> None:
        """Record the start time (instantiated mode only)."""
        if self.mode != INSTANTIATED:
            raise FmuError(f"setup_experiment in {self.mode} mode")
        if not np.isfinite(start_time):
            raise FmuError(f"start time {start_time!r} must be finite")
        if stop_time is not None and not np.isfinite(stop_time):
            raise FmuError(f"stop time {stop_time!r} must be finite")
        if stop_time is not None and stop_time < start_time:
            raise FmuError(f"stop time {stop_time!r} is before the start time {start_time!r}")
        self.start_time = float(start_time)
        self.time = float(start_time)
        self.stop_time = None if stop_time is None else float(stop_time)

    @guarded()
    def enter_initialization_mode(self) -> None:
        """Enter initialization mode."""
        if self.mode != INSTANTIATED:
            raise FmuError(f"enter_initialization_mode in {self.mode} mode")
        self.mode = INITIALIZATION
        self._initial_stale = True

    @guarded()
    def exit_initialization_mode(self) -> None:
        """Build the numerics from the parameters and compute every output.

        Outputs already computed in Initialization Mode for the same parameters and
        inputs are kept (:meth:`on_initial_outputs` is not repeated).
        """
        if self.mode != INITIALIZATION:
            raise FmuError(f"exit_initialization_mode in {self.mode} mode")
        self.refresh_initial_outputs()
        results = self._result_files()  # a bad folder: fmi2Error, still initializing
        self.on_exit_initialization()
        self.mode = STEP
        if results is not None and results.wanted(self.time):
            self._write_result(results, self.time)

    @guarded(default=lambda self, *a: False)
    def do_step(self, current_time: float, step_size: float) -> bool:
        """Advance from ``current_time`` by ``step_size``; False means discard."""
        if self.mode != STEP:
            raise FmuError(f"do_step in {self.mode} mode (call exit_initialization_mode first)")
        if not (np.isfinite(step_size) and step_size > 0):
            raise FmuError(f"step size {step_size!r} must be positive and finite")
        tol = 1e-9 * max(1.0, abs(self.time), abs(step_size))
        if not abs(current_time - self.time) <= tol:  # also a NaN current time
            raise FmuError(
                f"current communication point {current_time!r} differs from the FMU time "
                f"{self.time!r} (restore a state to go back)"
            )
        stop = self.stop_time
        if stop is not None and self.time + step_size > stop + 1e-9 * max(
            1.0, abs(stop), abs(step_size)
        ):
            raise FmuError(
                f"the step from {current_time!r} by {step_size!r} ends past the stop time "
                f"{stop!r} of the experiment"
            )
        self._flush_result()  # the FMU leaves the communication point it is at
        ok, message = self.on_step(float(self.time), float(step_size))
        if not ok:
            self.log_discard(f"do_step at t={current_time!r}, h={step_size!r}: {message}")
            return False
        self.time = float(self.time + step_size)
        results = self._result_files()
        if results is not None and results.wanted(self.time, step_size):
            if self.integer("result_when") == RESULT_ON_LEAVE:
                self._pending_result = self.time
            else:
                self._write_result(results, self.time)
        return True

    @guarded()
    def terminate(self) -> None:
        """Terminate (no further steps); a result file still to write is written."""
        self.mode = TERMINATED
        self._flush_result()

    # ------------------------------------------------------------------ result files
    #: True where the FMI interface maps String variables (FMI 2.0 and FMI 3.0 both do;
    #: a model used without such an interface registers no result parameters)
    string_parameters = False

    def add_result_parameters(self) -> None:
        """Register ``result_dir`` and ``result_times`` (:mod:`fmus.results`).

        Only in an FMU whose interface has String variables (:attr:`string_parameters`).
        """
        self._results_cache = None
        if not self.string_parameters:
            return
        self.add_integer(
            "result_when",
            description=RESULT_WHEN_DESCRIPTION,
            start=RESULT_AT_STEP,
            minimum=RESULT_AT_STEP,
            maximum=RESULT_ON_LEAVE,
            choices="0 = at the step, 1 = on leaving the time",
        )
        self.add_string(
            "result_dir",
            description="folder for the result files written at communication points "
            f"({self.modelName}_t<time>.npz, atomically); empty: none written",
            start="",
        )
        self.add_string(
            "result_times",
            description="communication times at which result files are written, "
            "separated by blanks or commas; empty: every communication point",
            start="",
        )
        self._results_cache: tuple[tuple[str, str], Any] | None = None

    def check_string(self, name: str, value: str) -> None:
        """Refuse a bad ``result_dir`` or ``result_times`` when it is set."""
        from fmus import results

        try:
            if name == "result_dir":
                results.check_result_dir(value)
            elif name == "result_times":
                results.parse_times(value)
        except ValueError as exc:
            raise FmuError(f"{exc}; nothing stored") from None

    def _result_files(self):
        """The :class:`fmus.results.ResultFiles` of the parameters (None: no files).

        The folder is created the first time; FmuError if it cannot be.
        """
        if "result_dir" not in getattr(self, "_str_index", {}):
            return None
        from fmus import results

        key = (self.string("result_dir"), self.string("result_times"))
        if self._results_cache is not None and self._results_cache[0] == key:
            return self._results_cache[1]
        try:
            folder = results.check_result_dir(key[0], create=True)
            times = results.parse_times(key[1])
        except ValueError as exc:
            raise FmuError(str(exc)) from None
        files = None if folder is None else results.ResultFiles(self.modelName, folder, times)
        self._results_cache = (key, files)
        return files

    def _flush_result(self) -> None:
        """Write the result file of the communication point the FMU is leaving, if due.

        With ``result_when = 1`` the file of a wanted time is written when the FMU
        leaves that time (the next ``do_step``, an input set, a state taken,
        ``terminate``) from the state it holds there; ``set_fmu_state`` drops it (the
        step is undone: its repetition, if any, writes its own).
        """
        t = self._pending_result
        if t is None:
            return
        self._pending_result = None
        files = self._result_files()
        if files is not None:
            self._write_result(files, t)

    def _write_result(self, files, t: float) -> None:
        try:
            files.write(t, self.result_fields())
        except OSError as exc:
            raise FmuError(
                f"result file at t={t!r} in result_dir = {str(files.folder)!r} not written "
                f"({exc}); the step is done"
            ) from None

    def result_fields(self) -> dict[str, np.ndarray]:
        """The arrays of a result file at the current time (subclasses with files)."""
        return {}

    # ------------------------------------------------------------------ hooks
    def on_inputs_changed(self) -> None:
        """React to a successful ``set_real`` (default: nothing)."""

    def directional_derivative(
        self, unknown: np.ndarray, known: np.ndarray, dv: np.ndarray
    ) -> np.ndarray:
        """``J dv`` for checked output value references ``unknown`` and input ones ``known``.

        Only called if ``model_options["providesDirectionalDerivative"]``.
        """
        raise FmuError("this FMU provides no directional derivatives")

    def on_initial_outputs(self) -> None:
        """Compute every output at the start time from the parameters and inputs so far.

        Builds the numerics (raise FmuError to refuse). Called in Initialization Mode
        before outputs are read after a change of a parameter or input, and by
        ``exit_initialization_mode`` if they are stale.
        """
        raise NotImplementedError

    def on_exit_initialization(self) -> None:
        """Leave Initialization Mode after :meth:`on_initial_outputs` (default: nothing)."""

    def on_step(self, t: float, h: float) -> tuple[bool, str]:
        """Advance; return (ok, message). Must leave the state unchanged if not ok."""
        raise NotImplementedError

    def extra_state(self) -> dict[str, Any]:
        """Subclass state beyond the value buffer: flat dict of arrays/scalars (copied)."""
        return {}

    def restore_extra_state(self, state: Mapping[str, Any]) -> None:
        """Restore what :meth:`extra_state` returned and rebuild derived objects.

        Called after the value buffer, time and mode are restored; ``state`` holds
        fresh copies. :attr:`restoring_deserialized` tells whether the state came from
        ``fmi2DeSerializeFMUstate``.
        """

    # ------------------------------------------------------------------ FMI: state
    @guarded()
    def _get_fmu_state(self) -> dict[str, Any]:
        self._flush_result()  # a state taken: the host moves on (or may come back here)
        state: dict[str, Any] = {
            "__format__": STATE_FORMAT,
            "__guid__": str(self.guid),
            "__values__": self._values.copy(),
            "__ints__": self._int_values.copy(),
            "__time__": float(self.time),
            "__start_time__": float(self.start_time),
            "__mode__": self.mode,
        }
        for key, value in self.extra_state().items():
            if key.startswith("__"):
                raise RuntimeError(f"extra state key {key!r} is reserved")
            state[key] = np.array(value, copy=True)
        return state

    @guarded()
    def _set_fmu_state(self, state: dict[str, Any]) -> None:
        self._check_state(state)
        self._pending_result = None  # the step to that time is undone
        values = np.asarray(state["__values__"], dtype=float)
        extra = {k: np.array(v, copy=True) for k, v in state.items() if not k.startswith("__")}
        self._values[:] = values
        self._int_values[:] = np.asarray(state["__ints__"], dtype=np.int64)
        self.time = float(state["__time__"])
        self.start_time = float(state["__start_time__"])
        self.mode = str(state["__mode__"])
        self._initial_stale = True
        self.restoring_deserialized = bool(state.get("__deserialized__", False))
        try:
            self.restore_extra_state(extra)
        finally:
            self.restoring_deserialized = False

    @staticmethod
    def _fmu_state_to_bytes(state: dict[str, Any]) -> bytes:
        # pythonfmu's fmi2SerializedFMUstateSize and fmi2SerializeFMUstate each call this
        # with the same state (the size, then the bytes): the bytes of the last state are
        # kept for the one call that follows (an FMU state is never changed once taken)
        last = _LAST_SERIALIZED
        if last[0] is state:
            data = last[1]
            last[0], last[1] = None, b""
            return data
        buf = io.BytesIO()
        np.savez(buf, **{k: np.asarray(v) for k, v in state.items() if k != "__deserialized__"})
        data = buf.getvalue()
        last[0], last[1] = state, data
        return data

    @classmethod
    def _fmu_state_from_bytes(cls, data: bytes) -> dict[str, Any]:
        """Read serialized state bytes; garbage, truncated or foreign bytes are refused.

        pythonfmu's wrapper calls this on the class (no instance to log through): a
        refusal is reported to the status shim (``bone_cosim_refuse_state``), so
        ``fmi2DeSerializeFMUstate`` returns ``fmi2Error`` and no state; without the
        shim the returned placeholder is refused by ``fmi2SetFMUstate``.
        """
        try:
            with np.load(io.BytesIO(bytes(data)), allow_pickle=False) as z:
                state = {k: z[k] for k in z.files}
            for k in ("__format__", "__guid__", "__mode__"):
                if k in state:
                    state[k] = str(state[k])
            if state.get("__format__") != STATE_FORMAT:
                raise FmuError("not an FMU state of this FMU (format mismatch)")
        except Exception as exc:  # noqa: BLE001 - any unreadable byte string
            if isinstance(exc, FmuError):
                why = str(exc)
            elif isinstance(exc, ValueError) and "pickle" in str(exc):
                # bytes that are no .npz archive: numpy takes them for pickled data, and
                # its advice to unpickle them would be wrong here (a state from outside is
                # never unpickled: it could run code)
                why = "not an archive of the FMU's state arrays"
            else:
                why = f"{type(exc).__name__}: {exc}"
            msg = f"the {len(data)} bytes are not an FMU state ({why})"
            for refuse in _REFUSE_STATE:
                refuse(msg.encode("utf-8", "replace"))
            return {"__format__": "invalid"}
        state["__deserialized__"] = True
        return state

    def _check_state(self, state: Mapping[str, Any]) -> None:
        """Raise FmuError unless ``state`` is a complete state of this FMU."""
        if not isinstance(state, Mapping) or state.get("__format__") != STATE_FORMAT:
            raise FmuError("not an FMU state of this FMU (format mismatch)")
        missing = [
            k
            for k in ("__guid__", "__values__", "__ints__", "__time__", "__start_time__")
            if k not in state
        ]
        if missing or state.get("__mode__") not in (INSTANTIATED, INITIALIZATION, STEP, TERMINATED):
            raise FmuError(f"FMU state is incomplete (missing {missing or ['__mode__']})")
        if str(state["__guid__"]) != str(self.guid):
            raise FmuError(
                f"FMU state belongs to a different FMU (guid {state['__guid__']} != {self.guid})"
            )
        values = np.asarray(state["__values__"])
        if values.shape != self._values.shape or values.dtype.kind != "f":
            raise FmuError(f"FMU state has {values.size} values, this FMU {self._values.size}")
        ints = np.asarray(state["__ints__"])
        if ints.shape != self._int_values.shape or ints.dtype.kind not in "iu":
            raise FmuError(f"FMU state has {ints.size} integers, this FMU {self._int_values.size}")
        for k in ("__time__", "__start_time__"):
            v = np.asarray(state[k])
            if v.shape != () or v.dtype.kind != "f" or not np.isfinite(v):
                raise FmuError(f"FMU state {k.strip('_')} is not a finite number")

    # ------------------------------------------------------------------ XML
    def to_xml(self, model_options: Mapping[str, str] | None = None) -> Any:
        """Build the complete ``modelDescription.xml`` (units, structure, capabilities).

        Returns the root as an lxml element (ElementTree's API), which lxml serializes in C
        (:func:`fmus.build.build_slave_fmu`); ElementTree's serializer is Python and takes
        as long again as building the 190k elements of a paper-size FMU pair.
        """
        # lxml: at build time only, not needed in the FMU's host
        from lxml.etree import Element, SubElement, XMLParser, fromstring

        t = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        attrib = {
            "fmiVersion": "2.0",
            "modelName": self.modelName,
            "guid": f"{{{self.guid!s}}}",
            "generationTool": "bone-cosim (pythonfmu 0.7.0)",
            "generationDateAndTime": t,
            "variableNamingConvention": "structured",
            "numberOfEventIndicators": "0",
        }
        for attr in ("description", "author", "license", "version", "copyright"):
            value = getattr(self, attr, None)
            if value is not None:
                attrib[attr] = str(value)
        root = Element("fmiModelDescription", attrib)
        cs = {k: str(v).lower() for k, v in self.model_options.items()}
        cs["modelIdentifier"] = self.modelName
        cs["canNotUseMemoryManagementFunctions"] = "true"
        SubElement(root, "CoSimulation", cs)
        units = sorted({s.unit for s in self._real_specs if s.unit})
        if units:
            ud = SubElement(root, "UnitDefinitions")
            for u in units:
                SubElement(ud, "Unit", {"name": u})
        cats = SubElement(root, "LogCategories")
        for name, desc in self.log_categories.items():
            SubElement(cats, "Category", {"name": name, "description": desc})
        de = getattr(self, "default_experiment", None)
        if de is not None:
            SubElement(
                root,
                "DefaultExperiment",
                {
                    k: repr(float(v))
                    for k, v in (
                        ("startTime", de.start_time),
                        ("stopTime", de.stop_time),
                        ("stepSize", de.step_size),
                    )
                    if v is not None
                },
            )
        # the real variables (one per array element: 190k elements for a paper-size
        # FMU pair) written as text and parsed by lxml, 3-4 times faster than building
        # them element by element; the same elements and attributes in the same order
        text = ["<ModelVariables>"]
        outputs: list[int] = []
        index = 0
        for spec in self._real_specs:
            sl = self._slices[spec.name]
            base = _xml_attr(spec.name)
            names = (
                [base] if spec.size is None else [f"{base}[{i}]" for i in range(1, spec.size + 1)]
            )
            head = f'" description="{_xml_attr(spec.description)}" causality="'
            unit = f' unit="{_xml_attr(spec.unit)}"' if spec.unit else ""
            starts = None
            if spec.causality == "input":
                head += 'input" variability="continuous">'
                starts = self._values[sl.start : sl.start + len(names)].tolist()
            elif spec.causality == "parameter":
                head += 'parameter" variability="fixed" initial="exact">'
                starts = self._values[sl.start : sl.start + len(names)].tolist()
            elif spec.causality == "output":
                head += 'output" variability="continuous" initial="calculated">'
                outputs.extend(range(index + 1, index + len(names) + 1))
            else:
                head += 'local" variability="continuous" initial="calculated">'
            if starts is None:
                text += [
                    f'<ScalarVariable name="{name}" valueReference="{sl.start + k}{head}'
                    f"<Real{unit}/></ScalarVariable>"
                    for k, name in enumerate(names)
                ]
            else:
                text += [
                    f'<ScalarVariable name="{name}" valueReference="{sl.start + k}{head}'
                    f'<Real{unit} start="{v!r}"/></ScalarVariable>'
                    for k, (name, v) in enumerate(zip(names, starts, strict=True))
                ]
            index += len(names)
        text.append("</ModelVariables>")
        parser = XMLParser(huge_tree=True)
        mv = fromstring("".join(text), parser)
        root.append(mv)
        for j, spec in enumerate(self._int_specs):
            index += 1
            a = {
                "name": spec.name,
                "valueReference": str(self.n_real + j),
                "description": spec.description,
                "causality": "parameter",
                "variability": "fixed",
                "initial": "exact",
            }
            sv = SubElement(mv, "ScalarVariable", a)
            ia = {"start": str(int(self._int_values[j]))}
            if spec.minimum is not None:
                ia["min"] = str(spec.minimum)
            if spec.maximum is not None:
                ia["max"] = str(spec.maximum)
            SubElement(sv, "Integer", ia)
        for j, spec in enumerate(self._str_specs):
            index += 1
            a = {
                "name": spec.name,
                "valueReference": str(self._str_vr0 + j),
                "description": spec.description,
                "causality": "parameter",
                "variability": "fixed",
                "initial": "exact",
            }
            sv = SubElement(mv, "ScalarVariable", a)
            SubElement(sv, "String", {"start": str(self._str_values[j])})
        if outputs:
            unknowns = "".join([f'<Unknown index="{i}"/>' for i in outputs])
            ms = f"<ModelStructure><Outputs>{unknowns}</Outputs>"
            ms += f"<InitialUnknowns>{unknowns}</InitialUnknowns></ModelStructure>"
            root.append(fromstring(ms, parser))
        else:
            SubElement(root, "ModelStructure")
        return root


_XML_ESCAPES = str.maketrans(
    {
        "&": "&amp;",
        "<": "&lt;",
        ">": "&gt;",
        '"': "&quot;",
        "\n": "&#10;",
        "\r": "&#13;",
        "\t": "&#09;",
    }
)


def _xml_attr(value: str) -> str:
    """``value`` escaped for a double-quoted XML attribute (as ElementTree writes it)."""
    return str(value).translate(_XML_ESCAPES)


class VectorSlave(VectorCore, Fmi2Slave):
    """An FMI 2.0 slave (pythonfmu 0.7.0) on :class:`VectorCore`."""

    string_parameters = True
