"""The numba-filled QP (``RtiCore.qp_matrices``) against a dense numpy assembly.

``dense_qp`` builds P, q, A, l, u and the constant from the problem statement
(residuals and their Jacobians); the library's fixed-pattern QP must equal it to
1e-10 relative to each array's magnitude, at random linearisation points.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from dense_qp import DenseQp, nearest_point, replanner_qp, tracker_qp
from reference_nlp import ReplannerProblem, TrackerProblem, replanner_cost, tracker_cost
from reference_nlp import rollout as ref_rollout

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
)
from rti_mpc import _kernels as K

RTOL = 1e-10
SEEDS = (0, 1, 2)


# --------------------------------------------------------------------------- helpers


def full_symmetric(P) -> np.ndarray:
    """The full Hessian from its upper triangle."""
    U = P.toarray()
    assert np.all(np.tril(U, -1) == 0.0), "P must hold the upper triangle only"
    return U + U.T - np.diag(np.diag(U))

def _model_at_linearisation(layer, ref, x_lin, w_lin, x0, nu_prev) -> float:
    """The layer's QP objective plus constant, evaluated at its linearisation point."""
    layer.cost.reference[:] = ref
    layer.core.x_lin[:] = x_lin
    layer.core.w_lin[:] = w_lin
    P, q, _, _, _, constant = layer.core.qp_matrices(layer.cost, x0, nu_prev)
    z = np.concatenate([x_lin.ravel(), w_lin.ravel()])
    return constant + 0.5 * z @ full_symmetric(P) @ z + q @ z



def assert_close(name: str, actual: np.ndarray, expected: np.ndarray, rtol: float = RTOL) -> None:
    """|actual - expected| <= rtol * max(1, max|expected|); +-1e30 entries must match exactly."""
    actual, expected = np.asarray(actual, float), np.asarray(expected, float)
    assert actual.shape == expected.shape, f"{name}: shape {actual.shape} != {expected.shape}"
    huge = np.abs(expected) >= 1e29
    assert np.array_equal(actual[huge], expected[huge]), f"{name}: infinite bounds differ"
    assert np.all(np.abs(actual[~huge]) < 1e29), f"{name}: unexpected infinite entries"
    finite_e = expected[~huge]
    scale = max(1.0, float(np.max(np.abs(finite_e), initial=0.0)))
    err = float(np.max(np.abs(actual[~huge] - finite_e), initial=0.0))
    assert err <= rtol * scale, f"{name}: max error {err:.3e} > {rtol:.0e} * {scale:.3e}"


def compare_qp(core, cost, dense: DenseQp, x0, nu_prev, rng) -> tuple:
    P, q, A, lower, upper, constant = core.qp_matrices(cost, x0, nu_prev)
    H = full_symmetric(P)
    assert_close("P", H, dense.H)
    assert_close("q", q, dense.q)
    assert_close("A", A.toarray(), dense.A)
    assert_close("l", lower, dense.l)
    assert_close("u", upper, dense.u)
    zbar = dense.zbar
    # the constant: the QP objective plus the constant is the NLP cost at zbar ...
    scale = max(1.0, abs(dense.cost_at_zbar))
    model_at_zbar = constant + 0.5 * zbar @ H @ zbar + q @ zbar
    assert abs(model_at_zbar - dense.cost_at_zbar) <= RTOL * scale * 10
    assert abs(constant - dense.constant) <= RTOL * max(1.0, abs(dense.constant)) * 10
    # ... and the Gauss-Newton model ||r + Jr (z - zbar)||^2 + slack cost away from it
    for _ in range(3):
        z = zbar + rng.normal(size=zbar.size)
        lin = dense.residual + dense.jacobian @ (z - zbar)
        expected = float(lin @ lin)
        slack = z[core.qp.slack_offset:]
        solver = core.solver_settings
        expected += float(solver.slack_weight * slack @ slack)
        expected += float(solver.slack_weight_linear * slack.sum())
        got = constant + 0.5 * z @ H @ z + q @ z
        assert abs(got - expected) <= 1e-9 * max(1.0, abs(expected))
    return P, A


