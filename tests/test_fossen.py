"""The 3-DOF maneuvering model, its presets and the dynamic plant, against independent references.

References used here, none of them the module's code:
- the continuous ODE written again in plain numpy in the matrix form ``M nu' = tau - C(nu) nu
  - D(nu) nu`` (:func:`ode`), integrated with scipy's ``solve_ivp`` (RK45, rtol 1e-11);
- for the REMUS 100, Prestero's (2001) own equations in his combined-coefficient form
  (:func:`prestero_ode`), which checks how the preset splits his u-v and u-r terms between
  C_A and the lift matrix;
- central finite differences of the discrete step (``check_jacobians``);
- published figures: the Otter's top speed of 6 knots (Fossen, PythonVehicleSimulator
  ``otter.py``, ``Umax = 6 * 0.5144``), the REMUS's 1.5 m/s at 1500 rpm with 3.86 N thrust
  (Prestero 2001); steady turns against the steady-state equations solved with scipy.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import fsolve

import rti_mpc
from rti_mpc.errors import ScenarioError
from rti_mpc.models import PRESETS, FossenParameters, check_jacobians, fossen3dof_model, preset
from rti_mpc.models.fossen import fossen_parameters
from rti_mpc.plant import DynamicPlant
from rti_mpc.scenario import scenario_from_dict, scenario_listing

KNOT = 1852.0 / 3600.0
# Per preset, the states drawn: speed scale [m/s], largest sway as a fraction of it, largest
# yaw rate [rad/s], and the longest sample [s] at which RK4 is stable over those states. The
# quadratic damping makes the fast modes stiff at high rates: the Otter's yaw eigenvalue is
# -(1 + 23 |r|) 1/s (RK4 is stable for |lambda| dt < 2.78: dt < 0.27 s at r = 0.4 rad/s), the
# REMUS's sway -(0.4 u + 40 |v|) 1/s. Beyond that the step is meaningless, and so are its
# Jacobians.
SCALES = {"otter": (3.0, 0.3, 0.4, 0.2), "otter_xn": (3.0, 0.3, 0.4, 0.2),
          "remus100": (1.5, 0.1, 0.25, 0.3), "supply": (6.0, 0.3, 0.03, 0.5)}


# --------------------------------------------------------------------------- independent ODE
def coriolis(M: np.ndarray, nu: np.ndarray, yaw_row: bool = True) -> np.ndarray:
    """Fossen's 3-DOF C(nu) for a mass matrix M (symmetrised), as a matrix."""
    Ms = 0.5 * (M + M.T)
    a = Ms[1, 1] * nu[1] + Ms[1, 2] * nu[2]
    b = Ms[0, 0] * nu[0]
    C = np.array([[0.0, 0.0, -a], [0.0, 0.0, b], [a, -b, 0.0]])
    if not yaw_row:
        C[2] = 0.0
    return C


def ode(params: FossenParameters, x: np.ndarray, f: np.ndarray, lags=None,
        current=(0.0, 0.0)) -> np.ndarray:
    """x' of the model in matrix form (plain numpy; the current as Fossen's nu_r)."""
    psi, nu = x[2], x[3:6]
    c, s = math.cos(psi), math.sin(psi)
    nu_c = np.array([c * current[0] + s * current[1], -s * current[0] + c * current[1], 0.0])
    nur = nu - nu_c
    fe = np.asarray(f, float) if lags is None else x[6:]
    C = coriolis(params.mass_rigid, nur) + coriolis(
        params.mass_added, nur, params.added_mass_yaw_coriolis)
    damping = params.damping_linear @ nur + params.damping_quadratic @ (np.abs(nur) * nur)
    tau = params.actuation @ fe + nur[0] ** 2 * (params.actuation_uu @ fe)
    nudot = np.linalg.solve(params.mass_rigid + params.mass_added,
                            tau + nur[0] * (params.lift @ nur) - C @ nur - damping)
    etadot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ nu
    if lags is None:
        return np.concatenate([etadot, nudot])
    return np.concatenate([etadot, nudot, (np.asarray(f) - x[6:]) / np.asarray(lags)])


