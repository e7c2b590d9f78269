"""Command-line front end: ``rti-mpc run SCENARIO``, ``rti-mpc list``, ``rti-mpc check``."""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import re
import shlex
import sys
import time
from pathlib import Path
from typing import Sequence, TextIO

from . import __version__, list_builtin_scenarios, load_scenario, metrics
from .errors import ScenarioError
from .scenario import MAX_STEPS, scenario_listing
from .simulate import SimResult, obstacles_containing_start, simulate

__all__ = ["main"]

_COLUMNS = (
    ("controller", "controller", "{}"),
    ("rms_error_m", "RMS err [m]", "{:.4f}"),
    ("final_error_m", "final err [m]", "{:.4f}"),
    ("min_clearance_m", "min clear [m]", "{:.3f}"),
    ("max_abs_normalised_input", "max |nu|/bound", "{:.2f}"),
    ("max_abs_normalised_jump", "max |jump|/bound", "{:.2f}"),
    ("step_median_us", "step median [us]", "{:.0f}"),
    ("step_p99_us", "step p99 [us]", "{:.0f}"),
    ("fallbacks", "fallbacks", "{}"),
)


class _Progress:
    """A one-line progress bar on a terminal, shown once a run takes more than a moment."""

    def __init__(self, label: str, stream: TextIO, enabled: bool, delay: float = 0.5) -> None:
        self.label, self.stream, self.enabled, self.delay = label, stream, enabled, delay
        self.start = time.monotonic()
        self.last = 0.0
        self.shown = False

    def __call__(self, done: int, total: int) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self.start < self.delay or (now - self.last < 0.1 and done < total):
            return
        self.last = now
        width = 30
        filled = int(width * done / total)
        self.stream.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                          f"{done}/{total}")
        self.shown = True
        if done == total:
            self.stream.write("\n")
        self.stream.flush()


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rti-mpc",
        description="Real-time-iteration MPC re-planning and tracking for AUVs.",
    )
    parser.add_argument("--version", action="version", version=f"rti-mpc {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    names = ", ".join(list_builtin_scenarios())
    run = commands.add_parser(
        "run", help="run a scenario in closed loop, print a summary, write data and plots",
        description="Run SCENARIO in closed loop on an Euler plant, print a summary table "
                    "and write the recorded data (.npz, .csv), a summary.json and the "
                    "paper's figures (PNG) into the output directory.",
    )
    run.add_argument("scenario", help=f"a built-in scenario ({names}) or a path to a TOML file")
    run.add_argument("--controller", choices=("mpc", "backstepping", "both"), default="both",
                     help="which controller to run (default: both, for comparison)")
    run.add_argument("--out", type=Path, default=None, metavar="DIR",
                     help="output directory (default: ./out/<scenario name>)")
    run.add_argument("--no-plots", action="store_true", help="write data only, no figures")
    run.add_argument("--steps", type=int, default=None,
                     help="closed-loop samples (default: the scenario's steps)")
    run.add_argument("--animate", type=Path, default=None, metavar="FILE",
                     help="also write the MPC run (else the first) as an animation: FILE "
                          "ending in .gif, or .mp4 where ffmpeg is installed")
    run.add_argument("--animate-stride", type=int, default=None, metavar="N",
                     help="samples per animation frame (default: about 100 frames)")
    run.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                     help="show a progress bar (default: on a terminal)")
    bench = commands.add_parser(
        "bench", help="time every step on this machine, beside the peers a user would pick",
        description="Time Controller.step and each layer (python bench/step_time.py), then "
                    "run the peers on the same problem in one process (python "
                    "bench/compare.py): SciPy SLSQP, CasADi IPOPT and sqpmethod/qrqp, cvxpy. "
                    "Runs from a source checkout (the benchmark code is not installed) and needs "
                    "the bench extra (pip install -e \".[bench]\"), or --no-peers. Writes JSON, "
                    "markdown and a scaling plot into the output directory.",
    )
    bench.add_argument("--steps", type=int, default=None,
                       help="closed-loop steps per run (default: 600 for timing, the "
                            "scenario's for the peers)")
    bench.add_argument("--out", type=Path, default=Path("bench") / "results", metavar="DIR",
                       help="output directory (default: ./bench/results)")
    bench.add_argument("--no-peers", action="store_true", help="time rti_mpc only")
    commands.add_parser("list", help="list the built-in scenarios")
    check = commands.add_parser("check", help="load a scenario and print the effective value of every key",
                                description="Load SCENARIO, refuse it as `run` would, and print every key "
                                            "of the scenario format with the value a run uses: the ones "
                                            "the file wrote and the defaults of those it left out.")
    check.add_argument("scenario", help=f"a built-in scenario ({names}) or a path to a TOML file")
    _sweep_parser(commands)
    return parser


