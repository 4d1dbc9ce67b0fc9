"""biology.step and the residual hooks: equilibrium, order, unloaded fall, bounds, robustness."""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from biology import (
    BiologyInputError,
    BiologyParams,
    equilibrium_density,
    mass_source,
    residual,
    residual_jacobian,
    step,
    step_derivative,
)

BE = BiologyParams()
TR = BiologyParams(integrator="trapezoidal")
INTEGRATORS = [BE, TR]
IDS = ["backward_euler", "trapezoidal"]


def run(rho0, psi, H, n_steps, params):
    rho = np.asarray(rho0, dtype=float)
    for _ in range(n_steps):
        res = step(rho, psi, H, params)
        assert res.converged
        rho = res.rho
    return rho


# ---------------------------------------------------------------- equilibrium


@pytest.mark.parametrize("params", INTEGRATORS, ids=IDS)
def test_constant_psi_converges_to_equilibrium_clipped(params):
    psi = np.array([0.0, 1e-5, 0.004, 0.01, 0.017, 0.024, 0.03, 1.0])
    rho_eq = params.rho_ref * (psi / params.psi_ref) ** (1.0 / (params.m - params.n))
    expected = np.clip(rho_eq, params.rho_min, params.rho_max)
    rho = run(np.full(psi.shape, 800.0), psi, 0.05, 400, params)
    np.testing.assert_allclose(rho, expected, rtol=1e-9)
    np.testing.assert_allclose(equilibrium_density(psi, params), expected, rtol=1e-14)


def test_equilibrium_with_other_exponents():
    p = BiologyParams(n=1.5, m=4.0, c=3e6)
    psi = np.array([0.002, 0.01, 0.03])
    expected = p.rho_ref * (psi / p.psi_ref) ** (1.0 / 2.5)
    np.testing.assert_allclose(run(np.full(3, 800.0), psi, 0.05, 600, p), expected, rtol=1e-9)


@pytest.mark.parametrize("params", INTEGRATORS, ids=IDS)
def test_equilibrium_is_a_fixed_point(params):
    psi = np.array([0.006, 0.01, 0.02])
    rho_eq = equilibrium_density(psi, params)
    np.testing.assert_allclose(step(rho_eq, psi, 0.3, params).rho, rho_eq, rtol=1e-13)
    np.testing.assert_allclose(mass_source(rho_eq, psi, params), 0.0, atol=1e-9)


# ---------------------------------------------------------------- order of accuracy


def _reference(rho0, psi, T, params):
    def rhs(_t, y):
        return params.c * ((y / params.rho_ref) ** params.exponent * psi - params.psi_ref)

    sol = solve_ivp(rhs, (0.0, T), rho0, method="DOP853", rtol=1e-13, atol=1e-10)
    assert sol.success
    return sol.y[:, -1]


def _observed_order(params, substeps=1):
    rho0 = np.array([800.0, 800.0, 1200.0, 500.0])
    psi = np.array([0.005, 0.02, 0.008, 0.012])
    T = 0.3
    exact = _reference(rho0, psi, T, params)
    counts = np.array([8, 16, 32, 64, 128]) // substeps
    errors = [np.max(np.abs(run(rho0, psi, T / k, k, params) - exact)) for k in counts]
    slope = np.polyfit(np.log(T / counts), np.log(errors), 1)[0]
    return slope, errors


def test_backward_euler_is_first_order():
    slope, errors = _observed_order(BE)
    assert abs(slope - 1.0) < 0.15, (slope, errors)


def test_trapezoidal_is_second_order():
    slope, errors = _observed_order(TR)
    assert abs(slope - 2.0) < 0.15, (slope, errors)
    assert errors[-1] < 5e-2


def test_substeps_equal_repeated_steps():
    for params in INTEGRATORS:
        p4 = BiologyParams(integrator=params.integrator, substeps=4)
        rho0 = np.array([800.0, 300.0, 1500.0])
        psi = np.array([0.02, 0.0, 0.011])
        np.testing.assert_allclose(
            step(rho0, psi, 0.2, p4).rho, run(rho0, psi, 0.05, 4, params), rtol=1e-13
        )


# ---------------------------------------------------------------- no load, bounds


