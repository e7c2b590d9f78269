"""Fossen's 3-DOF horizontal-plane maneuvering model as a :class:`~rti_mpc.models.Model`.

State ``x = [x, y, psi, u, v, r]`` (inertial position [m], heading [rad], body surge
and sway speeds [m/s], yaw rate [rad/s]), optionally followed by one first-order
actuator state per input. The equations (Fossen 2021, *Handbook of Marine Craft
Hydrodynamics and Motion Control*, 2nd ed., ch. 6-7)::

    eta' = R(psi) nu
    M nu' + C(nu) nu + D nu + D_q(|nu|) nu = B f + u^2 B_uu f
    f_a' = (f - f_a) / T                       (only with actuator lags)

with ``M = M_RB + M_A`` (off-diagonal ``m x_g``, ``Y_rdot``, ``N_vdot`` allowed),
``C = C_RB + C_A`` in the standard skew form built from each mass matrix, linear
damping ``D`` (full 3x3, plus speed-proportional "lift" terms ``u L nu`` for
slender bodies), quadratic damping ``D_q[i, j] |nu_j| nu_j``, and the actuation:
``B`` maps the inputs to generalized forces, ``B_uu`` adds forces growing with
``u^2`` (a rudder, whose input is then its angle).

Why the rudder *angle* is the input (and not a yaw moment with a speed-dependent
bound): the Model API has a fixed box on the inputs, and the rudder angle's box is
the physical one; the growth of its authority with ``u^2`` lives in the dynamics,
where the MPC's Jacobians see it. A bound ``|N| <= k u^2`` would need state-dependent
constraint rows that the core does not have.

Discretisation: one explicit RK4 step per sample (Euler's error at dt 0.1-0.5 s is
too large for a craft that turns with its sway), with the exact Jacobians of that
step by the chain rule through its four stages, from the analytic continuous-time
Jacobians. All equations are written once, in numba helpers taking a flat parameter
array ``p``; each preset has three small cached wrappers (the step, the Jacobians, and
both in one pass, which the kernels call) that pass its module-level constant array
(numba freezes a global array into the compiled code, so they cache). The step and the
one-pass linearisation are inlined into those wrappers, so their parameters are
constants of the compiled code: the sizes (``nf``, the lag flag) fix every loop's trip
count, and the terms of zero coefficients drop out at compile time (the helpers test
each coefficient against zero for that; a dropped term only ever added an exact zero).
User parameters (:func:`fossen3dof_model`) get wrappers from a closure factory: not
cached, 12-16 s of JIT per process and model (measured on the 2-core VM).
"""

from __future__ import annotations

import math
import weakref
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from ..validation import flag, vector
from .base import DYNAMICS_SIGNATURE, JACOBIANS_SIGNATURE, LINEARISATION_SIGNATURE, Model

__all__ = ["FossenParameters", "fossen3dof_model", "fossen_parameters", "preset", "PRESETS",
           "pack_parameters", "integrate", "mass_matrix_problem"]

# --------------------------------------------------------------------------- the parameter array
# p[0] = nf (inputs), p[1] = 1.0 if actuator-lag states follow the 6 vehicle states, then
# M^-1 (9), Q (27: quadratic velocity forces tau_i = sum_jk Q[i, j, k] nu_j nu_k, i.e. -C(nu) nu
# plus the lift terms), D (9), D_q (9), B (3 nf), B_uu (3 nf), T (nf, lag time constants [s]).
_MINV, _Q, _DL, _DQ, _B = 2, 11, 38, 47, 56


@njit(cache=True, inline="always")
def _forces(p, nu0, nu1, nu2, x, f):  # pragma: no cover - compiled
    """Generalized forces (X, Y, N) at relative velocity nu (a tuple: no allocation)."""
    nf = int(p[0])
    lag = p[1] > 0.5
    nu = (nu0, nu1, nu2)
    t0 = t1 = t2 = 0.0  # scalars, not a list: a list is a heap allocation per call
    for i in range(3):
        t = 0.0
        for j in range(3):
            nj = nu[j]
            # zero coefficients are tested so that a preset's code drops their terms
            if p[_DL + 3 * i + j] != 0.0 or p[_DQ + 3 * i + j] != 0.0:
                t -= p[_DL + 3 * i + j] * nj + p[_DQ + 3 * i + j] * abs(nj) * nj
            for k in range(3):
                if p[_Q + 9 * i + 3 * j + k] != 0.0:
                    t += p[_Q + 9 * i + 3 * j + k] * nj * nu[k]
        for j in range(nf):
            # the force input j delivers: its actuator state with a lag, else the command
            # (inline: a helper call here costs ten times the arithmetic)
            fj = x[6 + j] if (lag and p[_B + 6 * nf + j] > 0.0) else f[j]
            t += (p[_B + nf * i + j] + nu0 * nu0 * p[_B + 3 * nf + nf * i + j]) * fj
        if i == 0:
            t0 = t
        elif i == 1:
            t1 = t
        else:
            t2 = t
    return t0, t1, t2


@njit(cache=True, inline="always")
def _rhs(p, x, f, cx, cy, out):  # pragma: no cover - compiled
    """Continuous-time x' into ``out`` with a constant inertial current (cx, cy) [m/s].

    The hydrodynamic terms act on the velocity relative to the water, the kinematics
    on the velocity over ground (Fossen's ``nu_r = nu - nu_c``). A lag time constant
    ``<= 0`` makes that input act at once (its actuator state is then held).
    """
    _rhs_rotated(p, x, f, math.cos(x[2]), math.sin(x[2]), cx, cy, out)


@njit(cache=True, inline="always")
def _rhs_rotated(p, x, f, c, s, cx, cy, out):  # pragma: no cover - compiled
    """:func:`_rhs` with the heading's cosine ``c`` and sine ``s`` given.

    The chain rule needs them too and computes them once: the compiler cannot tell that
    ``x[2]`` is unchanged in between, and the second pair cost an eighth of a
    linearisation.
    """
    nf = int(p[0])
    u, v, r = x[3], x[4], x[5]
    if p[1] > 0.5:
        for j in range(nf):
            t = p[_B + 6 * nf + j]
            out[6 + j] = (f[j] - x[6 + j]) / t if t > 0.0 else 0.0
    t0, t1, t2 = _forces(p, u - (c * cx + s * cy), v - (-s * cx + c * cy), r, x, f)
    out[0] = c * u - s * v
    out[1] = s * u + c * v
    out[2] = r
    for i in range(3):
        out[3 + i] = p[_MINV + 3 * i] * t0 + p[_MINV + 3 * i + 1] * t1 + p[_MINV + 3 * i + 2] * t2


