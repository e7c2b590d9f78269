"""Campaign files: load and validate the TOML format of ``docs/campaign-format.md``.

Refusals are :class:`~rti_mpc.errors.ScenarioError` naming the file and the
dotted key, read with the scenario loader's own table reader.
"""

from __future__ import annotations

import copy
import json
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy.special import ndtr, ndtri

from ..errors import ScenarioError
from ..scenario import (
    _Table,
    list_builtin_scenarios,
    read_scenario_data,
    scenario_from_dict,
)

__all__ = ["METRICS", "RANDOM_FACTORS", "Campaign", "Distribution", "campaign_from_dict",
           "load_campaign"]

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


def _flatten(table: Mapping[str, Any], prefix: str = "") -> list[tuple[str, Any]]:
    """``[grid]``'s entries as (dotted key, levels), in file order."""
    # TOML reads an unquoted `replanner.horizon = [...]` as a nested table; a quoted
    # "replanner.horizon" stays one key. Levels are arrays, so a table is always nesting.
    items = []
    for key, value in table.items():
        if isinstance(value, Mapping):
            items += _flatten(value, f"{prefix}{key}.")
        else:
            items.append((f"{prefix}{key}", value))
    return items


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
    for key, levels in _flatten(grid_table):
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
