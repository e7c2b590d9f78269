"""Scenario files: load and validate the TOML format of ``scenario-format.md``.

A scenario is everything one closed-loop run needs. The file format is a
contract with users, so the loader is strict: an unknown key, a wrong type, a
missing required key, a non-finite number or an out-of-range value raises
:class:`~rti_mpc.errors.ScenarioError` naming the file and the dotted key
(``limits.u``, ``obstacles[1].radius``), never a traceback from deep inside
and never a silent default for a required key.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
import numbers
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from typing import Any

import numpy as np

from rti_mpc.errors import ScenarioError
from rti_mpc.geometry import (
    CircleObstacle,
    CircleReference,
    Obstacle,
    PointObstacle,
    SegmentObstacle,
    WaypointReference,
    pack_obstacles,
)
from rti_mpc.models import PRESETS, FossenParameters, Model, fossen3dof_model, kinematic_model
from rti_mpc.models import preset as _preset_model
from rti_mpc.models.fossen import fossen_parameters, mass_matrix_problem
from rti_mpc.multirate import replan_every
from rti_mpc.settings import (
    BacksteppingSettings,
    Limits,
    ReplannerSettings,
    SolverSettings,
    TrackerSettings,
)
from rti_mpc.validation import number_problem

__all__ = ["Scenario", "load_scenario", "read_scenario_data", "scenario_from_dict",
           "list_builtin_scenarios", "scenario_listing", "file_defaults", "FORMAT_VERSION",
           "PAPER_PROFILE"]

_BUILTIN_PREFIX = "builtin:"
_REQUIRED = object()  # sentinel: no default, the key must be present


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: reference, obstacles, vehicle and both MPC layers.

    Parameters
    ----------
    name : str
        Scenario name.
    dt : float
        Sample time T [s], > 0.
    steps : int
        Closed-loop steps, >= 1 (duration ``steps * dt`` [s]).
    reference : CircleReference or WaypointReference
        Global reference trajectory [m, rad]; its ``goal`` [m, m, rad] is the
        optional ``[reference] goal`` of the file.
    initial_state : tuple of 3 or 6 float
        Start pose [x, y, psi] [m, m, rad]; with a dynamic ``vehicle_model`` the full
        state [x, y, psi, u, v, r] [m, m, rad, m/s, m/s, rad/s] (a file's 3-value state
        is read as at rest).
    vehicle_radius : float
        Hull radius [m] by which obstacles are inflated, >= 0.
    limits : Limits
        Input bounds [m/s, m/s, rad/s] and optional rate bounds: of the kinematic
        model, or with a ``vehicle_model`` of the re-planner's planned velocities.
    obstacles : tuple of Obstacle
        Point, segment and circle obstacles [m]. A zero-length segment
        (``start == end``) is kept as a :class:`SegmentObstacle` and acts as a
        point obstacle.
    replanner : ReplannerSettings
        The MPC re-planner, with ``dt`` and ``limits`` of this scenario.
    tracker : TrackerSettings
        The MPC tracker, with ``dt`` and ``limits`` of this scenario, and
        ``model = vehicle_model`` when the vehicle is dynamic.
    backstepping : BacksteppingSettings
        Gains [1/s] of the backstepping comparison controller.
    source : str
        The file path it was loaded from, or ``"builtin:<name>"``.
    profile : str or None
        ``"paper"`` if the file asked for the paper's literal values for the keys it
        leaves out, else None (the library's defaults).
    vehicle_model : Model or None
        ``[vehicle] model = "fossen3dof"``: the vehicle's 3-DOF maneuvering model (states
        [x, y, psi, u, v, r], its own force inputs and bounds), which the tracker predicts
        with and the simulation's plant simulates; None for the kinematic model.
    vehicle_preset : str or None
        The preset's name (``rti_mpc.models.PRESETS``), None for the kinematic model and
        for a vehicle given by its parameters alone.
    vehicle_parameters : FossenParameters or None
        With ``[vehicle.parameters]``: the vehicle's parameters, the preset's with the
        file's overrides or the file's full set (``vehicle_model`` is then built from
        them); None otherwise.
    min_surge : float or None
        ``[limits] u_min`` [m/s]: the least surge speed the re-planner may plan (a
        dynamic vehicle's minimum steering speed); None: ``-limits.u``.
    appears_at : tuple of float
        Per obstacle, the time [s] from which it exists and can be seen (``0`` for
        one there from the start); empty: every obstacle from t = 0.
    sensor_range : float or None
        ``[sensor] range`` [m]: the simulation gives the controller an obstacle only
        once its inflated distance from the vehicle is within it (and keeps it);
        None: every obstacle is known as soon as it exists.
    """

    name: str
    dt: float
    steps: int
    reference: CircleReference | WaypointReference
    initial_state: tuple[float, float, float]
    vehicle_radius: float
    limits: Limits
    obstacles: tuple[Obstacle, ...]
    replanner: ReplannerSettings
    tracker: TrackerSettings
    backstepping: BacksteppingSettings
    source: str
    profile: str | None = None
    vehicle_model: Model | None = None
    vehicle_preset: str | None = None
    vehicle_parameters: FossenParameters | None = None
    min_surge: float | None = None
    appears_at: tuple[float, ...] = ()
    sensor_range: float | None = None

    @property
    def dynamic(self) -> bool:
        """Whether the vehicle is a dynamic (force-driven) model rather than the kinematic one."""
        return self.vehicle_model is not None

    def with_solver(self, layers: Sequence[str] = ("replanner", "tracker"),
                    **changes: Any) -> "Scenario":
        """A copy of the scenario with ``changes`` to the :class:`SolverSettings` of ``layers``.

        Parameters
        ----------
        layers : sequence of {"replanner", "tracker"}
            The layers whose solver settings change (default both).
        **changes
            :class:`SolverSettings` fields and their new values, e.g. ``backend="daqp"``.

        Returns
        -------
        Scenario
            A new scenario; the settings are validated again.
        """
        replaced = {}
        for layer in layers:
            if layer not in ("replanner", "tracker"):
                raise ValueError(f"layers: expected 'replanner' or 'tracker', got {layer!r}")
            settings = getattr(self, layer)
            replaced[layer] = dataclasses.replace(
                settings, solver=dataclasses.replace(settings.solver, **changes))
        return dataclasses.replace(self, **replaced)