# the chain rule's scratch: blocks of one (9, n - 3, max(n, 3 + nf)) array, indexed in place
# (views reshaped out of a flat buffer cost a library call each); row 0 of _STEP sums the
# stages' slopes into the step
_V, _U, _DX, _DF, _PX, _PF, _VEC, _WORK, _STEP = range(9)


@njit(cache=True, inline="always")
def _velocity_jacobian(p, y, f, S):  # pragma: no cover - compiled
    """The derivative of x' (no current) in its velocity and actuator rows, at ``y``.

    Writes d x'[3:] / d x[3:] into ``S[_V]`` (n - 3, n - 3) and d x'[3:] / d f into
    ``S[_U]`` (n - 3, nf). These rows do not depend on the pose (the hydrodynamics act
    on the body velocities, and the prediction model has no current), so the rest of
    their row is zero; the pose rows are the rotation, which :func:`_rk4_linearisation`
    writes out. ``S[_WORK]`` (3, 3 + nf) is scratch: d tau / d nu, then d tau / d
    f_effective.
    """
    nf = int(p[0])
    lag = p[1] > 0.5
    nd = 3 + (nf if lag else 0)
    for i in range(nd):  # loops, not slice assignments: those cost more at these sizes
        for j in range(nd):
            S[_V, i, j] = 0.0
        for j in range(nf):
            S[_U, i, j] = 0.0
    nu = (y[3], y[4], y[5])
    for i in range(3):
        for m in range(3):
            d = -p[_DL + 3 * i + m] - 2.0 * p[_DQ + 3 * i + m] * abs(nu[m])
            for k in range(3):
                if p[_Q + 9 * i + 3 * m + k] + p[_Q + 9 * i + 3 * k + m] != 0.0:
                    d += (p[_Q + 9 * i + 3 * m + k] + p[_Q + 9 * i + 3 * k + m]) * nu[k]
            S[_WORK, i, m] = d
        for j in range(nf):
            buu = p[_B + 3 * nf + nf * i + j]
            fj = y[6 + j] if lag else f[j]  # a model's lags are all positive
            S[_WORK, i, 0] += 2.0 * nu[0] * buu * fj
            S[_WORK, i, 3 + j] = p[_B + nf * i + j] + nu[0] * nu[0] * buu
    for i in range(3):
        for m in range(3 + nf):
            g = p[_MINV + 3 * i] * S[_WORK, 0, m] + p[_MINV + 3 * i + 1] * S[_WORK, 1, m] \
                + p[_MINV + 3 * i + 2] * S[_WORK, 2, m]
            if m < 3 or lag:
                S[_V, i, m] = g  # a velocity, or the actuator state 6 + j
            else:
                S[_U, i, m - 3] = g
    if lag:
        for j in range(nf):
            t = p[_B + 6 * nf + j]
            S[_V, 3 + j, 3 + j] = -1.0 / t
            S[_U, 3 + j, j] = 1.0 / t


@njit(cache=True, inline="always")
def _pose_sums(j02, j12, c, s, old2, old3, old4):  # pragma: no cover - compiled
    """Rows x and y of J_i times a column of dk_{i-1} (its entries psi, u, v given).

    The sums in the dense product's order, J_i's zeros left out: the same numbers.
    """
    return j02 * old2 + c * old3 + (-s) * old4, j12 * old2 + s * old3 + c * old4


@njit(cache=True, inline="always")
def _velocity_column(S, block, col, jblock, a, nd):  # pragma: no cover - compiled
    """Column ``col`` of ``S[block]`` (dk's velocity rows) becomes ``J + a V S[block][:, col]``.

    ``J`` is column ``col`` of ``S[jblock]``, ``V`` is ``S[_V]``, ``nd`` their rows. In
    place, through row 2 of ``S[_VEC]``: the product reads the whole old column.
    """
    for i in range(nd):
        acc = 0.0
        for m in range(nd):
            acc += S[_V, i, m] * S[block, m, col]
        S[_VEC, 2, i] = S[jblock, i, col] + a * acc
    for i in range(nd):
        S[block, i, col] = S[_VEC, 2, i]