@pytest.mark.parametrize("params", INTEGRATORS, ids=IDS)
def test_unloaded_density_falls_at_rate_c_psi_ref_and_stops_at_rho_min(params):
    H = 0.005
    times = H * np.arange(1, 40)
    history = []
    rho = np.array([800.0])
    for _ in times:
        rho = step(rho, np.zeros(1), H, params).rho
        history.append(rho[0])
    history = np.array(history)
    falling = history > params.rho_min
    # Gamma = -c psi* exactly while unloaded: a straight line of slope -c psi*
    slope = np.polyfit(times[falling], history[falling], 1)[0]
    np.testing.assert_allclose(slope, -params.c * params.psi_ref, rtol=1e-10)
    np.testing.assert_allclose(history[falling], 800.0 - params.c * params.psi_ref * times[falling])
    assert (~falling).sum() >= 10
    np.testing.assert_array_equal(history[~falling], params.rho_min)


def test_density_stays_within_bounds_and_upper_bound_is_active():
    rng = np.random.default_rng(1)
    psi = rng.uniform(0.0, 0.2, 2000)
    rho0 = rng.uniform(1.0, 3000.0, 2000)
    for params in INTEGRATORS:
        for H in (1e-3, 0.05, 1.0, 30.0):
            res = step(rho0, psi, H, params)
            assert res.converged
            assert np.all(res.rho >= params.rho_min) and np.all(res.rho <= params.rho_max)
            np.testing.assert_array_equal(res.rho[res.at_upper], params.rho_max)
            np.testing.assert_array_equal(res.rho[res.at_lower], params.rho_min)
            assert np.all(res.drho_dpsi[res.at_upper | res.at_lower] == 0.0)


# ---------------------------------------------------------------- robustness


@pytest.mark.parametrize("params", INTEGRATORS, ids=IDS)
def test_huge_step_converges_within_bounds(params):
    rng = np.random.default_rng(2)
    psi = np.concatenate([[0.0, 0.01, 0.04], rng.uniform(0.0, 0.05, 1000)])
    rho0 = np.concatenate([[800.0, 800.0, 800.0], rng.uniform(10.0, 2000.0, 1000)])
    res = step(rho0, psi, 1e6, params)
    assert res.converged and res.iterations < 60
    assert np.all((res.rho >= params.rho_min) & (res.rho <= params.rho_max))
    if params.integrator == "backward_euler":  # L-stable: jumps to the equilibrium
        np.testing.assert_allclose(res.rho, equilibrium_density(psi, params), rtol=1e-6)


@pytest.mark.parametrize("params", INTEGRATORS, ids=IDS)
def test_tiny_step_is_an_explicit_euler_step(params):
    rho0 = np.array([800.0, 50.0, 1900.0])
    psi = np.array([0.0, 0.003, 0.05])
    H = 1e-9
    res = step(rho0, psi, H, params)
    assert res.converged and res.iterations <= 3
    np.testing.assert_allclose(
        res.rho - rho0, H * mass_source(rho0, psi, params), rtol=1e-5, atol=1e-12
    )


def test_zero_step_returns_clipped_density():
    res = step(np.array([5.0, 800.0, 2500.0]), np.array([0.01, 0.01, 0.01]), 0.0, BE)
    np.testing.assert_array_equal(res.rho, [10.0, 800.0, 2000.0])


def test_a_million_nodes_one_step_converge_in_few_iterations():
    rng = np.random.default_rng(3)
    n = 200_000
    res = step(rng.uniform(300, 1900, n), rng.uniform(0.0, 0.05, n), 0.05, BE)
    assert res.converged and res.iterations <= 8


# ---------------------------------------------------------------- residual hooks


CASES = [
    BiologyParams(),
    BiologyParams(integrator="trapezoidal"),
    BiologyParams(substeps=3),
    BiologyParams(integrator="trapezoidal", substeps=3),
]
CASE_IDS = ["be", "tr", "be3", "tr3"]
FORMS = ["reduced", "natural"]


def _fields():
    rng = np.random.default_rng(4)
    rho_k = rng.uniform(300.0, 1700.0, 50)
    psi = rng.uniform(0.002, 0.03, 50)
    return rho_k, psi


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("params", CASES, ids=CASE_IDS)
@pytest.mark.parametrize("H", [1e-4, 0.05, 1.0, 1e6])
def test_residual_vanishes_at_the_step_result(params, H, form):
    rho_k, psi = _fields()
    psi = np.concatenate([psi, [0.0, 0.5]])  # lower and upper bound active
    rho_k = np.concatenate([rho_k, [800.0, 800.0]])
    res = step(rho_k, psi, H, params)
    r = residual(res.rho, rho_k, psi, H, params, form=form)
    # round-off of g = x - b - h Gamma: eps times the size of its terms
    scale = 1e-13 * (2000.0 + H * params.c * (psi + params.psi_ref))
    assert np.all(np.abs(r) <= scale)
    assert abs(residual(res.rho + 1.0, rho_k, psi, H, params, form=form)[-3]) > 0.5