# --------------------------------------------------------------------------- values


def _show(value: object) -> str:
    # Show values as the user wrote them in TOML, not as Python spells them.
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Mapping):
        return "a table"
    return repr(value)


MAX_HORIZON = 1000
"""Largest horizon a file may ask for (the QP grows linearly; 1000 stages is ~10 ms)."""
MAX_STEPS = 1_000_000
"""Largest number of closed-loop samples a file may ask for.

A run records about 0.4 KB a sample (the plan of every step dominates), so 10^6
samples are ~0.4 GB and ~14 h of simulated time at 0.05 s; a larger value is
almost surely a typo, and is refused before anything is allocated. Longer runs
belong in ``bench/soak.py``, which records nothing per step.
"""

def _number(src: str, key: str, value: object, *, low: float | None = None,
            strict: bool = False) -> float:
    """``value`` as a finite float within its bound, else refuse."""
    problem = number_problem(value, low, strict, _show)
    if problem:
        raise ScenarioError(src, key, problem)
    return float(value)  # type: ignore[arg-type]


def _integer(src: str, key: str, value: object, low: int, high: int | None = None) -> int:
    """``value`` as an int in ``[low, high]``; floats such as ``9.5`` or ``9.0`` are refused."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise ScenarioError(src, key, f"expected an integer, got {_show(value)}")
    if value < low or (high is not None and value > high):
        bound = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ScenarioError(src, key, f"expected an integer {bound}, got {value}")
    return int(value)


def _is_array(value: object) -> bool:
    return isinstance(value, Sequence) and not isinstance(value, (str, bytes))


def _vector(src: str, key: str, value: object, n: int, low: float | None = None) -> tuple:
    """``value`` as a tuple of ``n`` finite floats, each ``>= low``."""
    if not _is_array(value):
        raise ScenarioError(src, key, f"expected an array of {n} numbers, got {_show(value)}")
    if len(value) != n:  # type: ignore[arg-type]
        raise ScenarioError(src, key, f"expected an array of {n} numbers, got {len(value)}")
    for i, item in enumerate(value):  # type: ignore[arg-type]
        problem = number_problem(item, low, False, _show)
        if problem:
            # Keep the array's key (``replanner.Q``) and say which element failed.
            raise ScenarioError(src, key, f"element {i}: {problem}")
    return tuple(float(v) for v in value)  # type: ignore[arg-type]


class _Table:
    """One TOML table being read: knows its dotted key and refuses unknown keys."""

    def __init__(self, src: str, prefix: str, data: object, allowed: Sequence[str],
                 what: str = "") -> None:
        if not isinstance(data, Mapping):
            raise ScenarioError(src, prefix, f"expected a table, got {_show(data)}")
        self.src, self.prefix, self.data = src, prefix, data
        for name in data:
            if name not in allowed:
                raise self.error(name, f"unknown key{what} (expected one of: "
                                       f"{', '.join(allowed)})")

    def key(self, name: str) -> str:
        return f"{self.prefix}.{name}" if self.prefix else name

    def error(self, name: str, message: str) -> ScenarioError:
        return ScenarioError(self.src, self.key(name), message)

    def get(self, name: str, default: Any = _REQUIRED, expected: str = "a value") -> Any:
        if name in self.data:
            return self.data[name]
        if default is _REQUIRED:
            raise self.error(name, f"missing required key (expected {expected})")
        return default

    # Optional keys return their default as is: defaults are trusted, values are not.
    def number(self, name: str, default: Any = _REQUIRED, **check: Any) -> Any:
        value = self.get(name, default, "a number")
        return value if name not in self.data else _number(self.src, self.key(name), value, **check)

    def integer(self, name: str, low: int, high: int | None = None) -> int:
        return _integer(self.src, self.key(name), self.get(name, expected="an integer"), low, high)

    def vector(self, name: str, n: int, default: Any = _REQUIRED, low: float | None = None) -> Any:
        value = self.get(name, default, f"an array of {n} numbers")
        return value if name not in self.data else _vector(self.src, self.key(name), value, n, low)

    def string(self, name: str, choices: Sequence[str] | None = None,
               default: Any = _REQUIRED) -> str:
        value = self.get(name, default, "a string" if choices is None
                         else "one of " + ", ".join(map(repr, choices)))
        if not isinstance(value, str):
            raise self.error(name, f"expected a string, got {_show(value)}")
        if choices is not None and value not in choices:
            raise self.error(name, f"expected one of {', '.join(map(repr, choices))}, "
                                   f"got {value!r}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self.get(name, default)
        if not isinstance(value, bool):
            raise self.error(name, f"expected true or false, got {_show(value)}")
        return value

    def table(self, name: str, allowed: Sequence[str], default: Any = _REQUIRED) -> _Table | None:
        value = self.get(name, default, "a table")
        return None if value is None else _Table(self.src, self.key(name), value, allowed)


def _construct(table: _Table, cls: type, **kwargs: Any) -> Any:
    """Build ``cls(**kwargs)``, mapping its ValueError onto the table's dotted key."""
    # The loader validates first; this only catches what it does not know about,
    # e.g. rules added to the settings later. Their messages start "Owner.field: ".
    try:
        return cls(**kwargs)
    except ValueError as err:
        field, _, message = str(err).partition(": ")
        name = field.rpartition(".")[2].split("[")[0]
        key = table.key(name) if name in kwargs else table.prefix
        raise ScenarioError(table.src, key, message or str(err)) from None


# --------------------------------------------------------------------------- defaults

FORMAT_VERSION = 2
"""The scenario format version this loader reads (``format = 2`` at the top of a file)."""

