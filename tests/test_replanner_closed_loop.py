"""Closed-loop requirements of the re-planner + tracker on the paper's scenarios.

Each scenario (the two shared fixture files, copied into tests/fixtures, and the two
built-ins) is run once
on the Euler plant (``closed_loop.run`` caches the runs) and checked for:
clearance, input bounds, return to the reference after the obstacles, no
chatter, no fallbacks, closeness of the one-QP-per-step loop to the converged
SQP loop, and, with the obstacles removed, a plan equal to the reference. A
straight path with an obstacle exactly on it checks that the vehicle passes on
one, deterministic, side.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from closed_loop import run, simulate

import rti_mpc
from rti_mpc.geometry import CircleObstacle, PointObstacle, WaypointReference
from rti_mpc.model import wrap_angle
from rti_mpc.settings import Limits, SolverSettings

# the shared scenario files (/work/shared/scenarios), shipped with the tests
FIXTURES = Path(__file__).resolve().parent / "fixtures"

# The polyline reference stops dead at its last waypoint at t = 15 s, the end of its
# 300-step run: run 1 s longer so the vehicle settles there, and check the last second.
STEPS = {"polyline": 320}
RETURN_WINDOW = {"circle": 2.0, "polyline": 1.0}  # [s] at the end of the run
RETURN_TOL = 0.05  # [m]
SQP = SolverSettings(sqp_iterations=30, first_step_iterations=30, eps_abs=1e-7, eps_rel=1e-7,
                     max_iter=50000)
ROUTE_TOL = 0.15  # [m] distance to the SQP loop's path
ALIGNED_TOL = 0.40  # [m] at the same time (adds the along-track lag)
MAX_SIGN_CHANGES = 6
PLAN_POS_TOL = 1e-2  # [m]
PLAN_HEADING_TOL = 0.05  # [rad]

SCENARIOS = [
    pytest.param(("shared", "circle"), id="shared-circle"),
    pytest.param(("shared", "polyline"), id="shared-polyline"),
    pytest.param(("builtin", "circle"), id="builtin-circle"),
    pytest.param(("builtin", "polyline"), id="builtin-polyline"),
]


def _shared(name: str) -> rti_mpc.Scenario:
    return rti_mpc.load_scenario(FIXTURES / f"{name}.toml")


def _load(kind: str, name: str) -> rti_mpc.Scenario:
    return _shared(name) if kind == "shared" else rti_mpc.load_scenario(name)


@pytest.fixture(scope="module", params=SCENARIOS)
def scenario(request) -> rti_mpc.Scenario:
    return _load(*request.param)


def _steps(scenario: rti_mpc.Scenario) -> int:
    return STEPS.get(scenario.name, scenario.steps)


@pytest.fixture(scope="module")
def loop(scenario):
    return run(scenario, _steps(scenario))


def _sign_changes(values: np.ndarray, dead_band: float = 1e-3) -> int:
    significant = values[np.abs(values) >= dead_band]
    return int(np.count_nonzero(np.sign(significant[1:]) != np.sign(significant[:-1])))


# ---------------------------------------------------------------------------
# the four scenarios
# ---------------------------------------------------------------------------


def test_clearance_positive_at_every_step(scenario, loop):
    clearance = loop["clearance"]
    assert clearance.shape == (_steps(scenario), len(scenario.obstacles))
    minima = clearance.min(axis=0)
    print(f"\n{scenario.source}: min clearance per obstacle [m] {np.round(minima, 4)}")
    worst = np.unravel_index(np.argmin(clearance), clearance.shape)
    assert np.all(clearance > 0.0), (
        f"clearance {clearance[worst]:.4f} m to obstacle {worst[1]} at t = "
        f"{(worst[0] + 1) * scenario.dt:.2f} s; minima {minima}"
    )


def test_inputs_within_bounds_and_finite(scenario, loop):
    inputs, bounds = loop["inputs"], loop["bounds"]
    assert np.all(np.isfinite(inputs))
    assert np.all(np.isfinite(loop["states"]))
    ratio = np.abs(inputs) / bounds
    print(f"\n{scenario.source}: max |nu_i| / bound_i {np.round(ratio.max(axis=0), 6)}")
    assert np.all(np.abs(inputs) <= bounds * (1.0 + 1e-9)), ratio.max(axis=0)


def test_returns_to_the_reference_after_the_obstacles(scenario, loop):
    window = RETURN_WINDOW[scenario.name]
    times, states, reference = loop["times"], loop["states"], loop["reference"]
    error = np.hypot(*(states[:, :2] - reference[:, :2]).T)
    tail = times >= times[-1] - window - 1e-9
    worst = float(error[tail].max())
    print(f"\n{scenario.source}: max |p - p_ref| over the last {window:g} s of "
          f"{times[-1]:g} s: {worst:.4f} m (final {error[-1]:.4f} m)")
    assert worst < RETURN_TOL, (
        f"position error {worst:.4f} m at t = {times[tail][np.argmax(error[tail])]:.2f} s"
    )


def test_no_chatter(scenario, loop):
    inputs, bounds = loop["inputs"], loop["bounds"]
    # the first step starts from rest: nu_{-1} = 0
    jumps = np.abs(np.diff(np.vstack([np.zeros(3), inputs]), axis=0)) / bounds
    n = inputs.shape[0]
    changes = _sign_changes(inputs[n // 2:, 2])
    print(f"\n{scenario.source}: max normalised jump {np.round(jumps.max(axis=0), 6)} "
          f"(step {int(np.argmax(jumps.max(axis=1)))}); yaw-rate sign changes in the "
          f"second half: {changes}")
    assert np.all(jumps <= 1.0 * (1.0 + 1e-9)), (
        f"speed jump {jumps.max():.4f} x bound at step {int(np.argmax(jumps.max(axis=1)))}"
    )
    assert changes <= MAX_SIGN_CHANGES


def test_no_fallbacks(scenario, loop):
    fallback, status = loop["fallback"], loop["status"]
    steps = np.flatnonzero(fallback.any(axis=1))
    assert steps.size == 0, (
        f"{int(fallback[:, 0].sum())} re-planner and {int(fallback[:, 1].sum())} tracker "
        f"fallbacks, first at step {steps[:5]}, statuses {status[steps[:5]].tolist()}"
    )
    assert np.all(status == int(rti_mpc.SolverStatus.SOLVED))


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    """Distance [m] from each point (n, 2) to the polyline ``path`` (m, 2)."""
    a, b = path[:-1], path[1:]
    d = b - a
    length2 = np.maximum(np.einsum("ij,ij->i", d, d), 1e-300)
    out = np.empty(len(points))
    for i, p in enumerate(points):
        s = np.clip(np.einsum("ij,ij->i", p - a, d) / length2, 0.0, 1.0)
        out[i] = np.min(np.hypot(*(a + s[:, None] * d - p).T))
    return out


def test_one_qp_per_step_stays_close_to_the_converged_sqp_loop(scenario, loop):
    """The real-time iteration drives the vehicle along the converged loop's path.

    Two numbers: the distance of every one-QP state to the SQP loop's path (the
    route taken), and the time-aligned distance (which adds the along-track lag:
    while passing an obstacle the one-QP loop runs a few hundredths of a second
    behind or ahead, which at 5 m/s is decimetres).
    """
    sqp = run(scenario, _steps(scenario), SQP)
    assert not sqp["fallback"].any()
    ours, theirs = loop["states"][:, :2], sqp["states"][:, :2]
    route = _distance_to_path(ours, theirs)
    aligned = np.hypot(*(ours - theirs).T)
    worst_route, worst_aligned = int(np.argmax(route)), int(np.argmax(aligned))
    print(f"\n{scenario.source}: route distance max {route[worst_route]:.4f} m at t = "
          f"{loop['times'][worst_route]:.2f} s (median {np.median(route):.4f} m); time-aligned "
          f"max {aligned[worst_aligned]:.4f} m at t = {loop['times'][worst_aligned]:.2f} s "
          f"(median {np.median(aligned):.4f} m)")
    assert route[worst_route] < ROUTE_TOL
    assert aligned[worst_aligned] < ALIGNED_TOL
    assert np.median(aligned) < 0.01


def test_plan_equals_the_reference_without_obstacles(scenario):
    """With no obstacle, the re-planner hands the tracker the reference itself.

    The re-planner is run on a vehicle that sits on the reference (so no initial
    error is being closed) with the scenario's own weights. Allowed: the first 2 s
    (the start from rest, which the increment weights smooth), and the steps whose
    horizon holds a kink of the reference's velocity (a waypoint corner or its
    dead stop, within 1 s after it): there the held inputs after Nc cannot follow
    a corner, and the yaw-rate bound makes a heading jump take |jump| / r_max.
    """
    replanner = rti_mpc.Replanner(scenario.replanner, scenario.reference, ())
    reference, dt = scenario.reference, scenario.dt
    offsets = dt * np.arange(scenario.replanner.horizon + 1)
    kinks = list(getattr(reference, "times", ())[1:])
    nu_prev = np.zeros(3)
    worst_pos, worst_psi, checked = 0.0, 0.0, 0
    for n in range(scenario.steps):
        t = n * dt
        plan = replanner.step(reference.evaluate(t), t, nu_prev)
        nu_prev = replanner.core.w_solution[0].copy()
        times = t + offsets
        if t < 2.0 or any(t - 1.0 <= tk <= times[-1] for tk in kinks):
            continue
        ref = reference.evaluate(times)
        checked += 1
        worst_pos = max(worst_pos, float(np.hypot(*(plan[1:, :2] - ref[1:, :2]).T).max()))
        worst_psi = max(worst_psi, float(np.abs(wrap_angle(plan[1:, 2] - ref[1:, 2])).max()))
    print(f"\n{scenario.source}: plan vs reference over {checked} steps: position "
          f"{worst_pos:.4f} m, heading {worst_psi:.4f} rad")
    assert checked > scenario.steps // 3
    assert worst_pos <= PLAN_POS_TOL
    assert worst_psi <= PLAN_HEADING_TOL


# ---------------------------------------------------------------------------
# an obstacle on a straight path
# ---------------------------------------------------------------------------

HULL = 0.2


def _straight(obstacles) -> rti_mpc.Scenario:
    """20 m along x at 1 m/s from rest at the origin, the polyline scenario's settings."""
    base = _shared("polyline")
    limits = Limits(3.0, 3.0, 1.0)
    return dataclasses.replace(
        base,
        name="straight",
        source="test:straight",
        steps=400,
        reference=WaypointReference(points=((0.0, 0.0), (20.0, 0.0)), times=(0.0, 20.0)),
        initial_state=(0.0, 0.0, 0.0),
        vehicle_radius=HULL,
        limits=limits,
        obstacles=tuple(obstacles),
        replanner=dataclasses.replace(base.replanner, limits=limits),
        tracker=dataclasses.replace(base.tracker, limits=limits),
    )