def _file_stem(name: str) -> str:
    """A scenario name made safe as a file name (a name may hold any string)."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return stem or "scenario"


def _fail(message: str) -> int:
    print(f"error: {message}", file=sys.stderr)
    return 2


def _table(rows: Sequence[dict]) -> str:
    header = [title for _, title, _ in _COLUMNS]
    body = [[fmt.format(row[key]) for key, _, fmt in _COLUMNS] for row in rows]
    widths = [max(len(cell) for cell in column) for column in zip(header, *body)]
    lines = ["  ".join(cell.rjust(w) for cell, w in zip(header, widths))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(cell.rjust(w) for cell, w in zip(line, widths)) for line in body]
    return "\n".join(lines)


def _run(args: argparse.Namespace) -> int:
    if args.steps is not None and not 1 <= args.steps <= MAX_STEPS:
        # the file's cap, for the same reason: refuse before the run allocates its record
        return _fail(f"--steps: expected an integer in [1, {MAX_STEPS}], got {args.steps}")
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as error:
        return _fail(str(error))
    if not args.no_plots or args.animate is not None:
        try:
            from . import plotting
        except ImportError as error:
            return _fail(f"{error} (or pass --no-plots)")
    if args.animate is not None:
        # refused before the run, not after minutes of it
        if args.animate.suffix.lower() not in plotting.ANIMATION_FORMATS:
            return _fail(f"--animate: expected a file ending in "
                         f"{' or '.join(plotting.ANIMATION_FORMATS)}, got {args.animate}")
        if args.animate_stride is not None and args.animate_stride < 1:
            return _fail(f"--animate-stride: expected an integer >= 1, got {args.animate_stride}")
    stem = _file_stem(scenario.name)
    out = Path("out") / stem if args.out is None else args.out
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return _fail(f"--out: cannot create {out}: {error.strerror}")
    for index, clearance in obstacles_containing_start(scenario):
        # the controller still runs (it steers out), but the user should know the file is odd
        print(f"warning: {scenario.source}: the initial state is inside obstacles[{index}] "
              f"(inflated by the vehicle radius {scenario.vehicle_radius:g} m): clearance "
              f"{clearance:.3f} m", file=sys.stderr)
    controllers = ("mpc", "backstepping") if args.controller == "both" else (args.controller,)
    if scenario.dynamic:
        # the backstepping baseline commands velocities: it cannot drive forces or a rudder
        if args.controller == "backstepping":
            return _fail(f"--controller backstepping: {scenario.source} has a dynamic vehicle "
                         f"({scenario.vehicle_model.name}), which only the MPC drives")
        controllers = ("mpc",)
    show = sys.stderr.isatty() if args.progress is None else args.progress
    results: list[SimResult] = []
    rows = []
    written: list[Path] = []
    for name in controllers:
        bar = _Progress(f"{scenario.name} {name}", sys.stderr, show)
        result = simulate(scenario, name, steps=args.steps, progress=bar)
        results.append(result)
        rows.append({"controller": name, **metrics.summary(result)})
        for suffix, save in ((".npz", result.save_npz), (".csv", result.save_csv)):
            path = out / f"{stem}_{name}{suffix}"
            save(path)
            written.append(path)
    summary_path = out / "summary.json"
    if scenario.sensor_range is not None or scenario.appears_at:
        for row, result in zip(rows, results):
            # NaN (never seen) as null: strict JSON has no NaN
            row["obstacles"] = [{k: (None if math.isnan(v) else v) for k, v in seen.items()}
                                for seen in metrics.first_seen(result)]
    summary_path.write_text(json.dumps({"scenario": scenario.name, "source": scenario.source,
                                        "runs": rows}, indent=2))
    written.append(summary_path)
    if not args.no_plots:
        written += plotting.save_all(results, out, stem)
    if args.animate is not None:
        shown = next((r for r in results if r.controller == "mpc"), results[0])
        stride = (args.animate_stride if args.animate_stride is not None
                  else max(1, math.ceil(shown.steps / 100)))
        try:
            written.append(plotting.animate(shown, args.animate, fps=1.0 / (stride * shown.dt),
                                            stride=stride))
        except (RuntimeError, OSError) as error:
            return _fail(f"--animate: {error}")
    print(f"{scenario.name}: {results[0].steps} samples of {scenario.dt} s, "
          f"{len(scenario.obstacles)} obstacles ({scenario.source})")
    print(_table(rows))
    if scenario.sensor_range is not None or scenario.appears_at:
        # what the sensor range / late appearance cost: when each obstacle was first
        # given to the controller, and how close the vehicle came after that
        for result in results:
            for i, seen in enumerate(metrics.first_seen(result)):
                when = ("never seen" if math.isnan(seen["first_seen_s"])
                        else f"first seen at {seen['first_seen_s']:.2f} s, clearance after "
                             f"{seen['clearance_after_m']:.3f} m")
                print(f"{result.controller} obstacles[{i}]: {when}")
    print(f"wrote {len(written)} files to {out}")
    return 0


_BENCH_DIR = Path(__file__).resolve().parents[1] / "bench"
"""Where the development-only benchmark package ``rti_bench`` sits in a source checkout."""
_BENCH_EXTRA = ("casadi", "cvxpy")
"""The peers' packages (the ``bench`` extra)."""


