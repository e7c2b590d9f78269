"""Moving obstacles: per-stage predictions, encounters in closed loop, the converged
re-planner against the SLSQP reference, the sensor update and the scenario keys."""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest
from reference_nlp import ReplannerProblem, kkt_residual, rollout, solve

import rti_mpc
from rti_mpc import (
    CircleObstacle,
    Controller,
    Limits,
    PointObstacle,
    Replanner,
    ReplannerSettings,
    ScenarioError,
    SegmentObstacle,
    SolverSettings,
    SolverStatus,
    TrackedObstacle,
    TrackerSettings,
    WaypointReference,
)
from rti_mpc.model import euler_step
from rti_mpc.scenario import scenario_from_dict
from rti_mpc.simulate import simulate

DATA = Path(__file__).parent / "data"


# ------------------------------------------------- per-stage positions vs numpy


def expected_position(base, velocity, path, times, t):
    """Where an obstacle is at time t, written from the format's wording alone."""
    if path is None:
        return np.asarray(base, float) + t * np.asarray(velocity or (0.0, 0.0), float)
    pts, times = np.asarray(path, float), np.asarray(times, float)
    if t <= times[0]:
        return pts[0]
    if t >= times[-1]:
        return pts[-1]
    i = int(np.searchsorted(times, t, side="right")) - 1
    frac = (t - times[i]) / (times[i + 1] - times[i])
    return pts[i] + frac * (pts[i + 1] - pts[i])


MIXED = [
    PointObstacle((1.0, 2.0)),
    CircleObstacle((3.0, -1.0), 0.4, velocity=(-0.5, 0.25)),
    PointObstacle((0.0, 0.0), path=((0.0, 0.0), (1.0, 0.0), (1.0, 3.0)), times=(0.2, 0.7, 1.2)),
    SegmentObstacle((5.0, 0.0), (5.0, 2.0)),
    CircleObstacle((-1.0, 2.0), 0.2, path=((-2.0, 2.0), (0.0, 2.0)), times=(-1.0, 1.0)),
]


@pytest.mark.parametrize("t0", [0.0, 0.35, 0.9, 5.0])
def test_stage_positions_match_an_independent_evaluation(t0):
    settings = ReplannerSettings(horizon=12, dt=0.1)
    replanner = Replanner(settings, WaypointReference(((0, 0), (10, 0)), (0, 10)), MIXED, 0.3)
    replanner.cost.set_time(t0)
    stage_a, stage_b = replanner.cost.stage_a, replanner.cost.stage_b
    for k in range(settings.horizon + 1):
        t = t0 + k * settings.dt
        for o, obstacle in enumerate(MIXED):
            if isinstance(obstacle, SegmentObstacle):
                want_a, want_b = obstacle.start, obstacle.end
            else:
                base = getattr(obstacle, "position", getattr(obstacle, "center", None))
                want_a = want_b = expected_position(base, obstacle.velocity, obstacle.path,
                                                    obstacle.times, t)
            # a product and a sum (velocity) or one interpolation (path): a few ulps
            np.testing.assert_allclose(stage_a[k, o], want_a, rtol=0, atol=1e-12)
            np.testing.assert_allclose(stage_b[k, o], want_b, rtol=0, atol=1e-12)
            if not isinstance(obstacle, SegmentObstacle):
                np.testing.assert_allclose(obstacle.position_at(t), want_a, rtol=0, atol=1e-12)


def test_static_obstacles_are_the_same_numbers_at_every_stage():
    replanner = Replanner(ReplannerSettings(), WaypointReference(((0, 0), (10, 0)), (0, 10)),
                          [PointObstacle((1.0, 2.0)), SegmentObstacle((5.0, 0.0), (5.0, 2.0))])
    replanner.cost.set_time(3.7)
    assert not replanner.cost._moving  # nothing to refill for a static scene
    for k in range(replanner.cost.stage_a.shape[0]):
        assert np.array_equal(replanner.cost.stage_a[k], replanner.cost.obstacles.a)
        assert np.array_equal(replanner.cost.stage_b[k], replanner.cost.obstacles.b)


# ------------------------------------------------------ static scenes unchanged


