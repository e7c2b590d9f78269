"""Scenario files: every refusal names the file and the dotted key; valid files load."""

from __future__ import annotations

import copy
import dataclasses
import inspect
import json
import math
import re
import tomllib
from pathlib import Path

import numpy as np
import pytest

from rti_mpc import Controller
from rti_mpc.errors import ScenarioError
from rti_mpc.geometry import (
    CircleObstacle,
    CircleReference,
    PointObstacle,
    SegmentObstacle,
    WaypointReference,
    pack_obstacles,
)
from rti_mpc.scenario import (
    MAX_HORIZON,
    MAX_STEPS,
    PAPER_PROFILE,
    Scenario,
    _construct,
    _Table,
    file_defaults,
    list_builtin_scenarios,
    load_scenario,
    scenario_from_dict,
    scenario_listing,
)
from rti_mpc.settings import (
    BacksteppingSettings,
    Limits,
    ReplannerSettings,
    SolverSettings,
    TrackerSettings,
)

# the shared scenario files (/work/shared/scenarios), shipped with the tests
FIXTURES = Path(__file__).resolve().parent / "fixtures"
INF, NAN = math.inf, math.nan
DELETE = object()

# Every key of the format, optional ones included, so each can be mutated.
VALID_TEXT = """
name = "test"
dt = 0.05
steps = 10

[reference]
type = "waypoints"
points = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0]]
times = [0.0, 2.0, 4.0]
goal = [4.0, 4.0, 1.5707963267948966]

[vehicle]
initial_state = [0.0, -1.0, 0.0]
radius = 0.3

[limits]
u = 3.0
v = 2.0
r = 1.0
du = 40.0
dv = 30.0
dr = 10.0

[[obstacles]]
type = "point"
position = [2.0, 0.5]

[[obstacles]]
type = "segment"
start = [3.0, 1.0]
end = [5.0, 2.0]

[[obstacles]]
type = "circle"
center = [1.0, 3.0]
radius = 0.5

[replanner]
horizon = 9
control_horizon = 2
Q = [10.0, 10.0, 0.1]
R = [0.01, 0.01, 0.01]
S_obs = 200.0
zeta = 0.01
obstacle_range = 4.0
reference = "path"
hard_clearance = false
clearance_margin = 0.2
R_delta = [0.1, 0.2, 1.0]

[tracker]
horizon = 8
control_horizon = 3
Q = [10.0, 10.0, 1.0]
Q_terminal = [20.0, 20.0, 2.0]
R = [0.02, 0.02, 0.02]
R_delta = [0.3, 0.3, 3.0]

[backstepping]
k1 = 10.0
k2 = 11.0
"""
VALID = tomllib.loads(VALID_TEXT)
CIRCLE_REFERENCE = {"type": "circle", "radius": 10.0, "omega": 0.5, "center": [1.0, 2.0],
                    "psi0": 0.3, "goal": [0.0, 0.0, 0.0]}


# --------------------------------------------------------------------------- helpers


def toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def to_toml(data: dict) -> str:
    """A minimal TOML writer for scenario-shaped dicts (scalars first, then tables)."""
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append((f"[{k}]", v))
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            tables += [(f"[[{k}]]", x) for x in v]
        else:
            lines.append(f"{k} = {toml_value(v)}")
    for header, table in tables:
        lines += ["", header] + [f"{k} = {toml_value(v)}" for k, v in table.items()]
    return "\n".join(lines) + "\n"


def mutate(data: dict, changes) -> dict:
    """A deep copy of ``data`` with each (dotted key, value) set, or deleted for DELETE."""
    data = copy.deepcopy(data)
    for dotted, value in changes:
        parts = [int(p[1:-1]) if p.startswith("[") else p
                 for p in re.findall(r"\[\d+\]|[^.\[\]]+", dotted)]
        node = data
        for part in parts[:-1]:
            node = node[part]
        if value is DELETE:
            del node[parts[-1]]
        else:
            node[parts[-1]] = copy.deepcopy(value)
    return data


