"""The kinematic model: numpy model vs numba kernels vs finite differences and direct formulas."""

from __future__ import annotations

import copy
import dataclasses
import math
import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numba import njit

from rti_mpc import _kernels as K
from rti_mpc import load_scenario, model
from rti_mpc.models import check_jacobians, kinematic_model, preset
from rti_mpc.models.kinematic import kinematic_jacobians, kinematic_step

FD_STEP = 1e-6
FD_TOL = 1e-6  # central differences of smooth trig terms with |h nu| <~ 10
SEEDS = range(10)
KINEMATIC = kinematic_model()

finite = st.floats(-50.0, 50.0, allow_nan=False, allow_infinity=False)
state = st.tuples(finite, finite, st.floats(-40.0, 40.0)).map(np.array)
speed = st.tuples(st.floats(-8.0, 8.0), st.floats(-8.0, 8.0), st.floats(-2.0, 2.0)).map(np.array)
step = st.floats(1e-3, 0.5)


def random_point(seed):
    rng = np.random.default_rng(seed)
    eta = np.array([*rng.normal(size=2) * 10.0, rng.uniform(-20.0, 20.0)])
    nu = rng.normal(size=3) * [4.0, 4.0, 1.0]
    return eta, nu, float(rng.uniform(0.01, 0.5))


def central_differences(eta, nu, h):
    """d euler_step / d eta and d euler_step / d nu by central differences."""
    A = np.zeros((3, 3))
    B = np.zeros((3, 3))
    for i in range(3):
        e = np.zeros(3)
        e[i] = FD_STEP
        A[:, i] = model.euler_step(eta + e, nu, h) - model.euler_step(eta - e, nu, h)
        B[:, i] = model.euler_step(eta, nu + e, h) - model.euler_step(eta, nu - e, h)
    A /= 2 * FD_STEP
    B /= 2 * FD_STEP
    return A, B


def kernel_jacobians(eta, nu, h):
    """The numba model's Jacobians, into NaN-filled buffers (every entry must be written)."""
    A = np.full((3, 3), np.nan)
    B = np.full((3, 3), np.nan)
    kinematic_jacobians(np.ascontiguousarray(eta, dtype=float),
                        np.ascontiguousarray(nu, dtype=float), float(h), A, B)
    return A, B


def direct_euler(eta, nu, h):
    """Euler step written out from eta_{k+1} = eta_k + h J(psi) nu."""
    x, y, psi = eta
    u, v, r = nu
    return np.array([x + h * (u * math.cos(psi) - v * math.sin(psi)),
                     y + h * (u * math.sin(psi) + v * math.cos(psi)),
                     psi + h * r])


# ------------------------------------------------------------------- Jacobians vs FD


@pytest.mark.parametrize("seed", SEEDS)
def test_model_jacobians_match_finite_differences(seed):
    eta, nu, h = random_point(seed)
    A, B = model.euler_jacobians(eta, nu, h)
    A_fd, B_fd = central_differences(eta, nu, h)
    np.testing.assert_allclose(A, A_fd, rtol=0, atol=FD_TOL)
    np.testing.assert_allclose(B, B_fd, rtol=0, atol=FD_TOL)


@pytest.mark.parametrize("seed", SEEDS)
def test_kernel_jacobians_match_finite_differences(seed):
    eta, nu, h = random_point(seed)
    A, B = kernel_jacobians(eta, nu, h)
    A_fd, B_fd = central_differences(eta, nu, h)
    np.testing.assert_allclose(A, A_fd, rtol=0, atol=FD_TOL)
    np.testing.assert_allclose(B, B_fd, rtol=0, atol=FD_TOL)


@pytest.mark.parametrize("seed", SEEDS)
def test_check_jacobians_accepts_the_kinematic_model(seed):
    # the library's own check (central differences of the numba step, entries outside
    # the sparsity pattern counted as inf) must pass on the shipped model
    eta, nu, h = random_point(seed)
    assert check_jacobians(KINEMATIC, eta, nu, h) < 1e-6


