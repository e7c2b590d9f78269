"""Offset-free tracking: the tracker's disturbance estimate (``disturbance_time_constant``).

References independent of the library's kernels: the one-step prediction error is
computed here from the public ``Model.step`` and the plant, and filtered in numpy; the
steady-state offsets are measured on plants with a constant current (the kinematic plant
of ``simulate``, x += dt * current, and :class:`rti_mpc.DynamicPlant`).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from closed_loop import phased_loop

import rti_mpc
from rti_mpc.models import preset
from rti_mpc.plant import DynamicPlant

CROSS_CURRENT = np.array([0.0, 0.3])  # [m/s] across a line along +x


def _line_offset(tau, steps=400):
    """A kinematic tracker on a 1 m/s line along +x across a current: the final (y, d)."""
    settings = rti_mpc.TrackerSettings(disturbance_time_constant=tau)
    tracker = rti_mpc.Tracker(settings)
    stages = np.arange(settings.horizon + 1)
    x = np.zeros(3)
    for k in range(steps):
        plan = np.zeros((settings.horizon + 1, 3))
        plan[:, 0] = (k + stages) * settings.dt
        nu = tracker.step(x, plan)
        x = rti_mpc.model.euler_step(x, nu, settings.dt)
        x[:2] += settings.dt * CROSS_CURRENT
    return x[1], np.array(tracker.disturbance)


def test_a_constant_current_leaves_no_steady_offset_with_the_estimate():
    """Measured after 20 s: 18.8 mm to the side of the line without the estimate, 0.7 mm
    with it (what is left is the input weight R on the sway it now asks for)."""
    offset, d = _line_offset(None)
    assert abs(offset) >= 0.015 and not d.any()
    for tau in (0.5, 2.0):
        offset, d = _line_offset(tau)
        assert abs(offset) <= 0.002, (tau, offset)
        # the kinematic model's whole error is the current's drift over a sample
        np.testing.assert_allclose(d, [0.0, 0.3 * 0.05, 0.0], atol=1e-6)


def _supply_settings(tau):
    """The supply-circle file's tracker weights, asked to hold a pose.

    With the 30 stages the file's tracker had when this was measured (it has 20 since:
    the estimate does not depend on the horizon; station keeping with 20 stages measured
    73 mm without it and 6.5 mm with it, against 71 and 4 mm below).
    """
    return rti_mpc.TrackerSettings(
        model=preset("supply"), dt=1.0, horizon=30, control_horizon=10, Q=(10.0, 10.0, 1000.0),
        Q_terminal=(10.0, 10.0, 1000.0), R=(1e-11, 1e-11, 1e-15), R_delta=(1e-11, 1e-11, 1e-15),
        solver=rti_mpc.SolverSettings(backend="daqp", unit_scaling=True),
        disturbance_time_constant=tau)


def test_the_estimate_is_the_filtered_one_step_prediction_error():
    """At each measurement d <- d + g (x_k - f(x_{k-1}, u_{k-1}) - d), g = 1 - exp(-dt/tau),
    reproduced here from the plant and ``Model.step``; in steady state it is that error."""
    tau = 10.0
    settings = _supply_settings(tau)
    model = settings.model
    gain = 1.0 - math.exp(-settings.dt / tau)
    assert settings.disturbance_gain == pytest.approx(gain, rel=1e-15)
    tracker = rti_mpc.Tracker(settings)
    plant = DynamicPlant(model, current=(0.2, math.pi / 2))
    plan = np.zeros((31, 6))
    x = np.zeros(6)
    reference = np.zeros(6)
    previous = None
    for _ in range(300):
        nu = np.array(tracker.step(x, plan))
        if previous is not None:
            error = x - model.step(*previous, settings.dt)
            error[2] = (error[2] + math.pi) % (2.0 * math.pi) - math.pi
            reference += gain * (error - reference)
        np.testing.assert_allclose(tracker.disturbance, reference, rtol=1e-9, atol=1e-15)
        previous = (x, nu)
        x = plant.step(x, nu, settings.dt)
    # settled: the estimate is the prediction error itself (the sway and the position
    # across the current carry it: 4.5 mm/s and 2.2 mm a sample)
    error = x - model.step(*previous, settings.dt)
    tracker.prepare(plan)
    tracker.feedback(x)
    assert abs(error[4]) > 4e-3
    np.testing.assert_allclose(tracker.disturbance, error, atol=2e-2 * np.abs(error).max())
    tracker.reset()
    assert not tracker.disturbance.any()


@pytest.mark.parametrize("tau, bound", [(None, None), (10.0, 0.01)])
def test_station_keeping_in_a_current(tau, bound):
    """The supply vessel asked to hold the origin against 0.2 m/s: measured after 600 s,
    71 mm down-current without the estimate, 4 mm with it."""
    settings = _supply_settings(tau)
    model = settings.model
    tracker = rti_mpc.Tracker(settings)
    plant = DynamicPlant(model, current=(0.2, math.pi / 2))
    plan = np.zeros((31, 6))
    x = np.zeros(6)
    for _ in range(600):
        x = plant.step(x, tracker.step(x, plan), settings.dt)
    distance = math.hypot(x[0], x[1])
    if bound is None:
        assert distance >= 0.05 and x[1] > 0.0  # pushed along the current
    else:
        assert distance <= bound


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
def test_prepare_then_feedback_is_step_with_the_estimate(backend):
    """The estimate is updated in the feedback, where the measurement arrives: splitting the
    step changes no number, and the estimate is on (it found the current)."""
    scenario = rti_mpc.load_scenario("circle").with_solver(backend=backend)
    tracker = dataclasses.replace(scenario.tracker, disturbance_time_constant=0.5)
    scenario = dataclasses.replace(scenario, steps=150, tracker=tracker)
    split, by_phases = phased_loop(scenario, True, CROSS_CURRENT)
    whole, by_steps = phased_loop(scenario, False, CROSS_CURRENT)
    np.testing.assert_array_equal(split, whole)
    d_whole = np.array(by_steps.tracker.disturbance)
    np.testing.assert_array_equal(by_phases.tracker.disturbance, d_whole)
    assert abs(d_whole[1] - 0.3 * scenario.dt) < 0.1 * 0.3 * scenario.dt


def test_without_the_estimate_the_core_adds_nothing():
    """The default (kinematic or not) predicts with the model alone: no disturbance hook runs."""
    assert rti_mpc.TrackerSettings().disturbance_time_constant is None
    assert rti_mpc.TrackerSettings().disturbance_gain == 0.0
    tracker = rti_mpc.Tracker(rti_mpc.TrackerSettings())
    assert not tracker.core._disturbed
    plan = np.zeros((10, 3))
    plan[:, 0] = np.linspace(0.0, 0.45, 10)
    x = np.zeros(3)
    for _ in range(5):
        x = rti_mpc.model.euler_step(x, tracker.step(x, plan), 0.05) + [0.0, 0.01, 0.0]
    assert not tracker.disturbance.any() and not tracker.core.disturbance.any()


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, math.inf, "10", True])
def test_a_bad_time_constant_is_refused_naming_the_field(value):
    with pytest.raises(ValueError, match="TrackerSettings.disturbance_time_constant"):
        rti_mpc.TrackerSettings(disturbance_time_constant=value)