@njit(cache=True, inline="always")
def _rk4_linearisation(p, x, f, h, out, A, B):  # pragma: no cover - compiled
    """:func:`_rk4` (no current) into ``out``, its exact Jacobians into A and B, in one pass.

    The chain rule evaluates the four stages the step is made of; their slopes, summed
    in :func:`_rk4`'s order, give its numbers to the bit.

    With stage points y_1 = x, y_2 = x + h/2 k_1, y_3 = x + h/2 k_2, y_4 = x + h k_3 and
    k_i = F(y_i, f): dk_i/dx = J_i (I + a_i dk_{i-1}/dx), dk_i/df = Jf_i + a_i J_i dk_{i-1}/df.

    J_i has two parts: the pose rows, the rotation (five entries and psi' = r), and
    the rows of the velocities and actuator states, which depend on those alone
    (:func:`_velocity_jacobian`). So dk_i/dx is zero in the columns of x and y, and in
    the heading's column below the pose rows; the products below form only the other
    blocks (81 of the dense chain rule's 144 products per stage at n = 6, nf = 2). Each
    entry is the same sum in the same order as the dense product's, less its exactly
    zero terms: the same numbers. The products are plain loops (a BLAS call costs more
    than the arithmetic at these sizes, n <= 6 + nf); one allocation holds every
    scratch array. The sizes come from ``p`` (x has n = 6 + nf entries with lags, else
    6), which makes them constants of a preset's compiled code.
    """
    nf = int(p[0])
    n = 6 + (nf if p[1] > 0.5 else 0)
    nd = n - 3
    # S[_DX] (nd, nd), S[_DF] (nd, nf): dk_i/dx and dk_i/df in the velocity rows (and the
    # velocity columns); S[_PX] (3, n - 2), S[_PF] (3, nf): the pose rows (columns 2.. of x)
    S = np.empty((9, nd, max(n, 3 + nf)))
    slopes = S[_STEP, 0, :n]
    k = S[_VEC, 0, :n]
    y = S[_VEC, 1, :n]
    for i in range(n):  # loops, not slice assignments: those cost more at these sizes
        y[i] = x[i]
        for j in range(n):
            A[i, j] = 1.0 if i == j else 0.0
        for j in range(nf):
            B[i, j] = 0.0
    for stage in range(4):
        a = 0.0 if stage == 0 else (h if stage == 3 else 0.5 * h)
        w = (h / 6.0) if (stage == 0 or stage == 3) else (h / 3.0)
        c, s = math.cos(y[2]), math.sin(y[2])
        _rhs_rotated(p, y, f, c, s, 0.0, 0.0, k)
        if stage == 0:  # k_1 + 2 k_2 + 2 k_3 + k_4, left to right as _rk4 adds them
            for i in range(n):
                slopes[i] = k[i]
        else:
            twice = 1.0 if stage == 3 else 2.0
            for i in range(n):
                slopes[i] = slopes[i] + twice * k[i]
        _velocity_jacobian(p, y, f, S)
        u, v = y[3], y[4]
        j02 = -s * u - c * v  # d x'/d psi and d y'/d psi
        j12 = c * u - s * v
        if stage == 0:  # dk_1/dx = J_1, dk_1/df = Jf_1
            for r in range(3):
                for q in range(n - 2):
                    S[_PX, r, q] = 0.0
                for j in range(nf):
                    S[_PF, r, j] = 0.0
            S[_PX, 0, 0], S[_PX, 0, 1], S[_PX, 0, 2] = j02, c, -s
            S[_PX, 1, 0], S[_PX, 1, 1], S[_PX, 1, 2] = j12, s, c
            S[_PX, 2, 3] = 1.0
            for i in range(nd):
                for j in range(nd):
                    S[_DX, i, j] = S[_V, i, j]
                for j in range(nf):
                    S[_DF, i, j] = S[_U, i, j]
        else:
            # one column at a time, the pose rows first (they read the column's old values)
            for j in range(2, n):
                q = j - 2
                old3 = S[_DX, 0, j - 3] if j >= 3 else 0.0
                old4 = S[_DX, 1, j - 3] if j >= 3 else 0.0
                old5 = S[_DX, 2, j - 3] if j >= 3 else 0.0
                sum0, sum1 = _pose_sums(j02, j12, c, s, S[_PX, 2, q], old3, old4)
                S[_PX, 0, q] = (j02 if j == 2 else (c if j == 3 else (-s if j == 4 else 0.0))) \
                    + a * sum0
                S[_PX, 1, q] = (j12 if j == 2 else (s if j == 3 else (c if j == 4 else 0.0))) \
                    + a * sum1
                S[_PX, 2, q] = (1.0 if j == 5 else 0.0) + a * old5
                if j >= 3:
                    _velocity_column(S, _DX, j - 3, _V, a, nd)
            for j in range(nf):
                sum0, sum1 = _pose_sums(j02, j12, c, s, S[_PF, 2, j], S[_DF, 0, j], S[_DF, 1, j])
                S[_PF, 0, j] = a * sum0
                S[_PF, 1, j] = a * sum1
                S[_PF, 2, j] = a * S[_DF, 2, j]
                _velocity_column(S, _DF, j, _U, a, nd)
        for r in range(3):
            for q in range(n - 2):
                A[r, q + 2] += w * S[_PX, r, q]
            for j in range(nf):
                B[r, j] += w * S[_PF, r, j]
        for i in range(nd):
            for j in range(nd):
                A[3 + i, 3 + j] += w * S[_DX, i, j]
            for j in range(nf):
                B[3 + i, j] += w * S[_DF, i, j]
        if stage < 3:
            a_next = h if stage == 2 else 0.5 * h
            for i in range(n):
                y[i] = x[i] + a_next * k[i]
    for i in range(n):
        out[i] = x[i] + h / 6.0 * slopes[i]


@njit(cache=True, inline="always")
def _rk4(p, x, f, h, cx, cy, out):  # pragma: no cover - compiled
    """One RK4 step of length h [s] (with a constant current) into ``out``."""
    n = 6 + (int(p[0]) if p[1] > 0.5 else 0)  # x.shape[0], a constant of a preset's code
    k = np.empty((5, n))  # k1..k4 and the stage point: one allocation
    y = k[4]
    _rhs(p, x, f, cx, cy, k[0])
    for stage in range(1, 4):
        a = h if stage == 3 else 0.5 * h
        for i in range(n):
            y[i] = x[i] + a * k[stage - 1, i]
        _rhs(p, y, f, cx, cy, k[stage])
    for i in range(n):
        out[i] = x[i] + h / 6.0 * (k[0, i] + 2.0 * k[1, i] + 2.0 * k[2, i] + k[3, i])


@njit(cache=True)
def integrate(p, x, f, dt, substeps, cx, cy, out):  # pragma: no cover - compiled
    """``substeps`` RK4 steps over ``dt`` [s] with a constant inertial current (cx, cy) [m/s].

    The simulation plant's integrator (:mod:`rti_mpc.plant`): the same equations as the
    prediction model, at a finer step.
    """
    h = dt / substeps
    y = x.copy()
    for _ in range(substeps):
        _rk4(p, y, f, h, cx, cy, out)
        y[:] = out


# --------------------------------------------------------------------------- parameters


def _matrix(name: str, value: Any, shape: tuple[int, int]) -> np.ndarray:
    array = np.array(value, dtype=float)
    if array.shape != shape or not np.isfinite(array).all():
        raise ValueError(f"FossenParameters.{name}: expected a finite {shape[0]}x{shape[1]} "
                         f"matrix, got {value!r}")
    array.flags.writeable = False
    return array