def _bench(args: argparse.Namespace) -> int:
    if args.steps is not None and args.steps < 1:
        return _fail(f"--steps: expected an integer >= 1, got {args.steps}")
    # The benchmark is not installed with rti_mpc: it runs from a source checkout only.
    if not (_BENCH_DIR / "rti_bench" / "__init__.py").is_file():
        return _fail(f"the benchmark code is not installed with rti_mpc: run rti-mpc bench from a "
                     f"source checkout (looked for {_BENCH_DIR / 'rti_bench'})")
    missing = [name for name in _BENCH_EXTRA if importlib.util.find_spec(name) is None]
    if missing and not args.no_peers:
        return _fail(f"the bench extra is missing ({', '.join(missing)}): "
                     f"pip install -e \".[bench]\" from the checkout, or pass --no-peers")
    if str(_BENCH_DIR) not in sys.path:
        sys.path.insert(0, str(_BENCH_DIR))
    from rti_bench import compare, step_time

    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        return _fail(f"--out: cannot create {args.out}: {error.strerror}")
    steps = [] if args.steps is None else ["--steps", str(args.steps)]
    code = step_time.main([*steps, "--json", str(args.out / "step_time.json")])
    if code or args.no_peers:
        return code
    return compare.main([*steps, "--json", str(args.out / "compare.json"),
                         "--markdown", str(args.out / "compare.md")])


