"""Constructors and the scenario loader refuse bad values with a ValueError naming them."""

from __future__ import annotations

import math
from importlib import resources

import numpy as np
import pytest

import rti_mpc
from rti_mpc import (
    CircleObstacle,
    CircleReference,
    Controller,
    PointObstacle,
    ScenarioError,
    SegmentObstacle,
    WaypointReference,
)

CIRCLE = CircleReference(10.0, 0.5)


@pytest.mark.parametrize(
    "build, key",
    [
        (lambda: CircleReference("10", 0.5), "CircleReference.radius"),
        (lambda: CircleReference(True, 0.5), "CircleReference.radius"),
        (lambda: CircleReference(10.0, math.nan), "CircleReference.omega"),
        (lambda: CircleReference(10.0, 0.0), "CircleReference.omega"),
        (lambda: CircleReference(10.0, 0.5, psi0="0"), "CircleReference.psi0"),
        (lambda: CircleReference(10.0, 0.5, goal=3.0), "CircleReference.goal"),
        (lambda: CircleReference(10.0, 0.5, goal=("a", "b", "c")), "CircleReference.goal"),
        (lambda: CircleReference(10.0, 0.5, goal=(1.0, 2.0)), "CircleReference.goal"),
        (lambda: WaypointReference(((0, 0), (1, 0)), (0, 1), goal=(0, 0, math.inf)),
         "WaypointReference.goal"),
        (lambda: CircleObstacle((0, 0), "1"), "CircleObstacle.radius"),
        (lambda: CircleObstacle((0, 0), -1.0), "CircleObstacle.radius"),
        (lambda: PointObstacle((0, math.nan)), "PointObstacle.position"),
        (lambda: SegmentObstacle((0, 0), (1,)), "SegmentObstacle.end"),
        (lambda: Controller("circle"), "reference"),
        (lambda: Controller(CIRCLE, None), "obstacles"),
        (lambda: Controller(CIRCLE, PointObstacle((1, 1))), "obstacles"),
        (lambda: Controller(CIRCLE, ["not an obstacle"]), "obstacles[0]"),
        (lambda: Controller(CIRCLE, vehicle_radius="0.3"), "vehicle_radius"),
        (lambda: Controller(CIRCLE, vehicle_radius=-0.1), "vehicle_radius"),
    ],
)
def test_constructor_refuses_naming_the_field(build, key):
    with pytest.raises(ValueError) as error:
        build()
    assert str(error.value).startswith(key + ":"), str(error.value)


@pytest.mark.parametrize("index", ["0", True, -1, 1, 0.0])
def test_set_obstacle_active_refuses_a_bad_index(index):
    controller = Controller(CIRCLE, [PointObstacle((1.0, 1.0))])
    with pytest.raises(ValueError, match=r"^index: "):
        controller.set_obstacle_active(index, True)


def _write(tmp_path, text: str):
    base = (resources.files("rti_mpc") / "scenarios" / "polyline.toml").read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text(base))
    return path


@pytest.mark.parametrize(
    "edit, key",
    [
        (lambda t: t.replace("dt = 0.05", "dt = " + "9" * 400), "dt"),
        (lambda t: t.replace("u = 3.0", "u = " + "9" * 400), "limits.u"),
        (lambda t: t.replace("steps = 300", "steps = " + "9" * 30), "steps"),
        (lambda t: t.replace("horizon = 8", "horizon = 100000", 1), "replanner.horizon"),
    ],
    ids=["huge-dt", "huge-bound", "huge-steps", "huge-horizon"],
)
def test_loader_refuses_huge_numbers_naming_the_key(tmp_path, edit, key):
    path = _write(tmp_path, edit)
    with pytest.raises(ScenarioError) as error:
        rti_mpc.load_scenario(path)
    assert error.value.key == key
    assert str(path) in str(error.value)


def test_layer_inputs_must_be_real_numbers():
    controller = Controller(CIRCLE)
    for eta in (["1", "2", "3"], [True, False, True], np.array([1 + 1j, 0, 0])):
        with pytest.raises(ValueError, match=r"^eta: expected three real numbers"):
            controller.step(eta, 0.0)
    for t in ("3", True, 1j):
        with pytest.raises(ValueError, match=r"^t: expected a number of seconds"):
            controller.step([0.0, -5.0, 0.0], t)
    replanner = controller.replanner
    with pytest.raises(ValueError, match=r"^t: "):
        replanner.step([0.0, -5.0, 0.0], math.nan, np.zeros(3))
    with pytest.raises(ValueError, match=r"^nu_prev: "):
        replanner.step([0.0, -5.0, 0.0], 0.0, None)
