"""Campaign files and single runs: what ``docs/campaign-format.md`` specifies.

Nothing here needs Dask or pyarrow: a run is a plain function of the campaign
and its :class:`Run`, so the engine can ship it to any worker and ``--only``
can replay it in-process.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import re
import time
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

from .. import metrics
from ..errors import ScenarioError
from ..scenario import (
    Scenario,
    _Table,
    list_builtin_scenarios,
    read_scenario_data,
    scenario_from_dict,
)
from ..simulate import Disturbances, SimResult, simulate

__all__ = [
    "METRICS",
    "RANDOM_FACTORS",
    "Campaign",
    "Distribution",
    "Run",
    "build_run",
    "campaign_from_dict",
    "draw_random",
    "execute",
    "expand",
    "load_campaign",
    "make_run_id",
]

METRICS = ("rms_error_m", "min_clearance_m", "collisions", "fallbacks", "max_jump",
           "step_median_us", "step_p99_us", "goal_reached")
"""Metric columns a campaign may record, in table order (see the format)."""

RANDOM_FACTORS = {
    # name: (draws per run, or "obstacles" for two per obstacle; unit)
    "noise_position": (1, "m"),
    "noise_heading": (1, "rad"),
    "current_speed": (1, "m/s"),
    "current_direction": (1, "rad"),
    "obstacle_jitter": ("obstacles", "m"),
    "start_position": (2, "m"),
    "start_heading": (1, "rad"),
}
"""Random factors a campaign may draw, with how many numbers each draws per run."""

_TOP = ("name", "scenario", "seeds", "seed", "steps", "controller", "timeout", "out",
        "metrics", "goal_tolerance", "grid", "random")
_KEY_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")
_SCALARS = (bool, int, float, str)


# --------------------------------------------------------------------------- format


@dataclass(frozen=True)
class Distribution:
    """How a random factor is drawn.

    Parameters
    ----------
    kind : {"uniform", "normal"}
        Uniform on ``[low, high]``, or normal with ``mean`` and ``std``
        truncated to ``[low, high]`` (drawn by inverting the CDF, so the draw
        stays a pure function of the generator's state).
    low, high : float
        Bounds, in the unit of the factor; ``low < high``. A normal's may be
        infinite.
    mean, std : float
        The normal's centre and spread (``std > 0``); ignored for uniform.
    """

    kind: str
    low: float
    high: float
    mean: float = 0.0
    std: float = 1.0

    def __post_init__(self) -> None:
        if self.kind not in ("uniform", "normal"):
            raise ValueError(f"Distribution.kind: expected 'uniform' or 'normal', got {self.kind!r}")
        for name in ("low", "high", "mean", "std"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or math.isnan(value):
                raise ValueError(f"Distribution.{name}: expected a number, got {value!r}")
        if self.kind == "uniform" and not (math.isfinite(self.low) and math.isfinite(self.high)):
            raise ValueError("Distribution.low: a uniform distribution needs finite bounds")
        if not self.low < self.high:
            raise ValueError(f"Distribution.high: expected a number > low = {self.low!r}, "
                             f"got {self.high!r}")
        if not (math.isfinite(self.mean) and math.isfinite(self.std) and self.std > 0):
            raise ValueError(f"Distribution.std: expected a finite number > 0, got {self.std!r}")

    def sample(self, rng: np.random.Generator, size: int) -> np.ndarray:
        """Draw ``size`` values with ``rng``, shape (size,)."""
        u = rng.random(size)
        if self.kind == "uniform":
            return self.low + (self.high - self.low) * u
        lo, hi = ndtr((self.low - self.mean) / self.std), ndtr((self.high - self.mean) / self.std)
        # Clip: ndtri of a probability rounding onto a bound's may land a hair outside it.
        return np.clip(self.mean + self.std * ndtri(lo + (hi - lo) * u), self.low, self.high)


@dataclass(frozen=True)
class Campaign:
    """A Monte-Carlo campaign: a base scenario, factors to vary, seeds, metrics.

    Parameters
    ----------
    name : str
        Campaign name.
    base : Mapping
        The base scenario's TOML document (nested dicts); grid factors edit a copy.
    base_source : str
        Where the base came from (a path or ``"builtin:<name>"``).
    grid : tuple of (str, tuple)
        Grid factors: a dotted scenario key and its levels, in file order.
    random : tuple of (str, Distribution)
        Random factors (names of :data:`RANDOM_FACTORS`), in file order.
    seeds : int
        Runs per grid point, >= 1.
    seed : int
        Campaign seed: every run's random draws derive from it.
    steps : int or None
        Closed-loop samples per run; None for the scenario's own.
    controller : {"mpc", "backstepping"}
        The controller each run uses.
    timeout : float or None
        Wall-clock limit per run [s], > 0; None for none.
    metrics : tuple of str
        Metric columns to record (names of :data:`METRICS`).
    goal_tolerance : float
        Distance [m] within which the final position counts as the goal reached, > 0.
    out : Path
        Where the Parquet table goes.
    source : str
        The campaign file (or ``"<dict>"``).
    """

    name: str
    base: Mapping[str, Any]
    base_source: str
    grid: tuple[tuple[str, tuple[Any, ...]], ...]
    random: tuple[tuple[str, Distribution], ...]
    seeds: int
    seed: int = 0
    steps: int | None = None
    controller: str = "mpc"
    timeout: float | None = None
    metrics: tuple[str, ...] = METRICS
    goal_tolerance: float = 0.5
    out: Path = Path("out") / "campaign.parquet"
    source: str = "<dict>"

    def __post_init__(self) -> None:
        if isinstance(self.seeds, bool) or not isinstance(self.seeds, int) or self.seeds < 1:
            raise ValueError(f"Campaign.seeds: expected an integer >= 1, got {self.seeds!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"Campaign.seed: expected an integer, got {self.seed!r}")
        if self.controller not in ("mpc", "backstepping"):
            raise ValueError(f"Campaign.controller: expected 'mpc' or 'backstepping', "
                             f"got {self.controller!r}")
        if self.timeout is not None and not self.timeout > 0:
            raise ValueError(f"Campaign.timeout: expected a number > 0, got {self.timeout!r}")
        if not self.goal_tolerance > 0:
            raise ValueError(f"Campaign.goal_tolerance: expected a number > 0, "
                             f"got {self.goal_tolerance!r}")
        unknown = [m for m in self.metrics if m not in METRICS]
        if unknown or not self.metrics:
            raise ValueError(f"Campaign.metrics: expected names from {', '.join(METRICS)}, "
                             f"got {list(self.metrics)!r}")
        for name, _ in self.random:
            if name not in RANDOM_FACTORS:
                raise ValueError(f"Campaign.random: unknown factor {name!r}")
        for key, levels in self.grid:
            if not levels:
                raise ValueError(f"Campaign.grid: {key} has no levels")

    @property
    def runs(self) -> int:
        """Number of runs: the product of the grid's level counts times ``seeds``."""
        return math.prod(len(levels) for _, levels in self.grid) * self.seeds


@dataclass(frozen=True)
class Run:
    """One run of a campaign.

    Parameters
    ----------
    run_id : str
        12 hex digits of :func:`make_run_id`: the same run has the same id anywhere.
    index : int
        Position in the campaign's order (grid in file order, seeds innermost).
    grid : tuple of (str, object)
        The level of every grid factor.
    seed_index : int
        Which of the campaign's seeds, ``0 <= seed_index < seeds``.
    """

    run_id: str
    index: int
    grid: tuple[tuple[str, Any], ...]
    seed_index: int


def _parse_key(src: str, where: str, key: object) -> list[tuple[str, int | None]]:
    """A dotted scenario key (``obstacles[1].position``) as (name, index) parts."""
    parts = [_KEY_PART.match(p) for p in key.split(".")] if isinstance(key, str) else [None]
    if not all(parts):
        raise ScenarioError(src, where, "expected a dotted scenario key such as "
                                        "replanner.horizon or obstacles[1].position")
    return [(m.group(1), None if m.group(2) is None else int(m.group(2))) for m in parts]


def _set_key(data: dict[str, Any], parts: list[tuple[str, int | None]], value: Any) -> str | None:
    """Set ``value`` at ``parts`` inside ``data``; returns why not, or None."""
    node: Any = data
    for depth, (name, index) in enumerate(parts):
        last = depth == len(parts) - 1
        if not isinstance(node, dict):
            return f"{'.'.join(p for p, _ in parts[:depth])} is not a table in the base scenario"
        if index is None:
            if last:
                node[name] = copy.deepcopy(value)
                return None
            # A missing table (an optional one such as [backstepping]) is created: the
            # loader then says whether the key belongs there.
            node = node.setdefault(name, {})
            continue
        items = node.get(name)
        if not isinstance(items, list) or index >= len(items):
            count = len(items) if isinstance(items, list) else 0
            return f"the base scenario has no {name}[{index}] ({count} entries)"
        if last:
            items[index] = copy.deepcopy(value)
            return None
        node = items[index]
    return None  # pragma: no cover - parts is never empty


def _relative(folder: Path, value: str) -> Path:
    path = Path(value).expanduser()
    return path if path.is_absolute() else folder / path


def _distribution(table: _Table) -> Distribution:
    kind = table.string("distribution", ("uniform", "normal"))
    allowed = ("distribution", "low", "high") + (("mean", "std") if kind == "normal" else ())
    spec = _Table(table.src, table.prefix, table.data, allowed, f' for distribution = "{kind}"')
    if kind == "uniform":
        low, high = spec.number("low"), spec.number("high")
        mean, std = 0.0, 1.0
    else:
        mean, std = spec.number("mean"), spec.number("std", low=0, strict=True)
        low, high = spec.number("low", default=-math.inf), spec.number("high", default=math.inf)
    if not low < high:
        raise spec.error("high", f"expected a number > low = {low:g}, got {high:g}")
    return Distribution(kind, float(low), float(high), float(mean), float(std))


def campaign_from_dict(data: Mapping[str, Any], source: str = "<dict>",
                       folder: str | os.PathLike[str] = ".") -> Campaign:
    """Validate a parsed campaign file and build it.

    Parameters
    ----------
    data : mapping
        The TOML document as :mod:`tomllib` returns it.
    source : str
        Where it came from; every error names it.
    folder : str or os.PathLike
        Relative paths (``scenario``, ``out``) are resolved against it.

    Returns
    -------
    Campaign

    Raises
    ------
    ScenarioError
        Naming ``source`` and the dotted key at fault, or naming the base
        scenario's file and key when the base itself is refused.
    """
    folder = Path(folder)
    top = _Table(source, "", data, _TOP)
    name = top.string("name")
    base_name = top.string("scenario")
    # A built-in's name wins, as for `rti-mpc run`; anything else is a path.
    base_arg = (base_name if base_name in list_builtin_scenarios()
                else str(_relative(folder, base_name)))
    try:
        base, base_source = read_scenario_data(base_arg)
    except ScenarioError as err:
        # The file could not be read: the campaign's key is at fault, not one of the base's.
        raise top.error("scenario", str(err)) from None
    scenario_from_dict(base, base_source)  # a bad base is refused now, not in every run
    seeds = top.integer("seeds", 1)
    seed = top.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise top.error("seed", f"expected an integer, got {seed!r}")
    steps = top.integer("steps", 1) if "steps" in data else None
    controller = top.string("controller", ("mpc", "backstepping"), default="mpc")
    timeout = top.number("timeout", default=None, low=0, strict=True)
    goal_tolerance = top.number("goal_tolerance", default=0.5, low=0, strict=True)
    out = _relative(folder, top.string("out")) if "out" in data else \
        Path("out") / re.sub(r"[^A-Za-z0-9._-]+", "_", name) / "runs.parquet"
    chosen = top.get("metrics", list(METRICS))
    if not isinstance(chosen, list) or not chosen:
        raise top.error("metrics", f"expected a non-empty array of names from {', '.join(METRICS)}")
    for item in chosen:
        if item not in METRICS:
            raise top.error("metrics", f"unknown metric {item!r} (expected names from "
                                       f"{', '.join(METRICS)})")

    grid_table = top.get("grid", {})
    if not isinstance(grid_table, Mapping):
        raise top.error("grid", "expected a table of dotted scenario keys")
    grid = []
    for key, levels in grid_table.items():
        where = f"grid.{key}" if isinstance(key, str) and "." not in key else f'grid."{key}"'
        parts = _parse_key(source, where, key)
        if not isinstance(levels, list) or not levels:
            raise ScenarioError(source, where, "expected a non-empty array of levels")
        if len({json.dumps(v, sort_keys=True) for v in levels}) != len(levels):
            raise ScenarioError(source, where, "expected distinct levels")
        problem = _set_key(copy.deepcopy(dict(base)), parts, levels[0])
        if problem:
            raise ScenarioError(source, where, problem)
        grid.append((key, tuple(levels)))

    random_table = top.table("random", tuple(RANDOM_FACTORS), default={})
    random = tuple((factor, _distribution(random_table.table(
        factor, ("distribution", "low", "high", "mean", "std"))))
        for factor in random_table.data)
    if "current_direction" in random_table.data and "current_speed" not in random_table.data:
        raise random_table.error("current_direction", "needs random.current_speed too")
    return Campaign(name=name, base=base, base_source=base_source, grid=tuple(grid),
                    random=random, seeds=seeds, seed=seed, steps=steps, controller=controller,
                    timeout=timeout, metrics=tuple(m for m in METRICS if m in chosen),
                    goal_tolerance=goal_tolerance, out=out, source=source)


def load_campaign(path: str | os.PathLike[str]) -> Campaign:
    """Load a campaign file (TOML, ``docs/campaign-format.md``).

    Parameters
    ----------
    path : str or os.PathLike
        The file; its ``scenario`` and ``out`` are resolved against its folder.

    Returns
    -------
    Campaign

    Raises
    ------
    ScenarioError
        Naming the file and the dotted key at fault (key ``""`` when the file
        cannot be read or parsed).
    """
    source = os.fspath(path)
    try:
        with open(source, "rb") as handle:
            data = tomllib.load(handle)
    except FileNotFoundError:
        raise ScenarioError(source, "", "file not found") from None
    except OSError as err:
        raise ScenarioError(source, "", f"cannot read the file: {err.strerror or err}") from None
    except (UnicodeDecodeError, tomllib.TOMLDecodeError) as err:
        raise ScenarioError(source, "", f"invalid TOML: {err}") from None
    return campaign_from_dict(data, source, Path(source).resolve().parent)


# --------------------------------------------------------------------------- runs


def _digest(*parts: Any) -> str:
    # JSON with sorted keys is the same text on every machine and Python, unlike hash().
    return hashlib.sha256(json.dumps(parts, sort_keys=True).encode()).hexdigest()


def make_run_id(seed: int, grid: Mapping[str, Any], seed_index: int) -> str:
    """The run's id: 12 hex digits of SHA-256 over ``[seed, grid, seed_index]`` as JSON.

    Parameters
    ----------
    seed : int
        The campaign seed.
    grid : mapping
        Every grid factor's key and level.
    seed_index : int
        Which of the campaign's seeds.

    Returns
    -------
    str
        ``sha256(json.dumps([seed, grid, seed_index], sort_keys=True))[:12]``.
    """
    return _digest(seed, dict(grid), seed_index)[:12]


def expand(campaign: Campaign) -> tuple[Run, ...]:
    """Every run of ``campaign``, in order: grid factors in file order, seeds innermost."""
    keys = [key for key, _ in campaign.grid]
    points = itertools.product(*(levels for _, levels in campaign.grid))
    runs = []
    for point in points:
        grid = tuple(zip(keys, point))
        for seed_index in range(campaign.seeds):
            runs.append(Run(make_run_id(campaign.seed, dict(grid), seed_index), len(runs), grid,
                            seed_index))
    return tuple(runs)


def _stream(campaign: Campaign, run: Run, name: str) -> np.random.Generator:
    # One generator per factor: adding or removing a factor leaves the others' draws alone.
    return np.random.default_rng(int(_digest(campaign.seed, dict(run.grid), run.seed_index, name),
                                     16))


def draw_random(campaign: Campaign, run: Run) -> dict[str, Any]:
    """The run's random draws, a pure function of campaign seed, grid levels and seed index.

    Returns
    -------
    dict
        ``noise_seed`` (the measurement noise generator's seed, int) and, per
        random factor of the campaign, a float, or a list of floats for
        ``start_position`` ([dx, dy] [m]) and ``obstacle_jitter`` ([dx0, dy0,
        dx1, dy1, ...] [m], one pair per obstacle of the base scenario).
    """
    draws: dict[str, Any] = {
        "noise_seed": int(_stream(campaign, run, "noise_seed").integers(2 ** 63))}
    for name, dist in campaign.random:
        count = RANDOM_FACTORS[name][0]
        size = 2 * len(campaign.base.get("obstacles", [])) if count == "obstacles" else count
        values = dist.sample(_stream(campaign, run, name), size)
        draws[name] = float(values[0]) if count == 1 else [float(v) for v in values]
    return draws


def _shift(point: Any, dx: float, dy: float) -> list[Any]:
    # Leave a malformed point for the loader to refuse with its own key.
    if isinstance(point, list) and len(point) == 2 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in point):
        return [point[0] + dx, point[1] + dy]
    return point