def test_builtin_scenes_are_bit_identical_to_before_moving_obstacles():
    # recorded with the commit before moving obstacles (1903923) by the same simulate()
    before = np.load(DATA / "static_scenes_before_moving.npz")
    recorded = sorted({key.rsplit("_", 1)[0] for key in before.files})
    assert {"circle", "polyline"} <= set(recorded)
    for name in recorded:  # the built-ins that existed then (static obstacles only)
        # recorded with OSQP in SI units, equilibrated (10 passes), at OSQP's own relaxation,
        # one QP a sample (no stalled plan's second)
        result = simulate(rti_mpc.load_scenario(name).with_solver(
            unit_scaling=False, scaling=10, relaxation=1.6, stall_iterations=0))
        for field in ("states", "inputs", "clearance"):
            np.testing.assert_array_equal(getattr(result, field), before[f"{name}_{field}"],
                                          err_msg=f"{name} {field}")


# ------------------------------------------------------ converged vs SLSQP


CONVERGED = SolverSettings(sqp_iterations=50, first_step_iterations=50, eps_abs=1e-9,
                           eps_rel=1e-9, max_iter=100000, polishing=True)
LINE = WaypointReference(((0.0, 0.0), (10.0, 0.0)), (0.0, 10.0))  # 1 m/s along x
HULL = 0.1


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
@pytest.mark.parametrize("t0", [0.0, 0.2])
def test_converged_replanner_with_a_moving_obstacle_matches_the_reference_nlp(backend, t0):
    # a disc crossing the line from the right, 0.25 m/s across it: the potential acts at the
    # later stages only if the obstacle is where it is predicted then
    obstacle = CircleObstacle((0.35, -0.45), 0.1, velocity=(0.0, 0.6))
    settings = ReplannerSettings(R=(0.001, 0.001, 0.001), R_delta=(0.3, 0.3, 3.0),
                                 hard_clearance=False,
                                 solver=dataclasses.replace(CONVERGED, backend=backend))
    N, Nc, dt = settings.horizon, settings.control_horizon, settings.dt
    rng = np.random.default_rng(3)
    eta = np.array([t0, 0.0, 0.0]) + rng.normal(size=3) * [0.02, 0.02, 0.03]
    nu_prev = np.array([1.0, 0.0, 0.0])
    replanner = Replanner(settings, LINE, [obstacle], HULL)
    replanner.step(eta, t0, nu_prev)
    assert replanner.info.status is SolverStatus.SOLVED and not replanner.info.fallback
    W = replanner.core.w_solution.copy()
    times = t0 + dt * np.arange(N + 1)
    centres = np.asarray(obstacle.center) + times[:, None] * np.asarray(obstacle.velocity)
    problem = ReplannerProblem(
        eta0=eta, ref=replanner.reference.copy(), N=N, Nc=Nc, dt=dt, Q=settings.Q, R=settings.R,
        Rd=settings.R_delta, nu_prev=nu_prev, ubound=settings.limits.upper, S=settings.S_obs,
        zeta=settings.zeta, rng=settings.obstacle_range, a=centres[:, None, :],
        b=centres[:, None, :], rho=np.array([obstacle.radius + HULL]),
    )
    W_ref = solve(problem)
    X = rollout(eta, W_ref, N, dt)
    d = np.hypot(*(X[1:, :2] - centres[1:]).T) - obstacle.radius - HULL
    assert np.any(d < settings.obstacle_range)  # the potential is at work
    # the same problem with the obstacle frozen where it is now has another solution: the
    # comparison below can tell the prediction from its absence
    frozen = dataclasses.replace(problem, a=centres[0][None], b=centres[0][None])
    assert np.max(np.abs(solve(frozen) - W_ref)) > 1e-3
    assert np.max(np.abs(W - W_ref)) <= 1e-4  # the tolerance test_convergence uses
    assert kkt_residual(problem, W) <= 1e-6


# ------------------------------------------------------------- encounters


