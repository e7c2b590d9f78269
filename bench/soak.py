"""Soak test: one Controller for many steps in closed loop, watching memory, time and safety.

    python bench/soak.py [--steps 100000] [--scenario circle] [--interval 10000]

Runs one :class:`rti_mpc.Controller` against the Euler plant. For a circle the
time just keeps growing (the reference is periodic; the heading grows without
bound). For a waypoint scenario (the polyline) the run restarts every
``scenario.steps`` steps: ``controller.reset()`` and the vehicle back to its
start, the time back to 0.

Every ``--interval`` steps it prints the resident set size (``/proc/self/statm``),
tracemalloc's current and peak traced memory, the step-time median / p99 / max
of the block, the fallbacks of each layer in the block, the block's mean and
max distance to the reference and its smallest obstacle clearance. At the end it
compares the memory after the first block with the end (KiB and bytes per step),
prints the fallback rate of each layer, and exits with status 1 if any returned
input was ever non-finite or outside the bounds (0 otherwise).

tracemalloc traces every Python allocation and slows the run a little; pass
``--no-tracemalloc`` for step times without it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import sys
import time
import tracemalloc

import numpy as np

import rti_mpc
from rti_mpc.geometry import WaypointReference, pack_obstacles
from rti_mpc.model import euler_step

_PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096


def rss_kib() -> float:
    """Resident set size [KiB] now (``/proc/self/statm``; getrusage's peak elsewhere)."""
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * _PAGE / 1024.0
    except OSError:  # pragma: no cover - not Linux
        return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--steps", type=int, default=100_000, help="closed-loop steps")
    parser.add_argument("--scenario", default="circle",
                        help="built-in scenario name or TOML path (default circle)")
    parser.add_argument("--interval", type=int, default=10_000,
                        help="steps per report block (default 10000)")
    parser.add_argument("--no-tracemalloc", action="store_true",
                        help="do not trace Python allocations")
    parser.add_argument("--json", metavar="PATH", help="also write the figures as JSON")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.interval < 1:
        parser.error("--steps and --interval must be >= 1")

    scenario = rti_mpc.load_scenario(args.scenario)
    restart = isinstance(scenario.reference, WaypointReference)
    controller = rti_mpc.Controller.from_scenario(scenario)
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    upper = scenario.limits.upper
    dt = scenario.dt
    start = np.asarray(scenario.initial_state, dtype=float)
    reference = scenario.reference

    # every buffer the loop writes is allocated before tracing starts, and written once
    # so that its pages are resident already (np.zeros maps pages lazily: filling them
    # during the run would read as ~18 B/step of RSS growth)
    n_total = args.steps
    step_ns = np.full(n_total, -1, dtype=np.int64)
    rp_fallback = np.ones(n_total, dtype=bool)
    tk_fallback = np.ones(n_total, dtype=bool)
    track_err = np.full(n_total, math.nan)
    clearance = np.full(n_total, math.inf)
    eta = start.copy()
    bad_steps: list[tuple[int, list[float], str]] = []
    blocks: list[dict] = []

    # warm the numba kernels and OSQP once outside the measurement
    warm = rti_mpc.Controller.from_scenario(scenario)
    warm.step(start, 0.0)
    del warm

    mode = f"restart every {scenario.steps} steps" if restart else "time keeps growing"
    print(f"soak: scenario {scenario.name!r} ({mode}), "
          f"{n_total} steps, report every {args.interval}, tracemalloc "
          f"{'off' if args.no_tracemalloc else 'on'}")
    print(f"{'steps':>8} {'RSS KiB':>10} {'traced KiB':>11} {'peak KiB':>9} "
          f"{'med us':>7} {'p99 us':>7} {'max us':>8} {'rp fb':>6} {'tk fb':>6} "
          f"{'err mean':>9} {'err max':>8} {'min clr':>8} {'|psi|':>9}")
    if not args.no_tracemalloc:
        tracemalloc.start()
    rss_start = rss_kib()
    wall = time.perf_counter()
    local = 0
    block_start = 0
    for n in range(n_total):
        if restart and local == scenario.steps:
            controller.reset()
            eta[:] = start
            local = 0
        t = local * dt
        t0 = time.perf_counter_ns()
        nu = controller.step(eta, t)
        step_ns[n] = time.perf_counter_ns() - t0
        info = controller.info
        rp_fallback[n] = info.replanner.fallback
        tk_fallback[n] = info.tracker.fallback
        if not (math.isfinite(nu[0]) and math.isfinite(nu[1]) and math.isfinite(nu[2])):
            bad_steps.append((n, nu.tolist(), "non-finite"))
        elif abs(nu[0]) > upper[0] or abs(nu[1]) > upper[1] or abs(nu[2]) > upper[2]:
            bad_steps.append((n, nu.tolist(), "outside bounds"))
        eta = euler_step(eta, nu, dt)
        local += 1
        ref = reference.evaluate(local * dt)
        track_err[n] = math.hypot(eta[0] - ref[0], eta[1] - ref[1])
        if packed.count:
            clearance[n] = packed.nearest(eta)[1].min()

        if (n + 1) % args.interval == 0 or n + 1 == n_total:
            sl = slice(block_start, n + 1)
            times_us = step_ns[sl] / 1e3
            current, peak = tracemalloc.get_traced_memory() if tracemalloc.is_tracing() else (0, 0)
            block = dict(
                steps=n + 1, rss_kib=rss_kib(), traced_kib=current / 1024, traced_peak_kib=peak / 1024,
                median_us=float(np.median(times_us)), p99_us=float(np.percentile(times_us, 99)),
                max_us=float(times_us.max()), rp_fallbacks=int(rp_fallback[sl].sum()),
                tk_fallbacks=int(tk_fallback[sl].sum()), err_mean=float(track_err[sl].mean()),
                err_max=float(track_err[sl].max()), min_clearance=float(clearance[sl].min()),
                abs_psi=float(abs(eta[2])),
            )
            blocks.append(block)
            print(f"{block['steps']:>8} {block['rss_kib']:>10.0f} {block['traced_kib']:>11.1f} "
                  f"{block['traced_peak_kib']:>9.1f} {block['median_us']:>7.0f} {block['p99_us']:>7.0f} "
                  f"{block['max_us']:>8.0f} {block['rp_fallbacks']:>6} {block['tk_fallbacks']:>6} "
                  f"{block['err_mean']:>9.4f} {block['err_max']:>8.4f} {block['min_clearance']:>8.4f} "
                  f"{block['abs_psi']:>9.1f}", flush=True)
            block_start = n + 1
    wall = time.perf_counter() - wall
    tracer_kib = 0.0
    if tracemalloc.is_tracing():
        tracer_kib = tracemalloc.get_tracemalloc_memory() / 1024
        tracemalloc.stop()

    first, last = blocks[0], blocks[-1]
    span = last["steps"] - first["steps"]
    rss_growth = last["rss_kib"] - first["rss_kib"]
    traced_growth = last["traced_kib"] - first["traced_kib"]
    per_step = (rss_growth * 1024 / span) if span else 0.0
    traced_per_step = (traced_growth * 1024 / span) if span else 0.0
    # allocator noise is a few pages; a leak of even 8 bytes per step is 0.8 MB per 1e5 steps
    grows = span > 0 and (rss_growth > 1024 or traced_growth > 64)
    rp_rate = rp_fallback.mean()
    tk_rate = tk_fallback.mean()
    all_us = step_ns / 1e3
    print()
    print(f"wall time {wall:.1f} s for {n_total} steps ({wall / n_total * 1e6:.0f} us per loop "
          f"iteration incl. plant and bookkeeping)")
    print(f"RSS at start of loop {rss_start:.0f} KiB, after {first['steps']} steps "
          f"{first['rss_kib']:.0f} KiB, at the end {last['rss_kib']:.0f} KiB")
    print(f"memory growth from step {first['steps']} to {last['steps']}: RSS {rss_growth:+.0f} KiB "
          f"({per_step:+.3f} B/step), traced {traced_growth:+.1f} KiB ({traced_per_step:+.4f} B/step)"
          f" -> {'GROWS' if grows else 'no growth'}")
    if tracer_kib:
        print(f"(tracemalloc's own bookkeeping at the end: {tracer_kib:.0f} KiB, part of the RSS)")
    print(f"fallback rate: replanner {rp_rate:.4%} ({int(rp_fallback.sum())}), "
          f"tracker {tk_rate:.4%} ({int(tk_fallback.sum())})")
    print(f"step time over the run: median {np.median(all_us):.0f} us, p99 "
          f"{np.percentile(all_us, 99):.0f} us, max {all_us.max():.0f} us")
    print(f"NaN or bound violations: {len(bad_steps)}"
          + (f" (first at step {bad_steps[0][0]}: {bad_steps[0][2]} {bad_steps[0][1]})"
             if bad_steps else ""))
    if args.json:
        with open(args.json, "w") as handle:
            json.dump(dict(scenario=scenario.name, steps=n_total, blocks=blocks,
                           rss_growth_kib=rss_growth, rss_growth_bytes_per_step=per_step,
                           traced_growth_kib=traced_growth, grows=grows,
                           replanner_fallback_rate=float(rp_rate),
                           tracker_fallback_rate=float(tk_rate),
                           violations=len(bad_steps), wall_s=wall), handle, indent=2)
    return 1 if bad_steps else 0


if __name__ == "__main__":
    sys.exit(main())
