"""The 3-DOF kinematic AUV model (paper eqs. 1-3, 13) in plain numpy.

This is the plant used by simulations and the independent reference that the
numba kernels are tested against. State ``eta = [x, y, psi]`` (inertial, m, m,
rad), input ``nu = [u, v, r]`` (body frame, m/s, m/s, rad/s).
"""

from __future__ import annotations

import math

import numpy as np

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


def _is_real(value: object) -> bool:
    # bools, strings and complex numbers convert silently with float(): refuse them
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(
        value, (bool, np.bool_)
    )


def read_vector(eta: object, out: np.ndarray, name: str = "eta",
                what: str = "[x, y, psi]") -> np.ndarray:
    """Copy ``len(out)`` finite real numbers into ``out`` after checking them; return ``out``.

    Cheap enough for the hot path: no array is created for a float64 ndarray input.

    Raises
    ------
    ValueError
        Naming ``name``, if the value is not ``len(out)`` finite real numbers.
    """
    n = out.shape[0]
    if isinstance(eta, np.ndarray):
        shape = eta.shape
        real = eta.dtype.kind in "fiu"
    else:
        shape = np.shape(eta)
        real = shape != (n,) or all(_is_real(v) for v in eta)  # type: ignore[attr-defined]
    if shape != (n,):
        raise ValueError(f"{name}: expected shape ({n},) {what}, got shape {shape}")
    if not real:
        raise ValueError(f"{name}: expected {_COUNT_WORDS.get(n, n)} real numbers {what}, got {eta!r}")
    if n == 3:
        out[0] = eta[0]  # type: ignore[index]
        out[1] = eta[1]  # type: ignore[index]
        out[2] = eta[2]  # type: ignore[index]
        finite = math.isfinite(out[0]) and math.isfinite(out[1]) and math.isfinite(out[2])
    else:
        out[:] = eta  # type: ignore[index]
        finite = bool(np.isfinite(out).all())
    if not finite:
        raise ValueError(f"{name}: expected finite numbers, got {out.tolist()}")
    return out


_COUNT_WORDS = {2: "two", 3: "three", 4: "four", 6: "six"}


def read_state(eta: object, out: np.ndarray, name: str = "eta") -> np.ndarray:
    """Copy a state ([x, y, psi] for the kinematic model) into ``out`` after checking it.

    See :func:`read_vector`.
    """
    return read_vector(eta, out, name, "[x, y, psi]" if out.shape[0] == 3 else "state")


def read_time(t: object, previous: float = -math.inf) -> float:
    """Return ``t`` [s] as a float after checking it is finite and not before ``previous``.

    Raises
    ------
    ValueError
        Naming ``t``, if it is not a real number, not finite, or earlier than ``previous``.
    """
    if not _is_real(t):
        raise ValueError(f"t: expected a number of seconds, got {t!r}")
    value = float(t)  # type: ignore[arg-type]
    if not math.isfinite(value):
        raise ValueError(f"t: expected a finite time, got {value}")
    if value < previous:
        raise ValueError(f"t: time went backwards ({value} after {previous})")
    return value
