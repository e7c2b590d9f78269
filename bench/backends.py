"""Step time and feedback latency of every backend, in one process, one run.

Controller.step on the built-in circle (4 obstacles) and polyline for each
backend, then the split loop (prepare while "waiting", feedback timed alone),
then the re-planner's scaling with the horizon and the obstacle count. Medians
after a warm-up; ratios are only meaningful within one run.

    python bench/backends.py [--steps N] [--out bench/results]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
from pathlib import Path

import numpy as np

import rti_mpc
from rti_mpc.model import euler_step

BACKENDS = ("osqp", "daqp")


def controller_times(scenario, steps, split):
    controller = rti_mpc.Controller.from_scenario(scenario)
    x = np.array(scenario.initial_state, float)
    total, latency, qp = [], [], []
    for n in range(steps):
        t = (n % scenario.steps) * scenario.dt
        if n % scenario.steps == 0 and n:
            controller.reset()
            x = np.array(scenario.initial_state, float)
        start = time.perf_counter_ns()
        if split:
            controller.prepare(t)
            middle = time.perf_counter_ns()
            nu = controller.feedback(x)
        else:
            nu = controller.step(x, t)
            middle = start
        end = time.perf_counter_ns()
        if n % scenario.steps >= 1:  # the first step of a run is a cold start (10 QPs)
            total.append((end - start) / 1e3)
            latency.append((end - middle) / 1e3)
            info = controller.info
            qp.append((info.replanner.qp_time + info.tracker.qp_time) * 1e6)
        x = euler_step(x, nu, scenario.dt)
    q = lambda a, p: float(np.percentile(a, p))  # noqa: E731
    return dict(median=q(total, 50), p90=q(total, 90), p99=q(total, 99), max=max(total),
                feedback_median=q(latency, 50), qp_share=q(qp, 50) / q(total, 50))


def replanner_time(backend, horizon, n_obstacles, steps=200):
    rng = np.random.default_rng(0)
    obstacles = [rti_mpc.PointObstacle((float(x), float(y)))
                 for x, y in zip(rng.uniform(2, 30, n_obstacles), rng.uniform(-1.5, 1.5, n_obstacles))]
    settings = rti_mpc.ReplannerSettings(
        horizon=horizon, control_horizon=2, limits=rti_mpc.Limits(2.0, 2.0, 1.0),
        solver=rti_mpc.SolverSettings(backend=backend))
    reference = rti_mpc.WaypointReference(((0.0, 0.0), (40.0, 0.0)), (0.0, 40.0))
    planner = rti_mpc.Replanner(settings, reference, obstacles, 0.1)
    x, nu, times = np.zeros(3), np.zeros(3), []
    for n in range(steps):
        start = time.perf_counter_ns()
        plan = planner.step(x, n * 0.05, nu)
        times.append((time.perf_counter_ns() - start) / 1e3)
        nu = (plan[1] - plan[0]) / 0.05
        nu = np.array([nu[0], nu[1], nu[2]])
        x = plan[1].copy()
    return float(np.median(times[5:]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {"machine": f"{platform.machine()}, {platform.python_version()}", "controller": {},
               "scaling": {}}
    for name in ("circle", "polyline"):
        base = rti_mpc.load_scenario(name)
        for backend in BACKENDS:
            scenario = base.with_solver(backend=backend)
            controller_times(scenario, 50, False)  # JIT and caches warm
            step = controller_times(scenario, args.steps, False)
            split = controller_times(scenario, args.steps, True)
            results["controller"][f"{name}/{backend}"] = dict(step=step, split=split)
            print(f"{name:8s} {backend:5s} step median {step['median']:6.1f} us  p99 {step['p99']:6.1f}"
                  f"  QP share {step['qp_share']:.0%}  | split: feedback latency median "
                  f"{split['feedback_median']:6.1f} us")
    for backend in BACKENDS:
        horizons = {N: replanner_time(backend, N, 4) for N in (9, 20, 40, 80)}
        counts = {n: replanner_time(backend, 9, n) for n in (0, 4, 16, 64)}
        exponent = math.log(horizons[80] / horizons[9]) / math.log(80 / 9)
        results["scaling"][backend] = dict(horizon=horizons, obstacles=counts,
                                           horizon_exponent=exponent)
        print(f"re-planner {backend}: horizon 9/20/40/80 -> "
              + "/".join(f"{v:.0f}" for v in horizons.values())
              + f" us (exponent {exponent:.2f}); obstacles 0/4/16/64 -> "
              + "/".join(f"{v:.0f}" for v in counts.values()) + " us")
    (args.out / "backends.json").write_text(json.dumps(results, indent=2))
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
        for backend in BACKENDS:
            sc = results["scaling"][backend]
            axes[0].loglog(list(sc["horizon"]), list(sc["horizon"].values()), "o-", label=backend)
            axes[1].semilogy(list(sc["obstacles"]), list(sc["obstacles"].values()), "o-",
                             label=backend)
        axes[0].set(xlabel="horizon N", ylabel="re-planner step median [us]")
        axes[1].set(xlabel="obstacles", ylabel="re-planner step median [us]")
        for ax in axes:
            ax.legend()
            ax.grid(True, which="both", alpha=0.3)
        fig.tight_layout()
        fig.savefig(args.out / "backends_scaling.png", dpi=120)
    except ImportError:  # pragma: no cover - plotting is optional
        pass


if __name__ == "__main__":
    main()
