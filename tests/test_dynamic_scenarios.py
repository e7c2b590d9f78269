"""Real vehicles (issue 11): the built-in dynamic scenarios on the DynamicPlant, and the baseline.

Each dynamic scenario (copies in ``tests/fixtures``; a test checks the built-ins are
the same files) runs the two-layer controller with the tracker on the vehicle's 3-DOF
model against :class:`rti_mpc.DynamicPlant` (RK4, 10 sub-steps a sample, a 0.2 m/s
current), and beside it the issue's baseline: today's kinematic controller through a PI
velocity loop (``tests/velocity_loop.py``) into the same plant. The bounds below are the
values measured on this branch with a margin (measured -> bound), stated per scenario.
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
import velocity_loop

import rti_mpc
import rti_mpc.backends.daqp_backend as daqp_backend
import rti_mpc.metrics
from rti_mpc.errors import ScenarioError
from rti_mpc.models import preset
from rti_mpc.plant import DynamicPlant
from rti_mpc.scenario import load_scenario, scenario_from_dict

FIXTURES = Path(__file__).resolve().parent / "fixtures"
DYNAMIC = ("otter-circle", "remus100-polyline", "supply-circle")
CURRENT = (0.2, 0.0)  # [m/s] along +x: a head current on parts of every run

# measured RMS [m] of the dynamic MPC at CURRENT -> the bound the test holds it to
RMS_BOUND = {"otter-circle": 0.30,        # measured 0.167 (re-planner at 0.3 s, 3 s ahead)
             "remus100-polyline": 0.80,   # measured 0.584 (re-planner at 0.3 s, 9 s ahead)
             "supply-circle": 1.20}       # measured 0.857 (re-planner at 3 s; DAQP, unit_scaling)
# the goal: the polyline's last waypoint passed within this [m] (an AUV without astern
# thrust cannot hold station: it passes its goal, measured 0.08 m), a circle's end of the
# reference within this at the last sample (measured 0.10 and 0.08 m)
GOAL_BOUND = {"otter-circle": 0.5, "remus100-polyline": 0.5, "supply-circle": 0.5}

_RUNS: dict = {}


def _run(name: str, how: str, current=CURRENT) -> dict:
    key = (name, how, current)
    if key not in _RUNS:
        with warnings.catch_warnings():
            # the baseline stalls in front of obstacles, which the controller reports
            warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
            _RUNS[key] = velocity_loop.run(load_scenario(FIXTURES / f"{name}.toml"), how,
                                           current=current)
    return _RUNS[key]


def _goal_distance(name: str, result: dict) -> float:
    scenario = load_scenario(FIXTURES / f"{name}.toml")
    goal = scenario.reference.goal
    if goal is None:
        return result["final_error"]
    return float(np.min(np.hypot(*(result["states"][:, :2] - np.asarray(goal[:2])).T)))


@pytest.mark.parametrize("name", DYNAMIC)
def test_builtin_is_the_fixture(name):
    builtin = (Path(rti_mpc.__file__).parent / "scenarios" / f"{name}.toml").read_text()
    assert builtin == (FIXTURES / f"{name}.toml").read_text()


@pytest.mark.parametrize("name", DYNAMIC)
def test_dynamic_mpc_on_the_dynamic_plant(name):
    """0 collisions, the goal reached, RMS within its bound, every command inside the box."""
    r = _run(name, "mpc")
    model = load_scenario(FIXTURES / f"{name}.toml").vehicle_model
    assert r["collisions"] == 0 and r["min_clearance"] > 0.0, r["min_clearance"]
    assert r["rms"] <= RMS_BOUND[name], r["rms"]
    assert _goal_distance(name, r) <= GOAL_BOUND[name]
    # exactly inside: the tracker's QP holds the box, the plant clips nothing
    assert np.all(r["commands"] >= np.array(model.input_lower) - 1e-9)
    assert np.all(r["commands"] <= np.array(model.input_upper) + 1e-9)
    assert np.isfinite(r["states"]).all()


@pytest.mark.parametrize("name", DYNAMIC)
def test_dynamic_mpc_beats_the_kinematic_mpc_through_a_velocity_loop(name):
    """Issue 11's closing note: avoid every collision the baseline makes, half its RMS or better.

    Measured at a 0.2 m/s current along +x (dynamic MPC vs baseline, RMS [m], collisions,
    min clearance [m]), each with its file's re-planner (every third sample):
    otter-circle 0.167 vs 1.17, 0 vs 1, 0.19 vs -0.31 (re-planning every sample the
    baseline stalled in front of the obstacle instead, 7.73 m, the MPC 0.190 m);
    remus100-polyline 0.584 vs 1.46, 0 vs 0, 0.79 vs 0.58 (at 0.1 s and 40 stages the
    baseline collided, 1.67 m, clearance -0.13 m); supply-circle 0.857 vs 2.14, 0 vs 0,
    1.17 vs 0.75 (re-planning every second, a 30-stage tracker: 0.840 vs 2.48; 1.10 m with
    the tracker's DAQP in newtons: ``unit_scaling`` in the file).
    """
    mpc, baseline = _run(name, "mpc"), _run(name, "baseline")
    assert mpc["collisions"] == 0
    assert mpc["rms"] <= 0.5 * baseline["rms"], (mpc["rms"], baseline["rms"])
    assert baseline["inside_bounds"]  # the loop's allocation clips: a fair baseline


_DIRECTIONS = [pytest.param(name, current, id=f"{name}-{where}")
               for name in DYNAMIC
               for current, where in (((0.0, 0.2), "north"), ((-0.2, 0.0), "west"),
                                      ((0.0, -0.2), "south"))]


@pytest.mark.parametrize("name, current", _DIRECTIONS)
def test_other_current_directions_stay_clear_and_inside_the_bounds(name, current):
    """The same 0.2 m/s from the other three directions: no collision, inputs inside, RMS bounded.

    The halving is claimed at CURRENT only. Measured (dynamic MPC vs baseline RMS [m],
    north / west / south): remus100-polyline 0.88 / 0.56 / 0.60 vs 1.00 / 0.97 / 1.14
    (better, not half); otter-circle 0.17 / 0.19 / 0.17 vs 0.55 / 0.33 / 0.67;
    supply-circle 0.93 / 1.00 / 0.92 vs 1.47 / 1.18 / 1.87 (re-planning every sample:
    otter-circle 0.18 / 0.18 / 0.17 vs 0.91 / 0.47 / 1.03, supply-circle 0.90 / 0.93 /
    0.85 vs 1.84 / 1.57 / 2.02). The supply vessel's north run
    was 5.35 m with the tracker's DAQP in newtons: capped QPs (fallbacks) past the
    obstacle left its heading 0.6 rad behind and the hull 10 m outside the circle for a
    minute (the file's ``unit_scaling`` since; a tracker predicting with the true current
    drifted too, 16 m, so the current's prediction error was not the cause).
    """
    r = _run(name, "mpc", current)
    assert r["collisions"] == 0
    assert r["inside_bounds"]
    assert r["rms"] <= 2.0 * RMS_BOUND[name], r["rms"]


def test_a_given_model_gets_no_damping_by_default():
    """The kinematic default's 10 on the yaw rate [rad/s] is not put on a yaw moment [N m].

    With 3 inputs the supply vessel used to keep it: 10 per (N m)^2 where its tracking
    cost is 1e-15 per (N m)^2 froze the moment at its linearisation point whenever it
    acted (measured in newtons at the current towards +y: -0.12 of its bound held from
    156 s to 190 s while the plan turned the other way, the heading 0.64 rad behind).
    """
    supply = preset("supply")
    assert rti_mpc.TrackerSettings(model=supply).damping == (0.0, 0.0, 0.0)
    # also through a replace of settings made for the kinematic model, as from_scenario does
    kinematic = rti_mpc.TrackerSettings()
    assert kinematic.damping == (0.0, 0.0, 10.0)
    assert dataclasses.replace(kinematic, model=supply).damping == (0.0, 0.0, 0.0)
    assert load_scenario(FIXTURES / "supply-circle.toml").tracker.damping == (0.0, 0.0, 0.0)
    assert rti_mpc.TrackerSettings(model=supply, damping=(0.0, 0.0, 1e-12)).damping[2] == 1e-12


@pytest.mark.parametrize("unit_scaling, stages", [(True, None), (False, None), (True, (30, 10)),
                                                   (False, (30, 10))])
@pytest.mark.parametrize("solver", ["daqp", "box kernel"])
def test_daqp_needs_the_inputs_in_their_bounds_on_the_supply_vessel(unit_scaling, stages, solver,
                                                                   kernel_statuses):
    """The supply-circle file's ``unit_scaling``: in newtons, DAQP cycles on the tracker's QP.

    The whole run at the current towards +y, the tracker's QPs. Measured with the
    file's 20-stage tracker: scaled, none capped and a median of 1 iteration; in SI
    units 5 capped at 1000 iterations (each a fallback to the previous solution) and a
    median of 15. With the 30 stages (and 10 free) it had before: 135 capped, a median
    of 479; scaled, none and 1. The backend solves this QP (only bounds) with its box
    kernel, whose multiplier test is relative to the size of its terms: in either unit
    none capped, a median of at most 3 iterations (the kernel's own statuses: DAQP
    takes over any QP the kernel does not solve, and that must not hide here).
    """
    scenario = load_scenario(FIXTURES / "supply-circle.toml")
    assert scenario.tracker.solver.unit_scaling
    scenario = scenario.with_solver(("tracker",), unit_scaling=unit_scaling)
    if stages is not None:
        scenario = dataclasses.replace(scenario, tracker=dataclasses.replace(
            scenario.tracker, horizon=stages[0], control_horizon=stages[1]))
    controller = rti_mpc.Controller.from_scenario(scenario)
    assert controller.tracker.core.backend.box
    controller.tracker.core.backend.box = solver == "box kernel"
    plant = DynamicPlant(scenario.vehicle_model, current=(0.2, math.pi / 2))
    x = np.array(scenario.initial_state)
    capped, iterations = 0, []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        for k in range(scenario.steps):
            nu = controller.step(x, k * scenario.dt)
            capped += controller.tracker.info.status is rti_mpc.SolverStatus.MAX_ITER_REACHED
            iterations.append(controller.tracker.info.iterations)
            x = plant.step(x, nu, scenario.dt)
    if solver == "box kernel":
        assert (len(kernel_statuses) >= scenario.steps
                and set(kernel_statuses) == {daqp_backend.box_qp.SOLVED})
    if unit_scaling or solver == "box kernel":
        assert capped == 0 and np.median(iterations) <= 3
    elif stages is None:
        assert capped >= 1 and np.median(iterations) >= 10
    else:
        assert capped >= 20 and np.median(iterations) >= 100


def test_simulate_drives_the_dynamic_plant_as_an_independent_loop_does():
    """``simulate`` on a dynamic scenario matches a hand-written loop over DynamicPlant."""
    scenario = load_scenario(FIXTURES / "otter-circle.toml")
    n = 120
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        result = rti_mpc.simulate(scenario, steps=n,
                                  disturbances=rti_mpc.Disturbances(current=CURRENT, substeps=10))
    loop = velocity_loop.run(scenario, "mpc", current=CURRENT, steps=n, substeps=10)
    np.testing.assert_allclose(result.states, loop["states"], rtol=0, atol=1e-9)
    np.testing.assert_allclose(result.forces, loop["commands"], rtol=0, atol=1e-9)
    assert result.states.shape == (n + 1, 6) and result.inputs.shape == (n, 3)
    # the recorded velocities are the plant's, the applied forces inside the box
    np.testing.assert_array_equal(result.inputs, result.states[:-1, 3:6])
    assert np.all(result.forces_applied <= result.force_upper + 1e-9)
    assert np.all(result.forces_applied >= result.force_lower - 1e-9)
    assert list(result.input_names) == ["T_port [N]", "T_starboard [N]"]
    # the metrics use the pose of the 6-vector states: the loop's own RMS, to rounding
    assert math.isclose(rti_mpc.metrics.summary(result)["rms_error_m"], loop["rms"],
                        rel_tol=1e-9)


def test_backstepping_refuses_a_dynamic_vehicle():
    with pytest.raises(ValueError, match="backstepping"):
        rti_mpc.simulate(load_scenario(FIXTURES / "otter-circle.toml"), "backstepping", steps=1)


def test_dynamic_result_saves_and_loads(tmp_path):
    scenario = load_scenario(FIXTURES / "remus100-polyline.toml")
    result = rti_mpc.simulate(scenario, steps=5)
    result.save_npz(tmp_path / "r.npz")
    again = rti_mpc.SimResult.load_npz(tmp_path / "r.npz")
    np.testing.assert_array_equal(again.forces, result.forces)
    np.testing.assert_array_equal(again.states, result.states)
    result.save_csv(tmp_path / "r.csv")
    rows = (tmp_path / "r.csv").read_text().splitlines()
    assert len(rows) == 6 and len(rows[1].split(",")) == len(rows[0].split(","))


# --------------------------------------------------------------------------- the loader

BASE = tomllib.loads((FIXTURES / "otter-circle.toml").read_text())


def _load(changes: dict, tmp_path: Path | None = None):
    data = copy.deepcopy(BASE)
    for dotted, value in changes.items():
        *head, last = dotted.split(".")
        node = data
        for part in head:
            node = node[part]
        if value is None:
            del node[last]
        else:
            node[last] = value
    return scenario_from_dict(data, "in-code.toml")


def test_a_preset_vehicle_loads_with_its_model():
    s = _load({})
    otter = preset("otter")
    assert s.vehicle_preset == "otter" and s.dynamic
    assert s.vehicle_model.input_names == otter.input_names
    assert s.vehicle_model.input_lower == otter.input_lower
    assert s.tracker.model is s.vehicle_model
    assert s.replanner.model is None and s.replanner.limits.v == 0.1
    # a 3-value state is a pose at rest
    assert s.initial_state == (0.0, -15.0, 0.0, 0.0, 0.0, 0.0)
    controller = rti_mpc.Controller.from_scenario(s)
    assert controller.tracker.model is s.vehicle_model
    assert controller.step(s.initial_state, 0.0).shape == (2,)


def test_a_full_state_and_u_min_load():
    s = _load({"vehicle.initial_state": [1.0, 2.0, 0.5, 1.0, 0.1, 0.01], "limits.u_min": 0.5})
    assert s.initial_state == (1.0, 2.0, 0.5, 1.0, 0.1, 0.01)
    assert s.min_surge == 0.5
    assert s.replanner.model.input_lower == (0.5, -0.1, -0.3)
    assert s.replanner.model.input_upper == (2.0, 0.1, 0.3)


def test_the_same_file_loads_as_equal_scenarios():
    assert load_scenario("remus100-polyline") == load_scenario("remus100-polyline")


@pytest.mark.parametrize("changes, key, words", [
    ({"vehicle.preset": "titanic"}, "vehicle.preset", "expected one of"),
    ({"vehicle.preset": None}, "vehicle.preset", "missing required key"),
    ({"vehicle.model": "kinematic"}, "vehicle.preset", "kinematic model has no preset"),
    ({"vehicle.initial_state": [0.0, 0.0, 0.0, 1.0]}, "vehicle.initial_state", "6 numbers"),
    ({"vehicle.initial_state": [0.0, 0.0, 0.0, 1.0, 0.0, math.nan]}, "vehicle.initial_state",
     "element 5"),
    ({"vehicle.parameters": {"m": 1.0}}, "vehicle.parameters.m", "unknown key"),
    ({"tracker.R": [1e-4, 1e-4, 1e-4]}, "tracker.R", "2 numbers"),
    ({"tracker.R_delta": [1e-3]}, "tracker.R_delta", "2 numbers"),
    ({"limits.u_min": 2.0}, "limits.u_min", "below limits.u"),
    ({"limits.u_min": -3.0}, "limits.u_min", ">= -2"),
    ({"limits.u_min": 0.5, "limits.dr": 1.0}, "limits.dr", "do not combine"),
], ids=["unknown-preset", "no-preset", "preset-on-kinematic", "four-states", "nan-state",
        "parameters", "R-of-the-kinematic-size", "R_delta-short", "u_min-too-high",
        "u_min-too-low", "u_min-with-rate-bounds"])
def test_refused_vehicle_keys_name_the_file_and_key(changes, key, words):
    with pytest.raises(ScenarioError) as info:
        _load(changes)
    err = info.value
    assert err.key == key, str(err)
    assert "in-code.toml" in str(err) and key in str(err) and words in str(err), str(err)


def test_u_min_on_a_kinematic_vehicle_is_refused():
    data = tomllib.loads((FIXTURES / "circle.toml").read_text())
    data["limits"]["u_min"] = 1.0
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, "circle.toml")
    assert info.value.key == "limits.u_min" and "fossen3dof" in str(info.value)


def test_plots_of_a_dynamic_run(tmp_path):
    pytest.importorskip("matplotlib")
    from rti_mpc import plotting

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        result = rti_mpc.simulate(load_scenario(FIXTURES / "remus100-polyline.toml"), steps=30)
    fig = plotting.plot_forces_and_velocities(result)
    visible = [ax for ax in fig.axes if ax.get_visible()]
    assert len(visible) == 3 + 2  # u, v, r and the two inputs (thrust, rudder)
    paths = plotting.save_all(result, tmp_path, "remus")
    assert [p.name for p in paths][-1] == "remus_forces.png"
    assert all(p.stat().st_size > 0 for p in paths)
    kinematic = rti_mpc.simulate(load_scenario("circle"), steps=3)
    with pytest.raises(ValueError, match="dynamic"):
        plotting.plot_forces_and_velocities(kinematic)


def test_the_command_line_runs_only_the_mpc_on_a_dynamic_vehicle(tmp_path, capsys):
    from rti_mpc import cli

    assert cli.main(["run", "otter-circle", "--steps", "5", "--no-plots",
                     "--out", str(tmp_path)]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "otter-circle_mpc.csv", "otter-circle_mpc.npz", "summary.json"]
    assert cli.main(["run", "otter-circle", "--controller", "backstepping", "--steps", "5",
                     "--no-plots", "--out", str(tmp_path)]) == 2
    assert "only the MPC drives" in capsys.readouterr().err