def _y_at_x(states: np.ndarray, x: float) -> float:
    """y where the trajectory first crosses the line through x (linear between samples)."""
    xs = states[:, 0]
    crossing = np.flatnonzero((xs[:-1] < x) & (xs[1:] >= x))
    assert crossing.size, f"the vehicle never reaches x = {x} (x_max {xs.max():.3f})"
    i = int(crossing[0])
    frac = (x - xs[i]) / (xs[i + 1] - xs[i])
    return float(states[i, 1] + frac * (states[i + 1, 1] - states[i, 1]))


def _check_passed(obstacle, centre, own_radius):
    scenario = _straight([obstacle])
    result = run(scenario)
    states = result["states"]
    clearance = result["clearance"][:, 0]
    y = _y_at_x(states, centre[0])
    print(f"\n{obstacle}: min clearance {clearance.min():.4f} m, y at x = {centre[0]:g}: "
          f"{y:+.4f} m, final x {states[-1, 0]:.3f} m, fallbacks "
          f"{int(result['fallback'].any(axis=1).sum())}")
    assert np.all(np.isfinite(states))
    assert np.all(clearance > 0.0), f"min clearance {clearance.min():.4f} m"
    assert abs(y - centre[1]) > own_radius + HULL, f"y = {y:.4f} at x = {centre[0]}"
    assert states[-1, 0] > 12.0, f"final x {states[-1, 0]:.3f}"
    return scenario, result, y


