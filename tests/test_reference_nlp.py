"""Self-tests of the independent reference NLP implementation (tests/reference_nlp.py)."""

import numpy as np
import pytest
from reference_nlp import (
    ReplannerProblem,
    TrackerProblem,
    box_bounds,
    clearance_constraints,
    clearance_constraints_jacobian,
    constrained_kkt_residual,
    gradient,
    kkt_residual,
    rate_constraints,
    rate_constraints_jacobian,
    replanner_cost,
    rollout,
    rollout_sensitivity,
    segment_distance,
    solve,
    tracker_cost,
    wrap,
)

# ---------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------


def central_fd(fun, w, h=1e-6):
    """Central finite differences of a scalar or vector function."""
    w = np.asarray(w, dtype=float)
    f0 = np.atleast_1d(fun(w))
    out = np.zeros((f0.size, w.size))
    for i in range(w.size):
        e = np.zeros_like(w)
        e[i] = h
        out[:, i] = (np.atleast_1d(fun(w + e)) - np.atleast_1d(fun(w - e))) / (2.0 * h)
    return out if f0.size > 1 else out[0]


def random_tracker(rng, N=None, Nc=None, ubound=(2.0, 1.0, 1.0), dmax=None, dt=0.1):
    N = int(rng.integers(2, 20)) if N is None else N
    Nc = int(rng.integers(1, N + 1)) if Nc is None else Nc
    eta0 = rng.normal(size=3)
    W_true = rng.normal(size=(Nc, 3)) * 0.5
    ref = rollout(eta0, W_true, N, dt) + rng.normal(size=(N + 1, 3)) * 0.1
    # multiples of 2 pi on the reference heading must not matter (wrapped error)
    ref[:, 2] += 2.0 * np.pi * rng.integers(-2, 3, size=N + 1)
    return TrackerProblem(
        eta0=eta0,
        ref=ref,
        N=N,
        Nc=Nc,
        dt=dt,
        Q=rng.uniform(0.1, 10.0, 3),
        Q0=rng.uniform(0.1, 10.0, 3),
        R=rng.uniform(0.01, 1.0, 3),
        Rd=rng.uniform(0.01, 1.0, 3),
        nu_prev=rng.normal(size=3) * 0.3,
        ubound=ubound,
        dmax=dmax,
    )


def obstacle_distances(problem, W):
    X = rollout(problem.eta0, W, problem.N, problem.dt)
    return np.array(
        [segment_distance(X[k, :2], problem.a, problem.b)[0] for k in range(1, problem.N + 1)]
    )


def random_replanner(rng, kink_gap=0.05, **overrides):
    """Random re-planner problem and a point W whose cost is smooth near W.

    Obstacles are placed so that no ``dist - rho`` is within ``kink_gap`` of 0
    or of the range ``rng``.
    """
    while True:
        N = int(rng.integers(3, 15))
        Nc = int(rng.integers(1, N + 1))
        dt = 0.2
        eta0 = rng.normal(size=3)
        W = rng.normal(size=(Nc, 3)) * 0.7
        X = rollout(eta0, W, N, dt)
        ref = X + rng.normal(size=(N + 1, 3)) * 0.2
        ref[:, 2] += 2.0 * np.pi * rng.integers(-1, 2, size=N + 1)
        n_obs = int(rng.integers(1, 4))
        centre = X[1:, :2].mean(axis=0)
        a = centre + rng.normal(size=(n_obs, 2)) * 1.5
        b = a.copy()
        seg = rng.random(n_obs) < 0.5  # half of them are segments
        b[seg] += rng.normal(size=(int(seg.sum()), 2))
        rho = rng.uniform(0.1, 0.6, n_obs)
        obstacle_range = float(rng.choice([np.inf, rng.uniform(0.5, 3.0)]))
        params = dict(
            eta0=eta0,
            ref=ref,
            N=N,
            Nc=Nc,
            dt=dt,
            Q=rng.uniform(0.1, 5.0, 3),
            R=rng.uniform(0.01, 1.0, 3),
            Rd=rng.uniform(0.01, 1.0, 3),
            nu_prev=rng.normal(size=3) * 0.3,
            ubound=[3.0, 3.0, 3.0],
            S=rng.uniform(0.5, 5.0),
            zeta=rng.uniform(0.05, 1.0),
            rng=obstacle_range,
            a=a,
            b=b,
            rho=rho,
        )
        params.update(overrides)
        p = ReplannerProblem(**params)
        excess = obstacle_distances(p, W) - p.rho
        if np.min(np.abs(excess)) < kink_gap:
            continue
        if np.isfinite(p.rng) and np.min(np.abs(excess - p.rng)) < kink_gap:
            continue
        # the obstacle term must actually contribute
        if not np.any((excess > 0) & (excess < p.rng)):
            continue
        return p, W.reshape(-1)