def _sweep_parser(commands: argparse._SubParsersAction) -> None:
    sweep = commands.add_parser(
        "sweep", help="run a Monte-Carlo campaign on Dask, write a Parquet table and a summary",
        description="Run every run of CAMPAIGN (docs/campaign-format.md) as one Dask task, "
                    "stream the rows into a Parquet table, print a summary per factor level "
                    "and the worst runs, and draw figures beside the table. Needs "
                    "pip install \"rti_mpc[campaign]\".",
    )
    sweep.add_argument("campaign", help="a campaign file (TOML)")
    sweep.add_argument("--workers", type=int, default=None, metavar="N",
                       help="local worker processes (default: the cores)")
    sweep.add_argument("--scheduler", default=None, metavar="ADDRESS",
                       help="a running Dask scheduler (tcp://host:8786) instead of a local cluster")
    sweep.add_argument("--out", type=Path, default=None, metavar="PATH",
                       help="the Parquet table (default: the campaign's out)")
    sweep.add_argument("--resume", action="store_true",
                       help="skip the runs already in the table")
    sweep.add_argument("--only", default=None, metavar="RUN_ID",
                       help="replay one run in this process and print its row")


def _sweep(args: argparse.Namespace) -> int:
    # Imported here: Dask, pyarrow and the campaign code are needed by this command only.
    from . import sweep

    if args.workers is not None and args.workers < 1:
        return _fail(f"--workers: expected an integer >= 1, got {args.workers}")
    try:
        campaign = sweep.load_campaign(args.campaign)
    except ScenarioError as error:
        return _fail(str(error))
    if args.only is not None:
        runs = {run.run_id: run for run in sweep.expand(campaign)}
        if args.only not in runs:
            return _fail(f"--only: {args.campaign} has no run {args.only!r}")
        row = sweep.execute(runs[args.only], campaign)
        print(json.dumps(row, indent=2))
        return 0 if row["status"] == "ok" else 1
    out = campaign.out if args.out is None else args.out
    bar = _Progress(campaign.name, sys.stderr, sys.stderr.isatty(), delay=0.0)
    try:
        table = sweep.run_campaign(campaign, workers=args.workers, scheduler=args.scheduler,
                                   out=out, resume=args.resume, progress=bar)
    except (FileExistsError, ImportError) as error:
        return _fail(str(error))
    except KeyboardInterrupt:
        print(f"\ninterrupted: the finished rows are kept; rti-mpc sweep "
              f"{shlex.quote(args.campaign)} --out {shlex.quote(str(out))} --resume completes it",
              file=sys.stderr)
        return 130
    stats = json.loads(table.schema.metadata[sweep.STATS_KEY])
    warm = ", ".join(f"{s:.2f}" for s in stats["warm_up_s"].values()) or "-"
    print(f"{campaign.name}: {stats['runs']} runs, {stats['executed']} executed in "
          f"{stats['wall_s']:.1f} s; first result after {stats.get('first_result_s', 0):.1f} s; "
          f"JIT warm-up per worker [s]: {warm}")
    print(sweep.summary_table(table))
    print("worst runs (replay one alone with the command):")
    for worst in sweep.worst_runs(table):
        print(f"  {worst['run_id']}  {worst['status']}: {worst['why']}\n"
              f"    rti-mpc sweep {shlex.quote(args.campaign)} --only {worst['run_id']}")
    try:
        figures = sweep.save_plots(table, Path(out).parent, _file_stem(campaign.name))
    except ImportError as error:
        figures = []
        print(f"no figures: {error}")
    print(f"wrote {out} and {len(figures)} figures")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 success, 2 bad input or no command)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command == "run":
        return _run(args)
    if args.command == "bench":
        return _bench(args)
    if args.command == "sweep":
        return _sweep(args)
    if args.command == "list":
        print("\n".join(list_builtin_scenarios()))
        return 0
    if args.command == "check":
        try:
            scenario = load_scenario(args.scenario)
        except ScenarioError as error:
            return _fail(str(error))
        print(scenario_listing(scenario), end="")
        return 0
    # no command: say what there is, and fail like any other usage error
    parser.print_help(sys.stderr)
    return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