def write(tmp_path: Path, data: dict, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(to_toml(data), encoding="utf-8")
    return path


def assert_refused(path, key: str) -> ScenarioError:
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert err.key == key, str(err)
    assert str(path) in str(err)
    assert key in str(err)
    assert "Traceback" not in str(err)
    return err


def case(key: str, *changes, id: str):
    return pytest.param(changes, key, id=id)


CIRCLE = ("reference", CIRCLE_REFERENCE)
POINTS_2 = ("reference.points", [[0.0, 0.0], [4.0, 0.0]])

REFUSALS = [
    # unknown keys, at every level and per obstacle / reference type
    case("speed", ("speed", 1.0), id="unknown-top"),
    case("reference.foo", ("reference.foo", 1), id="unknown-reference"),
    case("reference.points", CIRCLE, ("reference.points", [[0.0, 0.0]]),
         id="unknown-circle-reference-points"),
    case("reference.radius", ("reference.radius", 1.0), id="unknown-waypoint-reference-radius"),
    case("vehicle.mass", ("vehicle.mass", 10.0), id="unknown-vehicle"),
    case("limits.w", ("limits.w", 1.0), id="unknown-limits"),
    case("obstacles[0].radius", ("obstacles[0].radius", 1.0), id="unknown-point-radius"),
    case("obstacles[1].position", ("obstacles[1].position", [1.0, 1.0]),
         id="unknown-segment-position"),
    case("obstacles[2].start", ("obstacles[2].start", [1.0, 1.0]), id="unknown-circle-start"),
    case("replanner.Np", ("replanner.Np", 9), id="unknown-replanner"),
    case("tracker.S_obs", ("tracker.S_obs", 1.0), id="unknown-tracker-replanner-key"),
    case("backstepping.k3", ("backstepping.k3", 1.0), id="unknown-backstepping"),
    # missing required keys
    *[case(k, (k, DELETE), id=f"missing-{k}") for k in (
        "name", "dt", "steps", "reference", "reference.type", "reference.points",
        "reference.times", "vehicle", "vehicle.initial_state", "limits", "limits.u", "limits.v",
        "limits.r", "obstacles[0].type", "obstacles[0].position", "obstacles[1].start",
        "obstacles[1].end", "obstacles[2].center", "obstacles[2].radius", "replanner",
        "replanner.horizon", "replanner.control_horizon", "replanner.Q", "replanner.R",
        "replanner.S_obs", "tracker", "tracker.horizon",
        "tracker.control_horizon", "tracker.Q", "tracker.Q_terminal", "tracker.R",
        "backstepping.k1", "backstepping.k2")],
    case("reference.radius", CIRCLE, ("reference.radius", DELETE), id="missing-circle-radius"),
    case("reference.omega", CIRCLE, ("reference.omega", DELETE), id="missing-circle-omega"),
    case("reference.goal", ("reference.goal", DELETE), id="path-reference-without-goal"),
    # wrong types (bool is an int in Python; floats are not integers)
    case("name", ("name", 3), id="type-name"),
    case("dt", ("dt", "0.05"), id="type-dt-string"),
    case("dt", ("dt", True), id="type-dt-bool"),
    case("steps", ("steps", True), id="type-steps-bool"),
    case("steps", ("steps", 10.0), id="type-steps-float"),
    case("replanner.horizon", ("replanner.horizon", 9.5), id="type-horizon-float"),
    case("tracker.control_horizon", ("tracker.control_horizon", True), id="type-nc-bool"),
    case("limits.u", ("limits.u", "fast"), id="type-limits-string"),
    case("limits.du", ("limits.du", False), id="type-limits-rate-bool"),
    case("vehicle.radius", ("vehicle.radius", [0.3]), id="type-vehicle-radius"),
    case("replanner.hard_clearance", ("replanner.hard_clearance", 1), id="type-hard-clearance"),
    case("replanner.reference", ("replanner.reference", 1), id="type-replanner-reference"),
    case("replanner.Q", ("replanner.Q", "10"), id="type-Q-string"),
    case("replanner.Q", ("replanner.Q", [10.0, "a", 1.0]), id="type-Q-element"),
    case("tracker.R", ("tracker.R", [0.1, True, 0.1]), id="type-R-bool-element"),
    case("reference.type", ("reference.type", 1), id="type-reference-type"),
    case("reference", ("reference", 3), id="type-reference-not-table"),
    case("vehicle", ("vehicle", [1.0, 2.0]), id="type-vehicle-not-table"),
    case("obstacles", ("obstacles", {"type": "point"}), id="type-obstacles-table"),
    case("obstacles[0]", ("obstacles", [1, 2]), id="type-obstacle-not-table"),
    case("reference.points[1]", ("reference.points[1]", "x"), id="type-waypoint"),
    case("reference.times", ("reference.times", 4.0), id="type-times"),
    case("backstepping", ("backstepping", 12.0), id="type-backstepping"),
    # wrong array lengths
    case("replanner.Q", ("replanner.Q", [10.0, 10.0]), id="len-replanner-Q"),
    case("replanner.R_delta", ("replanner.R_delta", [0.0] * 4), id="len-replanner-R_delta"),
    case("tracker.Q_terminal", ("tracker.Q_terminal", [1.0]), id="len-tracker-Q_terminal"),
    case("tracker.R", ("tracker.R", []), id="len-tracker-R"),
    case("vehicle.initial_state", ("vehicle.initial_state", [0.0, 0.0]), id="len-initial-state"),
    case("reference.goal", ("reference.goal", [4.0, 4.0]), id="len-goal"),
    case("reference.center", CIRCLE, ("reference.center", [0.0, 0.0, 0.0]), id="len-center"),
    case("obstacles[0].position", ("obstacles[0].position", [1.0, 2.0, 3.0]), id="len-position"),
    case("obstacles[1].start", ("obstacles[1].start", [1.0]), id="len-segment-start"),
    case("reference.points[1]", ("reference.points[1]", [4.0, 0.0, 1.0]), id="len-waypoint"),
    # non-finite numbers (TOML allows inf and nan)
    case("dt", ("dt", INF), id="inf-dt"),
    case("dt", ("dt", NAN), id="nan-dt"),
    case("limits.v", ("limits.v", INF), id="inf-limits"),
    case("limits.dr", ("limits.dr", NAN), id="nan-limits-rate"),
    case("vehicle.initial_state", ("vehicle.initial_state", [0.0, INF, 0.0]), id="inf-state"),
    case("vehicle.radius", ("vehicle.radius", NAN), id="nan-vehicle-radius"),
    case("obstacles[0].position", ("obstacles[0].position", [NAN, 0.0]), id="nan-position"),
    case("obstacles[2].radius", ("obstacles[2].radius", INF), id="inf-circle-radius"),
    case("reference.times", ("reference.times", [0.0, 2.0, INF]), id="inf-times"),
    case("reference.points[0]", ("reference.points[0]", [-INF, 0.0]), id="inf-waypoint"),
    case("reference.goal", ("reference.goal", [4.0, 4.0, NAN]), id="nan-goal"),
    case("reference.omega", CIRCLE, ("reference.omega", INF), id="inf-omega"),
    case("reference.psi0", CIRCLE, ("reference.psi0", NAN), id="nan-psi0"),
    case("replanner.Q", ("replanner.Q", [NAN, 1.0, 1.0]), id="nan-Q"),
    case("replanner.S_obs", ("replanner.S_obs", NAN), id="nan-S_obs"),
    case("replanner.obstacle_range", ("replanner.obstacle_range", INF), id="inf-range"),
    case("replanner.clearance_margin", ("replanner.clearance_margin", INF), id="inf-margin"),
    case("tracker.R", ("tracker.R", [0.1, -INF, 0.1]), id="inf-tracker-R"),
    case("backstepping.k1", ("backstepping.k1", INF), id="inf-k1"),
    # out-of-range values
    case("dt", ("dt", 0.0), id="zero-dt"),
    case("dt", ("dt", -0.05), id="negative-dt"),
    case("steps", ("steps", 0), id="zero-steps"),
    case("limits.u", ("limits.u", 0.0), id="zero-u"),
    case("limits.v", ("limits.v", -1.0), id="negative-v"),
    case("limits.r", ("limits.r", 0), id="zero-r"),
    case("limits.dv", ("limits.dv", 0.0), id="zero-dv"),
    case("vehicle.radius", ("vehicle.radius", -0.1), id="negative-vehicle-radius"),
    case("obstacles[2].radius", ("obstacles[2].radius", 0.0), id="zero-circle-obstacle-radius"),
    case("obstacles[2].radius", ("obstacles[2].radius", -1.0), id="negative-circle-radius"),
    case("reference.radius", CIRCLE, ("reference.radius", 0.0), id="zero-reference-radius"),
    case("reference.radius", CIRCLE, ("reference.radius", -5.0), id="negative-ref-radius"),
    case("reference.omega", CIRCLE, ("reference.omega", 0.0), id="zero-omega"),
    case("replanner.obstacle_range", ("replanner.obstacle_range", 0.0), id="zero-range"),
    case("replanner.obstacle_range", ("replanner.obstacle_range", -4.0), id="negative-range"),
    case("replanner.zeta", ("replanner.zeta", 0.0), id="zero-zeta"),
    case("replanner.zeta", ("replanner.zeta", -0.01), id="negative-zeta"),
    case("replanner.S_obs", ("replanner.S_obs", -1.0), id="negative-S_obs"),
    case("replanner.clearance_margin", ("replanner.clearance_margin", -0.1), id="neg-margin"),
    *[case(k, (k, [1.0, -0.1, 1.0]), id=f"negative-weight-{k}") for k in (
        "replanner.Q", "replanner.R", "replanner.R_delta", "tracker.Q", "tracker.Q_terminal",
        "tracker.R", "tracker.R_delta")],
    case("replanner.horizon", ("replanner.horizon", 0), id="zero-replanner-horizon"),
    case("tracker.horizon", ("tracker.horizon", -1), id="negative-tracker-horizon"),
    case("replanner.control_horizon", ("replanner.control_horizon", 0), id="zero-nc"),
    case("replanner.control_horizon", ("replanner.control_horizon", 10), id="nc-above-np"),
    case("tracker.control_horizon", ("tracker.control_horizon", 9), id="tracker-nc-above-np"),
    case("backstepping.k1", ("backstepping.k1", 0.0), id="zero-k1"),
    case("backstepping.k2", ("backstepping.k2", -12.0), id="negative-k2"),
    # waypoints
    case("reference.times", ("reference.times", [0.0, 2.0, 2.0]), id="times-not-increasing"),
    case("reference.times", ("reference.times", [0.0, 3.0, 2.0]), id="times-decreasing"),
    case("reference.times", ("reference.times", [0.0, 2.0]), id="times-fewer-than-points"),
    case("reference.times", POINTS_2, id="times-more-than-points"),
    case("reference.points", ("reference.points", [[0.0, 0.0]]), ("reference.times", [0.0]),
         id="one-waypoint"),
    case("reference.points", ("reference.points", []), ("reference.times", []), id="no-waypoints"),
    case("reference.points[1]", ("reference.points[1]", [0.0, 0.0]), id="repeated-waypoint"),
    # enumerations
    case("reference.type", ("reference.type", "spiral"), id="unknown-reference-type"),
    case("obstacles[1].type", ("obstacles[1].type", "polygon"), id="unknown-obstacle-type"),
    case("replanner.reference", ("replanner.reference", "goal"), id="unknown-replanner-ref"),
    # version 2: format, profile, solver sections
    *[case("format", ("format", v), id=f"format-{v!r}") for v in (1, 3, "2", 2.0, True)],
    *[case("profile", ("profile", v), id=f"profile-{v!r}") for v in ("Paper", "library", 1)],
    case("solver", ("solver", 1), id="solver-not-table"),
    case("solver.foo", ("solver", {"foo": 1}), id="unknown-solver-key"),
    case("replanner.solver.tol", ("replanner.solver", {"tol": 1e-3}), id="unknown-layer-solver"),
    case("tracker.solver.rho", ("tracker.solver", {"rho": 0.1}), id="solver-key-not-in-files"),
    case("solver.backend", ("solver", {"backend": "cplex"}), id="unknown-backend"),
    case("solver.backend", ("solver", {"backend": 1}), id="type-backend"),
    case("replanner.solver.backend", ("replanner.solver", {"backend": "qpsolvers:"}),
         id="backend-without-name"),
    case("solver.sqp_iterations", ("solver", {"sqp_iterations": 0}), id="zero-sqp-iterations"),
    case("tracker.solver.max_iter", ("tracker.solver", {"max_iter": 10.0}), id="float-max-iter"),
    case("solver.eps_abs", ("solver", {"eps_abs": -1e-4}), id="negative-eps"),
    case("solver.eps_abs", ("solver", {"eps_abs": 0.0, "eps_rel": 0.0}), id="both-eps-zero"),
    case("replanner.solver.eps_abs", ("solver", {"eps_rel": 0.0}),
         ("replanner.solver", {"eps_abs": 0.0}), id="both-eps-zero-merged"),
    case("solver.time_limit", ("solver", {"time_limit": 0.0}), id="zero-time-limit"),
    case("solver.time_limit", ("solver", {"time_limit": INF}), id="inf-time-limit"),
    case("solver.polishing", ("solver", {"polishing": 1}), id="type-polishing"),
    case("tracker.solver.unit_scaling", ("tracker.solver", {"unit_scaling": "yes"}),
         id="type-unit-scaling"),
    case("replanner.solver.advanced_step", ("replanner.solver", {"advanced_step": 1}),
         id="type-advanced-step"),
    *[case("solver.bound_tolerance", ("solver", {"bound_tolerance": v}),
           id=f"bound-tolerance-{v!r}") for v in (0.0, -1e-3, INF, "1e-3")],
    *[case("solver.linearisation_tolerance", ("solver", {"linearisation_tolerance": v}),
           id=f"linearisation-tolerance-{v!r}") for v in (0.0, -0.01, INF)],
    *[case("replanner.solver.extra_iterations", ("replanner.solver", {"extra_iterations": v}),
           id=f"extra-iterations-{v!r}") for v in (-1, 1.5, "1")],
    *[case("solver.stall_iterations", ("solver", {"stall_iterations": v}),
           id=f"stall-iterations-{v!r}") for v in (-1, 1.5, "1")],
    *[case("tracker.solver.stall_share", ("tracker.solver", {"stall_share": v}),
           id=f"stall-share-{v!r}") for v in (0.0, -0.3, 1.5, INF, "0.3")],
    *[case("tracker.disturbance_time_constant", ("tracker.disturbance_time_constant", v),
           id=f"disturbance-time-constant-{v!r}") for v in (0.0, -2.0, "10")],
    # version 2 vehicle keys in the wrong places (dynamic vehicles: tests/test_fossen.py,
    # tests/test_dynamic_scenarios.py)
    case("vehicle.preset", ("vehicle.model", "fossen3dof"), id="fossen3dof-without-preset"),
    case("vehicle.model", ("vehicle.model", "submarine"), id="model-unknown"),
    case("vehicle.preset", ("vehicle.preset", "remus100"), id="preset-on-kinematic"),
    case("vehicle.parameters", ("vehicle.parameters", {"m": 1.0}), id="parameters"),
    # moving obstacles load (tests/test_moving_obstacles.py); their keys are still checked
    case("obstacles[2].times", ("obstacles[2].times", [0.0, 1.0]), id="path-times-alone"),
    case("obstacles[0].path", ("obstacles[0].velocity", [1.0, 0.0]),
         ("obstacles[0].path", [[1.0, 3.0], [2.0, 3.0]]), ("obstacles[0].times", [0.0, 1.0]),
         id="velocity-and-path"),
    case("obstacles[1].appears_at", ("obstacles[1].appears_at", -1.0), id="late-negative"),
    case("obstacles[1].velocity", ("obstacles[1].velocity", [1.0, 0.0]), id="moving-segment-unknown"),
    case("sensor.range", ("sensor", {"range": 0.0}), id="sensor-zero-range"),
    case("sensor.span", ("sensor", {"span": 8.0}), id="sensor-unknown-key"),
    # caps, checked before anything is built
    case("steps", ("steps", 10**8), id="steps-1e8"),
    case("steps", ("steps", MAX_STEPS + 1), id="steps-above-cap"),
    case("replanner.horizon", ("replanner.horizon", 10**8), id="horizon-1e8"),
    case("tracker.horizon", ("tracker.horizon", MAX_HORIZON + 1), id="horizon-above-cap"),
]


@pytest.mark.parametrize(("changes", "key"), REFUSALS)
def test_refusal(tmp_path, changes, key):
    data = mutate(VALID, changes)
    path = write(tmp_path, data)
    assert_refused(path, key)
    # The same refusal from a dict built in code.
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict(data, "in-code")
    assert info.value.key == key


def test_refusal_message_says_what_was_expected(tmp_path):
    err = assert_refused(write(tmp_path, mutate(VALID, [("limits.u", -1.0)])), "limits.u")
    assert "expected a number > 0" in str(err)
    err = assert_refused(write(tmp_path, mutate(VALID, [("limits.w", 1)])), "limits.w")
    assert "unknown key" in str(err) and "du" in str(err)
    err = assert_refused(write(tmp_path, mutate(VALID, [("obstacles[0].radius", 1.0)])),
                         "obstacles[0].radius")
    assert "point obstacle" in str(err) and "position" in str(err)
    err = assert_refused(write(tmp_path, mutate(VALID, [("dt", DELETE)])), "dt")
    assert "missing required key" in str(err) and "a number" in str(err)
    err = assert_refused(write(tmp_path, mutate(VALID, [("replanner.Q", [1.0, 1.0, -1.0])])),
                         "replanner.Q")
    assert "element 2" in str(err)


# --------------------------------------------------------------------------- file-level


@pytest.mark.parametrize(
    "content",
    [
        pytest.param(b"name = \n", id="syntax"),
        pytest.param(b"dt = 0.05\ndt = 0.1\n", id="duplicate-key"),
        pytest.param(b"[limits\nu = 1\n", id="unclosed-table"),
        pytest.param(b"name = \"\xff\xfe\"\n", id="not-utf8"),
    ],
)
def test_invalid_toml(tmp_path, content):
    path = tmp_path / "bad.toml"
    path.write_bytes(content)
    err = assert_refused(path, "")
    assert "invalid TOML" in str(err)


def test_file_not_found(tmp_path):
    err = assert_refused(tmp_path / "missing.toml", "")
    assert "not found" in str(err)


def test_unreadable_file(tmp_path):
    # A directory cannot be read as a file, whatever the user's permissions.
    err = assert_refused(tmp_path, "")
    assert "cannot read" in str(err)


def test_string_path_and_pathlike_both_load(tmp_path):
    path = write(tmp_path, VALID, "ok.toml")
    assert load_scenario(str(path)) == load_scenario(path)
    assert load_scenario(path).source == str(path)


def test_names_are_builtin_only_without_separator_or_suffix(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert_refused("circle.toml", "")  # a suffix makes it a file path
    assert_refused(Path("circle"), "")  # a PathLike is always a file path
    err = assert_refused("nosuchscenario", "")
    assert "circle" in str(err) and "polyline" in str(err)  # lists the built-ins
    # A local file named like a built-in is still loaded as a file when written as a path.
    write(tmp_path, mutate(VALID, [("name", "local")]), "circle.toml")
    assert load_scenario("circle.toml").name == "local"
    assert load_scenario("./circle.toml").name == "local"
    assert load_scenario("circle").name == "circle"


def test_from_dict_refuses_non_mapping():
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict([1, 2], "in-code")  # type: ignore[arg-type]
    assert info.value.key == "" and "in-code" in str(info.value)


def test_constructor_errors_map_to_dotted_keys():
    # What the loader does not check itself still comes out as a ScenarioError.
    table = _Table("f.toml", "limits", {"u": -1.0}, ("u",))
    with pytest.raises(ScenarioError) as info:
        _construct(table, Limits, u=-1.0, v=1.0, r=1.0)
    assert info.value.key == "limits.u" and "f.toml" in str(info.value)


# --------------------------------------------------------------------------- accepted files


def test_valid_file_loads_every_key(tmp_path):
    s = load_scenario(write(tmp_path, VALID, "ok.toml"))
    assert isinstance(s, Scenario)
    assert (s.name, s.dt, s.steps) == ("test", 0.05, 10)
    assert s.reference == WaypointReference(((0.0, 0.0), (4.0, 0.0), (4.0, 4.0)), (0.0, 2.0, 4.0),
                                            goal=(4.0, 4.0, math.pi / 2))
    assert s.initial_state == (0.0, -1.0, 0.0) and s.vehicle_radius == 0.3
    assert s.limits == Limits(3.0, 2.0, 1.0, du=40.0, dv=30.0, dr=10.0)
    assert s.obstacles == (PointObstacle((2.0, 0.5)), SegmentObstacle((3.0, 1.0), (5.0, 2.0)),
                           CircleObstacle((1.0, 3.0), 0.5))
    rep, trk = s.replanner, s.tracker
    assert (rep.horizon, rep.control_horizon, trk.horizon, trk.control_horizon) == (9, 2, 8, 3)
    assert rep.dt == trk.dt == 0.05 and rep.limits == trk.limits == s.limits
    assert (rep.Q, rep.R, rep.R_delta) == ((10, 10, 0.1), (0.01,) * 3, (0.1, 0.2, 1.0))
    assert (rep.S_obs, rep.zeta, rep.obstacle_range) == (200.0, 0.01, 4.0)
    assert (rep.reference, rep.hard_clearance, rep.clearance_margin) == ("path", False, 0.2)
    assert (trk.Q, trk.Q_terminal) == ((10, 10, 1), (20, 20, 2))
    assert (trk.R, trk.R_delta) == ((0.02,) * 3, (0.3, 0.3, 3.0))
    assert s.backstepping == BacksteppingSettings(10.0, 11.0)


OPTIONAL = ["vehicle.radius", "limits.du", "limits.dv", "limits.dr", "obstacles",
            "replanner.zeta", "replanner.obstacle_range", "replanner.reference",
            "replanner.hard_clearance", "replanner.clearance_margin", "replanner.R_delta",
            "tracker.R_delta", "backstepping", "reference.goal"]
REQUIRED_ONLY = mutate(VALID, [(k, DELETE) for k in OPTIONAL])
LIMITS = Limits(3.0, 2.0, 1.0)
# what VALID's required keys say, as Python arguments
REPLANNER_REQUIRED = dict(horizon=9, control_horizon=2, dt=0.05, limits=LIMITS, Q=(10.0, 10.0, 0.1),
                          R=(0.01, 0.01, 0.01), S_obs=200.0)
TRACKER_REQUIRED = dict(horizon=8, control_horizon=3, dt=0.05, limits=LIMITS, Q=(10.0, 10.0, 1.0),
                        Q_terminal=(20.0, 20.0, 2.0), R=(0.02, 0.02, 0.02))


def test_optional_keys_take_the_python_defaults(tmp_path):
    """Version 2: a file that leaves a key out runs exactly as Python code that leaves the
    argument out, for every optional key (the settings compared whole, solver included)."""
    s = load_scenario(write(tmp_path, REQUIRED_ONLY, "ok.toml"))
    assert s.limits == LIMITS and not s.limits.has_rate_limits
    assert s.obstacles == () and s.reference.goal is None
    assert s.vehicle_radius == inspect.signature(Controller).parameters["vehicle_radius"].default
    assert s.replanner == ReplannerSettings(**REPLANNER_REQUIRED)
    assert s.tracker == TrackerSettings(**TRACKER_REQUIRED)
    assert s.replanner.solver == s.tracker.solver == SolverSettings()
    assert s.backstepping == BacksteppingSettings()
    assert s.profile is None
    # the library's working range, not the paper's unlimited one (the version 1 trap)
    assert s.replanner.obstacle_range == 0.5


def test_file_defaults_are_the_dataclass_defaults():
    defaults = file_defaults()
    python = {**{f"replanner.{f.name}": f.default for f in dataclasses.fields(ReplannerSettings)},
              **{f"tracker.{f.name}": f.default for f in dataclasses.fields(TrackerSettings)},
              **{f"solver.{f.name}": f.default for f in dataclasses.fields(SolverSettings)},
              **{f"limits.{f.name}": f.default for f in dataclasses.fields(Limits)},
              **{f"backstepping.{f.name}": f.default for f in dataclasses.fields(BacksteppingSettings)},
              **{f"reference.{f.name}": f.default for f in dataclasses.fields(CircleReference)},
              "vehicle.radius": inspect.signature(Controller).parameters["vehicle_radius"].default}
    for key, value in defaults.items():
        assert value == python[key], key


PAPER = {"obstacle_range": INF, "hard_clearance": False, "zeta": 0.01, "R_delta": (0.0, 0.0, 0.0)}
PAPER_SOLVER = dict(sqp_iterations=20, first_step_iterations=20, eps_abs=1e-6, eps_rel=1e-6,
                    max_iter=10000, stall_iterations=0)


def test_paper_profile_fills_the_omitted_keys_with_the_papers_values(tmp_path):
    s = load_scenario(write(tmp_path, mutate(REQUIRED_ONLY, [("profile", "paper")]), "ok.toml"))
    assert s.profile == "paper"
    assert s.replanner == ReplannerSettings(**REPLANNER_REQUIRED, **PAPER,
                                            solver=SolverSettings(**PAPER_SOLVER))
    assert s.tracker == TrackerSettings(**TRACKER_REQUIRED, solver=SolverSettings(**PAPER_SOLVER))
    # what the paper does not fix keeps the library's value
    assert s.vehicle_radius == 0.0 and s.backstepping == BacksteppingSettings()
    assert set(PAPER_PROFILE) == {f"replanner.{k}" for k in PAPER} | {"tracker.R_delta"} | {
        f"solver.{k}" for k in PAPER_SOLVER}


def test_keys_in_the_file_win_over_the_paper_profile(tmp_path):
    data = mutate(VALID, [("profile", "paper"), ("replanner.zeta", 0.5),
                          ("solver", {"sqp_iterations": 3}), ("tracker.solver", {"eps_abs": 1e-3})])
    s = load_scenario(write(tmp_path, data, "ok.toml"))
    rep, trk = s.replanner, s.tracker
    assert (rep.zeta, rep.obstacle_range, rep.hard_clearance) == (0.5, 4.0, False)
    assert rep.R_delta == (0.1, 0.2, 1.0) and trk.R_delta == (0.3, 0.3, 3.0)
    assert rep.solver == SolverSettings(**{**PAPER_SOLVER, "sqp_iterations": 3})
    assert trk.solver == SolverSettings(**{**PAPER_SOLVER, "sqp_iterations": 3, "eps_abs": 1e-3})


def test_format_2_is_read_like_a_file_without_it(tmp_path):
    with_format = load_scenario(write(tmp_path, {"format": 2, **VALID}, "v2.toml"))
    assert dataclasses.replace(with_format, source="x") == dataclasses.replace(
        load_scenario(write(tmp_path, VALID, "v.toml")), source="x")


def test_solver_sections_override_key_by_key(tmp_path):
    data = mutate(VALID, [("solver", {"backend": "daqp", "max_iter": 50, "eps_abs": 1e-5}),
                          ("replanner.solver", {"max_iter": 70, "time_limit": 0.01}),
                          ("tracker.solver", {"backend": "qpsolvers:clarabel", "warm_start": False,
                                              "polishing": True, "first_step_iterations": 4})])
    s = load_scenario(write(tmp_path, data, "ok.toml"))
    assert s.replanner.solver == SolverSettings(backend="daqp", max_iter=70, eps_abs=1e-5,
                                                time_limit=0.01)
    assert s.tracker.solver == SolverSettings(backend="qpsolvers:clarabel", max_iter=50, eps_abs=1e-5,
                                              warm_start=False, polishing=True,
                                              first_step_iterations=4)


def test_kinematic_model_is_accepted(tmp_path):
    s = load_scenario(write(tmp_path, mutate(VALID, [("vehicle.model", "kinematic")]), "ok.toml"))
    assert s == load_scenario(write(tmp_path, VALID, "ok.toml"))


def test_largest_steps_and_horizon_are_accepted(tmp_path):
    data = mutate(VALID, [("steps", MAX_STEPS), ("replanner.horizon", MAX_HORIZON)])
    s = load_scenario(write(tmp_path, data, "ok.toml"))
    assert (s.steps, s.replanner.horizon) == (MAX_STEPS, MAX_HORIZON)


@pytest.mark.parametrize("data", [
    pytest.param(VALID, id="every-key"),
    pytest.param(REQUIRED_ONLY, id="required-only"),
    pytest.param(mutate(VALID, [CIRCLE, ("solver", {"backend": "daqp", "time_limit": 0.02})]),
                 id="circle-and-solver"),
])
def test_listing_loads_back_as_the_same_scenario(data):
    s = scenario_from_dict(data, "in-code")
    text = scenario_listing(s)
    assert scenario_from_dict(tomllib.loads(text), "in-code") == s


def test_listing_of_a_builtin_loads_back_as_the_builtin():
    for name in list_builtin_scenarios():
        s = load_scenario(name)
        assert scenario_from_dict(tomllib.loads(scenario_listing(s)), s.source) == s


def test_listing_names_every_optional_key_with_its_value():
    s = scenario_from_dict(mutate(REQUIRED_ONLY, [("profile", "paper")]), "in-code")
    text = scenario_listing(s)
    listed = tomllib.loads(text)
    assert listed["profile"] == "paper" and listed["format"] == 2
    assert listed["replanner"]["obstacle_range"] == INF
    for key, value in file_defaults("paper").items():
        section, name = key.split(".")
        if key in ("reference.center", "reference.psi0"):  # keys of a circle; this is waypoints
            continue
        tables = ([listed["replanner"]["solver"], listed["tracker"]["solver"]] if section == "solver"
                  else [listed[section]])
        for table in tables:
            if value is None:  # TOML has no null: a comment says it is not set
                assert name not in table and re.search(rf"^# {name} not set", text, re.M), key
            else:
                assert table[name] == (list(value) if isinstance(value, tuple) else value), key


def test_circle_reference_defaults(tmp_path):
    ref = dict(type="circle", radius=5, omega=-0.25)
    data = mutate(VALID, [("reference", ref), ("replanner.reference", "time")])
    s = load_scenario(write(tmp_path, data, "ok.toml"))
    assert s.reference == CircleReference(5.0, -0.25, center=(0.0, 0.0), psi0=0.0)
    assert isinstance(s.reference.radius, float)


def test_circle_reference_all_keys(tmp_path):
    s = load_scenario(write(tmp_path, mutate(VALID, [CIRCLE]), "ok.toml"))
    assert s.reference == CircleReference(10.0, 0.5, (1.0, 2.0), 0.3, goal=(0.0, 0.0, 0.0))


@pytest.mark.parametrize(
    "changes",
    [
        pytest.param([("dt", 1), ("limits.u", 8), ("replanner.Q", [10, 10, 1])], id="ints"),
        pytest.param([("replanner.S_obs", 0.0)], id="zero-S_obs"),
        pytest.param([("vehicle.radius", 0)], id="zero-vehicle-radius"),
        pytest.param([("replanner.control_horizon", 9)], id="nc-equals-np"),
        pytest.param([("replanner.horizon", 1), ("replanner.control_horizon", 1)], id="np-1"),
        pytest.param([("obstacles", [])], id="empty-obstacles"),
        pytest.param([("reference.times", [-1.0, 0.0, 0.5])], id="negative-times"),
        pytest.param([("vehicle.initial_state", [0.0, 0.0, 12.0])], id="unwrapped-angle"),
    ],
)
def test_edge_values_accepted(tmp_path, changes):
    s = load_scenario(write(tmp_path, mutate(VALID, changes), "ok.toml"))
    for dotted, value in changes:
        if dotted == "dt":
            assert s.dt == value and isinstance(s.dt, float)


def test_zero_length_segment_is_a_point(tmp_path):
    data = mutate(VALID, [("obstacles[1].end", [3.0, 1.0])])
    s = load_scenario(write(tmp_path, data, "ok.toml"))
    segment = s.obstacles[1]
    assert segment == SegmentObstacle((3.0, 1.0), (3.0, 1.0))
    as_segment = pack_obstacles([segment], 0.3).nearest([6.0, 5.0])
    as_point = pack_obstacles([PointObstacle((3.0, 1.0))], 0.3).nearest([6.0, 5.0])
    np.testing.assert_allclose(as_segment[1], as_point[1])
    np.testing.assert_allclose(as_segment[1], [5.0 - 0.3])


@pytest.mark.parametrize(
    "data",
    [
        pytest.param(VALID, id="every-key"),
        pytest.param(REQUIRED_ONLY, id="required-only"),
        pytest.param(mutate(VALID, [CIRCLE]), id="circle"),
        pytest.param(mutate(VALID, [("dt", 1), ("limits.u", 8)]), id="ints"),
    ],
)
def test_round_trip(tmp_path, data):
    path = write(tmp_path, data, "rt.toml")
    assert load_scenario(path) == scenario_from_dict(data, str(path))


# --------------------------------------------------------------------------- built-ins


def test_list_builtin_scenarios():
    assert list_builtin_scenarios() == ("circle", "otter-circle", "polyline",
                                        "remus100-polyline", "supply-circle")


def test_builtin_circle():
    s = load_scenario("circle")
    assert (s.name, s.dt, s.steps, s.source) == ("circle", 0.05, 300, "builtin:circle")
    assert s.reference == CircleReference(10.0, 0.5, (0.0, 0.0), 0.0)
    assert s.initial_state == (0.0, -5.0, math.pi / 4) and s.vehicle_radius == 0.3
    assert s.limits == Limits(8.0, 8.0, 1.0)
    assert s.obstacles == (
        PointObstacle((9.256, -5.943)),
        PointObstacle((7.781, 6.282)),
        PointObstacle((-2.0, -3.0)),
        SegmentObstacle((-9.406, -0.92), (-10.579, 0.168)),
    )
    rep, trk = s.replanner, s.tracker
    assert (rep.horizon, rep.control_horizon, trk.horizon, trk.control_horizon) == (9, 2, 9, 2)
    assert (rep.Q, rep.R, rep.R_delta) == ((10, 10, 0.1), (0.001,) * 3, (0.3, 0.3, 3.0))
    assert (rep.S_obs, rep.zeta, rep.obstacle_range, rep.clearance_margin) == (200, 1, 0.5, 0.1)
    assert rep.reference == "time" and rep.hard_clearance is True
    assert (trk.Q, trk.Q_terminal, trk.R) == ((10, 10, 1), (10, 10, 1), (0.001,) * 3)
    assert rep.dt == trk.dt == 0.05 and rep.limits == trk.limits == s.limits
    assert s.backstepping == BacksteppingSettings(12.0, 12.0)


def test_builtin_polyline():
    s = load_scenario("polyline")
    assert (s.name, s.dt, s.steps, s.source) == ("polyline", 0.05, 300, "builtin:polyline")
    assert s.reference == WaypointReference(
        ((3.0, 0.0), (7.0, 4.0), (11.0, 4.0), (15.0, 8.0)), (0.0, 5.0, 10.0, 15.0),
        goal=(15.0, 8.0, math.pi / 4),
    )
    assert s.initial_state == (1.0, 1.0, math.pi / 4) and s.vehicle_radius == 0.2
    assert s.limits == Limits(3.0, 3.0, 1.0)
    assert s.obstacles == (PointObstacle((5.0, 2.0)),
                           SegmentObstacle((8.576, 3.576), (9.424, 4.424)))
    rep, trk = s.replanner, s.tracker
    assert (rep.horizon, rep.control_horizon, trk.horizon, trk.control_horizon) == (8, 2, 8, 2)
    assert (rep.S_obs, rep.zeta, rep.obstacle_range, rep.R_delta) == (10, 1, 0.5, (0.03, 0.3, 3))
    assert trk.R == (0.01,) * 3


@pytest.mark.parametrize("name", ["circle", "polyline"])
def test_shared_scenario_files_load(name):
    path = FIXTURES / f"{name}.toml"
    s = load_scenario(path)
    assert s.name == name and s.source == str(path)
    # The built-in is the shared file shipped with the package.
    assert dataclasses.replace(load_scenario(name), source=str(path)) == s


def _doc_value(text: str) -> object:
    if text == "not set":
        return None
    if text == "same":
        return "same"
    return tomllib.loads(f"v = {text}")["v"]


def test_the_shipped_format_documents_the_exact_defaults_and_paper_values():
    doc = (Path(__file__).resolve().parents[1] / "docs" / "scenario-format.md").read_text()
    rows = re.findall(r"^\| `([\w.]+)` \| `([^`]*)` \| (?:`([^`]*)`|(same)) \|$", doc, re.M)
    table = {key: (_doc_value(default), _doc_value(paper or same)) for key, default, paper, same in rows}
    defaults, paper = file_defaults(), file_defaults("paper")
    assert set(table) == set(defaults)
    for key, (default, paper_value) in table.items():
        as_toml = [list(v) if isinstance(v, tuple) else v for v in (defaults[key], paper[key])]
        assert default == as_toml[0], key
        assert (as_toml[0] if paper_value == "same" else paper_value) == as_toml[1], key


@pytest.mark.parametrize("word, expected", [("none", None), ("osqp", "osqp"), ("daqp", "daqp")])
def test_solver_rescue_key(tmp_path, word, expected):
    data = mutate(VALID, [("solver", {"rescue": word})])
    scenario = load_scenario(write(tmp_path, data, "rescue.toml"))
    assert scenario.replanner.solver.rescue == expected
    assert scenario.tracker.solver.rescue == expected


def test_solver_rescue_refuses_an_unknown_backend(tmp_path):
    data = mutate(VALID, [("tracker.solver", {"rescue": "gurobi"})])
    assert_refused(write(tmp_path, data), "tracker.solver.rescue")


@pytest.mark.parametrize("value", [0, 3])
def test_solver_scaling_key(tmp_path, value):
    data = mutate(VALID, [("solver", {"scaling": value})])
    assert load_scenario(write(tmp_path, data, "scaling.toml")).replanner.solver.scaling == value


def test_solver_scaling_refuses_a_negative_count(tmp_path):
    assert_refused(write(tmp_path, mutate(VALID, [("solver", {"scaling": -1})])), "solver.scaling")


def test_solver_unit_scaling_key_per_layer(tmp_path):
    data = mutate(VALID, [("tracker.solver", {"unit_scaling": False})])
    scenario = load_scenario(write(tmp_path, data, "unit.toml"))
    assert not scenario.tracker.solver.unit_scaling and scenario.replanner.solver.unit_scaling


def test_solver_stall_keys_per_layer(tmp_path):
    data = mutate(VALID, [("solver", {"stall_share": 0.5}),
                          ("tracker.solver", {"stall_iterations": 0})])
    scenario = load_scenario(write(tmp_path, data, "stall.toml"))
    assert (scenario.replanner.solver.stall_iterations, scenario.tracker.solver.stall_iterations) == (1, 0)
    assert scenario.replanner.solver.stall_share == scenario.tracker.solver.stall_share == 0.5


def test_solver_check_and_extra_iteration_keys(tmp_path):
    data = mutate(VALID, [("solver", {"bound_tolerance": 0.01, "linearisation_tolerance": 0.05}),
                          ("replanner.solver", {"extra_iterations": 2})])
    scenario = load_scenario(write(tmp_path, data, "checks.toml"))
    for layer in (scenario.replanner, scenario.tracker):
        assert layer.solver.bound_tolerance == 0.01
        assert layer.solver.linearisation_tolerance == 0.05
    assert scenario.replanner.solver.extra_iterations == 2
    assert scenario.tracker.solver.extra_iterations == 0


def test_tracker_disturbance_time_constant_key(tmp_path):
    data = mutate(VALID, [("tracker.disturbance_time_constant", 4.0)])
    scenario = load_scenario(write(tmp_path, data, "offset.toml"))
    assert scenario.tracker.disturbance_time_constant == 4.0
    assert load_scenario(write(tmp_path, VALID, "plain.toml")).tracker.disturbance_time_constant is None
    listing = scenario_listing(scenario)
    assert "disturbance_time_constant = 4.0" in listing
    assert "# disturbance_time_constant not set" in scenario_listing(load_scenario("circle"))
