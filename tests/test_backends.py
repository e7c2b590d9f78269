"""Every QP backend against an independent reference, and the redesign against the first release.

- Each backend's QP solution equals the dense plain-numpy QP of ``dense_qp``
  (assembled from the problem statement, solved by clarabel) within 1e-6, at random
  linearisation points where input bounds, rate rows and soft clearance rows are
  active.
- ``prepare(t)`` then ``feedback(eta)`` gives exactly what ``step(eta, t)`` gives.
- On the OSQP backend with the kinematic model and the first release's settings,
  the built-in closed loops are the first release's (``tests/data``).
"""

from __future__ import annotations

import dataclasses
import math
import types

import dense_qp
import numpy as np
import pytest
import qpsolvers
import scipy.sparse as sp
from closed_loop import phased_loop, simulate

import rti_mpc
import rti_mpc.backends.daqp_backend as daqp_backend
from rti_mpc import (
    CircleObstacle,
    Limits,
    PointObstacle,
    Replanner,
    ReplannerSettings,
    SegmentObstacle,
    SolverSettings,
    Tracker,
    TrackerSettings,
    WaypointReference,
)
from rti_mpc.backends import SolverStatus
from rti_mpc.stage_qp import StageQp

BACKENDS = ["osqp", "daqp", "qpsolvers:clarabel"]
# the iterative backend solves these reference QPs to a tight tolerance; DAQP is exact as it is
ACCURATE = {
    "osqp": dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=200000, polishing=True),
    "daqp": {},
    "qpsolvers:clarabel": {},
}
# clarabel at qpsolvers' default settings (the backend passes none) stops at an
# interior-point gap of about 1e-5 on inputs at their bounds
TOLERANCE = {"osqp": 1e-6, "daqp": 1e-6, "qpsolvers:clarabel": 2e-5}
LINE = WaypointReference(((0.0, 0.0), (10.0, 0.0)), (0.0, 10.0))
HULL = 0.1
RELEASE1 = np.load(__import__("pathlib").Path(__file__).parent / "data" / "release1_closed_loops.npz")


def _layer(kind: str, backend: str, limits: Limits | None = None, **solver_changes):
    """A tracker or a re-planner (with its packed obstacles) of these tests; the re-planner
    has a yaw-rate rate limit unless ``limits`` says otherwise."""
    solver = SolverSettings(backend=backend, **{**ACCURATE[backend], **solver_changes})
    if kind == "tracker":
        settings = TrackerSettings(limits=Limits(1.0, 0.5, 0.5, du=5.0), R_delta=(0.1, 0.1, 0.1),
                                   solver=solver)
        return settings, Tracker(settings), None
    limits = Limits(2.0, 1.0, 0.5, dr=3.0) if limits is None else limits
    settings = ReplannerSettings(limits=limits, symmetry_angle=0.0, R_delta=(0.3, 0.3, 3.0),
                                 solver=solver)
    obstacles = [CircleObstacle((0.4, 0.35), 0.1), SegmentObstacle((0.0, -0.4), (0.6, -0.5)),
                 PointObstacle((0.8, 0.1))]
    layer = Replanner(settings, LINE, obstacles, HULL)
    packed = rti_mpc.pack_obstacles(obstacles, HULL)
    return settings, layer, (packed.a, packed.b, packed.radius, np.ones(packed.count, bool))


def _random_point(settings, layer, seed):
    rng = np.random.default_rng(seed)
    N, Nc = settings.horizon, settings.control_horizon
    ref = np.zeros((N + 1, 3))
    ref[:, 0] = np.linspace(0.0, 0.9, N + 1) + rng.normal(size=N + 1) * 0.05
    ref[:, 2] = rng.normal(size=N + 1) * 0.1
    x_lin = ref + rng.normal(size=(N + 1, 3)) * 0.1
    w_lin = rng.normal(size=(Nc, 3))
    x0 = x_lin[0] + rng.normal(size=3) * 0.05
    nu_prev = np.clip(rng.normal(size=3), -settings.limits.upper, settings.limits.upper)
    return ref, x_lin, w_lin, x0, nu_prev