def random_headings(rng, n, turns=3):
    return rng.uniform(-math.pi, math.pi, n) + 2 * math.pi * rng.integers(-turns, turns + 1, n)


# --------------------------------------------------------------------------- tracker

TRACKER_CASES = [
    # N, Nc, limits, R_delta, input_regularization
    pytest.param(9, 2, Limits(8, 8, 1), (0.0, 0.0, 0.0), 0.0, id="paper"),
    pytest.param(9, 1, Limits(2, 1, 0.5, du=3.0, dr=2.0), (0.1, 0.2, 0.3), 0.0,
                 id="Nc1-partial-rates"),
    pytest.param(6, 6, Limits(1, 1, 1, du=1, dv=2, dr=3), (0.3, 0.3, 3.0), 0.5, id="NcNp-rates-lm"),
    pytest.param(1, 1, Limits(3, 2, 1, dv=5.0), (1.0, 0.0, 0.5), 1e-3, id="N1"),
    pytest.param(12, 12, Limits(8, 8, 1), (0.05, 0.05, 0.05), 2.0, id="N12-lm"),
    pytest.param(5, 3, Limits(0.5, 0.5, 0.2), (0.0, 0.0, 0.0), 0.1, id="tight-box"),
]


def make_tracker(N, Nc, limits, r_delta, lm, rng):
    settings = TrackerSettings(
        horizon=N, control_horizon=Nc, dt=float(rng.choice([0.05, 0.1])), limits=limits,
        Q=tuple(rng.uniform(0.5, 20.0, 3)), Q_terminal=tuple(rng.uniform(0.5, 20.0, 3)),
        R=tuple(rng.uniform(0.001, 0.5, 3)), R_delta=r_delta,
        solver=SolverSettings(input_regularization=lm),
    )
    return settings, Tracker(settings)


def random_tracker_point(rng, N, Nc):
    ref = rng.normal(size=(N + 1, 3)) * 2.0
    ref[:, 2] = random_headings(rng, N + 1)
    x_lin = ref + rng.normal(size=(N + 1, 3))
    x_lin[:, 2] = random_headings(rng, N + 1)  # several turns away from the reference
    w_lin = rng.normal(size=(Nc, 3)) * 2.0
    x0 = rng.normal(size=3)
    x0[2] = random_headings(rng, 1)[0]
    nu_prev = rng.normal(size=3)
    return ref, x_lin, w_lin, x0, nu_prev


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("N, Nc, limits, r_delta, lm", TRACKER_CASES)
def test_tracker_qp_matches_dense(seed, N, Nc, limits, r_delta, lm):
    rng = np.random.default_rng(100 + seed)
    settings, tracker = make_tracker(N, Nc, limits, r_delta, lm, rng)
    ref, x_lin, w_lin, x0, nu_prev = random_tracker_point(rng, N, Nc)
    tracker.cost.reference[:] = ref
    tracker.core.x_lin[:] = x_lin
    tracker.core.w_lin[:] = w_lin
    dense = tracker_qp(settings, ref, x_lin, w_lin, x0, nu_prev)
    n_rate = 3 * Nc if limits.has_rate_limits else 0
    assert dense.A.shape == (3 + 3 * N + 3 * Nc + n_rate, 3 * (N + 1) + 3 * Nc)
    compare_qp(tracker.core, tracker.cost, dense, x0, nu_prev, rng)


@pytest.mark.parametrize("seed", SEEDS)
def test_tracker_cost_at_rollout_matches_reference_nlp(seed):
    """On a rolled-out linearisation point, the model's value is the reference NLP cost."""
    rng = np.random.default_rng(200 + seed)
    N, Nc = 8, 3
    settings, tracker = make_tracker(N, Nc, Limits(8, 8, 1), (0.2, 0.1, 0.4), 0.0, rng)
    ref, _, w_lin, x0, nu_prev = random_tracker_point(rng, N, Nc)
    x_lin = ref_rollout(x0, w_lin, N, settings.dt)
    problem = TrackerProblem(
        eta0=x0, ref=ref, N=N, Nc=Nc, dt=settings.dt, Q=settings.Q, Q0=settings.Q_terminal,
        R=settings.R, Rd=settings.R_delta, nu_prev=nu_prev, ubound=settings.limits.upper,
    )
    expected = tracker_cost(w_lin, problem)
    got = _model_at_linearisation(tracker, ref, x_lin, w_lin, x0, nu_prev)
    assert abs(got - expected) <= 1e-10 * max(1.0, abs(expected))


