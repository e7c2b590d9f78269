"""Converged iterations against the independent SLSQP reference, QP solver agreement,
warm start and the paper's circle in closed loop."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp
from dense_qp import nearest_point
from reference_nlp import (
    ReplannerProblem,
    TrackerProblem,
    box_bounds,
    constrained_kkt_residual,
    kkt_residual,
    rollout,
    solve,
)

from rti_mpc import (
    CircleObstacle,
    CircleReference,
    Limits,
    PointObstacle,
    Replanner,
    ReplannerSettings,
    SegmentObstacle,
    SolverSettings,
    SolverStatus,
    Tracker,
    TrackerSettings,
    WaypointReference,
    model,
)

CONVERGED = SolverSettings(
    sqp_iterations=50, first_step_iterations=50, eps_abs=1e-9, eps_rel=1e-9,
    max_iter=100000, polishing=True,
)
BACKENDS = ["osqp", "daqp"]


def converged(backend: str) -> SolverSettings:
    """CONVERGED on ``backend`` (DAQP is exact: the OSQP tolerances do not apply)."""
    return dataclasses.replace(CONVERGED, backend=backend)


W_TOL = 1e-4  # library solution vs the SLSQP reference
KKT_TOL = 1e-6  # the reference's KKT residual at the library's solution


# --------------------------------------------------------------------- tracker vs NLP

TRACKER_PROBLEMS = [
    # seed, Nc, limits, R_delta, bounds expected active
    pytest.param(0, 1, Limits(8, 8, 1), (0.0, 0.0, 0.0), False, id="Nc1-free"),
    pytest.param(1, 2, Limits(1.0, 0.5, 0.3), (0.1, 0.1, 0.1), True, id="Nc2-active"),
    pytest.param(2, 3, Limits(8, 8, 1), (0.3, 0.3, 3.0), False, id="Nc3-Rd"),
    pytest.param(4, 9, Limits(0.8, 0.8, 0.5), (0.0, 0.0, 0.0), True, id="NcNp-active"),
    pytest.param(18, 1, Limits(8, 8, 1), (0.0, 0.0, 0.0), True, id="Nc1-active"),
    pytest.param(4, 2, Limits(2, 2, 1), (0.05, 0.1, 0.2), False, id="Nc2-Rd"),
    pytest.param(5, 4, Limits(1.2, 0.2, 1), (1.0, 1.0, 1.0), True, id="Nc4-active-v"),
]


def smooth_plan(rng, eta, N, dt, speed):
    """A smooth feasible-looking trajectory starting near eta (heading on another branch)."""
    plan = np.zeros((N + 1, 3))
    plan[0] = eta + rng.normal(size=3) * [0.1, 0.1, 0.1]
    nu = rng.normal(size=3) * speed
    accel = rng.normal(size=3) * speed * 0.5
    for k in range(N):
        plan[k + 1] = plan[k] + dt * model.rotation(plan[k, 2]) @ (nu + accel * k * dt)
    plan[:, 2] += 2 * math.pi * rng.integers(-2, 3)  # the wrapped error must not care
    return plan


def tracker_problem(settings, eta, plan, nu_prev):
    return TrackerProblem(
        eta0=eta, ref=plan, N=settings.horizon, Nc=settings.control_horizon, dt=settings.dt,
        Q=settings.Q, Q0=settings.Q_terminal, R=settings.R, Rd=settings.R_delta, nu_prev=nu_prev,
        ubound=settings.limits.upper, dmax=settings.limits.rate_upper,
    )


def n_active_bounds(problem, W, tol=1e-7):
    lower, upper = box_bounds(problem)
    w = np.ravel(W)
    return int(np.sum((w <= lower + tol) | (w >= upper - tol)))


def assert_consistent_prediction(core, eta, dt):
    """At convergence the predicted states are the rollout of the free inputs.

    The core works on the heading branch nearest zero; ``heading_offset`` maps back.
    """
    x = rollout(eta, core.w_solution, core.horizon, dt)
    predicted = core.x_solution.copy()
    predicted[:, 2] += core.heading_offset
    assert np.max(np.abs(predicted - x)) <= 1e-8


@pytest.mark.parametrize("seed, Nc, limits, r_delta, active", TRACKER_PROBLEMS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_tracker_converges_to_reference_nlp(seed, Nc, limits, r_delta, active, backend):
    rng = np.random.default_rng(seed)
    settings = TrackerSettings(horizon=9, control_horizon=Nc, limits=limits, R_delta=r_delta,
                               solver=converged(backend))
    eta = np.array([*rng.normal(size=2), rng.uniform(-7.0, 7.0)])
    plan = smooth_plan(rng, eta, settings.horizon, settings.dt, np.array([1.5, 0.5, 0.5]))
    nu_prev = np.clip(rng.normal(size=3) * 0.5, -limits.upper, limits.upper)
    tracker = Tracker(settings)
    tracker.step(eta, plan, nu_prev)
    assert tracker.info.status is SolverStatus.SOLVED and not tracker.info.fallback
    W = tracker.core.w_solution.copy()
    problem = tracker_problem(settings, eta, plan, nu_prev)
    W_ref = solve(problem)
    assert np.max(np.abs(W - W_ref)) <= W_TOL
    assert kkt_residual(problem, W) <= KKT_TOL
    assert (n_active_bounds(problem, W_ref) > 0) == active
    assert_consistent_prediction(tracker.core, eta, settings.dt)


def _two_cycle_problem(solver):
    """A large-residual problem (tight box, Nc = Np) on which undamped Gauss-Newton cycles."""
    rng = np.random.default_rng(3)
    limits = Limits(0.8, 0.8, 0.5)
    settings = TrackerSettings(horizon=9, control_horizon=9, limits=limits, solver=solver)
    eta = np.array([*rng.normal(size=2), rng.uniform(-7.0, 7.0)])
    plan = smooth_plan(rng, eta, settings.horizon, settings.dt, np.array([1.5, 0.5, 0.5]))
    nu_prev = np.clip(rng.normal(size=3) * 0.5, -limits.upper, limits.upper)
    # without increment weights or rate rows the last input only seeds the cold start
    # (w = nu_prev): start from rest, where the undamped iteration cycles
    nu_prev[:] = 0.0
    tracker = Tracker(settings)
    tracker.step(eta, plan, nu_prev)
    problem = tracker_problem(settings, eta, plan, nu_prev)
    return tracker, problem


@pytest.mark.xfail(strict=True, raises=AssertionError, reason=(
    "undamped full-step Gauss-Newton SQP falls into a 2-cycle on this problem: after 50 "
    "and 51 iterations the yaw inputs alternate between two sign patterns, cost 19.8787 / "
    "19.5818 vs the NLP optimum 18.9185, projected-gradient KKT residual 0.46 / 0.38"))
def test_undamped_sqp_converges_on_large_residual_problem():
    tracker, problem = _two_cycle_problem(CONVERGED)
    assert np.max(np.abs(tracker.core.w_solution - solve(problem))) <= W_TOL


def test_input_regularization_removes_the_two_cycle():
    """The LM damping vanishes at a fixed point, so the damped iteration finds the NLP optimum."""
    damped = dataclasses.replace(CONVERGED, input_regularization=0.01)
    tracker, problem = _two_cycle_problem(damped)
    W = tracker.core.w_solution.copy()
    assert np.max(np.abs(W - solve(problem))) <= W_TOL
    assert kkt_residual(problem, W) <= KKT_TOL


@pytest.mark.parametrize("seed, limits", [
    (10, Limits(8, 8, 1, du=2.0, dv=2.0, dr=1.0)),
    (11, Limits(1.0, 1.0, 0.5, du=5.0, dr=3.0)),
])
@pytest.mark.parametrize("backend", BACKENDS)
def test_tracker_with_rate_bounds_converges_to_reference_nlp(seed, limits, backend):
    rng = np.random.default_rng(seed)
    settings = TrackerSettings(horizon=9, control_horizon=3, limits=limits,
                               R_delta=(0.01, 0.01, 0.01), solver=converged(backend))
    eta = np.array([*rng.normal(size=2), rng.uniform(-7.0, 7.0)])
    plan = smooth_plan(rng, eta, settings.horizon, settings.dt, np.array([1.5, 0.5, 0.5]))
    nu_prev = np.clip(rng.normal(size=3) * 0.5, -limits.upper, limits.upper)
    tracker = Tracker(settings)
    tracker.step(eta, plan, nu_prev)
    assert tracker.info.status is SolverStatus.SOLVED
    W = tracker.core.w_solution.copy()
    problem = tracker_problem(settings, eta, plan, nu_prev)
    W_ref = solve(problem)
    assert np.max(np.abs(W - W_ref)) <= W_TOL
    stationarity, violation = constrained_kkt_residual(problem, W, active_tol=1e-7)
    assert stationarity <= KKT_TOL and violation <= 1e-8
    # some rate bound is active at the solution
    steps = np.diff(np.vstack([nu_prev, W_ref]), axis=0)
    assert np.any(np.abs(np.abs(steps) - limits.rate_upper * settings.dt) <= 1e-7)


# ------------------------------------------------------------------ re-planner vs NLP

LINE = WaypointReference(((0.0, 0.0), (10.0, 0.0)), (0.0, 10.0))  # 1 m/s along x
HULL = 0.1

REPLANNER_PROBLEMS = [
    # obstacles, hard clearance, margin, symmetry angle, clearance constraint active
    pytest.param([CircleObstacle((0.25, 0.5), 0.1)], False, 0.1, 0.35, None, id="circle-soft"),
    pytest.param([PointObstacle((0.2, -0.35)), SegmentObstacle((0.0, 0.45), (0.5, 0.4))],
                 False, 0.1, 0.35, None, id="point-segment-soft"),
    pytest.param([CircleObstacle((0.25, 0.5), 0.1)], True, 0.1, 0.35, False, id="circle-inactive"),
    pytest.param([SegmentObstacle((0.0, 0.3), (0.6, 0.25))], True, 0.15, 0.35, False,
                 id="segment-inactive"),
    pytest.param([PointObstacle((0.3, -0.25)), SegmentObstacle((0.0, 0.35), (0.5, 0.3))],
                 True, 0.15, 0.35, False, id="two-inactive"),
    pytest.param([CircleObstacle((0.25, 0.25), 0.1)], True, 0.3, 0.35, True, id="circle-active"),
    pytest.param([CircleObstacle((0.25, 0.25), 0.1)], True, 0.3, 0.0, True,
                 id="circle-active-no-tilt"),
]


def pack(obstacles):
    a, b, rho = [], [], []
    for obstacle in obstacles:
        if isinstance(obstacle, CircleObstacle):
            a.append(obstacle.center), b.append(obstacle.center), rho.append(obstacle.radius + HULL)
        elif isinstance(obstacle, PointObstacle):
            a.append(obstacle.position), b.append(obstacle.position), rho.append(HULL)
        else:
            a.append(obstacle.start), b.append(obstacle.end), rho.append(HULL)
    return np.array(a, float), np.array(b, float), np.array(rho, float)


def clearance(x, packed):
    a, b, rho = packed
    return np.array([[np.hypot(*(p - nearest_point(p, a[o], b[o]))) - rho[o]
                      for o in range(len(rho))] for p in x[1:, :2]])


def tilt_would_trigger(x, ref, packed, sin_tilt):
    """Whether any stage's normal lies within the symmetry angle of the reverse travel."""
    a, b, _ = packed
    for k in range(1, x.shape[0]):
        t = ref[k, :2] - ref[k - 1, :2]
        t /= np.hypot(*t)
        for o in range(len(a)):
            p = x[k, :2]
            n = p - nearest_point(p, a[o], b[o])
            n /= np.hypot(*n)
            lateral = -t[1] * n[0] + t[0] * n[1]
            if n @ t < 0.0 and abs(lateral) < sin_tilt:
                return True
    return False