def _dense_solution(qp: dense_qp.DenseQp) -> np.ndarray:
    A = sp.csr_matrix(qp.A)
    eq = qp.l == qp.u
    up = ~eq & (qp.u < 1e29)
    lo = ~eq & (qp.l > -1e29)
    problem = qpsolvers.Problem(
        sp.csc_matrix(qp.H), qp.q, sp.vstack([A[up], -A[lo]]).tocsc(),
        np.concatenate([qp.u[up], -qp.l[lo]]), A[eq].tocsc(), qp.l[eq],
    )
    solution = qpsolvers.solve_problem(problem, solver="clarabel", tol_feas=1e-12, tol_gap_abs=1e-12,
                                       tol_gap_rel=1e-12)
    assert solution.found
    return solution.x


def _dense_reference(kind, settings, obstacles, ref, x_lin, w_lin, x0, nu_prev):
    """The dense QP of ``dense_qp`` at the point, and its exact solution."""
    if kind == "tracker":
        dense = dense_qp.tracker_qp(settings, ref, x_lin, w_lin, x0, nu_prev)
    else:
        dense = dense_qp.replanner_qp(settings, ref, obstacles, x_lin, w_lin, x0, nu_prev)
    return dense, _dense_solution(dense)


def _linearise_at(layer, ref, x_lin, w_lin, x0, nu_prev):
    """The layer's stage QP at this linearisation point, prepared for its backend's feedback."""
    core = layer.core
    layer.cost.reference[:] = ref
    core.x_lin[:] = x_lin
    core.w_lin[:] = w_lin
    core.qp.u_prev[:] = nu_prev
    core._linearise(layer.cost)
    core.qp.x0[:] = x0


def _backend_solution(layer, ref, x_lin, w_lin, x0, nu_prev):
    """The layer's backend solving the stage QP at this linearisation point (a copy)."""
    _linearise_at(layer, ref, x_lin, w_lin, x0, nu_prev)
    assert layer.core.backend.feedback(False) is SolverStatus.SOLVED
    return layer.core.qp.z.copy()


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
@pytest.mark.parametrize("kind", ["tracker", "replanner"])
@pytest.mark.parametrize("backend", BACKENDS)
def test_backend_solution_equals_the_dense_reference_qp(backend, kind, seed):
    settings, layer, obstacles = _layer(kind, backend)
    point = _random_point(settings, layer, seed)
    dense, expected = _dense_reference(kind, settings, obstacles, *point)
    # the reference QP is not trivial: some box, rate or clearance row is active there
    Az = dense.A @ expected
    inequality = dense.l != dense.u
    active = inequality & ((np.abs(Az - dense.l) < 1e-7) | (np.abs(Az - dense.u) < 1e-7))
    assert active[3 + 3 * settings.horizon:].any()

    got = _backend_solution(layer, *point)
    scale = max(1.0, float(np.abs(expected).max()))
    assert np.max(np.abs(got - expected)) <= TOLERANCE[backend] * scale


def test_backend_soft_rows_become_active_when_the_start_is_inside_an_obstacle():
    # a start inside an inflated obstacle makes the clearance slacks positive: each
    # backend must price them exactly like the dense QP
    for backend in BACKENDS:
        settings, layer, obstacles = _layer("replanner", backend)
        ref, x_lin, w_lin, x0, nu_prev = _random_point(settings, layer, 7)
        x0[:2] = (0.4, 0.33)
        x_lin[:, :2] = x0[:2]
        _, expected = _dense_reference("replanner", settings, obstacles, ref, x_lin, w_lin, x0,
                                       nu_prev)
        n_states = 3 * (settings.horizon + 1) + 3 * settings.control_horizon
        assert expected[n_states:].max() > 1e-3  # slacks in use
        got = _backend_solution(layer, ref, x_lin, w_lin, x0, nu_prev)
        scale = max(1.0, np.abs(expected).max())
        assert np.max(np.abs(got - expected)) <= TOLERANCE[backend] * scale