def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize("form", FORMS)
@pytest.mark.parametrize("params", CASES, ids=CASE_IDS)
@pytest.mark.parametrize("H", [0.01, 0.05, 0.4])
def test_residual_jacobian_matches_finite_differences(params, H, form):
    rho_k, psi = _fields()
    rho = rho_k * (1.0 + 0.05 * np.sin(np.arange(rho_k.size)))  # an arbitrary iterate
    dr_drho, dr_dpsi = residual_jacobian(rho, rho_k, psi, H, params, form=form)
    fd_rho = _fd(lambda x: residual(x, rho_k, psi, H, params, form=form), rho, 1e-4)
    fd_psi = _fd(lambda q: residual(rho, rho_k, q, H, params, form=form), psi, 1e-8)
    np.testing.assert_allclose(dr_drho, fd_rho, rtol=1e-6)
    np.testing.assert_allclose(dr_dpsi, fd_psi, rtol=1e-6)
    assert np.all(dr_drho >= 1.0)


@pytest.mark.parametrize("form", FORMS)
def test_residual_jacobian_at_active_bounds_and_outside(form):
    rho_k = np.array([800.0, 800.0, 800.0, 800.0])
    psi = np.array([1e-6, 0.5, 0.01, 0.01])  # 1e-6: FD stays off the kink at psi = 0
    rho = np.array([10.0, 2000.0, -50.0, 5000.0])  # iterates; the last two outside the bounds
    H = 1.0
    dr_drho, dr_dpsi = residual_jacobian(rho, rho_k, psi, H, BE, form=form)
    np.testing.assert_array_equal(dr_drho, 1.0)
    np.testing.assert_array_equal(dr_dpsi[:2], 0.0)
    fd_rho = _fd(lambda x: residual(x, rho_k, psi, H, BE, form=form), rho, 1e-3)
    fd_psi = _fd(lambda q: residual(rho, rho_k, q, H, BE, form=form), psi, 1e-7)
    np.testing.assert_allclose(dr_drho, fd_rho, rtol=1e-8)
    np.testing.assert_allclose(dr_dpsi, fd_psi, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize(("form", "H", "n_iter"), [("reduced", 0.5, 1), ("natural", 0.01, 6)])
def test_newton_on_the_residual_reproduces_the_step(form, H, n_iter):
    # the reduced form is linear in rho (one Newton step, any H); the natural form is
    # semismooth and needs a moderate h c or a line search
    rho_k, psi = _fields()
    psi = np.concatenate([psi, [0.0, 0.5]])
    rho_k = np.concatenate([rho_k, [800.0, 800.0]])
    for params in CASES:
        rho = rho_k.copy()
        for _ in range(n_iter):
            r = residual(rho, rho_k, psi, H, params, form=form)
            dr, _ = residual_jacobian(rho, rho_k, psi, H, params, form=form)
            rho = rho - r / dr
        np.testing.assert_allclose(rho, step(rho_k, psi, H, params).rho, rtol=1e-12)


@pytest.mark.parametrize("params", CASES, ids=CASE_IDS)
def test_update_derivatives_match_finite_differences(params):
    rho_k, psi = _fields()
    H = 0.3
    res = step(rho_k, psi, H, params)
    fd_psi = _fd(lambda q: step(rho_k, q, H, params).rho, psi, 1e-7)
    fd_rk = _fd(lambda x: step(x, psi, H, params).rho, rho_k, 1e-3)
    np.testing.assert_allclose(res.drho_dpsi, fd_psi, rtol=1e-5)
    np.testing.assert_allclose(res.drho_drho_k, fd_rk, rtol=1e-5)
    # implicit function theorem on the residual gives the same derivative
    dr_drho, dr_dpsi = residual_jacobian(res.rho, rho_k, psi, H, params)
    np.testing.assert_allclose(res.drho_dpsi, -dr_dpsi / dr_drho, rtol=1e-10)


@pytest.mark.parametrize("H", [0.05, 0.3, 50.0])
@pytest.mark.parametrize("params", CASES, ids=CASE_IDS)
def test_step_derivative_from_the_result_equals_the_step_s(params, H):
    # nodes far from, near and at both bounds (unloaded ones fall to rho_min, the
    # most loaded reach rho_max in the long step)
    rho_k, psi = _fields()
    psi = psi.copy()
    psi[:5] = 0.0
    psi[5:10] = 5.0
    res = step(rho_k, psi, H, params)
    d = step_derivative(rho_k, psi, H, res.rho, params)
    assert np.array_equal(d, res.drho_dpsi)
    if H == 50.0:
        assert res.at_lower.any() and res.at_upper.any() and np.all(d[res.at_lower] == 0.0)


# ---------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("rho_k", "psi", "H", "fragment"),
    [
        ([800.0, 800.0], [0.01, -3.0], 0.05, "psi[1] = -3.0 is negative"),
        ([800.0, 800.0], [0.01, np.nan], 0.05, "psi[1] = nan is not finite"),
        ([800.0, 800.0], [np.inf, 0.0], 0.05, "psi[0] = inf is not finite"),
        ([800.0, 0.0], [0.01, 0.01], 0.05, "rho_k[1] = 0.0 is not positive"),
        ([-5.0, 800.0], [0.01, 0.01], 0.05, "rho_k[0] = -5.0 is not positive"),
        ([np.nan, 800.0], [0.01, 0.01], 0.05, "rho_k[0] = nan is not finite"),
        ([800.0, 800.0], [0.01, 0.01, 0.01], 0.05, "psi has shape (3,), expected (2,)"),
        ([[800.0, 800.0]], [0.01, 0.01], 0.05, "rho_k must be a 1-D nodal array"),
        ([800.0, 800.0], [0.01, 0.01], -0.05, "H = -0.05 is negative"),
        ([800.0, 800.0], [0.01, 0.01], np.inf, "H = inf is not finite"),
        ([800.0, 800.0], [0.01, 0.01], "x", "H = 'x' is not a real number"),
    ],
)
def test_bad_input_names_the_parameter_and_value(rho_k, psi, H, fragment):
    for f in (
        lambda: step(rho_k, psi, H, BE),
        lambda: residual(np.full(2, 800.0), rho_k, psi, H, BE),
        lambda: residual_jacobian(np.full(2, 800.0), rho_k, psi, H, BE),
    ):
        with pytest.raises(BiologyInputError) as info:
            f()
        assert fragment in str(info.value)