# ---------------------------------------------------------------------------
# model
# ---------------------------------------------------------------------------


def test_wrap():
    np.testing.assert_allclose(wrap(np.pi), np.pi)
    np.testing.assert_allclose(wrap(-np.pi), np.pi)
    np.testing.assert_allclose(wrap(3 * np.pi), np.pi)
    np.testing.assert_allclose(wrap(2 * np.pi + 0.3), 0.3)
    np.testing.assert_allclose(wrap(-2 * np.pi - 0.3), -0.3)
    a = np.linspace(-20, 20, 1001)
    w = wrap(a)
    assert np.all(w > -np.pi) and np.all(w <= np.pi)
    np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-12)
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)


def test_rollout_single_euler_step():
    eta0 = np.array([1.0, 2.0, 0.3])
    u, v, r = 0.5, -0.2, 0.1
    dt = 0.1
    X = rollout(eta0, [[u, v, r]], 1, dt)
    c, s = np.cos(0.3), np.sin(0.3)
    expected = [1.0 + dt * (c * u - s * v), 2.0 + dt * (s * u + c * v), 0.3 + dt * r]
    assert X.shape == (2, 3)
    np.testing.assert_allclose(X[0], eta0)
    np.testing.assert_allclose(X[1], expected, rtol=0, atol=1e-15)


def test_rollout_holds_last_input():
    eta0 = np.array([0.0, 0.0, np.pi / 2])
    W = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    X = rollout(eta0, W, 4, 0.5)
    # step 0: heading +y, surge 1 -> +0.5 in y; steps 1..3: sway 1 -> -x
    np.testing.assert_allclose(X[1], [0.0, 0.5, np.pi / 2], atol=1e-15)
    np.testing.assert_allclose(X[4], [-1.5, 0.5, np.pi / 2], atol=1e-14)


def test_rollout_sensitivity_matches_fd():
    rng = np.random.default_rng(3)
    eta0 = rng.normal(size=3)
    W = rng.normal(size=(4, 3))
    X, dX = rollout_sensitivity(eta0, W, 7, 0.2)
    np.testing.assert_allclose(X, rollout(eta0, W, 7, 0.2))
    fd = central_fd(lambda w: rollout(eta0, w, 7, 0.2).reshape(-1), W.reshape(-1))
    np.testing.assert_allclose(dX.reshape(-1, 12), fd, atol=1e-8)


def test_segment_distance():
    a = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 1.0]])
    b = np.array([[2.0, 0.0], [2.0, 0.0], [1.0, 1.0]])
    d, g = segment_distance([1.0, 3.0], a[:1], b[:1])
    np.testing.assert_allclose(d, [3.0])
    np.testing.assert_allclose(g, [[0.0, 1.0]])
    d, g = segment_distance([5.0, 4.0], a, b)  # beyond end b; point obstacle
    np.testing.assert_allclose(d, [5.0, 5.0, 5.0])
    np.testing.assert_allclose(g[0], [0.6, 0.8])
    np.testing.assert_allclose(g[2], [0.8, 0.6])


# ---------------------------------------------------------------------------
# costs
# ---------------------------------------------------------------------------


