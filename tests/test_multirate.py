"""The re-planner at its own, slower rate (issue 11, item 3): every k-th sample.

References: runs recorded with the commit before this feature (``tests/data/
record_before_multirate.py``) for k = 1, and for k > 1 the plan interpolated again here
with numpy (``np.interp`` per column, the heading unwrapped first), not with the module's
tables or kernel.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import tomllib
import warnings
from pathlib import Path

import numpy as np
import pytest

import rti_mpc
from rti_mpc.errors import ScenarioError
from rti_mpc.model import euler_step
from rti_mpc.multirate import PlanSampler, plan_sample_times, replan_every
from rti_mpc.plant import DynamicPlant
from rti_mpc.replanner import Replanner
from rti_mpc.scenario import load_scenario, scenario_from_dict, scenario_listing

HERE = Path(__file__).resolve().parent
BEFORE = np.load(HERE / "data" / "before_multirate.npz")
CURRENT = rti_mpc.Disturbances(current=(0.2, 0.0), substeps=10)


def slower(scenario: rti_mpc.Scenario, every: int, horizon: int | None = None) -> rti_mpc.Scenario:
    """``scenario`` with its re-planner ``every`` samples apart (and optionally its horizon)."""
    changes: dict = {"dt": every * scenario.dt}
    if horizon is not None:
        changes.update(horizon=horizon, control_horizon=min(horizon,
                                                            scenario.replanner.control_horizon))
    return dataclasses.replace(scenario,
                               replanner=dataclasses.replace(scenario.replanner, **changes))


def wrap(angle):
    return (np.asarray(angle) + math.pi) % (2 * math.pi) - math.pi


def interpolate_plan(plan: np.ndarray, every: int, phase: int, rows: int, heading: int | None
                     ) -> np.ndarray:
    """The plan at tracker stages j = 0..rows-1, ``phase`` samples after it: numpy's own way."""
    stages = np.arange(plan.shape[0]) * every  # the plan's times in samples
    times = phase + np.arange(rows)
    out = np.empty((rows, plan.shape[1]))
    for c in range(plan.shape[1]):
        column = np.unwrap(plan[:, c]) if c == heading else plan[:, c]
        out[:, c] = np.interp(times, stages, column)  # holds the last value beyond the end
    return out


# --------------------------------------------------------------------------- k = 1


# otter-circle's re-planner when it was recorded (its file re-plans every third sample now)
RECORDED_REPLANNER = {"otter-circle": dict(dt=0.1, horizon=30, control_horizon=10)}


@pytest.mark.parametrize("name", ["circle", "otter-circle"])
def test_every_sample_is_the_controller_before_this_feature(name):
    """k = 1 (the re-planner's dt is the sample time): the recorded whole run.

    Recorded before the unit-free QP became the default: the SI-unit QP, equilibrated by
    OSQP (10 passes) with OSQP's own relaxation (1.6), without the bound check of "solved"
    inputs, is put back, and so is one QP a sample where a plan stalls (the Otter's, from
    rest). The circle (OSQP) is the recording to the bit; otter-circle (DAQP)
    to 1e-9 of each field's largest value, because the dense backend's condensing has summed in another order
    since (a backward recursion for the Hessian: 2e-13 m and 5e-11 N apart over the whole
    run when it came in).
    """
    scenario = load_scenario(name).with_solver(unit_scaling=False, scaling=10,
                                                bound_tolerance=math.inf, relaxation=1.6,
                                                stall_iterations=0)
    if name in RECORDED_REPLANNER:  # the file has re-planned more slowly since
        scenario = dataclasses.replace(scenario, replanner=dataclasses.replace(
            scenario.replanner, **RECORDED_REPLANNER[name]))
    assert rti_mpc.Controller.from_scenario(scenario).replan_every == 1
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        result = rti_mpc.simulate(scenario, disturbances=CURRENT)
    for field in ("states", "inputs", "forces"):
        recorded = BEFORE[f"{name}_{field}"]
        if scenario.tracker.solver.backend == "osqp":
            np.testing.assert_array_equal(getattr(result, field), recorded, err_msg=f"{name} {field}")
        else:
            scale = max(1.0, float(np.abs(recorded).max(initial=0.0)))
            np.testing.assert_allclose(getattr(result, field), recorded, rtol=0, atol=1e-9 * scale,
                                       err_msg=f"{name} {field}")


