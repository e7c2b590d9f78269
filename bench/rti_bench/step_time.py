"""Per-step compute time of rti_mpc on this machine.

Times the tracker alone (the paper's circle, Np = 9, Nc = 2), the two-layer
Controller on the built-in scenarios (per layer and phase), the re-planner's
growth with the number of obstacles, and the numba JIT time of a cold process
and of a second, cached one. Prints markdown tables and writes JSON.

Run: ``python bench/step_time.py [--steps N] [--json PATH]``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from dataclasses import replace
from pathlib import Path

import numpy as np

import rti_mpc
from rti_mpc.model import euler_step

US = 1e6


def stats(seconds: list[float] | np.ndarray) -> dict[str, float]:
    """Median, p90, p99 and max [us] of per-step times given in s."""
    a = np.asarray(seconds) * US
    return {
        "median_us": float(np.median(a)),
        "p90_us": float(np.percentile(a, 90)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
    }


def bench_tracker(steps: int) -> dict:
    """Time Tracker.step on the paper's circle (Np = 9, Nc = 2) after warm-up."""
    ref = rti_mpc.CircleReference(10.0, 0.5)
    settings = rti_mpc.TrackerSettings(horizon=9, control_horizon=2, dt=0.05,
                                       limits=rti_mpc.Limits(8.0, 8.0, 1.0))
    tracker = rti_mpc.Tracker(settings)
    eta = np.array([0.0, -5.0, math.pi / 4])
    offsets = 0.05 * np.arange(10)
    total, qp = [], []
    for n in range(steps):
        t = n * 0.05
        plan = ref.evaluate(t + offsets)
        t0 = time.perf_counter_ns()
        nu = tracker.step(eta, plan)
        total.append((time.perf_counter_ns() - t0) * 1e-9)
        qp.append(tracker.info.qp_time)
        eta = euler_step(eta, nu, 0.05)
    warm = slice(20, None)
    out = stats(total[warm])
    out["qp_share"] = float(np.sum(qp[warm]) / np.sum(total[warm]))
    return out


def run_controller(scenario, steps: int, measure_memory: bool = False) -> dict:
    """Time Controller.step and each layer over a closed loop of ``scenario``."""
    controller = rti_mpc.Controller.from_scenario(scenario)
    eta = np.array(scenario.initial_state, dtype=float)
    dt = scenario.dt
    rec = {k: [] for k in ("total", "rp_total", "rp_prep", "rp_qp", "tk_total", "tk_prep", "tk_qp")}
    fallbacks = 0
    if measure_memory:
        tracemalloc.start()
    for n in range(steps):
        t0 = time.perf_counter_ns()
        nu = controller.step(eta, n * dt)
        rec["total"].append((time.perf_counter_ns() - t0) * 1e-9)
        info = controller.info
        rec["rp_total"].append(info.replanner.total_time)
        rec["rp_prep"].append(info.replanner.preparation_time)
        rec["rp_qp"].append(info.replanner.qp_time)
        rec["tk_total"].append(info.tracker.total_time)
        rec["tk_prep"].append(info.tracker.preparation_time)
        rec["tk_qp"].append(info.tracker.qp_time)
        fallbacks += info.fallback
        eta = euler_step(eta, nu, dt)
    peak = None
    if measure_memory:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    warm = slice(20, None)
    out = {"controller": stats(rec["total"][warm])}
    for layer in ("rp", "tk"):
        out[layer] = stats(rec[f"{layer}_total"][warm])
        out[layer]["prep_median_us"] = float(np.median(rec[f"{layer}_prep"][warm]) * US)
        out[layer]["qp_median_us"] = float(np.median(rec[f"{layer}_qp"][warm]) * US)
    out["osqp_share"] = float(
        (np.sum(rec["rp_qp"][warm]) + np.sum(rec["tk_qp"][warm])) / np.sum(rec["total"][warm])
    )
    out["fallbacks"] = int(fallbacks)
    if peak is not None:
        out["traced_peak_kib"] = peak / 1024
    return out