def prestero_ode(x: np.ndarray, f: np.ndarray) -> np.ndarray:
    """REMUS 100 horizontal plane in Prestero's (2001) form, with his combined coefficients.

    Rigid body m(u' - v r) = X, m(v' + u r) = Y, I_z r' = N (origin at the CB, x_g = 0);
    X = X_u|u| u|u| + X_vr v r + X_rr r^2 + X_prop, Y = Y_v|v| v|v| + Y_r|r| r|r| + Y_uv u v
    + Y_ur u r + Y_uudr u^2 d_r + Y_vdot v' + Y_rdot r', N likewise.
    """
    m, iz = 30.48, 3.45
    xud, yvd, yrd, nvd, nrd = -0.93, -35.5, 1.93, 1.93, -4.88
    u, v, r = x[3:6]
    thrust, rudder = f
    X = -1.62 * u * abs(u) + 35.5 * v * r - 1.93 * r * r + thrust + m * v * r
    Y = (-1310.0 * v * abs(v) + 0.632 * r * abs(r) - 28.6 * u * v + 5.22 * u * r
         + 9.64 * u * u * rudder - m * u * r)
    N = -3.18 * v * abs(v) - 94.0 * r * abs(r) - 24.0 * u * v - 2.0 * u * r - 6.15 * u * u * rudder
    M = np.array([[m - xud, 0, 0], [0, m - yvd, -yrd], [0, -nvd, iz - nrd]])
    nudot = np.linalg.solve(M, [X, Y, N])
    c, s = math.cos(x[2]), math.sin(x[2])
    return np.array([c * u - s * v, s * u + c * v, r, *nudot])


def reference_step(rhs, x, dt):
    """solve_ivp over one sample at high accuracy."""
    sol = solve_ivp(lambda t, y: rhs(y), (0.0, dt), x, rtol=1e-11, atol=1e-12, method="RK45")
    return sol.y[:, -1]


def draw_state(data, name: str) -> np.ndarray:
    speed, sway, rate, _ = SCALES[name]
    pos = data.draw(st.lists(st.floats(-50, 50), min_size=2, max_size=2))
    psi = data.draw(st.floats(-math.pi, math.pi))
    u = data.draw(st.floats(-0.3 * speed, 1.1 * speed))
    v = data.draw(st.floats(-sway * speed, sway * speed))
    r = data.draw(st.floats(-rate, rate))
    return np.array([*pos, psi, u, v, r])


def draw_input(data, model) -> np.ndarray:
    return np.array([data.draw(st.floats(lo, hi)) for lo, hi in zip(model.lower, model.upper)])


@pytest.fixture(scope="module")
def lagged_otter():
    """The Otter with 1 s propeller lags (Fossen's T_n) as extra states: a closure-built model."""
    return fossen3dof_model(fossen_parameters("otter")[0], lags=(1.0, 1.0))


@pytest.fixture(scope="module")
def user_model():
    """A user's fully actuated craft with an off-diagonal mass (m x_g, Y_rdot != N_vdot)."""
    params = FossenParameters(
        name="user", mass_rigid=[[20.0, 0, 0], [0, 20.0, 2.0], [0, 2.0, 5.0]],
        mass_added=[[2.0, 0, 0], [0, 10.0, 0.5], [0, 0.3, 2.0]],
        damping_linear=[[5.0, 0, 0], [0, 8.0, 0.4], [0, 0.2, 3.0]],
        damping_quadratic=[[2.0, 0, 0], [0, 20.0, 0.1], [0, 0.2, 4.0]],
        lift=[[0, 0, 0], [0, -3.0, 1.0], [0, -2.0, -0.5]],
        actuation=[[1.0, 0, 0], [0, 1.0, 0], [0, 0.2, 1.0]], actuation_uu=np.zeros((3, 3)),
        input_names=("X", "Y", "N"), input_units=("N", "N", "N m"),
        input_lower=(-30, -10, -5), input_upper=(50, 10, 5))
    return fossen3dof_model(params)


# --------------------------------------------------------------------------- Jacobians
# The quadratic damping |v| v has a second derivative that jumps at 0, where a central
# difference of step h errs by about D_q h / M (up to 3e-6 at h = 1e-6 for the Otter's
# yaw); h = 1e-7 keeps that below 1e-6 and the rounding error (1e-16 |x| / h) far below.
FD_STEP = 1e-7
@pytest.mark.parametrize("name", PRESETS)
@settings(max_examples=30, deadline=None)
@given(data=st.data(), fraction=st.floats(0.0, 1.0))
def test_preset_jacobians_match_finite_differences(name, data, fraction):
    model = preset(name)
    dt = 0.05 + fraction * (SCALES[name][3] - 0.05)
    x, u = draw_state(data, name), draw_input(data, model)
    assert check_jacobians(model, x, u, dt, step=FD_STEP) <= 1e-6


