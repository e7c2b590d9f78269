"""The paper's measures, as pure functions of a :class:`~rti_mpc.simulate.SimResult`.

Normalised means value / its bound, so the feasible range is [-1, 1].
"""

from __future__ import annotations

import math

import numpy as np

from .model import wrap_angle
from .simulate import SimResult

__all__ = [
    "normalised_inputs",
    "normalised_jumps",
    "inputs_at_points_c_d",
    "max_jumps",
    "tracking_error",
    "min_clearance",
    "first_seen",
    "step_time_percentiles",
    "summary",
]

BEGINNING_WINDOW_S = 1.0
"""Samples with t below this count as "the beginning" (the paper's Tables 2 and 4)."""
OBSTACLE_WINDOW_M = 1.0
"""Samples with clearance below this [m] count as "near" an obstacle."""
TURNING_WINDOW_S = 0.5
"""Samples within this [s] of an interior waypoint's time count as its turning point."""


def normalised_inputs(result: SimResult) -> np.ndarray:
    """Inputs divided by their bounds, shape (n, 3)."""
    return result.inputs / result.limits


def normalised_jumps(result: SimResult) -> np.ndarray:
    """Change of each input over one sample divided by its bound, shape (n, 3).

    Row k is ``(nu_k - nu_{k-1}) / bound`` with the vehicle at rest before the
    first sample (``nu_{-1} = 0``).
    """
    previous = np.vstack([np.zeros((1, 3)), result.inputs[:-1]])
    return (result.inputs - previous) / result.limits


def inputs_at_points_c_d(result: SimResult) -> dict[str, np.ndarray]:
    """Normalised [u, v, r] at the paper's points C (t = 0.05 s) and D (t = 0.1 s)."""
    nu = normalised_inputs(result)
    index = {name: int(round(t / result.dt)) for name, t in (("C", 0.05), ("D", 0.1))}
    return {name: nu[i] for name, i in index.items() if i < result.steps}


def _signed_max(values: np.ndarray) -> np.ndarray:
    """Per column, the entry of largest magnitude, with its sign; NaN if no rows."""
    if values.shape[0] == 0:
        return np.full(values.shape[1], math.nan)
    rows = np.abs(values).argmax(axis=0)
    return values[rows, np.arange(values.shape[1])]


def max_jumps(result: SimResult, from_rest: bool = True) -> dict[str, np.ndarray]:
    """Signed maximum normalised jumps [du, dv, dr] by phase of the run.

    Keys: ``"beginning"`` (t < 1 s), ``"obstacle i"`` (clearance to obstacle i
    below 1 m, after the beginning), ``"turning point j"`` (within 0.5 s of interior
    waypoint j), and ``"overall"``. With ``from_rest=False`` the first sample's
    jump from rest is left out, which is how the paper's tables count (its
    "beginning" jumps are the change from its point C to D).
    """
    jumps = normalised_jumps(result)
    t = result.time[: result.steps]
    if not from_rest:
        jumps, t = jumps[1:], t[1:]
    out = {"beginning": _signed_max(jumps[t < BEGINNING_WINDOW_S])}
    later = t >= BEGINNING_WINDOW_S
    for i in range(result.clearance.shape[1]):
        near = later & (result.clearance[result.steps - t.size : result.steps, i] < OBSTACLE_WINDOW_M)
        out[f"obstacle {i}"] = _signed_max(jumps[near])
    for j, t_turn in enumerate(result.turning_times):
        out[f"turning point {j}"] = _signed_max(jumps[np.abs(t - t_turn) <= TURNING_WINDOW_S])
    out["overall"] = _signed_max(jumps)
    return out


def tracking_error(result: SimResult, since: float = 0.0) -> dict[str, float]:
    """Position and heading errors to the global reference from time ``since`` [s].

    Returns RMS and final position error [m], RMS heading error [rad], and the
    RMS distance from each new state to the plan's next point (how closely the
    vehicle followed the re-planned trajectory) [m].
    """
    mask = result.time >= since
    position = np.hypot(*(result.states[:, :2] - result.references[:, :2]).T)
    heading = np.abs(wrap_angle(result.states[:, 2] - result.references[:, 2]))
    followed = np.hypot(*(result.states[1:, :2] - result.plans[:, 1, :2]).T)
    return {
        "rms_position": float(np.sqrt(np.mean(position[mask] ** 2))),
        "final_position": float(position[-1]),
        "max_position": float(position[mask].max()),
        "rms_heading": float(np.sqrt(np.mean(np.asarray(heading)[mask] ** 2))),
        "rms_plan_following": float(np.sqrt(np.mean(followed[mask[1:]] ** 2))),
    }


def min_clearance(result: SimResult) -> np.ndarray:
    """Smallest clearance [m] of the run to each inflated obstacle, shape (n_obs,)."""
    if result.clearance.shape[1] == 0:
        return np.zeros(0)
    return result.clearance.min(axis=0)


def first_seen(result: SimResult) -> list[dict[str, float]]:
    """Per obstacle: when the controller was first given it and the clearance after.

    Returns
    -------
    list of dict
        ``{"first_seen_s": t, "clearance_after_m": d}`` per obstacle: the time [s]
        it was first given to the controller (NaN if never) and the smallest clearance
        [m] from that sample on (NaN if never seen).
    """
    out = []
    seen = getattr(result, "obstacle_first_seen", np.zeros(0))
    for i in range(result.clearance.shape[1]):
        t = float(seen[i]) if i < seen.size else 0.0
        if math.isnan(t):
            out.append({"first_seen_s": math.nan, "clearance_after_m": math.nan})
            continue
        after = result.clearance[result.time >= t - 1e-12, i]
        out.append({"first_seen_s": t, "clearance_after_m": float(after.min())})
    return out


def step_time_percentiles(result: SimResult, skip: int = 1) -> dict[str, float]:
    """Median, p90, p99 and max step time [us], skipping the first ``skip`` (JIT) steps."""
    micro = result.step_time[skip:] * 1e6
    if micro.size == 0:
        micro = result.step_time * 1e6
    return {
        "median_us": float(np.median(micro)),
        "p90_us": float(np.percentile(micro, 90)),
        "p99_us": float(np.percentile(micro, 99)),
        "max_us": float(micro.max()),
    }


def summary(result: SimResult) -> dict[str, float]:
    """The headline numbers of one run, flat, for tables."""
    errors = tracking_error(result)
    clearance = min_clearance(result)
    times = step_time_percentiles(result)
    return {
        "rms_error_m": errors["rms_position"],
        "final_error_m": errors["final_position"],
        "min_clearance_m": float(clearance.min()) if clearance.size else math.inf,
        "max_abs_normalised_input": float(np.abs(normalised_inputs(result)).max()),
        "max_abs_normalised_jump": float(np.abs(normalised_jumps(result)).max()),
        "step_median_us": times["median_us"],
        "step_p99_us": times["p99_us"],
        "fallbacks": int(result.fallback.sum()),
    }
