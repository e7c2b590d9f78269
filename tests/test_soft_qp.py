"""The soft kernel (the dense backend's solver for QPs of simple bounds and soft rows) against references.

- On random strictly convex QPs (hypothesis: 1-12 variables, 0-40 rows, rows that never
  bind, rows repeated and rescaled so that several reach their kinks together, rows of
  the clearance rows' kind, nearly of rank 3 and meeting at one point, every kind of warm
  start) its solution equals that of the same QP written another way, the slacks
  as variables and the rows hard, solved by DAQP at tolerances of 1e-12, to 1e-8 of the
  solution's size; and its objective, computed here in NumPy, is nowhere above that
  solution's (a certificate that needs no solver).
- On badly scaled QPs (rows rescaled by up to 1e6, slack weights up to 1e10, H 1e6 off
  the rows), where eliminating the slacks loses H to rounding, whatever it calls solved
  is the optimum, and otherwise it hands the QP over (a review's counterexample kept).
- Each failure has its status, and a row that cannot bind changes nothing.
- Inside the backend: a re-planner's stage QP without rate limits (simple bounds and
  clearance rows) equals the dense reference QP of ``dense_qp``, with rows at their kinks,
  slacks in use and inputs far from unit size; closed loops through the kernel are the
  loops through DAQP.
- When the kernel stops without a solution, DAQP solves the same QP in the same call.
"""

from __future__ import annotations

import warnings

import daqp
import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from test_backends import (
    HULL,
    LINE,
    _backend_solution,
    _dense_reference,
    _layer,
    _linearise_at,
    _random_point,
)

import rti_mpc
import rti_mpc.backends.daqp_backend as daqp_backend
from rti_mpc import (
    Limits,
    PointObstacle,
    Replanner,
    ReplannerSettings,
    SolverSettings,
)
from rti_mpc._kernels import box_qp, soft_qp
from rti_mpc._kernels.geometry import INF
from rti_mpc.backends import SolverStatus


def _solve(H, f, lower, upper, A, b, quadratic, linear, start, held, max_iter=None):
    n, m = f.shape[0], b.shape[0]
    if max_iter is None:
        max_iter = 5 * (n + m) + 10  # the backend's budget
    v, var_state, row_state = start.copy(), held.copy(), np.zeros(m, dtype=np.int64)
    status, iterations = soft_qp.solve_soft_qp(
        H, f, lower, upper, A, b, quadratic, linear, var_state, row_state, v, np.zeros((n, n)), np.zeros(n),
        np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64), np.zeros((n, n)),
        np.zeros((n, n)), np.zeros((n, n)), np.zeros(n), np.zeros(n), max_iter)
    return status, iterations, v, row_state


def _random_qp(rng, n, m, copies, stages=False):
    root = rng.normal(size=(n, n))
    H = root @ root.T + 0.05 * np.eye(n)
    f = rng.normal(size=n) * 5.0
    lower = -rng.uniform(0.1, 2.0, n)
    upper = rng.uniform(0.1, 2.0, n)
    lower[rng.uniform(size=n) < 0.15] = -INF
    upper[rng.uniform(size=n) < 0.15] = INF
    rows = rng.normal(size=(m, n))
    rhs = rng.normal(size=m) * 1.5
    if stages and m:
        # one obstacle's rows over the horizon: a stage's row is the first's plus its
        # steps (and their sum), a family of rank 3 whose kinks all meet at one point
        first, step, turn = rng.normal(size=(3, n))
        k = np.arange(m)[:, None] / m
        rows = first + k * step + k**2 * turn + 1e-7 * rng.normal(size=(m, n))
        rhs = rows @ rng.uniform(lower.clip(-2.0), upper.clip(max=2.0))
    rhs[rng.uniform(size=m) < 0.1] = -INF  # a row that never binds
    # each row again, rescaled: k a'v >= k b has the same kink, met at the same point
    factors = [1.0] + [rng.uniform(0.5, 2.0) for _ in range(copies - 1)]
    A = np.vstack([rows * k for k in factors])
    b = np.concatenate([np.where(rhs > -INF, rhs * k, -INF) for k in factors])
    quadratic = 10.0 ** rng.uniform(-1.0, 4.0)
    linear = 10.0 ** rng.uniform(-2.0, 3.0) if rng.uniform() < 0.9 else 0.0
    return H, f, lower, upper, A, b, quadratic, linear