def encounter(start, velocity, radius, predict, dt=0.1, horizon=20, duration=12.0):
    """Cross a straight 1 m/s reference while a disc moves; the smallest clearance [m].

    The sensor reports the disc every step where it is, with its velocity (``predict``)
    or with none (treated as static at its current position: the library before
    moving obstacles).
    """
    ref = WaypointReference(((0.0, 0.0), (24.0, 0.0)), (0.0, 24.0))
    limits = Limits(2.0, 2.0, 1.0)
    controller = Controller(
        ref, replanner=ReplannerSettings(horizon=horizon, control_horizon=3, dt=dt,
                                         obstacle_range=1.0, limits=limits),
        tracker=TrackerSettings(horizon=horizon, control_horizon=3, dt=dt, limits=limits),
        vehicle_radius=0.3, max_obstacles=1,
    )
    eta = np.zeros(3)
    worst = math.inf
    start, velocity = np.asarray(start, float), np.asarray(velocity, float)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        for n in range(int(round(duration / dt))):
            t = n * dt
            seen = TrackedObstacle(1, tuple(start + t * velocity), radius,
                                   tuple(velocity) if predict else (0.0, 0.0))
            controller.update_obstacles([seen])
            eta = euler_step(eta, controller.step(eta, t), dt)
            now = start + (t + dt) * velocity
            worst = min(worst, float(np.hypot(*(eta[:2] - now))) - radius - 0.3)
    return worst


@pytest.mark.parametrize("start, velocity", [
    # a vessel crossing from the right, at the vehicle's x = 10 m when it gets there:
    # measured smallest clearance 0.100 m with prediction, -0.011 m (a collision) without
    pytest.param((10.0, -10.0), (0.0, 1.0), id="crossing"),
    # head-on, 0.3 m off the line, 1 m/s each way: 0.097 m with prediction, -0.001 m without
    pytest.param((20.0, 0.3), (-1.0, 0.0), id="head-on"),
])
def test_prediction_avoids_what_a_static_snapshot_hits(start, velocity):
    predicted = encounter(start, velocity, 1.0, predict=True)
    snapshot = encounter(start, velocity, 1.0, predict=False)
    assert predicted > 0.0  # no collision
    assert predicted >= snapshot
    # the clearance margin (0.1 m) is what the hard rows keep; Euler's one-step lag costs a bit
    assert predicted >= 0.05


def test_constructor_velocity_and_sensor_update_predict_the_same_positions():
    moving = CircleObstacle((4.0, -2.0), 0.5, velocity=(-0.2, 0.4))
    by_scene = Replanner(ReplannerSettings(), LINE, [moving], 0.2)
    by_sensor = Replanner(ReplannerSettings(), LINE, [moving], 0.2)
    t = 1.3
    by_sensor.update_obstacles([TrackedObstacle("a", tuple(moving.position_at(t)), 0.5,
                                                moving.velocity)])
    by_scene.cost.set_time(t)
    by_sensor.cost.set_time(t)
    np.testing.assert_allclose(by_sensor.cost.stage_a, by_scene.cost.stage_a, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(by_sensor.cost.obstacles.radius, by_scene.cost.obstacles.radius)


# ------------------------------------------------------------- update_obstacles


def _controller(max_obstacles=3):
    return Controller(LINE, [PointObstacle((3.0, 0.5))], max_obstacles=max_obstacles)


def _snapshot(controller):
    cost = controller.replanner.cost
    cost.set_time(0.0)  # what the next preparation would use
    return (cost.obstacles.a.copy(), cost.obstacles.velocity.copy(),
            cost.obstacles.radius.copy(), cost.obstacle_active.copy(), cost.stage_a.copy())


@pytest.mark.parametrize("kwargs, field", [
    (dict(position=(math.nan, 0.0)), "TrackedObstacle.position"),
    (dict(position=(0.0, math.inf)), "TrackedObstacle.position"),
    (dict(position=(0.0, 0.0), velocity=(math.inf, 0.0)), "TrackedObstacle.velocity"),
    (dict(position=(0.0, 0.0), velocity=(0.0, math.nan)), "TrackedObstacle.velocity"),
    (dict(position=(0.0, 0.0), radius=-0.1), "TrackedObstacle.radius"),
    (dict(position=(0.0, 0.0), radius=math.nan), "TrackedObstacle.radius"),
    (dict(position=(0.0,)), "TrackedObstacle.position"),
])
def test_bad_tracked_obstacles_are_refused_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field.replace(".", r"\.")):
        TrackedObstacle(1, **kwargs)


