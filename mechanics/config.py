"""Configuration of the mechanics solver: materials, hypothesis, thickness, Newton.

All classes are frozen keyword-only dataclasses; values are validated on creation
and a bad value raises :class:`mechanics.errors.ConfigError` or
:class:`mechanics.errors.MaterialError` naming the parameter.
Units: mm, N, MPa; densities in kg/m^3 (only the ratio rho / rho_ref enters).
"""

from __future__ import annotations

import collections.abc
import dataclasses
import importlib.util
import math
import numbers
import types
import typing
from dataclasses import dataclass, field
from typing import Literal

from .errors import ConfigError, MaterialError

#: Mesh regions of bone: density-weighted neo-Hookean, coupled to the biology (the
#: others are implants).
BONE_REGIONS = ("cortical", "spongy", "bone")

#: Quadrature orders of ``MechanicsConfig.intorder``: scikit-fem's triangle rules.
INTORDER_RANGE = (2, 19)


_HINTS: dict[type, dict[str, typing.Any]] = {}


def _type_problem(value: typing.Any, hint: typing.Any) -> str | None:
    """What is wrong with ``value`` for the annotation ``hint`` (None: fine or not checked)."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        probs = [_type_problem(value, a) for a in args if a is not type(None)]
        return None if any(p is None for p in probs) else probs[0]
    if origin is Literal:
        return None  # each class checks its choices with its own message
    if hint is float:
        ok = isinstance(value, numbers.Real) and not isinstance(value, bool)
        return None if ok else "must be a number"
    if hint is int:
        ok = isinstance(value, numbers.Integral) and not isinstance(value, bool)
        return None if ok else "must be a whole number"
    if hint is bool:
        return None if isinstance(value, bool) or type(value).__name__ == "bool_" else (
            "must be true or false"
        )
    if hint is str:
        return None if isinstance(value, str) else "must be a string"
    if origin in (dict, typing.Mapping) or hint is dict:
        return None if isinstance(value, collections.abc.Mapping) else "must be a table (dict)"
    if origin is tuple:
        if not isinstance(value, tuple | list):
            return "must be a list"
        item = args[0] if len(args) == 2 and args[1] is Ellipsis else None
        for i, v in enumerate(value):
            if isinstance(v, collections.abc.Mapping) and dataclasses.is_dataclass(item):
                continue  # a table the class turns into its item type (or refuses)
            prob = None if item is None else _type_problem(v, item)
            if prob:
                return f"[{i}] {prob}"
        return None
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return None if isinstance(value, hint) else f"must be a {hint.__name__}"
    return None


def check_field_types(obj: typing.Any, error: type[Exception] = ConfigError) -> None:
    """Refuse a field of the dataclass ``obj`` whose value is not of its annotated type.

    Numbers for ``float`` (not booleans), whole numbers for ``int``, booleans for
    ``bool``, strings, tables for ``dict``, lists for ``tuple[X, ...]`` (their items
    checked), instances for dataclass-typed fields, ``None`` where the annotation allows
    it; other annotations are left to the class. ``error(message)`` names the field:
    ``NewtonConfig.max_iter must be a whole number, got 2.5``.
    """
    cls = type(obj)
    hints = _HINTS.get(cls)
    if hints is None:
        try:
            hints = typing.get_type_hints(cls)
        except (NameError, TypeError):  # pragma: no cover - an unresolvable annotation
            hints = {}
        _HINTS[cls] = hints
    for f in dataclasses.fields(obj):
        if f.name not in hints:
            continue
        value = getattr(obj, f.name)
        prob = _type_problem(value, hints[f.name])
        if prob:
            sep = "" if prob.startswith("[") else " "
            raise error(f"{cls.__name__}.{f.name}{sep}{prob}, got {value!r}")


def _check_positive(owner: str, name: str, value: float, *, allow_zero: bool = False) -> None:
    ok = math.isfinite(value) and (value >= 0.0 if allow_zero else value > 0.0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise MaterialError(f"{owner}.{name} must be finite and {bound}, got {value!r}")


class _YoungPoisson:
    """Lamé parameters of a material given by Young's modulus ``E`` and Poisson's ``nu``."""

    E: float
    nu: float

    @property
    def lam(self) -> float:
        """First Lamé parameter (MPa)."""
        return self.E * self.nu / ((1.0 + self.nu) * (1.0 - 2.0 * self.nu))

    @property
    def mu(self) -> float:
        """Shear modulus (MPa)."""
        return self.E / (2.0 * (1.0 + self.nu))


@dataclass(frozen=True, kw_only=True)
class NeoHookeanBone:
    """Density-weighted compressible neo-Hookean bone (docs/model.md).

    ``P = (rho/rho_ref)^n [mu F + (lam ln J - mu) F^-T]``.

    Parameters
    ----------
    lam, mu
        Lamé parameters (MPa) of bone at the reference density.
    n
        Density exponent of the stiffness (dimensionless, >= 0).
    rho_ref
        Reference density rho* (kg/m^3).
    """

    lam: float
    mu: float
    n: float = 2.0
    rho_ref: float = 800.0

    def __post_init__(self) -> None:
        check_field_types(self, MaterialError)
        _check_positive("NeoHookeanBone", "lam", self.lam, allow_zero=True)
        _check_positive("NeoHookeanBone", "mu", self.mu)
        _check_positive("NeoHookeanBone", "n", self.n, allow_zero=True)
        _check_positive("NeoHookeanBone", "rho_ref", self.rho_ref)


@dataclass(frozen=True, kw_only=True)
class SaintVenantKirchhoff(_YoungPoisson):
    """Saint Venant-Kirchhoff implant material, ``S = lam tr(E) I + 2 mu E``.

    Parameters
    ----------
    E
        Young's modulus (MPa).
    nu
        Poisson's ratio, 0 <= nu < 0.5.
    """

    E: float
    nu: float

    def __post_init__(self) -> None:
        check_field_types(self, MaterialError)
        _check_positive("SaintVenantKirchhoff", "E", self.E)
        if not (math.isfinite(self.nu) and 0.0 <= self.nu < 0.5):
            raise MaterialError(f"SaintVenantKirchhoff.nu must be in [0, 0.5), got {self.nu!r}")


Material = NeoHookeanBone | SaintVenantKirchhoff

#: Cortical bone, Kuhl & Balle 2005 (docs/model.md).
CORTICAL = NeoHookeanBone(lam=9230.0, mu=6153.0)
#: Spongy bone (docs/model.md).
SPONGY = NeoHookeanBone(lam=1153.0, mu=769.0)
#: Ti6Al4V stem (docs/model.md).
TI6AL4V = SaintVenantKirchhoff(E=110000.0, nu=0.3)
#: 316L steel head (docs/model.md).
STEEL_316L = SaintVenantKirchhoff(E=230000.0, nu=0.3)


def default_materials() -> dict[str, Material]:
    """Materials of docs/model.md keyed by the region names of :mod:`mechanics.mesh`."""
    return {
        "cortical": CORTICAL,
        "spongy": SPONGY,
        "bone": CORTICAL,
        "stem": TI6AL4V,
        "head": STEEL_316L,
    }


@dataclass(frozen=True, kw_only=True)
class NewtonConfig:
    """Newton-Raphson settings.

    Converged when ``||r_free|| <= atol + rtol * ||f_ext||`` and the last increment
    satisfies ``||du|| <= inc_atol + inc_rtol * ||u||`` (2-norms over free dofs).

    Parameters
    ----------
    rtol
        Residual tolerance relative to the external force norm (reactions excluded).
    atol
        Absolute residual tolerance (N).
    inc_rtol, inc_atol
        Relative (to ||u||) and absolute (mm) increment tolerances.
    max_iter
        Maximum Newton iterations per load step.
    max_substeps
        Maximum number of step halvings when a load step fails (non-finite
        residual, J <= 0, singular tangent or no convergence); 0 disables substepping.
    forcing
        Inexact solves inside a coupling loop (0, the default, disables): a run is
        also converged when, after at least one iteration, ``||r_free|| <= forcing *
        ||r_0||``, with ``r_0`` the residual at the initial guess (the residual test
        is made at the new iterate, so it bounds the error; no increment test).
        Warm-started from the previous coupling iterate, ``r_0`` is proportional to
        the change of the density, so the error of each solve is ``forcing`` times
        that change and tightens as the coupling converges (an inexact Newton
        forcing term). With it the refresh rule ``FactorCache.excess_refresh``
        keeps the factorization fresh enough for one chord iteration per solve.
        Only for warm starts: a solve from ``u = 0`` (the first solve of a run, a
        restored unloaded state) is always solved to the full tolerance. Not for
        stand-alone solves from a guess, which would only be accurate to
        ``forcing``: only where the solver's factorization cache allows it
        (``FactorCache.inexact``, on in the ``"latest"`` warm-start mode of
        :class:`mechanics.state.SolverState`, off in its ``"state"`` mode). Example 2
        uses 0.1.
    factorization
        Sparse factorization of the tangent (:class:`mechanics.linalg.FactorCache`):
        ``"auto"`` (default) CHOLMOD supernodal Cholesky when ``cvxopt`` is installed
        (``pip install 'bone-cosim[fast]'``), else SuperLU in symmetric mode;
        ``"cholmod"`` (an error without cvxopt) or ``"superlu"``. Results agree
        within the Newton tolerance; CHOLMOD is 6-7 times faster at paper size.
    """

    rtol: float = 1e-8
    atol: float = 1e-10
    inc_rtol: float = 1e-6
    inc_atol: float = 1e-12
    max_iter: int = 25
    max_substeps: int = 8
    forcing: float = 0.0
    factorization: Literal["auto", "cholmod", "superlu"] = "auto"

    def __post_init__(self) -> None:
        check_field_types(self, ConfigError)
        for name in ("rtol", "atol", "inc_rtol", "inc_atol"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ConfigError(f"NewtonConfig.{name} must be finite and >= 0, got {v!r}")
        if not (math.isfinite(self.forcing) and 0.0 <= self.forcing < 1.0):
            raise ConfigError(f"NewtonConfig.forcing must be in [0, 1), got {self.forcing!r}")
        if self.factorization not in ("auto", "cholmod", "superlu"):
            raise ConfigError(
                "NewtonConfig.factorization must be 'auto', 'cholmod' or 'superlu', "
                f"got {self.factorization!r}"
            )
        if self.factorization == "cholmod" and importlib.util.find_spec("cvxopt") is None:
            raise ConfigError(
                "NewtonConfig.factorization = 'cholmod' needs cvxopt (CHOLMOD), which is "
                "not installed: pip install 'bone-cosim[fast]', or use 'auto' or 'superlu'"
            )
        if self.max_iter < 1:
            raise ConfigError(f"NewtonConfig.max_iter must be >= 1, got {self.max_iter!r}")
        if self.max_substeps < 0:
            raise ConfigError(f"NewtonConfig.max_substeps must be >= 0, got {self.max_substeps!r}")


@dataclass(frozen=True, kw_only=True)
class SidePlate(_YoungPoisson):
    """A second plate of fixed cortical bone over part of the slice (docs/model.md).

    The 2D femur models of Carter, Orr & Fyhrie (1989) and Beaupré, Orr & Carter (1990)
    add a "side plate" of elements for the anterior and posterior cortex: it shares the
    nodes of the frontal plate and carries load in parallel, with constant properties
    (it does not remodel). Here it is a neo-Hookean layer of thickness ``thickness``
    (Lamé parameters from ``E``, ``nu``) on every bone element whose centroid lies at
    ``y <= y_max`` (the femur's frame, mm; the shaft axis is y, proximal up). Its
    stress adds ``thickness * P_side(F)`` to the frontal plate's ``t * w P(F)`` at the
    same deformation gradient; it enters the residual and the tangent, not the
    stimulus psi (the energy of the remodelling frontal plate) and not d r / d rho.

    Parameters
    ----------
    thickness
        Side plate thickness (mm), > 0: the anterior and posterior cortex together.
    E
        Young's modulus (MPa), > 0; default 16000, the cortical bone of docs/model.md
        at rho* (lam 9230, mu 6153).
    nu
        Poisson's ratio, 0 <= nu < 0.5 (default 0.3).
    y_max
        The plate covers the bone elements whose centroid has ``y <= y_max`` (mm);
        a level above the femur's top covers all bone.
    """

    thickness: float
    E: float = 16000.0
    nu: float = 0.3
    y_max: float = 1.0e4

    def __post_init__(self) -> None:
        check_field_types(self, ConfigError)
        for name in ("thickness", "E"):
            v = getattr(self, name)
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0.0):
                raise ConfigError(f"SidePlate.{name} must be finite and > 0, got {v!r}")
        if not (
            isinstance(self.nu, int | float) and math.isfinite(self.nu) and 0.0 <= self.nu < 0.5
        ):
            raise ConfigError(f"SidePlate.nu must be in [0, 0.5), got {self.nu!r}")
        if not (isinstance(self.y_max, int | float) and math.isfinite(self.y_max)):
            raise ConfigError(f"SidePlate.y_max must be a finite level in mm, got {self.y_max!r}")


Hypothesis = Literal["plane_stress", "plane_strain"]
_SUPPORT_COMPONENTS = {"xy": (0, 1), "x": (0,), "y": (1,)}


@dataclass(frozen=True, kw_only=True)
class MechanicsConfig:
    """Configuration of :class:`mechanics.solver.MechanicsSolver`.

    Parameters
    ----------
    materials
        Region name -> material. Defaults to docs/model.md for ``cortical``, ``spongy``,
        ``bone``, ``stem``, ``head``. Every region of the mesh needs an entry.
    hypothesis
        ``"plane_stress"`` (P33 = 0, docs/model.md) or ``"plane_strain"`` (lambda3 = 1).
    thickness
        Out-of-plane thickness of the slice (mm); internal forces and the spread of
        the applied force scale with it.
    newton
        Newton settings.
    load_boundary
        Boundary that carries the applied force (uniform dead traction).
    supports
        Boundary name -> constrained components, ``"xy"`` (u = 0), ``"x"`` or
        ``"y"`` (rollers). Default: ``{"fixed": "xy"}``.
    intorder
        Quadrature order on triangles (4: 6 points, exact for P2 linear elasticity),
        within :data:`INTORDER_RANGE`.
    kernels
        Element kernels of the Newton residual, tangent and psi
        (:mod:`mechanics.ckernels`): ``"auto"`` (default) or ``"c"``, the compiled C
        kernels built when the project is installed (missing: an error saying what to
        do, never a silent fallback); ``"numpy"``, the reference, only when chosen.
        Results agree to round-off; C is 5-10 times faster.
    side_plate
        Optional :class:`SidePlate` (default None: the frontal plate alone, as before).
    """

    materials: dict[str, Material] = field(default_factory=default_materials)
    hypothesis: Hypothesis = "plane_stress"
    thickness: float = 10.0
    newton: NewtonConfig = field(default_factory=NewtonConfig)
    load_boundary: str = "load"
    supports: dict[str, str] = field(default_factory=lambda: {"fixed": "xy"})
    intorder: int = 4
    kernels: Literal["auto", "c", "numpy"] = "auto"
    side_plate: SidePlate | None = None

    def __post_init__(self) -> None:
        check_field_types(self, ConfigError)
        if self.side_plate is not None and not isinstance(self.side_plate, SidePlate):
            raise ConfigError(
                "MechanicsConfig.side_plate must be a SidePlate or None, got "
                f"{type(self.side_plate).__name__}"
            )
        if self.kernels not in ("auto", "c", "numpy"):
            raise ConfigError(
                f"MechanicsConfig.kernels must be 'auto', 'c' or 'numpy', got {self.kernels!r}"
            )
        if self.hypothesis not in ("plane_stress", "plane_strain"):
            raise ConfigError(
                "MechanicsConfig.hypothesis must be 'plane_stress' or 'plane_strain', "
                f"got {self.hypothesis!r}"
            )
        if not (math.isfinite(self.thickness) and self.thickness > 0.0):
            raise ConfigError(
                f"MechanicsConfig.thickness must be finite and > 0 mm, got {self.thickness!r}"
            )
        for name, mat in self.materials.items():
            if not isinstance(mat, NeoHookeanBone | SaintVenantKirchhoff):
                raise MaterialError(
                    f"material for region {name!r} must be NeoHookeanBone or "
                    f"SaintVenantKirchhoff, got {type(mat).__name__}"
                )
            if name in BONE_REGIONS and not isinstance(mat, NeoHookeanBone):
                # the density weighting and the biology need the bone law: refused here,
                # when the configuration is read, not when a solver is set up mid-run
                raise MaterialError(
                    f"bone region {name!r} needs a NeoHookeanBone material (lam, mu, n, "
                    f"rho_ref), got {type(mat).__name__}"
                )
        for name, comp in self.supports.items():
            if comp not in _SUPPORT_COMPONENTS:
                raise ConfigError(
                    f"MechanicsConfig.supports[{name!r}] must be one of "
                    f"{sorted(_SUPPORT_COMPONENTS)}, got {comp!r}"
                )
        if not self.supports:
            raise ConfigError("MechanicsConfig.supports is empty: the problem needs supports")
        lo, hi = INTORDER_RANGE
        if not lo <= self.intorder <= hi:
            raise ConfigError(
                f"MechanicsConfig.intorder must be in [{lo}, {hi}] (the quadrature orders "
                f"on triangles that scikit-fem has), got {self.intorder!r}"
            )

    @staticmethod
    def support_components(spec: str) -> tuple[int, ...]:
        """Displacement components (0 = x, 1 = y) fixed by a support spec."""
        return _SUPPORT_COMPONENTS[spec]