_SOLVER = ("backend", "sqp_iterations", "first_step_iterations", "max_iter", "eps_abs", "eps_rel",
           "time_limit", "polishing", "warm_start", "rescue", "scaling", "unit_scaling",
           "bound_tolerance", "extra_iterations", "linearisation_tolerance", "stall_iterations",
           "stall_share", "advanced_step")

# Where each optional key's default lives: the Python field it fills. A file that omits
# the key gets that field's default, read from the dataclass itself, so file and Python
# cannot drift apart.
_OPTIONAL: dict[str, tuple[type, str]] = {
    "reference.center": (CircleReference, "center"),
    "reference.psi0": (CircleReference, "psi0"),
    "reference.goal": (CircleReference, "goal"),
    **{f"limits.{k}": (Limits, k) for k in ("du", "dv", "dr")},
    **{f"replanner.{k}": (ReplannerSettings, k) for k in (
        "zeta", "obstacle_range", "reference", "hard_clearance", "clearance_margin", "R_delta")},
    "tracker.R_delta": (TrackerSettings, "R_delta"),
    "tracker.disturbance_time_constant": (TrackerSettings, "disturbance_time_constant"),
    **{f"solver.{k}": (SolverSettings, k) for k in _SOLVER},
    **{f"backstepping.{k}": (BacksteppingSettings, k) for k in ("k1", "k2")},
}

PAPER_ZETA = 0.01
"""zeta [m^2] of eq. 11 under ``profile = "paper"``.

The paper gives no number: section 3.3.2 (below eq. 11) says only "zeta is a small
positive number that prevents the denominator from going to zero", and the working
notes list zeta among what the paper does not give. 0.01 m^2 is our "small": it
keeps the denominator above (0.1 m)^2 while changing it by under 1 % beyond 1 m.
"""

PAPER_PROFILE: dict[str, Any] = {
    # eq. 11 as printed: the potential acts at any distance, the only obstacle term
    "replanner.obstacle_range": math.inf,
    "replanner.hard_clearance": False,
    "replanner.zeta": PAPER_ZETA,
    # eqs. 6 and 12 weigh the inputs only, not their increments
    "replanner.R_delta": (0.0, 0.0, 0.0),
    "tracker.R_delta": (0.0, 0.0, 0.0),
    # the paper solves each layer "by the SQP optimisation method" (section 3.2, after eq. 9):
    # iterate to convergence
    "solver.sqp_iterations": 20,
    "solver.first_step_iterations": 20,
    "solver.eps_abs": 1e-6,
    "solver.eps_rel": 1e-6,
    "solver.max_iter": 10000,
    # iterated to convergence, a stalled plan needs no QP more
    "solver.stall_iterations": 0,
}
"""The paper's literal values, taken by every key a ``profile = "paper"`` file leaves out."""


def _python_default(cls: type, name: str) -> Any:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f.default if f.default is not dataclasses.MISSING else f.default_factory()
    raise KeyError(f"{cls.__name__}.{name}")  # pragma: no cover - a typo in _OPTIONAL


def file_defaults(profile: str | None = None) -> dict[str, Any]:
    """The value each optional key of the format takes when a file omits it.

    Parameters
    ----------
    profile : {None, "paper"}
        None for the library's working defaults (the Python settings' defaults);
        ``"paper"`` for the paper's literal values where they differ.

    Returns
    -------
    dict
        Dotted key (``"replanner.zeta"``, ``"solver.max_iter"``) to value. The
        ``[solver]`` keys apply to both layers unless ``[replanner.solver]`` or
        ``[tracker.solver]`` overrides them. ``vehicle.radius`` is the default hull
        radius of :func:`~rti_mpc.pack_obstacles`.
    """
    if profile not in (None, "paper"):
        raise ValueError(f"profile: expected None or 'paper', got {profile!r}")
    values = {key: _python_default(cls, name) for key, (cls, name) in _OPTIONAL.items()}
    values["vehicle.radius"] = inspect.signature(pack_obstacles).parameters["hull_radius"].default
    if profile == "paper":
        values.update(PAPER_PROFILE)
    return values


# --------------------------------------------------------------------------- sections

_VEHICLE_MODELS: dict[Any, Model] = {}


def _planner_model(limits: Limits, min_surge: float) -> Model:
    """The kinematic model with ``min_surge <= u <= limits.u`` (one per bound set and process)."""
    key = ("kinematic", limits.u, limits.v, limits.r, min_surge)
    if key not in _VEHICLE_MODELS:
        _VEHICLE_MODELS[key] = kinematic_model(
            (limits.u, limits.v, limits.r), lower=(min_surge, -limits.v, -limits.r))
    return _VEHICLE_MODELS[key]


def _vehicle_model(name: str) -> Model:
    """The preset's Model, one per process.

    Sharing it makes two loads of one file equal scenarios (a Model compares by
    identity); building one costs about 20 ms once numba's cache holds the preset.
    """
    if name not in _VEHICLE_MODELS:
        _VEHICLE_MODELS[name] = _preset_model(name)
    return _VEHICLE_MODELS[name]


def _parameters_model(params: FossenParameters) -> Model:
    """The Model of a file's ``[vehicle.parameters]``, one per parameter set and process.

    Keyed by the parameters (they compare and hash by content): numba cannot cache
    these closures, so each new set costs 12-16 s of JIT; two files with the same
    numbers share one model, and so load as equal scenarios.
    """
    key = ("fossen3dof", params)
    if key not in _VEHICLE_MODELS:
        _VEHICLE_MODELS[key] = fossen3dof_model(params)
    return _VEHICLE_MODELS[key]


# [vehicle.parameters]: FossenParameters' own fields, read from the dataclass (no drift)
_PARAMETERS = tuple(f.name for f in dataclasses.fields(FossenParameters) if f.init)
_SQUARE = ("mass_rigid", "mass_added", "damping_linear", "damping_quadratic", "lift")
_PER_INPUT = ("actuation", "actuation_uu")  # 3 x nf
_INPUT_STRINGS = ("input_names", "input_units")
_INPUT_BOUNDS = ("input_lower", "input_upper")
# keys a file without a preset may leave out, and what they are then
_PARAMETER_DEFAULTS = ("name", "added_mass_yaw_coriolis")