def test_tracker_cost_by_hand():
    # N = 2, Nc = 1, heading 0, pure surge: x_1 = (dt u, 0, 0), x_2 = (2 dt u, 0, 0)
    dt, u = 0.5, 1.2
    ref = np.array([[0, 0, 0], [0.5, 0.1, 2 * np.pi + 0.2], [1.0, 0.0, -0.1]], dtype=float)
    p = TrackerProblem(
        eta0=[0, 0, 0],
        ref=ref,
        N=2,
        Nc=1,
        dt=dt,
        Q=[1.0, 2.0, 3.0],
        Q0=[4.0, 5.0, 6.0],
        R=[0.1, 0.2, 0.3],
        Rd=[0.7, 0.8, 0.9],
        nu_prev=[1.0, 0.5, 0.0],
        ubound=[5, 5, 5],
    )
    e1 = np.array([0.6 - 0.5, -0.1, -0.2])
    e2 = np.array([1.2 - 1.0, 0.0, 0.1])
    expected = (
        1.0 * e1[0] ** 2
        + 2.0 * e1[1] ** 2
        + 3.0 * e1[2] ** 2
        + 4.0 * e2[0] ** 2
        + 5.0 * e2[1] ** 2
        + 6.0 * e2[2] ** 2
        + 2 * 0.1 * u**2
        + 0.7 * (u - 1.0) ** 2
        + 0.8 * 0.5**2
    )
    assert tracker_cost(np.array([u, 0.0, 0.0]), p) == pytest.approx(expected, rel=1e-14)


def test_tracker_q0_none_means_q():
    rng = np.random.default_rng(11)
    p = random_tracker(rng)
    p_none = TrackerProblem(
        p.eta0, p.ref, p.N, p.Nc, p.dt, p.Q, None, p.R, p.Rd, p.nu_prev, p.ubound
    )
    p_q = TrackerProblem(p.eta0, p.ref, p.N, p.Nc, p.dt, p.Q, p.Q, p.R, p.Rd, p.nu_prev, p.ubound)
    w = rng.normal(size=3 * p.Nc)
    assert tracker_cost(w, p_none) == tracker_cost(w, p_q)


def test_replanner_obstacle_term_by_hand():
    # N = 1: x_1 = (dt u, dt v, dt r); one point obstacle at (2, 0)
    dt, u, v = 1.0, 0.5, 0.2
    S, zeta, obstacle_range, rho = 3.0, 0.2, 2.5, 0.3
    common = dict(
        eta0=[0, 0, 0],
        ref=np.zeros((2, 3)),
        N=1,
        Nc=1,
        dt=dt,
        Q=[0, 0, 0],
        R=[0, 0, 0],
        Rd=[0, 0, 0],
        nu_prev=[u, v, 0.0],
        ubound=[5, 5, 5],
    )
    p = ReplannerProblem(
        **common, S=S, zeta=zeta, rng=obstacle_range, a=[[2.0, 0.0]], b=[[2.0, 0.0]], rho=[rho]
    )
    d = np.hypot(2.0 - u, v) - rho
    g = 1 / np.sqrt(d**2 + zeta) - 1 / np.sqrt(obstacle_range**2 + zeta)
    assert replanner_cost([u, v, 0.0], p) == pytest.approx(S * (u**2 + v**2) * g**2, rel=1e-13)
    # out of range -> zero; infinite range -> no offset
    p_far = ReplannerProblem(
        **common, S=S, zeta=zeta, rng=0.5, a=[[2.0, 0.0]], b=[[2.0, 0.0]], rho=[rho]
    )
    assert replanner_cost([u, v, 0.0], p_far) == 0.0
    p_inf = ReplannerProblem(
        **common, S=S, zeta=zeta, rng=np.inf, a=[[2.0, 0.0]], b=[[2.0, 0.0]], rho=[rho]
    )
    assert replanner_cost([u, v, 0.0], p_inf) == pytest.approx(
        S * (u**2 + v**2) / (d**2 + zeta), rel=1e-13
    )
    # inside the inflated radius d = 0 -> g = 1/sqrt(zeta) - offset
    p_in = ReplannerProblem(
        **common, S=S, zeta=zeta, rng=np.inf, a=[[0.5, 0.0]], b=[[0.5, 0.5]], rho=[rho]
    )
    assert replanner_cost([u, v, 0.0], p_in) == pytest.approx(S * (u**2 + v**2) / zeta, rel=1e-13)