def _coriolis_tensor(M: np.ndarray, yaw_row: bool) -> np.ndarray:
    """Q with ``sum_jk Q[i, j, k] nu_j nu_k = -(C(nu) nu)_i`` for Fossen's 3-DOF skew C(M).

    ``C(nu) = [[0, 0, -a], [0, 0, b], [a, -b, 0]]`` with ``a = m22 v + m23 r`` and
    ``b = m11 u`` (M symmetrised first), which is linear in nu; ``yaw_row=False`` drops
    the third row (Fossen's Otter neglects the added mass's Munk moment this way).
    """
    Ms = 0.5 * (M + M.T)
    Q = np.zeros((3, 3, 3))
    for k in range(3):
        e = np.zeros(3)
        e[k] = 1.0
        a = Ms[1, 1] * e[1] + Ms[1, 2] * e[2]
        b = Ms[0, 0] * e[0]
        C = np.array([[0.0, 0.0, -a], [0.0, 0.0, b], [a, -b, 0.0]])
        if not yaw_row:
            C[2, :] = 0.0
        Q[:, :, k] = -C  # (C(nu) nu)_i = sum_j C_ij(e_k) nu_k nu_j
    return Q


def mass_matrix_problem(M: np.ndarray) -> str | None:
    """Why the total mass matrix ``M`` (3, 3) is not positive definite, or None if it is.

    Positive definite in the sense of its symmetric part (M itself need not be
    symmetric: Fossen's ``Y_rdot`` and ``N_vdot`` may differ).
    """
    smallest = float(np.linalg.eigvalsh(0.5 * (M + M.T))[0])
    if smallest > 0.0:
        return None
    return (f"M_RB + M_A is not positive definite (the smallest eigenvalue of its symmetric "
            f"part is {smallest:.6g})")


@dataclass(frozen=True, eq=False)
class FossenParameters:
    """The physical parameters of a 3-DOF maneuvering model (SI units throughout).

    Body axes: x forward, y to starboard, z down; the origin is the point the mass
    matrix and the damping are written about (the CG or the CB, as the source uses).
    Velocities ``nu = [u, v, r]`` [m/s, m/s, rad/s], generalized forces
    ``tau = [X, Y, N]`` [N, N, N m]. These fields are also the keys of a scenario's
    ``[vehicle.parameters]`` table (``docs/scenario-format.md``), matrices written as
    arrays of rows.

    Parameters
    ----------
    name : str
        Short name of the vehicle (the Model's name).
    mass_rigid : array_like, shape (3, 3)
        ``M_RB = [[m, 0, 0], [0, m, m x_g], [0, m x_g, I_z]]`` with the mass m [kg], the
        CG's distance ahead of the origin x_g [m] and the yaw inertia about the origin
        I_z [kg m^2]: entries [kg], [kg m] (the off-diagonal ones) and [kg m^2] (yaw).
    mass_added : array_like, shape (3, 3)
        ``M_A = -[[X_udot, 0, 0], [0, Y_vdot, Y_rdot], [0, N_vdot, N_rdot]]``, the added
        mass in the same units as ``mass_rigid``. ``M_RB + M_A`` must be positive
        definite (its symmetric part: the kinetic energy of any motion is positive).
    damping_linear : array_like, shape (3, 3)
        ``D``: the damping force is ``-D nu``; ``D[i, j]`` is force i per velocity j:
        [N s/m] (force per speed), [N s] (force per yaw rate, moment per speed),
        [N m s] (moment per yaw rate).
    damping_quadratic : array_like, shape (3, 3)
        ``D_q``: the damping force ``i`` is ``-sum_j D_q[i, j] |nu_j| nu_j``: [N s^2/m^2],
        [N s^2] (force per yaw rate squared), [N s^2/m] (moment per speed squared),
        [N m s^2] (moment per yaw rate squared).
    lift : array_like, shape (3, 3)
        ``L``: a force ``u L nu`` (body and fin lift of slender hulls: ``Y_uv``, ``Y_ur``,
        ``N_uv``, ``N_ur`` without their added-mass parts, which C_A already holds), in
        the units of ``damping_quadratic`` (force per speed times velocity).
    actuation : array_like, shape (3, nf)
        ``B``: the inputs' generalized forces [X, Y, N] per unit input (for an input in N:
        1 for a force along the axis, the lever arm [m] for its yaw moment); its column
        count sets the number of inputs nf >= 1.
    actuation_uu : array_like, shape (3, nf)
        ``B_uu``: forces ``u^2 B_uu f`` (a rudder: ``Y_uudr`` [N s^2/(m^2 rad)],
        ``N_uudr`` [N s^2/rad]); zeros without a rudder.
    input_names, input_units : sequence of str, length nf
        Name and unit of each input (``"thrust"``, ``"N"``; ``"rudder"``, ``"rad"``).
    input_lower, input_upper : sequence of float, length nf
        Box on the inputs (the actuators' physical limits), in their units,
        ``input_lower <= input_upper`` element by element.
    added_mass_yaw_coriolis : bool
        Keep the yaw row of C_A (the Munk moment). Fossen's Otter drops it. Default true.
    """

    name: str
    mass_rigid: Any
    mass_added: Any
    damping_linear: Any
    damping_quadratic: Any
    lift: Any
    actuation: Any
    actuation_uu: Any
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    input_lower: tuple[float, ...]
    input_upper: tuple[float, ...]
    added_mass_yaw_coriolis: bool = True
    mass: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if not isinstance(self.name, str) or not self.name:
            raise ValueError(f"FossenParameters.name: expected a non-empty string, got {self.name!r}")
        for key in ("mass_rigid", "mass_added", "damping_linear", "damping_quadratic", "lift"):
            set_(self, key, _matrix(key, getattr(self, key), (3, 3)))
        B = np.array(self.actuation, dtype=float)
        if B.ndim != 2 or B.shape[0] != 3 or B.shape[1] < 1 or not np.isfinite(B).all():
            raise ValueError(f"FossenParameters.actuation: expected a finite 3 x nf matrix, "
                             f"got {self.actuation!r}")
        nf = B.shape[1]
        set_(self, "actuation", _matrix("actuation", B, (3, nf)))
        set_(self, "actuation_uu", _matrix("actuation_uu", self.actuation_uu, (3, nf)))
        for key in ("input_names", "input_units"):
            value = getattr(self, key)
            if not isinstance(value, (tuple, list)) or len(value) != nf or not all(
                    isinstance(v, str) for v in value):
                raise ValueError(f"FossenParameters.{key}: expected {nf} strings, got {value!r}")
            set_(self, key, tuple(value))
        for key in ("input_lower", "input_upper"):
            value = np.asarray(getattr(self, key), dtype=float)
            if value.shape != (nf,) or np.isnan(value).any():
                raise ValueError(f"FossenParameters.{key}: expected {nf} numbers, got "
                                 f"{getattr(self, key)!r}")
            set_(self, key, tuple(float(v) for v in value))
        if any(lo > hi for lo, hi in zip(self.input_lower, self.input_upper)):
            raise ValueError("FossenParameters.input_lower: expected input_lower <= input_upper")
        flag("FossenParameters.added_mass_yaw_coriolis", self.added_mass_yaw_coriolis)
        M = self.mass_rigid + self.mass_added
        if np.linalg.cond(M) > 1e12:
            raise ValueError("FossenParameters.mass_rigid: M_RB + M_A is singular")
        # Fossen's M > 0: a mass matrix whose symmetric part has a non-positive eigenvalue
        # gives some motion zero or negative kinetic energy (a sign error in M_A, usually)
        smallest = mass_matrix_problem(M)
        if smallest is not None:
            raise ValueError(f"FossenParameters.mass_rigid: {smallest}")
        M.flags.writeable = False
        set_(self, "mass", M)

    @property
    def nf(self) -> int:
        """Number of inputs."""
        return self.actuation.shape[1]

    def _key(self) -> tuple:
        """Every field's value, arrays as bytes: what equality and the hash compare."""
        values = []
        for name in self.__dataclass_fields__:
            value = getattr(self, name)
            values.append((value.shape, value.tobytes()) if isinstance(value, np.ndarray) else value)
        return tuple(values)

    def __eq__(self, other: object) -> bool:
        # by content (the arrays make the generated __eq__ ambiguous): two loads of the
        # same [vehicle.parameters] are the same vehicle, so their scenarios compare equal
        if not isinstance(other, FossenParameters):
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())