def _matrix(table: _Table, name: str, rows: int, cols: int | None) -> tuple:
    """``table[name]`` as ``rows`` arrays of ``cols`` finite numbers (``cols`` None: any >= 1)."""
    value = table.data[name]
    shape = f"{rows}x{cols}" if cols is not None else f"{rows} x nf"
    if not _is_array(value) or len(value) != rows or not all(_is_array(row) for row in value):
        raise table.error(name, f"expected a {shape} matrix ({rows} arrays of numbers, one per "
                                f"row), got {_show(value)}")
    width = len(value[0]) if cols is None else cols
    if width < 1:
        raise table.error(name, f"expected a {shape} matrix with nf >= 1 columns, got empty rows")
    out = []
    for i, row in enumerate(value):
        if len(row) != width:
            raise table.error(name, f"expected a {rows}x{width} matrix, row {i} has {len(row)} "
                                    f"numbers")
        for j, item in enumerate(row):
            problem = number_problem(item, None, False, _show)
            if problem:
                raise table.error(name, f"row {i}, element {j}: {problem}")
        out.append(tuple(float(v) for v in row))
    return tuple(out)


def _vehicle_parameters(vehicle: _Table, preset_name: str | None,
                        default_name: str) -> FossenParameters:
    """The FossenParameters of ``[vehicle.parameters]``: a full set, or a preset's with overrides.

    Every key is checked on its own and named in the error: its shape (3x3, 3 x nf, nf
    items with nf the number of inputs, from ``actuation`` or the preset), finite
    numbers, a positive definite ``M_RB + M_A`` and ``input_lower <= input_upper``.
    """
    table = vehicle.table("parameters", _PARAMETERS)
    assert table is not None  # the caller checked the key is there
    data = table.data
    if preset_name is None:
        for name in _PARAMETERS:
            if name not in _PARAMETER_DEFAULTS:
                table.get(name, expected="a value: without a preset every parameter is "
                                         "required, " + ", ".join(
                                             k for k in _PARAMETERS if k not in _PARAMETER_DEFAULTS))
        base: dict[str, Any] = {"name": default_name}
    else:
        preset_parameters = fossen_parameters(preset_name)[0]
        base = {name: getattr(preset_parameters, name) for name in _PARAMETERS}
    values = dict(base)
    if "name" in data:
        values["name"] = table.string("name")
        if not values["name"]:
            raise table.error("name", "expected a non-empty string")
    if "added_mass_yaw_coriolis" in data:
        values["added_mass_yaw_coriolis"] = table.boolean("added_mass_yaw_coriolis", True)
    for name in _SQUARE:
        if name in data:
            values[name] = _matrix(table, name, 3, 3)
    nf = np.asarray(values["actuation"]).shape[1] if "actuation" not in data else \
        len(_matrix(table, "actuation", 3, None)[0])
    for name in _PER_INPUT:
        if name in data:
            values[name] = _matrix(table, name, 3, nf)
        elif np.asarray(values[name]).shape != (3, nf):  # a preset's, for another input count
            raise table.error(name, f"missing: actuation has {nf} columns, the preset's {name} "
                                    f"{np.asarray(values[name]).shape[1]}; give {name} too")
    for name in _INPUT_STRINGS:
        if name in data:
            value = data[name]
            if not _is_array(value) or len(value) != nf or not all(
                    isinstance(v, str) and v for v in value):
                raise table.error(name, f"expected {nf} non-empty strings (one per input), "
                                        f"got {_show(value)}")
            values[name] = tuple(value)
        elif len(values[name]) != nf:
            raise table.error(name, f"missing: the vehicle has {nf} inputs, the preset's {name} "
                                    f"{len(values[name])}; give {name} too")
    for name in _INPUT_BOUNDS:
        if name in data:
            values[name] = table.vector(name, nf)
        elif len(values[name]) != nf:
            raise table.error(name, f"missing: the vehicle has {nf} inputs, the preset's {name} "
                                    f"{len(values[name])}; give {name} too")
    for i, (lo, hi) in enumerate(zip(values["input_lower"], values["input_upper"])):
        if lo > hi:
            key = "input_lower" if "input_lower" in data else "input_upper"
            raise table.error(key, f"element {i}: expected input_lower <= input_upper, got "
                                   f"{lo!r} > {hi!r}")
    problem = mass_matrix_problem(np.asarray(values["mass_rigid"]) + np.asarray(values["mass_added"]))
    if problem:
        key = "mass_added" if "mass_added" in data and "mass_rigid" not in data else "mass_rigid"
        raise table.error(key, problem)
    return _construct(table, FossenParameters, **values)


_TOP = ("format", "profile", "name", "dt", "steps", "reference", "vehicle", "limits", "obstacles",
        "replanner", "tracker", "solver", "backstepping", "sensor")
_REFERENCE = {
    "circle": ("type", "radius", "omega", "center", "psi0", "goal"),
    "waypoints": ("type", "points", "times", "goal"),
}
_MOVING = ("velocity", "path", "times")  # version-2 keys of a moving point or circle
_OBSTACLE = {
    "point": ("type", "position") + _MOVING + ("appears_at",),
    "segment": ("type", "start", "end", "appears_at"),
    "circle": ("type", "center", "radius") + _MOVING + ("appears_at",),
}
_VEHICLE = ("model", "preset", "parameters", "initial_state", "radius")
_MODELS = ("kinematic", "fossen3dof")
_LAYER = ("horizon", "control_horizon", "Q", "R", "R_delta", "solver")
_REPLANNER = _LAYER + ("S_obs", "zeta", "obstacle_range", "reference", "hard_clearance",
                       "clearance_margin", "dt")
_TRACKER = _LAYER + ("Q_terminal", "disturbance_time_constant")