@pytest.mark.parametrize("name", ["circle", "polyline"])
@pytest.mark.parametrize("backend", ["osqp", "daqp"])
def test_prepare_then_feedback_is_step(backend, name):
    scenario = rti_mpc.load_scenario(name).with_solver(backend=backend)
    scenario = dataclasses.replace(scenario, steps=150)
    np.testing.assert_array_equal(phased_loop(scenario, True)[0], phased_loop(scenario, False)[0])


def test_feedback_without_prepare_is_refused():
    controller = rti_mpc.Controller.from_scenario(rti_mpc.load_scenario("circle"))
    with pytest.raises(RuntimeError, match="prepare"):
        controller.feedback([0.0, -5.0, 0.0])
    controller.prepare(0.0)
    controller.feedback([0.0, -5.0, 0.0])
    with pytest.raises(RuntimeError, match="prepare"):
        controller.feedback([0.0, -5.0, 0.0])


@pytest.mark.parametrize("name", ["circle", "polyline"])
def test_daqp_closed_loop_holds_clearance_without_fallbacks(name):
    scenario = rti_mpc.load_scenario(name).with_solver(backend="daqp")
    result = simulate(scenario)
    assert not result["fallback"].any()
    assert result["clearance"].min() > 0.0
    assert (np.abs(result["inputs"]).max(axis=0) <= scenario.limits.upper + 1e-12).all()


def _first_release(name):
    """The built-in with the first release's formulation: the defaults changed since (the
    memoryless side choice, no Levenberg-Marquardt damping, OSQP in SI units with its
    10 equilibration passes and its own relaxation, 1.6, one QP a sample even where the
    plan stalls) put back."""
    scenario = rti_mpc.load_scenario(name)

    def first(settings, **changes):
        solver = dataclasses.replace(settings.solver, unit_scaling=False, scaling=10,
                                     bound_tolerance=math.inf, relaxation=1.6,
                                     stall_iterations=0)
        return dataclasses.replace(settings, damping=(0.0, 0.0, 0.0), solver=solver, **changes)
    return dataclasses.replace(scenario, replanner=first(scenario.replanner, side_hysteresis=False),
                               tracker=first(scenario.tracker))


def test_polyline_is_the_first_release_closed_loop():
    result = simulate(_first_release("polyline"))
    assert np.max(np.abs(result["states"] - RELEASE1["polyline_states"])) <= 1e-9