def pack_parameters(params: FossenParameters, lags: Any = None) -> np.ndarray:
    """The flat parameter array the numba helpers read.

    Parameters
    ----------
    params : FossenParameters
    lags : sequence of float, length nf, optional
        First-order actuator time constants [s]; given, the array asks for actuator
        states after the 6 vehicle states (a constant ``<= 0``: that input acts at once).

    Returns
    -------
    ndarray, shape (56 + 7 nf,)
    """
    nf = params.nf
    Q = _coriolis_tensor(params.mass_rigid, True) + _coriolis_tensor(
        params.mass_added, params.added_mass_yaw_coriolis)
    Q[:, 0, :] += params.lift  # u * L[i, k] * nu_k
    T = np.zeros(nf) if lags is None else np.asarray(lags, dtype=float)
    return np.concatenate([
        [float(nf), 0.0 if lags is None else 1.0],
        np.linalg.inv(params.mass).ravel(), Q.ravel(), params.damping_linear.ravel(),
        params.damping_quadratic.ravel(), params.actuation.ravel(), params.actuation_uu.ravel(), T,
    ])


# --------------------------------------------------------------------------- presets
_KNOT = 1852.0 / 3600.0  # m/s
_G = 9.81


def _otter_mass() -> tuple[np.ndarray, np.ndarray, float]:
    """M_RB, M_A (3-DOF) and I_g,z of the Otter USV with its 25 kg payload.

    Source: Fossen, PythonVehicleSimulator, ``vehicles/otter.py``: hull 55 kg with its
    CG at (0.2, 0, -0.2) m, payload 25 kg at (0, 0, -0.35) m, yaw radius of gyration
    0.25 L (L = 2.0 m); added mass X_udot = -0.1 m, Y_vdot = -1.5 m, N_rdot = -1.7 I_g,z
    (m = 55 kg, the hull). The result matches the 41.4 kg m^2 (yaw inertia with added
    mass) that file's heading autopilot uses.
    """
    m_hull, m_pay, length = 55.0, 25.0, 2.0
    m = m_hull + m_pay
    x_g = (m_hull * 0.2 + m_pay * 0.0) / m
    # I_g,z: the hull's own inertia about its CG, moved by Fossen's -m S(r_g)^2 terms
    i_gz = m_hull * (0.25 * length) ** 2 + m_hull * x_g ** 2
    i_z = i_gz + m * x_g ** 2  # about the origin (midships), H(r_g)^T M_CG H(r_g)
    mass_rigid = np.array([[m, 0, 0], [0, m, m * x_g], [0, m * x_g, i_z]])
    mass_added = np.diag([0.1 * m_hull, 1.5 * m_hull, 1.7 * i_gz])
    return mass_rigid, mass_added, i_gz


def _otter(actuation: str) -> FossenParameters:
    """The Otter USV (Maritime Robotics), from Fossen's PythonVehicleSimulator ``otter.py``.

    Damping: X_u = -24.4 g / U_max with U_max = 6 knots (so that full thrust gives the
    6-knot top speed), Y_v = 0, N_r = -M_66 / T_yaw with T_yaw = 1 s, a quadratic yaw
    term 10 |N_r| |r| r, and Fossen's strip-theory cross-flow drag (Hoerner C_D for
    one pontoon, B = 0.25 m, draft T from the 80 kg displacement) reduced to its pure
    sway and pure yaw parts: ``0.5 rho T C_D sum dx`` on |v|v and ``... sum |x|^3 dx``
    on |r|r (the v-r cross terms of the strip integral are left out). Thrust per
    propeller: ``k n|n|`` with the Bollard limits 0.5*24.4*g = 119.7 N forward and
    0.5*13.6*g = 66.7 N astern, at +-0.395 m from the centreline.
    """
    mass_rigid, mass_added, _ = _otter_mass()
    m66 = mass_rigid[2, 2] + mass_added[2, 2]
    u_max = 6.0 * _KNOT
    x_u = 24.4 * _G / u_max
    n_r = m66 / 1.0
    # cross-flow drag (Fossen's crossFlowDrag: 21 strips of L/20 over -L/2..L/2, rho 1026)
    rho, length, b_pont, c_b = 1026.0, 2.0, 0.25, 0.4
    draft = (80.0 / 1025.0) / (2 * c_b * b_pont * length)
    c_d = 1.004  # Hoerner's 2-D curve at B/(2T) = 0.64 (Fossen's gnc.Hoerner table)
    xs = np.linspace(-length / 2, length / 2, 21)
    dx = length / 20
    y_vv = 0.5 * rho * draft * c_d * dx * xs.size
    n_rr = 0.5 * rho * draft * c_d * dx * float(np.sum(np.abs(xs) ** 3))
    damping_linear = np.diag([x_u, 0.0, n_r])
    damping_quadratic = np.diag([0.0, y_vv, 10.0 * n_r + n_rr])
    t_fwd, t_back, arm = 0.5 * 24.4 * _G, 0.5 * 13.6 * _G, 0.395
    common = dict(mass_rigid=mass_rigid, mass_added=mass_added, damping_linear=damping_linear,
                  damping_quadratic=damping_quadratic, lift=np.zeros((3, 3)),
                  added_mass_yaw_coriolis=False)
    if actuation == "propellers":
        # N = -l_1 T_1 - l_2 T_2 with l_1 = -0.395 (port), l_2 = +0.395 (starboard)
        return FossenParameters(
            name="otter", actuation=[[1.0, 1.0], [0.0, 0.0], [arm, -arm]],
            actuation_uu=np.zeros((3, 2)), input_names=("T_port", "T_starboard"),
            input_units=("N", "N"), input_lower=(-t_back, -t_back), input_upper=(t_fwd, t_fwd),
            **common)
    # generalized surge force and yaw moment: the box holds the propellers' reachable set
    # (a rhombus), so its corners (full X with full N) are not reachable
    n_max = arm * (t_fwd + t_back)
    return FossenParameters(
        name="otter_xn", actuation=[[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]],
        actuation_uu=np.zeros((3, 2)), input_names=("X", "N"), input_units=("N", "N m"),
        input_lower=(-2 * t_back, -n_max), input_upper=(2 * t_fwd, n_max), **common)