@pytest.mark.parametrize("bad, field", [
    ([TrackedObstacle(i, (i, 1.0)) for i in range(4)], "max_obstacles = 3"),
    ([TrackedObstacle(1, (0.0, 1.0)), (2.0, 2.0)], r"obstacles\[1\]"),
    ([TrackedObstacle(1, (0.0, 1.0)), TrackedObstacle(1, (2.0, 1.0))], r"obstacles\[1\]\.id"),
    ([TrackedObstacle("boat", (0.0, 1.0)), TrackedObstacle("boat", (2.0, 1.0))],
     r"obstacles\[1\]\.id"),
    ("obstacles", "obstacles"),
])
def test_a_refused_update_keeps_the_previous_obstacles(bad, field):
    controller = _controller()
    controller.update_obstacles([TrackedObstacle("boat", (5.0, 1.0), 0.4, (-1.0, 0.0))])
    before = _snapshot(controller)
    with pytest.raises(ValueError, match=field):
        controller.update_obstacles(bad)
    for kept, now in zip(before, _snapshot(controller)):
        np.testing.assert_array_equal(kept, now)


def test_update_fills_slots_by_id_and_switches_off_the_rest():
    controller = _controller()
    cost = controller.replanner.cost
    assert cost.obstacle_active.tolist() == [True, False, False]
    controller.update_obstacles([TrackedObstacle("a", (1.0, 2.0), 0.5, (0.5, 0.0)),
                                 TrackedObstacle("b", (4.0, 2.0), 0.0)])
    assert cost.obstacle_active.tolist() == [True, True, False]
    cost.set_time(0.0)  # the preparation takes the new table
    np.testing.assert_array_equal(cost.obstacles.radius[:2], [0.5, 0.0])
    cost.side_memory[:] = (1.0, -1.0, 0.0)
    # "b" keeps slot 1 (and its passing side); "c" is new and takes the free slot 0
    controller.update_obstacles([TrackedObstacle("c", (9.0, 9.0)),
                                 TrackedObstacle("b", (4.5, 2.0), 0.0)])
    assert cost.obstacle_active.tolist() == [True, True, False]
    cost.set_time(0.0)
    np.testing.assert_array_equal(cost.obstacles.a[:2], [[9.0, 9.0], [4.5, 2.0]])
    assert cost.side_memory.tolist() == [0.0, -1.0, 0.0]
    controller.update_obstacles([])
    assert not cost.obstacle_active.any()
    controller.step([0.0, 0.0, 0.0], 0.0)
    assert controller.info.clearance == math.inf


def test_updated_obstacles_are_predicted_from_the_next_step():
    controller = _controller()
    controller.step([0.0, 0.0, 0.0], 0.0)
    controller.update_obstacles([TrackedObstacle(7, (3.0, -1.0), 0.2, (0.0, 2.0))])
    controller.step([0.05, 0.0, 0.0], 0.05)
    cost = controller.replanner.cost
    dt = controller.dt
    k = np.arange(cost.stage_a.shape[0])
    want = np.column_stack([np.full(k.size, 3.0), -1.0 + 2.0 * dt * k])
    np.testing.assert_allclose(cost.stage_a[:, 0], want, rtol=0, atol=1e-12)
    # the clearance the controller reports is to where the obstacle is now
    assert controller.info.clearance == pytest.approx(math.hypot(3.0 - 0.05, 1.0) - 0.2, abs=1e-12)


def test_max_obstacles_is_checked():
    with pytest.raises(ValueError, match="max_obstacles"):
        Controller(LINE, [PointObstacle((3.0, 0.5)), PointObstacle((4.0, 0.5))], max_obstacles=1)
    with pytest.raises(ValueError, match="max_obstacles"):
        Controller(LINE, max_obstacles=2.5)


# ------------------------------------------------------------- scenario keys


def _scenario_data():
    root = Path(rti_mpc.__file__).parent / "scenarios"
    return tomllib.loads((root / "circle.toml").read_text())


def test_scenario_reads_velocity_and_path():
    data = _scenario_data()
    data["obstacles"][0] = {"type": "point", "position": [1.0, 2.0], "velocity": [0.5, -0.25]}
    data["obstacles"][1] = {"type": "circle", "radius": 0.5, "path": [[20.0, 5.0], [10.0, 5.0]],
                            "times": [0.0, 20.0]}
    scenario = scenario_from_dict(data, "in-code")
    assert scenario.obstacles[0] == PointObstacle((1.0, 2.0), velocity=(0.5, -0.25))
    assert scenario.obstacles[1] == CircleObstacle((20.0, 5.0), 0.5, path=((20.0, 5.0), (10.0, 5.0)),
                                                   times=(0.0, 20.0))


