"""Command-line front end: ``rti-mpc``."""

from __future__ import annotations

import argparse
import sys

from . import __version__, list_builtin_scenarios, load_scenario
from .errors import ScenarioError

__all__ = ["main"]


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rti-mpc",
        description="Real-time-iteration MPC re-planning and tracking for AUVs.",
    )
    parser.add_argument("--version", action="version", version=f"rti-mpc {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    check = commands.add_parser(
        "check", help="load a scenario (built-in name or TOML path) and report what it holds"
    )
    check.add_argument("scenario", help=f"built-in ({', '.join(list_builtin_scenarios())}) or path")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the exit code (0 success, 2 bad input)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    try:
        scenario = load_scenario(args.scenario)
    except ScenarioError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    print(f"{scenario.name}: {scenario.steps} steps of {scenario.dt} s, "
          f"{len(scenario.obstacles)} obstacles, re-planner Np={scenario.replanner.horizon}, "
          f"tracker Np={scenario.tracker.horizon}")
    return 0