def test_point_obstacle_exactly_on_the_path_is_passed_on_one_deterministic_side():
    scenario, result, y = _check_passed(PointObstacle((8.0, 0.0)), (8.0, 0.0), 0.0)
    again = simulate(scenario)  # not cached: a second, independent run
    assert np.array_equal(again["states"], result["states"])
    assert np.array_equal(again["inputs"], result["inputs"])
    assert _y_at_x(again["states"], 8.0) == y


def test_circle_obstacle_on_the_path_is_passed():
    _check_passed(CircleObstacle((8.0, 0.0), 0.5), (8.0, 0.0), 0.5)


def test_point_obstacle_slightly_off_the_path_is_passed():
    _check_passed(PointObstacle((8.0, 0.05)), (8.0, 0.05), 0.0)


@pytest.mark.parametrize("half_width", [0.1, 0.5, 1.5])
def test_a_segment_square_across_the_path_stops_the_vehicle_clear_of_it(half_width):
    """The known limitation, pinned down: a wall square across the path is a local
    minimum (even the converged NLP stalls there; a local method cannot pick an end),
    and the symmetry tilt only applies at points and segment ends. What must hold is
    safety: the vehicle stops in front of the wall, clear of it, and never crosses it."""
    from rti_mpc.geometry import SegmentObstacle

    wall = SegmentObstacle((8.0, -half_width), (8.0, half_width))
    result = run(_straight([wall]), 400)
    assert np.all(np.isfinite(result["inputs"]))
    assert result["clearance"].min() > 0.0
    assert result["states"][:, 0].max() < 8.0 - HULL
    # it does stop: the last 2 s move it less than 5 cm
    tail = result["states"][-40:, :2]
    assert np.hypot(*(tail[-1] - tail[0])) < 0.05