@pytest.mark.parametrize("obstacles, hard, margin, symmetry_angle, active", REPLANNER_PROBLEMS)
@pytest.mark.parametrize("backend", BACKENDS)
def test_replanner_converges_to_reference_nlp(obstacles, hard, margin, symmetry_angle, active, backend):
    rng = np.random.default_rng(len(obstacles) + 10 * int(hard) + int(100 * margin))
    settings = ReplannerSettings(
        R=(0.001, 0.001, 0.001), R_delta=(0.3, 0.3, 3.0), hard_clearance=hard,
        clearance_margin=margin, symmetry_angle=symmetry_angle, solver=converged(backend),
    )
    N, Nc, dt = settings.horizon, settings.control_horizon, settings.dt
    eta = rng.normal(size=3) * [0.03, 0.03, 0.05]
    nu_prev = np.array([1.0, 0.0, 0.0]) + rng.normal(size=3) * 0.1
    replanner = Replanner(settings, LINE, obstacles, HULL)
    plan = replanner.step(eta, 0.0, nu_prev).copy()
    assert replanner.info.status is SolverStatus.SOLVED and not replanner.info.fallback
    W = replanner.core.w_solution.copy()
    ref = replanner.reference.copy()
    np.testing.assert_allclose(ref, LINE.evaluate(dt * np.arange(N + 1)), atol=1e-12)
    packed = pack(obstacles)
    problem = ReplannerProblem(
        eta0=eta, ref=ref, N=N, Nc=Nc, dt=dt, Q=settings.Q, R=settings.R, Rd=settings.R_delta,
        nu_prev=nu_prev, ubound=settings.limits.upper, S=settings.S_obs, zeta=settings.zeta,
        rng=settings.obstacle_range, a=packed[0], b=packed[1], rho=packed[2],
        clearance=hard, margin=margin,
    )
    W_ref = solve(problem)
    # the potential is active: some predicted stage is within range of an obstacle
    d_ref = clearance(rollout(eta, W_ref, N, dt), packed)
    assert np.any(d_ref < settings.obstacle_range)
    assert np.max(np.abs(W - W_ref)) <= W_TOL
    assert_consistent_prediction(replanner.core, eta, dt)
    np.testing.assert_allclose(plan, replanner.core.x_solution, atol=0)
    if not hard:
        assert kkt_residual(problem, W) <= KKT_TOL
        return
    stationarity, violation = constrained_kkt_residual(problem, W, active_tol=1e-7)
    assert stationarity <= KKT_TOL and violation <= 1e-8
    slack = replanner.core.qp.z[replanner.core.qp.slack_offset:]
    assert slack.size == N * len(obstacles)
    assert np.max(np.abs(slack)) <= 1e-8
    margin_left = float(np.min(clearance(replanner.core.x_solution, packed))) - margin
    if active:
        assert abs(margin_left) <= 1e-7
    else:
        assert margin_left >= 1e-3
    assert not tilt_would_trigger(replanner.core.x_solution, ref, packed,
                                  math.sin(symmetry_angle))