def test_circle_is_the_first_release_closed_loop_up_to_the_affine_term_rounding(monkeypatch):
    """The circle differs from the first release only by how c_k is rounded.

    The first release wrote the kinematic model's affine term in closed form
    (``-A02 psi``); the generic core computes ``f(x, u) - A x - B u``, equal up to
    rounding (1e-16 relative). Put the closed form back and the run is the first
    release's to the last bit; with the generic term it stays within 1e-6 m (the
    ADMM solver at its default tolerance and the head-on side choice amplify the
    rounding, measured: 5.8e-7 m).
    """
    generic = simulate(_first_release("circle"))
    assert np.max(np.abs(generic["states"] - RELEASE1["circle_states"])) <= 1e-6

    def closed_form(x, w, dt, c):
        u = w[np.minimum(np.arange(c.shape[0]), w.shape[0] - 1)]
        psi = x[:-1, 2]
        cos, sin = np.cos(psi), np.sin(psi)
        c[:, 0] = -dt * (-sin * u[:, 0] - cos * u[:, 1]) * psi
        c[:, 1] = -dt * (cos * u[:, 0] - sin * u[:, 1]) * psi
        c[:, 2] = 0.0

    original = StageQp.linearise_dynamics
    fused = rti_mpc._kernels.shift_and_linearise_bound
    tables = {}  # the buffer tables the cores build, by their address arrays

    class RecordedTable(rti_mpc._kernels.BufferTable):
        __slots__ = ()

        def __init__(self, layout, *arrays):
            super().__init__(layout, *arrays)
            tables[id(self.addresses)] = self

    def linearise_with_closed_form(self):
        original(self)
        closed_form(self.x, self.w, self.dt, self.dyn_c)

    def fused_with_closed_form(buffers, slack_offset, n_stages, n_rows, h, heading):
        turns = fused(buffers, slack_offset, n_stages, n_rows, h, heading)
        arrays = tables[id(buffers)].arrays  # functions, z, x, w, A, B, c, ...
        closed_form(arrays[2], arrays[3], h, arrays[6])
        return turns

    monkeypatch.setattr(StageQp, "linearise_dynamics", linearise_with_closed_form)
    monkeypatch.setattr(rti_mpc._kernels, "BufferTable", RecordedTable)
    monkeypatch.setattr(rti_mpc._kernels, "shift_and_linearise_bound", fused_with_closed_form)
    exact = simulate(_first_release("circle"))
    np.testing.assert_array_equal(exact["states"], RELEASE1["circle_states"])


@pytest.mark.parametrize("name", ["no-such-solver", ""])
def test_unknown_backends_are_refused_naming_the_field(name):
    with pytest.raises(ValueError, match=r"SolverSettings\.backend"):
        Tracker(TrackerSettings(solver=SolverSettings(backend=f"qpsolvers:{name}")))
    with pytest.raises(ValueError, match=r"SolverSettings\.backend"):
        SolverSettings(backend="gurobi")


def test_each_backend_reports_its_name():
    for backend in BACKENDS:
        tracker = Tracker(TrackerSettings(solver=SolverSettings(backend=backend)))
        plan = np.zeros((10, 3))
        plan[:, 0] = np.linspace(0.0, 0.45, 10)
        nu = tracker.step(np.zeros(3), plan)
        assert tracker.info.backend == backend
        assert tracker.info.status is SolverStatus.SOLVED
        assert math.isfinite(tracker.info.objective)
        assert abs(nu[0] - 1.0) < 0.1


def test_the_osqp_settings_reach_osqp_and_stay_through_a_cold_reset():
    settings = SolverSettings(rho=0.2, relaxation=1.3, eps_abs=1e-5, eps_rel=2e-5, max_iter=77,
                              scaling=3, polishing=True)
    tracker = Tracker(TrackerSettings(solver=settings))
    backend = tracker.core.backend
    for _ in range(2):
        got = backend._solver._solver.get_settings()  # OSQP's own copy
        assert (got.rho, got.alpha, got.eps_abs, got.eps_rel, got.max_iter, got.scaling,
                got.polishing) == (0.2, 1.3, 1e-5, 2e-5, 77, 3, 1)
        # the settings chosen here, not OSQP's defaults (deterministic runs)
        assert (got.adaptive_rho_interval, got.check_termination) == (25, 5)
        old = backend._solver
        backend.reset(cold=True)
        assert backend._solver is not old  # a new OSQP instance, set up anew


