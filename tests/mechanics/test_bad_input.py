"""Bad input raises errors that name the problem."""

import numpy as np
import pytest
import skfem
from mech_helpers import mixed_mesh

from mechanics import shapes
from mechanics.config import (
    MechanicsConfig,
    NeoHookeanBone,
    NewtonConfig,
    SaintVenantKirchhoff,
)
from mechanics.errors import (
    BoundaryError,
    ConfigError,
    DensityError,
    MaterialError,
    MechanicsError,
    MeshError,
)
from mechanics.mesh import TaggedMesh
from mechanics.solver import MechanicsSolver


@pytest.fixture(scope="module")
def solver():
    return MechanicsSolver(mixed_mesh(), MechanicsConfig(thickness=1.0))


@pytest.mark.parametrize(
    ("value", "match"),
    [(-1.0, "must be > 0"), (0.0, "must be > 0"), (np.nan, "non-finite"), (np.inf, "non-finite")],
)
def test_bad_density_values(solver, value, match):
    rho = np.full(solver.n_coupling, 800.0)
    rho[3] = value
    with pytest.raises(DensityError, match=match):
        solver.solve(rho, 10.0)


def test_density_wrong_length(solver):
    with pytest.raises(DensityError, match=rf"shape \({solver.n_coupling},\)"):
        solver.solve(np.full(solver.n_coupling + 1, 800.0), 10.0)


def test_errors_are_value_errors():
    assert issubclass(DensityError, ValueError) and issubclass(MeshError, MechanicsError)


def test_region_without_material():
    with pytest.raises(MaterialError, match=r"\['stem'\] have no material"):
        MechanicsSolver(
            mixed_mesh(),
            MechanicsConfig(
                materials={
                    "cortical": NeoHookeanBone(lam=1, mu=1),
                    "spongy": NeoHookeanBone(lam=1, mu=1),
                }
            ),
        )


def test_unknown_material_type():
    with pytest.raises(MaterialError, match="must be NeoHookeanBone or SaintVenantKirchhoff"):
        MechanicsConfig(materials={"bone": "steel"})


def test_bone_region_needs_neo_hookean():
    tm = shapes.rectangle(region="bone")
    with pytest.raises(MaterialError, match="bone region 'bone' needs a NeoHookeanBone"):
        MechanicsSolver(tm, MechanicsConfig(materials={"bone": SaintVenantKirchhoff(E=1, nu=0.3)}))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"lam": 1.0, "mu": -1.0}, "NeoHookeanBone.mu"),
        ({"lam": np.nan, "mu": 1.0}, "NeoHookeanBone.lam"),
        ({"lam": 1.0, "mu": 1.0, "rho_ref": 0.0}, "NeoHookeanBone.rho_ref"),
    ],
)
def test_bad_material_parameters(kwargs, match):
    with pytest.raises(MaterialError, match=match):
        NeoHookeanBone(**kwargs)


def test_bad_svk_poisson_ratio():
    with pytest.raises(MaterialError, match="nu must be in"):
        SaintVenantKirchhoff(E=1.0, nu=0.5)


def test_bad_config_values():
    with pytest.raises(ConfigError, match="thickness"):
        MechanicsConfig(thickness=0.0)
    with pytest.raises(ConfigError, match="hypothesis"):
        MechanicsConfig(hypothesis="axisymmetric")
    with pytest.raises(ConfigError, match="supports"):
        MechanicsConfig(supports={"fixed": "z"})
    with pytest.raises(ConfigError, match="max_iter"):
        NewtonConfig(max_iter=0)


def test_missing_support_boundary():
    tm = shapes.rectangle(fixed=None)
    with pytest.raises(BoundaryError, match="support boundary 'fixed' is missing"):
        MechanicsSolver(tm, MechanicsConfig())


def test_empty_support_boundary():
    tm = shapes.rectangle()
    tm = TaggedMesh(
        mesh=tm.mesh,
        regions=tm.regions,
        boundaries={**tm.boundaries, "fixed": np.array([], dtype=np.int64)},
    )
    with pytest.raises(BoundaryError, match="support boundary 'fixed' is empty"):
        MechanicsSolver(tm, MechanicsConfig())


def test_load_on_missing_or_empty_boundary():
    tm = shapes.rectangle(load=None)
    s = MechanicsSolver(tm, MechanicsConfig())
    with pytest.raises(BoundaryError, match="load boundary 'load' is missing"):
        s.solve(None, 100.0)
    assert s.solve(None, 0.0).newton.converged  # no load needs no load boundary
    tm = shapes.rectangle()
    tm = TaggedMesh(
        mesh=tm.mesh,
        regions=tm.regions,
        boundaries={**tm.boundaries, "load": np.array([], dtype=np.int64)},
    )
    s = MechanicsSolver(tm, MechanicsConfig())
    with pytest.raises(BoundaryError, match="load boundary 'load' is empty"):
        s.solve(None, 100.0)


def test_element_without_region():
    tm = shapes.rectangle()
    regions = {"bone": tm.regions["bone"][1:]}
    with pytest.raises(MeshError, match="belong to no region"):
        MechanicsSolver(
            TaggedMesh(mesh=tm.mesh, regions=regions, boundaries=tm.boundaries), MechanicsConfig()
        )


