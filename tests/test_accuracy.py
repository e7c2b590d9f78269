"""How far the default backend's inputs are from the exactly solved QP, on the built-ins.

After every step the very QP the backend solved (same linearisation point, same
weights) is solved again exactly by DAQP, and the first free inputs are compared,
normalised by the input bounds. The adaptive damping is switched off, because it
changes the Levenberg-Marquardt weights right after each solve.

Measured at the default settings (OSQP, eps 1e-4, unit scaling, no equilibration,
relaxation 1.5, 2-core VM, 2026-12-21): median 1.0e-4 to 1.7e-3 (re-planner) and 1.6e-2 to
2.7e-2 (tracker) of the bound; 98th percentile 9-11 % (re-planner) and 9-12 % (tracker); the
largest single step 38 % (re-planner, circle, beside an obstacle; the tracker's 37 %, polyline).
At OSQP's own relaxation (1.6, the default until then): medians 1.5e-4 to 8e-4 and 1.2e-2 to
2.4e-2, 98th percentiles 11-12 % and 8-10 %, the largest single step 85 % (re-planner,
circle, the yaw rate beside an obstacle). With OSQP's 10 equilibration
passes too (the default before that): medians 1.2e-4 to 1.7e-3 and 1.3e-2 to 2.5e-2, 98th
percentiles 7-10 % and 10-12 %, the largest step 30 %. In SI units with 10 passes
(``unit_scaling = False``, the first release) the same runs gave medians 1e-4 to 1e-3 and 8e-3 to 1e-2, 98th
percentiles 1-5 % and 4-10 %: the unit-free QP is the slightly less accurate one on the
built-ins. The bounds below hold these with a margin and fail if OSQP's accuracy
degrades; DAQP is exact (it is the reference here) and is the backend to pick where
this matters.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import rti_mpc
from rti_mpc.backends import SolverStatus
from rti_mpc.model import euler_step

# (median, 98th percentile) of |w - w_exact| / bound, per layer
BOUNDS = {"replanner": (5e-3, 0.15), "tracker": (0.05, 0.2)}


def _errors(name):
    scenario = rti_mpc.load_scenario(name)
    undamped = dict(damping=(0.0, 0.0, 0.0))
    scenario = dataclasses.replace(
        scenario, replanner=dataclasses.replace(scenario.replanner, **undamped),
        tracker=dataclasses.replace(scenario.tracker, **undamped))
    controller = rti_mpc.Controller.from_scenario(scenario)
    x = np.array(scenario.initial_state, dtype=float)
    errors = {"replanner": [], "tracker": []}
    for n in range(scenario.steps):
        nu = controller.step(x, n * scenario.dt).copy()
        for layer in errors:
            core = getattr(controller, layer).core
            if core.info.rescued or core.info.fallback:
                continue
            solved_w, solved_z = core.qp.w.copy(), core.qp.z.copy()
            core.qp.z[:] = core._z_lin  # the linearisation point the QP was built at
            core.rescue.prepare()
            assert core.rescue.feedback(True) is SolverStatus.SOLVED
            errors[layer].append(np.max(np.abs(solved_w - core.qp.w) / core.qp.u_upper))
            core.qp.z[:] = solved_z
        x = euler_step(x, nu, scenario.dt)
    return {layer: np.array(values) for layer, values in errors.items()}


@pytest.mark.parametrize("name", ["circle", "polyline"])
def test_default_backend_inputs_are_within_the_documented_accuracy(name):
    errors = _errors(name)
    for layer, (median, p98) in BOUNDS.items():
        e = errors[layer]
        assert e.size > 0.9 * rti_mpc.load_scenario(name).steps
        assert np.median(e) <= median, (layer, np.median(e))
        assert np.percentile(e, 98) <= p98, (layer, np.percentile(e, 98))
