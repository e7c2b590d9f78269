"""What one Controller step spends in numba kernel calls: each call replayed from Python.

Runs a built-in scenario's closed loop until it is warm, then records every call
the step makes into a numba kernel of rti_mpc (its dispatcher and arguments), and
replays each call many times from Python: the per-call time is the kernel's
compute plus the call's own cost (unboxing its arguments), which is what the
buffer tables (``rti_mpc/_kernels/buffers.py``) cut. The replays rewrite the
buffers with what they already hold (each kernel is called again at the same
point), so the loop's state is not disturbed. Then the step's median over
``--steps`` more samples and its QP time, for scale. Medians are of one sitting:
compare runs only within one.

    python bench/kernel_calls.py [--scenario circle] [--backend daqp] [--steps 1200]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np
from numba.core.registry import CPUDispatcher

import rti_mpc


def _kernel_modules():
    return [m for name, m in list(sys.modules.items())
            if name.startswith("rti_mpc") and m is not None]


def _spy(calls, name, kernel):
    """``kernel`` that records each call into ``calls`` as (name, kernel, args)."""
    def spy(*args):
        calls.append((name, kernel, args))
        return kernel(*args)
    return spy


def record_step(controller, x, t):
    """The kernel calls of one ``controller.step(x, t)``: (name, dispatcher, args) each."""
    calls, patched = [], []
    owners = [(module, vars(module)) for module in _kernel_modules()]
    # the dense backend keeps its condensing kernels as attributes
    owners += [(layer.core.backend, {name: getattr(layer.core.backend, name, None)
                                     for name in ("_condense", "_condensed_gradient")})
               for layer in (controller.replanner, controller.tracker)]
    for owner, attributes in owners:
        for name, value in list(attributes.items()):
            if isinstance(value, CPUDispatcher):
                setattr(owner, name, _spy(calls, name, value))
                patched.append((owner, name, value))
    try:
        controller.step(x, t)
    finally:
        for owner, name, value in patched:
            setattr(owner, name, value)
    return calls


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="circle")
    parser.add_argument("--backend", default="daqp")
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--repeats", type=int, default=3000, help="replays per call")
    args = parser.parse_args()
    scenario = rti_mpc.load_scenario(args.scenario).with_solver(backend=args.backend)
    controller = rti_mpc.Controller.from_scenario(scenario)
    plant = controller.tracker.model
    x = np.array(scenario.initial_state, dtype=float)
    warm = 60
    for n in range(warm):
        x = plant.step(x, controller.step(x, n * scenario.dt), scenario.dt)
    calls = record_step(controller, x, warm * scenario.dt)
    total = 0.0
    print(f"{args.scenario} on {args.backend}: the kernel calls of one step, each replayed "
          f"{args.repeats} times")
    for name, kernel, call_args in calls:
        start = time.perf_counter_ns()
        for _ in range(args.repeats):
            kernel(*call_args)
        per_call = (time.perf_counter_ns() - start) / args.repeats / 1e3
        total += per_call
        print(f"  {name:32s} {per_call:6.2f} us  ({len(call_args)} arguments)")
    print(f"  {len(calls)} calls, {total:.1f} us")
    controller.reset()
    x = np.array(scenario.initial_state, dtype=float)
    times, qp = [], []
    for n in range(args.steps):
        if n and n % scenario.steps == 0:
            controller.reset()
            x = np.array(scenario.initial_state, dtype=float)
        t = (n % scenario.steps) * scenario.dt
        start = time.perf_counter_ns()
        nu = controller.step(x, t)
        if n % scenario.steps:  # the first step of a run is a cold start
            times.append((time.perf_counter_ns() - start) / 1e3)
            info = controller.info
            qp.append((info.replanner.qp_time + info.tracker.qp_time) * 1e6)
        x = plant.step(x, nu, scenario.dt)
    print(f"step median {np.median(times):.1f} us, of which QP {np.median(qp):.1f} us")


if __name__ == "__main__":
    main()