@pytest.mark.parametrize("mode, backend", [("time", "daqp"), ("path", "daqp")])
def test_a_repeated_prepare_does_not_shift_twice(mode, backend):
    scenario = rti_mpc.load_scenario("polyline").with_solver(backend=backend)
    scenario = dataclasses.replace(scenario, replanner=dataclasses.replace(scenario.replanner,
                                                                            reference=mode))
    # checked on DAQP, which keeps no state between solves and so repeats itself
    # exactly; the shift logic is the core's, the same for every backend (OSQP re-scales
    # its data on every update, so a second identical update is not a no-op there and
    # its solutions drift apart by up to 1e-2 over 40 steps, a double shift by tenths)
    tolerance = 0.0
    once, twice = (rti_mpc.Controller.from_scenario(scenario) for _ in range(2))
    x = np.array(scenario.initial_state, dtype=float)
    for n in range(40):
        t = n * scenario.dt
        nu = once.step(x, t).copy()
        twice.prepare(t)
        twice.prepare(t)
        np.testing.assert_allclose(twice.feedback(x), nu, rtol=0.0, atol=tolerance)
        x = rti_mpc.model.euler_step(x, nu, scenario.dt)


def _moving_plan(k, horizon=9, dt=0.05):
    """A plan that changes from sample to sample: a weaving line at a varying speed."""
    s = (k + np.arange(horizon + 1)) * dt
    plan = np.zeros((horizon + 1, 3))
    plan[:, 0] = s * (1.0 + 0.3 * math.sin(0.2 * k))
    plan[:, 1] = 0.4 * np.sin(2.0 * s)
    plan[:, 2] = np.arctan2(0.8 * np.cos(2.0 * s), 1.0)
    return plan


def _direct_and_late(settings, steps, plan_follows=False):
    """Two trackers on the same moving plans: one prepared with each sample's plan, one
    prepared with the last plan and given the new one after (``update_plan``; with
    ``plan_follows`` the preparation leaves the linear term to it). Checks each sample's
    input is the same to the bit; yields both after every sample."""
    direct, late = Tracker(settings), Tracker(settings)
    x = np.array([0.0, 0.1, 0.0])
    previous = _moving_plan(0)
    for k in range(steps):
        plan = _moving_plan(k)
        direct.prepare(plan)
        late.prepare(previous, plan_follows=plan_follows)
        late.update_plan(plan)
        nu = direct.feedback(x).copy()
        np.testing.assert_array_equal(late.feedback(x), nu)
        yield direct, late
        previous = plan
        x = rti_mpc.model.euler_step(x, nu, settings.dt)


@pytest.mark.parametrize("plan_follows", [False, True])
@pytest.mark.parametrize("backend, unit_scaling",
                         [(b, False) for b in BACKENDS] + [("osqp", True), ("daqp", True)])
def test_a_plan_given_after_the_preparation_is_the_same_qp(backend, unit_scaling, plan_follows):
    """Preparing with the last plan and taking the new one in through the gradient
    (``update_plan``) gives the very numbers a preparation with the new plan gives, also
    when the preparation leaves the linear term to the update (``plan_follows``)."""
    settings = TrackerSettings(solver=SolverSettings(backend=backend, unit_scaling=unit_scaling))
    for direct, late in _direct_and_late(settings, 60, plan_follows):
        np.testing.assert_array_equal(late.prediction, direct.prediction)
        assert late.info.objective == direct.info.objective


def test_a_preparation_that_waits_for_the_plan_refuses_the_feedback_without_it():
    """``plan_follows`` leaves the linear term unwritten: a feedback without
    ``update_plan`` would solve a stale QP, so it raises; with the update it runs."""
    tracker = Tracker(TrackerSettings(solver=SolverSettings(backend="daqp")))
    x = np.array([0.0, 0.1, 0.0])
    tracker.step(x, _moving_plan(0))
    tracker.prepare(_moving_plan(0), plan_follows=True)
    with pytest.raises(RuntimeError, match="refresh_gradient"):
        tracker.feedback(x)
    tracker.update_plan(_moving_plan(1))
    assert np.all(np.isfinite(tracker.feedback(x)))


