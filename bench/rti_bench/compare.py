"""rti_mpc against peer controllers on the same problem, in one process.

Runs rti_mpc's Controller, the same Controller with both layers converged
(10 Gauss-Newton iterations, tight OSQP tolerances: a quality reference) and
every available peer of ``bench/peers.py`` (SLSQP, IPOPT, CasADi SQP with qrqp,
cvxpy + OSQP) through the same closed loop on the built-in scenarios. Each
``step`` is timed with ``time.perf_counter_ns``; the first 10 steps are warm-up
and not timed. Prints markdown tables and writes JSON and markdown.

Columns: median and p99 controller-step time [us]; speed-up of rti_mpc (the
row's median over rti_mpc's median, both measured in this run); RMS position
error to the global reference over every state [m]; smallest clearance of any
state to any inflated obstacle [m]; largest normalised input jump
``|nu_{n+1} - nu_n| / bound`` (from rest before the first sample; in brackets
the largest from t = 1 s on, after the start); failed solves
(for rti_mpc: fallbacks) summed over both layers; and the largest distance [m]
of the row's trajectory from the converged rti_mpc run.

Run: ``python bench/compare.py [--steps N] [--json PATH] [--scenario circle|polyline|both]``.
"""

from __future__ import annotations

import argparse
import gc
import importlib.metadata
import json
import math
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

import rti_mpc
from rti_mpc.model import euler_step

from . import peers

US = 1e-3  # ns -> us
WARMUP_STEPS = 10
SETTLE_S = 1.0  # the jump column also reports jumps from this time on (after the start)
RESULTS = Path("bench") / "results"
RTI = "rti_mpc"
RTI_CONVERGED = "rti_mpc converged"
RTI_DAQP = "rti_mpc, DAQP backend"
RTI_QPSOLVERS = "rti_mpc, qpsolvers:clarabel backend"
# exactly 10 SQP iterations: no stalled plan's 11th (stall_iterations)
CONVERGED_SOLVER = rti_mpc.SolverSettings(sqp_iterations=10, eps_abs=1e-6, eps_rel=1e-6,
                                          max_iter=20000, stall_iterations=0)


# --------------------------------------------------------------------------- runs


def converged(scenario: rti_mpc.Scenario) -> rti_mpc.Scenario:
    """The scenario with both layers iterated to convergence every sample."""
    return replace(
        scenario,
        replanner=replace(scenario.replanner, solver=CONVERGED_SOLVER),
        tracker=replace(scenario.tracker, solver=CONVERGED_SOLVER),
    )


def _rti_failures(controller: rti_mpc.Controller) -> int:
    return (controller.replanner.info.fallback_count + controller.tracker.info.fallback_count)


def closed_loop(make: Callable[[], object], scenario: rti_mpc.Scenario, steps: int) -> dict:
    """Build a controller, run the closed loop on the Euler plant, time every step."""
    gc.collect()
    t_build = time.perf_counter()
    controller = make()
    setup_s = time.perf_counter() - t_build
    dt = scenario.dt
    eta = np.asarray(scenario.initial_state, dtype=float).copy()
    states = np.zeros((steps + 1, 3))
    inputs = np.zeros((steps, 3))
    step_ns = np.zeros(steps, dtype=np.int64)
    states[0] = eta
    t_run = time.perf_counter()
    for n in range(steps):
        t0 = time.perf_counter_ns()
        nu = controller.step(eta, n * dt)
        step_ns[n] = time.perf_counter_ns() - t0
        inputs[n] = nu
        eta = euler_step(eta, inputs[n], dt)
        states[n + 1] = eta
    wall_s = time.perf_counter() - t_run
    if isinstance(controller, rti_mpc.Controller):
        failures = _rti_failures(controller)
        statuses: dict = {}
    else:
        failures = controller.failures
        statuses = {layer: {"statuses": dict(getattr(controller, layer).failure_log),
                            "steps": list(getattr(controller, layer).failure_steps)}
                    for layer in ("replanner", "tracker")}
    return {
        "timing": timing(step_ns[WARMUP_STEPS:] if steps > WARMUP_STEPS else step_ns),
        "quality": quality(scenario, states, inputs),
        "failures": int(failures),
        "failure_statuses": statuses,
        "setup_s": setup_s,
        "wall_s": wall_s,
        "states": states,
    }


def timing(step_ns: np.ndarray) -> dict:
    """Median, p90, p99 and max [us] of per-step times given in ns."""
    us = np.asarray(step_ns, dtype=float) * US
    return {
        "median_us": float(np.median(us)),
        "p90_us": float(np.percentile(us, 90)),
        "p99_us": float(np.percentile(us, 99)),
        "max_us": float(us.max()),
        "mean_us": float(us.mean()),
        "timed_steps": int(us.size),
    }