def _typed(src: str, prefix: str, raw: object, kinds: Mapping[str, Sequence[str]],
           what: str) -> tuple[str, _Table]:
    """Read a table whose known keys depend on its ``type`` key."""
    # Read the type before refusing unknown keys, so "unknown" means unknown for that type.
    probe = _Table(src, prefix, raw, tuple(raw) if isinstance(raw, Mapping) else ())
    kind = probe.string("type", tuple(kinds))
    return kind, _Table(src, prefix, raw, kinds[kind], what.format(kind))


def _reference(top: _Table, defaults: Mapping[str, Any]) -> CircleReference | WaypointReference:
    kind, ref = _typed(top.src, "reference", top.get("reference", expected="a table"),
                       _REFERENCE, ' for type = "{}"')
    goal = ref.vector("goal", 3, default=defaults["reference.goal"])
    if kind == "circle":
        omega = ref.number("omega")
        if omega == 0:
            raise ref.error("omega", "expected a non-zero number, got 0")
        return _construct(ref, CircleReference, radius=ref.number("radius", low=0, strict=True),
                          omega=omega, center=ref.vector("center", 2, default=defaults["reference.center"]),
                          psi0=ref.number("psi0", default=defaults["reference.psi0"]), goal=goal)
    points = ref.get("points", expected="an array of [x, y]")
    if not _is_array(points) or len(points) < 2:
        raise ref.error("points", f"expected an array of at least two [x, y], got {_show(points)}")
    pts = tuple(_vector(ref.src, f"{ref.key('points')}[{i}]", p, 2) for i, p in enumerate(points))
    for i in range(1, len(pts)):
        if pts[i] == pts[i - 1]:
            raise ref.error(f"points[{i}]", f"expected a point different from points[{i - 1}]")
    times = ref.get("times", expected="an array of times")
    if _is_array(times) and len(times) != len(pts):
        raise ref.error("times", f"expected {len(pts)} times (one per point), got {len(times)}")
    times = ref.vector("times", len(pts))
    if any(b <= a for a, b in zip(times, times[1:])):
        raise ref.error("times", f"expected strictly increasing times, got {list(times)}")
    return _construct(ref, WaypointReference, points=pts, times=times, goal=goal)


def _motion_keys(obs: _Table) -> dict[str, Any]:
    """A point's or circle's ``velocity`` or ``path`` + ``times``, checked key by key."""
    keys: dict[str, Any] = {}
    if "velocity" in obs.data:
        keys["velocity"] = obs.vector("velocity", 2)
    if "path" in obs.data:
        if "velocity" in obs.data:
            raise obs.error("path", "give either velocity or path, not both")
        path = obs.data["path"]
        if not _is_array(path) or len(path) < 2:
            raise obs.error("path", f"expected an array of at least two [x, y], got {_show(path)}")
        keys["path"] = tuple(_vector(obs.src, f"{obs.key('path')}[{i}]", q, 2)
                             for i, q in enumerate(path))
        times = obs.get("times", expected="an array of times, one per path point")
        if _is_array(times) and len(times) != len(path):
            raise obs.error("times", f"expected {len(path)} times (one per path point), "
                                     f"got {len(times)}")
        times = obs.vector("times", len(path))
        if any(b <= a for a, b in zip(times, times[1:])):
            raise obs.error("times", f"expected strictly increasing times, got {list(times)}")
        keys["times"] = times
    elif "times" in obs.data:
        raise obs.error("times", "only meaningful with a path")
    return keys


def _path_start(keys: Mapping[str, Any]) -> tuple[float, float] | None:
    """Where a path puts its obstacle at t = 0 (the default position with a path)."""
    if "path" not in keys:
        return None
    pts, times = keys["path"], keys["times"]
    if times[0] >= 0.0:
        return pts[0]
    if times[-1] <= 0.0:
        return pts[-1]
    i = max(j for j in range(len(times)) if times[j] <= 0.0)
    frac = -times[i] / (times[i + 1] - times[i])
    return (pts[i][0] + frac * (pts[i + 1][0] - pts[i][0]),
            pts[i][1] + frac * (pts[i + 1][1] - pts[i][1]))


def _obstacle(src: str, index: int, raw: object) -> Obstacle:
    kind, obs = _typed(src, f"obstacles[{index}]", raw, _OBSTACLE, " for a {} obstacle")
    if kind == "segment":
        # start == end is allowed: the packed segment then has a == b, i.e. a point.
        return _construct(obs, SegmentObstacle, start=obs.vector("start", 2),
                          end=obs.vector("end", 2))
    motion = _motion_keys(obs)
    # with a path the position may be left out: it is the path's point at t = 0
    start = _path_start(motion)
    if kind == "point":
        return _construct(obs, PointObstacle, position=obs.vector("position", 2, default=start),
                          **motion)
    return _construct(obs, CircleObstacle, center=obs.vector("center", 2, default=start),
                      radius=obs.number("radius", low=0, strict=True), **motion)


def _solver_keys(table: _Table | None) -> dict[str, Any]:
    """The solver keys a ``[solver]`` table writes, each checked on its own."""
    if table is None:
        return {}
    values: dict[str, Any] = {}
    for name in table.data:
        if name == "backend":
            values[name] = table.string(name)
        elif name == "rescue":
            # TOML has no null: the word "none" switches the rescue off
            word = table.string(name)
            values[name] = None if word == "none" else word
        elif name in ("sqp_iterations", "first_step_iterations", "max_iter"):
            values[name] = table.integer(name, 1)
        elif name in ("scaling", "extra_iterations", "stall_iterations"):
            values[name] = table.integer(name, 0)
        elif name in ("bound_tolerance", "linearisation_tolerance", "stall_share"):
            values[name] = table.number(name, low=0, strict=True)
        elif name in ("eps_abs", "eps_rel"):
            values[name] = table.number(name, low=0)
        elif name == "time_limit":
            values[name] = table.number(name, low=0, strict=True)
        else:
            values[name] = table.boolean(name, default=False)
    _construct(table, SolverSettings, **values)  # the settings' own rules (backend spelling)
    return values