def build_run(campaign: Campaign, run: Run,
              draws: Mapping[str, Any] | None = None) -> tuple[Scenario, Disturbances]:
    """The scenario and disturbances of ``run``.

    Grid levels are written into a copy of the base TOML document, obstacle
    jitter and start spread are added to its positions, and the loader
    validates the result, so a bad level is refused as in a scenario file.

    Raises
    ------
    ScenarioError
        From :func:`~rti_mpc.scenario.scenario_from_dict`, naming the key.
    """
    draws = draw_random(campaign, run) if draws is None else draws
    data = copy.deepcopy(dict(campaign.base))
    for key, level in run.grid:
        problem = _set_key(data, _parse_key(campaign.source, f"grid.{key}", key), level)
        if problem:
            raise ScenarioError(campaign.base_source, key, problem)
    jitter = draws.get("obstacle_jitter")
    if jitter is not None:
        for i, obstacle in enumerate(data.get("obstacles", [])):
            if isinstance(obstacle, dict):
                dx, dy = jitter[2 * i], jitter[2 * i + 1]
                # A segment moves rigidly: its shape is part of the scenario, its place is not.
                for name in ("position", "start", "end", "center"):
                    if name in obstacle:
                        obstacle[name] = _shift(obstacle[name], dx, dy)
    vehicle = data.get("vehicle")
    state = vehicle.get("initial_state") if isinstance(vehicle, dict) else None
    if isinstance(state, list) and len(state) == 3:
        dx, dy = draws.get("start_position", (0.0, 0.0))
        vehicle["initial_state"] = [*_shift(state[:2], dx, dy),
                                    state[2] + draws.get("start_heading", 0.0)]
    scenario = scenario_from_dict(data, campaign.base_source)
    noise_xy, noise_psi = draws.get("noise_position", 0.0), draws.get("noise_heading", 0.0)
    speed, direction = draws.get("current_speed", 0.0), draws.get("current_direction", 0.0)
    world = Disturbances(noise_std=(noise_xy, noise_xy, noise_psi), seed=draws["noise_seed"],
                         current=(speed * math.cos(direction), speed * math.sin(direction)))
    return scenario, world