def quality(scenario: rti_mpc.Scenario, states: np.ndarray, inputs: np.ndarray) -> dict:
    """Closed-loop measures of one run (see the module docstring)."""
    times = np.arange(states.shape[0]) * scenario.dt
    ref = np.asarray(scenario.reference.evaluate(times))
    error = np.hypot(*(states[:, :2] - ref[:, :2]).T)
    packed = rti_mpc.pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    if packed.count:
        clear = np.array([packed.nearest(s[:2])[1] for s in states[1:]])
        min_clear = clear.min(axis=0)
    else:
        min_clear = np.zeros(0)
    bound = scenario.limits.upper
    jumps = np.diff(np.vstack([np.zeros((1, 3)), inputs]), axis=0) / bound
    later = np.abs(jumps[times[:-1] >= SETTLE_S])
    return {
        "rms_error_m": float(np.sqrt(np.mean(error ** 2))),
        "final_error_m": float(error[-1]),
        "min_clearance_m": float(min_clear.min()) if min_clear.size else math.inf,
        "min_clearance_by_obstacle_m": [float(c) for c in min_clear],
        "max_normalised_jump": float(np.abs(jumps).max()),
        "max_normalised_jump_uvr": [float(v) for v in np.abs(jumps).max(axis=0)],
        "max_normalised_jump_after_settle": float(later.max()) if later.size else math.nan,
        "max_normalised_input": float(np.abs(inputs / bound).max()),
        "finite": bool(np.all(np.isfinite(inputs)) and np.all(np.isfinite(states))),
    }


def run_scenario(name: str, steps: int | None, selected: set[str] | None) -> dict:
    """Run rti_mpc and every selected, installed peer on one built-in scenario."""
    scenario = rti_mpc.load_scenario(name)
    n_steps = scenario.steps if steps is None else int(steps)
    # warm the numba cache of this process (the JIT is step_time.py's business)
    closed_loop(lambda: rti_mpc.Controller.from_scenario(scenario), scenario, 30)
    rows: dict[str, dict] = {}
    skipped: dict[str, str] = {}
    print(f"\n[{name}] {n_steps} steps", file=sys.stderr, flush=True)
    runs: list[tuple[str, str, Callable[[], object]]] = [
        (RTI, RTI, lambda: rti_mpc.Controller.from_scenario(scenario)),
        (RTI_CONVERGED, RTI_CONVERGED,
         lambda: rti_mpc.Controller.from_scenario(converged(scenario))),
        (RTI_DAQP, RTI_DAQP, lambda: rti_mpc.Controller.from_scenario(scenario.with_solver(backend="daqp"))),
        (RTI_QPSOLVERS, RTI_QPSOLVERS,
         lambda: rti_mpc.Controller.from_scenario(scenario.with_solver(backend="qpsolvers:clarabel"))),
    ]
    for spec, reason in peers.available_peers():
        if selected is not None and spec.key not in selected:
            continue
        if reason is not None:
            skipped[spec.label] = reason
            continue
        runs.append((spec.key, spec.label, lambda cls=spec.cls: cls(scenario)))
    for key, label, make in runs:
        print(f"  {label} ...", file=sys.stderr, end="", flush=True)
        try:
            result = closed_loop(make, scenario, n_steps)
        except Exception as err:  # a peer that cannot even run is reported, not fatal
            skipped[label] = f"crashed: {type(err).__name__}: {err}"
            print(" crashed", file=sys.stderr, flush=True)
            continue
        result["key"], result["label"] = key, label
        rows[label] = result
        print(f" {result['timing']['median_us']:.0f} us median, {result['wall_s']:.1f} s",
              file=sys.stderr, flush=True)
    # rti_mpc once more after the peers: how much the machine drifted during the run
    repeat = closed_loop(lambda: rti_mpc.Controller.from_scenario(scenario), scenario, n_steps)
    base = rows[RTI]["timing"]["median_us"]
    reference_states = rows[RTI_CONVERGED]["states"] if RTI_CONVERGED in rows else None
    for row in rows.values():
        row["speedup_of_rti_mpc"] = row["timing"]["median_us"] / base
        if reference_states is not None:
            row["quality"]["max_deviation_from_converged_m"] = float(
                np.hypot(*(row["states"][:, :2] - reference_states[:, :2]).T).max())
    for row in rows.values():
        row.pop("states")
    return {
        "scenario": name,
        "steps": n_steps,
        "rows": rows,
        "skipped": skipped,
        "rti_mpc_repeat_median_us": repeat["timing"]["median_us"],
        "rti_mpc_repeat_p99_us": repeat["timing"]["p99_us"],
    }


# ------------------------------------------------------------------------ output