@pytest.mark.parametrize("obstacle, key", [
    ({"type": "segment", "start": [0, 0], "end": [1, 0], "velocity": [1.0, 0.0]}, "velocity"),
    ({"type": "segment", "start": [0, 0], "end": [1, 0], "path": [[0, 0], [1, 1]]}, "path"),
    ({"type": "point", "position": [0, 0], "velocity": [1.0]}, "velocity"),
    ({"type": "point", "path": [[0, 0], [1, 1]], "times": [0.0]}, "times"),
    ({"type": "point", "path": [[0, 0], [1, 1]]}, "times"),
    ({"type": "point", "position": [3, 3], "path": [[0, 0], [1, 1]], "times": [0.0, 1.0]},
     "position"),
    ({"type": "circle", "center": [0, 0], "radius": 1.0, "path": [[0, 0], [1, 1]],
      "times": [1.0, 1.0]}, "times"),
])
def test_scenario_refuses_bad_motion_keys_naming_them(obstacle, key):
    data = _scenario_data()
    data["obstacles"][0] = obstacle
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(copy.deepcopy(data), "in-code")
    assert info.value.key == f"obstacles[0].{key}"


@pytest.mark.parametrize("kwargs, field", [
    (dict(velocity=(1.0, math.nan)), "velocity"),
    (dict(velocity=(1.0, 0.0), path=((0, 0), (1, 0)), times=(0, 1)), "path"),
    (dict(path=((0, 0), (1, 0))), "times"),
    (dict(path=((0, 0), (1, 0)), times=(1, 0)), "times"),
    (dict(path=((0, 0),), times=(0,)), "path"),
    (dict(times=(0, 1)), "times"),
])
def test_obstacle_motion_is_validated_naming_the_field(kwargs, field):
    with pytest.raises(ValueError, match=rf"PointObstacle\.{field}"):
        PointObstacle((0.0, 0.0), **kwargs)


# ------------------------------------------------------- appears_at, sensor range


def _with(changes):
    data = _scenario_data()
    for index, keys in changes.get("obstacles", {}).items():
        data["obstacles"][index].update(keys)
    if "sensor" in changes:
        data["sensor"] = changes["sensor"]
    return scenario_from_dict(data, "in-code")


def test_scenario_reads_appears_at_and_sensor_range():
    scenario = _with({"obstacles": {1: {"appears_at": 4.0}}, "sensor": {"range": 2.5}})
    assert scenario.appears_at == (0.0, 4.0) + (0.0,) * (len(scenario.obstacles) - 2)
    assert scenario.sensor_range == 2.5
    assert _with({}).appears_at == () and _with({}).sensor_range is None


def test_sensor_range_gives_each_obstacle_once_within_range():
    # the circle runs at 5 m/s: a 2 m range is 0.4 s of warning (measured smallest
    # clearances 0.738, 0.488, 2.528, 0.492 m, as without a sensor); a 1 m range (0.2 s)
    # is too short and obstacle 3 is hit (-0.060 m), which no controller setting fixes
    sensor = 2.0
    scenario = _with({"sensor": {"range": sensor}})
    result = simulate(scenario, steps=200)
    seen = result.obstacle_first_seen
    assert np.isfinite(seen).any()  # the run meets at least one obstacle
    for i in range(result.clearance.shape[1]):
        within = np.flatnonzero(result.clearance[:-1, i] <= sensor)
        if within.size == 0:
            assert np.isnan(seen[i])
        else:  # the first sample within range, from the recorded clearances alone
            assert seen[i] == result.time[within[0]]
    assert np.all(result.clearance > 0.0)  # discovered in time: no collision
    # what the CLI reports: the clearance after the first sighting
    for i, report in enumerate(rti_mpc.metrics.first_seen(result)):
        if np.isfinite(seen[i]):
            assert report["clearance_after_m"] == result.clearance[result.time >= seen[i], i].min()


def test_an_obstacle_that_appears_late_does_not_exist_before():
    scenario = _with({"obstacles": {0: {"appears_at": 3.0}}})
    result = simulate(scenario, steps=100)
    before = result.time < 3.0
    assert np.all(np.isinf(result.clearance[before, 0]))
    assert np.all(np.isfinite(result.clearance[~before, 0]))
    assert result.obstacle_first_seen[0] == result.time[np.flatnonzero(~before)[0]]
    assert np.all(result.obstacle_first_seen[1:] == 0.0)