# ------------------------------------------------------------ OSQP vs clarabel on a QP


def qp_problem(P, q, A, lo_bound, up_bound):
    """l <= Az <= u as qpsolvers' equality and inequality blocks (full symmetric P)."""
    A = sp.csr_matrix(A)
    eq = lo_bound == up_bound
    up = ~eq & (up_bound < 1e29)
    lo = ~eq & (lo_bound > -1e29)
    G = sp.vstack([A[up], -A[lo]]).tocsc()
    h = np.concatenate([up_bound[up], -lo_bound[lo]])
    full = (P + P.T - sp.diags(P.diagonal())).tocsc()
    return qpsolvers.Problem(full, q, G, h, A[eq].tocsc(), lo_bound[eq])


def random_layer_qp(layer, seed):
    rng = np.random.default_rng(seed)
    if layer == "tracker":
        settings = TrackerSettings(limits=Limits(1.0, 0.5, 0.5, du=5.0), R_delta=(0.1, 0.1, 0.1))
        obj = Tracker(settings)
    else:
        settings = ReplannerSettings(limits=Limits(2.0, 1.0, 0.5, dr=3.0), symmetry_angle=0.0,
                                     R_delta=(0.3, 0.3, 3.0))
        obstacles = [CircleObstacle((0.4, 0.35), 0.1), SegmentObstacle((0.0, -0.4), (0.6, -0.5)),
                     PointObstacle((0.8, 0.1))]
        obj = Replanner(settings, LINE, obstacles, HULL)
    N, Nc = settings.horizon, settings.control_horizon
    ref = np.zeros((N + 1, 3))
    ref[:, 0] = np.linspace(0.0, 0.9, N + 1) + rng.normal(size=N + 1) * 0.05
    ref[:, 2] = rng.normal(size=N + 1) * 0.1
    x_lin = ref + rng.normal(size=(N + 1, 3)) * 0.1
    w_lin = rng.normal(size=(Nc, 3))
    x0 = x_lin[0] + rng.normal(size=3) * 0.05
    nu_prev = np.clip(rng.normal(size=3), -settings.limits.upper, settings.limits.upper)
    obj.cost.reference[:] = ref
    obj.core.x_lin[:] = x_lin
    obj.core.w_lin[:] = w_lin
    return (*obj.core.qp_matrices(obj.cost, x0, nu_prev), obj.core.backend.form.layout)


