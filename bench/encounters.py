"""Issue 12's encounter scenes: the library, the library without prediction, a converged NMPC.

For every scene of ``tests/encounter_scenes.py`` (a vessel crossing from starboard,
head-on, overtaking a slower one, a diver drifting across, a vessel revealed late
behind a corner by the sensor range, two controlled vehicles head-on) it runs three
closed loops on the same kinematic Euler plant: rti_mpc's Controller given each
obstacle's velocity, the same given velocity zero (frozen where it is now), and the
re-planner's NLP solved to convergence by SciPy SLSQP each sample (independent code:
``tests/reference_nlp.py``). Writes ``bench/results/encounters.md`` and ``.json``:
smallest clearance, passing side, RMS distance from the NMPC loop's path.

    python bench/encounters.py [--recorded] [--out DIR]

``--recorded`` takes the NMPC loops from ``tests/data/encounters_nmpc.npz`` (what
``tests/data/record_encounters.py`` wrote) instead of running SLSQP (minutes).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]  # this checkout's rti_mpc and the scenes

import encounter_scenes as E  # noqa: E402

LABELS = {"library": "rti_mpc (predicted)", "static": "rti_mpc, obstacles frozen",
          "nmpc": "converged NMPC (SLSQP)"}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--recorded", action="store_true",
                        help="NMPC loops from tests/data/encounters_nmpc.npz")
    parser.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    args = parser.parse_args(argv)
    recorded = np.load(ROOT / "tests" / "data" / "encounters_nmpc.npz") if args.recorded else None
    rows = {}
    for scene in E.SCENES:
        loops = {loop: E.run(scene, loop) for loop in ("library", "static")}
        if recorded is None:
            loops["nmpc"] = E.run(scene, "nmpc")
        else:
            loops["nmpc"] = E.Run(scene, "nmpc", recorded[f"{scene.name}_states"],
                                  int(recorded[f"{scene.name}_failures"]),
                                  int(recorded[f"{scene.name}_stalled"]))
        rows[scene.name] = E.summary(loops)
        print(scene.name, {k: (round(v["min_clearance"], 3), v["sides"])
                           for k, v in rows[scene.name].items()}, flush=True)
    source = "; NMPC loops as tests/data/record_encounters.py recorded them" if args.recorded else ""
    lines = [
        "# Encounter scenes (issue 12)",
        "",
        f"`python bench/encounters.py{' --recorded' if args.recorded else ''}`; "
        f"{os.cpu_count()}-core {platform.machine()} {platform.system()}, Python "
        f"{platform.python_version()}{source}. "
        f"Kinematic Euler plant, dt {E.DT} s, horizons {E.HORIZON} / {E.CONTROL_HORIZON}, "
        f"limits {E.LIMITS.upper.tolist()}, hull {E.HULL} m, `pass_side = \"starboard\"`, "
        "otherwise the library's defaults (see `tests/encounter_scenes.py`).",
        "",
        "Clearance: the smallest distance [m] between a vehicle and an obstacle's inflated "
        "disc over the run (negative: a collision). Side: where the nearest obstacle was at "
        "the closest approach, seen along the reference's course (two vehicles: A, B). "
        "RMS: the RMS distance [m] of the path from the NMPC loop's path at the same times. "
        "NMPC samples: SLSQP without a feasible point (shifted inputs applied) / stalled "
        "line search at a feasible point (applied).",
        "",
        "| scene | " + " | ".join(f"{LABELS[k]}: clearance, side, RMS" for k in E.LOOPS)
        + " | NMPC samples infeasible / stalled |",
        "|---|" + "---|" * (len(E.LOOPS) + 1),
    ]
    for scene in E.SCENES:
        row = rows[scene.name]
        cells = [f"{row[k]['min_clearance']:.3f}, {'/'.join(row[k]['sides'])}, "
                 f"{row[k]['rms_vs_nmpc']:.3f}" for k in E.LOOPS]
        lines.append(f"| {scene.name}: {scene.description} | " + " | ".join(cells)
                     + f" | {row['nmpc']['failures']} / {row['nmpc']['stalled']} of "
                     f"{scene.steps * len(scene.vehicles)} |")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "encounters.md").write_text("\n".join(lines) + "\n")
    (args.out / "encounters.json").write_text(json.dumps(rows, indent=2))
    print(f"wrote {args.out / 'encounters.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