def test_kinematic_model_is_the_paper_model():
    assert (KINEMATIC.nx, KINEMATIC.nu) == (3, 3)
    assert KINEMATIC.position_indices == (0, 1)
    assert KINEMATIC.heading_index == 2
    assert KINEMATIC.speed_indices == (3, 4)  # u and v in the stage vector [x, y, psi, u, v, r]
    np.testing.assert_array_equal(KINEMATIC.upper, [8.0, 8.0, 1.0])
    np.testing.assert_array_equal(KINEMATIC.lower, [-8.0, -8.0, -1.0])
    # the sparsity patterns cover every entry the Jacobians can have
    eta, nu, h = random_point(0)
    A, B = model.euler_jacobians(eta, nu, h)
    assert not np.any(A[~KINEMATIC.a_pattern]) and not np.any(B[~KINEMATIC.b_pattern])


@settings(max_examples=200, deadline=None)
@given(eta=state, nu=speed, h=step)
def test_jacobians_hypothesis(eta, nu, h):
    A_fd, B_fd = central_differences(eta, nu, h)
    A_m, B_m = model.euler_jacobians(eta, nu, h)
    A_k, B_k = kernel_jacobians(eta, nu, h)
    # FD error is O(FD_STEP^2 h |nu|) plus round-off O(eps |eta| / FD_STEP) ~ 1e-8
    for got in (A_m, A_k):
        np.testing.assert_allclose(got, A_fd, rtol=0, atol=FD_TOL)
    for got in (B_m, B_k):
        np.testing.assert_allclose(got, B_fd, rtol=0, atol=FD_TOL)
    # the kernel writes every entry (it must not rely on pre-zeroed buffers)
    np.testing.assert_allclose(A_k, A_m, rtol=0, atol=1e-14)
    np.testing.assert_allclose(B_k, B_m, rtol=0, atol=1e-14)
    # and the Model wrapper the core uses gives the same numbers
    A_w, B_w = KINEMATIC.linearise(eta, nu, h)
    np.testing.assert_allclose(A_w, A_m, rtol=0, atol=1e-14)
    np.testing.assert_allclose(B_w, B_m, rtol=0, atol=1e-14)
    assert check_jacobians(KINEMATIC, eta, nu, h) < 1e-6


# ---------------------------------------------------------------- steps and rollouts


@settings(max_examples=200, deadline=None)
@given(eta=state, nu=speed, h=step)
def test_euler_step_kernel_matches_model(eta, nu, h):
    expected = direct_euler(eta, nu, h)
    out = np.full(3, np.nan)
    kinematic_step(np.ascontiguousarray(eta, dtype=float), np.ascontiguousarray(nu, dtype=float),
                   float(h), out)
    np.testing.assert_allclose(out, expected, rtol=1e-14, atol=1e-13)
    np.testing.assert_allclose(KINEMATIC.step(eta, nu, h), expected, rtol=1e-14, atol=1e-13)
    np.testing.assert_allclose(model.euler_step(eta, nu, h), expected, rtol=1e-14, atol=1e-13)
    np.testing.assert_allclose(model.eta_dot(eta, nu) * h + eta, expected, rtol=1e-14, atol=1e-13)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("N, Nc", [(1, 1), (9, 1), (9, 2), (9, 9), (25, 4)])
def test_rollout_kernel_matches_model(seed, N, Nc):
    rng = np.random.default_rng(seed)
    x0 = np.array([*rng.normal(size=2) * 5.0, rng.uniform(-10.0, 10.0)])
    w = rng.normal(size=(Nc, 3)) * [3.0, 3.0, 1.0]
    h = float(rng.uniform(0.01, 0.2))
    expected = np.zeros((N + 1, 3))
    expected[0] = x0
    for k in range(N):
        expected[k + 1] = model.euler_step(expected[k], w[min(k, Nc - 1)], h)
    out = np.full((N + 1, 3), np.nan)
    K.rollout(KINEMATIC.kernel_functions, x0, np.ascontiguousarray(w), h, np.zeros(3), out)
    np.testing.assert_allclose(out, expected, rtol=1e-13, atol=1e-12)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("N, Nc", [(1, 1), (9, 2), (9, 9)])
