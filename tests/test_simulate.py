"""Closed-loop simulation: bounds, safety, plant and bookkeeping checked against independent sums.

Every check recomputes what the run recorded from its parts (the Euler or RK4 plant
from the recorded inputs, the reference from its formula, the clearance from a
point-to-segment distance written here) instead of trusting the recorder.
"""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest

from rti_mpc import Controller, load_scenario, metrics
from rti_mpc.geometry import pack_obstacles
from rti_mpc.model import euler_step, rotation
from rti_mpc.simulate import Disturbances, SimResult, obstacles_containing_start, simulate

BUILTINS = ("circle", "polyline")
BOUND_TOL = 1e-9          # |nu| <= bound * (1 + BOUND_TOL)
PLANT_TOL = 1e-12         # recorded states vs. recomputed plant
FINAL_ERROR_M = 0.05      # undisturbed MPC: final position error to the reference
DISTURBED_FINAL_M = 0.1   # disturbed runs (measured 0.016 ... 0.066 m)
DISTURBED_RMS_LATE_M = 0.1  # RMS position error for t >= 10 s (measured 0.012 ... 0.051 m)
NOISE = (0.05, 0.05, 0.02)


# --------------------------------------------------------------------------- helpers


def _clearance_by_hand(position: np.ndarray, a: np.ndarray, b: np.ndarray, radius: float) -> float:
    """Distance from a point to the segment a-b minus the inflated radius (plain Python)."""
    px, py = float(position[0]), float(position[1])
    ax, ay = float(a[0]), float(a[1])
    dx, dy = float(b[0]) - ax, float(b[1]) - ay
    length2 = dx * dx + dy * dy
    s = 0.0 if length2 == 0 else min(1.0, max(0.0, ((px - ax) * dx + (py - ay) * dy) / length2))
    return math.hypot(px - (ax + s * dx), py - (ay + s * dy)) - radius