def _objective(H, f, A, b, quadratic, linear, v):
    """The QP's objective, the slacks eliminated (independent of either solver), and the
    size of its terms (its rounding's scale)."""
    gap = np.where(b > -INF, b - A @ v, -np.inf) if b.size else np.zeros(0)
    s = np.maximum(gap, 0.0)
    terms = np.array([0.5 * v @ H @ v, f @ v, quadratic * s @ s, linear * s.sum()])
    slope = 2 * quadratic * s.max(initial=0.0) + linear  # the rows' largest weight
    return terms.sum(), np.abs(terms).sum() + np.abs(A @ v).sum() * slope


def _explicit_slacks(H, f, lower, upper, A, b, quadratic, linear, fall_back=False):
    """The same QP with the slacks as variables and the rows hard, by DAQP at 1e-12.

    ``fall_back``: where DAQP fails (badly scaled rows), by Clarabel at 1e-12 instead.
    """
    n, m = f.shape[0], b.shape[0]
    HH = np.zeros((n + m, n + m))
    HH[:n, :n] = H
    HH[n:, n:] = 2.0 * quadratic * np.eye(m)
    rows = np.hstack([A, np.eye(m)])
    bupper = np.concatenate([upper, np.full(2 * m, INF)])
    blower = np.concatenate([lower, np.zeros(m), np.maximum(b, -INF)])
    x, _, exitflag, _ = daqp.solve(HH, np.concatenate([f, np.full(m, linear)]), rows, bupper, blower,
                                   np.zeros(n + 2 * m, dtype=np.int32), primal_tol=1e-12,
                                   dual_tol=1e-12)
    if exitflag not in (1, 2) and fall_back:
        finite = b > -INF
        with warnings.catch_warnings():  # its failure is an answer here: None
            warnings.simplefilter("ignore", UserWarning)
            x = qpsolvers.solve_qp(
                sp.csc_matrix(HH), np.concatenate([f, np.full(m, linear)]),
                sp.csc_matrix(-rows[finite]), -b[finite],
                lb=np.concatenate([np.where(lower > -INF, lower, -np.inf), np.zeros(m)]),
                ub=np.concatenate([np.where(upper < INF, upper, np.inf), np.full(m, np.inf)]),
                solver="clarabel", tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        return None if x is None else np.clip(x[:n], lower, upper)
    assert exitflag in (1, 2)
    return np.clip(x[:n], lower, upper)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 12), st.integers(0, 40), st.integers(1, 3), st.booleans(),
       st.integers(0, 2**32 - 1), st.sampled_from(["cold", "random", "solved"]))
def test_random_soft_qps_equal_the_explicit_slack_qp(n, m, copies, stages, seed, warm):
    rng = np.random.default_rng(seed)
    H, f, lower, upper, A, b, quadratic, linear = _random_qp(rng, n, m, copies, stages)
    expected = _explicit_slacks(H, f, lower, upper, A, b, quadratic, linear)
    held = np.zeros(n, dtype=np.int64)
    start = np.zeros(n)
    if warm == "random":
        held = rng.integers(-1, 2, n)
        start = rng.normal(size=n)
    elif warm == "solved":
        start = expected.copy()
        held[np.isclose(expected, lower, rtol=0.0, atol=1e-12)] = -1
        held[np.isclose(expected, upper, rtol=0.0, atol=1e-12)] = 1
    status, _, v, row_state = _solve(H, f, lower, upper, A, b, quadratic, linear, start, held)
    if stages and status == soft_qp.MAX_ITER:
        # many kinks nearly at one point: the walk over them may spend its budget
        # (0.4 % of these QPs; then DAQP takes the QP over), but never ends elsewhere
        return
    assert status == soft_qp.SOLVED
    scale = max(1.0, float(np.abs(expected).max()))
    assert np.abs(v - expected).max() <= 1e-8 * scale
    assert np.all((lower <= v) & (v <= upper))
    (value, size), (reference, _) = (_objective(H, f, A, b, quadratic, linear, x) for x in (v, expected))
    assert value <= reference + 1e-12 * max(1.0, size)
    # the final states say where each row is
    gap = A @ v - b
    assert np.all(gap[row_state == 2] <= 1e-9 * scale)
    assert np.all(gap[(row_state == 0) & (b > -INF)] >= -1e-9 * scale)
    assert np.all(np.abs(gap[row_state == 1]) <= 1e-9 * scale)