# ------------------------------------------------------------------------- re-planner

HULL = 0.1
OBSTACLE_SETS = {
    "none": [],
    "point": [PointObstacle((0.4, 0.3))],
    "mixed": [
        PointObstacle((0.4, 0.3)),
        SegmentObstacle((-1.0, 0.6), (1.2, 0.9)),
        CircleObstacle((0.6, -0.5), 0.3),
        SegmentObstacle((-0.8, -1.2), (-0.8, -0.4)),
        PointObstacle((6.0, 6.0)),  # never in range
    ],
}


def pack(obstacles, hull):
    """(a, b, inflated radius, active) written independently of ``pack_obstacles``."""
    a, b, radius = [], [], []
    for obstacle in obstacles:
        if isinstance(obstacle, PointObstacle):
            a.append(obstacle.position), b.append(obstacle.position), radius.append(hull)
        elif isinstance(obstacle, SegmentObstacle):
            a.append(obstacle.start), b.append(obstacle.end), radius.append(hull)
        else:
            a.append(obstacle.center), b.append(obstacle.center)
            radius.append(obstacle.radius + hull)
    n = len(obstacles)
    return (np.array(a, float).reshape(n, 2), np.array(b, float).reshape(n, 2),
            np.array(radius, float), np.ones(n, dtype=bool))


def clearances(x_lin, packed):
    a, b, radius, _ = packed
    return np.array([[np.hypot(*(p - nearest_point(p, a[o], b[o]))) - radius[o]
                      for o in range(len(radius))] for p in x_lin[1:, :2]])


REPLANNER_CASES = [
    # obstacle set, hard clearance, obstacle range, N, Nc, limits, R_delta, lm
    pytest.param("none", True, 0.5, 9, 2, Limits(8, 8, 1), (0.0, 0.0, 0.0), 0.0, id="none"),
    pytest.param("point", False, 0.5, 9, 2, Limits(8, 8, 1), (0.3, 0.3, 3.0), 0.0, id="point-soft"),
    pytest.param("point", True, math.inf, 7, 7, Limits(2, 2, 1, du=4), (0.1, 0.0, 0.1), 0.3,
                 id="point-hard-inf"),
    pytest.param("mixed", False, 0.5, 9, 1, Limits(8, 8, 1), (0.3, 0.3, 3.0), 0.0, id="mixed-soft"),
    pytest.param("mixed", True, 0.5, 9, 2, Limits(8, 8, 1, dr=10), (0.3, 0.3, 3.0), 1e-2,
                 id="mixed-hard"),
    pytest.param("mixed", True, math.inf, 10, 10, Limits(3, 2, 1), (0.0, 0.0, 0.0), 0.0,
                 id="mixed-hard-inf-NcNp"),
    pytest.param("mixed", True, 1.5, 4, 1, Limits(3, 2, 1, du=1, dv=1, dr=1), (1.0, 1.0, 1.0), 1.0,
                 id="mixed-hard-range1.5-Nc1"),
]


