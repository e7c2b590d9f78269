"""The runs of a campaign: ids, random draws, the scenario of a run, one run as a row.

Every function here is pure in the campaign and the :class:`Run` (step times
aside), so a run gives the same row on any worker and ``--only`` can replay it.
"""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import metrics
from ..errors import RtiMpcError, ScenarioError
from ..scenario import Scenario, scenario_from_dict
from ..simulate import Disturbances, SimResult, simulate
from .campaign import RANDOM_FACTORS, Campaign, _parse_key, _set_key

__all__ = ["Run", "RunTimeout", "build_run", "draw_random", "execute", "expand", "make_run_id"]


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


class RunTimeout(RtiMpcError, TimeoutError):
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
