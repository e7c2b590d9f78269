"""Property tests: whatever the state, reference, obstacles and limits, the input is safe.

Hypothesis draws states (positions within +-50 m, any heading including many
turns), references (circles of radius 1-20 m with |omega| in 0.05-1 rad/s, or
2-6 random waypoints), obstacle sets (0-6 points, segments and discs anywhere,
including on the vehicle) and limits (0.1-10 m/s, 0.1-3 rad/s, optional rate
bounds). For each example a few closed-loop steps on the Euler plant must return
finite inputs inside the box, and two fresh controllers fed the same sequence
must return bit-identical inputs.

The runs are derandomised (``derandomize=True``, no example database), so CI
sees the same examples every time. Obstacles, reference and limits are fixed at
construction, so a controller is built per drawn example (about 10 ms) and
cached by its inputs; the controllers of the fixed-settings test are built once
per settings combination and reused with ``reset()``. The number of examples
tried per test is written to the terminal at the end of the module.
"""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from functools import lru_cache

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import rti_mpc
from rti_mpc import (
    CircleObstacle,
    CircleReference,
    Controller,
    Limits,
    PointObstacle,
    Replanner,
    SegmentObstacle,
    Tracker,
    TrackerSettings,
    WaypointReference,
)
from rti_mpc.model import euler_step

PROFILE = dict(deadline=None, derandomize=True, database=None, print_blob=True,
               suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                      HealthCheck.data_too_large])
STEPS = 5
EXAMPLES = Counter()
STEPS_RUN = Counter()


@pytest.fixture(scope="module", autouse=True)
def _report_counts(request):
    yield
    reporter = request.config.pluginmanager.get_plugin("terminalreporter")
    capture = request.config.pluginmanager.get_plugin("capturemanager")
    lines = [f"  {name}: {count} examples, {STEPS_RUN[name]} steps"
             for name, count in sorted(EXAMPLES.items())]
    lines.append(f"  total: {sum(EXAMPLES.values())} hypothesis examples, "
                 f"{sum(STEPS_RUN.values())} steps")
    text = "\nhypothesis examples tried (tests/test_properties.py):\n" + "\n".join(lines)
    if reporter is None or capture is None:  # pragma: no cover
        print(text)
        return
    with capture.global_and_fixture_disabled():
        reporter.write_line(text)


def assert_bounded(nu: np.ndarray, limits: Limits) -> None:
    nu = np.asarray(nu)
    assert nu.shape == (3,) and nu.dtype == np.float64
    assert np.all(np.isfinite(nu)), f"non-finite input {nu}"
    assert np.all(np.abs(nu) <= limits.upper), f"input {nu} outside +-{limits.upper}"


# --------------------------------------------------------------------------- strategies

coord = st.floats(-50.0, 50.0, allow_nan=False)
point = st.tuples(coord, coord)
heading = st.one_of(
    st.floats(-math.pi, math.pi),
    st.floats(-1e3, 1e3),
    st.builds(lambda psi, k: psi + 2.0 * math.pi * k, st.floats(-math.pi, math.pi),
              st.integers(-500, 500)),
)
state = st.tuples(coord, coord, heading)


@st.composite
def circle_references(draw):
    omega = draw(st.floats(0.05, 1.0)) * draw(st.sampled_from([1.0, -1.0]))
    return CircleReference(
        radius=draw(st.floats(1.0, 20.0)), omega=omega, center=draw(point),
        psi0=draw(st.floats(-math.pi, math.pi)),
    )


@st.composite
def waypoint_references(draw):
    pts = draw(st.lists(point, min_size=2, max_size=6))
    pts = [p for i, p in enumerate(pts) if i == 0 or p != pts[i - 1]]
    if len(pts) < 2:
        pts.append((pts[0][0] + 1.0, pts[0][1]))
    gaps = draw(st.lists(st.floats(0.1, 20.0), min_size=len(pts) - 1, max_size=len(pts) - 1))
    times = np.concatenate([[draw(st.floats(0.0, 10.0))], gaps]).cumsum()
    return WaypointReference(points=tuple(pts), times=tuple(float(t) for t in times))


references = st.one_of(circle_references(), waypoint_references())


@st.composite
def obstacle_sets(draw, vehicle):
    """0-6 obstacles anywhere; some placed on (or right next to) the vehicle."""
    out = []
    for _ in range(draw(st.integers(0, 6))):
        on_vehicle = draw(st.booleans())
        if on_vehicle:
            offset = draw(st.tuples(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5)))
            where = (vehicle[0] + offset[0], vehicle[1] + offset[1])
        else:
            where = draw(point)
        kind = draw(st.sampled_from(["point", "segment", "zero-segment", "circle"]))
        if kind == "point":
            out.append(PointObstacle(where))
        elif kind == "segment":
            out.append(SegmentObstacle(where, draw(point)))
        elif kind == "zero-segment":
            out.append(SegmentObstacle(where, where))
        else:
            out.append(CircleObstacle(where, draw(st.floats(0.01, 5.0))))
    return tuple(out)


