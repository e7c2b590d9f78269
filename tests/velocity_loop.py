"""The baseline of issue 11: today's kinematic MPC through a PI velocity loop into a real vehicle.

The kinematic :class:`rti_mpc.Controller` (tracker on the kinematic model) commands
body velocities ``[u, v, r]``; a standard low-level loop turns them into the vehicle's
inputs: PI on surge speed and yaw rate (and sway, only where the craft has a sway
actuator), force feed-forward from the model's own diagonal damping at the commanded
velocity, conditional-integration anti-windup (an integrator holds while its channel
saturates), then the vehicle's allocation (two propellers, or thrust and a rudder whose
moment is ``N_uudr u^2 delta``). Both it and the dynamic MPC drive the same
:class:`rti_mpc.DynamicPlant`, so :func:`run` measures each in the same way.
"""

from __future__ import annotations

import dataclasses
import math
import time
from typing import Any

import numpy as np

import rti_mpc
from rti_mpc.geometry import pack_obstacles
from rti_mpc.models.fossen import fossen_parameters
from rti_mpc.plant import DynamicPlant

__all__ = ["VelocityLoop", "run", "kinematic_controller"]

# closed-loop time constants of the velocity loops [s] and the integral times [s]: a
# surge loop about as fast as the hull's own surge time constant, a yaw loop faster (the
# kinematic MPC asks for yaw-rate changes within a few samples)
_TAU_U, _TAU_R, _TI = 1.0, 0.5, 2.0
_U_STEER = 0.3  # [m/s] the speed below which a rudder is treated as this one (no 1/0)


class VelocityLoop:
    """PI velocity loop with damping feed-forward and anti-windup for a preset vehicle.

    Parameters
    ----------
    model : rti_mpc.models.Model
        A preset (``rti_mpc.models.preset``): its parameters give the mass, damping and
        allocation.
    dt : float
        Sample time [s] (the loop runs once per controller sample).
    """

    def __init__(self, model: Any, dt: float) -> None:
        self.p, _ = fossen_parameters(model)
        self.dt = dt
        self.lower = np.array(self.p.input_lower)
        self.upper = np.array(self.p.input_upper)
        B = np.asarray(self.p.actuation)
        self.rudder = bool(np.any(np.asarray(self.p.actuation_uu) != 0.0))
        self.sway = bool(np.any(B[1] != 0.0))
        self.B = B
        self.integral = np.zeros(3)

    def _damping(self, i: int, value: float) -> float:
        return (self.p.damping_linear[i, i] * value
                + self.p.damping_quadratic[i, i] * abs(value) * value)

    def _allocate(self, tau: np.ndarray, u: float) -> tuple[np.ndarray, np.ndarray]:
        """Inputs for the generalized forces ``tau`` (clipped) and the forces they give."""
        if self.rudder:
            # thrust on surge; the rudder's yaw moment is N_uudr u^2 delta
            n_uu = float(np.asarray(self.p.actuation_uu)[2, 1])
            u_eff = max(abs(u), _U_STEER)
            f = np.array([tau[0], tau[2] / (n_uu * u_eff * u_eff)])
            f = np.clip(f, self.lower, self.upper)
            return f, np.array([f[0], 0.0, n_uu * u_eff * u_eff * f[1]])
        rows = [0, 1, 2] if self.sway else [0, 2]
        f = np.linalg.lstsq(self.B[rows], tau[rows], rcond=None)[0]
        f = np.clip(f, self.lower, self.upper)
        return f, self.B @ f

    def __call__(self, nu_d: np.ndarray, nu: np.ndarray) -> np.ndarray:
        """The vehicle's inputs for the commanded velocity ``nu_d`` at the measured ``nu``."""
        M = self.p.mass
        error = np.asarray(nu_d, float) - np.asarray(nu, float)
        gains = np.array([M[0, 0] / _TAU_U, M[1, 1] / _TAU_U, M[2, 2] / _TAU_R])
        feed = np.array([self._damping(i, nu_d[i]) for i in range(3)])
        tau = feed + gains * (error + self.integral / _TI)
        f, achieved = self._allocate(tau, float(nu[0]))
        # anti-windup: a channel integrates only while its allocation delivered its demand
        delivered = np.abs(achieved - tau) <= 1e-6 * (1.0 + np.abs(tau))
        self.integral += np.where(delivered, error * self.dt, 0.0)
        if not self.sway:
            self.integral[1] = 0.0
        return f