def _remus100() -> FossenParameters:
    """REMUS 100 AUV, horizontal plane, from Prestero's (2001) MIT/WHOI thesis.

    Coefficients (origin at the centre of buoyancy, x_g = 0): m = 30.48 kg,
    I_z = 3.45 kg m^2; X_udot = -0.93, Y_vdot = -35.5, Y_rdot = N_vdot = 1.93,
    N_rdot = -4.88; X_u|u| = -1.62, Y_v|v| = -1310, Y_r|r| = 0.632, N_v|v| = -3.18,
    N_r|r| = -94.0; combined Y_uv = -28.6, Y_ur = 5.22, N_uv = -24.0, N_ur = -2.0;
    rudder Y_uudr = 9.64, N_uudr = -6.15 (Prestero's tables, as collected with
    Fodrea's revised linear terms in D. Sgarioto's REMUS coefficient file, DSTO 2006).
    Prestero's combined u-v and u-r terms include the added-mass Coriolis parts
    (Y_ura = X_udot, N_uva = Y_vdot - X_udot, N_ura = Y_rdot), which C_A here holds, so
    the lift matrix takes the rest: Y_ur 5.22 + 0.93, N_uv -24.0 + 34.57, N_ur -2.0 - 1.93.
    Thrust: 0..3.86 N, Prestero's propeller thrust at 1500 rpm (his trial speed
    1.5 m/s; no astern thrust in his model). Rudder: +-15 deg, our choice (Prestero's
    fin lift is linear in the angle, valid at small angles only; Fossen's remus100.py
    allows 30 deg on its weaker rudder model); a positive angle gives a negative yaw
    moment (N_uudr < 0: the craft turns to port). At full thrust and rudder it turns on a
    circle of 11.7 m diameter at 1.27 m/s (tests/test_fossen.py).

    Turning radius, and why the rudder is Prestero's: the 21-24 m of issue 11 is what
    Fossen's whole 6-DOF ``remus100.py`` gives, not a published trial of the vehicle (none
    was found in the sources searched). Its rudder is a single 0.10 x 0.05 m fin with
    C_L = 0.5 per rad at x_r = -0.8 m, i.e. Y_uudr = 0.5 rho A_r C_L = 1.28 and N_uudr =
    -1.03, a sixth of Prestero's; put into this hull it turns on a 9.9 m radius at 15 deg
    (8.4 m at 30 deg), so most of that model's wide turn comes from its hull terms (linear
    damping from time constants, cross-flow drag), which are estimates, not Prestero's
    fitted and trial-checked coefficients. Fodrea's revised linear rudder terms (in
    Sgarioto's DSTO coefficient file, used by Hall and Anstee, DSTO-TR-2576) are the
    theoretical fin lift ``rho c_L_alpha S_fin`` (rho 1030, c_L_alpha 3.12, S_fin
    0.00665 m^2, x_fin -0.6827 m) divided by 3.5: Y_uudr 6.11, N_uudr -4.17, a 6.7 m radius at
    15 deg. So the preset keeps Prestero's tabled values; a weaker rudder is one override
    away (``[vehicle.parameters] actuation_uu``, docs/scenario-format.md). The radii are
    checked in tests/test_fossen.py.
    """
    x_udot, y_vdot, y_rdot, n_vdot, n_rdot = -0.93, -35.5, 1.93, 1.93, -4.88
    mass_rigid = np.diag([30.48, 30.48, 3.45])
    mass_added = -np.array([[x_udot, 0, 0], [0, y_vdot, y_rdot], [0, n_vdot, n_rdot]])
    lift = np.array([[0.0, 0.0, 0.0],
                     [0.0, -28.6, 5.22 - x_udot],
                     [0.0, -24.0 - (y_vdot - x_udot), -2.0 - y_rdot]])
    damping_quadratic = np.array([[1.62, 0, 0], [0, 1310.0, -0.632], [0, 3.18, 94.0]])
    delta_max = math.radians(15.0)
    return FossenParameters(
        name="remus100", mass_rigid=mass_rigid, mass_added=mass_added,
        damping_linear=np.zeros((3, 3)), damping_quadratic=damping_quadratic, lift=lift,
        actuation=[[1.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
        actuation_uu=[[0.0, 0.0], [0.0, 9.64], [0.0, -6.15]],
        input_names=("thrust", "rudder"), input_units=("N", "rad"),
        input_lower=(0.0, -delta_max), input_upper=(3.86, delta_max))


def _supply() -> FossenParameters:
    """A 76.2 m offshore supply vessel, fully actuated, from Fossen's ``supply.py``.

    Fossen, Sagatun and Sorensen (1996), in the bis system (Fossen 2021, app. D):
    m = 6.0e6 kg, L = 76.2 m, M = m T^-1 M'' T^-1 and D = m sqrt(g/L) T^-1 D'' T^-1
    with T^-1 = diag(1, 1, L), M'' = [[1.1274, 0, 0], [0, 1.8902, -0.0744],
    [0, -0.0744, 0.1278]], D'' = [[0.0358, 0, 0], [0, 0.1183, -0.0124],
    [0, -0.0041, 0.0308]]. The identified M is the total (rigid body and added mass);
    C is Fossen's 3-DOF skew form of it (the source's DP model leaves C out, which is
    valid only at low speed). Inputs: the generalized forces [X, Y, N]; their box
    comes from the thrusters (thrust = K n|n|, K = 17.6 for the two main propellers at
    160 rpm, 2.4 for the two bow tunnel thrusters at 250 rpm, arms 30 m and 22 m):
    X from both mains, Y from both tunnels, N from the tunnels alone (the mains are
    busy with X), a conservative box inside the allocation's reachable set.
    """
    m, length = 6.0e6, 76.2
    t_inv = np.diag([1.0, 1.0, length])
    m_bis = np.array([[1.1274, 0, 0], [0, 1.8902, -0.0744], [0, -0.0744, 0.1278]])
    d_bis = np.array([[0.0358, 0, 0], [0, 0.1183, -0.0124], [0, -0.0041, 0.0308]])
    mass = m * t_inv @ m_bis @ t_inv
    damping = m * math.sqrt(_G / length) * t_inv @ d_bis @ t_inv
    x_max = 2 * 17.6 * 160.0 ** 2
    y_max = 2 * 2.4 * 250.0 ** 2
    n_max = (30.0 + 22.0) * 2.4 * 250.0 ** 2
    return FossenParameters(
        name="supply", mass_rigid=mass, mass_added=np.zeros((3, 3)), damping_linear=damping,
        damping_quadratic=np.zeros((3, 3)), lift=np.zeros((3, 3)), actuation=np.eye(3),
        actuation_uu=np.zeros((3, 3)), input_names=("X", "Y", "N"), input_units=("N", "N", "N m"),
        input_lower=(-x_max, -y_max, -n_max), input_upper=(x_max, y_max, n_max))


_PRESET_PARAMETERS = {
    "otter": _otter("propellers"),
    "otter_xn": _otter("surge_yaw"),
    "remus100": _remus100(),
    "supply": _supply(),
}
PRESETS = tuple(_PRESET_PARAMETERS)
"""Names :func:`preset` accepts."""

# module-level constants: numba freezes them into the wrappers below, which therefore cache.
# The wrappers are compiled lazily (no signature at decoration; Model compiles them for
# DYNAMICS_SIGNATURE, JACOBIANS_SIGNATURE and LINEARISATION_SIGNATURE, from the cache):
# importing the package then costs no numba work for presets nobody uses.
_P_OTTER = pack_parameters(_PRESET_PARAMETERS["otter"])
_P_OTTER_XN = pack_parameters(_PRESET_PARAMETERS["otter_xn"])
_P_REMUS100 = pack_parameters(_PRESET_PARAMETERS["remus100"])
_P_SUPPLY = pack_parameters(_PRESET_PARAMETERS["supply"])

# Repeated on purpose, three per preset: numba caches only a module-level function, and
# only one whose constant array is named in its body (a factory's closures are not cached).
# The Jacobians call the one-pass linearisation (the step costs next to nothing inside the
# chain rule), so the chain rule, most of a model's compile time, is compiled once.
# A new preset adds its array, its three and its row in _PRESET_FUNCTIONS.


@njit(cache=True)
def _otter_step(x, u, dt, out):  # pragma: no cover - compiled
    _rk4(_P_OTTER, x, u, dt, 0.0, 0.0, out)


@njit(cache=True)
def _otter_lin(x, u, dt, out, A, B):  # pragma: no cover - compiled
    _rk4_linearisation(_P_OTTER, x, u, dt, out, A, B)


@njit(cache=True)
def _otter_jac(x, u, dt, A, B):  # pragma: no cover - compiled
    _otter_lin(x, u, dt, np.empty(x.shape[0]), A, B)


@njit(cache=True)
def _otter_xn_step(x, u, dt, out):  # pragma: no cover - compiled
    _rk4(_P_OTTER_XN, x, u, dt, 0.0, 0.0, out)


@njit(cache=True)
def _otter_xn_lin(x, u, dt, out, A, B):  # pragma: no cover - compiled
    _rk4_linearisation(_P_OTTER_XN, x, u, dt, out, A, B)


@njit(cache=True)
def _otter_xn_jac(x, u, dt, A, B):  # pragma: no cover - compiled
    _otter_xn_lin(x, u, dt, np.empty(x.shape[0]), A, B)


@njit(cache=True)
def _remus100_step(x, u, dt, out):  # pragma: no cover - compiled
    _rk4(_P_REMUS100, x, u, dt, 0.0, 0.0, out)


@njit(cache=True)
def _remus100_lin(x, u, dt, out, A, B):  # pragma: no cover - compiled
    _rk4_linearisation(_P_REMUS100, x, u, dt, out, A, B)


@njit(cache=True)
def _remus100_jac(x, u, dt, A, B):  # pragma: no cover - compiled
    _remus100_lin(x, u, dt, np.empty(x.shape[0]), A, B)


@njit(cache=True)
def _supply_step(x, u, dt, out):  # pragma: no cover - compiled
    _rk4(_P_SUPPLY, x, u, dt, 0.0, 0.0, out)


@njit(cache=True)
def _supply_lin(x, u, dt, out, A, B):  # pragma: no cover - compiled
    _rk4_linearisation(_P_SUPPLY, x, u, dt, out, A, B)


@njit(cache=True)
def _supply_jac(x, u, dt, A, B):  # pragma: no cover - compiled
    _supply_lin(x, u, dt, np.empty(x.shape[0]), A, B)


_PRESET_FUNCTIONS = {
    "otter": (_otter_step, _otter_jac, _otter_lin),
    "otter_xn": (_otter_xn_step, _otter_xn_jac, _otter_xn_lin),
    "remus100": (_remus100_step, _remus100_jac, _remus100_lin),
    "supply": (_supply_step, _supply_jac, _supply_lin),
}


def _closure_functions(p: np.ndarray) -> tuple[Any, Any, Any]:
    """Dynamics, Jacobians and both at once for a run-time parameter array (not cached)."""
    p = p.copy()  # frozen into the closure's compiled code

    @njit(DYNAMICS_SIGNATURE)
    def step(x, u, dt, out):  # pragma: no cover - compiled
        _rk4(p, x, u, dt, 0.0, 0.0, out)

    @njit(LINEARISATION_SIGNATURE)
    def linearisation(x, u, dt, out, A, B):  # pragma: no cover - compiled
        _rk4_linearisation(p, x, u, dt, out, A, B)

    @njit(JACOBIANS_SIGNATURE)
    def jacobians(x, u, dt, A, B):  # pragma: no cover - compiled
        linearisation(x, u, dt, np.empty(x.shape[0]), A, B)

    return step, jacobians, linearisation


def _patterns(nf: int, lag: bool) -> tuple[np.ndarray, np.ndarray]:
    """Where the RK4 step's Jacobians can be non-zero.

    Nothing depends on the position (x, y), and the velocities and actuator states do
    not depend on the pose (no current in the prediction model); an actuator state
    depends only on itself and its own command.
    """
    n = 6 + (nf if lag else 0)
    A = np.ones((n, n), dtype=bool)
    A[:, 0:2] = False
    A[0, 0] = A[1, 1] = True
    A[2:, 2] = False
    A[2, 2] = True
    B = np.ones((n, nf), dtype=bool)
    if lag:
        A[6:, :] = False
        B[6:, :] = False
        for j in range(nf):
            A[6 + j, 6 + j] = True
            B[6 + j, j] = True
    return A, B


_MODEL_PARAMETERS: "weakref.WeakKeyDictionary[Model, tuple[FossenParameters, Any]]" = \
    weakref.WeakKeyDictionary()


def _build(params: FossenParameters, functions: tuple[Any, Any, Any], lags: Any) -> Model:
    nf = params.nf
    state_names = ["x", "y", "psi", "u", "v", "r"]
    state_units = ["m", "m", "rad", "m/s", "m/s", "rad/s"]
    if lags is not None:
        state_names += [f"{name}_actual" for name in params.input_names]
        state_units += list(params.input_units)
    A, B = _patterns(nf, lags is not None)
    model = Model(
        name=params.name if lags is None else f"{params.name}_lag",
        state_names=tuple(state_names), state_units=tuple(state_units),
        input_names=params.input_names, input_units=params.input_units,
        input_lower=params.input_lower, input_upper=params.input_upper,
        dynamics=functions[0], jacobians=functions[1], linearisation=functions[2],
        position_indices=(0, 1), heading_index=2, speed_indices=(3, 4),
        a_pattern=A, b_pattern=B,
    )
    _MODEL_PARAMETERS[model] = (params, lags)
    return model


def fossen3dof_model(params: FossenParameters, lags: Any = None) -> Model:
    """A 3-DOF maneuvering model from run-time parameters (JIT-compiled, not cached).

    Parameters
    ----------
    params : FossenParameters
        The vehicle.
    lags : sequence of float, length nf, optional
        First-order actuator time constants [s], all positive: the model then has
        ``6 + nf`` states, the last ``nf`` the actual forces, and its inputs are the
        commands.

    Returns
    -------
    Model
        One explicit RK4 step per sample and its exact Jacobians. Compiling them takes
        12-16 s per call (measured; numba cannot cache a closure); the presets are cached.
    """
    if not isinstance(params, FossenParameters):
        raise ValueError(f"params: expected FossenParameters, got {type(params).__name__}")
    if lags is not None:
        lags = vector("lags", lags, params.nf, positive=True)
    return _build(params, _closure_functions(pack_parameters(params, lags)), lags)


def preset(name: str, lags: Any = None) -> Model:
    """A preset vehicle as a :class:`Model`.

    Parameters
    ----------
    name : str
        One of :data:`PRESETS`: ``"otter"`` (two fixed propellers, inputs
        ``[T_port, T_starboard]`` in N, each -66.7..119.7), ``"otter_xn"`` (the same
        craft commanded by surge force and yaw moment ``[X, N]``, no sway input),
        ``"remus100"`` (inputs ``[thrust, rudder]``, N and rad: 0..3.86 N, +-15 deg) and
        ``"supply"`` (fully actuated, ``[X, Y, N]`` in N, N, N m).
    lags : sequence of float, optional
        Actuator time constants [s]: see :func:`fossen3dof_model` (then not cached).

    Returns
    -------
    Model
        States ``[x, y, psi, u, v, r]`` (plus the actuator states with ``lags``).

    Notes
    -----
    The functions load from numba's cache: a preset's Model takes about 20 ms to build
    in a new process (measured); the first use after an install compiles them, with
    the kernels (otter-circle's first step then took 33-56 s on the 2-core VM, the
    built-in circle's 12-20 s).
    """
    if name not in _PRESET_PARAMETERS:
        raise ValueError(f"preset: expected one of {', '.join(PRESETS)}, got {name!r}")
    if lags is not None:
        return fossen3dof_model(_PRESET_PARAMETERS[name], lags)
    return _build(_PRESET_PARAMETERS[name], _PRESET_FUNCTIONS[name], None)


def fossen_parameters(source: Any) -> tuple[FossenParameters, Any]:
    """The parameters (and actuator lags, or None) behind a preset name or a model of this module.

    Parameters
    ----------
    source : str, FossenParameters or Model
        A preset name, parameters, or a Model made by :func:`preset` / :func:`fossen3dof_model`.

    Returns
    -------
    (FossenParameters, tuple of float or None)
    """
    if isinstance(source, FossenParameters):
        return source, None
    if isinstance(source, str):
        if source not in _PRESET_PARAMETERS:
            raise ValueError(f"preset: expected one of {', '.join(PRESETS)}, got {source!r}")
        return _PRESET_PARAMETERS[source], None
    if isinstance(source, Model) and source in _MODEL_PARAMETERS:
        return _MODEL_PARAMETERS[source]
    raise ValueError("model: expected a preset name, FossenParameters or a model made by "
                     f"rti_mpc.models.preset / fossen3dof_model, got {source!r}")