@settings(max_examples=30, deadline=None)
@given(data=st.data(), dt=st.floats(0.05, 0.2))
def test_lagged_and_user_model_jacobians(lagged_otter, user_model, data, dt):
    x = draw_state(data, "otter")
    actual = draw_input(data, lagged_otter)
    command = draw_input(data, lagged_otter)
    assert check_jacobians(lagged_otter, np.r_[x, actual], command, dt, step=FD_STEP) <= 1e-6
    assert check_jacobians(user_model, x, draw_input(data, user_model), dt,
                           step=FD_STEP) <= 1e-6


# --------------------------------------------------------------------------- discrete step
def rk4(rhs, x, dt):
    """The classical RK4 step, written again."""
    k1 = rhs(x)
    k2 = rhs(x + 0.5 * dt * k1)
    k3 = rhs(x + 0.5 * dt * k2)
    k4 = rhs(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


@pytest.mark.parametrize("name", PRESETS)
@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_step_is_rk4_of_the_ode(name, data):
    """The model's step is RK4 of the independent ODE at the preset's longest sample (1e-10)."""
    model = preset(name)
    params = fossen_parameters(name)[0]
    x, u = draw_state(data, name), draw_input(data, model)
    dt = SCALES[name][3]
    expected = rk4(lambda y: ode(params, y, u), x, dt)
    assert np.allclose(model.step(x, u, dt), expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("name", PRESETS)
@settings(max_examples=10, deadline=None)
@given(data=st.data())
def test_step_matches_solve_ivp(name, data):
    """One 0.05 s sample against solve_ivp of the ODE, within RK4's local error bound.

    RK4's local error is about (lambda dt)^5 / 120 of the fast mode's state: at the stiffest
    drawn state (the Otter at r = 0.4 rad/s, lambda = -10 1/s) 2.6e-4 of 0.4 rad/s, 1e-4; so
    the tolerance is 1e-4 of each state's scale (the measured worst is 1e-5). The MPC's longer
    samples are checked against RK4 itself above.
    """
    model = preset(name)
    params = fossen_parameters(name)[0]
    x, u = draw_state(data, name), draw_input(data, model)
    expected = reference_step(lambda y: ode(params, y, u), x, 0.05)
    speed = SCALES[name][0]
    scale = np.array([1, 1, 1, speed, speed, 1.0])
    assert np.max(np.abs(model.step(x, u, 0.05) - expected) / scale) < 1e-4


def test_user_and_lagged_models_are_rk4_of_the_ode(lagged_otter, user_model):
    """The closure-built models: RK4 of the independent ODE (1e-10), near solve_ivp (1e-4)."""
    rng = np.random.default_rng(3)
    params = fossen_parameters(user_model)[0]
    for _ in range(5):
        x = np.r_[rng.normal(size=3), rng.normal(size=3) * 0.5]
        u = rng.uniform(user_model.lower, user_model.upper)
        assert np.allclose(user_model.step(x, u, 0.2), rk4(lambda y: ode(params, y, u), x, 0.2),
                           rtol=1e-10, atol=1e-10)
        expected = reference_step(lambda y: ode(params, y, u), x, 0.2)
        assert np.max(np.abs(user_model.step(x, u, 0.2) - expected)) < 1e-4
    otter = fossen_parameters("otter")[0]
    x = np.array([1.0, 2.0, 0.3, 1.5, 0.2, 0.1, 40.0, -20.0])
    u = np.array([119.0, -60.0])
    expected = rk4(lambda y: ode(otter, y, u, lags=(1.0, 1.0)), x, 0.2)
    assert np.allclose(lagged_otter.step(x, u, 0.2), expected, rtol=1e-10, atol=1e-10)


@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_remus_preset_is_prestero_equations(data):
    """The preset's split of Prestero's combined terms gives back his equations (rel. 1e-9)."""
    params = fossen_parameters("remus100")[0]
    model = preset("remus100")
    x, u = draw_state(data, "remus100"), draw_input(data, model)
    ours, his = ode(params, x, u), prestero_ode(x, u)
    assert np.allclose(ours, his, rtol=1e-9, atol=1e-12)


# --------------------------------------------------------------------------- published figures
def run(model, f, duration, dt):
    x = np.zeros(model.nx)
    out = np.empty((int(round(duration / dt)), model.nx))
    for k in range(out.shape[0]):
        x = model.step(x, f, dt)
        out[k] = x
    return out


def test_otter_top_speed_is_six_knots():
    """Fossen's otter.py: Umax = 6 knots at full thrust (2 x 119.7 N); we get it within 0.5 %."""
    model = preset("otter")
    states = run(model, model.upper, 60.0, 0.2)
    assert states[-1, 3] / KNOT == pytest.approx(6.0, rel=5e-3)
    assert abs(states[-1, 4]) < 1e-9 and abs(states[-1, 5]) < 1e-9  # symmetric thrust: straight


def test_remus_speed_at_full_thrust():
    """Prestero (2001): 3.86 N propeller thrust at 1500 rpm, trial speed about 1.5 m/s (5 %)."""
    model = preset("remus100")
    states = run(model, [3.86, 0.0], 120.0, 0.2)
    assert states[-1, 3] == pytest.approx(1.5, rel=5e-2)


def test_supply_top_speed_is_the_damping_balance():
    """Fossen's supply.py gives no speed; its linear D says u = X_max / D_11 (11.7 m/s, 0.1 %).

    (A dynamic-positioning model: linear damping only, so 23 knots is above what such a
    vessel does in service; the preset is meant for low-speed manoeuvres.)
    """
    model = preset("supply")
    params = fossen_parameters("supply")[0]
    states = run(model, model.upper * np.array([1.0, 0.0, 0.0]), 1500.0, 0.5)
    assert states[-1, 3] == pytest.approx(model.upper[0] / params.damping_linear[0, 0], rel=1e-3)
    assert states[-1, 3] == pytest.approx(11.7, rel=1e-2)


@settings(max_examples=20, deadline=None)
@given(data=st.data())
def test_otter_variants_agree_through_the_allocation(data):
    """Commanding [X, N] = B [T_port, T_starboard] is commanding the propellers (1e-12)."""
    props, xn = preset("otter"), preset("otter_xn")
    x, thrust = draw_state(data, "otter"), draw_input(data, props)
    X, N = thrust.sum(), 0.395 * (thrust[0] - thrust[1])
    assert np.allclose(props.step(x, thrust, 0.1), xn.step(x, [X, N], 0.1), rtol=1e-12, atol=1e-12)


def steady_turn(params, f):
    """Steady (u, v, r) from nu' = 0 of the independent ODE."""
    def residual(nu):
        return ode(params, np.r_[0.0, 0.0, 0.0, nu], f)[3:]
    nu, _, ok, _ = fsolve(residual, [1.0, 0.0, 0.1], full_output=True, xtol=1e-12)
    assert ok == 1
    return nu


@pytest.mark.parametrize("name, command", [
    ("remus100", "full rudder"), ("otter", "differential thrust")])
def test_turning_circle_diameter(name, command):
    """The simulated turning circle against the steady-turn solution, within 1 %.

    Figures (reported by this test's assertion): REMUS 100 at 3.86 N and 15 deg rudder,
    diameter 11.7 m (radius 5.8 m, 12.5 deg/s at 1.27 m/s). The issue's "turn radius
    21-24 m" comes from Fossen's 6-DOF remus100.py as a whole, whose rudder (0.005 m^2,
    C_L 0.5) has a sixth of Prestero's fin authority; that rudder alone in this hull turns
    on about 10 m (test below). Otter, port full ahead and starboard full astern:
    diameter 3.3 m.
    """
    model = preset(name)
    params = fossen_parameters(name)[0]
    f = np.array([model.upper[0], model.upper[1]]) if name == "remus100" else \
        np.array([model.upper[0], model.lower[1]])
    states = run(model, f, 400.0, 0.05)[-2000:]  # the last 100 s: the steady circle
    diameter = 0.5 * (np.ptp(states[:, 0]) + np.ptp(states[:, 1]))
    u, v, r = steady_turn(params, f)
    assert diameter == pytest.approx(2 * math.hypot(u, v) / abs(r), rel=1e-2)
    expected = {"remus100": 11.7, "otter": 3.3}[name]
    assert diameter == pytest.approx(expected, rel=2e-2)


@pytest.mark.parametrize("rudder, degrees, radius", [
    # Fossen's remus100.py rudder: 0.5 rho A_r C_L with rho 1026, A_r 0.10 x 0.05 m^2,
    # C_L 0.5, at x_r = -0.8 m
    ((0.5 * 1026 * 0.005 * 0.5, -0.8 * 0.5 * 1026 * 0.005 * 0.5), 15, 9.9),
    ((0.5 * 1026 * 0.005 * 0.5, -0.8 * 0.5 * 1026 * 0.005 * 0.5), 30, 8.4),
    # Fodrea's revised linear rudder terms: rho c_L_alpha S_fin [1, x_fin] / 3.5
    ((1030 * 3.12 * 0.00665 / 3.5, 1030 * 3.12 * 0.00665 * -0.6827 / 3.5), 15, 6.7),
], ids=["fossen-15deg", "fossen-30deg", "fodrea-15deg"])
def test_other_published_rudders_in_the_remus_hull(rudder, degrees, radius):
    """The turning radii the REMUS preset's docstring quotes for other rudder coefficients.

    The independent ODE at full thrust, RK4 at 0.05 s for 300 s (the steady turn), within 2 %:
    none of them gives the 21-24 m of Fossen's whole 6-DOF model, whose hull terms differ.
    """
    params = dataclasses.replace(fossen_parameters("remus100")[0],
                                 actuation_uu=[[0.0, 0.0], [0.0, rudder[0]], [0.0, rudder[1]]])
    f = np.array([3.86, math.radians(degrees)])
    x = np.array([0.0, 0.0, 0.0, 1.5, 0.0, 0.0])
    for _ in range(6000):
        x = rk4(lambda y: ode(params, y, f), x, 0.05)
    u, v, r = x[3:]
    assert math.hypot(u, v) / abs(r) == pytest.approx(radius, rel=2e-2)


# --------------------------------------------------------------------------- plant
def test_plant_without_lag_or_current_is_the_model_at_a_finer_step():
    """substeps=1 is the model's own step (same equations); substeps=20 is near solve_ivp."""
    model = preset("remus100")
    params = fossen_parameters("remus100")[0]
    x, f = np.array([1.0, 2.0, 0.4, 1.2, 0.05, -0.1]), np.array([3.0, 0.2])
    assert np.allclose(DynamicPlant("remus100", substeps=1).step(x, f, 0.5),
                       model.step(x, f, 0.5), rtol=0, atol=1e-14)
    fine = DynamicPlant(model, substeps=20).step(x, f, 0.5)
    expected = reference_step(lambda y: ode(params, y, f), x, 0.5)
    coarse = model.step(x, f, 0.5)
    # RK4's error falls as h^4: 20 substeps cut it by far more than 1e3
    assert np.max(np.abs(fine - expected)) < 1e-7
    assert np.max(np.abs(fine - expected)) < 1e-3 * np.max(np.abs(coarse - expected))


def test_plant_saturates_commands():
    plant = DynamicPlant("otter", substeps=4)
    x = np.zeros(6)
    for _ in range(20):
        x = plant.step(x, [1e4, -1e4], 0.1)
        assert np.array_equal(plant.applied, [119.682, -66.708])
    # the saturated command's response is the in-bounds command's, to the bit
    other = DynamicPlant("otter", substeps=4)
    y = np.zeros(6)
    for _ in range(20):
        y = other.step(y, [119.682, -66.708], 0.1)
    assert np.array_equal(x, y)


def test_plant_lag_is_first_order():
    """Actuator output 1 - exp(-t/T) of a step (T = 0.8 s), within RK4's 1e-6."""
    plant = DynamicPlant("otter", substeps=10, lags=(0.8, 0.0))
    x = np.zeros(6)
    for k in range(1, 31):
        x = plant.step(x, [100.0, -50.0], 0.1)
        assert plant.actuators[0] == pytest.approx(100.0 * (1 - math.exp(-0.1 * k / 0.8)), abs=1e-6)
        assert plant.actuators[1] == -50.0  # no lag: at once
    # the lag delays the response against an instant actuator
    instant = DynamicPlant("otter", substeps=10)
    y = np.zeros(6)
    for _ in range(10):
        y = instant.step(y, [100.0, 100.0], 0.1)
    lagged = DynamicPlant("otter", substeps=10, lags=(0.8, 0.8))
    z = np.zeros(6)
    for _ in range(10):
        z = lagged.step(z, [100.0, 100.0], 0.1)
    assert z[3] < 0.8 * y[3]


def test_plant_takes_the_lagged_models_lags(lagged_otter):
    plant = DynamicPlant(lagged_otter)
    assert plant.lags == (1.0, 1.0)
    plant.step(np.zeros(6), [100.0, 100.0], 1.0)
    # RK4 at h = 0.1 s on a 1 s lag: 3e-5 off the exponential
    assert plant.actuators == pytest.approx(100.0 * (1 - math.exp(-1.0)), abs=1e-4)


@pytest.mark.parametrize("psi", [0.0, 0.7, -2.5])
def test_plant_drifts_with_the_current(psi):
    """A craft at rest in the water (nu = nu_c) feels no force: it keeps drifting exactly."""
    speed, direction = 0.4, 1.1
    plant = DynamicPlant("supply", current=(speed, direction))
    nu_c = [speed * math.cos(direction - psi), speed * math.sin(direction - psi), 0.0]
    x = np.array([0.0, 0.0, psi, *nu_c])
    x1 = plant.step(x, [0.0, 0.0, 0.0], 10.0)
    assert np.allclose(x1[2:], x[2:], atol=1e-12)
    assert np.allclose(x1[:2], [10 * speed * math.cos(direction), 10 * speed * math.sin(direction)])


def test_plant_current_matches_independent_ode():
    params = fossen_parameters("otter")[0]
    plant = DynamicPlant("otter", substeps=50, current=(0.3, 2.0))
    x, f = np.array([0.0, 0.0, 0.2, 1.0, 0.1, 0.05]), np.array([60.0, 20.0])
    current = (0.3 * math.cos(2.0), 0.3 * math.sin(2.0))
    expected = reference_step(lambda y: ode(params, y, f, current=current), x, 2.0)
    assert np.max(np.abs(plant.step(x, f, 2.0) - expected)) < 1e-7


# --------------------------------------------------------------------------- validation
@pytest.mark.parametrize("kwargs, field", [
    (dict(model="boat"), "DynamicPlant.model"),
    (dict(model=3), "DynamicPlant.model"),
    (dict(model="otter", substeps=0), "DynamicPlant.substeps"),
    (dict(model="otter", substeps=2.0), "DynamicPlant.substeps"),
    (dict(model="otter", lags=(1.0,)), "DynamicPlant.lags"),
    (dict(model="otter", lags=(1.0, -1.0)), "DynamicPlant.lags"),
    (dict(model="otter", current=(0.2,)), "DynamicPlant.current"),
    (dict(model="otter", current=(-0.2, 0.0)), "DynamicPlant.current"),
    (dict(model="otter", current=(0.2, math.nan)), "DynamicPlant.current"),
])
def test_plant_rejects_bad_arguments(kwargs, field):
    with pytest.raises(ValueError, match=field):
        DynamicPlant(**kwargs)


def test_plant_step_rejects_bad_arguments():
    plant = DynamicPlant("otter")
    with pytest.raises(ValueError, match="x: expected 6"):
        plant.step(np.zeros(5), [0.0, 0.0], 0.1)
    with pytest.raises(ValueError, match="f: expected 2"):
        plant.step(np.zeros(6), [0.0], 0.1)
    with pytest.raises(ValueError, match="f: expected 2"):
        plant.step(np.zeros(6), [0.0, math.inf], 0.1)
    with pytest.raises(ValueError, match="dt"):
        plant.step(np.zeros(6), [0.0, 0.0], 0.0)
    with pytest.raises(ValueError, match="reset"):
        plant.reset([1.0])


def test_models_reject_bad_arguments():
    with pytest.raises(ValueError, match="preset"):
        preset("boat")
    with pytest.raises(ValueError, match="lags"):
        preset("otter", lags=(1.0, 0.0))  # the prediction model's lags must be positive
    with pytest.raises(ValueError, match="params"):
        fossen3dof_model("otter")
    good = fossen_parameters("otter")[0]
    fields = {f: getattr(good, f) for f in (
        "name", "mass_rigid", "mass_added", "damping_linear", "damping_quadratic", "lift",
        "actuation", "actuation_uu", "input_names", "input_units", "input_lower", "input_upper")}
    for key, value in [("mass_rigid", np.eye(2)), ("lift", [[math.nan] * 3] * 3),
                       ("actuation_uu", np.zeros((3, 3))), ("input_names", ("a",)),
                       ("input_upper", (-100.0, -100.0)), ("mass_added", -fields["mass_rigid"]),
                       # invertible but not positive definite: a sign error in X_udot
                       ("mass_added", np.diag([-100.0, 0.0, 0.0]))]:
        with pytest.raises(ValueError, match=f"FossenParameters.{key}|FossenParameters.input_lower"
                                             f"|FossenParameters.mass_rigid"):
            FossenParameters(**{**fields, key: value})


def test_presets_document_their_inputs():
    expected = {
        "otter": (("T_port", "T_starboard"), ("N", "N"), (-66.708, -66.708), (119.682, 119.682)),
        "otter_xn": (("X", "N"), ("N", "N m"), (-133.416, -0.395 * 186.39), (239.364, 0.395 * 186.39)),
        "remus100": (("thrust", "rudder"), ("N", "rad"), (0.0, -math.radians(15)),
                     (3.86, math.radians(15))),
        "supply": (("X", "Y", "N"), ("N", "N", "N m"), (-901120.0, -3.0e5, -7.8e6),
                   (901120.0, 3.0e5, 7.8e6)),
    }
    assert set(PRESETS) == set(expected)
    for name, (names, units, lower, upper) in expected.items():
        model = preset(name)
        assert model.input_names == names and model.input_units == units
        assert model.input_lower == pytest.approx(lower) and model.input_upper == pytest.approx(upper)
        assert model.state_names == ("x", "y", "psi", "u", "v", "r")
        assert model.nx == 6


# --------------------------------------------------------------------------- [vehicle.parameters]
OTTER_FILE = tomllib.loads(
    (Path(__file__).resolve().parent / "fixtures" / "otter-circle.toml").read_text())
FIELDS = tuple(f.name for f in dataclasses.fields(FossenParameters) if f.init)
# the override: the Otter with twice its linear surge and yaw damping (a fouled hull)
_OTTER = fossen_parameters("otter")[0]
HEAVY = dataclasses.replace(_OTTER, damping_linear=np.diag([2.0, 1.0, 2.0]) @ _OTTER.damping_linear)


def vehicle_file(parameters: dict, with_preset: bool = True) -> dict:
    data = copy.deepcopy(OTTER_FILE)
    if not with_preset:
        del data["vehicle"]["preset"]
    data["vehicle"]["parameters"] = parameters
    return data


def as_toml_values(params: FossenParameters) -> dict:
    """Every field of ``params`` as a file writes it (matrices as arrays of rows)."""
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k in FIELDS for v in (getattr(params, k),)}


@pytest.fixture(scope="module")
def heavy_scenario():
    """otter-circle with one parameter overridden in its file: one closure model (12-16 s JIT)."""
    return scenario_from_dict(vehicle_file({"damping_linear": HEAVY.damping_linear.tolist()}),
                              "heavy.toml")


def test_a_preset_override_is_the_model_of_the_modified_parameters(heavy_scenario):
    """The file's model steps as fossen3dof_model(modified) does, to the bit, and as RK4 of the
    independent ODE; the override changes the preset's dynamics."""
    model = heavy_scenario.vehicle_model
    params = fossen_parameters(model)[0]
    assert heavy_scenario.vehicle_parameters is params and heavy_scenario.vehicle_preset == "otter"
    for name in FIELDS:
        assert np.array_equal(getattr(params, name), getattr(HEAVY, name)), name
    reference = fossen3dof_model(HEAVY)  # the second closure model of this section
    otter = preset("otter")
    rng = np.random.default_rng(11)
    A, B = np.zeros((6, 6)), np.zeros((6, 2))
    A_ref, B_ref = np.zeros((6, 6)), np.zeros((6, 2))
    for _ in range(20):
        x = np.r_[rng.uniform(-20, 20, 2), rng.uniform(-math.pi, math.pi),
                  rng.uniform(0.2, 3.0), rng.uniform(-0.3, 0.3), rng.uniform(-0.4, 0.4)]
        u = rng.uniform(model.lower, model.upper)
        dt = rng.uniform(0.05, 0.2)
        step = model.step(x, u, dt)
        np.testing.assert_array_equal(step, reference.step(x, u, dt))
        model.jacobians(x, u, dt, A, B)
        reference.jacobians(x, u, dt, A_ref, B_ref)
        np.testing.assert_array_equal(A, A_ref)
        np.testing.assert_array_equal(B, B_ref)
        assert np.allclose(step, rk4(lambda y: ode(HEAVY, y, u), x, dt), rtol=1e-10, atol=1e-10)
        # the surge damping doubled: at u >= 0.2 m/s the surge acceleration differs
        assert abs(step[3] - otter.step(x, u, dt)[3]) > 1e-6


def test_a_full_parameter_set_without_a_preset(heavy_scenario):
    """The same numbers written in full load as the same vehicle; it runs, and lists back."""
    full = scenario_from_dict(vehicle_file(as_toml_values(HEAVY), with_preset=False), "full.toml")
    assert full.vehicle_preset is None and full.dynamic
    # the same content: the same model (no second JIT), so the scenarios compare equal
    assert full.vehicle_model is heavy_scenario.vehicle_model
    text = scenario_listing(full)
    assert "[vehicle.parameters]" in text and "preset =" not in text
    again = scenario_from_dict(tomllib.loads(text), "listed.toml")
    assert again.vehicle_model is full.vehicle_model and again.vehicle_preset is None
    assert dataclasses.replace(again, source=full.source) == full  # the same but for its file
    # name and added_mass_yaw_coriolis may be left out: the scenario's name, the Munk moment
    values = as_toml_values(HEAVY)
    del values["name"], values["added_mass_yaw_coriolis"]
    values["added_mass_yaw_coriolis"] = False  # written, as the Otter's source drops it
    named = scenario_from_dict(vehicle_file(values, with_preset=False), "named.toml")
    assert named.vehicle_parameters.name == "otter-circle"
    result = rti_mpc.simulate(full, steps=5)
    assert result.states.shape == (6, 6) and np.isfinite(result.states).all()
    assert np.all(result.forces <= np.array(HEAVY.input_upper) + 1e-9)


_M = _OTTER.mass_rigid.tolist()


@pytest.mark.parametrize("parameters, with_preset, key, words", [
    ({"mass": _M}, True, "mass", "unknown key"),
    ({"mass_rigid": _M[:2]}, True, "mass_rigid", "3x3 matrix"),
    ({"mass_rigid": [_M[0], _M[1][:2], _M[2]]}, True, "mass_rigid", "row 1 has 2"),
    ({"lift": [[0.0, 0.0, 0.0], [0.0, math.inf, 0.0], [0.0, 0.0, 0.0]]}, True, "lift",
     "row 1, element 1: expected a finite number"),
    ({"damping_quadratic": [[0.0, 0.0, 0.0], [0.0, "a", 0.0], [0.0, 0.0, 0.0]]}, True,
     "damping_quadratic", "expected a number"),
    ({"actuation": [[1.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.4, -0.4, 0.0]]}, True,
     "actuation_uu", "give actuation_uu too"),
    ({"input_names": ["T_port"]}, True, "input_names", "expected 2 non-empty strings"),
    ({"input_lower": [-66.7, math.nan]}, True, "input_lower", "element 1"),
    # M_RB + M_A with X_udot = +100 kg: invertible, but surge has a negative mass
    ({"mass_added": [[-100.0, 0.0, 0.0], [0.0, 82.5, 0.0], [0.0, 0.0, 23.4]]}, True,
     "mass_added", "not positive definite"),
    ({"mass_rigid": [[80.0, 0.0, 0.0], [0.0, 80.0, 200.0], [0.0, 200.0, 30.0]]}, True,
     "mass_rigid", "not positive definite"),
    ({"input_lower": [-66.7, 150.0]}, True, "input_lower", "element 1: expected input_lower <= "
                                                           "input_upper"),
    ({"input_upper": [119.7, -70.0]}, True, "input_upper", "element 1: expected input_lower <= "
                                                           "input_upper"),
    ({"added_mass_yaw_coriolis": 0}, True, "added_mass_yaw_coriolis", "true or false"),
    ({"mass_rigid": _M}, False, "mass_added", "without a preset every parameter is required"),
], ids=["unknown", "short", "ragged", "inf", "string", "nf-changed", "names", "nan-bound",
        "negative-added-mass", "indefinite", "lower-above-upper", "upper-below-lower",
        "not-a-bool", "no-preset-incomplete"])
def test_bad_parameters_name_the_file_and_key(parameters, with_preset, key, words):
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(vehicle_file(parameters, with_preset), "bad.toml")
    err = info.value
    assert err.key == f"vehicle.parameters.{key}", str(err)
    assert str(err).startswith("bad.toml: ") and words in str(err), str(err)


def test_parameters_on_the_kinematic_model_are_refused():
    data = vehicle_file({"mass_rigid": _M})
    data["vehicle"]["model"] = "kinematic"
    del data["vehicle"]["preset"]
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, "kin.toml")
    assert info.value.key == "vehicle.parameters" and "kinematic model has no" in str(info.value)


def test_parameters_compare_by_content():
    otter = preset("otter")
    params, _ = fossen_parameters(otter)
    same = dataclasses.replace(params)  # a new object with equal numbers
    assert same is not params and same == params and hash(same) == hash(params)
    heavier = dataclasses.replace(params, mass_rigid=params.mass_rigid * 1.01)
    assert heavier != params
    assert dataclasses.replace(params, name="other") != params