@pytest.mark.parametrize("rescue", ["daqp", None])
def test_a_late_plan_through_failed_qps_rescues_fallbacks_and_cold_restarts(rescue):
    """OSQP capped at 4 iterations (it checks termination every 5th) fails every QP: with a
    rescue backend DAQP (capped at 4 too, enough for it here) solves them, without one the
    core falls back and restarts cold every 3rd failure; a plan given after the preparation
    takes each of these paths exactly as a preparation with it."""
    settings = TrackerSettings(solver=SolverSettings(max_iter=4, rescue=rescue,
                                                     max_consecutive_failures=3))
    paths = {"rescued": 0, "fallback": 0}
    with pytest.warns(rti_mpc.RtiMpcWarning):
        for direct, late in _direct_and_late(settings, 40):
            assert (late.info.rescued, late.info.fallback) == (direct.info.rescued,
                                                               direct.info.fallback)
            paths["rescued"] += direct.info.rescued
            paths["fallback"] += direct.info.fallback
    # the paths were taken (else this test would check nothing new)
    assert paths["rescued" if rescue else "fallback"] >= 5


@pytest.mark.parametrize("backend", BACKENDS)
def test_a_cost_without_a_gradient_only_linearisation_is_refreshed_through_linearise(backend):
    """``RtiCore.refresh_gradient`` takes a cost's ``linearise_gradient`` where it has one
    (the tracker's) and its full ``linearise`` otherwise: both make the same QP, to the bit,
    and the same feedback."""
    settings = TrackerSettings(solver=SolverSettings(backend=backend))
    x = np.array([0.0, 0.1, 0.0])
    trackers = Tracker(settings), Tracker(settings)
    for tracker in trackers:
        tracker.step(x, _moving_plan(0))
        tracker.prepare(_moving_plan(0), plan_follows=True)
        tracker.cost.reference[:] = _moving_plan(1)
    full_only = types.SimpleNamespace(linearise=trackers[1].cost.linearise)
    trackers[0].core.refresh_gradient(trackers[0].cost)
    trackers[1].core.refresh_gradient(full_only)
    with_gradient, with_full = (t.core.qp for t in trackers)
    np.testing.assert_array_equal(with_gradient.cost_g, with_full.cost_g)
    np.testing.assert_array_equal(with_gradient.cost_H, with_full.cost_H)
    assert with_gradient.stage_cost == with_full.stage_cost
    np.testing.assert_array_equal(trackers[0].feedback(x), trackers[1].feedback(x))


def test_a_refused_late_plan_keeps_the_prepared_one():
    tracker = Tracker(TrackerSettings())
    plan = _moving_plan(0)
    tracker.prepare(plan)
    bad = plan.copy()
    bad[3, 1] = math.nan
    with pytest.raises(ValueError, match="eta_plan"):
        tracker.update_plan(bad)
    with pytest.raises(ValueError, match="eta_plan"):
        tracker.update_plan(plan[:5])
    np.testing.assert_array_equal(tracker.cost.reference, plan)


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
@pytest.mark.parametrize("kind", ["tracker", "replanner"])
def test_a_backend_in_unit_free_variables_solves_the_same_qp(kind, backend, monkeypatch):
    """With ``unit_scaling`` OSQP and DAQP solve for scaled variables; unscaled, their
    solution is the dense reference's (the scaling is undone exactly, OSQP's duals included;
    the re-planner's rate and soft clearance rows keep their units in DAQP's).

    DAQP scales only inputs whose bounds are far from unit size: these bounds (0.5-2) are
    not, so its range is narrowed here to exercise the scaled path."""
    assert not _layer(kind, "daqp", unit_scaling=True)[1].core.backend._unit
    monkeypatch.setattr(daqp_backend, "_UNIT_RANGE", (10.0, 20.0))
    settings, layer, obstacles = _layer(kind, backend, unit_scaling=True)
    assert layer.core.backend._unit
    for seed in range(3):
        point = _random_point(settings, layer, seed)
        _, expected = _dense_reference(kind, settings, obstacles, *point)
        got = _backend_solution(layer, *point)
        assert np.max(np.abs(got - expected)) <= 1e-6 * max(1.0, np.abs(expected).max())