def make_replanner(obstacle_set, hard, obstacle_range, N, Nc, limits, r_delta, lm, rng,
                   symmetry_angle=0.0):
    settings = ReplannerSettings(
        horizon=N, control_horizon=Nc, dt=float(rng.choice([0.05, 0.1])), limits=limits,
        Q=tuple(rng.uniform(0.1, 20.0, 3)), R=tuple(rng.uniform(0.001, 0.5, 3)), R_delta=r_delta,
        S_obs=float(rng.uniform(50.0, 300.0)), zeta=float(rng.uniform(0.2, 2.0)),
        obstacle_range=obstacle_range, hard_clearance=hard,
        clearance_margin=float(rng.uniform(0.0, 0.3)), symmetry_angle=symmetry_angle,
        solver=SolverSettings(input_regularization=lm, slack_weight=float(rng.uniform(1e2, 1e4)),
                              slack_weight_linear=float(rng.uniform(0.0, 1e3))),
    )
    obstacles = OBSTACLE_SETS[obstacle_set]
    replanner = Replanner(settings, CircleReference(10.0, 0.5), obstacles, HULL)
    return settings, replanner, pack(obstacles, HULL)


def random_replanner_point(rng, N, Nc):
    ref = rng.normal(size=(N + 1, 3)) * 0.8
    ref[:, 2] = random_headings(rng, N + 1)
    x_lin = rng.normal(size=(N + 1, 3)) * 0.8  # around the obstacles: some in range, some not
    x_lin[:, 2] = random_headings(rng, N + 1)
    w_lin = rng.normal(size=(Nc, 3)) * 2.0
    x0 = rng.normal(size=3)
    nu_prev = rng.normal(size=3)
    return ref, x_lin, w_lin, x0, nu_prev


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("obstacle_set, hard, obstacle_range, N, Nc, limits, r_delta, lm",
                         REPLANNER_CASES)
def test_replanner_qp_matches_dense(seed, obstacle_set, hard, obstacle_range, N, Nc, limits,
                                    r_delta, lm):
    rng = np.random.default_rng(300 + seed)
    settings, replanner, packed = make_replanner(
        obstacle_set, hard, obstacle_range, N, Nc, limits, r_delta, lm, rng)
    ref, x_lin, w_lin, x0, nu_prev = random_replanner_point(rng, N, Nc)
    if obstacle_set == "mixed":
        # the configuration exercises the potential inside, within and beyond range
        d = clearances(x_lin, packed)
        assert np.any((d > 0) & (d < obstacle_range)) and np.any(d >= min(obstacle_range, 5.0))
    replanner.cost.reference[:] = ref
    replanner.core.x_lin[:] = x_lin
    replanner.core.w_lin[:] = w_lin
    dense = replanner_qp(settings, ref, packed, x_lin, w_lin, x0, nu_prev)
    n_obs = len(packed[2])
    n_hs = n_obs if hard else 0
    assert replanner.core.qp.n_rows == n_hs
    assert replanner.core.hs_normals.shape == (N, n_hs, 2)
    assert dense.H.shape[0] == 3 * (N + 1) + 3 * Nc + N * n_hs
    compare_qp(replanner.core, replanner.cost, dense, x0, nu_prev, rng)


def test_replanner_potential_cases_are_exercised():
    """Across the seeds, the mixed set has stages inside an obstacle, in range and out of range."""
    seen = np.zeros(3, dtype=bool)
    for seed in SEEDS:
        rng = np.random.default_rng(300 + seed)
        _, _, packed = make_replanner("mixed", True, 0.5, 9, 2, Limits(8, 8, 1), (0, 0, 0), 0.0,
                                      rng)
        _, x_lin, *_ = random_replanner_point(rng, 9, 2)
        d = clearances(x_lin, packed)
        seen |= [np.any(d <= 0), np.any((d > 0) & (d < 0.5)), np.any(d >= 0.5)]
    assert seen.all(), seen


@pytest.mark.parametrize("seed", SEEDS)
def test_replanner_inactive_obstacle_matches_dense(seed):
    rng = np.random.default_rng(400 + seed)
    settings, replanner, packed = make_replanner(
        "mixed", True, 0.5, 9, 2, Limits(8, 8, 1), (0.3, 0.3, 3.0), 0.0, rng)
    ref, x_lin, w_lin, x0, nu_prev = random_replanner_point(rng, 9, 2)
    for o in (0, 2):
        replanner.set_obstacle_active(o, False)
        packed[3][o] = False
    replanner.cost.reference[:] = ref
    replanner.core.x_lin[:] = x_lin
    replanner.core.w_lin[:] = w_lin
    dense = replanner_qp(settings, ref, packed, x_lin, w_lin, x0, nu_prev)
    compare_qp(replanner.core, replanner.cost, dense, x0, nu_prev, rng)