def test_linearise_dynamics_kernel_matches_model(seed, N, Nc):
    """The generic kernel, given the model's functions: A_k, B_k are the numpy Jacobians and
    the affine model A_k x_k + B_k u_k + c_k is the Euler step at the linearisation point."""
    rng = np.random.default_rng(1000 + seed)
    x_lin = np.column_stack([rng.normal(size=(N + 1, 2)) * 5.0, rng.uniform(-10.0, 10.0, N + 1)])
    w_lin = rng.normal(size=(Nc, 3)) * [3.0, 3.0, 1.0]
    h = float(rng.uniform(0.01, 0.2))
    A = np.full((N, 3, 3), np.nan)
    B = np.full((N, 3, 3), np.nan)
    c = np.full((N, 3), np.nan)
    K.linearise_dynamics(KINEMATIC.kernel_functions, x_lin, w_lin, h, A, B, c, np.zeros(3))
    for k in range(N):
        u = w_lin[min(k, Nc - 1)]
        A_m, B_m = model.euler_jacobians(x_lin[k], u, h)
        np.testing.assert_allclose(A[k], A_m, rtol=0, atol=1e-14)
        np.testing.assert_allclose(B[k], B_m, rtol=0, atol=1e-14)
        np.testing.assert_allclose(A[k] @ x_lin[k] + B[k] @ u + c[k],
                                   model.euler_step(x_lin[k], u, h), rtol=0, atol=1e-12)


# ------------------------------------------------------------------------ wrap_angle


WRAP_CASES = [
    (math.pi, 0), (-math.pi, 0), (0.0, 0), (1.0, 0), (-1.0, 0), (3.0, 0), (-3.0, 0),
    (math.pi, 1), (math.pi, -1), (math.pi, 7), (math.pi, -7), (0.5, 3), (-2.5, -4),
    (2.0, 20), (-0.1, -50), (math.pi - 1e-9, 3), (-math.pi + 1e-9, -3), (0.0, 100),
]


@pytest.mark.parametrize("base, turns", WRAP_CASES)
def test_wrap_angle_many_turns(base, turns):
    angle = base + 2 * math.pi * turns
    # angle - base is computed with round-off ~ |angle| eps
    tol = 4 * np.finfo(float).eps * max(1.0, abs(angle))
    # base is the wrap of base + 2 pi turns by construction; -pi maps to +pi
    want = math.pi if base == -math.pi else base
    for got in (K.wrap_angle(angle), model.wrap_angle(angle)):
        assert -math.pi < got <= math.pi
        if abs(abs(want) - math.pi) < tol:
            # at the branch cut round-off may land on either side; both mean pi
            assert abs(abs(got) - math.pi) <= tol
        else:
            assert abs(got - want) <= tol, (angle, got, want)


def test_wrap_angle_exact_pi():
    for angle in (math.pi, -math.pi):
        assert K.wrap_angle(angle) == math.pi
        assert model.wrap_angle(angle) == math.pi


def direct_wrap(angle):
    """(-pi, pi] by the formula a - 2 pi ceil((a - pi) / 2 pi)."""
    return angle - 2 * math.pi * math.ceil((angle - math.pi) / (2 * math.pi))


@settings(max_examples=500, deadline=None)
@given(st.floats(-1e3, 1e3, allow_nan=False))
def test_wrap_angle_hypothesis(angle):
    want = direct_wrap(angle)
    tol = 8 * np.finfo(float).eps * max(1.0, abs(angle))
    for got in (K.wrap_angle(angle), float(model.wrap_angle(angle))):
        assert -math.pi < got <= math.pi
        # same angle modulo 2 pi
        assert abs(math.remainder(got - angle, 2 * math.pi)) <= tol
        diff = abs(got - want)
        assert diff <= tol or abs(diff - 2 * math.pi) <= tol  # both near the cut


