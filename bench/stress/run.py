"""Issue 10's stress set: the real-time loop beside a converged loop, scene by scene.

For each scene TOML in this folder, each backend and each plant (the controller's own
Euler step; RK4 with a 0.2 m/s current) it runs

- ``rt``: the real-time controller as the file configures it,
- ``conv``: the same scenario solved to convergence every sample (30 SQP iterations, also at
  the first sample, tolerances 1e-7, OSQP's cap 100000), on the same plant,
- ``scaled``: the real-time controller on the same problem in other units (lengths and
  times x25), compared with ``rt`` after dividing its positions by 25,

and checks issue 10's criteria: no collision where the converged loop has none, fallbacks
below 0.5 % of steps in each layer, yaw-rate sign flips in the second half at most 1.2x the
converged loop's, RMS position error at most 1.5x the converged loop's, and the scaled copy
within 1 % of the scene's size of the original. It only measures: nothing here tunes the
controller.

    python bench/stress/run.py [--scene NAME ...] [--backend osqp|daqp ...] [--plant euler|rk4 ...]
                               [--quick] [--out bench/results]

Writes ``stress.md`` (the table) and ``stress.json`` (every number) into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import platform
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Iterable

import numpy as np

import rti_mpc
from rti_mpc.geometry import (
    CircleObstacle,
    CircleReference,
    PointObstacle,
    SegmentObstacle,
    WaypointReference,
)
from rti_mpc.metrics import normalised_jumps, tracking_error
from rti_mpc.rti import SolverStatus
from rti_mpc.simulate import Disturbances, SimResult, simulate

HERE = Path(__file__).resolve().parent
RESULTS = HERE.parent / "results"

BACKENDS = ("osqp", "daqp")
PLANTS = {
    "euler": Disturbances(),
    # the model mismatch: RK4 sub-steps and a steady current the model does not know
    "rk4": Disturbances(plant="rk4", current=(0.2, 0.0)),
}
SCALE = 25.0
"""Lengths and times of the scaled copy are multiplied by this (a 0.3 m hull becomes 7.5 m)."""

# issue 10's thresholds, named so the table and the tests read the same numbers
FALLBACK_LIMIT = 0.005     # fraction of steps, per layer
FLIP_RATIO = 1.2           # yaw-rate sign flips against the converged loop
RMS_RATIO = 1.5            # RMS position error against the converged loop
SCALED_TOLERANCE = 0.01    # largest position difference / scene size
FLIP_DEADBAND = 0.05       # rad/s: smaller yaw rates are "straight", not a side

# plain SQP: a preparation QP (advanced_step) would only be a 31st iteration at a guess, and
# so would a stalled plan's QP (whose count's parity picks between the cycling plans of a
# reference faster than the bounds: docs/performance-notes.md)
CONVERGED = dict(sqp_iterations=30, first_step_iterations=30, eps_abs=1e-7, eps_rel=1e-7,
                 max_iter=100000, advanced_step=False, stall_iterations=0)
QUICK_FRACTION = 0.3       # --quick runs this share of each scene's steps (at least 60)
CRITERIA = ("collisions", "fallbacks", "yaw_flips", "rms", "scaled")


# --------------------------------------------------------------------------- scenarios


def scene_files(folder: Path = HERE) -> dict[str, Path]:
    """Scene name (the file's stem) to path, sorted."""
    return {p.stem: p for p in sorted(folder.glob("*.toml"))}


def with_solver(scenario: rti_mpc.Scenario, **changes: Any) -> rti_mpc.Scenario:
    """``scenario`` with the same solver changes in both layers."""
    return scenario.with_solver(**changes)


def converged(scenario: rti_mpc.Scenario) -> rti_mpc.Scenario:
    """The reference loop: every sample iterated to convergence (same backend, same plant)."""
    return with_solver(scenario, **CONVERGED)


def _scale_limits(limits: rti_mpc.Limits, k: float) -> rti_mpc.Limits:
    # speeds are length/time: unchanged; a yaw rate is 1/time; rates of change one more 1/time
    def opt(value: float | None, factor: float) -> float | None:
        return None if value is None else value * factor
    return rti_mpc.Limits(u=limits.u, v=limits.v, r=limits.r / k, du=opt(limits.du, 1 / k),
                          dv=opt(limits.dv, 1 / k), dr=opt(limits.dr, 1 / k**2))


def _scale_obstacle(obstacle: Any, k: float) -> Any:
    if isinstance(obstacle, PointObstacle):
        return PointObstacle(tuple(k * c for c in obstacle.position))
    if isinstance(obstacle, SegmentObstacle):
        return SegmentObstacle(tuple(k * c for c in obstacle.start), tuple(k * c for c in obstacle.end))
    if isinstance(obstacle, CircleObstacle):
        return CircleObstacle(tuple(k * c for c in obstacle.center), k * obstacle.radius)
    raise TypeError(f"cannot scale a {type(obstacle).__name__}")


def _scale_goal(goal: tuple[float, float, float] | None, k: float) -> Any:
    return None if goal is None else (k * goal[0], k * goal[1], goal[2])


def _scale_solver(solver: rti_mpc.SolverSettings, k: float) -> rti_mpc.SolverSettings:
    # The clearance slacks are lengths: a quadratic weight on them goes with 1/length^2, a
    # linear one with 1/length. input_regularization is one scalar over inputs of mixed
    # units (m/s and rad/s), so no single factor keeps it the same problem: refuse rather
    # than compare two different problems.
    if solver.input_regularization != 0.0:
        raise ValueError("input_regularization != 0 has no unit-consistent scaling")
    return dataclasses.replace(solver, slack_weight=solver.slack_weight / k**2,
                               slack_weight_linear=solver.slack_weight_linear / k)


def _scale_weights(w: tuple[float, float, float], factors: tuple[float, float, float]) -> tuple:
    return tuple(a * f for a, f in zip(w, factors))


def scaled(scenario: rti_mpc.Scenario, k: float = SCALE) -> rti_mpc.Scenario:
    """The same optimal control problem with lengths and times multiplied by ``k``.

    Positions, radii, margins and ranges x k; dt and reference times x k; speeds
    unchanged; yaw rates / k. Every weight is scaled so each cost term keeps its value:
    a weight on a position error / k^2, on a heading unchanged, on a yaw rate (and its
    increment, and its Levenberg-Marquardt damping) x k^2; the potential
    S_obs (u^2 + v^2) g(d)^2 has g ~ 1/length, so S_obs x k^2
    and zeta (a length^2) x k^2. The exact problem is then the same one in other units; any
    difference in the closed loop is the solver's (or the library's) unit dependence.
    """
    ref = scenario.reference
    if isinstance(ref, CircleReference):
        reference: Any = CircleReference(radius=k * ref.radius, omega=ref.omega / k,
                                         center=(k * ref.center[0], k * ref.center[1]),
                                         psi0=ref.psi0, goal=_scale_goal(ref.goal, k))
    elif isinstance(ref, WaypointReference):
        reference = WaypointReference(points=tuple((k * x, k * y) for x, y in ref.points),
                                      times=tuple(k * t for t in ref.times),
                                      goal=_scale_goal(ref.goal, k))
    else:
        raise TypeError(f"cannot scale a {type(ref).__name__}")
    limits = _scale_limits(scenario.limits, k)
    pose = (1 / k**2, 1 / k**2, 1.0)
    inputs = (1.0, 1.0, k**2)
    rp, tk = scenario.replanner, scenario.tracker
    replanner = dataclasses.replace(
        rp, dt=k * rp.dt, limits=limits, Q=_scale_weights(rp.Q, pose),
        R=_scale_weights(rp.R, inputs), R_delta=_scale_weights(rp.R_delta, inputs),
        damping=_scale_weights(rp.damping, inputs),
        S_obs=rp.S_obs * k**2, zeta=rp.zeta * k**2, obstacle_range=rp.obstacle_range * k,
        clearance_margin=rp.clearance_margin * k, solver=_scale_solver(rp.solver, k))
    tracker = dataclasses.replace(
        tk, dt=k * tk.dt, limits=limits, Q=_scale_weights(tk.Q, pose),
        Q_terminal=_scale_weights(tk.Q_terminal, pose), R=_scale_weights(tk.R, inputs),
        R_delta=_scale_weights(tk.R_delta, inputs), damping=_scale_weights(tk.damping, inputs),
        solver=_scale_solver(tk.solver, k))
    x0 = scenario.initial_state
    return dataclasses.replace(
        scenario, name=f"{scenario.name}_x{k:g}", dt=k * scenario.dt, reference=reference,
        initial_state=(k * x0[0], k * x0[1], x0[2]), vehicle_radius=k * scenario.vehicle_radius,
        limits=limits, obstacles=tuple(_scale_obstacle(o, k) for o in scenario.obstacles),
        replanner=replanner, tracker=tracker)


def scene_size(scenario: rti_mpc.Scenario, steps: int) -> float:
    """Diagonal [m] of the box holding the run's reference, start and obstacles."""
    times = scenario.dt * np.arange(steps + 1)
    points = [scenario.reference.evaluate(times)[:, :2], np.array([scenario.initial_state[:2]])]
    for o in scenario.obstacles:
        if isinstance(o, PointObstacle):
            points.append(np.array([o.position]))
        elif isinstance(o, SegmentObstacle):
            points.append(np.array([o.start, o.end]))
        else:
            c = np.array(o.center)
            points.append(np.array([c - o.radius, c + o.radius]))
    allp = np.vstack(points)
    return float(np.hypot(*(allp.max(axis=0) - allp.min(axis=0))))


# --------------------------------------------------------------------------- measures


def yaw_flips(result: SimResult, deadband: float = FLIP_DEADBAND) -> int:
    """Sign changes of the yaw rate in the run's second half, ignoring |r| <= deadband.

    Yaw rates inside the deadband say "straight ahead" and are skipped, so a slow sweep
    through zero counts once and noise about zero not at all; period-2 chatter at the
    bound counts every step.
    """
    r = result.inputs[result.steps // 2:, 2]
    signs = np.sign(r[np.abs(r) > deadband])
    return int(np.count_nonzero(signs[1:] != signs[:-1]))


def longest_run(flags: np.ndarray) -> int:
    """Length of the longest run of True in ``flags``."""
    best = current = 0
    for f in flags:
        current = current + 1 if f else 0
        best = max(best, current)
    return best


STALL_SPEED = 0.1          # m/s: the vehicle "stands" below this...
MOVING_REFERENCE = 0.5     # m/s: ...while the reference moves faster than this


def measure(result: SimResult) -> dict[str, Any]:
    """The numbers one run contributes to the criteria."""
    after = result.clearance[1:]  # the start is the scene's, not the controller's
    nearest = after.min(axis=1) if after.shape[1] else np.full(result.steps, math.inf)
    solved = int(SolverStatus.SOLVED)
    step_us = result.step_time[1:] * 1e6  # the first step carries the JIT and the cold start
    return {
        "steps": result.steps,
        "min_clearance_m": float(nearest.min()),
        "collision_steps": int(np.count_nonzero(nearest < 0)),
        "replanner_fallback_pct": 100.0 * float(np.mean(result.replanner_status != solved)),
        "tracker_fallback_pct": 100.0 * float(np.mean(result.tracker_status != solved)),
        # solved, but by the rescue backend (the layer's own failed or missed its bounds)
        "replanner_rescued_pct": 100.0 * float(np.mean(result.rescued[:, 0])),
        "tracker_rescued_pct": 100.0 * float(np.mean(result.rescued[:, 1])),
        "fallback_steps": int(result.fallback.sum()),
        # a long streak is the lock-in of issue 10 item 1: the fallback replayed into the same failure
        "replanner_longest_fallback_streak": longest_run(result.replanner_status != solved),
        "tracker_longest_fallback_streak": longest_run(result.tracker_status != solved),
        "stalled_s": stalled_seconds(result),
        # issue 10 item 5's one-step kicks: a jump of more than half an input's bound in one
        # sample, after the start from rest (t >= 1 s)
        "kicks": kicks(result),
        "yaw_flips": yaw_flips(result),
        "rms_m": tracking_error(result)["rms_position"],
        "final_error_m": tracking_error(result)["final_position"],
        "step_median_us": float(np.median(step_us)) if step_us.size else math.nan,
        "step_p99_us": float(np.percentile(step_us, 99)) if step_us.size else math.nan,
        "replanner_iterations_max": int(result.iterations[:, 0].max()),
    }


KICK = 0.5                 # normalised one-sample jump counted as a kick
KICK_AFTER_S = 1.0


def kicks(result: SimResult) -> int:
    """Samples after KICK_AFTER_S whose input jumps by more than KICK of a bound."""
    jumps = np.abs(normalised_jumps(result))[result.time[:result.steps] >= KICK_AFTER_S]
    return int(np.count_nonzero(jumps.max(axis=1) > KICK)) if jumps.size else 0


def stalled_seconds(result: SimResult) -> float:
    """Longest time [s] the vehicle stood (speed < STALL_SPEED) while the reference moved on."""
    speed = np.hypot(*(np.diff(result.states[:, :2], axis=0) / result.dt).T)
    ref_speed = np.hypot(*(np.diff(result.references[:, :2], axis=0) / result.dt).T)
    return result.dt * longest_run((speed < STALL_SPEED) & (ref_speed > MOVING_REFERENCE))


def run_one(scenario: rti_mpc.Scenario, plant: str, steps: int) -> SimResult:
    """One closed loop, its fallback warnings silenced (the table counts them)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        return simulate(scenario, steps=steps, disturbances=PLANTS[plant])


def judge(rt: dict[str, Any], conv: dict[str, Any], scaled_dev: float) -> dict[str, dict]:
    """Issue 10's criteria for one (scene, backend, plant): value, limit and verdict each."""
    out = {}
    if conv["collision_steps"] > 0:
        # the problem itself cannot be solved without contact: nothing to hold rt to
        out["collisions"] = dict(value=rt["collision_steps"], limit="n/a (conv collides)",
                                 ok=None)
    else:
        out["collisions"] = dict(value=rt["collision_steps"], limit=0,
                                 ok=rt["collision_steps"] == 0)
    worst = max(rt["replanner_fallback_pct"], rt["tracker_fallback_pct"])
    out["fallbacks"] = dict(value=worst, limit=100 * FALLBACK_LIMIT,
                            ok=worst < 100 * FALLBACK_LIMIT)
    limit = FLIP_RATIO * conv["yaw_flips"]
    out["yaw_flips"] = dict(value=rt["yaw_flips"], limit=limit, ok=rt["yaw_flips"] <= limit)
    limit = RMS_RATIO * conv["rms_m"]
    out["rms"] = dict(value=rt["rms_m"], limit=limit, ok=rt["rms_m"] <= limit)
    out["scaled"] = dict(value=scaled_dev, limit=SCALED_TOLERANCE,
                         ok=bool(scaled_dev <= SCALED_TOLERANCE))
    return out


def evaluate(name: str, path: Path, backend: str, plant: str, quick: bool = False,
             steps: int | None = None, advanced_step: bool = False,
             converged_backend: str | None = None,
             solver: dict[str, Any] | None = None) -> dict[str, Any]:
    """Every run and criterion of one (scene, backend, plant).

    ``advanced_step`` gives the real-time (and scaled) loop's re-planner
    ``SolverSettings.advanced_step``; ``solver``, other changes to both layers'
    ``SolverSettings`` of those loops. The converged loop is plain SQP either way, on
    ``converged_backend`` (default: ``backend``).
    """
    base = with_solver(rti_mpc.load_scenario(str(path)), backend=backend)
    if solver:
        base = with_solver(base, **solver)
    if advanced_step:
        base = base.with_solver(("replanner",), advanced_step=True)
    if steps is None:
        steps = max(60, int(QUICK_FRACTION * base.steps)) if quick else base.steps
    row: dict[str, Any] = dict(scene=name, backend=backend, plant=plant, steps=steps,
                               advanced_step=advanced_step,
                               converged_backend=converged_backend or backend)
    t0 = time.perf_counter()
    rt = run_one(base, plant, steps)
    reference = base if converged_backend is None else with_solver(base, backend=converged_backend)
    conv = run_one(converged(reference), plant, steps)
    big = run_one(scaled(base), plant, steps)
    size = scene_size(base, steps)
    deviation = np.hypot(*(big.states[:, :2] / SCALE - rt.states[:, :2]).T)
    row["scene_size_m"] = size
    row["scaled_max_deviation_m"] = float(deviation.max())
    row["rt"], row["conv"], row["scaled_run"] = measure(rt), measure(conv), measure(big)
    for m in (row["conv"], row["scaled_run"]):
        # step times of these runs are not real-time numbers: keep them out of the record
        m.pop("step_median_us"), m.pop("step_p99_us")
    row["criteria"] = judge(row["rt"], row["conv"], float(deviation.max()) / size)
    row["wall_s"] = time.perf_counter() - t0
    return row


# --------------------------------------------------------------------------- report


def _verdict(c: dict) -> str:
    return "n/a" if c["ok"] is None else ("PASS" if c["ok"] else "FAIL")


def table(rows: Iterable[dict[str, Any]]) -> str:
    """The markdown table: one line per (scene, backend, plant), rt value / converged value."""
    head = ("| scene | backend | plant | collisions rt/conv (min clr m) "
            "| fallbacks % rp/tk (rp streak; rescued % rp/tk) "
            "| yaw flips rt/conv | RMS m rt/conv | scaled dev / size (its rp fallbacks) "
            "| step med/p99 us |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        c, rt, cv = r["criteria"], r["rt"], r["conv"]
        lines.append(
            f"| {r['scene']} | {r['backend']} | {r['plant']} "
            f"| {_verdict(c['collisions'])} {rt['collision_steps']}/{cv['collision_steps']} "
            f"({rt['min_clearance_m']:.3f}/{cv['min_clearance_m']:.3f}) "
            f"| {_verdict(c['fallbacks'])} {rt['replanner_fallback_pct']:.1f}/"
            f"{rt['tracker_fallback_pct']:.1f} ({rt['replanner_longest_fallback_streak']}; "
            f"{rt['replanner_rescued_pct']:.1f}/{rt['tracker_rescued_pct']:.1f}) "
            f"| {_verdict(c['yaw_flips'])} {rt['yaw_flips']}/{cv['yaw_flips']} "
            f"| {_verdict(c['rms'])} {rt['rms_m']:.3f}/{cv['rms_m']:.3f} "
            f"| {_verdict(c['scaled'])} {100 * c['scaled']['value']:.2f} % "
            f"(fb {r['scaled_run']['replanner_fallback_pct']:.0f} %) "
            f"| {rt['step_median_us']:.0f}/{rt['step_p99_us']:.0f} |")
    return "\n".join(lines)


def summary_counts(rows: list[dict[str, Any]]) -> str:
    """One line per criterion: how many cells fail, of how many judged."""
    out = []
    for name in CRITERIA:
        judged = [r for r in rows if r["criteria"][name]["ok"] is not None]
        failed = [f"{r['scene']}/{r['backend']}/{r['plant']}" for r in judged
                  if not r["criteria"][name]["ok"]]
        out.append(f"- {name}: {len(failed)} of {len(judged)} fail"
                   + (f" ({', '.join(failed)})" if failed else ""))
    return "\n".join(out)


def provenance() -> str:
    """Which rti_mpc was measured: its folder, and the commit if it is a git checkout.

    The library changes while this set is used to fix it, so a table without the code's
    identity cannot be compared with the next one.
    """
    import subprocess
    folder = Path(rti_mpc.__file__).resolve().parent
    try:
        head = subprocess.run(["git", "-C", str(folder), "rev-parse", "--short", "HEAD"],
                              capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(folder), "status", "--porcelain", "."],
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return f"rti_mpc from {folder} (not a git checkout)"
    return f"rti_mpc from {folder} at {head}" + (" with uncommitted changes" if dirty else "")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scene", action="append", help="scene name (file stem); repeatable")
    parser.add_argument("--backend", action="append", choices=BACKENDS)
    parser.add_argument("--plant", action="append", choices=tuple(PLANTS))
    parser.add_argument("--quick", action="store_true",
                        help=f"run {100 * QUICK_FRACTION:g}%% of each scene's steps (at least 60)")
    parser.add_argument("--out", type=Path, default=RESULTS, help="folder for stress.md/.json")
    parser.add_argument("--label", default="", help="what was measured (e.g. a commit), for the header")
    parser.add_argument("--advanced-step", action="store_true",
                        help="the re-planner with SolverSettings.advanced_step; writes "
                             "stress_advanced.md/.json")
    args = parser.parse_args(argv)
    files = scene_files()
    names = args.scene or list(files)
    unknown = [n for n in names if n not in files]
    if unknown:
        parser.error(f"unknown scene(s) {', '.join(unknown)}; known: {', '.join(files)}")
    rows = []
    for name in names:
        for backend in args.backend or BACKENDS:
            for plant in args.plant or tuple(PLANTS):
                row = evaluate(name, files[name], backend, plant, quick=args.quick,
                               advanced_step=args.advanced_step)
                rows.append(row)
                verdicts = " ".join(f"{k}={_verdict(v)}" for k, v in row["criteria"].items())
                print(f"{name:18s} {backend:5s} {plant:5s} {row['wall_s']:6.1f} s  {verdicts}",
                      file=sys.stderr, flush=True)
    machine = (f"{platform.machine()}, {platform.python_implementation()} "
               f"{platform.python_version()}, rti_mpc {getattr(rti_mpc, '__version__', '?')}; "
               f"{args.label or provenance()}")
    flag = " --advanced-step" if args.advanced_step else ""
    advanced = ("The real-time loop's re-planner solves one QP more in its preparation, at "
                "the predicted state (SolverSettings.advanced_step); the converged loop is "
                "the same plain SQP. " if args.advanced_step else "")
    text = "\n".join([
        "# Stress set (issue 10)", "",
        f"`python bench/stress/run.py{' --quick' if args.quick else ''}{flag}`; {machine}. "
        f"{advanced}"
        "Each cell: verdict, then the real-time loop's value / the converged loop's "
        f"(30 SQP iterations, eps 1e-7). Criteria: no collision where conv has none; "
        f"fallbacks < {100 * FALLBACK_LIMIT} % of steps in each layer (rp = re-planner, "
        f"tk = tracker; in brackets the re-planner's longest streak of failed steps, then "
        f"the share of steps each layer's QP was solved by the rescue backend, which is no "
        f"fallback but costs a second solve); "
        f"yaw flips (2nd half, |r| > {FLIP_DEADBAND}) <= {FLIP_RATIO} x conv; "
        f"RMS <= {RMS_RATIO} x conv; the x{SCALE:g} copy's positions / {SCALE:g} within "
        f"{100 * SCALED_TOLERANCE:g} % of the scene size of the original's. Plants: euler = "
        "the model's own step; rk4 = RK4, 4 sub-steps, 0.2 m/s current along +x. "
        "Reading it: a yaw-flip FAIL on single-digit counts (5/4, 2/1) is a ratio of small "
        "integers, not chatter; period-2 chatter shows as tens of flips against a handful. "
        "The scaled copy scales the clearance slacks' weights too (Python settings, not file "
        "keys), so it is exactly the same problem: under DAQP it retraces the original to "
        "rounding.", "",
        table(rows), "", summary_counts(rows), ""])
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "stress_advanced" if args.advanced_step else "stress"
    (args.out / f"{stem}.md").write_text(text)
    (args.out / f"{stem}.json").write_text(json.dumps(
        dict(machine=machine, quick=args.quick, rows=rows), indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
