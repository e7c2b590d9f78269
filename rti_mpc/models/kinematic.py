"""The paper's 3-DOF kinematics (eqs. 1-3, 13) as a model: the one numba copy.

State ``eta = [x, y, psi]`` (inertial, m, m, rad), input ``nu = [u, v, r]``
(body frame, m/s, m/s, rad/s); one explicit Euler step per sample. The plain
numpy version in :mod:`rti_mpc.model` is the plant and the independent
reference these functions are tested against.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .base import DYNAMICS_SIGNATURE, JACOBIANS_SIGNATURE, Model

__all__ = ["kinematic_model", "kinematic_step", "kinematic_jacobians"]


@njit(DYNAMICS_SIGNATURE, cache=True)
def kinematic_step(x, u, h, out):  # pragma: no cover - compiled
    """One Euler step ``eta + h J(psi) nu`` into ``out`` (3,)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    out[0] = x[0] + h * (c * u[0] - s * u[1])
    out[1] = x[1] + h * (s * u[0] + c * u[1])
    out[2] = x[2] + h * u[2]


@njit(JACOBIANS_SIGNATURE, cache=True)
def kinematic_jacobians(x, u, h, A, B):  # pragma: no cover - compiled
    """Jacobians of :func:`kinematic_step` into A (3, 3) and B (3, 3)."""
    c, s = math.cos(x[2]), math.sin(x[2])
    A[:, :] = 0.0
    B[:, :] = 0.0
    A[0, 0] = 1.0
    A[1, 1] = 1.0
    A[2, 2] = 1.0
    A[0, 2] = h * (-s * u[0] - c * u[1])
    A[1, 2] = h * (c * u[0] - s * u[1])
    B[0, 0] = h * c
    B[0, 1] = -h * s
    B[1, 0] = h * s
    B[1, 1] = h * c
    B[2, 2] = h


# where the Euler step's Jacobians can be non-zero: the sparse backend keeps only these
_A_PATTERN = np.array([[1, 0, 1], [0, 1, 1], [0, 0, 1]], dtype=bool)
_B_PATTERN = np.array([[1, 1, 0], [1, 1, 0], [0, 0, 1]], dtype=bool)


def kinematic_model(
    upper: tuple[float, float, float] = (8.0, 8.0, 1.0),
    lower: tuple[float, float, float] | None = None,
) -> Model:
    """The kinematic 3-DOF model with input box ``lower <= [u, v, r] <= upper``.

    Parameters
    ----------
    upper : tuple of 3 float
        Upper bounds on [u, v, r] [m/s, m/s, rad/s].
    lower : tuple of 3 float, optional
        Lower bounds; default ``-upper`` (the paper's symmetric box).

    Returns
    -------
    Model
        Inputs [u, v, r]; the obstacle potential taxes the inputs u and v.
    """
    upper_t = tuple(float(v) for v in upper)
    lower_t = tuple(-v for v in upper_t) if lower is None else tuple(float(v) for v in lower)
    return Model(
        name="kinematic",
        state_names=("x", "y", "psi"), state_units=("m", "m", "rad"),
        input_names=("u", "v", "r"), input_units=("m/s", "m/s", "rad/s"),
        input_lower=lower_t, input_upper=upper_t,
        dynamics=kinematic_step, jacobians=kinematic_jacobians,
        position_indices=(0, 1), heading_index=2, speed_indices=(3, 4),
        a_pattern=_A_PATTERN, b_pattern=_B_PATTERN,
    )
