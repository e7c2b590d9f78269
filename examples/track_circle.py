"""Track the paper's circle with the MPC tracker and the full two-layer controller.

Prints the tracking error and the per-step compute time. Run:
``python examples/track_circle.py``.
"""

from __future__ import annotations

import math

import numpy as np

import rti_mpc
from rti_mpc.model import euler_step


def main() -> None:
    scenario = rti_mpc.load_scenario("circle")
    reference = scenario.reference
    dt = scenario.dt

    # 1. the tracker alone, following the global reference (no obstacles)
    tracker = rti_mpc.Tracker(scenario.tracker)
    eta = np.array(scenario.initial_state)
    offsets = dt * np.arange(scenario.tracker.horizon + 1)
    errors, times = [], []
    for n in range(scenario.steps):
        t = n * dt
        nu = tracker.step(eta, reference.evaluate(t + offsets))
        times.append(tracker.info.total_time)
        eta = euler_step(eta, nu, dt)
        errors.append(math.dist(eta[:2], reference.evaluate(t + dt)[:2]))
    late = np.array(errors[int(5.0 / dt):])
    print(f"tracker only:  max position error after 5 s {late.max():.4f} m, "
          f"step median {np.median(times[10:]) * 1e6:.0f} us")

    # 2. the re-planner bending the reference around the obstacles, then the tracker
    controller = rti_mpc.Controller.from_scenario(scenario)
    packed = rti_mpc.pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    eta = np.array(scenario.initial_state)
    clearance, times = math.inf, []
    for n in range(scenario.steps):
        nu = controller.step(eta, n * dt)
        times.append(controller.info.total_time)
        eta = euler_step(eta, nu, dt)
        clearance = min(clearance, float(packed.nearest(eta)[1].min()))
    final = math.dist(eta[:2], reference.evaluate(scenario.steps * dt)[:2])
    print(f"re-planner + tracker: min clearance {clearance:.3f} m, final error {final:.4f} m, "
          f"step median {np.median(times[10:]) * 1e6:.0f} us, "
          f"p99 {np.percentile(times[10:], 99) * 1e6:.0f} us")


if __name__ == "__main__":
    main()