def test_replanner_without_obstacles_equals_tracker_with_q0_q():
    rng = np.random.default_rng(5)
    t = random_tracker(rng)
    r = ReplannerProblem(t.eta0, t.ref, t.N, t.Nc, t.dt, t.Q, t.R, t.Rd, t.nu_prev, t.ubound)
    t.Q0 = t.Q.copy()
    w = rng.normal(size=3 * t.Nc)
    assert replanner_cost(w, r) == pytest.approx(tracker_cost(w, t), rel=1e-14)
    np.testing.assert_allclose(gradient(replanner_cost, w, r), gradient(tracker_cost, w, t))
    np.testing.assert_allclose(solve(r), solve(t), atol=1e-9)


# ---------------------------------------------------------------------------
# gradients and jacobians
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(12))
def test_tracker_gradient_matches_fd(seed):
    rng = np.random.default_rng(seed)
    p = random_tracker(rng)
    w = rng.normal(size=3 * p.Nc)
    g = gradient(tracker_cost, w, p)
    g_fd = central_fd(lambda x: tracker_cost(x, p), w)
    assert np.linalg.norm(g - g_fd) <= 1e-6 * np.linalg.norm(g)


@pytest.mark.parametrize("seed", range(12))
def test_replanner_gradient_matches_fd(seed):
    rng = np.random.default_rng(100 + seed)
    p, w = random_replanner(rng)
    g = gradient(replanner_cost, w, p)
    g_fd = central_fd(lambda x: replanner_cost(x, p), w)
    assert np.linalg.norm(g - g_fd) <= 1e-6 * np.linalg.norm(g)
    # the obstacle term matters in these problems
    p0 = ReplannerProblem(**{**p.__dict__, "S": 0.0})
    assert np.linalg.norm(gradient(replanner_cost, w, p0) - g) > 1e-3 * np.linalg.norm(g)


@pytest.mark.parametrize("seed", range(5))
def test_constraint_jacobians_match_fd(seed):
    rng = np.random.default_rng(200 + seed)
    p, w = random_replanner(rng, clearance=True, margin=0.1, dmax=[0.5, np.inf, 2.0])
    J = clearance_constraints_jacobian(w, p)
    assert J.shape == (p.N * p.rho.size, 3 * p.Nc)
    np.testing.assert_allclose(J, central_fd(lambda x: clearance_constraints(x, p), w), atol=1e-8)
    Jr = rate_constraints_jacobian(w, p)
    assert Jr.shape == (2 * 2 * p.Nc, 3 * p.Nc)  # two finite components, two sides
    np.testing.assert_allclose(Jr, central_fd(lambda x: rate_constraints(x, p), w), atol=1e-8)


def test_rate_constraints_values():
    p = TrackerProblem(
        eta0=[0, 0, 0],
        ref=np.zeros((3, 3)),
        N=2,
        Nc=2,
        dt=0.5,
        Q=[1, 1, 1],
        Q0=None,
        R=[1, 1, 1],
        Rd=[1, 1, 1],
        nu_prev=[1.0, 0.0, 0.0],
        ubound=[2, 2, 2],
        dmax=[0.4, np.inf, np.inf],
    )
    W = np.array([[1.1, 0, 0], [1.5, 0, 0]])
    # |1.1 - 1.0| <= 0.2 and |1.5 - 1.1| <= 0.2 (violated by 0.2)
    np.testing.assert_allclose(rate_constraints(W, p), [0.1, 0.3, -0.2, 0.6], atol=1e-14)


