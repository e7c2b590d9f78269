"""The box kernel (the dense backend's solver for QPs with only simple bounds) against references.

- On random strictly convex box QPs (hypothesis: sizes 1-30, infinite bounds, every kind
  of warm start) its solution satisfies the KKT conditions (an independent certificate:
  they have one solution for a strictly convex QP) and equals DAQP's to 1e-9 of the
  solution's size.
- Inside the backend: the tracker's stage QP (no rate limits: only bounds) equals the
  dense reference QP of ``dense_qp``, and a closed loop through the kernel is the loop
  through DAQP to 1e-8 m.
- When the kernel stops without a solution, DAQP solves the same QP in the same call.
"""

from __future__ import annotations

import daqp
import dense_qp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_backends import TOLERANCE, _backend_solution, _dense_solution, _random_point

import rti_mpc
import rti_mpc.backends.daqp_backend as daqp_backend
from rti_mpc import Limits, Tracker, TrackerSettings
from rti_mpc._kernels import box_qp
from rti_mpc._kernels.geometry import INF
from rti_mpc.backends import SolverStatus


def _solve(H, f, lower, upper, start, state, max_iter=200):
    n = f.shape[0]
    v, state = start.copy(), state.copy()
    status, iterations = box_qp.solve_box_qp(
        H, f, lower, upper, state, v, np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.int64),
        np.zeros((n, n)), max_iter)
    return status, iterations, v, state


def _random_box_qp(rng, n, infinite_share=0.2):
    root = rng.normal(size=(n, n))
    H = root @ root.T + 0.1 * np.eye(n)
    f = rng.normal(size=n) * 5.0
    lower = -rng.uniform(0.1, 2.0, n)
    upper = rng.uniform(0.1, 2.0, n)
    lower[rng.uniform(size=n) < infinite_share] = -INF
    upper[rng.uniform(size=n) < infinite_share] = INF
    return H, f, lower, upper


def _kkt_violation(H, f, lower, upper, v):
    """Largest violation of the box QP's optimality conditions, relative to the terms' size."""
    g = H @ v + f
    size = np.abs(f) + np.abs(H) @ np.abs(v) + 1e-300
    outside = np.maximum(lower - v, v - upper).clip(0.0)
    at_lower = np.isclose(v, lower, rtol=0.0, atol=1e-12) & (lower > -INF)
    at_upper = np.isclose(v, upper, rtol=0.0, atol=1e-12) & (upper < INF)
    free = ~(at_lower | at_upper)
    stationarity = np.where(free, np.abs(g), 0.0)          # g = 0 off the bounds
    sign = np.where(at_lower, np.maximum(-g, 0.0), 0.0)   # g >= 0 held at a lower bound
    sign += np.where(at_upper, np.maximum(g, 0.0), 0.0)    # g <= 0 held at an upper bound
    return max(outside.max(initial=0.0), ((stationarity + sign) / size).max(initial=0.0))


def _daqp(H, f, lower, upper):
    n = f.shape[0]
    x, _, exitflag, _ = daqp.solve(H, f, np.zeros((0, n)), upper.copy(), lower.copy(),
                                   np.zeros(n, dtype=np.int32))
    assert exitflag == 1
    return x


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 30), st.integers(0, 2**32 - 1), st.sampled_from(["cold", "random", "solved"]))
def test_random_box_qps_meet_the_kkt_conditions_and_daqp(n, seed, warm):
    """Any start: none held (cold), a random working set and point, or the solution's own set."""
    rng = np.random.default_rng(seed)
    H, f, lower, upper = _random_box_qp(rng, n)
    start = rng.normal(size=n) * 3.0
    state = np.zeros(n, dtype=np.int64)
    if warm == "random":
        state = rng.integers(-1, 2, n)
    elif warm == "solved":
        _, _, start, state = _solve(H, f, lower, upper, start, state)
    status, iterations, v, _ = _solve(H, f, lower, upper, start, state)
    assert status == box_qp.SOLVED
    assert _kkt_violation(H, f, lower, upper, v) <= 1e-9
    reference = _daqp(H, f, lower, upper)
    assert np.max(np.abs(v - reference)) <= 1e-9 * max(1.0, np.abs(reference).max())
    if warm == "solved":
        assert iterations == 1  # the optimal set as the start: one factorisation, no change