def bench_memory(steps: int) -> dict:
    """Python allocations left behind per step (tracemalloc), and the process's peak RSS."""
    import resource

    scenario = rti_mpc.load_scenario("circle")
    controller = rti_mpc.Controller.from_scenario(scenario)
    eta = np.array(scenario.initial_state, dtype=float)
    for n in range(50):
        eta = euler_step(eta, controller.step(eta, n * scenario.dt), scenario.dt)
    tracemalloc.start()
    before = tracemalloc.get_traced_memory()[0]
    for n in range(50, 50 + steps):
        eta = euler_step(eta, controller.step(eta, n * scenario.dt), scenario.dt)
    after, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {"steps": steps, "traced_kib_per_step": (after - before) / 1024 / steps,
            "traced_peak_kib": peak / 1024,
            "max_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def scaled_obstacles(count: int) -> tuple:
    """Point obstacles on a ring 3 m outside the circle path: present, not in the way."""
    angles = np.linspace(0.0, 2 * math.pi, count, endpoint=False)
    return tuple(rti_mpc.PointObstacle((13.0 * math.cos(a), 13.0 * math.sin(a))) for a in angles)


def bench_obstacles(steps: int, counts=(0, 4, 16, 64)) -> dict:
    """Step time against the number of obstacles, with the fitted growth exponent."""
    base = rti_mpc.load_scenario("circle")
    out = {}
    for count in counts:
        scenario = replace(base, obstacles=scaled_obstacles(count))
        result = run_controller(scenario, steps)
        out[count] = {"replanner": result["rp"], "controller": result["controller"]}
    exponent = None
    xs = [c for c in counts if c > 0]
    if len(xs) >= 2:
        ys = [out[c]["replanner"]["median_us"] for c in xs]
        exponent = float(np.polyfit(np.log(xs), np.log(ys), 1)[0])
    return {"by_count": out, "growth_exponent_4_to_64": exponent}


def bench_horizon(steps: int, horizons=(5, 9, 20, 40, 80)) -> dict:
    """Both layers' horizon swept on the circle scenario (its four obstacles, Nc = 2)."""
    base = rti_mpc.load_scenario("circle")
    out = {}
    for horizon in horizons:
        scenario = replace(
            base,
            replanner=replace(base.replanner, horizon=horizon),
            tracker=replace(base.tracker, horizon=horizon),
        )
        result = run_controller(scenario, steps)
        out[horizon] = {"replanner": result["rp"], "tracker": result["tk"],
                        "controller": result["controller"]}
    xs = [h for h in horizons if h >= 9]
    ys = [out[h]["controller"]["median_us"] for h in xs]
    exponent = float(np.polyfit(np.log(xs), np.log(ys), 1)[0])
    return {"by_horizon": out, "growth_exponent_9_to_80": exponent}


def plot_scaling(results: dict, path: Path) -> None:
    """Log-log plot of step time against horizon and obstacles (skipped without matplotlib)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        from matplotlib.figure import Figure
    except ImportError:
        return
    fig = Figure(figsize=(10, 4), layout="constrained")
    ax_h, ax_o = fig.subplots(1, 2)
    horizon = results["horizon"]["by_horizon"]
    hs = sorted(horizon)
    for key, label in (("controller", "Controller.step"), ("replanner", "re-planner"),
                       ("tracker", "tracker")):
        ax_h.loglog(hs, [horizon[h][key]["median_us"] for h in hs], "o-", label=label)
    ax_h.set_xlabel("horizon Np [stages]")
    ax_h.set_ylabel("median step time [us]")
    ax_h.set_title(f"horizon (exponent {results['horizon']['growth_exponent_9_to_80']:.2f})")
    obstacles = results["obstacles"]["by_count"]
    counts = [c for c in sorted(obstacles) if c > 0]
    for key, label in (("controller", "Controller.step"), ("replanner", "re-planner")):
        ax_o.loglog(counts, [obstacles[c][key]["median_us"] for c in counts], "o-", label=label)
    ax_o.set_xlabel("obstacles")
    ax_o.set_ylabel("median step time [us]")
    ax_o.set_title(f"obstacles (exponent {results['obstacles']['growth_exponent_4_to_64']:.2f})")
    from matplotlib.ticker import NullFormatter, ScalarFormatter

    for ax, ticks in ((ax_h, hs), (ax_o, counts)):
        ax.set_xticks(ticks)
        ax.xaxis.set_major_formatter(ScalarFormatter())
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.savefig(path, dpi=110)


_JIT_PROBE = r"""
import time, sys
t0 = time.perf_counter()
import rti_mpc
t1 = time.perf_counter()
s = rti_mpc.load_scenario("circle")
c = rti_mpc.Controller.from_scenario(s)
c.step(s.initial_state, 0.0)
t2 = time.perf_counter()
c.step(s.initial_state, 0.05)
t3 = time.perf_counter()
print(t1 - t0, t2 - t1, t3 - t2)
"""


def bench_jit() -> dict:
    """First construction + step in a cold process (empty numba cache), then a cached one."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache)
        for label in ("cold", "cached"):
            text = subprocess.run([sys.executable, "-c", _JIT_PROBE], env=env, check=True,
                                  capture_output=True, text=True).stdout.split()
            imp, first, second = (float(x) for x in text)
            out[label] = {"import_s": imp, "first_step_s": first, "jit_s": first - second}
    return out


def markdown(results: dict) -> str:
    """The timing tables as markdown."""
    lines = [f"Machine: {results['machine']}", ""]
    lines += ["| what | median us | p90 us | p99 us | max us | notes |", "|---|---|---|---|---|---|"]
    t = results["tracker"]
    lines.append(f"| Tracker.step, circle, Np=9 Nc=2 | {t['median_us']:.0f} | {t['p90_us']:.0f} | "
                 f"{t['p99_us']:.0f} | {t['max_us']:.0f} | QP share {t['qp_share']:.0%} |")
    for name, r in results["controller"].items():
        c = r["controller"]
        lines.append(
            f"| Controller.step, {name} | {c['median_us']:.0f} | {c['p90_us']:.0f} | "
            f"{c['p99_us']:.0f} | {c['max_us']:.0f} | OSQP share {r['osqp_share']:.0%}, "
            f"fallbacks {r['fallbacks']} |")
        for layer, label in (("rp", "re-planner"), ("tk", "tracker")):
            x = r[layer]
            lines.append(
                f"| - {label} | {x['median_us']:.0f} | {x['p90_us']:.0f} | {x['p99_us']:.0f} | "
                f"{x['max_us']:.0f} | prep {x['prep_median_us']:.0f}, QP {x['qp_median_us']:.0f} |")
    lines += ["", "| obstacles | re-planner median us | p99 us | Controller median us |",
              "|---|---|---|---|"]
    for count, r in results["obstacles"]["by_count"].items():
        lines.append(f"| {count} | {r['replanner']['median_us']:.0f} | "
                     f"{r['replanner']['p99_us']:.0f} | {r['controller']['median_us']:.0f} |")
    exp = results["obstacles"]["growth_exponent_4_to_64"]
    lines.append(f"\nRe-planner growth exponent (4 to 64 obstacles, log-log fit): {exp:.2f}")
    lines += ["", "| horizon Np | Controller median us | p99 us | re-planner median us | "
              "tracker median us |", "|---|---|---|---|---|"]
    for horizon, r in results["horizon"]["by_horizon"].items():
        lines.append(f"| {horizon} | {r['controller']['median_us']:.0f} | "
                     f"{r['controller']['p99_us']:.0f} | {r['replanner']['median_us']:.0f} | "
                     f"{r['tracker']['median_us']:.0f} |")
    lines.append(f"\nController growth exponent (Np 9 to 80, log-log fit): "
                 f"{results['horizon']['growth_exponent_9_to_80']:.2f}")
    mem = results["memory"]
    lines.append(f"\nMemory: {mem['traced_kib_per_step']:.3f} KiB traced per step over "
                 f"{mem['steps']} steps (Python allocations); peak RSS {mem['max_rss_mib']:.0f} MiB")
    if "jit" in results:
        j = results["jit"]
        lines.append(f"\nNumba JIT: cold process {j['cold']['jit_s']:.1f} s, "
                     f"cached process {j['cached']['jit_s']:.2f} s "
                     f"(import {j['cold']['import_s']:.2f} / {j['cached']['import_s']:.2f} s)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the timing benchmark; write JSON and the scaling plot; return the exit code."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=600, help="closed-loop steps per run")
    parser.add_argument("--json", type=Path, default=Path("bench") / "results" / "step_time.json")
    parser.add_argument("--no-jit", action="store_true", help="skip the cold/cached JIT probe")
    args = parser.parse_args(argv)
    results = {"machine": f"{platform.node()} {platform.machine()} {os.cpu_count()} cores, "
                          f"Python {platform.python_version()}, rti_mpc {rti_mpc.__version__}"}
    if not args.no_jit:
        results["jit"] = bench_jit()
    run_controller(rti_mpc.load_scenario("circle"), 30)  # warm the JIT in this process
    results["tracker"] = bench_tracker(args.steps)
    results["controller"] = {}
    for name in rti_mpc.list_builtin_scenarios():
        scenario = rti_mpc.load_scenario(name)
        results["controller"][name] = run_controller(scenario, max(args.steps, scenario.steps),
                                                     measure_memory=False)
    results["obstacles"] = bench_obstacles(args.steps)
    results["horizon"] = bench_horizon(args.steps)
    results["memory"] = bench_memory(args.steps)
    # the folder first: the plot is written beside the JSON
    args.json.parent.mkdir(parents=True, exist_ok=True)
    plot_scaling(results, args.json.with_name("scaling.png"))
    args.json.write_text(json.dumps(results, indent=2))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