def machine() -> dict:
    """Platform, cores and package versions of this run."""
    versions = {}
    for package in ("numpy", "scipy", "osqp", "numba", "casadi", "cvxpy"):
        try:
            versions[package] = importlib.metadata.version(package)
        except importlib.metadata.PackageNotFoundError:
            versions[package] = None
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return {
        "node": platform.node(),
        "platform": platform.platform(),
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "rti_mpc": rti_mpc.__version__,
        "versions": versions,
    }


def machine_line(m: dict) -> str:
    """One line describing the machine for the report."""
    v = m["versions"]
    libs = ", ".join(f"{k} {v[k]}" for k in v if v[k] is not None)
    return (f"{m['platform']}, {m['cpu']}, {m['cores']} cores; Python {m['python']}, "
            f"rti_mpc {m['rti_mpc']}; {libs}")


def _fmt_speedup(x: float) -> str:
    return f"{x:.2f}x" if x < 10 else f"{x:.0f}x"


def markdown(results: dict) -> str:
    """The comparison tables as markdown."""
    lines = [f"Machine: {machine_line(results['machine'])}", "",
             f"Controller.step timed with perf_counter_ns after {WARMUP_STEPS} warm-up steps; "
             "speed-up = row median / rti_mpc median, same process.", ""]
    for sc in results["scenarios"]:
        lines.append(f"### {sc['scenario']} ({sc['steps']} steps)")
        lines.append("")
        lines.append("| controller | median us | p99 us | speed-up of rti_mpc | RMS error [m] | "
                     f"min clearance [m] | max norm. jump (t >= {SETTLE_S:g} s) | failures | "
                     "max dev. from converged [m] |")
        lines.append("|---|---|---|---|---|---|---|---|---|")
        for label, row in sc["rows"].items():
            t, q = row["timing"], row["quality"]
            dev = q.get("max_deviation_from_converged_m", math.nan)
            lines.append(
                f"| {label} | {t['median_us']:.0f} | {t['p99_us']:.0f} | "
                f"{_fmt_speedup(row['speedup_of_rti_mpc'])} | {q['rms_error_m']:.4f} | "
                f"{q['min_clearance_m']:.4f} | {q['max_normalised_jump']:.3f} "
                f"({q['max_normalised_jump_after_settle']:.3f}) | "
                f"{row['failures']} | {dev:.3f} |")
        lines.append("")
        lines.append(f"rti_mpc repeated after the peers: median "
                     f"{sc['rti_mpc_repeat_median_us']:.0f} us, p99 "
                     f"{sc['rti_mpc_repeat_p99_us']:.0f} us (drift check).")
        for label, reason in sc["skipped"].items():
            lines.append(f"- skipped {label}: {reason}")
        for label, row in sc["rows"].items():
            for layer, log in row.get("failure_statuses", {}).items():
                if log["statuses"]:
                    text = "; ".join(f"{status} x{count}" for status, count in
                                     log["statuses"].items())
                    steps = ", ".join(str(n) for n in log["steps"][:12])
                    more = ", ..." if len(log["steps"]) > 12 else ""
                    lines.append(f"- {label}, {layer} failures: {text} (steps {steps}{more})")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the comparison; write JSON and markdown; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=None,
                        help="closed-loop steps per scenario (default: the scenario's)")
    parser.add_argument("--scenario", choices=("circle", "polyline", "both"), default="both")
    parser.add_argument("--json", type=Path, default=RESULTS / "compare.json")
    parser.add_argument("--markdown", type=Path, default=RESULTS / "compare.md")
    parser.add_argument("--peers", default=None,
                        help="comma-separated peer keys to run (default: all): "
                             + ", ".join(spec.key for spec in peers.PEERS))
    args = parser.parse_args(argv)
    if args.steps is not None and args.steps <= WARMUP_STEPS:
        parser.error(f"--steps: expected more than {WARMUP_STEPS} (the warm-up steps)")
    selected = None if args.peers is None else {k.strip() for k in args.peers.split(",") if k}
    names = ("circle", "polyline") if args.scenario == "both" else (args.scenario,)
    results = {
        "machine": machine(),
        "warmup_steps": WARMUP_STEPS,
        "converged_solver": {k: getattr(CONVERGED_SOLVER, k)
                             for k in ("sqp_iterations", "eps_abs", "eps_rel", "max_iter")},
        "peer_options": {"ipopt": peers.IPOPT_OPTIONS, "sqp_qrqp": peers.SQP_OPTIONS,
                         "slsqp": {"ftol": peers.SlsqpPeer.ftol,
                                   "maxiter": peers.SlsqpPeer.maxiter}},
        "scenarios": [run_scenario(name, args.steps, selected) for name in names],
    }
    text = markdown(results)
    for path in (args.json, args.markdown):
        path.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(results, indent=2, default=str))
    args.markdown.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