def test_model_wrap_angle_vectorised():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-100.0, 100.0, 1000)
    got = model.wrap_angle(angles)
    want = np.array([direct_wrap(a) for a in angles])
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(got, [K.wrap_angle(a) for a in angles], rtol=0, atol=1e-12)


# --------------------------------------------------------------------------- entry points


def _models_for_entry_points():
    return [KINEMATIC, preset("otter"), preset("supply")]


@pytest.mark.parametrize("index", [0, 1, 2])
def test_kernel_functions_call_the_models_own_functions(index):
    """A kernel given a model's entry points computes that model: its njit functions called directly.

    The Otter (two thrust inputs) and the supply vessel (three forces) beside the
    kinematic model, so entry points that pointed at another model's code, or at the
    Jacobians instead of the dynamics, would give other numbers.
    """
    m = _models_for_entry_points()[index]
    rng = np.random.default_rng(index)
    N, Nc, h = 7, 3, 0.1
    x0 = rng.normal(size=m.nx) * 0.5
    w = np.clip(rng.normal(size=(Nc, m.nu)) * 0.5 * m.upper, m.lower, m.upper)
    expected = np.zeros((N + 1, m.nx))
    expected[0] = x0
    for k in range(N):
        m.dynamics(expected[k], np.ascontiguousarray(w[min(k, Nc - 1)]), h, expected[k + 1])
    out = np.full((N + 1, m.nx), np.nan)
    K.rollout(m.kernel_functions, x0, np.ascontiguousarray(w), h, np.zeros(m.nx), out)
    np.testing.assert_array_equal(out, expected)
    A = np.full((N, m.nx, m.nx), np.nan)
    B = np.full((N, m.nx, m.nu), np.nan)
    c = np.full((N, m.nx), np.nan)
    K.linearise_dynamics(m.kernel_functions, expected, np.ascontiguousarray(w), h, A, B, c,
                         np.zeros(m.nx))
    for k in range(N):
        A_k, B_k = np.zeros((m.nx, m.nx)), np.zeros((m.nx, m.nu))
        m.jacobians(expected[k], np.ascontiguousarray(w[min(k, Nc - 1)]), h, A_k, B_k)
        np.testing.assert_array_equal(A[k], A_k)
        np.testing.assert_array_equal(B[k], B_k)


def test_kernel_functions_are_read_only_entry_points_per_model():
    models = _models_for_entry_points()
    for m in models:
        points = m.kernel_functions
        assert points.dtype == np.int64 and points.shape == (6,)
        assert not points.flags.writeable
        given = 6 if m.linearisation is not None else 4
        assert np.all(points[:given] != 0) and np.all(points[given:] == 0)
        assert len(set(points[:given].tolist())) == given
    assert models[0].linearisation is None and models[1].linearisation is not None
    assert len({tuple(m.kernel_functions.tolist()) for m in models}) == len(models)


@pytest.mark.parametrize("name, lags", [("otter", None), ("remus100", None), ("supply", None),
                                        ("otter", (0.5, 0.5))])
def test_linearisation_is_the_dynamics_and_jacobians_to_the_bit(name, lags):
    """The Fossen models' one-pass linearisation, and the kernels' use of it, change no number.

    Against the same model without it (its dynamics and Jacobians called one after the
    other), at random points and inside the kernel: the lag model's functions are
    compiled closures, the presets' cached module functions.
    """
    fused = preset(name, lags)
    pair = dataclasses.replace(fused, linearisation=None)
    assert fused.linearisation is not None and not pair.kernel_functions[5]
    rng = np.random.default_rng(7)
    N, Nc, h = 12, 4, 0.2
    x_lin = rng.normal(size=(N + 1, fused.nx)) * 0.5
    w_lin = np.clip(rng.normal(size=(Nc, fused.nu)) * 0.5 * fused.upper, fused.lower, fused.upper)
    results = []
    for m in (fused, pair):
        out = [np.full((N, m.nx, m.nx), np.nan), np.full((N, m.nx, m.nu), np.nan),
               np.full((N, m.nx), np.nan)]
        K.linearise_dynamics(m.kernel_functions, x_lin, w_lin, h, *out, np.zeros(m.nx))
        results.append(out)
    for a, b in zip(*results):
        np.testing.assert_array_equal(a.view(np.uint64), b.view(np.uint64))
    x_next, A, B = np.zeros(fused.nx), np.zeros((fused.nx, fused.nx)), np.zeros((fused.nx, fused.nu))
    fused.linearisation(x_lin[3], np.ascontiguousarray(w_lin[1]), h, x_next, A, B)
    # the step against the separate RK4 step (its own code), bit for bit
    np.testing.assert_array_equal(x_next.view(np.uint64),
                                  fused.step(x_lin[3], w_lin[1], h).view(np.uint64))
    # the Jacobians call the linearisation too: the independent check is finite differences
    assert check_jacobians(fused, x_lin[3], w_lin[1], h) < 1e-6


