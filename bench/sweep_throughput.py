"""Throughput of ``rti-mpc sweep`` on this machine, against a plain loop of ``simulate``.

    python bench/sweep_throughput.py [--runs 40] [--steps 300] [--repeats 3]

One campaign (the circle, ``--steps`` samples, a grid over the re-planner's
horizon, random measurement noise) is run ``--repeats`` times on a local
cluster of 1 and of 2 worker processes, and the same runs in a plain in-process
loop (build the run, ``simulate``; warmed up first). Per configuration the
median over the repeats of:

- runs per second, steady: (runs - 1) / (last result - first result);
- runs per second, end to end: runs / wall-clock time of ``run_campaign``
  (cluster start, warm-up, runs, writing the table, shutdown);
- time to first result [s] from the call (cluster start and JIT warm-up included);
- JIT warm-up per worker [s] (one 3-step simulate, measured by the engine);
- per-run overhead of the engine [ms]: steady seconds per run on 1 worker minus
  the plain loop's seconds per run.

Writes ``bench/results/sweep.json`` and ``bench/results/sweep.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

from rti_mpc import simulate
from rti_mpc.sweep import STATS_KEY, build_run, campaign_from_dict, expand, run_campaign

HERE = Path(__file__).resolve().parent


def _campaign(runs: int, steps: int):
    horizons = [8, 9, 10, 11]
    seeds = max(1, runs // len(horizons))
    return campaign_from_dict({
        "name": "throughput", "scenario": "circle", "seeds": seeds, "steps": steps,
        "grid": {"replanner.horizon": horizons},
        "random": {"noise_position": {"distribution": "uniform", "low": 0.0, "high": 0.02}},
    }, "bench")


def _engine(campaign, workers: int, folder: Path) -> dict:
    stamps: list[float] = []
    start = time.perf_counter()
    table = run_campaign(campaign, workers=workers, out=folder / f"w{workers}.parquet",
                         progress=lambda done, total: stamps.append(time.perf_counter()))
    wall = time.perf_counter() - start
    stats = json.loads(table.schema.metadata[STATS_KEY])
    stamps = stamps[1:]  # the first call reports the runs already done (none) before the start
    assert table.num_rows == campaign.runs and set(table.column("status").to_pylist()) == {"ok"}
    return {
        "steady_runs_per_s": (len(stamps) - 1) / (stamps[-1] - stamps[0]),
        "end_to_end_runs_per_s": campaign.runs / wall,
        "first_result_s": stats["first_result_s"],
        "cluster_start_s": stats["cluster_start_s"],
        "warm_up_s": sorted(stats["warm_up_s"].values()),
        "wall_s": wall,
    }


def _plain(campaign) -> dict:
    runs = expand(campaign)
    simulate(build_run(campaign, runs[0])[0], steps=3)  # JIT warm-up, as the engine does
    start = time.perf_counter()
    for run in runs:
        scenario, world = build_run(campaign, run)
        simulate(scenario, campaign.controller, steps=campaign.steps, disturbances=world)
    wall = time.perf_counter() - start
    return {"runs_per_s": len(runs) / wall, "s_per_run": wall / len(runs)}


def _median(items: list[dict], key: str) -> float:
    return statistics.median(item[key] for item in items)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=40)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args(argv)
    campaign = _campaign(args.runs, args.steps)
    # The machine may be shared: its load average says how far to trust the numbers.
    load_before = os.getloadavg()
    results: dict = {"engine": {1: [], 2: []}, "plain": []}
    for repeat in range(args.repeats):
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as folder:
                results["engine"][workers].append(_engine(campaign, workers, Path(folder)))
        results["plain"].append(_plain(campaign))
        print(f"repeat {repeat + 1}/{args.repeats} done", file=sys.stderr)

    plain_s = _median(results["plain"], "s_per_run")
    summary = {}
    for workers, items in results["engine"].items():
        summary[f"{workers} worker{'s' * (workers > 1)}"] = {
            "steady_runs_per_s": _median(items, "steady_runs_per_s"),
            "end_to_end_runs_per_s": _median(items, "end_to_end_runs_per_s"),
            "first_result_s": _median(items, "first_result_s"),
            "cluster_start_s": _median(items, "cluster_start_s"),
            "warm_up_s_per_worker": statistics.median(w for item in items for w in item["warm_up_s"]),
        }
    one = summary["1 worker"]
    report = {
        "machine": f"{os.cpu_count()}-core {platform.machine()} VM, Python {platform.python_version()}",
        "load_average_1min": {"before": load_before[0], "after": os.getloadavg()[0]},
        "campaign": {"scenario": "circle", "runs": campaign.runs, "steps": campaign.steps,
                     "repeats": args.repeats},
        "plain_loop": {"runs_per_s": _median(results["plain"], "runs_per_s"),
                       "ms_per_run": 1e3 * plain_s},
        "engine": summary,
        "overhead_ms_per_run_1_worker": 1e3 * (1 / one["steady_runs_per_s"] - plain_s),
        "speed_up_2_workers_steady": summary["2 workers"]["steady_runs_per_s"]
                                     / one["steady_runs_per_s"],
        "raw": results,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "sweep.json").write_text(json.dumps(report, indent=2))
    lines = [
        "# rti-mpc sweep throughput\n",
        f"{report['machine']}; circle, {campaign.runs} runs of {campaign.steps} steps, "
        f"median of {args.repeats} repeats (`python bench/sweep_throughput.py`); load average "
        f"{report['load_average_1min']['before']:.2f} before, "
        f"{report['load_average_1min']['after']:.2f} after.\n",
        "| configuration | runs/s steady | runs/s end to end | first result [s] | "
        "cluster start [s] | JIT warm-up per worker [s] |",
        "|---|---|---|---|---|---|",
        f"| plain loop of simulate, in-process | {report['plain_loop']['runs_per_s']:.2f} | - | - | - | - |",
    ]
    for name, row in summary.items():
        lines.append(f"| sweep, {name} | {row['steady_runs_per_s']:.2f} | "
                     f"{row['end_to_end_runs_per_s']:.2f} | {row['first_result_s']:.2f} | "
                     f"{row['cluster_start_s']:.2f} | {row['warm_up_s_per_worker']:.2f} |")
    lines += ["", f"Engine overhead per run (1 worker, steady, against the plain loop's "
                  f"{report['plain_loop']['ms_per_run']:.0f} ms): "
                  f"{report['overhead_ms_per_run_1_worker']:.1f} ms. "
                  f"2 workers against 1, steady: {report['speed_up_2_workers_steady']:.2f}x."]
    lines += ["", "Steady rates exclude the cluster's start and the JIT warm-up (both in the time "
                  "to the first result); end-to-end rates include them and the shutdown, so short "
                  "campaigns are dominated by the ~2 s of start-up. A run in a worker is slower "
                  "than in a plain loop: the worker's own threads (event loop, monitors) take the "
                  "GIL from it; the local cluster quiets them (`rti_mpc.sweep.QUIET_WORKERS`). "
                  "The VM may be shared: see the load average above."]
    (args.out / "sweep.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