@pytest.mark.parametrize("seed", SEEDS)
def test_replanner_beside_path_with_default_tilt_angle(seed):
    """Obstacles beside a straight reference: the default symmetry angle must not tilt."""
    rng = np.random.default_rng(500 + seed)
    N, Nc = 9, 2
    settings = ReplannerSettings(horizon=N, control_horizon=Nc, R_delta=(0.3, 0.3, 3.0))
    assert settings.symmetry_angle > 0.0
    obstacles = [PointObstacle((0.2, 0.55)), CircleObstacle((0.3, -0.7), 0.2),
                 SegmentObstacle((-0.2, 0.9), (0.6, 0.8))]
    replanner = Replanner(settings, CircleReference(10.0, 0.5), obstacles, HULL)
    packed = pack(obstacles, HULL)
    ref = np.zeros((N + 1, 3))
    ref[:, 0] = np.linspace(-0.2, 0.6, N + 1)
    x_lin = ref + rng.normal(size=(N + 1, 3)) * [0.05, 0.05, 0.1]
    w_lin = np.array([[1.0, 0.0, 0.0]] * Nc) + rng.normal(size=(Nc, 3)) * 0.1
    x0, nu_prev = x_lin[0].copy(), w_lin[0].copy()
    # precondition: no normal within the symmetry angle of the reverse travel direction
    sin_tilt = math.sin(settings.symmetry_angle)
    for k in range(1, N + 1):
        for o in range(len(obstacles)):
            p = x_lin[k, :2]
            n = p - nearest_point(p, packed[0][o], packed[1][o])
            n /= np.hypot(*n)
            assert not (n[0] < 0.0 and abs(n[1]) < sin_tilt)
    assert np.any(clearances(x_lin, packed) < settings.obstacle_range)
    replanner.cost.reference[:] = ref
    replanner.core.x_lin[:] = x_lin
    replanner.core.w_lin[:] = w_lin
    dense = replanner_qp(settings, ref, packed, x_lin, w_lin, x0, nu_prev)
    compare_qp(replanner.core, replanner.cost, dense, x0, nu_prev, rng)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("obstacle_range", [0.5, math.inf])
def test_replanner_cost_at_rollout_matches_reference_nlp(seed, obstacle_range):
    rng = np.random.default_rng(600 + seed)
    N, Nc = 9, 2
    settings, replanner, packed = make_replanner(
        "mixed", False, obstacle_range, N, Nc, Limits(8, 8, 1), (0.3, 0.3, 3.0), 0.0, rng)
    ref, _, w_lin, x0, nu_prev = random_replanner_point(rng, N, Nc)
    x0[:2] = [0.0, 0.0]
    x_lin = ref_rollout(x0, w_lin, N, settings.dt)
    a, b, rho, _ = packed
    problem = ReplannerProblem(
        eta0=x0, ref=ref, N=N, Nc=Nc, dt=settings.dt, Q=settings.Q, R=settings.R,
        Rd=settings.R_delta, nu_prev=nu_prev, ubound=settings.limits.upper, S=settings.S_obs,
        zeta=settings.zeta, rng=obstacle_range, a=a, b=b, rho=rho,
    )
    expected = replanner_cost(w_lin, problem)
    got = _model_at_linearisation(replanner, ref, x_lin, w_lin, x0, nu_prev)
    assert abs(got - expected) <= 1e-10 * max(1.0, abs(expected))


# ------------------------------------------------------------- the reported objective


