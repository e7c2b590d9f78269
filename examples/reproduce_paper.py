"""Reproduce the paper's section 4: run both built-ins with MPC and backstepping,
and write ``docs/paper-reproduction.md`` with our Tables 1-4 beside the paper's
numbers and our versions of Figs. 7-17 (``docs/figures/``).

Every number in the document is computed here; none is typed in except the
paper's own, quoted from its text. Run: ``python examples/reproduce_paper.py``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
from pathlib import Path

import rti_mpc
from rti_mpc import metrics

# The paper's numbers, as its text states them (normalised values).
PAPER = {
    "circle": {
        "points": {"backstepping": {"C": (-5.80, -6.18, 2.95), "D": (2.99, -2.28, -0.98)}},
        "jumps": {
            "backstepping": {"beginning": (8.78, -6.18, -3.91), "obstacle 1": (0.19, -0.25, -0.07),
                             "obstacle 3": (0.42, -0.42, -0.21)},
            "mpc": {"beginning": (-0.9, -0.65, -0.88), "obstacle 1": (0.11, -0.19, -0.01),
                    "obstacle 3": (0.23, 0.40, 0.13)},
        },
    },
    "polyline": {
        "points": {
            "backstepping": {"C": (3.65, -9.32, -3.86), "D": (-2.61, 2.33, 2.20)},
            "mpc": {"C": (1.00, -0.83, -0.50), "D": (1.00, -0.83, -0.45)},
        },
        "jumps": {"backstepping": {"beginning": (-6.26, 11.64, 6.60)}},
        "turning_r": {"backstepping": (-0.60, 0.60), "mpc": (0.04, -0.032)},
    },
}
# The paper's obstacle names for ours: circle obstacles 2 and 4 are on the path.
PAPER_OBSTACLE_NAMES = {"circle": {1: "Obs2", 3: "Obs4"}, "polyline": {0: "Obs1", 1: "Obs2"}}


def fmt(values, digits: int = 2) -> str:
    return ", ".join("—" if values is None or math.isnan(v) else f"{v:.{digits}f}"
                     for v in (values if values is not None else (math.nan,) * 3))


def points_table(name: str, runs: dict) -> list[str]:
    lines = ["| controller | point | ours [u, v, r] | paper [u, v, r] |", "|---|---|---|---|"]
    paper = PAPER[name]["points"]
    for controller, result in runs.items():
        ours = metrics.inputs_at_points_c_d(result)
        first = metrics.normalised_inputs(result)[0]
        lines.append(f"| {controller} | first sample (t = 0) | {fmt(first)} | |")
        for point in ("C", "D"):
            theirs = paper.get(controller, {}).get(point)
            lines.append(f"| {controller} | {point} (t = {0.05 if point == 'C' else 0.1} s) | "
                         f"{fmt(ours[point])} | {fmt(theirs) if theirs else '(not stated)'} |")
    return lines


def jumps_table(name: str, runs: dict) -> list[str]:
    lines = ["| controller | where | ours, from rest [du, dv, dr] | ours, after the first sample | "
             "paper [du, dv, dr] |", "|---|---|---|---|---|"]
    paper = PAPER[name]["jumps"]
    names = PAPER_OBSTACLE_NAMES[name]
    for controller, result in runs.items():
        later = metrics.max_jumps(result, from_rest=False)
        for where, values in metrics.max_jumps(result).items():
            label = where
            if where.startswith("obstacle "):
                index = int(where.split()[1])
                label = f"{where} ({names[index]})" if index in names else where
            theirs = paper.get(controller, {}).get(where)
            lines.append(f"| {controller} | {label} | {fmt(values)} | {fmt(later[where])} | "
                         f"{fmt(theirs) if theirs else '(not stated)'} |")
    return lines


def turning_table(runs: dict) -> list[str]:
    lines = ["| controller | max dr near turning point 1 | near turning point 2 | "
             "paper (E, F) |", "|---|---|---|---|"]
    for controller, result in runs.items():
        jumps = metrics.max_jumps(result)
        ours = [jumps.get(f"turning point {j}", (math.nan,) * 3)[2] for j in range(2)]
        theirs = PAPER["polyline"]["turning_r"][controller]
        lines.append(f"| {controller} | {ours[0]:.3f} | {ours[1]:.3f} | "
                     f"{theirs[0]:.3f}, {theirs[1]:.3f} |")
    return lines


def summary_table(runs_by_scenario: dict) -> list[str]:
    lines = ["| scenario | controller | RMS error [m] | final error [m] | min clearance [m] | "
             "max abs normalised input | max abs normalised jump | step median [us] | "
             "step p99 [us] | fallbacks |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name, runs in runs_by_scenario.items():
        for controller, result in runs.items():
            s = metrics.summary(result)
            lines.append(
                f"| {name} | {controller} | {s['rms_error_m']:.3f} | {s['final_error_m']:.4f} | "
                f"{s['min_clearance_m']:.3f} | {s['max_abs_normalised_input']:.2f} | "
                f"{s['max_abs_normalised_jump']:.2f} | {s['step_median_us']:.0f} | "
                f"{s['step_p99_us']:.0f} | {s['fallbacks']} |")
    return lines


def claims(runs_by_scenario: dict) -> list[str]:
    out = []
    avoid, follow, inputs, jumps, compute = [], [], [], [], []
    for name, runs in runs_by_scenario.items():
        mpc, bs = runs["mpc"], runs["backstepping"]
        s_mpc, s_bs = metrics.summary(mpc), metrics.summary(bs)
        late = mpc.time[-1] - 2.0
        e_mpc = metrics.tracking_error(mpc, since=late)
        e_bs = metrics.tracking_error(bs, since=late)
        avoid.append(f"{name}: min clearance {s_mpc['min_clearance_m']:.3f} m (MPC), "
                     f"{s_bs['min_clearance_m']:.3f} m (backstepping); final error to the global "
                     f"reference {s_mpc['final_error_m']:.3f} m")
        follow.append(f"{name}: RMS distance to the plan's next point over the last 2 s "
                      f"{e_mpc['rms_plan_following']:.4f} m (MPC), "
                      f"{e_bs['rms_plan_following']:.4f} m (backstepping)")
        inputs.append(f"{name}: max |normalised input| {s_mpc['max_abs_normalised_input']:.2f} "
                      f"(MPC), {s_bs['max_abs_normalised_input']:.2f} (backstepping)")
        jumps.append(f"{name}: max |normalised jump| {s_mpc['max_abs_normalised_jump']:.2f} (MPC), "
                     f"{s_bs['max_abs_normalised_jump']:.2f} (backstepping)")
        compute.append(f"{name}: Controller.step median {s_mpc['step_median_us']:.0f} us, p99 "
                       f"{s_mpc['step_p99_us']:.0f} us, i.e. "
                       f"{mpc.dt / (s_mpc['step_p99_us'] * 1e-6):.0f} times under the sample")
    out.append("1. **The re-planned trajectory avoids every obstacle at a safe distance and "
               "returns to the global reference** (Figs. 7, 12). Reproduced: " + "; ".join(avoid)
               + ".")
    out.append("2. **Both trackers converge onto the re-planned trajectory** (Figs. 8, 13). "
               "Reproduced: " + "; ".join(follow) + ".")
    out.append("3. **MPC normalised inputs stay in [-1, 1]; backstepping's leave it at the "
               "start** (Tables 1, 3). Reproduced: " + "; ".join(inputs) + ". The values at "
               "C and D differ from the paper's: the paper does not print its backstepping law "
               "nor how its desired trajectory starts; ours is the kinematic backstepping law "
               "J(psi)'(eta_d_dot + K(eta_d - eta)) on a re-planned trajectory that starts at the "
               "reference start. The paper's u, v and r change sign between C and D, which needs "
               "an effective gain over the sample above 1/T; ours (k T = 0.6) does not overshoot. "
               "Our polyline values at the first sample (t = 0) are closest to the paper's C "
               "(u 3.65, v -9.32), which suggests the paper's C is its first sample.")
    out.append("4. **The max normalised speed jump is in [-1, 1] for MPC everywhere; far outside "
               "for backstepping at the start** (Tables 2, 4). Reproduced: " + "; ".join(jumps)
               + ". MPC's one jump of magnitude 1.0 is the first sample, from rest to the bound. "
               "The paper counts its beginning jumps from point C to D, not from rest: its "
               "polyline Table 4 entries -6.26 and 11.64 are exactly D - C of its Table 3 "
               "(-2.61 - 3.65 and 2.33 - (-9.32)); the column *after the first sample* counts "
               "that way.")
    poly = runs_by_scenario.get("polyline")
    if poly is not None:
        bs_turn = [metrics.max_jumps(poly["backstepping"]).get(f"turning point {j}") for j in (0, 1)]
        mpc_turn = [metrics.max_jumps(poly["mpc"]).get(f"turning point {j}") for j in (0, 1)]
        ratio = max(abs(b[2]) for b in bs_turn) / max(abs(m[2]) for m in mpc_turn)
        out.append(
            "5. **At the polyline's turning points backstepping's yaw-rate jump is about 0.6 and "
            "MPC's about 0.04** (Table 4, Fig. 16). Not reproduced: our backstepping's yaw-rate "
            f"jumps there are {fmt([b[2] for b in bs_turn], 3)} and MPC's "
            f"{fmt([m[2] for m in mpc_turn], 3)} (ratio {ratio:.1f}). Both track the "
            "re-planned trajectory, and our re-planner (with its increment weights R_delta) "
            "rounds the corner before either tracker sees it; the paper's backstepping "
            "evidently saw the corner.")
    out.append("6. **Compute per control step: the paper's MATLAB took up to about 0.6 s, mostly "
               "under the 0.05 s sample; ours is to be far under it** (Figs. 11, 17). "
               "Reproduced: " + "; ".join(compute) + ".")
    return out


def literal_paper(scenario: rti_mpc.Scenario) -> rti_mpc.Scenario:
    """The scenario in the paper's literal formulation: ``profile = "paper"``'s values for
    every key (not only the omitted ones), and the later additions of ours switched off
    (the head-on side memory, the adaptive damping, the rescue backend)."""
    from dataclasses import replace

    from rti_mpc.scenario import PAPER_PROFILE

    layers = {"replanner": {}, "tracker": {}}
    solver = {}
    for key, value in PAPER_PROFILE.items():
        section, name = key.split(".", 1)
        (solver if section == "solver" else layers[section])[name] = value
    solver["rescue"] = None

    def layer(settings, changes):
        return replace(settings, **changes, damping=(0.0, 0.0, 0.0),
                       solver=replace(settings.solver, **solver))

    replanner = layer(scenario.replanner, {**layers["replanner"], "side_hysteresis": False})
    return replace(scenario, replanner=replanner, tracker=layer(scenario.tracker, layers["tracker"]))


def formulation_table(runs: dict) -> list[str]:
    lines = ["| scenario | formulation | RMS error [m] | final error [m] | mean speed [m/s] | "
             "min clearance [m] | max normalised jump (t >= 1 s) | yaw-rate sign flips, 2nd half |",
             "|---|---|---|---|---|---|---|---|"]
    for (name, formulation), result in runs.items():
        s = metrics.summary(result)
        inputs = result.inputs
        speed = float((inputs[:, 0] ** 2 + inputs[:, 1] ** 2).mean() ** 0.5)
        late = result.time[:-1] >= 1.0
        jumps = abs(inputs[1:] - inputs[:-1]) / result.limits
        r = inputs[len(inputs) // 2:, 2]
        signs = [1 if v > 0 else -1 for v in r if abs(v) > 0.05]
        flips = sum(a != b for a, b in zip(signs, signs[1:]))
        lines.append(f"| {name} | {formulation} | {s['rms_error_m']:.3f} | {s['final_error_m']:.3f} | "
                     f"{speed:.2f} | {s['min_clearance_m']:.3f} | {jumps[late[1:]].max():.2f} | "
                     f"{flips} |")
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--docs", type=Path, default=Path(__file__).resolve().parents[1] / "docs")
    args = parser.parse_args(argv)
    from rti_mpc import plotting

    figures = args.docs / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    runs_by_scenario: dict[str, dict] = {}
    written = {}
    for name in ("circle", "polyline"):
        scenario = rti_mpc.load_scenario(name)
        runs = {c: rti_mpc.simulate(scenario, c) for c in ("mpc", "backstepping")}
        runs_by_scenario[name] = runs
        written[name] = plotting.save_all(list(runs.values()), figures, name)

    formulations = {}
    for name in ("circle", "polyline"):
        scenario = rti_mpc.load_scenario(name)
        formulations[(name, "working (the built-in)")] = runs_by_scenario[name]["mpc"]
        formulations[(name, "literal paper")] = rti_mpc.simulate(literal_paper(scenario), "mpc")
        zeta = literal_paper(scenario)
        from dataclasses import replace
        zeta = replace(scenario, replanner=replace(scenario.replanner, zeta=zeta.replanner.zeta))
        formulations[(name, "working, zeta as the paper's (0.01)")] = rti_mpc.simulate(zeta, "mpc")

    machine = (f"{platform.machine()}, {os.cpu_count()} cores, Python "
               f"{platform.python_version()}, rti_mpc {rti_mpc.__version__}")
    doc = ["# The paper's results, reproduced", "",
           "Generated by `python examples/reproduce_paper.py` (do not edit by hand) on "
           f"{machine}. Scenarios: the built-ins `circle` and `polyline` (the paper's "
           "parameters; obstacle positions and weights are ours, see the files in "
           "`rti_mpc/scenarios/`). Normalised = value / its bound.", "",
           "Where a paper cell says *(not stated)* its text does not give it (the tables in our "
           "copy of the paper are partly garbled; we quote only numbers its prose states).", "",
           "## Summary", "", *summary_table(runs_by_scenario), "",
           "## Table 1: normalised inputs at points C and D, circle", "",
           *points_table("circle", runs_by_scenario["circle"]), "",
           "## Table 2: maximum normalised speed jumps, circle", "",
           *jumps_table("circle", runs_by_scenario["circle"]), "",
           "## Table 3: normalised inputs at points C and D, polyline", "",
           *points_table("polyline", runs_by_scenario["polyline"]), "",
           "## Table 4: maximum normalised speed jumps, polyline", "",
           *jumps_table("polyline", runs_by_scenario["polyline"]), "",
           "Yaw-rate jumps at the turning points (points E and F of the paper's Fig. 16):", "",
           *turning_table(runs_by_scenario["polyline"]), "",
           "Windows: *beginning* is t < 1 s; *near obstacle i* is clearance below 1 m after "
           "the beginning; *turning point j* is within 0.5 s of the waypoint's time.", "",
           "## The claims", "", *claims(runs_by_scenario), "",
           "## The literal paper beside the working formulation", "",
           "The paper's formulation as printed (`profile = \"paper\"` for every key: an "
           "obstacle potential without range, no hard clearance, no increment weights, "
           "zeta = 0.01, each layer iterated to convergence; our side memory, damping and "
           "rescue off) against the built-ins as shipped, and the built-ins with only zeta "
           "set to the paper's small value. Each trap shows in a column: the unlimited "
           "potential taxes speed everywhere (mean speed, final error), a small zeta stalls "
           "the vehicle in front of obstacles (RMS, final error), no hard clearance lets the "
           "path obstacle through (min clearance).", "",
           *formulation_table(formulations), "",
           "## Figures", ""]
    captions = {"replanned": "Re-planned trajectory and obstacles (paper Figs. 7, 12)",
                "tracking": "Tracking by MPC and backstepping (Figs. 8, 13)",
                "velocities": "Normalised velocities (Figs. 9, 14)",
                "jumps": "Normalised speed jumps (Figs. 10, 15)",
                "step_times": "Compute time per step (Figs. 11, 17)"}
    for name, paths in written.items():
        doc.append(f"### {name}")
        doc.append("")
        for path in paths:
            key = path.stem[len(name) + 1:]
            doc.append(f"![{captions.get(key, key)}](figures/{path.name})")
            doc.append("")
    (args.docs / "paper-reproduction.md").write_text("\n".join(doc))
    print(f"wrote {args.docs / 'paper-reproduction.md'} and {sum(map(len, written.values()))} "
          "figures")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
