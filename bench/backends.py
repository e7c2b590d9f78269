"""Step time and feedback latency of every backend, in one process, one run.

Controller.step on the built-in circle (4 obstacles) and polyline for each
backend, and the split loop (prepare while "waiting", feedback timed alone), all
interleaved: every configuration steps a slice of its closed loop in turn, round
after round, so that each one sees the same sittings of this noisy machine (its
speed swings by up to 2x within a minute) and the ratios between them hold.
Then the re-planner's scaling with the horizon and the obstacle count, interleaved
the same way. Medians over all the timed steps after a warm-up; ratios are only
meaningful within one run.

    python bench/backends.py [--steps N] [--rounds R] [--out bench/results]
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
SETTLE = 5


class ClosedLoop:
    """A controller on the Euler plant, stepped a slice at a time; it keeps every step's timing.

    The scenario's run restarts (``reset``) at its end; the first step of each run is a
    cold start (10 QPs) and is not timed, nor are the first ``SETTLE`` steps of a slice
    (the other configurations' slices between have evicted this one's data from the
    caches: its p99 would otherwise be those first steps).
    """

    def __init__(self, scenario, split):
        self.scenario, self.split = scenario, split
        self.controller = rti_mpc.Controller.from_scenario(scenario)
        self.x = np.array(scenario.initial_state, float)
        self.n = 0
        self.total, self.latency, self.qp = [], [], []

    def run(self, steps, record=True):
        scenario, controller = self.scenario, self.controller
        for i in range(steps + SETTLE):
            k = self.n % scenario.steps
            if k == 0 and self.n:
                controller.reset()
                self.x = np.array(scenario.initial_state, float)
            t = k * scenario.dt
            start = time.perf_counter_ns()
            if self.split:
                controller.prepare(t)
                middle = time.perf_counter_ns()
                nu = controller.feedback(self.x)
            else:
                nu = controller.step(self.x, t)
                middle = start
            end = time.perf_counter_ns()
            if record and k >= 1 and i >= SETTLE:
                self.total.append((end - start) / 1e3)
                self.latency.append((end - middle) / 1e3)
                info = controller.info
                self.qp.append((info.replanner.qp_time + info.tracker.qp_time) * 1e6)
            self.x = euler_step(self.x, nu, scenario.dt)
            self.n += 1

    def summary(self):
        q = lambda a, p: float(np.percentile(a, p))  # noqa: E731
        total, latency = self.total, self.latency
        return dict(median=q(total, 50), p90=q(total, 90), p99=q(total, 99), max=max(total),
                    feedback_median=q(latency, 50), qp_share=q(self.qp, 50) / q(total, 50),
                    steps=len(total))


class PlannerLoop:
    """The re-planner alone on a straight reference past random point obstacles, a slice at a time.

    Each step starts where the last plan put the vehicle one sample on, with the plan's
    first velocity; the first ``SETTLE`` steps of a slice are not timed (as in
    :class:`ClosedLoop`).
    """

    def __init__(self, backend, horizon, n_obstacles):
        rng = np.random.default_rng(0)
        obstacles = [rti_mpc.PointObstacle((float(x), float(y)))
                     for x, y in zip(rng.uniform(2, 30, n_obstacles),
                                     rng.uniform(-1.5, 1.5, n_obstacles))]
        settings = rti_mpc.ReplannerSettings(
            horizon=horizon, control_horizon=2, limits=rti_mpc.Limits(2.0, 2.0, 1.0),
            solver=rti_mpc.SolverSettings(backend=backend))
        reference = rti_mpc.WaypointReference(((0.0, 0.0), (40.0, 0.0)), (0.0, 40.0))
        self.planner = rti_mpc.Replanner(settings, reference, obstacles, 0.1)
        self.x, self.nu, self.n, self.times = np.zeros(3), np.zeros(3), 0, []

    def run(self, steps, record=True):
        for i in range(steps + SETTLE):
            start = time.perf_counter_ns()
            plan = self.planner.step(self.x, self.n * 0.05, self.nu)
            if record and i >= SETTLE:
                self.times.append((time.perf_counter_ns() - start) / 1e3)
            self.nu = (plan[1] - plan[0]) / 0.05
            self.x = plan[1].copy()
            self.n += 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1200,
                        help="timed steps per configuration (each of step and split)")
    parser.add_argument("--rounds", type=int, default=12,
                        help="slices the steps are cut into, interleaved across configurations")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    results = {"machine": f"{platform.machine()}, {platform.python_version()}", "controller": {},
               "scaling": {}, "rounds": args.rounds}
    loops = {}
    for name in ("circle", "polyline"):
        base = rti_mpc.load_scenario(name)
        for backend in BACKENDS:
            scenario = base.with_solver(backend=backend)
            for split in (False, True):
                loop = ClosedLoop(scenario, split)
                loop.run(50, record=False)  # JIT and caches warm
                loops[name, backend, split] = loop
    per_round = max(1, args.steps // args.rounds)
    for _ in range(args.rounds):
        for loop in loops.values():
            loop.run(per_round)
    for name in ("circle", "polyline"):
        for backend in BACKENDS:
            step, split = loops[name, backend, False].summary(), loops[name, backend, True].summary()
            results["controller"][f"{name}/{backend}"] = dict(step=step, split=split)
            print(f"{name:8s} {backend:5s} step median {step['median']:6.1f} us  p99 {step['p99']:6.1f}"
                  f"  QP share {step['qp_share']:.0%}  | split: feedback latency median "
                  f"{split['feedback_median']:6.1f} us")
    horizons, counts = (9, 20, 40, 80), (0, 4, 16, 64)
    planners = {}
    for backend in BACKENDS:
        for horizon, n_obstacles in [(N, 4) for N in horizons] + [(9, n) for n in counts]:
            if (backend, horizon, n_obstacles) not in planners:  # (9, 4) is in both series
                planner = PlannerLoop(backend, horizon, n_obstacles)
                planner.run(5, record=False)
                planners[backend, horizon, n_obstacles] = planner
    for _ in range(10):
        for planner in planners.values():
            planner.run(20)
    median = lambda key: float(np.median(planners[key].times))  # noqa: E731
    for backend in BACKENDS:
        by_horizon = {N: median((backend, N, 4)) for N in horizons}
        by_count = {n: median((backend, 9, n)) for n in counts}
        exponent = math.log(by_horizon[80] / by_horizon[9]) / math.log(80 / 9)
        results["scaling"][backend] = dict(horizon=by_horizon, obstacles=by_count,
                                           horizon_exponent=exponent)
        print(f"re-planner {backend}: horizon 9/20/40/80 -> "
              + "/".join(f"{v:.0f}" for v in by_horizon.values())
              + f" us (exponent {exponent:.2f}); obstacles 0/4/16/64 -> "
              + "/".join(f"{v:.0f}" for v in by_count.values()) + " us")
    (args.out / "backends.json").write_text(json.dumps(results, indent=2))
    plot_scaling(results, args.out / "backends_scaling.png")


def plot_scaling(results, path):
    """The re-planner's step against the horizon and the obstacle count, per backend.

    Labelled at the measured values: a log axis's minor labels (3x10^1, 4x10^1) overlap.
    """
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.ticker import NullFormatter
    except ImportError:  # plotting is optional
        return
    fig, axes = plt.subplots(1, 2, figsize=(9, 3.5))
    for backend in BACKENDS:
        sc = results["scaling"][backend]
        horizons = [int(n) for n in sc["horizon"]]  # JSON keys are strings
        axes[0].loglog(horizons, list(sc["horizon"].values()), "o-", label=backend)
        axes[1].semilogy([int(n) for n in sc["obstacles"]], list(sc["obstacles"].values()), "o-",
                         label=backend)
    axes[0].set_xticks(horizons, [str(n) for n in horizons])
    axes[0].xaxis.set_minor_formatter(NullFormatter())
    axes[0].set(xlabel="horizon N", ylabel="re-planner step median [us]")
    axes[1].set(xlabel="obstacles", ylabel="re-planner step median [us]")
    for ax in axes:
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
