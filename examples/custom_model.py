"""A user-defined model on the RTI core: a unicycle with speed and turn-rate inputs.

State ``[x, y, psi]`` [m, m, rad], inputs ``[V, r]`` [m/s, rad/s] with
``0 <= V <= 2`` (it cannot reverse) and ``|r| <= 1``; one explicit Euler step per
sample. Two numba functions and a :class:`rti_mpc.Model` are all it takes; the
tracker and the re-planner then run on it unchanged.

Run: ``python examples/custom_model.py``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

import rti_mpc
from rti_mpc.models import DYNAMICS_SIGNATURE, JACOBIANS_SIGNATURE


@njit(DYNAMICS_SIGNATURE, cache=True)
def unicycle_step(x, u, dt, x_next):
    """One Euler step: the vehicle moves at speed V along its heading and turns at r."""
    x_next[0] = x[0] + dt * u[0] * math.cos(x[2])
    x_next[1] = x[1] + dt * u[0] * math.sin(x[2])
    x_next[2] = x[2] + dt * u[1]


@njit(JACOBIANS_SIGNATURE, cache=True)
def unicycle_jacobians(x, u, dt, A, B):
    """d x_next / d x into A (3, 3) and d x_next / d u into B (3, 2): every entry written."""
    c, s = math.cos(x[2]), math.sin(x[2])
    A[:, :] = 0.0
    A[0, 0] = A[1, 1] = A[2, 2] = 1.0
    A[0, 2] = -dt * u[0] * s
    A[1, 2] = dt * u[0] * c
    B[:, :] = 0.0
    B[0, 0] = dt * c
    B[1, 0] = dt * s
    B[2, 1] = dt


def unicycle_model(max_speed: float = 2.0, max_turn_rate: float = 1.0) -> rti_mpc.Model:
    """The unicycle as a :class:`rti_mpc.Model`."""
    return rti_mpc.Model(
        name="unicycle",
        state_names=("x", "y", "psi"), state_units=("m", "m", "rad"),
        input_names=("V", "r"), input_units=("m/s", "rad/s"),
        input_lower=(0.0, -max_turn_rate), input_upper=(max_speed, max_turn_rate),
        dynamics=unicycle_step, jacobians=unicycle_jacobians,
        position_indices=(0, 1), heading_index=2,
        speed_indices=(3, None),  # the potential taxes V (local index nx + 0); no sway
    )


def main() -> None:
    model = unicycle_model()
    x, u = np.array([1.0, 2.0, 0.3]), np.array([1.5, -0.4])
    print(f"Jacobian check (max |J - finite differences|): {rti_mpc.check_jacobians(model, x, u, 0.05):.1e}")

    reference = rti_mpc.WaypointReference(points=((0, 0), (10, 0), (10, 6)), times=(0, 8, 14))
    solver = rti_mpc.SolverSettings(backend="daqp")
    planner = rti_mpc.ReplannerSettings(model=model, R=(0.01, 0.01), R_delta=(0.03, 3.0),
                                        solver=solver, horizon=12)
    tracker = rti_mpc.TrackerSettings(model=model, R=(0.01, 0.01), solver=solver, horizon=12)
    controller = rti_mpc.Controller(reference, [rti_mpc.CircleObstacle((5.0, 0.0), 0.5)],
                                    replanner=planner, tracker=tracker, vehicle_radius=0.2)
    state = np.zeros(3)
    closest = math.inf
    for n in range(320):
        command = controller.step(state, n * 0.05)
        state = model.step(state, command, 0.05)
        closest = min(closest, controller.info.clearance)
    print(f"final position {state[:2].round(2)}, goal (10, 6); closest approach to the obstacle "
          f"{closest:.2f} m; fallbacks {controller.info.replanner.fallback_count}")


if __name__ == "__main__":
    main()