def kinematic_controller(scenario: rti_mpc.Scenario) -> rti_mpc.Controller:
    """Today's controller of the scenario: both layers on the kinematic model, bounded by ``[limits]``."""
    tracker = dataclasses.replace(scenario.tracker, model=None, R=(0.01, 0.01, 0.01),
                                  R_delta=(0.0, 0.0, 0.0), damping=(0.0, 0.0, 10.0))
    return rti_mpc.Controller(scenario.reference, scenario.obstacles,
                              replanner=scenario.replanner, tracker=tracker,
                              vehicle_radius=scenario.vehicle_radius)


def run(scenario: rti_mpc.Scenario, how: str, current: tuple[float, float] = (0.2, 0.0),
        steps: int | None = None, substeps: int = 10) -> dict[str, Any]:
    """One closed loop on the DynamicPlant: ``how`` is ``"mpc"`` (the dynamic MPC) or ``"baseline"``.

    Parameters
    ----------
    current : (float, float)
        The water's velocity [m/s] in the inertial frame (x, y).

    Returns
    -------
    dict
        ``rms`` [m] (position to the reference, every sample), ``collisions`` (obstacles
        whose inflated shape the vehicle entered), ``min_clearance`` [m], ``final_error``
        [m] (to the goal, or to the reference's end), ``inside_bounds`` (every command and
        actuator output within the input box), ``step_median_us``, and the arrays.
    """
    model = scenario.vehicle_model
    n = scenario.steps if steps is None else steps
    dt = scenario.dt
    plant = DynamicPlant(model, substeps=substeps,
                         current=(math.hypot(*current), math.atan2(current[1], current[0])))
    packed = pack_obstacles(scenario.obstacles, scenario.vehicle_radius)
    if how == "mpc":
        ctrl = rti_mpc.Controller.from_scenario(scenario)
        loop = None
    else:
        ctrl = kinematic_controller(scenario)
        loop = VelocityLoop(model, dt)
    x = np.array(scenario.initial_state, float)
    states = [x.copy()]
    commands = np.zeros((n, plant.nf))
    step_us = np.zeros(n)
    clearance = np.full((n + 1, packed.count), np.inf)
    if packed.count:
        clearance[0] = packed.nearest(x)[1]
    for k in range(n):
        t0 = time.perf_counter()
        out = ctrl.step(x if loop is None else x[:3], k * dt)
        f = np.array(out) if loop is None else loop(np.array(out), x[3:6])
        step_us[k] = (time.perf_counter() - t0) * 1e6
        commands[k] = f
        x = plant.step(x, f, dt)
        states.append(x.copy())
        if packed.count:
            clearance[k + 1] = packed.nearest(x)[1]
    states = np.array(states)
    ref = scenario.reference.evaluate(dt * np.arange(n + 1))
    error = np.hypot(*(states[:, :2] - ref[:, :2]).T)
    goal = scenario.reference.goal
    end = np.asarray(goal[:2]) if goal is not None else ref[-1, :2]
    tol = 1e-9 * (1.0 + np.abs(plant.params.input_upper))
    return {
        "rms": float(np.sqrt(np.mean(error ** 2))),
        "collisions": int(np.sum(np.any(clearance < 0.0, axis=0))) if packed.count else 0,
        "min_clearance": float(clearance.min()) if packed.count else math.inf,
        "final_error": float(np.hypot(*(states[-1, :2] - end))),
        "inside_bounds": bool(np.all(commands >= np.array(plant.params.input_lower) - tol)
                              and np.all(commands <= np.array(plant.params.input_upper) + tol)),
        "step_median_us": float(np.median(step_us)),
        "states": states, "commands": commands, "error": error,
    }