def _badly_scaled_qp(rng, kind, n, m):
    """A QP whose rows or weights are far from the rest's scale (a review's adversarial kinds)."""
    H, f, lower, upper, A, b, quadratic, linear = _random_qp(rng, n, m, 1)
    if kind == "rows":  # each row rescaled by up to 1e6 either way (the same rows)
        k = 10.0 ** rng.uniform(-6.0, 6.0, m)
        A, b = A * k[:, None], np.where(b > -INF, b * k, -INF)
    elif kind == "all rows":  # every row 1e6 larger or smaller than H
        k = 10.0 ** rng.choice([-6.0, 6.0])
        A, b = A * k, np.where(b > -INF, b * k, -INF)
    elif kind == "weight":  # a slack weight of up to 1e10
        quadratic = 10.0 ** rng.uniform(6.0, 10.0)
    elif kind == "H":  # H and f 1e6 larger or smaller than the rows
        k = 10.0 ** rng.choice([-6.0, 6.0])
        H, f = H * k, f * k
    elif kind == "parallel" and m:  # rows nearly parallel, a large linear weight
        base = rng.normal(size=(max(1, m // 6), n))
        A = base[rng.integers(0, base.shape[0], m)] + 10.0 ** rng.uniform(-14, -5) * rng.normal(
            size=(m, n))
        b = A @ rng.uniform(lower.clip(-2.0), upper.clip(max=2.0))
        linear = 10.0 ** rng.uniform(1.0, 3.0)
    return H, f, lower, upper, A, b, quadratic, linear


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["rows", "all rows", "weight", "H", "parallel"]), st.integers(1, 30),
       st.integers(1, 60), st.integers(0, 2**32 - 1))
def test_badly_scaled_soft_qps_are_solved_right_or_handed_to_daqp(kind, n, m, seed):
    """Where the eliminated slacks' terms dwarf H (rows or weights far from its scale), the
    piece's Hessian keeps too little of H to trust: the kernel must then say so (DAQP takes
    the QP) rather than answer. Whatever it calls solved is the optimum."""
    rng = np.random.default_rng(seed)
    H, f, lower, upper, A, b, quadratic, linear = _badly_scaled_qp(rng, kind, n, m)
    status, _, v, _ = _solve(H, f, lower, upper, A, b, quadratic, linear, rng.normal(size=n),
                             rng.integers(-1, 2, n))
    assert status in (soft_qp.SOLVED, soft_qp.DEGENERATE, soft_qp.MAX_ITER, soft_qp.NOT_CONVEX)
    if status != soft_qp.SOLVED:
        return
    expected = _explicit_slacks(H, f, lower, upper, A, b, quadratic, linear, fall_back=True)
    assume(expected is not None)  # neither reference solver copes: nothing to judge by
    (value, size), (reference, _) = (_objective(H, f, A, b, quadratic, linear, x)
                                     for x in (v, expected))
    assert value <= reference + 1e-10 * max(1.0, size)


@pytest.mark.parametrize("linear, f1", [(0.0, 0.0), (1.0, 1e7)])
def test_a_bound_held_with_the_wrong_sign_is_let_go_beside_a_huge_row(linear, f1):
    """A review's counterexample: one row 1e6 times H's scale made every gradient entry's
    tolerance that of the row's variable, and the other variable stayed at its lower bound
    with the wrong sign, "solved" (objective 3.5 where the optimum has 1.5). Now each
    entry has its own, and a row that far above H hands the QP to DAQP; a row 1e3 above
    it the kernel solves."""
    H, f = np.eye(2), np.array([f1, -1.0])
    lower, upper = np.array([-INF, -1.0]), np.array([INF, 1.0])
    for row, status_expected in ((1e6, soft_qp.DEGENERATE), (1e3, soft_qp.SOLVED)):
        A, b = np.array([[row, 0.0]]), np.array([2.0 * row])
        status, _, v, _ = _solve(H, f, lower, upper, A, b, 1.0, linear, np.zeros(2),
                                 np.array([0, -1]))
        assert status == status_expected
        if status == soft_qp.SOLVED:
            assert v[1] == 1.0


def test_the_walk_over_nearly_coincident_kinks_rarely_spends_its_budget():
    rng = np.random.default_rng(5)
    statuses = []
    for _ in range(400):
        n, m = int(rng.integers(1, 13)), int(rng.integers(1, 41))
        H, f, lower, upper, A, b, quadratic, linear = _random_qp(rng, n, m, int(rng.integers(1, 4)), True)
        statuses.append(_solve(H, f, lower, upper, A, b, quadratic, linear, rng.normal(size=n),
                               rng.integers(-1, 2, n))[0])
    assert set(statuses) <= {soft_qp.SOLVED, soft_qp.MAX_ITER}
    assert statuses.count(soft_qp.SOLVED) >= 0.98 * len(statuses)


def test_the_random_qps_put_rows_at_their_kinks_and_in_violation():
    """The property above is not won on easy QPs: across its kind of QP, the solutions hold
    rows at their kinks, violate others and hold bounds."""
    rng = np.random.default_rng(0)
    kinds = set()
    for _ in range(50):
        H, f, lower, upper, A, b, quadratic, linear = _random_qp(rng, 6, 20, 2)
        status, _, v, row_state = _solve(H, f, lower, upper, A, b, quadratic, linear, np.zeros(6),
                                         np.zeros(6, dtype=np.int64))
        assert status == soft_qp.SOLVED
        kinds |= set(row_state.tolist())
        if np.any(np.isclose(v, lower) | np.isclose(v, upper)):
            kinds.add("bound")
    assert kinds == {0, 1, 2, "bound"}


def _small_qp():
    H, f, lower, upper, A, b, quadratic, linear = _random_qp(np.random.default_rng(3), 4, 6, 1)
    return [H, f, lower, upper, A, np.abs(b), quadratic, linear]


@pytest.mark.parametrize("change, status", [
    (lambda p: p[2].__setitem__(1, p[3][1] + 1.0), soft_qp.INFEASIBLE),
    (lambda p: p[1].__setitem__(0, np.nan), soft_qp.NON_FINITE),
    (lambda p: p[4].__setitem__((2, 1), np.inf), soft_qp.NON_FINITE),
    (lambda p: p[5].__setitem__(0, np.nan), soft_qp.NON_FINITE),
    # (no row violated: a violated row's 2 quadratic a a' may make a piece's Hessian convex)
    (lambda p: (p.__setitem__(0, -p[0]), p[5].fill(-INF)), soft_qp.NOT_CONVEX),
])
def test_each_failure_has_its_status(change, status):
    problem = _small_qp()
    change(problem)
    got, _, _, _ = _solve(*problem, np.zeros(4), np.zeros(4, dtype=np.int64))
    assert got == status


def test_an_iteration_budget_too_small_stops_with_max_iter():
    problem = _random_qp(np.random.default_rng(0), 6, 20, 2)
    _, needed, _, _ = _solve(*problem, np.zeros(6), np.zeros(6, dtype=np.int64))
    assert needed > 2
    status, iterations, _, _ = _solve(*problem, np.zeros(6), np.zeros(6, dtype=np.int64),
                                      max_iter=needed - 1)
    assert (status, iterations) == (soft_qp.MAX_ITER, needed - 1)


def test_a_row_that_cannot_bind_changes_nothing():
    H, f, lower, upper, A, b, quadratic, linear = _small_qp()
    status, _, alone, _ = _solve(H, f, lower, upper, A, b, quadratic, linear, np.zeros(4),
                                 np.zeros(4, dtype=np.int64))
    A2 = np.vstack([A, np.ones(4)])
    b2 = np.concatenate([b, [-INF]])
    status2, _, both, rows = _solve(H, f, lower, upper, A2, b2, quadratic, linear, np.zeros(4),
                                    np.zeros(4, dtype=np.int64))
    assert status == status2 == soft_qp.SOLVED and rows[-1] == 0
    np.testing.assert_allclose(both, alone, rtol=0.0, atol=1e-14)


def test_without_rows_it_is_the_box_kernel():
    H, f, lower, upper, _, _, quadratic, linear = _small_qp()
    status, _, v, _ = _solve(H, f, lower, upper, np.zeros((0, 4)), np.zeros(0), quadratic, linear,
                             np.zeros(4), np.zeros(4, dtype=np.int64))
    n = 4
    box_v, state = np.zeros(n), np.zeros(n, dtype=np.int64)
    box_status, _ = box_qp.solve_box_qp(H, f, lower, upper, state, box_v, np.zeros(n),
                                        np.zeros(n), np.zeros(n, dtype=np.int64),
                                        np.zeros((n, n)), 100)
    assert status == box_status == soft_qp.SOLVED
    np.testing.assert_allclose(v, box_v, rtol=0.0, atol=1e-12)


# ------------------------------------------------------------------- inside the backend

def _soft_replanner(scale=1.0, **solver):
    """The backend tests' re-planner without rate limits: bounds and soft clearance rows only.

    ``scale`` multiplies the speed bounds (and divides the yaw rate's): at 200 they lie
    outside [0.01, 100] and the QP is solved in the inputs' bounds (unit scaling).
    """
    return _layer("replanner", "daqp", Limits(2.0 * scale, 1.0 * scale, 0.5 / scale), **solver)


def test_the_backend_takes_the_soft_kernel_exactly_for_bounds_and_soft_rows():
    _, layer, _ = _soft_replanner()
    assert layer.core.backend.soft and not layer.core.backend.box
    rated = Replanner(ReplannerSettings(limits=Limits(2.0, 1.0, 0.5, dr=3.0),
                                        solver=SolverSettings(backend="daqp")), LINE,
                      [PointObstacle((0.8, 0.1))], HULL)
    assert not rated.core.backend.soft  # rate rows are hard general rows: DAQP
    _, timed, _ = _soft_replanner(time_limit=0.01)
    assert not timed.core.backend.soft  # the kernel keeps no time limit
    _, explicit, _ = _soft_replanner(slack_weight=0.0)
    assert not explicit.core.backend.soft  # slacks as variables: hard rows
    scenario = rti_mpc.load_scenario("circle")
    controller = rti_mpc.Controller.from_scenario(scenario.with_solver(backend="daqp"))
    assert controller.replanner.core.backend.soft
    assert not controller.tracker.core.backend.soft  # no rows: the box kernel's
    controller = rti_mpc.Controller.from_scenario(scenario.with_solver(backend="osqp"))
    assert controller.replanner.core.rescue.soft  # OSQP's rescue too


@pytest.mark.parametrize("scale", [1.0, 200.0])
@pytest.mark.parametrize("seed", [0, 1, 2, 3, "inside"])
def test_the_soft_kernel_solves_the_replanners_qp_as_the_dense_reference(
        seed, scale, soft_kernel_statuses):
    settings, layer, obstacles = _soft_replanner(scale)
    assert layer.core.backend._unit == (scale != 1.0)
    ref, x_lin, w_lin, x0, nu_prev = _random_point(settings, layer, 7 if seed == "inside" else seed)
    w_lin *= scale
    nu_prev = np.clip(nu_prev * scale, -settings.limits.upper, settings.limits.upper)
    if seed == "inside":  # inside an inflated obstacle: slacks in use
        x0[:2] = (0.4, 0.33)
        x_lin[:, :2] = x0[:2]
    dense, expected = _dense_reference("replanner", settings, obstacles, ref, x_lin, w_lin, x0,
                                       nu_prev)
    n_states = 3 * (settings.horizon + 1)
    n_z = n_states + 3 * settings.control_horizon
    rows = dense.A @ expected
    clearance = (dense.l > -1e29) & (dense.l != dense.u)
    clearance[: n_z] = False
    if seed == "inside":
        assert expected[n_z:].max() > 1e-3
    else:  # some clearance row or input bound is active: the QP is not its unconstrained one
        at_bound = np.isclose(np.abs(expected[n_states:n_z]),
                              np.tile(settings.limits.upper, settings.control_horizon))
        assert at_bound.any() or np.isclose(rows[clearance], dense.l[clearance], atol=1e-7).any()
    got = _backend_solution(layer, ref, x_lin, w_lin, x0, nu_prev)
    size = max(1.0, float(np.abs(expected).max()))
    assert np.max(np.abs(got - expected)) <= 1e-6 * size
    assert soft_kernel_statuses == [soft_qp.SOLVED]


def _loop(name, soft, steps):
    scenario = rti_mpc.load_scenario(name).with_solver(backend="daqp")
    controller = rti_mpc.Controller.from_scenario(scenario)
    backend = controller.replanner.core.backend
    assert backend.soft
    backend.soft = soft
    model = controller.tracker.model  # the plant: the tracker's own prediction model
    x = np.array(scenario.initial_state, dtype=float)
    states, commands, iterations = [], [], []
    for n in range(steps):
        commands.append(controller.step(x, n * scenario.dt).copy())
        info = controller.replanner.info
        assert info.status is SolverStatus.SOLVED and not info.fallback
        iterations.append(info.iterations)
        x = model.step(x, commands[-1], scenario.dt)
        states.append(x.copy())
    return np.array(states), np.array(commands), iterations


@pytest.mark.parametrize("name, steps", [("circle", 300), ("polyline", 300),
                                         ("otter-circle", 300), ("remus100-polyline", 800)])
def test_a_closed_loop_through_the_soft_kernel_is_the_loop_through_daqp(
        name, steps, soft_kernel_statuses):
    """The re-planners' QPs by the kernel or by DAQP: the same loop up to the solvers'
    rounding. (The REMUS run stops at 80 s: past its goal, where it cannot stop below
    1 m/s, its loop grows a rounding difference tenfold every 0.3 s, whoever solves.)"""
    by_kernel, _, _ = _loop(name, True, steps)
    assert len(soft_kernel_statuses) >= steps // 3
    assert set(soft_kernel_statuses) == {soft_qp.SOLVED}
    by_daqp, _, _ = _loop(name, False, steps)
    np.testing.assert_allclose(by_kernel, by_daqp, rtol=0.0, atol=1e-8)


@pytest.mark.parametrize("failure", [soft_qp.MAX_ITER, soft_qp.NOT_CONVEX, soft_qp.NON_FINITE,
                                     soft_qp.DEGENERATE, soft_qp.UNSUPPORTED])
def test_daqp_takes_over_a_qp_the_soft_kernel_did_not_solve(failure, monkeypatch, layers_path):
    """Whatever the kernel's failure, DAQP solves the same QP in the same call (the
    preparation left DAQP's matrices out): the run is DAQP's own, and each QP's
    iterations are the kernel's 7 plus DAQP's."""
    _, off_commands, off_iterations = _loop("circle", False, 60)
    monkeypatch.setattr(daqp_backend.soft_qp, "soft_feedback_bound", lambda *args: (failure, 7))
    _, commands, iterations = _loop("circle", True, 60)
    np.testing.assert_array_equal(commands, off_commands)
    assert [i - 7 for i in iterations[1:]] == off_iterations[1:]


def test_a_soft_row_with_an_upper_bound_goes_to_daqp(soft_kernel_statuses):
    """The kernel prices one-sided rows only; a finite upper bound on one is DAQP's."""
    settings, layer, obstacles = _soft_replanner()
    ref, x_lin, w_lin, x0, nu_prev = _random_point(settings, layer, 0)
    _, expected = _dense_reference("replanner", settings, obstacles, ref, x_lin, w_lin, x0,
                                   nu_prev)
    _linearise_at(layer, ref, x_lin, w_lin, x0, nu_prev)
    backend = layer.core.backend
    backend.upper0[backend.first_soft] = 1e3  # never reached, but not the kernel's kind
    assert backend.feedback(False) is SolverStatus.SOLVED
    assert soft_kernel_statuses == [soft_qp.UNSUPPORTED]
    got = layer.core.qp.z
    assert np.max(np.abs(got - expected)) <= 1e-6 * max(1.0, float(np.abs(expected).max()))


def test_the_soft_kernel_reads_no_rows_entry_of_the_warm_start_guess():
    """The soft kernel's guess writes only the bounds' entries of ``sense`` (the rows' states
    come from its start): garbage in the rows' entries changes nothing of its solution,
    iterations or status, and the bounds' entries are written anew."""
    scenario = rti_mpc.load_scenario("circle").with_solver(backend="daqp")
    controller = rti_mpc.Controller.from_scenario(scenario)
    x = np.array(scenario.initial_state, float)
    for n in range(40):  # near the first obstacle: clearance rows in play
        x = controller.tracker.model.step(x, controller.step(x, n * scenario.dt), scenario.dt)
    core = controller.replanner.core
    backend, qp = core.backend, core.qp
    core.prepare(controller.replanner.cost, controller._nu)
    qp.x0[:] = x
    saved = qp.z.copy(), qp.x.copy()
    outcomes = []
    for garbage in (None, 3, 11):
        qp.z[:], qp.x[:] = saved
        if garbage is not None:
            backend.sense[backend.n_var:] = garbage
            backend.sense[: backend.n_var] = -5
        status = backend.feedback(True)
        outcomes.append((status, backend.iterations, qp.z.copy(), qp.x.copy()))
        assert np.all(np.isin(backend.sense[: backend.n_var], [0, 1, 3]))  # written anew
    assert backend.soft and backend.n_var < backend.sense.shape[0]  # rows to spoil
    assert outcomes[0][0] is rti_mpc.SolverStatus.SOLVED
    for status, iterations, z, states in outcomes[1:]:
        assert (status, iterations) == outcomes[0][:2]
        np.testing.assert_array_equal(z, outcomes[0][2])
        np.testing.assert_array_equal(states, outcomes[0][3])
