"""The encounter rule of ``pass_side = "starboard"`` (``_kernels.encounter_sides``): its
classification, its tilt, its latch, and two vehicles running the controller head-on."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

import rti_mpc
from rti_mpc import (
    Controller,
    Limits,
    ReplannerSettings,
    TrackedObstacle,
    TrackerSettings,
    WaypointReference,
)
from rti_mpc import _kernels as K
from rti_mpc.model import euler_step


def _classify(obstacle, velocity, latched=0.0, position=(0.0, 0.0), radius=0.6, rule=-1.0):
    """The kernel on one obstacle; us at ``position`` on a 1 m/s reference along +x."""
    N, dt = 20, 0.1
    x_lin = np.zeros((N + 1, 3))
    x_lin[0, :2] = position
    ref = np.zeros((N + 1, 3))
    ref[:, 0] = dt * np.arange(N + 1)
    stage = np.asarray(obstacle, float) + dt * np.arange(N + 1)[:, None] * np.asarray(velocity)
    stage = stage[:, None, :].copy()
    sides = np.full(1, np.nan)
    count = K.encounter_sides(x_lin, ref, 0, 1, stage, stage, np.array([radius]),
                              np.array([True]), dt, 0.1, 1.0, rule, math.cos(math.radians(22.5)),
                              np.array([latched]), sides)
    assert count == int(sides[0] != 0.0)
    return sides[0]


@pytest.mark.parametrize("obstacle, velocity, want", [
    pytest.param((3.0, 0.2), (-1.0, 0.0), -1.0, id="head-on, to port"),
    pytest.param((3.0, -0.2), (-1.0, 0.0), -1.0, id="head-on, to starboard"),
    pytest.param((3.0, 0.0), (-1.0, 0.3), -1.0, id="head-on, 17 degrees off"),
    pytest.param((2.0, -1.0), (0.0, 1.0), -1.0, id="crossing from starboard"),
    pytest.param((2.0, 1.0), (0.0, -1.0), 0.0, id="crossing from port: we stand on"),
    pytest.param((1.0, 0.1), (0.4, 0.0), 0.0, id="overtaking"),
    pytest.param((3.0, 0.0), (0.0, 0.0), 0.0, id="static"),
    pytest.param((3.0, 3.0), (-1.0, 0.0), 0.0, id="head-on, no risk"),
    pytest.param((-1.0, 0.0), (1.5, 0.0), 0.0, id="behind"),
])
def test_the_encounter_rule_classifies(obstacle, velocity, want):
    assert _classify(obstacle, velocity) == want
    # keeping to port is the mirror image
    mirrored = _classify((obstacle[0], -obstacle[1]), (velocity[0], -velocity[1]), rule=1.0)
    assert mirrored == -want


def test_a_latched_side_is_kept_until_the_obstacle_is_abeam():
    # an obstacle whose velocity now says "no encounter" (sway of a vehicle avoiding us)
    assert _classify((2.0, 1.0), (0.0, 2.0), latched=-1.0) == -1.0
    assert _classify((2.0, 1.0), (0.0, 2.0), latched=0.0) == 0.0
    assert _classify((0.0, 1.0), (0.0, 2.0), latched=-1.0) == 0.0  # abeam: over


def test_the_rule_tilts_a_plan_on_the_wrong_side_back():
    # a stage 1 m behind and 0.6 m to port of a point dead ahead: outside the tilt cone, so
    # the plain tangent row (its normal to port) unless the rule asks for starboard
    x_lin = np.zeros((2, 3))
    x_lin[1, :2] = (0.0, 0.6)
    ref = np.zeros((2, 3))
    ref[1, 0] = 0.1
    obs = np.array([[[1.0, 0.0]], [[1.0, 0.0]]])

    def normal(rule):
        normals, rhs = np.zeros((1, 1, 2)), np.zeros((1, 1))
        K.clearance_halfspaces(x_lin, ref, 0, 1, 2, obs, obs, np.array([0.3]), np.array([True]),
                               0.1, math.sin(0.35), np.zeros(1), np.zeros(1), rule, normals, rhs)
        return normals[0, 0]

    plain = normal(np.zeros(0))
    assert plain[1] > 0.0
    np.testing.assert_array_equal(normal(np.zeros(1)), plain)  # no side enforced: the same
    ruled = normal(np.array([-1.0]))
    np.testing.assert_allclose(ruled, [-math.cos(0.35), -math.sin(0.35)], atol=1e-15)


def test_auto_has_no_rule_and_a_new_track_forgets_its_encounter():
    line = WaypointReference(((0.0, 0.0), (10.0, 0.0)), (0.0, 10.0))
    auto = Controller(line, max_obstacles=2)
    assert auto.replanner.cost.encounter_side.shape == (0,)
    ruled = Controller(line, replanner=ReplannerSettings(pass_side="starboard"), max_obstacles=2)
    cost = ruled.replanner.cost
    ruled.update_obstacles([TrackedObstacle("boat", (1.0, 0.1), 0.3, (-1.0, 0.0))])
    ruled.step(np.zeros(3), 0.0)
    assert cost.encounter_side.tolist() == [-1.0, 0.0]
    ruled.update_obstacles([TrackedObstacle("boat", (0.95, 0.1), 0.3, (-1.0, 0.0))])
    assert cost.encounter_side.tolist() == [-1.0, 0.0]  # the same id keeps it
    ruled.update_obstacles([TrackedObstacle("other", (5.0, 5.0), 0.3, (0.0, 0.0))])
    assert cost.encounter_side.tolist() == [0.0, 0.0]
    ruled.reset()
    assert not cost.encounter_side.any()


# ------------------------------------------------ two vehicles, the same settings


def head_on(horizon, offset, speed_b, dt=0.05, length=20.0):
    """A from (0, 0) along +x at 1 m/s, B from (length, offset) along -x at ``speed_b``,
    each given the other (position and current velocity) every sample. Returns the
    closest distance [m] and both lateral positions then (B's from its own line)."""
    limits = Limits(2.0, 2.0, 1.0)

    def make(start, goal, duration):
        # damping on every input: see ReplannerSettings.pass_side (mutual-prediction chatter)
        return Controller(
            WaypointReference((start, goal), (0.0, duration)),
            replanner=ReplannerSettings(limits=limits, horizon=horizon, pass_side="starboard",
                                        obstacle_range=1.0, dt=dt, damping=(10.0, 10.0, 10.0)),
            tracker=TrackerSettings(limits=limits, dt=dt), vehicle_radius=0.3, max_obstacles=1)

    a = make((0.0, 0.0), (length, 0.0), length)
    b = make((length, offset), (0.0, offset), length / speed_b)
    xa, xb = np.zeros(3), np.array([length, offset, math.pi])
    va, vb = np.zeros(2), np.zeros(2)
    closest, lateral = math.inf, (math.nan, math.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", rti_mpc.RtiMpcWarning)
        for n in range(int(1.2 * length / min(1.0, speed_b) / dt)):
            a.update_obstacles([TrackedObstacle("b", tuple(xb[:2]), 0.3, tuple(vb))])
            b.update_obstacles([TrackedObstacle("a", tuple(xa[:2]), 0.3, tuple(va))])
            na = euler_step(xa, a.step(xa, n * dt), dt)
            nb = euler_step(xb, b.step(xb, n * dt), dt)
            va, vb = (na[:2] - xa[:2]) / dt, (nb[:2] - xb[:2]) / dt
            xa, xb = na, nb
            distance = math.hypot(*(xa[:2] - xb[:2]))
            if distance < closest:
                closest, lateral = distance, (xa[1], xb[1] - offset)
    return closest, lateral


@pytest.mark.parametrize("horizon, offset, speed_b", [
    # each of these passed starboard to starboard before the encounter rule (measured with
    # the same settings: A to port by 0.08-0.55 m at the closest approach)
    (9, -0.45, 1.0),
    (30, 0.0, 0.5),
    (30, 0.2, 1.0),
    (30, -0.2, 1.0),
    (60, 0.0, 0.5),
    (60, -0.45, 1.0),
])
def test_two_vehicles_head_on_keep_to_starboard_and_pass_port_to_port(horizon, offset, speed_b):
    closest, (ya, yb) = head_on(horizon, offset, speed_b)
    assert closest > 0.6  # the two hulls (0.3 m each) inflated by the other's: no collision
    assert ya < 0.0 < yb  # each deviated to its own starboard (A heads +x, B -x)