# --------------------------------------------------------------------------- the tables


def test_sample_times_interpolate_and_hold_the_end():
    lo, hi, w = plan_sample_times(3, 2, 8)
    # phase 1, stage j: plan stage (1 + j) / 3, held at stage 2 from sample 6 on
    assert lo[1].tolist() == [0, 0, 1, 1, 1, 2, 2, 2, 2]
    assert hi[1].tolist() == [1, 1, 2, 2, 2, 2, 2, 2, 2]
    np.testing.assert_allclose(w[1], [1 / 3, 2 / 3, 0, 1 / 3, 2 / 3, 0, 0, 0, 0])
    assert lo.shape == hi.shape == w.shape == (3, 9)
    assert replan_every(0.3, 0.1) == 3 and replan_every(0.1, 0.1) == 1
    assert replan_every(0.25, 0.1) is None and replan_every(0.05, 0.1) is None


def test_the_heading_is_interpolated_on_the_shortest_arc():
    """A plan crossing the +-pi branch cut: the stage between is near pi, not near 0."""
    controller = rti_mpc.Controller(
        rti_mpc.CircleReference(10.0, 0.5),
        replanner=rti_mpc.ReplannerSettings(horizon=3, dt=0.1),
        tracker=rti_mpc.TrackerSettings(horizon=6, dt=0.05))
    sampler = controller._sampler
    assert isinstance(sampler, PlanSampler) and controller.replan_every == 2
    plan = np.array([[0.0, 0.0, 3.0], [1.0, 0.5, 3.1], [2.0, 1.0, -3.1], [3.0, 1.5, -3.0]])
    reference = np.zeros((7, 3))
    for phase in (0, 1):
        sampler.fill(plan, phase, reference)
        expected = interpolate_plan(plan, 2, phase, 7, heading=2)
        np.testing.assert_allclose(reference[:, :2], expected[:, :2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(wrap(reference[:, 2] - expected[:, 2]), 0.0, atol=1e-12)
    # phase 0, stage 3 is half-way from 3.1 to -3.1 the short way round: pi
    sampler.fill(plan, 0, reference)
    assert abs(wrap(reference[3, 2] - math.pi)) < 1e-12
    assert reference[3, 2] == pytest.approx(math.pi, abs=1e-12)  # on the lower row's branch


# --------------------------------------------------------------------------- k > 1 closed loops


def _closed_loop(scenario, steps, record):
    controller = rti_mpc.Controller.from_scenario(scenario)
    plant = DynamicPlant(scenario.vehicle_model, substeps=10) \
        if scenario.dynamic else None
    x = np.array(scenario.initial_state, float)
    for n in range(steps):
        u = np.array(controller.step(x, n * scenario.dt))
        record(n, controller)
        x = plant.step(x, u, scenario.dt) if plant is not None else \
            euler_step(x, u, scenario.dt)
    return controller


@pytest.mark.parametrize("name, every", [("circle", 3), ("otter-circle", 4)])
def test_the_tracker_follows_the_plan_at_its_own_times(name, every):
    """Between re-plans the tracker's reference is the last plan interpolated (numpy, 1e-12)."""
    scenario = slower(load_scenario(name), every)
    last_plan = {}
    seen_phases = set()

    def check(n, controller):
        info = controller.info
        assert info.replanned == (n % every == 0)
        if info.replanned:
            last_plan["plan"] = controller.plan.copy()
        phase = n % every
        seen_phases.add(phase)
        plan_model = controller.replanner.model
        track_model = controller.tracker.model
        expected = interpolate_plan(last_plan["plan"], every, phase,
                                    controller.tracker.settings.horizon + 1,
                                    plan_model.heading_index)
        columns = [track_model.state_names.index(s) for s in plan_model.state_names]
        reference = controller.tracker.cost.reference[:, columns]
        np.testing.assert_allclose(reference, expected, rtol=0, atol=1e-12)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        _closed_loop(scenario, 40, check)
    assert seen_phases == set(range(every))


def test_a_sample_without_a_re_plan_does_only_the_trackers_work(monkeypatch):
    """The re-planner runs at every k-th sample; prepare + feedback is step, to the bit."""
    scenario = slower(load_scenario("circle"), 3)
    calls = {"prepare": 0, "feedback": 0}
    prepare, feedback = Replanner._prepare_checked, Replanner._feedback_checked

    def counted(kind, method):
        def wrapper(self, *args):
            calls[kind] += 1
            return method(self, *args)
        return wrapper

    split = rti_mpc.Controller.from_scenario(scenario)
    whole = rti_mpc.Controller.from_scenario(scenario)
    eta_split = eta_whole = np.array(scenario.initial_state, float)
    monkeypatch.setattr(Replanner, "_prepare_checked", counted("prepare", prepare))
    monkeypatch.setattr(Replanner, "_feedback_checked", counted("feedback", feedback))
    for n in range(30):
        t = n * scenario.dt
        before = dict(calls)
        split.prepare(t)
        mid = dict(calls)
        u_split = np.array(split.feedback(eta_split))
        if n % 3:
            # nothing of the re-planner's in either phase
            assert calls == before
        else:
            assert mid["prepare"] == before["prepare"] + 1
            assert calls["feedback"] == before["feedback"] + 1
        u_whole = np.array(whole.step(eta_whole, t))
        np.testing.assert_array_equal(u_split, u_whole)
        eta_split = euler_step(eta_split, u_split, scenario.dt)
        eta_whole = euler_step(eta_whole, u_whole, scenario.dt)
    assert calls == {"prepare": 20, "feedback": 20}  # 10 re-plans for each controller


def test_a_slower_re_planner_on_the_remus_is_clear_and_reaches_the_goal():
    """remus100-polyline with the re-planner at 0.3 s and its 30 stages: 9 s of look-ahead.

    Measured (DynamicPlant, 10 RK4 sub-steps, 0.2 m/s current along +x): min clearance
    0.79 m, nearest pass to the goal 0.08 m, RMS 0.584 m (at 0.1 s and 40 stages, 4 s:
    0.18 m, 0.29 m, 0.658 m).
    """
    scenario = load_scenario(HERE / "fixtures" / "remus100-polyline.toml")
    assert rti_mpc.Controller.from_scenario(scenario).replan_every == 3
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        result = rti_mpc.simulate(scenario, disturbances=CURRENT)
    assert np.min(result.clearance) > 0.5
    goal = np.asarray(scenario.reference.goal[:2])
    assert np.min(np.hypot(*(result.states[:, :2] - goal).T)) < 0.5
    model = scenario.vehicle_model
    assert np.all(result.forces >= np.array(model.input_lower) - 1e-9)
    assert np.all(result.forces <= np.array(model.input_upper) + 1e-9)
    # the re-planner's time is spent at every third sample only
    assert np.count_nonzero(result.replanner_time) == math.ceil(scenario.steps / 3)


def test_the_clearance_is_measured_at_every_sample_against_moving_obstacles():
    """Between re-plans info.clearance is the measured state's, against the obstacles now."""
    obstacle = rti_mpc.CircleObstacle((6.0, 0.5), 0.3, velocity=(-0.5, 0.0))
    reference = rti_mpc.WaypointReference(((0.0, 0.0), (12.0, 0.0)), (0.0, 12.0))
    settings = dict(limits=rti_mpc.Limits(2.0, 1.0, 1.0))
    controller = rti_mpc.Controller(
        reference, [obstacle], replanner=rti_mpc.ReplannerSettings(dt=0.2, **settings),
        tracker=rti_mpc.TrackerSettings(dt=0.05, **settings), vehicle_radius=0.2)
    eta = np.zeros(3)
    for n in range(40):
        t = n * 0.05
        u = np.array(controller.step(eta, t))
        centre = np.array(obstacle.center) + t * np.array(obstacle.velocity)
        expected = math.hypot(*(eta[:2] - centre)) - 0.5
        assert controller.info.clearance == pytest.approx(expected, abs=1e-12)
        eta = euler_step(eta, u, 0.05)


# --------------------------------------------------------------------------- settings and files


def test_a_re_planner_dt_that_is_no_multiple_is_refused():
    with pytest.raises(ValueError, match=r"replanner\.dt: expected the tracker's dt \(0\.1\) or "
                                         r"an integer multiple"):
        rti_mpc.Controller(rti_mpc.CircleReference(10.0, 0.5),
                           replanner=rti_mpc.ReplannerSettings(dt=0.25),
                           tracker=rti_mpc.TrackerSettings(dt=0.1))
    with pytest.raises(ValueError, match=r"replanner\.dt"):
        rti_mpc.Controller(rti_mpc.CircleReference(10.0, 0.5),
                           replanner=rti_mpc.ReplannerSettings(dt=0.05),
                           tracker=rti_mpc.TrackerSettings(dt=0.1))


CIRCLE = tomllib.loads((HERE / "fixtures" / "circle.toml").read_text())


@pytest.mark.parametrize("value, words", [
    (0.12, "expected the sample time dt (0.05) or an integer multiple of it, got 0.12"),
    (0.025, "integer multiple"),
    (0.0, "expected a number > 0"),
    (math.inf, "finite"),
    ("0.1", "expected a number"),
])
def test_a_bad_re_planner_dt_in_a_file_names_the_key(value, words):
    data = copy.deepcopy(CIRCLE)
    data["replanner"]["dt"] = value
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, "slow.toml")
    assert info.value.key == "replanner.dt" and "slow.toml" in str(info.value)
    assert words in str(info.value), str(info.value)


def test_a_re_planner_dt_in_a_file_loads_and_lists_back():
    data = copy.deepcopy(CIRCLE)
    data["replanner"]["dt"] = 0.15
    scenario = scenario_from_dict(data, "slow.toml")
    assert scenario.replanner.dt == 0.15 and scenario.tracker.dt == scenario.dt == 0.05
    assert rti_mpc.Controller.from_scenario(scenario).replan_every == 3
    text = scenario_listing(scenario)
    assert "\n[replanner]\n" in text and "dt = 0.15" in text
    assert scenario_from_dict(tomllib.loads(text), "slow.toml") == scenario
    # without the key: a comment says what that means
    assert "# dt not set: the sample time" in scenario_listing(load_scenario("circle"))


def test_between_re_plans_the_re_planner_is_reported_as_not_run():
    """``info.replanner`` keeps the last re-plan's numbers; a failure there must not be
    reported again at the samples that do not re-plan (k = 3)."""
    scenario = slower(load_scenario("circle"), 3)
    controller = rti_mpc.Controller.from_scenario(scenario)
    eta = np.array(scenario.initial_state, float)
    controller.step(eta, 0.0)
    controller.info.replanner.fallback = True  # as if the re-plan had fallen back
    assert controller.info.fallback
    controller.step(eta, scenario.dt)
    assert not controller.info.replanned and not controller.info.fallback
    result = rti_mpc.simulate(scenario, steps=9)
    between = np.arange(9) % 3 != 0
    assert (result.replanner_status[between] == 0).all()
    assert (result.iterations[between, 0] == 0).all()
    assert (result.replanner_status[~between] == int(rti_mpc.SolverStatus.SOLVED)).all()