def test_a_bound_pair_that_admits_nothing_is_infeasible():
    H, f, lower, upper = _random_box_qp(np.random.default_rng(0), 4, 0.0)
    lower[2] = upper[2] + 0.1
    status, *_ = _solve(H, f, lower, upper, np.zeros(4), np.zeros(4, dtype=np.int64))
    assert status == box_qp.INFEASIBLE


def test_a_hessian_that_is_not_positive_definite_is_reported():
    H = np.diag([1.0, -1.0, 2.0])
    status, *_ = _solve(H, np.ones(3), -np.ones(3), np.ones(3), np.zeros(3),
                        np.zeros(3, dtype=np.int64))
    assert status == box_qp.NOT_CONVEX


def test_numbers_that_are_not_finite_are_reported_not_solved():
    """A NaN in f, or in a row of H that only a held variable's multiplier reads, has no
    sign to trust: reported, never "solved" (the backend then hands the QP to DAQP)."""
    held = np.full(3, -1, dtype=np.int64)
    f = np.array([np.nan, 1.0, 1.0])
    status, *_ = _solve(np.eye(3), f, -np.ones(3), np.ones(3), np.zeros(3), held)
    assert status == box_qp.NON_FINITE
    H = np.eye(3)
    H[0, 1] = H[1, 0] = np.nan
    status, *_ = _solve(H, np.ones(3), -np.ones(3), np.ones(3), np.zeros(3), held)
    assert status == box_qp.NON_FINITE
    lower = -np.ones(3)
    lower[1] = np.nan
    status, *_ = _solve(np.eye(3), np.ones(3), lower, np.ones(3), np.zeros(3), held)
    assert status == box_qp.INFEASIBLE


def test_a_start_that_is_not_finite_starts_inside_the_box():
    H, f, lower, upper = _random_box_qp(np.random.default_rng(3), 5, 0.0)
    start = np.array([np.nan, np.inf, -np.inf, 0.5, np.nan])
    status, _, v, _ = _solve(H, f, lower, upper, start, np.zeros(5, dtype=np.int64))
    assert status == box_qp.SOLVED
    np.testing.assert_allclose(v, _daqp(H, f, lower, upper), rtol=0.0, atol=1e-9)


def test_a_variable_with_equal_bounds_stays_held():
    """Freeing it could only hold it again: two iterations lost each time."""
    H, f, lower, upper = _random_box_qp(np.random.default_rng(5), 6, 0.0)
    lower[2] = upper[2] = 0.25
    f[2] = 1e3  # its multiplier has the wrong sign at either bound it could be held at
    state = np.zeros(6, dtype=np.int64)
    state[2] = 1
    _, _, solved, solved_state = _solve(H, f, lower, upper, np.zeros(6), np.zeros(6, dtype=np.int64))
    status, iterations, v, _ = _solve(H, f, lower, upper, solved, solved_state)
    assert status == box_qp.SOLVED and iterations == 1 and v[2] == 0.25
    np.testing.assert_allclose(v, _daqp(H, f, lower, upper), rtol=0.0, atol=1e-9)


def test_the_iteration_cap_is_reported():
    """From a cold start each bound that becomes active costs one iteration."""
    n = 6
    H, f = np.eye(n), np.full(n, -10.0)  # every variable ends at its upper bound
    status, iterations, *_ = _solve(H, f, -np.ones(n), np.ones(n), np.zeros(n),
                                    np.zeros(n, dtype=np.int64), max_iter=3)
    assert (status, iterations) == (box_qp.MAX_ITER, 3)
    status, iterations, v, _ = _solve(H, f, -np.ones(n), np.ones(n), np.zeros(n),
                                      np.zeros(n, dtype=np.int64))
    assert status == box_qp.SOLVED and np.array_equal(v, np.ones(n))


# ------------------------------------------------------------------- inside the backend



def _box_tracker(**solver):
    """A tracker without rate limits: its condensed QP has only simple bounds."""
    settings = TrackerSettings(limits=Limits(1.0, 0.5, 0.5), R_delta=(0.1, 0.1, 0.1),
                               solver=rti_mpc.SolverSettings(backend="daqp", **solver))
    return settings, Tracker(settings)