def _layer(table: _Table, defaults: Mapping[str, Any], shared: Mapping[str, Any],
           model: Model | None = None) -> dict[str, Any]:
    """Read and validate the keys both MPC layers share, their solver included.

    With a ``model``, ``R`` and ``R_delta`` have one entry per model input (its
    forces); an omitted ``R_delta`` is then zero.
    """
    horizon = table.integer("horizon", 1, MAX_HORIZON)
    solver_table = table.table("solver", _SOLVER, default=None)
    # key by key: the layer's own [<layer>.solver] over the shared [solver] over the defaults
    solver = {name: defaults[f"solver.{name}"] for name in _SOLVER}
    solver.update(shared)
    solver.update(_solver_keys(solver_table))
    n_inputs = 3 if model is None else model.nu
    r_delta_default = defaults[table.key("R_delta")] if model is None else (0.0,) * n_inputs
    return dict(
        horizon=horizon,
        control_horizon=table.integer("control_horizon", 1, horizon),
        Q=table.vector("Q", 3, low=0),
        R=table.vector("R", n_inputs, low=0),
        R_delta=table.vector("R_delta", n_inputs, default=r_delta_default, low=0),
        solver=_construct(solver_table or table, SolverSettings, **solver),
    )


def _replanner_dt(rep: _Table, dt: float) -> float:
    """``[replanner] dt`` (an extension of the format): the sample time or a multiple k of it.

    The re-planner then runs at every k-th sample (see :class:`~rti_mpc.Controller`).
    """
    if "dt" not in rep.data:
        return dt
    value = rep.number("dt", low=0, strict=True)
    if replan_every(value, dt) is None:
        raise rep.error("dt", f"expected the sample time dt ({dt:g}) or an integer multiple of "
                              f"it, got {value:g}")
    return value


def _format_and_profile(top: _Table) -> str | None:
    if "format" in top.data:
        value = top.data["format"]
        if isinstance(value, bool) or not isinstance(value, int) or value != FORMAT_VERSION:
            raise top.error("format", f"expected {FORMAT_VERSION} (the version this loader reads), "
                                      f"got {_show(value)}")
    return top.string("profile", ("paper",)) if "profile" in top.data else None


def scenario_from_dict(data: Mapping[str, Any], source: str) -> Scenario:
    """Validate a parsed scenario (the TOML file as nested dicts) and build it.

    Parameters
    ----------
    data : mapping
        Tables as mappings, arrays as lists or tuples, as :mod:`tomllib` returns.
    source : str
        Where the data came from; every error message names it.

    Returns
    -------
    Scenario

    Raises
    ------
    ScenarioError
        Naming ``source`` and the dotted key at fault. Optional keys take the
        values of :func:`file_defaults` (the Python settings' defaults, or the
        paper's with ``profile = "paper"``); an optional ``[backstepping]`` table,
        when present, must give both gains. ``[vehicle] model = "fossen3dof"`` needs
        a ``preset``, ``[vehicle.parameters]`` (the keys of
        :class:`~rti_mpc.models.FossenParameters`, all of them without a preset) or both
        (the table then overrides the preset's values); ``[tracker] R`` / ``R_delta`` have
        one entry per vehicle input.
    """
    top = _Table(source, "", data, _TOP)
    profile = _format_and_profile(top)
    defaults = file_defaults(profile)
    name = top.string("name")
    dt = top.number("dt", low=0, strict=True)
    steps = top.integer("steps", 1, MAX_STEPS)
    reference = _reference(top, defaults)

    vehicle = top.table("vehicle", _VEHICLE)
    model_name = vehicle.string("model", _MODELS, default="kinematic")
    vehicle_model: Model | None = None
    vehicle_preset: str | None = None
    vehicle_parameters: FossenParameters | None = None
    if model_name == "kinematic":
        for key in ("preset", "parameters"):
            if key in vehicle.data:
                raise vehicle.error(key, f'the kinematic model has no {key} (expected '
                                         f'model = "fossen3dof" with a preset or parameters)')
        initial_state = vehicle.vector("initial_state", 3)
    else:
        if "preset" in vehicle.data or "parameters" not in vehicle.data:
            vehicle_preset = vehicle.string("preset", PRESETS)
        raw_state = vehicle.get("initial_state", expected="an array of 3 or 6 numbers")
        n_state = 3 if _is_array(raw_state) and len(raw_state) == 3 else 6
        initial_state = _vector(source, vehicle.key("initial_state"), raw_state, n_state)
        if n_state == 3:  # a pose alone: the vehicle starts at rest
            initial_state = initial_state + (0.0, 0.0, 0.0)
        if "parameters" in vehicle.data:
            vehicle_parameters = _vehicle_parameters(vehicle, vehicle_preset, name)
            vehicle_model = _parameters_model(vehicle_parameters)
        else:
            vehicle_model = _vehicle_model(vehicle_preset)
    vehicle_radius = vehicle.number("radius", default=defaults["vehicle.radius"], low=0)

    lim = top.table("limits", ("u", "v", "r", "du", "dv", "dr", "u_min"))
    limits = _construct(lim, Limits, **{
        k: lim.number(k, default=defaults.get(f"limits.{k}", _REQUIRED), low=0, strict=True)
        for k in ("u", "v", "r", "du", "dv", "dr")
    })
    planner_model: dict[str, Model] = {}
    min_surge: float | None = None
    if "u_min" in lim.data:
        # a minimum steering speed for the plans: a propeller-and-rudder craft that brakes
        # in front of an obstacle coasts into it and cannot turn on the spot
        if vehicle_model is None:
            raise lim.error("u_min", 'a minimum surge speed is for a dynamic vehicle '
                                     '(expected [vehicle] model = "fossen3dof")')
        min_surge = lim.number("u_min", low=-limits.u)
        rates = [k for k in ("du", "dv", "dr") if k in lim.data]
        if rates:
            # the re-planner then predicts with its own kinematic model, which has no rate
            # bounds: refuse rather than drop them silently
            raise lim.error(rates[0], "rate bounds do not combine with limits.u_min yet "
                                      "(use [replanner] R_delta to smooth the plan)")
        if min_surge >= limits.u:
            raise lim.error("u_min", f"expected a value below limits.u ({limits.u}), "
                                     f"got {min_surge}")
        planner_model["model"] = _planner_model(limits, min_surge)

    raw_obstacles = top.get("obstacles", [])
    if not _is_array(raw_obstacles):
        raise top.error("obstacles", f"expected an array of tables ([[obstacles]]), "
                                     f"got {_show(raw_obstacles)}")
    obstacles = tuple(_obstacle(source, i, raw) for i, raw in enumerate(raw_obstacles))
    appears = tuple(
        _Table(source, f"obstacles[{i}]", raw, tuple(raw)).number("appears_at", default=0.0, low=0)
        for i, raw in enumerate(raw_obstacles)
    )
    appears_at = appears if any(appears) else ()
    sensor = top.table("sensor", ("range",), default=None)
    sensor_range = None if sensor is None else sensor.number("range", low=0, strict=True)

    shared = _solver_keys(top.table("solver", _SOLVER, default=None))
    rep = top.table("replanner", _REPLANNER)
    replanner = _construct(
        rep, ReplannerSettings, dt=_replanner_dt(rep, dt), limits=limits, **_layer(rep, defaults, shared),
        **planner_model,
        S_obs=rep.number("S_obs", low=0),
        zeta=rep.number("zeta", default=defaults["replanner.zeta"], low=0, strict=True),
        obstacle_range=rep.number("obstacle_range", default=defaults["replanner.obstacle_range"],
                                  low=0, strict=True),
        reference=rep.string("reference", ("time", "path"), default=defaults["replanner.reference"]),
        hard_clearance=rep.boolean("hard_clearance", default=defaults["replanner.hard_clearance"]),
        clearance_margin=rep.number("clearance_margin", default=defaults["replanner.clearance_margin"],
                                    low=0),
    )
    if replanner.reference == "path" and reference.goal is None:
        raise ScenarioError(source, "reference.goal", 'replanner.reference = "path" needs a '
                                                      "goal: expected [x, y, psi] in [reference]")

    trk = top.table("tracker", _TRACKER)
    extra = {} if vehicle_model is None else {"model": vehicle_model}
    tracker = _construct(trk, TrackerSettings, dt=dt, limits=limits,
                         **_layer(trk, defaults, shared, vehicle_model),
                         Q_terminal=trk.vector("Q_terminal", 3, low=0),
                         disturbance_time_constant=trk.number(
                             "disturbance_time_constant",
                             default=defaults["tracker.disturbance_time_constant"], low=0,
                             strict=True),
                         **extra)

    bs = top.table("backstepping", ("k1", "k2"), default=None)
    backstepping = BacksteppingSettings(defaults["backstepping.k1"], defaults["backstepping.k2"]) \
        if bs is None else _construct(bs, BacksteppingSettings, k1=bs.number("k1", low=0, strict=True),
                                      k2=bs.number("k2", low=0, strict=True))

    return Scenario(name=name, dt=dt, steps=steps, reference=reference,
                    initial_state=initial_state, vehicle_radius=vehicle_radius, limits=limits,
                    obstacles=obstacles, replanner=replanner, tracker=tracker,
                    backstepping=backstepping, source=source, profile=profile,
                    vehicle_model=vehicle_model, vehicle_preset=vehicle_preset,
                    vehicle_parameters=vehicle_parameters, min_surge=min_surge,
                    appears_at=appears_at, sensor_range=sensor_range)