def test_degenerate_element():
    tm = shapes.rectangle(1.0, 1.0, 2, 2)
    p = tm.mesh.p.copy()
    centre = np.flatnonzero(np.all(np.isclose(p, 0.5), axis=0))[0]
    p[:, centre] = [1.0, 0.5]  # the centre collapses onto the right side midpoint
    bad = TaggedMesh(mesh=skfem.MeshTri(p, tm.mesh.t), regions=tm.regions, boundaries=tm.boundaries)
    with pytest.raises(MeshError, match="degenerate"):
        MechanicsSolver(bad, MechanicsConfig())


def test_inverted_element():
    tm = shapes.rectangle(1.0, 1.0, 2, 2)
    p = tm.mesh.p.copy()
    centre = np.flatnonzero(np.all(np.isclose(p, 0.5), axis=0))[0]
    p[:, centre] = [1.3, 0.4]  # pushed outside: elements fold over
    bad = TaggedMesh(mesh=skfem.MeshTri(p, tm.mesh.t), regions=tm.regions, boundaries=tm.boundaries)
    with pytest.raises(MeshError, match="inverted"):
        MechanicsSolver(bad, MechanicsConfig())


def test_missing_required_tag_in_validate():
    tm = shapes.rectangle()
    with pytest.raises(MeshError, match=r"missing zone tag\(s\) \['zone1'\]"):
        tm.validate(required_zones=("zone1",))


def test_bad_displacement_shape(solver):
    with pytest.raises(ValueError, match="u must have shape"):
        solver.psi_nodal(np.zeros(3))


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: NewtonConfig(max_iter=2.5), "NewtonConfig.max_iter must be a whole number, got 2.5"),  # noqa: E501
        (lambda: NewtonConfig(forcing=None), "NewtonConfig.forcing must be a number, got None"),
        (lambda: MechanicsConfig(thickness="15"), "MechanicsConfig.thickness must be a number"),
        (lambda: MechanicsConfig(intorder=2.5), "MechanicsConfig.intorder must be a whole number"),
        (lambda: MechanicsConfig(intorder=100), r"intorder must be in \[2, 19\]"),
        (lambda: MechanicsConfig(supports=["fixed"]), "supports must be a table"),
        (lambda: MechanicsConfig(newton={"rtol": 1e-8}), "newton must be a NewtonConfig"),
        (lambda: NeoHookeanBone(lam="1", mu=1.0), "NeoHookeanBone.lam must be a number"),
        (lambda: NeoHookeanBone(lam=1.0, mu=True), "NeoHookeanBone.mu must be a number, got True"),
        (lambda: SaintVenantKirchhoff(E=1.0, nu="0.3"), "SaintVenantKirchhoff.nu must be a number"),
    ],
)
def test_a_value_of_the_wrong_type_is_refused_naming_the_field(make, match):
    """Before: a TypeError or AttributeError from inside the class or from the solver."""
    with pytest.raises(ValueError, match=match):
        make()


def test_the_solver_names_a_wrong_mesh_config_or_load():
    """Before: 'bool' object is not callable, AttributeError, numpy's ambiguous truth value."""
    from mechanics.errors import MeshError

    tm = shapes.rectangle(4.0, 1.0, 4, 2)
    with pytest.raises(MeshError, match="needs a mechanics.mesh.TaggedMesh"):
        MechanicsSolver(tm.mesh, MechanicsConfig())
    with pytest.raises(ConfigError, match="needs a mechanics.config.MechanicsConfig"):
        MechanicsSolver(tm, {"thickness": 15.0})
    s = MechanicsSolver(tm, MechanicsConfig())
    for load, angle, word in ((np.array([200.0, 3.0]), -90.0, "load"), ("200", -90.0, "load"),
                              (100.0, None, "angle_deg")):  # fmt: skip
        with pytest.raises(ConfigError, match=f"{word} must be one number"):
            s.solve(None, load, angle)
    assert s.solve(None, np.float64(100.0)).newton.converged  # numpy scalars are numbers


def test_supports_that_leave_a_rigid_motion_free_are_named():
    """Before: 'failed after 8 step halvings ... inadmissible state: J <= 0'."""
    tm = shapes.rectangle(4.0, 1.0, 4, 2)
    with pytest.raises(BoundaryError, match="leave translation in y free"):
        MechanicsSolver(tm, MechanicsConfig(supports={"fixed": "x"}))
    with pytest.raises(BoundaryError, match="leave translation in x free"):
        MechanicsSolver(tm, MechanicsConfig(supports={"fixed": "y"}))
    # rollers on two sides hold every rigid motion: accepted
    MechanicsSolver(tm, MechanicsConfig(supports={"left": "x", "bottom": "y"}))
    # a load where every dof is held moved nothing and "converged" at u = 0
    with pytest.raises(BoundaryError, match="load boundary 'fixed' is held in both directions"):
        MechanicsSolver(tm, MechanicsConfig(load_boundary="fixed"))