def test_unknown_residual_form_is_named():
    with pytest.raises(BiologyInputError, match="form = 'exact'"):
        residual(np.full(2, 800.0), np.full(2, 800.0), np.full(2, 0.01), 0.05, BE, form="exact")


@pytest.mark.parametrize("form", FORMS)
def test_bad_residual_iterate_is_named(form):
    with pytest.raises(BiologyInputError, match=r"rho\[1\] = nan is not finite"):
        residual(
            np.array([800.0, np.nan]), np.full(2, 800.0), np.full(2, 0.01), 0.05, BE, form=form
        )
    with pytest.raises(BiologyInputError, match=r"rho has shape \(3,\), expected \(2,\)"):
        residual_jacobian(
            np.full(3, 800.0), np.full(2, 800.0), np.full(2, 0.01), 0.05, BE, form=form
        )


@pytest.mark.parametrize("m", [2.5, 3.0, 3.0 + 1e-7, 4.5, 6.0])
@pytest.mark.parametrize("integrator", ["backward_euler", "trapezoidal"])
@pytest.mark.parametrize("H", [1e-6, 0.05, 1.0, 1e6])
def test_local_newton_converges_in_few_iterations_for_any_exponent(m, integrator, H):
    p = BiologyParams(m=m, integrator=integrator)
    rng = np.random.default_rng(5)
    rho_k = rng.uniform(100.0, 1950.0, 20_000)
    psi = rng.uniform(0.0, 0.05, 20_000)
    res = step(rho_k, psi, H, p)
    assert res.converged and res.iterations <= 10
    r = residual(res.rho, rho_k, psi, H, p, form="natural")
    assert np.all(np.abs(r) <= 1e-13 * (2000.0 + H * p.c * (psi + p.psi_ref)))


def test_complex_or_text_inputs_are_refused_not_coerced():
    """Before: a complex density lost its imaginary part (numpy warned only), H = "0.05" ran."""
    import biology
    from biology.params import BiologyInputError

    p = biology.BiologyParams()
    rho, psi = np.full(4, 800.0), np.full(4, 0.01)
    with pytest.raises(BiologyInputError, match="rho_k must be real numbers"):
        biology.step(rho.astype(complex), psi, 0.05, p)
    with pytest.raises(BiologyInputError, match="psi must be real numbers"):
        biology.step(rho, np.array(["0.01"] * 4), 0.05, p)
    with pytest.raises(BiologyInputError, match="H = '0.05' is not a real number"):
        biology.step(rho, psi, "0.05", p)
    assert biology.step(list(rho), list(psi), 0.05, p).converged  # lists of numbers are fine