# --------------------------------------------------------------------------- listing


def _toml(value: Any) -> str:
    """``value`` in TOML's spelling (``inf`` for an unlimited range)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, float):
        return ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, (tuple, list)):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return repr(value)


def _lines(values: Mapping[str, Any], unset: Mapping[str, str] | None = None) -> list[str]:
    lines = []
    for key, value in values.items():
        if value is None:  # TOML has no null: say what leaving the key out means
            lines.append(f"# {key} not set: {(unset or {}).get(key, 'none')}")
        else:
            lines.append(f"{key} = {_toml(value)}")
    return lines


def _solver_lines(header: str, solver: SolverSettings) -> list[str]:
    values = {k: getattr(solver, k) for k in _SOLVER}
    return ["", header, *_lines(values, {"time_limit": "no time limit"})]


def scenario_listing(scenario: Scenario) -> str:
    """Every key of the format with the value ``scenario`` runs with, as TOML-like text.

    What ``rti-mpc check FILE`` prints: the keys a file wrote and those it left
    out alike, each with its effective value, including both layers' solver
    settings in full (as ``[replanner.solver]`` and ``[tracker.solver]``). A key
    whose value is "not set" (no goal, no rate bound, no time limit) is a comment.
    Without such a value the text loads back as the same scenario, except that an
    unlimited obstacle range is written ``inf``, which a file may not write.

    Parameters
    ----------
    scenario : Scenario
        What to list.

    Returns
    -------
    str
        The listing, lines joined by newlines, ending in a newline.
    """
    ref = scenario.reference
    rep, trk = scenario.replanner, scenario.tracker
    lines = [f"# {scenario.name} ({scenario.source}): {scenario.steps} steps of {scenario.dt} s, "
             f"{len(scenario.obstacles)} obstacles; every key with its effective value",
             f"format = {FORMAT_VERSION}"]
    if scenario.profile is not None:
        lines.append(f"profile = {_toml(scenario.profile)}")
    lines += _lines({"name": scenario.name, "dt": scenario.dt, "steps": scenario.steps})
    if isinstance(ref, CircleReference):
        reference = {"type": "circle", "radius": ref.radius, "omega": ref.omega,
                     "center": ref.center, "psi0": ref.psi0}
    else:
        reference = {"type": "waypoints", "points": ref.points, "times": ref.times}
    lines += ["", "[reference]", *_lines({**reference, "goal": ref.goal}, {"goal": "no goal"})]
    model_lines = ['model = "kinematic"'] if scenario.vehicle_model is None else \
        ['model = "fossen3dof"']
    if scenario.vehicle_preset is not None:
        model_lines.append(f"preset = {_toml(scenario.vehicle_preset)}")
    lines += ["", "[vehicle]", *model_lines,
              *_lines({"initial_state": scenario.initial_state, "radius": scenario.vehicle_radius})]
    if scenario.vehicle_parameters is not None:
        # the effective set in full (the preset's values with the file's overrides)
        params = scenario.vehicle_parameters
        lines += ["", "[vehicle.parameters]", *_lines({
            k: (v.tolist() if isinstance(v, np.ndarray) else v)
            for k in _PARAMETERS for v in (getattr(params, k),)})]
    lim = scenario.limits
    lines += ["", "[limits]", *_lines({k: getattr(lim, k) for k in ("u", "v", "r", "du", "dv", "dr")},
                                      {k: "no rate bound" for k in ("du", "dv", "dr")})]
    if scenario.min_surge is not None:
        lines.append(f"u_min = {_toml(scenario.min_surge)}")
    for index, obstacle in enumerate(scenario.obstacles):
        if isinstance(obstacle, PointObstacle):
            keys = {"type": "point", "position": obstacle.position}
        elif isinstance(obstacle, SegmentObstacle):
            keys = {"type": "segment", "start": obstacle.start, "end": obstacle.end}
        else:
            keys = {"type": "circle", "center": obstacle.center, "radius": obstacle.radius}
        if not isinstance(obstacle, SegmentObstacle):
            if obstacle.velocity is not None:
                keys["velocity"] = obstacle.velocity
            if obstacle.path is not None:
                keys["path"] = [list(p) for p in obstacle.path]
                keys["times"] = obstacle.times
        keys["appears_at"] = scenario.appears_at[index] if scenario.appears_at else 0.0
        lines += ["", "[[obstacles]]", *_lines(keys)]
    if scenario.sensor_range is None:  # an empty [sensor] table would read back as an error
        lines += ["", "# [sensor] not set: every obstacle is known once it exists"]
    else:
        lines += ["", "[sensor]", *_lines({"range": scenario.sensor_range})]
    for header, layer, extra in (
        ("replanner", rep, ("S_obs", "zeta", "obstacle_range", "reference", "hard_clearance",
                            "clearance_margin")),
        ("tracker", trk, ("Q_terminal", "disturbance_time_constant")),
    ):
        keys = ("horizon", "control_horizon", "Q", "R", "R_delta") + extra
        lines += ["", f"[{header}]", *_lines({k: getattr(layer, k) for k in keys},
                                             {"disturbance_time_constant": "no estimate"})]
        if header == "replanner":
            # an extension of the format: written only where it differs from the sample time
            lines += _lines({"dt": None if layer.dt == scenario.dt else layer.dt},
                            {"dt": "the sample time (re-planned every sample)"})
        lines += _solver_lines(f"[{header}.solver]", layer.solver)
    bs = scenario.backstepping
    lines += ["", "[backstepping]", *_lines({"k1": bs.k1, "k2": bs.k2})]
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------- files


def _builtin_dir() -> Any:
    return resources.files(__package__) / "scenarios"


def _is_name(path_or_name: object) -> bool:
    """Whether ``path_or_name`` is written as a built-in's name rather than as a path."""
    return (isinstance(path_or_name, str) and not path_or_name.endswith(".toml")
            and not any(sep and sep in path_or_name for sep in ("/", os.sep, os.altsep)))


