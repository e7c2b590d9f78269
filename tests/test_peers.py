"""The benchmark's peer controllers (bench/rti_bench/peers.py) solve rti_mpc's problem and run.

Fast: a 40-step polyline run per available peer, and single-problem checks that
the peers' NLPs are one and the same problem (SLSQP against IPOPT, the CasADi
cost against the numpy cost, rti_mpc converged against IPOPT).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from rti_bench import peers

import rti_mpc
from rti_mpc.model import euler_step

STEPS = 40
# a re-planner problem with both obstacle terms at work: the first obstacle of the
# polyline (5, 2) lies on the path 0.5 m ahead, the vehicle is a little off to its
# right (no symmetric tie between passing left and right)
ETA = np.array([4.5, 1.65, math.pi / 4])
T = 2.0
NU_PREV = np.array([1.0, 0.1, 0.0])


@pytest.fixture(scope="module")
def polyline():
    return rti_mpc.load_scenario("polyline")


def _replanner_problem(scenario, **changes):
    settings = dataclasses.replace(scenario.replanner, **changes)
    problem = peers.LayerProblem.replanner(settings, scenario.obstacles, scenario.vehicle_radius)
    ref = scenario.reference.evaluate(T + problem.dt * np.arange(problem.N + 1))
    return settings, problem, ref


def _available(key):
    for spec, reason in peers.available_peers():
        if spec.key == key:
            return spec, reason
    raise KeyError(key)


@pytest.mark.parametrize("key", [spec.key for spec in peers.PEERS])
def test_peer_closed_loop_inputs_finite_and_bounded(polyline, key):
    spec, reason = _available(key)
    if reason is not None:
        pytest.skip(reason)
    controller = spec.cls(polyline)
    bound = polyline.limits.upper
    eta = np.asarray(polyline.initial_state, dtype=float)
    ref0 = polyline.reference.evaluate(0.0)
    start_error = math.hypot(*(eta[:2] - ref0[:2]))
    for n in range(STEPS):
        nu = controller.step(eta, n * polyline.dt)
        assert nu.shape == (3,)
        assert np.all(np.isfinite(nu)), (n, nu)
        assert np.all(np.abs(nu) <= bound + 1e-9), (n, nu)
        eta = euler_step(eta, nu, polyline.dt)
    assert isinstance(controller.failures, int) and controller.failures >= 0
    # it tracks: the vehicle closed most of its initial gap to the reference
    error = math.hypot(*(eta[:2] - polyline.reference.evaluate(STEPS * polyline.dt)[:2]))
    assert error < 0.5 * start_error


def test_slsqp_gradient_matches_finite_differences(polyline):
    _, problem, ref = _replanner_problem(polyline)
    layer = peers.SlsqpLayer(problem)
    layer._x0, layer._ref, layer._nu_prev = ETA, ref, NU_PREV
    rng = np.random.default_rng(1)
    y = np.concatenate([rng.normal(size=3 * problem.Nc), np.abs(rng.normal(size=problem.n_slack))])
    grad = layer._jac(y)
    h = 1e-6
    fd = np.array([(layer._fun(y + h * e) - layer._fun(y - h * e)) / (2 * h)
                   for e in np.eye(y.size)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-5 * np.abs(grad).max())


def test_slsqp_and_ipopt_agree_on_a_replanner_problem(polyline):
    if _available("ipopt")[1] is not None:
        pytest.skip(_available("ipopt")[1])
    _, problem, ref = _replanner_problem(polyline)
    slsqp = peers.SlsqpLayer(problem, ftol=1e-12, maxiter=500)
    ipopt = peers.CasadiLayer(problem, "ipopt", dict(peers.IPOPT_OPTIONS, **{"ipopt.tol": 1e-10}))
    slsqp.solve(ETA, ref, NU_PREV)
    ipopt.solve(ETA, ref, NU_PREV)
    assert slsqp.last_ok, slsqp.last_status
    assert ipopt.last_ok, ipopt.last_status
    np.testing.assert_allclose(slsqp.W, ipopt.W, atol=1e-4)
    # the obstacle terms matter here: the plan is not the unconstrained one
    clear, _ = peers.clearances(ipopt.X[1:, :2], problem.obs_a, problem.obs_b, problem.obs_radius)
    assert clear.min() == pytest.approx(problem.margin, abs=1e-6)


@pytest.mark.parametrize("layer", ["replanner", "tracker"])
def test_casadi_cost_is_the_numpy_cost(polyline, layer):
    ca = pytest.importorskip("casadi")
    if layer == "replanner":
        _, problem, ref = _replanner_problem(polyline)
    else:
        problem = peers.LayerProblem.tracker(polyline.tracker)
        ref = polyline.reference.evaluate(T + problem.dt * np.arange(problem.N + 1))
    nlp, *_ = peers._casadi_nlp(problem, "single")
    f = ca.Function("f", [nlp["x"], nlp["p"]], [nlp["f"]])
    rng = np.random.default_rng(2)
    for _ in range(5):
        W = rng.uniform(-1, 1, (problem.Nc, 3)) * problem.upper
        S = np.abs(rng.normal(size=(problem.N, problem.n_obs if problem.hard else 0))) * 0.01
        X = peers.rollout(ETA, W, problem.N, problem.dt)
        expected = peers.layer_cost(problem, X, W, S, ref, NU_PREV)
        params = np.concatenate([ETA, ref.ravel(), NU_PREV])
        got = float(f(np.concatenate([W.ravel(), S.ravel()]), params))
        assert got == pytest.approx(expected, rel=1e-9)


def test_rti_mpc_converged_solves_the_peers_problem(polyline):
    """With the dead-ahead tilt off, rti_mpc iterated to convergence is IPOPT's optimum."""
    if _available("ipopt")[1] is not None:
        pytest.skip(_available("ipopt")[1])
    solver = rti_mpc.SolverSettings(sqp_iterations=10, first_step_iterations=60,
                                    eps_abs=1e-8, eps_rel=1e-8, max_iter=50000)
    settings, problem, ref = _replanner_problem(polyline, solver=solver, symmetry_angle=0.0)
    replanner = rti_mpc.Replanner(settings, polyline.reference, polyline.obstacles,
                                  polyline.vehicle_radius)
    plan = replanner.step(ETA, T, NU_PREV).copy()
    ipopt = peers.CasadiLayer(problem, "ipopt", dict(peers.IPOPT_OPTIONS, **{"ipopt.tol": 1e-10}))
    ipopt.solve(ETA, ref, NU_PREV)
    assert ipopt.last_ok, ipopt.last_status
    np.testing.assert_allclose(replanner.core.w_solution, ipopt.W, atol=1e-4)
    np.testing.assert_allclose(plan, ipopt.X, atol=1e-4)
