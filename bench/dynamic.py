"""Step time of the two layers on the dynamic vehicles (issue 11), both backends, one run.

For each built-in dynamic scenario (its own horizons and re-planning rate) the
Controller runs in closed loop on the nonlinear plant (RK4, the preset's actuator
lags, a 0.2 m/s current along +x, as the tests), split into ``prepare`` and
``feedback``: the table gives the medians of the whole step and of the feedback
latency, over every sample and over the samples that re-plan and those that do
not. The first step (JIT or cache load, and the cold start's extra QPs) is
reported on its own, never in the medians. Ratios are meaningful within one run.

    python bench/dynamic.py [--repeats N] [--out bench/results] [--note TEXT]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
import warnings
from pathlib import Path

import numpy as np

import rti_mpc
from rti_mpc.plant import DynamicPlant

SCENARIOS = ("otter-circle", "remus100-polyline", "supply-circle")
BACKENDS = ("osqp", "daqp")
CURRENT = (0.2, 0.0)  # [m/s], towards +x


def closed_loop(scenario, repeats):
    """Per-sample step and feedback times [us] and whether the sample re-planned."""
    start = time.perf_counter_ns()
    controller = rti_mpc.Controller.from_scenario(scenario)
    plant = DynamicPlant(scenario.vehicle_model, current=CURRENT)
    x = np.array(scenario.initial_state, dtype=float)
    controller.step(x, 0.0)
    first = (time.perf_counter_ns() - start) / 1e3
    steps, latencies, replanned = [], [], []
    for _ in range(repeats):
        controller.reset()
        plant.reset()
        x = np.array(scenario.initial_state, dtype=float)
        for n in range(scenario.steps):
            t0 = time.perf_counter_ns()
            controller.prepare(n * scenario.dt)
            t1 = time.perf_counter_ns()
            command = controller.feedback(x)
            t2 = time.perf_counter_ns()
            if n:  # the first sample of a run is a cold start (extra QPs)
                steps.append((t2 - t0) / 1e3)
                latencies.append((t2 - t1) / 1e3)
                replanned.append(controller.info.replanned)
            x = plant.step(x, command, scenario.dt)
    return first, np.array(steps), np.array(latencies), np.array(replanned, dtype=bool)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=2, help="closed-loop runs per case")
    parser.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    parser.add_argument("--note", default="", help="the machine, date and conditions, for the "
                        "header (the platform string alone does not say what the numbers mean)")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
    rows = []
    for name in SCENARIOS:
        base = rti_mpc.load_scenario(name)
        for backend in BACKENDS:
            scenario = base.with_solver(backend=backend)
            first, steps, latency, replanned = closed_loop(scenario, args.repeats)
            between = ~replanned
            row = dict(
                scenario=name, backend=backend, first_step_us=first,
                replanner=f"{scenario.replanner.horizon} x {scenario.replanner.dt:g} s",
                tracker=f"{scenario.tracker.horizon} x {scenario.tracker.dt:g} s",
                step_median_us=float(np.median(steps)), step_p99_us=float(np.percentile(steps, 99)),
                feedback_median_us=float(np.median(latency)),
                replan_step_median_us=float(np.median(steps[replanned])),
                between_step_median_us=float(np.median(steps[between])) if between.any() else None,
                between_feedback_median_us=(float(np.median(latency[between]))
                                            if between.any() else None),
            )
            rows.append(row)
            print(f"{name:18s} {backend:5s} step {row['step_median_us']:7.1f} us  feedback "
                  f"{row['feedback_median_us']:7.1f} us  first step {first / 1e3:7.1f} ms", flush=True)
    machine = f"{platform.machine()}, Python {platform.python_version()}, rti_mpc {rti_mpc.__version__}"

    def cell(value):
        return "-" if value is None else f"{value:.0f}"

    lines = [
        "# Dynamic vehicles: step time (issue 11)", "",
        f"`python bench/dynamic.py --repeats {args.repeats}`; {machine}"
        f"{'; ' + args.note if args.note else ''}. Closed loop on the "
        "nonlinear plant (RK4, actuator lags, 0.2 m/s current along +x); medians over every "
        "sample but each run's first; 'between' = samples without a re-plan (re-planner at its "
        "own, slower rate). First step = construction + the first step (JIT or cache load, "
        "cold start), not in the medians.", "",
        "| scenario | backend | re-planner | tracker | step median / p99 us | feedback median us "
        "| re-plan step us | between step / feedback us | first step ms |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['backend']} | {r['replanner']} | {r['tracker']} | "
            f"{cell(r['step_median_us'])} / {cell(r['step_p99_us'])} | "
            f"{cell(r['feedback_median_us'])} | {cell(r['replan_step_median_us'])} | "
            f"{cell(r['between_step_median_us'])} / {cell(r['between_feedback_median_us'])} | "
            f"{r['first_step_us'] / 1e3:.0f} |")
    text = "\n".join(lines) + "\n"
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "dynamic.md").write_text(text)
    (args.out / "dynamic.json").write_text(json.dumps(dict(machine=machine, note=args.note, rows=rows),
                                                      indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