def list_builtin_scenarios() -> tuple[str, ...]:
    """Names of the scenarios shipped with the package, e.g. ``("circle", "polyline")``."""
    return tuple(sorted(p.name[:-5] for p in _builtin_dir().iterdir() if p.name.endswith(".toml")))


def read_scenario_data(path_or_name: str | os.PathLike[str]) -> tuple[dict[str, Any], str]:
    """Read a scenario file, or a built-in by name, as the parsed TOML, unvalidated.

    For callers that edit keys before :func:`scenario_from_dict` validates them
    (the campaigns of :mod:`rti_mpc.sweep` set grid factors this way).

    Parameters
    ----------
    path_or_name : str or os.PathLike
        As for :func:`load_scenario`.

    Returns
    -------
    data : dict
        The TOML document as nested dicts and lists.
    source : str
        The path as given, or ``"builtin:<name>"``.

    Raises
    ------
    ScenarioError
        If the file cannot be read or parsed (key ``""``).
    """
    if _is_name(path_or_name) and path_or_name in list_builtin_scenarios():
        source = _BUILTIN_PREFIX + path_or_name
        raw = (_builtin_dir() / f"{path_or_name}.toml").read_bytes()
    else:
        source = os.fspath(path_or_name)
        try:
            with open(source, "rb") as f:
                raw = f.read()
        except FileNotFoundError:
            # A bare word was probably meant as a built-in: say which ones exist.
            hint = (f" (nor a built-in scenario: {', '.join(list_builtin_scenarios())})"
                    if _is_name(source) else "")
            raise ScenarioError(source, "", f"file not found{hint}") from None
        except OSError as err:
            reason = err.strerror or str(err)
            raise ScenarioError(source, "", f"cannot read the file: {reason}") from None
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(source, "", "invalid TOML: the file is not UTF-8 text") from None
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(source, "", f"invalid TOML: {err}") from None
    return data, source


def load_scenario(path_or_name: str | os.PathLike[str]) -> Scenario:
    """Load a scenario file, or a built-in scenario by name.

    Parameters
    ----------
    path_or_name : str or os.PathLike
        A plain string without a path separator and without a ``.toml`` suffix
        that names a built-in (see :func:`list_builtin_scenarios`) loads that
        scenario; anything else is a path to a TOML file.

    Returns
    -------
    Scenario
        With ``source`` the path as given, or ``"builtin:<name>"``.

    Raises
    ------
    ScenarioError
        If the file cannot be read or parsed (key ``""``) or any key is refused.
    """
    return scenario_from_dict(*read_scenario_data(path_or_name))