def test_the_backend_takes_the_box_kernel_exactly_for_bounds_only_qps():
    _, tracker = _box_tracker()
    assert tracker.core.backend.box
    rated = Tracker(TrackerSettings(limits=Limits(1.0, 0.5, 0.5, du=5.0),
                                    solver=rti_mpc.SolverSettings(backend="daqp")))
    assert not rated.core.backend.box  # rate rows are general rows: DAQP
    scenario = rti_mpc.load_scenario("circle").with_solver(backend="daqp")
    controller = rti_mpc.Controller.from_scenario(scenario)
    assert not controller.replanner.core.backend.box  # clearance rows: DAQP
    assert controller.tracker.core.backend.box


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_the_box_kernel_solves_the_trackers_qp_as_the_dense_reference(seed, kernel_statuses):
    settings, tracker = _box_tracker()
    ref, x_lin, w_lin, x0, nu_prev = _random_point(settings, tracker, seed)
    w_lin *= 3.0  # far outside the box: the solution has active bounds
    dense = dense_qp.tracker_qp(settings, ref, x_lin, w_lin, x0, nu_prev)
    expected = _dense_solution(dense)
    got = _backend_solution(tracker, ref, x_lin, w_lin, x0, nu_prev)
    w = got[3 * (settings.horizon + 1):].reshape(settings.control_horizon, 3)
    assert np.isclose(np.abs(w), settings.limits.upper, rtol=0.0, atol=1e-9).any()  # bounds active
    assert np.max(np.abs(got - expected)) <= TOLERANCE["daqp"] * max(1.0, np.abs(expected).max())
    assert kernel_statuses == [box_qp.SOLVED]


@pytest.mark.parametrize("name", ["circle", "otter-circle"])
def test_a_closed_loop_through_the_box_kernel_is_the_loop_through_daqp(name, kernel_statuses):
    """The trackers' QPs by the kernel or by DAQP: the same loop up to the solvers' rounding."""
    runs = []
    for box in (True, False):
        scenario = rti_mpc.load_scenario(name).with_solver(backend="daqp")
        controller = rti_mpc.Controller.from_scenario(scenario)
        controller.tracker.core.backend.box = box
        x = np.array(scenario.initial_state, dtype=float)
        model = controller.tracker.model  # the plant: the tracker's own prediction model
        states = []
        for n in range(120):
            u = controller.step(x, n * scenario.dt)
            assert controller.tracker.info.status is SolverStatus.SOLVED
            x = model.step(x, u, scenario.dt)
            states.append(x.copy())
        runs.append(np.array(states))
    np.testing.assert_allclose(runs[0], runs[1], rtol=0.0, atol=1e-8)
    # every QP of the first run solved by the kernel itself (the cold start's several)
    assert len(kernel_statuses) >= 120 and set(kernel_statuses) == {box_qp.SOLVED}


@pytest.mark.parametrize("failure", [box_qp.MAX_ITER, box_qp.NOT_CONVEX, box_qp.NON_FINITE])
@pytest.mark.parametrize("name", ["circle", "supply-circle"])  # the supply vessel: unit scaling
def test_daqp_takes_over_a_qp_the_kernel_did_not_solve(name, failure, monkeypatch, layers_path):
    """Whatever the kernel's failure, DAQP solves the same QP in the same call: the run is
    DAQP's own, and each QP's iterations are the kernel's 7 plus DAQP's."""
    scenario = rti_mpc.load_scenario(name).with_solver(backend="daqp")
    runs = {}
    for kernel in ("off", "failing"):
        if kernel == "failing":
            monkeypatch.setattr(daqp_backend.box_qp, "box_feedback_bound",
                                lambda *args: (failure, 7))
        controller = rti_mpc.Controller.from_scenario(scenario)
        backend = controller.tracker.core.backend
        assert backend.box and backend._unit == (name == "supply-circle")
        backend.box = kernel == "failing"
        model, info = controller.tracker.model, controller.tracker.info
        x = np.array(scenario.initial_state, dtype=float)
        commands, iterations = [], []
        for n in range(40):
            commands.append(controller.step(x, n * scenario.dt).copy())
            assert info.status is SolverStatus.SOLVED and not info.fallback
            iterations.append(info.iterations - (7 * info.qp_count if kernel == "failing" else 0))
            x = model.step(x, commands[-1], scenario.dt)
        runs[kernel] = np.array(commands), iterations
    np.testing.assert_array_equal(runs["failing"][0], runs["off"][0])
    assert runs["failing"][1] == runs["off"][1]