def _rk4_by_hand(eta: np.ndarray, nu: np.ndarray, dt: float, substeps: int,
                 current: tuple[float, float]) -> np.ndarray:
    def f(x: np.ndarray) -> np.ndarray:
        c, s = math.cos(x[2]), math.sin(x[2])
        return np.array([c * nu[0] - s * nu[1] + current[0], s * nu[0] + c * nu[1] + current[1],
                         nu[2]])

    h = dt / substeps
    x = np.array(eta, dtype=float)
    for _ in range(substeps):
        k1 = f(x)
        k2 = f(x + h / 2 * k1)
        k3 = f(x + h / 2 * k2)
        k4 = f(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _assert_bounded(result: SimResult) -> None:
    assert np.all(np.isfinite(result.inputs))
    excess = np.abs(result.inputs) - result.limits * (1 + BOUND_TOL)
    worst = int(excess.max(axis=1).argmax())
    assert excess.max() <= 0, f"input beyond its bound by {excess.max():.3g} at step {worst}"


def _assert_safe(result: SimResult) -> None:
    assert np.all(np.isfinite(result.clearance))
    worst = result.clearance.min()
    assert worst > 0, f"clearance {worst:.4g} m at step {result.clearance.min(axis=1).argmin()}"


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def scenarios() -> dict[str, object]:
    return {name: load_scenario(name) for name in BUILTINS}


@pytest.fixture(scope="module")
def mpc_runs(scenarios) -> dict[str, SimResult]:
    return {name: simulate(scenarios[name], "mpc") for name in BUILTINS}


@pytest.fixture(scope="module", params=BUILTINS)
def run(request, scenarios, mpc_runs):
    return scenarios[request.param], mpc_runs[request.param]


# --------------------------------------------------------------------------- undisturbed MPC


def test_inputs_within_bounds_and_finite(run) -> None:
    _, result = run
    _assert_bounded(result)
    assert np.all(np.isfinite(result.states)) and np.all(np.isfinite(result.plans))


def test_clearance_positive_for_every_obstacle_at_every_step(run) -> None:
    scenario, result = run
    assert result.clearance.shape == (result.steps + 1, len(scenario.obstacles))
    _assert_safe(result)


def test_final_tracking_error(run) -> None:
    scenario, result = run
    error = math.hypot(*(result.states[-1, :2] - scenario.reference.evaluate(result.time[-1])[:2]))
    assert error < FINAL_ERROR_M
    assert metrics.tracking_error(result)["final_position"] == pytest.approx(error, rel=1e-12)


def test_states_follow_the_euler_plant(run) -> None:
    scenario, result = run
    np.testing.assert_array_equal(result.states[0], scenario.initial_state)
    # step by step from the recorded states ...
    for k in range(result.steps):
        np.testing.assert_allclose(result.states[k + 1],
                                   euler_step(result.states[k], result.inputs[k], scenario.dt),
                                   rtol=0, atol=PLANT_TOL)
    # ... and rolled out from the initial state with the inputs alone, written out by hand
    x = np.array(scenario.initial_state, dtype=float)
    for k in range(result.steps):
        x = x + scenario.dt * (rotation(x[2]) @ result.inputs[k])
        np.testing.assert_allclose(result.states[k + 1], x, rtol=0, atol=PLANT_TOL)


def test_measurements_are_the_states_without_noise(run) -> None:
    _, result = run
    np.testing.assert_array_equal(result.measurements, result.states[:-1])


def test_time_and_references(run) -> None:
    scenario, result = run
    np.testing.assert_allclose(result.time, scenario.dt * np.arange(result.steps + 1), rtol=0,
                               atol=1e-12)
    np.testing.assert_array_equal(result.references, scenario.reference.evaluate(result.time))
    if scenario.name == "circle":  # the circle's formula, written out
        ref = scenario.reference
        wt = ref.omega * result.time
        by_hand = np.column_stack([ref.center[0] + ref.radius * np.sin(wt),
                                   ref.center[1] - ref.radius * np.cos(wt), ref.psi0 + wt])
        np.testing.assert_allclose(result.references, by_hand, rtol=0, atol=1e-12)


def test_clearance_equals_recomputation(run) -> None:
    scenario, result = run
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    np.testing.assert_array_equal(result.obstacle_a, packed.a)
    np.testing.assert_array_equal(result.obstacle_b, packed.b)
    np.testing.assert_array_equal(result.obstacle_radius, packed.radius)
    for k in range(result.steps + 1):
        np.testing.assert_allclose(result.clearance[k], packed.nearest(result.states[k])[1],
                                   rtol=0, atol=1e-12)
        by_hand = [_clearance_by_hand(result.states[k], packed.a[i], packed.b[i], packed.radius[i])
                   for i in range(packed.count)]
        np.testing.assert_allclose(result.clearance[k], by_hand, rtol=0, atol=1e-12)


def test_recorded_plans_and_inputs_are_those_of_each_step(run) -> None:
    # Replay the recorded measurements through a fresh controller: step k must give the
    # plan and input recorded at row k (not the next step's, not a buffer seen later).
    scenario, result = run
    controller = Controller.from_scenario(scenario)
    for k in range(result.steps):
        nu = controller.step(result.measurements[k], result.time[k])
        assert np.array_equal(nu, result.inputs[k]), f"input of step {k}"
        assert np.array_equal(controller.plan, result.plans[k]), f"plan of step {k}"


def test_deterministic(scenarios, mpc_runs) -> None:
    again = simulate(scenarios["circle"], "mpc")
    first = mpc_runs["circle"]
    assert np.array_equal(again.states, first.states)
    assert np.array_equal(again.inputs, first.inputs)
    assert np.array_equal(again.plans, first.plans)


# --------------------------------------------------------------------------- bookkeeping


@pytest.mark.parametrize("controller", ["mpc", "backstepping"])
@pytest.mark.parametrize("name", BUILTINS)
def test_field_shapes(scenarios, name, controller) -> None:
    scenario = scenarios[name]
    n = 25
    r = simulate(scenario, controller, steps=n)
    n_obs = len(scenario.obstacles)
    n_plan = scenario.replanner.horizon + 1
    expected = {
        "time": (n + 1,), "states": (n + 1, 3), "measurements": (n, 3), "inputs": (n, 3),
        "references": (n + 1, 3), "plans": (n, n_plan, 3), "step_time": (n,),
        "replanner_time": (n,), "tracker_time": (n,), "replanner_status": (n,),
        "tracker_status": (n,), "iterations": (n, 2), "fallback": (n,), "rescued": (n, 2),
        "clearance": (n + 1, n_obs), "limits": (3,),
        "turning_times": (len(scenario.reference.times) - 2,) if name == "polyline" else (0,),
        "obstacle_a": (n_obs, 2), "obstacle_b": (n_obs, 2), "obstacle_radius": (n_obs,),
        "obstacle_own_radius": (n_obs,), "obstacle_first_seen": (n_obs,),
        "obstacle_track": (n + 1, n_obs, 2),
        # the dynamic vehicle's fields are empty on the kinematic model
        "planned_velocities": (n, 3), "forces": (n, 0), "forces_applied": (n, 0),
        "force_lower": (0,), "force_upper": (0,), "input_names": (0,),
    }
    names = {f.name for f in dataclasses.fields(SimResult)}
    assert names == set(expected) | {"scenario", "controller", "dt"}
    for field_name, shape in expected.items():
        assert np.shape(getattr(r, field_name)) == shape, field_name
    assert r.steps == n
    assert (r.scenario, r.controller, r.dt) == (name, controller, scenario.dt)
    assert r.fallback.dtype == bool
    for field_name in ("replanner_status", "tracker_status", "iterations"):
        assert np.issubdtype(getattr(r, field_name).dtype, np.integer), field_name
    np.testing.assert_array_equal(r.limits, scenario.limits.upper)
    assert np.all(r.step_time > 0) and np.all(r.replanner_time > 0)
    if controller == "backstepping":
        assert np.all(r.tracker_time == 0) and np.all(r.tracker_status == 0)
    else:
        assert np.all(r.tracker_time > 0)
        assert np.all(r.step_time >= r.tracker_time)
    if name == "polyline":
        np.testing.assert_array_equal(r.turning_times, scenario.reference.times[1:-1])


def test_npz_round_trip(tmp_path, mpc_runs) -> None:
    for name, result in mpc_runs.items():
        path = tmp_path / f"{name}.npz"
        result.save_npz(path)
        loaded = SimResult.load_npz(path)
        for f in dataclasses.fields(SimResult):
            a, b = getattr(result, f.name), getattr(loaded, f.name)
            if f.name in ("scenario", "controller"):
                assert isinstance(b, str) and a == b
            elif f.name == "dt":
                assert isinstance(b, float) and a == b
            else:
                a = np.asarray(a)
                assert b.dtype == a.dtype and b.shape == a.shape, f.name
                assert np.array_equal(a, b), f.name
        assert loaded.steps == result.steps


def test_csv_matches_arrays(tmp_path, mpc_runs) -> None:
    for name, r in mpc_runs.items():
        path = tmp_path / f"{name}.csv"
        r.save_csv(path)
        with open(path, newline="") as handle:
            rows = list(csv.reader(handle))
        n_obs = r.clearance.shape[1]
        assert rows[0] == ["t", "x", "y", "psi", "u", "v", "r", "x_ref", "y_ref", "psi_ref",
                           "step_time_s", "replanner_status", "tracker_status", "fallback",
                           *[f"clearance_{i}" for i in range(n_obs)]]
        body = np.array([[float(cell) for cell in row] for row in rows[1:]])
        assert body.shape == (r.steps, 14 + n_obs)
        n = r.steps
        expected = np.column_stack([r.time[:n], r.states[:n], r.inputs, r.references[:n],
                                    r.step_time, r.replanner_status, r.tracker_status,
                                    r.fallback.astype(float), r.clearance[:n]])
        np.testing.assert_allclose(body, expected, rtol=1e-9, atol=0)


def test_steps_beyond_the_reference_end_hold_its_last_point(scenarios) -> None:
    scenario = scenarios["polyline"]
    r = simulate(scenario, "mpc", steps=400)
    assert r.steps == 400 and r.time[-1] == pytest.approx(20.0)
    end = scenario.reference.times[-1]
    (x0, y0), (x1, y1) = scenario.reference.points[-2:]
    last = np.array([x1, y1, math.atan2(y1 - y0, x1 - x0)])
    after = r.time >= end
    assert after.sum() == 400 - 300 + 1
    np.testing.assert_allclose(r.references[after], np.tile(last, (after.sum(), 1)), rtol=0,
                               atol=1e-12)
    _assert_bounded(r)
    _assert_safe(r)
    # the vehicle stays on the held point
    held = np.hypot(*(r.states[r.time >= end + 2.0, :2] - last[:2]).T)
    assert held.max() < FINAL_ERROR_M


def test_bad_controller_and_steps(scenarios) -> None:
    scenario = scenarios["circle"]
    with pytest.raises(ValueError, match="controller"):
        simulate(scenario, "x")
    for steps in (0, -3):
        with pytest.raises(ValueError, match="steps"):
            simulate(scenario, "mpc", steps=steps)


# --------------------------------------------------------------------------- disturbances


@pytest.fixture(scope="module")
def noisy(scenarios) -> dict[str, SimResult]:
    scenario = scenarios["circle"]
    return {
        "long": simulate(scenario, "mpc", disturbances=Disturbances(noise_std=NOISE, seed=1)),
        "seed 7": simulate(scenario, "mpc", steps=40,
                           disturbances=Disturbances(noise_std=NOISE, seed=7)),
        "seed 7 again": simulate(scenario, "mpc", steps=40,
                                 disturbances=Disturbances(noise_std=NOISE, seed=7)),
        "seed 8": simulate(scenario, "mpc", steps=40,
                           disturbances=Disturbances(noise_std=NOISE, seed=8)),
    }


def test_noise_is_seeded(noisy) -> None:
    a, b, c = noisy["seed 7"], noisy["seed 7 again"], noisy["seed 8"]
    assert np.array_equal(a.measurements, b.measurements)
    assert np.array_equal(a.states, b.states) and np.array_equal(a.inputs, b.inputs)
    assert not np.array_equal(a.measurements - a.states[:-1], c.measurements - c.states[:-1])
    assert np.abs((a.measurements - a.states[:-1]) - (c.measurements - c.states[:-1])).min() > 0


def test_noise_has_the_configured_std(noisy) -> None:
    r = noisy["long"]
    error = r.measurements - r.states[:-1]
    std = error.std(axis=0, ddof=1)
    np.testing.assert_allclose(std, NOISE, rtol=0.2)
    # zero mean within 5 standard errors
    assert np.all(np.abs(error.mean(axis=0)) < 5 * np.asarray(NOISE) / math.sqrt(r.steps))
    _assert_bounded(r)
    _assert_safe(r)
    assert metrics.tracking_error(r)["final_position"] < DISTURBED_FINAL_M
    assert metrics.tracking_error(r, since=10.0)["rms_position"] < DISTURBED_RMS_LATE_M


WORLDS = {
    "current": Disturbances(current=(0.2, 0.0)),
    "rk4": Disturbances(plant="rk4"),
    "rk4 + current": Disturbances(plant="rk4", current=(0.2, 0.0)),
}


@pytest.fixture(scope="module")
def disturbed(scenarios) -> dict[tuple[str, str], SimResult]:
    return {(name, label): simulate(scenarios[name], "mpc", disturbances=world)
            for name in BUILTINS for label, world in WORLDS.items()}


@pytest.mark.parametrize("label", list(WORLDS))
@pytest.mark.parametrize("name", BUILTINS)
def test_disturbed_loop_keeps_running(disturbed, name, label) -> None:
    r = disturbed[(name, label)]
    assert r.steps == 300
    _assert_bounded(r)
    _assert_safe(r)
    errors = metrics.tracking_error(r)
    late = metrics.tracking_error(r, since=10.0)
    print(f"{name} {label}: final {errors['final_position']:.4f} m, RMS {errors['rms_position']:.4f} m, "
          f"RMS t>=10 s {late['rms_position']:.4f} m, max t>=10 s {late['max_position']:.4f} m, "
          f"min clearance {r.clearance.min():.4f} m, fallbacks {int(r.fallback.sum())}")
    assert errors["final_position"] < DISTURBED_FINAL_M
    assert late["rms_position"] < DISTURBED_RMS_LATE_M


@pytest.mark.parametrize("label", list(WORLDS))
def test_disturbed_plant_is_what_was_asked_for(scenarios, disturbed, label) -> None:
    world = WORLDS[label]
    scenario = scenarios["polyline"]
    r = disturbed[("polyline", label)]
    mismatch = 0.0
    for k in range(r.steps):
        if world.plant == "rk4":
            expected = _rk4_by_hand(r.states[k], r.inputs[k], r.dt, world.substeps, world.current)
        else:
            expected = euler_step(r.states[k], r.inputs[k], r.dt)
            expected[:2] += r.dt * np.asarray(world.current)
        np.testing.assert_allclose(r.states[k + 1], expected, rtol=0, atol=PLANT_TOL)
        mismatch = max(mismatch, np.abs(r.states[k + 1] - euler_step(r.states[k], r.inputs[k],
                                                                     r.dt)).max())
    assert mismatch > 1e-6  # the plant differs from the controller's model
    assert scenario.dt == r.dt


def test_late_obstacle_is_ignored_until_it_appears(scenarios) -> None:
    scenario = scenarios["circle"]
    t_on = 3.0  # obstacle 1 sits on the path, reached at about t = 4.5 s
    late = simulate(scenario, "mpc",
                    disturbances=Disturbances(obstacle_appear_times=(None, t_on, 0.0, None)))
    without = simulate(dataclasses.replace(
        scenario, obstacles=tuple(o for i, o in enumerate(scenario.obstacles) if i != 1)), "mpc")
    k_on = int(np.searchsorted(late.time, t_on - 1e-9))
    assert late.time[k_on] == pytest.approx(t_on)
    # up to the appearance the two runs are the same run
    assert np.array_equal(late.inputs[:k_on], without.inputs[:k_on])
    assert np.array_equal(late.states[:k_on + 1], without.states[:k_on + 1])
    assert np.array_equal(late.plans[:k_on], without.plans[:k_on])
    # it is then seen: the runs part, the vehicle still keeps clear of it
    assert not np.array_equal(late.inputs, without.inputs)
    assert late.clearance[k_on, 1] > 1.0
    _assert_bounded(late)
    _assert_safe(late)
    assert without.clearance.shape[1] == 3
    assert metrics.tracking_error(late)["final_position"] < FINAL_ERROR_M


def test_late_obstacle_times_must_match_the_obstacles(scenarios) -> None:
    with pytest.raises(ValueError, match="obstacle_appear_times"):
        simulate(scenarios["circle"], "mpc", steps=2,
                 disturbances=Disturbances(obstacle_appear_times=(0.0, 1.0)))


@pytest.mark.parametrize(
    ("field_name", "value"),
    [
        ("noise_std", (0.1, 0.1)),
        ("noise_std", (0.1, -0.1, 0.0)),
        ("noise_std", (0.1, math.nan, 0.0)),
        ("noise_std", (0.1, math.inf, 0.0)),
        ("noise_std", 0.1),
        ("noise_std", ("a", 0.0, 0.0)),
        ("current", (0.2, 0.0, 0.0)),
        ("current", (math.nan, 0.0)),
        ("current", 0.2),
        ("plant", "rk45"),
        ("substeps", 0),
        ("substeps", 2.0),
        ("substeps", True),
        ("seed", 1.5),
        ("seed", True),
        ("obstacle_appear_times", (-1.0,)),
        ("obstacle_appear_times", (math.nan, None)),
        ("obstacle_appear_times", (math.inf,)),
    ],
)
def test_invalid_disturbances_name_the_field(field_name, value) -> None:
    with pytest.raises(ValueError, match=f"Disturbances.{field_name}"):
        Disturbances(**{field_name: value})


@pytest.mark.parametrize("start, inside", [
    ((5.1, 2.0), [(0, 0.1 - 0.2)]),     # 0.1 m from the point obstacle, hull radius 0.2 m
    ((5.2, 2.0), []),                   # on the inflated boundary: clear
    ((1.0, 1.0), []),                   # the scenario's own start
    ((9.0, 4.0), [(1, -0.2)]),          # on the segment itself
])
def test_obstacles_containing_start(scenarios, start, inside) -> None:
    scenario = dataclasses.replace(scenarios["polyline"], initial_state=(*start, 0.0))
    found = obstacles_containing_start(scenario)
    assert [i for i, _ in found] == [i for i, _ in inside]
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    for (i, clearance), (_, expected) in zip(found, inside):
        by_hand = _clearance_by_hand(np.array(start), packed.a[i], packed.b[i], packed.radius[i])
        assert clearance == pytest.approx(by_hand, abs=1e-12)
        assert clearance == pytest.approx(expected, abs=1e-12)