def test_a_moving_obstacle_from_a_file_is_avoided_and_its_clearance_follows_it():
    # the polyline's first leg, crossed by a disc moving down across it
    data = tomllib.loads((Path(rti_mpc.__file__).parent / "scenarios" / "polyline.toml").read_text())
    data["obstacles"] = [{"type": "circle", "center": [5.0, 4.5], "radius": 0.4,
                          "velocity": [0.0, -0.5]}]
    scenario = scenario_from_dict(data, "in-code")
    result = simulate(scenario, steps=200)
    centres = np.array([5.0, 4.5]) + result.time[:, None] * np.array([0.0, -0.5])
    want = np.hypot(*(result.states[:, :2] - centres).T) - 0.4 - scenario.vehicle_radius
    np.testing.assert_allclose(result.clearance[:, 0], want, rtol=0, atol=1e-12)
    assert want.min() < 1.0  # the disc does come near the vehicle
    assert want.min() > 0.0  # and is not hit (measured: 0.102 m at t = 3.25 s, the 0.1 m margin)


def test_plots_draw_a_moving_obstacle_where_it_went():
    pytest.importorskip("matplotlib")
    import matplotlib

    matplotlib.use("Agg")
    from rti_mpc import plotting

    data = _scenario_data()
    data["obstacles"] = [{"type": "circle", "center": [9.0, -6.0], "radius": 0.4,
                          "velocity": [0.0, 1.0]}]
    result = simulate(scenario_from_dict(data, "in-code"), steps=40)
    np.testing.assert_allclose(result.obstacle_track[-1, 0], [9.0, -6.0 + result.time[-1]],
                               rtol=0, atol=1e-12)
    figure = plotting.plot_replanned_trajectory(result)
    ax = figure.axes[0]
    trails = [line for line in ax.lines if line.get_label() == "obstacle path"]
    assert len(trails) == 1
    np.testing.assert_allclose(trails[0].get_ydata(), result.obstacle_track[:, 0, 1])
    import matplotlib.pyplot as plt

    plt.close(figure)


@pytest.mark.parametrize("pass_side, below", [("auto", None), ("port", False),
                                               ("starboard", True)])
def test_the_preferred_side_decides_an_obstacle_exactly_on_the_path(pass_side, below):
    """A disc exactly on a straight path: "starboard" passes to the right (the obstacle
    to port), "port" to the left; "auto" by the plan's lean (either, clear of it)."""
    limits = Limits(2.0, 2.0, 1.0)
    controller = Controller(
        WaypointReference(((0.0, 0.0), (10.0, 0.0)), (0.0, 10.0)),
        [CircleObstacle((5.0, 0.0), 0.3)],
        replanner=ReplannerSettings(limits=limits, pass_side=pass_side),
        tracker=TrackerSettings(limits=limits), vehicle_radius=0.2)
    x = np.zeros(3)
    beside = None
    for n in range(240):
        x = euler_step(x, controller.step(x, n * 0.05), 0.05)
        assert controller.info.clearance > -1e-6
        if beside is None and x[0] >= 5.0:
            beside = x[1]
    assert beside is not None and abs(beside) > 0.3
    if below is not None:
        assert (beside < 0.0) == below


def test_a_preferred_side_needs_the_side_memory():
    with pytest.raises(ValueError, match=r"ReplannerSettings\.pass_side"):
        ReplannerSettings(pass_side="starboard", side_hysteresis=False)
    with pytest.raises(ValueError, match=r"ReplannerSettings\.pass_side"):
        ReplannerSettings(pass_side="left")


def test_a_new_track_between_prepare_and_feedback_starts_with_no_side():
    """A slot given to a new id while a preparation is under way: the sides that preparation
    chose for the slot's old track must not be remembered for the new one."""
    controller = _controller()
    cost = controller.replanner.cost
    far = (5.0, 5.0)  # nowhere near the path: no side is chosen for it by the kernel
    controller.update_obstacles([TrackedObstacle("a", far, 0.3)])
    controller.step([0.0, 0.0, 0.0], 0.0)  # warm from now on: feedback does not re-linearise
    controller.prepare(0.05)
    cost.side_chosen[0] = 1.0  # as if the preparation had chosen a side for "a"
    controller.update_obstacles([TrackedObstacle("z", far, 0.3)])  # "a" gone, "z" new
    controller.feedback([0.05, 0.0, 0.0])
    assert cost.side_memory[0] == 0.0