def _first_qp_objective(layer, x0, nu_prev):
    """One cold step solving one QP: the reported objective and the solution z."""
    info = layer.core.info
    assert info.status is SolverStatus.SOLVED and info.qp_count == 1, (info.status, info.qp_count)
    assert layer.core.heading_offset == 0.0
    return info.objective, layer.core.qp.z.copy()


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("N, Nc, limits, r_delta, lm", TRACKER_CASES[:3])
def test_tracker_objective_is_the_dense_model_at_the_solution(seed, N, Nc, limits, r_delta, lm):
    """``StepInfo.objective`` (``gauss_newton_value``) is the dense QP's model at the solution.

    A cold core linearises at the measurement holding the last input (x_k = x0,
    w = nu_prev); with one QP
    per step the model is evaluated at that QP's solution, whatever its accuracy.
    """
    rng = np.random.default_rng(900 + seed)
    settings = TrackerSettings(
        horizon=N, control_horizon=Nc, limits=limits, R_delta=r_delta,
        Q=tuple(rng.uniform(0.5, 20.0, 3)), Q_terminal=tuple(rng.uniform(0.5, 20.0, 3)),
        R=tuple(rng.uniform(0.001, 0.5, 3)),
        solver=SolverSettings(input_regularization=lm, first_step_iterations=1),
    )
    tracker = Tracker(settings)
    ref, _, _, x0, nu_prev = random_tracker_point(rng, N, Nc)
    x0[2] = rng.uniform(-3.0, 3.0)  # on the branch the core keeps (offset 0)
    nu_prev = np.clip(nu_prev, -limits.upper, limits.upper)  # feasible rate rows
    tracker.step(x0, ref, nu_prev)
    objective, z = _first_qp_objective(tracker, x0, nu_prev)
    dense = tracker_qp(settings, ref, np.tile(x0, (N + 1, 1)), np.tile(nu_prev, (Nc, 1)), x0,
                       nu_prev)
    expected = dense.model(z)
    assert abs(objective - expected) <= 1e-9 * max(1.0, abs(expected)), (objective, expected)


@pytest.mark.parametrize("seed", SEEDS)
@pytest.mark.parametrize("hard", [False, True], ids=["soft", "hard"])
def test_replanner_objective_is_the_dense_model_at_the_solution(seed, hard):
    """As for the tracker, with the obstacle potential and (hard) the slack terms."""
    rng = np.random.default_rng(950 + seed)
    N, Nc = 9, 2
    settings, _, packed = make_replanner(
        "mixed", hard, 0.5, N, Nc, Limits(8, 8, 1), (0.3, 0.3, 3.0), 0.0, rng)
    settings = dataclasses.replace(
        settings, solver=dataclasses.replace(settings.solver, first_step_iterations=1,
                                             max_iter=100000))  # a QP that OSQP solves
    replanner = Replanner(settings, CircleReference(10.0, 0.5), OBSTACLE_SETS["mixed"], HULL)
    # 0.2 m from the point obstacle's hull: inside the potential's range
    angle = rng.uniform(-math.pi, math.pi)
    x0 = np.array([0.4 + 0.3 * math.cos(angle), 0.3 + 0.3 * math.sin(angle),
                   rng.uniform(-3.0, 3.0)])
    nu_prev = rng.normal(size=3)
    replanner.step(x0, 0.0, nu_prev)
    objective, z = _first_qp_objective(replanner, x0, nu_prev)
    ref = replanner.reference.copy()
    dense = replanner_qp(settings, ref, packed, np.tile(x0, (N + 1, 1)), np.tile(nu_prev, (Nc, 1)), x0,
                         nu_prev)
    assert np.any(clearances(np.tile(x0, (N + 1, 1)), packed) < 0.5)  # the potential acts
    expected = dense.model(z)
    assert abs(objective - expected) <= 1e-9 * max(1.0, abs(expected)), (objective, expected)


# -------------------------------------------------------------- dense self-consistency