# ---------------------------------------------------------------------------
# solver
# ---------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(10))
def test_tracker_solution_is_stationary(seed):
    rng = np.random.default_rng(300 + seed)
    p = random_tracker(rng, ubound=(1.0, 0.5, 0.6))
    W = solve(p)
    assert W.shape == (p.Nc, 3)
    lower, upper = box_bounds(p)
    assert np.all(W.reshape(-1) >= lower) and np.all(W.reshape(-1) <= upper)
    assert kkt_residual(p, W) < 1e-8
    # a non-optimal point has a large residual
    assert kkt_residual(p, np.zeros((p.Nc, 3))) > 1e-3 or np.allclose(W, 0, atol=1e-3)


def test_solution_independent_of_start():
    rng = np.random.default_rng(7)
    p = random_tracker(rng, N=15, Nc=5)
    W1 = solve(p)
    W2 = solve(p, W0=rng.uniform(-0.3, 0.3, size=(5, 3)))
    np.testing.assert_allclose(W1, W2, atol=1e-7)


def straight_ahead_problem(Nc, nu_prev=(1.0, 0.0, 0.0), R=(0.01, 0.01, 0.01)):
    N, dt = 20, 0.1
    ref = np.zeros((N + 1, 3))
    ref[:, 0] = np.arange(N + 1) * dt  # 1 m/s along +x from the vehicle's position
    return TrackerProblem(
        eta0=[0.0, 0.0, 0.0],
        ref=ref,
        N=N,
        Nc=Nc,
        dt=dt,
        Q=[10.0, 10.0, 1.0],
        Q0=[20.0, 20.0, 2.0],
        R=R,
        Rd=[0.1, 0.1, 0.1],
        nu_prev=nu_prev,
        ubound=[3.0, 2.0, 2.0],
    )


def straight_ahead_surge(p):
    """Exact optimal surge sequence when v = r = 0 (linear least squares)."""
    N, Nc, dt = p.N, p.Nc, p.dt
    idx = np.minimum(np.arange(N), Nc - 1)
    E = np.zeros((N, Nc))  # nu_k = E @ Wu
    E[np.arange(N), idx] = 1.0
    M = dt * np.tril(np.ones((N, N))) @ E  # x_k (k = 1..N) = M @ Wu
    Qx = np.full(N, p.Q[0])
    Qx[-1] = p.Q0[0]
    Dm = np.eye(Nc) - np.eye(Nc, k=-1)
    d0 = np.zeros(Nc)
    d0[0] = p.nu_prev[0]
    target = dt * np.arange(1, N + 1)
    H = M.T @ (Qx[:, None] * M) + p.R[0] * E.T @ E + p.Rd[0] * Dm.T @ Dm
    rhs = M.T @ (Qx * target) + p.Rd[0] * Dm.T @ d0
    return np.linalg.solve(H, rhs)


@pytest.mark.parametrize("Nc", [1, 3, 20])
def test_straight_ahead_reference(Nc):
    p = straight_ahead_problem(Nc)
    W0 = np.random.default_rng(Nc).uniform(-0.2, 0.2, size=(Nc, 3)) + [0.8, 0, 0]
    W = solve(p, W0=W0)
    # v = r = 0 by the y -> -y symmetry; the surge stays close to 1 (exactly 1
    # as R -> 0) and for Nc = 1 it is slightly below 1 because of R
    np.testing.assert_allclose(W[:, 1:], 0.0, atol=1e-7)
    np.testing.assert_allclose(W[:, 0], straight_ahead_surge(p), atol=1e-7)
    assert np.all(np.abs(W[:, 0] - 1.0) < 0.03)
    # the input penalty makes the vehicle lag slightly behind the reference
    X = rollout(p.eta0, W, p.N, p.dt)
    assert -0.01 < X[-1, 0] - p.ref[-1, 0] < 0.0
    if Nc == 1:
        # closed form: u = (A + Rd u_prev) / (A + N R + Rd), A = dt^2 (Qx sum k^2 + Q0x N^2)
        N, dt = p.N, p.dt
        A = dt**2 * (p.Q[0] * np.sum(np.arange(1, N) ** 2) + p.Q0[0] * N**2)
        u = (A + p.Rd[0] * 1.0) / (A + N * p.R[0] + p.Rd[0])
        assert W[0, 0] == pytest.approx(u, abs=1e-8)
        assert 0.99 < W[0, 0] < 1.0
        assert 1 - u == pytest.approx(N * p.R[0] / (A + N * p.R[0] + p.Rd[0]), rel=1e-10)
    # with a negligible input penalty the reference is tracked exactly
    p0 = straight_ahead_problem(Nc, R=(0.0, 0.0, 0.0))
    np.testing.assert_allclose(solve(p0, W0=W0), np.tile([1.0, 0, 0], (Nc, 1)), atol=1e-7)


