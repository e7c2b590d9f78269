"""The 3-DOF kinematic AUV model (paper eqs. 1-3, 13) in plain numpy.

This is the plant used by simulations and the independent reference that the
numba kernels are tested against. State ``eta = [x, y, psi]`` (inertial, m, m,
rad), input ``nu = [u, v, r]`` (body frame, m/s, m/s, rad/s).
"""

from __future__ import annotations

import math

import numpy as np

# The hot-path readers live with the other checks; re-exported so `from .model import read_state` works.
from .validation import read_state, read_time, read_vector

__all__ = ["rotation", "eta_dot", "euler_step", "euler_jacobians", "wrap_angle", "read_state", "read_time",
           "read_vector"]


def wrap_angle(angle: float | np.ndarray) -> float | np.ndarray:
    """Wrap an angle [rad] into (-pi, pi]."""
    wrapped = np.mod(np.asarray(angle) + math.pi, 2 * math.pi) - math.pi
    wrapped = np.where(wrapped == -math.pi, math.pi, wrapped)
    return float(wrapped) if np.ndim(wrapped) == 0 else wrapped


def rotation(psi: float) -> np.ndarray:
    """Body-to-inertial transform J(psi) of eq. 3, shape (3, 3)."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def eta_dot(eta: np.ndarray, nu: np.ndarray) -> np.ndarray:
    """Continuous-time kinematics ``eta_dot = J(psi) nu``, shape (3,)."""
    return rotation(float(eta[2])) @ np.asarray(nu, dtype=float)


def euler_step(eta: np.ndarray, nu: np.ndarray, h: float) -> np.ndarray:
    """One explicit Euler step of eq. 13, ``eta + h J(psi) nu``, shape (3,)."""
    return np.asarray(eta, dtype=float) + h * eta_dot(eta, nu)


def euler_jacobians(eta: np.ndarray, nu: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`euler_step` with respect to eta and nu.

    Returns
    -------
    A : ndarray, shape (3, 3)
        d(eta_next)/d(eta).
    B : ndarray, shape (3, 3)
        d(eta_next)/d(nu) = h J(psi).
    """
    psi = float(eta[2])
    u, v = float(nu[0]), float(nu[1])
    c, s = math.cos(psi), math.sin(psi)
    A = np.eye(3)
    A[0, 2] = h * (-s * u - c * v)
    A[1, 2] = h * (c * u - s * v)
    return A, h * rotation(psi)