rate = st.one_of(st.none(), st.floats(0.1, 20.0))
limits = st.builds(Limits, u=st.floats(0.1, 10.0), v=st.floats(0.1, 10.0), r=st.floats(0.1, 3.0),
                   du=rate, dv=rate, dr=rate)


@st.composite
def problems(draw):
    """Everything a Controller is built from, plus the start state, time and a scenario."""
    eta0 = draw(state)
    reference = draw(references)
    obstacles = draw(obstacle_sets(eta0))
    lim = draw(limits)
    base = rti_mpc.load_scenario(draw(st.sampled_from(["circle", "polyline"])))
    horizon = draw(st.integers(1, 12))
    mode = draw(st.sampled_from(["time", "path"]))
    if mode == "path":
        goal = tuple(float(v) for v in reference.evaluate(1e4))
        reference = dataclasses.replace(reference, goal=goal)
    replanner = dataclasses.replace(
        base.replanner, limits=lim, horizon=horizon,
        control_horizon=draw(st.integers(1, horizon)), reference=mode,
        hard_clearance=draw(st.booleans()),
    )
    t_horizon = draw(st.integers(1, 12))
    tracker = dataclasses.replace(base.tracker, limits=lim, horizon=t_horizon,
                                  control_horizon=draw(st.integers(1, t_horizon)))
    return dict(reference=reference, obstacles=obstacles, replanner=replanner, tracker=tracker,
                vehicle_radius=draw(st.floats(0.0, 1.0)), eta0=eta0,
                t0=draw(st.floats(0.0, 100.0)), limits=lim)


def build(p) -> Controller:
    return Controller(p["reference"], p["obstacles"], replanner=p["replanner"],
                      tracker=p["tracker"], vehicle_radius=p["vehicle_radius"])


def closed_loop(ctrl: Controller, p, steps: int = STEPS) -> tuple[np.ndarray, np.ndarray]:
    eta = np.array(p["eta0"], dtype=float)
    dt = p["replanner"].dt
    inputs, plans = np.zeros((steps, 3)), []
    for n in range(steps):
        nu = ctrl.step(eta, p["t0"] + n * dt)
        assert_bounded(nu, p["limits"])
        if n == 0:
            event(f"starts inside an obstacle: {ctrl.info.inside_obstacle}")
        if ctrl.info.fallback:
            event("a layer fell back")
        plan = ctrl.plan
        assert np.all(np.isfinite(plan)), f"non-finite plan at step {n}"
        assert not math.isnan(ctrl.info.clearance)
        if p["obstacles"]:
            assert math.isfinite(ctrl.info.clearance)
        inputs[n] = nu
        plans.append(plan.copy())
        eta = euler_step(eta, nu, dt)
    return inputs, np.asarray(plans)


# ----------------------------------------------------------------------------- tests


@settings(max_examples=200, **PROFILE)
@given(problems())
def test_controller_input_is_finite_and_bounded(p):
    EXAMPLES["controller bounded"] += 1
    STEPS_RUN["controller bounded"] += STEPS
    closed_loop(build(p), p)


@settings(max_examples=100, **PROFILE)
@given(problems())
def test_controller_is_deterministic(p):
    """Two fresh controllers, the same sequence: bit-identical inputs and plans."""
    EXAMPLES["controller deterministic"] += 1
    STEPS_RUN["controller deterministic"] += 2 * STEPS
    a_inputs, a_plans = closed_loop(build(p), p)
    b_inputs, b_plans = closed_loop(build(p), p)
    assert np.array_equal(a_inputs, b_inputs)
    assert np.array_equal(a_plans, b_plans)


# A fixed set of settings combinations: built once, reused with reset().
_LIMIT_POOL = (Limits(0.1, 0.1, 0.1), Limits(3.0, 3.0, 1.0), Limits(10.0, 0.5, 3.0),
               Limits(2.0, 2.0, 0.5, du=1.0, dv=1.0, dr=0.5))


@lru_cache(maxsize=None)
def _pooled_controller(name: str, limit_index: int) -> Controller:
    base = rti_mpc.load_scenario(name)
    lim = _LIMIT_POOL[limit_index]
    return Controller(base.reference, base.obstacles,
                      replanner=dataclasses.replace(base.replanner, limits=lim),
                      tracker=dataclasses.replace(base.tracker, limits=lim),
                      vehicle_radius=base.vehicle_radius)


@settings(max_examples=200, **PROFILE)
@given(name=st.sampled_from(["circle", "polyline"]),
       limit_index=st.integers(0, len(_LIMIT_POOL) - 1),
       eta0=state, t0=st.floats(0.0, 1e4),
       jumps=st.lists(st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0),
                                st.floats(-50.0, 50.0)), min_size=STEPS, max_size=STEPS))
