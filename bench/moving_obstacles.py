"""Cost of moving obstacles: re-planner step with 8 moving vs 8 static obstacles, and
the median of Controller.update_obstacles.

The re-planner runs alone on the built-in circle's reference, its state advanced
along its own plan (row 1), with 8 discs near the circle: static; "moving" at
1e-9 m/s (the prediction kernel runs every step, the geometry and so the QPs are
the static run's: the ratio is the prediction's own cost); and drifting at
0.2 m/s (other geometry, other QPs: for information). Medians after a warm-up,
in one process; the ratios are what matters.

    python bench/moving_obstacles.py [--steps N]
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

import rti_mpc
from rti_mpc import CircleObstacle, TrackedObstacle


def discs(speed: float) -> list[CircleObstacle]:
    out = []
    for i in range(8):
        angle = 2 * math.pi * (i + 0.5) / 8
        centre = (10.5 * math.sin(angle), -10.5 * math.cos(angle))
        velocity = (speed * math.cos(angle), speed * math.sin(angle)) if speed else None
        out.append(CircleObstacle(centre, 0.4, velocity=velocity))
    return out


def replanner_step_times(speed: float, steps: int) -> tuple[np.ndarray, np.ndarray]:
    scenario = rti_mpc.load_scenario("circle")
    replanner = rti_mpc.Replanner(scenario.replanner, scenario.reference, discs(speed),
                                  scenario.vehicle_radius)
    x = np.array(scenario.initial_state, float)
    nu = np.zeros(3)
    total, prepare = [], []
    for n in range(steps):
        t = n * scenario.dt
        start = time.perf_counter_ns()
        replanner.prepare(t, nu)
        middle = time.perf_counter_ns()
        plan = replanner.feedback(x)
        end = time.perf_counter_ns()
        total.append(end - start)
        prepare.append(middle - start)
        x = plan[1].copy()
        nu = replanner.core.w_solution[0].copy()
    warm = steps // 10
    return np.array(total[warm:]) * 1e-3, np.array(prepare[warm:]) * 1e-3


def update_times(count: int, calls: int) -> np.ndarray:
    controller = rti_mpc.Controller(rti_mpc.CircleReference(10.0, 0.5), max_obstacles=count)
    # the sensor's tracks, built once: the call itself is what is timed
    frames = [[TrackedObstacle(i, (i + 0.01 * f, 2.0), 0.3, (0.1, -0.2)) for i in range(count)]
              for f in range(10)]
    times = []
    for n in range(calls):
        frame = frames[n % 10]
        start = time.perf_counter_ns()
        controller.update_obstacles(frame)
        times.append(time.perf_counter_ns() - start)
    return np.array(times[calls // 10:]) * 1e-3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    for speed in (0.0, 1e-9):
        replanner_step_times(speed, 50)  # compile and warm both paths
    static, static_prep = replanner_step_times(0.0, args.steps)
    print(f"re-planner step, 8 static discs:      median {np.median(static):7.1f} us "
          f"(prepare {np.median(static_prep):6.1f} us)")
    for label, speed in (("moving (same QPs)", 1e-9), ("drifting 0.2 m/s", 0.2)):
        moving, moving_prep = replanner_step_times(speed, args.steps)
        print(f"re-planner step, 8 {label:17s}: median {np.median(moving):7.1f} us "
              f"(prepare {np.median(moving_prep):6.1f} us), ratio to static "
              f"{np.median(moving) / np.median(static):.3f}")
    for count in (1, 8):
        u = update_times(count, 20000)
        print(f"update_obstacles, {count} tracked: median {np.median(u):5.2f} us, "
              f"p99 {np.percentile(u, 99):5.2f} us")


if __name__ == "__main__":
    main()