@pytest.mark.filterwarnings("ignore:The default value of raise_error:PendingDeprecationWarning")
@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("layer", ["tracker", "replanner"])
def test_osqp_and_clarabel_agree_on_the_qp(layer, seed):
    P, q, A, lo, up, _, layout = random_layer_qp(layer, seed)
    problem = qp_problem(P, q, A, lo, up)
    z_osqp = qpsolvers.solve_problem(
        problem, solver="osqp", eps_abs=1e-10, eps_rel=1e-10, max_iter=1000000, polishing=True,
    ).x
    z_clarabel = qpsolvers.solve_problem(problem, solver="clarabel").x
    assert z_osqp is not None and z_clarabel is not None
    scale = max(1.0, float(np.max(np.abs(z_clarabel))))
    assert np.max(np.abs(z_osqp - z_clarabel)) <= 1e-5 * scale
    # both satisfy lo <= Az <= up, and some inequality is active (the QP is not trivial)
    for z in (z_osqp, z_clarabel):
        Az = A @ z
        assert np.all(Az >= lo - 1e-6) and np.all(Az <= up + 1e-6)
    Az = A @ z_clarabel
    active = (lo != up) & ((np.abs(Az - lo) <= 1e-6) | (np.abs(Az - up) <= 1e-6))
    assert np.any(active[layout.input_row : layout.slack_row])  # box, rate or clearance rows