class RunTimeout(Exception):
    """A run exceeded the campaign's ``timeout``."""


def _metrics(campaign: Campaign, scenario: Scenario, result: SimResult) -> dict[str, Any]:
    goal = scenario.reference.goal
    target = result.references[-1, :2] if goal is None else np.asarray(goal[:2])
    nearest = result.clearance.min(axis=1) if result.clearance.shape[1] else np.zeros(0)
    times = metrics.step_time_percentiles(result)
    values = {
        "rms_error_m": metrics.tracking_error(result)["rms_position"],
        "min_clearance_m": float(nearest.min()) if nearest.size else math.inf,
        "collisions": int((nearest < 0).sum()),
        "fallbacks": int(result.fallback.sum()),
        "max_jump": float(np.abs(metrics.normalised_jumps(result)).max()),
        "step_median_us": times["median_us"],
        "step_p99_us": times["p99_us"],
        "goal_reached": bool(np.hypot(*(result.states[-1, :2] - target)) <= campaign.goal_tolerance),
    }
    return {name: values[name] for name in campaign.metrics}


def execute(run: Run, campaign: Campaign) -> dict[str, Any]:
    """Run one run and return its row; never raises.

    Returns
    -------
    dict
        ``run_id``, ``index``, ``seed_index``, ``grid.<key>`` per grid factor,
        ``random.<name>`` per random factor, ``noise_seed``, ``status``
        (``"ok"``, ``"error"`` or ``"timeout"``), ``error`` (the error's text,
        or None), the campaign's metrics (None unless ok) and ``run_time_s``
        (wall-clock [s]).
    """
    start = time.perf_counter()
    row: dict[str, Any] = {"run_id": run.run_id, "index": run.index, "seed_index": run.seed_index}
    row.update({f"grid.{key}": level for key, level in run.grid})
    status, error, values = "ok", None, dict.fromkeys(campaign.metrics)
    try:
        draws = draw_random(campaign, run)
        row.update({f"random.{name}": draws[name] for name, _ in campaign.random})
        row["noise_seed"] = draws["noise_seed"]
        scenario, world = build_run(campaign, run, draws)

        def watchdog(done: int, total: int) -> None:
            # Cooperative: a step takes ~0.1 ms, so checking after each one is prompt enough
            # and needs no thread or process to kill.
            if campaign.timeout is not None and time.perf_counter() - start > campaign.timeout:
                raise RunTimeout(f"timeout: over {campaign.timeout:g} s at step {done}/{total}")

        result = simulate(scenario, campaign.controller, steps=campaign.steps,
                          disturbances=world, progress=watchdog)
        values = _metrics(campaign, scenario, result)
    except RunTimeout as err:
        status, error = "timeout", str(err)
    except Exception as err:  # noqa: BLE001 - a failed run is a row, never the campaign's end
        status, error = "error", f"{type(err).__name__}: {err}"
    row.update(status=status, error=error, **values, run_time_s=time.perf_counter() - start)
    return row