@pytest.mark.parametrize("seed", SEEDS)
def test_dense_jacobian_matches_finite_differences(seed):
    """The dense assembly's residual Jacobian against central differences of its residuals."""
    rng = np.random.default_rng(700 + seed)
    N, Nc = 5, 2
    settings, _, packed = make_replanner(
        "mixed", True, 1.0, N, Nc, Limits(8, 8, 1), (0.3, 0.3, 3.0), 0.2, rng)
    ref, x_lin, w_lin, x0, nu_prev = random_replanner_point(rng, N, Nc)
    base = replanner_qp(settings, ref, packed, x_lin, w_lin, x0, nu_prev)
    zbar = np.concatenate([x_lin.ravel(), w_lin.ravel()])
    h = 1e-6

    def residual(z):
        out = replanner_qp(settings, ref, packed, z[: 3 * (N + 1)], z[3 * (N + 1):], x0, nu_prev)
        # the Levenberg-Marquardt residual is sqrt(lm)(w - wbar) around the fixed wbar
        lm = settings.solver.input_regularization
        r = out.residual.copy()
        r[-3 * Nc:] = math.sqrt(lm) * (z[3 * (N + 1):] - w_lin.ravel())
        return r

    fd = np.zeros((base.residual.size, zbar.size))
    for i in range(zbar.size):
        e = np.zeros_like(zbar)
        e[i] = h
        fd[:, i] = (residual(zbar + e) - residual(zbar - e)) / (2 * h)
    assert np.max(np.abs(fd - base.jacobian[:, : zbar.size])) <= 1e-6 * max(1.0, np.abs(fd).max())


# ----------------------------------------------------------------------- fixed pattern


def _pattern(matrix):
    return matrix.indices.copy(), matrix.indptr.copy()


@pytest.mark.parametrize("layer", ["tracker", "replanner"])
def test_the_fixed_pattern_holds_every_entry_the_dense_qp_ever_has(layer):
    """OSQP keeps the set-up pattern and silently drops values written outside it, so the
    layout must contain every entry that can be non-zero: the union of the dense
    reference's non-zeros (assembled independently from the problem statement) over
    random and degenerate points must lie inside it."""
    rng = np.random.default_rng(800)
    N, Nc = 9, 3
    if layer == "tracker":
        settings, obj = make_tracker(N, Nc, Limits(2, 1, 1, du=1), (0.1, 0.1, 0.1), 0.1, rng)
        point = random_tracker_point
    else:
        settings, obj, packed = make_replanner(
            "mixed", True, 0.5, N, Nc, Limits(2, 1, 1, du=1), (0.1, 0.1, 0.1), 0.1, rng)
        point = random_replanner_point
    points = [point(rng, N, Nc) for _ in range(6)]
    ref, x_lin, w_lin, x0, nu_prev = point(rng, N, Nc)
    points.append((ref, np.full_like(x_lin, 50.0), np.zeros_like(w_lin), x0, np.zeros(3)))
    layout = obj.core.backend.form.layout
    # an explicit zero is still part of the pattern: mark the stored positions, not values
    P_pat, A_pat = layout.P.copy(), layout.A.copy()
    P_pat.data[:] = 1.0
    A_pat.data[:] = 1.0
    allowed_P, allowed_A = P_pat.toarray() != 0.0, A_pat.toarray() != 0.0
    seen_P = np.zeros_like(allowed_P)
    seen_A = np.zeros_like(allowed_A)
    for ref, x_lin, w_lin, x0, nu_prev in points:
        if layer == "tracker":
            dense = tracker_qp(settings, ref, x_lin, w_lin, x0, nu_prev)
        else:
            dense = replanner_qp(settings, ref, packed, x_lin, w_lin, x0, nu_prev)
        seen_P |= np.triu(dense.H) != 0.0
        seen_A |= dense.A != 0.0
    assert not (seen_P & ~allowed_P).any(), np.argwhere(seen_P & ~allowed_P)[:5]
    assert not (seen_A & ~allowed_A).any(), np.argwhere(seen_A & ~allowed_A)[:5]
    # and the pattern is not trivially everything: the dense QP's structure is sparse
    assert allowed_A.mean() < 0.2