def test_straight_ahead_starting_from_rest_accelerates():
    p = straight_ahead_problem(20, nu_prev=(0.0, 0.0, 0.0))
    W = solve(p)
    np.testing.assert_allclose(W[:, 1:], 0.0, atol=1e-7)
    np.testing.assert_allclose(W[:, 0], straight_ahead_surge(p), atol=1e-7)
    assert W[0, 0] > 0 and W[0, 0] < W[-1, 0]


def test_rate_bounds_are_respected():
    p = straight_ahead_problem(10, nu_prev=(0.0, 0.0, 0.0))
    p.dmax = np.array([2.0, np.inf, np.inf])  # |du| <= 0.2 per step
    W = solve(p)
    du = np.diff(np.vstack([p.nu_prev, W]), axis=0)
    assert np.all(np.abs(du[:, 0]) <= 0.2 + 1e-10)
    assert np.isclose(du[0, 0], 0.2)  # the bound is active
    stat, viol = constrained_kkt_residual(p, W)
    assert stat < 1e-8 and viol < 1e-10


def straight_through_obstacle(clearance, S, Nc=10):
    N, dt = 20, 0.2
    ref = np.zeros((N + 1, 3))
    ref[:, 0] = np.arange(N + 1) * dt
    return ReplannerProblem(
        eta0=[0.0, 0.0, 0.0],
        ref=ref,
        N=N,
        Nc=Nc,
        dt=dt,
        Q=[1.0, 1.0, 0.1],
        R=[0.1, 0.1, 0.1],
        Rd=[0.5, 0.5, 0.5],
        nu_prev=[1.0, 0.0, 0.0],
        ubound=[1.5, 0.5, 0.8],
        dmax=[0.5, np.inf, 1.0],
        S=S,
        zeta=0.1,
        rng=1.5,
        a=[[2.0, 0.1]],
        b=[[2.5, 0.1]],
        rho=[0.4],
        clearance=clearance,
        margin=0.1,
    )


@pytest.mark.parametrize("Nc", [3, 10])
def test_clearance_constraint_active(Nc):
    free = solve(straight_through_obstacle(clearance=False, S=0.0, Nc=Nc))
    p = straight_through_obstacle(clearance=True, S=0.0, Nc=Nc)
    assert clearance_constraints(free, p).min() < -0.1  # would pass through the obstacle
    W = solve(p)
    c = clearance_constraints(W, p)
    assert c.min() > -1e-10
    assert c.min() < 1e-8  # active
    stat, viol = constrained_kkt_residual(p, W)
    assert stat < 1e-8 and viol < 1e-10


def test_obstacle_penalty_pushes_away():
    p0 = straight_through_obstacle(clearance=False, S=0.0)
    p = straight_through_obstacle(clearance=False, S=0.5)
    d0 = obstacle_distances(p0, solve(p0)).min()
    W = solve(p)
    assert obstacle_distances(p, W).min() > d0 + 0.1
    stat, viol = constrained_kkt_residual(p, W)
    assert stat < 1e-8 and viol < 1e-10


def test_infeasible_problem_raises():
    p = straight_ahead_problem(3, nu_prev=(3.0, 0.0, 0.0))
    p.ubound = np.array([1.0, 1.0, 1.0])
    p.dmax = np.array([0.1, np.inf, np.inf])  # W_0 within 0.01 of 3 but |W_0| <= 1
    with pytest.raises(RuntimeError):
        solve(p)