def test_reused_controller_with_jumping_measurements(name, limit_index, eta0, t0, jumps):
    """Built once per settings combination, reset per example; the measurement jumps
    (a bad sensor: metres and many turns between samples) and the input stays safe."""
    EXAMPLES["reused controller, jumping state"] += 1
    STEPS_RUN["reused controller, jumping state"] += STEPS
    ctrl = _pooled_controller(name, limit_index)
    ctrl.reset()
    lim = _LIMIT_POOL[limit_index]
    eta = np.array(eta0, dtype=float)
    for n, jump in enumerate(jumps):
        nu = ctrl.step(eta + np.asarray(jump), t0 + n * ctrl.dt)
        assert_bounded(nu, lim)
        assert np.all(np.isfinite(ctrl.plan))
        eta = euler_step(eta, nu, ctrl.dt)


@lru_cache(maxsize=64)
def _tracker(settings_: TrackerSettings) -> Tracker:
    return Tracker(settings_)


tracker_settings = st.builds(
    lambda lim, horizon, ch, rd: TrackerSettings(limits=lim, horizon=horizon,
                                                 control_horizon=min(ch, horizon), R_delta=rd),
    st.sampled_from(_LIMIT_POOL) | limits, st.integers(1, 12), st.integers(1, 12),
    st.sampled_from([(0.0, 0.0, 0.0), (0.3, 0.3, 3.0)]),
)


@settings(max_examples=150, **PROFILE)
@given(data=st.data(), settings_=tracker_settings)
def test_tracker_alone_is_finite_and_bounded(data, settings_):
    EXAMPLES["tracker alone"] += 1
    tracker = _tracker(settings_)
    tracker.reset()
    rows = settings_.horizon + 1
    upper = settings_.limits.upper
    for _ in range(3):
        STEPS_RUN["tracker alone"] += 1
        eta = np.array(data.draw(state))
        plan = np.column_stack([
            data.draw(st.lists(coord, min_size=rows, max_size=rows)),
            data.draw(st.lists(coord, min_size=rows, max_size=rows)),
            data.draw(st.lists(heading, min_size=rows, max_size=rows)),
        ])
        nu_prev = data.draw(st.none() | st.tuples(*(st.floats(-2 * u, 2 * u) for u in upper)))
        u_prev = np.array(tracker._output if nu_prev is None else nu_prev, dtype=float)
        nu = tracker.step(eta, plan, None if nu_prev is None else np.array(nu_prev))
        assert_bounded(nu, settings_.limits)
        assert_solution_within_bounds(tracker.core, settings_.limits, u_prev)
        assert np.all(np.isfinite(tracker.prediction))


@st.composite
def replanner_problems(draw):
    p = draw(problems())
    nu_prev = draw(st.tuples(*(st.floats(-u, u) for u in p["limits"].upper)))
    return p, np.array(nu_prev)


def _replanner(p) -> Replanner:
    return Replanner(p["replanner"], p["reference"], p["obstacles"], p["vehicle_radius"])


def _replanner_steps(p, nu_prev):
    """A few re-planner steps from jumping states; yields (eta, plan) after each."""
    replanner = _replanner(p)
    eta = np.array(p["eta0"], dtype=float)
    for n in range(3):
        plan = replanner.step(eta, p["t0"] + n * p["replanner"].dt, nu_prev)
        yield eta, plan, replanner
        eta = plan[1].copy()  # follow the plan


@settings(max_examples=100, **PROFILE)
@given(replanner_problems())
def test_replanner_alone_plan_is_finite(problem):
    p, nu_prev = problem
    EXAMPLES["replanner alone: finite"] += 1
    N = p["replanner"].horizon
    for eta, plan, replanner in _replanner_steps(p, nu_prev):
        STEPS_RUN["replanner alone: finite"] += 1
        assert plan.shape == (N + 1, 3)
        assert np.all(np.isfinite(plan))
        assert np.all(np.isfinite(replanner.core.w_solution))


def assert_solution_within_bounds(core, limits, u_prev):
    """The backend's own solution (before the layer clips it) respects box and rate band.

    The layers clip the command, so a bounded output proves nothing about the QP:
    this checks the unclipped free inputs, within the iterative solver's accuracy.
    OSQP at its default eps 1e-4 was measured up to 4e-3 outside a 0.1 bound (its
    residuals are checked in scaled units): 1e-2 here; DAQP is held to 1e-6.
    """
    if core.info.fallback:
        return  # a fallback is clipped by construction; tested in test_reliability
    w = core.w_solution
    upper = limits.upper
    tol = (1e-2 if core.backend.name == "osqp" else 1e-6) * max(1.0, float(np.max(upper)))
    assert np.all(np.abs(w) <= upper + tol), f"free inputs {w} outside the box {upper}"
    if limits.has_rate_limits:
        steps = np.diff(np.vstack([u_prev, w]), axis=0)
        band = limits.rate_upper * core.dt
        assert np.all(np.abs(steps) <= band + tol), f"increments {steps} outside {band}"


@settings(max_examples=100, **PROFILE)
@given(replanner_problems())
def test_replanner_solution_respects_the_bounds_before_any_clipping(problem):
    p, nu_prev = problem
    EXAMPLES["replanner alone: unclipped solution bounded"] += 1
    for _, _, replanner in _replanner_steps(p, nu_prev):
        STEPS_RUN["replanner alone: unclipped solution bounded"] += 1
        assert_solution_within_bounds(replanner.core, p["limits"], nu_prev)
