"""The stall detector: flags a vehicle held in place while its reference moves on."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import rti_mpc
from rti_mpc import (
    Controller,
    Limits,
    ReplannerSettings,
    SegmentObstacle,
    SolverSettings,
    TrackerSettings,
)
from rti_mpc.model import euler_step


def _run(controller, start, dt, steps):
    x = np.array(start, dtype=float)
    flags = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        for n in range(steps):
            nu = controller.step(x, n * dt)
            flags.append(controller.info.stalled)
            x = euler_step(x, nu, dt)
    stall_warnings = [w for w in caught if "stalled" in str(w.message)]
    return np.array(flags), stall_warnings, x


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
@pytest.mark.parametrize("every", [1, 3])
def test_a_wall_square_across_the_path_is_reported_as_a_stall_once(every, backend):
    # the documented trap: a segment square across the path is a local minimum; with the
    # re-planner at every 3rd sample the detector compares at the re-plans (DAQP at every
    # sample: the fused feedback)
    reference = rti_mpc.WaypointReference(((0.0, 0.0), (20.0, 0.0)), (0.0, 20.0))
    limits = Limits(2.0, 2.0, 1.0)
    solver = SolverSettings(backend=backend)
    controller = Controller(
        reference, [SegmentObstacle((5.0, -3.0), (5.0, 3.0))],
        replanner=ReplannerSettings(limits=limits, dt=0.05 * every, solver=solver),
        tracker=TrackerSettings(limits=limits, solver=solver), vehicle_radius=0.2,
    )
    flags, caught, x = _run(controller, [0.0, 0.0, 0.0], 0.05, 300)
    assert (controller._fused is not None) == (backend == "daqp" and every == 1)
    assert x[0] < 5.0  # held in front of the wall
    assert flags[-1] and flags.sum() > 50
    assert len(caught) == 1
    assert "draw it oblique" in str(caught[0].message)
    assert caught[0].filename == __file__  # where the step was called


@pytest.mark.parametrize("name", ["circle", "polyline"])
def test_the_built_ins_never_stall(name):
    scenario = rti_mpc.load_scenario(name)
    flags, caught, _ = _run(Controller.from_scenario(scenario), scenario.initial_state,
                            scenario.dt, scenario.steps)
    assert not flags.any() and not caught


def test_a_vehicle_parked_at_its_goal_is_not_stalled():
    reference = rti_mpc.WaypointReference(((0.0, 0.0), (2.0, 0.0)), (0.0, 2.0))
    flags, caught, x = _run(Controller(reference), [0.0, 0.0, 0.0], 0.05, 200)
    assert abs(x[0] - 2.0) < 0.05
    assert not flags.any() and not caught


def test_reset_clears_the_stall_flag():
    reference = rti_mpc.WaypointReference(((0.0, 0.0), (20.0, 0.0)), (0.0, 20.0))
    limits = Limits(2.0, 2.0, 1.0)
    controller = Controller(
        reference, [SegmentObstacle((5.0, -3.0), (5.0, 3.0))],
        replanner=ReplannerSettings(limits=limits), tracker=TrackerSettings(limits=limits),
    )
    flags, _, _ = _run(controller, [0.0, 0.0, 0.0], 0.05, 200)
    assert flags[-1]
    controller.reset()
    assert not controller.info.stalled