# -------------------------------------------------------------------- closed loops

CIRCLE = CircleReference(10.0, 0.5)
START = np.array([0.0, -5.0, math.pi / 4])


def circle_closed_loop(settings, steps):
    """Tracker on the circle reference with an Euler plant; per-step records."""
    tracker = Tracker(settings)
    dt, N = settings.dt, settings.horizon
    eta = START.copy()
    iterations, inputs, states, statuses = [], [], [], []
    for i in range(steps):
        t = i * dt
        nu = tracker.step(eta, CIRCLE.evaluate(t + dt * np.arange(N + 1))).copy()
        iterations.append(tracker.info.iterations)
        statuses.append(tracker.info.status)
        inputs.append(nu)
        eta = model.euler_step(eta, nu, dt)
        states.append(eta)
    times = dt * np.arange(1, steps + 1)  # the time of each recorded state
    return np.array(iterations), np.array(inputs), np.array(states), times, statuses


def test_warm_start_lowers_osqp_iterations():
    limits = Limits(8, 8, 1)
    warm, *_ = circle_closed_loop(TrackerSettings(limits=limits, solver=SolverSettings()), 200)
    cold, *_ = circle_closed_loop(
        TrackerSettings(limits=limits, solver=SolverSettings(warm_start=False)), 200)
    # measured: about 11.6 vs 34.8 iterations per step
    assert warm[1:].mean() <= 0.75 * cold[1:].mean(), (warm[1:].mean(), cold[1:].mean())


def test_paper_circle_closed_loop():
    # the paper's circle scenario weights (rti_mpc/scenarios/circle.toml): R = 0.001.
    # (With the default R = 0.01 the converged NMPC itself keeps a 0.0143 m offset.)
    settings = TrackerSettings(horizon=9, control_horizon=2, limits=Limits(8, 8, 1),
                               Q=(10, 10, 1), Q_terminal=(10, 10, 1), R=(0.001, 0.001, 0.001))
    _, inputs, states, times, statuses = circle_closed_loop(settings, 400)
    assert all(s is SolverStatus.SOLVED for s in statuses)
    reference = CIRCLE.evaluate(times)
    position_error = np.hypot(*(states[:, :2] - reference[:, :2]).T)
    assert position_error[0] > 1.0  # it starts far off
    assert np.max(position_error[times >= 5.0]) < 0.01
    bound = settings.limits.upper
    assert np.all(np.abs(inputs) <= bound + 1e-9)
    assert np.any(np.abs(inputs) >= bound - 1e-9)  # the bounds are reached on the way in
    psi, psi_d = states[-1, 2], reference[-1, 2]
    assert psi_d > 2 * math.pi + 3.0
    assert abs(model.wrap_angle(psi - psi_d)) < 0.01
    assert abs(psi - psi_d) < 0.01  # and no spurious full turn
    heading_error = model.wrap_angle(states[:, 2] - reference[:, 2])
    assert np.max(np.abs(heading_error[times >= 5.0])) < 0.01