def test_a_model_pattern_that_misses_an_entry_is_caught_by_check_jacobians():
    """The sparse backend keeps only the model's declared Jacobian entries: a pattern that
    leaves out a non-zero entry is reported (as inf) by check_jacobians."""
    from rti_mpc.models import Model, check_jacobians
    from rti_mpc.models.kinematic import kinematic_jacobians, kinematic_step

    narrow = np.array([[1, 0, 0], [0, 1, 1], [0, 0, 1]], dtype=bool)  # drops d x / d psi
    model = Model(
        name="narrow", state_names=("x", "y", "psi"), state_units=("m", "m", "rad"),
        input_names=("u", "v", "r"), input_units=("m/s", "m/s", "rad/s"),
        input_lower=(-1, -1, -1), input_upper=(1, 1, 1), dynamics=kinematic_step,
        jacobians=kinematic_jacobians, a_pattern=narrow,
    )
    assert check_jacobians(model, [0.0, 0.0, 0.3], [1.0, 0.2, 0.1], 0.1) == math.inf


@pytest.mark.parametrize("nx, nu, heading", [(3, 3, 2), (6, 2, 2), (4, 1, -1)])
def test_the_gradient_only_refresh_writes_the_full_kernels_gradients_and_no_hessian(nx, nu,
                                                                                     heading):
    """``stage_gradient`` (a tracker's refresh after a new plan) against
    ``stage_gauss_newton`` without obstacles on the same data: the gradients and the cost
    to the bit (headings far off the reference's branch, so the wrap is exercised), and
    not one write to the Hessians."""
    rng = np.random.default_rng(nx + nu)
    N, Nc = 8, 3
    x_lin, ref = rng.normal(size=(N + 1, nx)), rng.normal(size=(N + 1, nx))
    if heading >= 0:
        x_lin[:, heading] += rng.uniform(-12.0, 12.0, N + 1)
    w_lin = rng.normal(size=(Nc, nu))
    state_weight, input_weight = rng.uniform(0.0, 3.0, (N + 1, nx)), rng.uniform(0.0, 1.0, nu)
    no_obstacles = (np.zeros((N + 1, 0, 2)), np.zeros((N + 1, 0, 2)), np.zeros(0),
                    np.zeros(0, dtype=bool))
    hessian, gradient = np.zeros((N, nx + nu, nx + nu)), np.zeros((N, nx + nu))
    cost = K.stage_gauss_newton(x_lin, w_lin, ref, state_weight, input_weight, heading, 0, 1,
                                -1, -1, *no_obstacles, 0.0, 1.0, math.inf, hessian, gradient)
    untouched = np.full_like(hessian, np.nan)
    refreshed = np.full_like(gradient, 7.0)
    refreshed_cost = K.stage_gradient(x_lin, w_lin, ref, state_weight, input_weight, heading,
                                      untouched, refreshed)
    np.testing.assert_array_equal(refreshed, gradient)
    assert refreshed_cost == cost
    assert np.isnan(untouched).all()
    # both against the tracking cost written out in numpy: sum_k ||x_k - ref_k||^2_W
    # (the heading error wrapped) + ||u_{k-1}||^2_R, and its gradient in [x_k, u_{k-1}]
    error = x_lin[1:] - ref[1:]
    if heading >= 0:
        error[:, heading] = (error[:, heading] + math.pi) % (2.0 * math.pi) - math.pi
    inputs = w_lin[np.minimum(np.arange(N), Nc - 1)]
    expected_cost = np.sum(state_weight[1:] * error**2) + np.sum(input_weight * inputs**2)
    expected_gradient = np.hstack([2.0 * state_weight[1:] * error, 2.0 * input_weight * inputs])
    np.testing.assert_allclose(refreshed, expected_gradient, rtol=1e-12, atol=1e-12)
    assert refreshed_cost == pytest.approx(expected_cost, rel=1e-12)
    # the reference enters linearly: the Hessians were the weights, whatever the reference
    expected = np.zeros_like(hessian)
    for k in range(N):
        expected[k] = np.diag(2.0 * np.concatenate([state_weight[k + 1], input_weight]))
    np.testing.assert_array_equal(hessian, expected)