def test_check_jacobians_counts_a_linearisation_that_differs():
    """A model whose one-pass linearisation is off by 1e-3 in the step fails the check."""
    otter = preset("otter")
    exact = otter.linearisation

    @njit
    def off(x, u, dt, out, A, B):
        exact(x, u, dt, out, A, B)
        out[0] += 1e-3

    wrong = dataclasses.replace(otter, linearisation=off)
    x, u = np.array([0.0, 0.0, 0.3, 1.0, 0.1, 0.05]), np.array([30.0, 20.0])
    assert check_jacobians(otter, x, u, 0.1) < 1e-6
    assert check_jacobians(wrong, x, u, 0.1) == pytest.approx(1e-3, rel=1e-6)
    # and the kernels call it (not the dynamics): the affine term moves by the offset
    N, h = 5, 0.1
    x_lin = np.tile(x, (N + 1, 1))
    w_lin = np.tile(u, (2, 1))
    offsets = []
    for m in (otter, wrong):
        A, B, c = np.zeros((N, 6, 6)), np.zeros((N, 6, 2)), np.zeros((N, 6))
        K.linearise_dynamics(m.kernel_functions, x_lin, w_lin, h, A, B, c, np.zeros(6))
        offsets.append(c)
    np.testing.assert_allclose(offsets[1][:, 0] - offsets[0][:, 0], 1e-3, rtol=1e-9)
    np.testing.assert_array_equal(offsets[1][:, 1:], offsets[0][:, 1:])


@pytest.mark.parametrize("field, function, message", [
    ("dynamics", lambda x, u, dt, out: None, "expected a numba.njit function"),
    ("jacobians", "returns", "expected a function that returns nothing"),
    ("linearisation", "wrong arity", "Model.linearisation: cannot compile for the signature"),
])
def test_a_model_names_the_function_it_cannot_use(field, function, message):
    if function == "returns":
        @njit
        def function(x, u, dt, A, B):
            A[:, :] = 0.0
            B[:, :] = 0.0
            return 0
    elif function == "wrong arity":
        @njit
        def function(x, u, dt, A, B):
            A[:, :] = 0.0
    with pytest.raises(ValueError, match=message):
        dataclasses.replace(KINEMATIC, **{field: function})


def test_a_model_refuses_to_be_pickled_and_copies_as_itself():
    """Its entry points are this process's: a pickled copy would call them elsewhere.

    Refused with a TypeError that says what to do, also inside a scenario (which is
    what a process pool or Dask would send); a copy is the model itself (immutable).
    """
    otter = preset("otter")
    with pytest.raises(TypeError, match="kernel_functions are addresses"):
        pickle.dumps(otter)
    scenario = load_scenario("otter-circle")
    with pytest.raises(TypeError, match="build the model where it runs"):
        pickle.dumps(scenario)
    assert copy.copy(otter) is otter and copy.deepcopy(otter) is otter
    duplicate = copy.deepcopy(scenario)
    assert duplicate.vehicle_model is scenario.vehicle_model
    assert not duplicate.vehicle_model.kernel_functions.flags.writeable
