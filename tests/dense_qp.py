"""Dense, plain-numpy assembly of the RTI QP, written from the problem statement.

Independent of the numba kernels and of ``rti_mpc.backends.sparse_layout``: only the
documented variable and row ordering is shared.

Variables (absolute values, not deltas)::

    z = [x_0 .. x_N, w_0 .. w_{Nc-1}, s_{1,0} .. s_{N,n_obs-1}]

Gauss-Newton around ``zbar``: with the residual vector ``r(z)`` and its
Jacobian ``Jr`` at ``zbar``,
``||r(zbar) + Jr (z - zbar)||^2 = constant + 0.5 z'Hz + q'z`` with
``H = 2 Jr'Jr`` and ``q = 2 Jr'r - H zbar``; the slack cost
``slack_weight s^2 + slack_weight_linear s`` is added on top.

Constraint rows: ``x_0 = x0`` (3), linearised Euler dynamics (3 N), input box
(3 Nc), optional rate bounds (3 Nc), clearance half-planes (N n_obs) and slack
non-negativity (N n_obs; an inactive obstacle's slacks are held at zero).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BIG = 1e30  # OSQP's infinity


def wrap(angle: float) -> float:
    """Wrap into (-pi, pi] (direct formula)."""
    return angle - 2.0 * math.pi * math.ceil((angle - math.pi) / (2.0 * math.pi))


def rot(psi: float) -> np.ndarray:
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def drot(psi: float) -> np.ndarray:
    """d J(psi) / d psi."""
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[-s, -c, 0.0], [c, -s, 0.0], [0.0, 0.0, 0.0]])


def nearest_point(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Nearest point of the segment a-b to p."""
    d = b - a
    L2 = float(d @ d)
    t = 0.0 if L2 == 0.0 else min(max(float((p - a) @ d) / L2, 0.0), 1.0)
    return a + t * d


@dataclass
class DenseQp:
    """A dense QP ``min 0.5 z'Hz + q'z + constant  s.t.  l <= Az <= u``."""

    H: np.ndarray
    q: np.ndarray
    A: np.ndarray
    l: np.ndarray  # noqa: E741
    u: np.ndarray
    constant: float
    zbar: np.ndarray
    cost_at_zbar: float  # the NLP cost r'r (+ increments) at the linearisation point
    residual: np.ndarray
    jacobian: np.ndarray

    def model(self, z: np.ndarray) -> float:
        """Gauss-Newton model (with slack terms) at z."""
        return float(self.constant + 0.5 * z @ self.H @ z + self.q @ z)


def _assemble(
    *, N, Nc, dt, state_weight, R, Rd, lm, ref, x_lin, w_lin, x0, nu_prev,
    upper, rate_upper, has_rates, obstacles=None, S=0.0, zeta=1.0, obstacle_range=math.inf,
    n_hs=0, margin=0.0, slack_weight=0.0, slack_weight_linear=0.0,
) -> DenseQp:
    """Assemble the dense QP; see the module docstring.

    ``state_weight`` has shape (N+1, 3) (row 0 unused); ``obstacles`` is
    ``(a, b, radius, active)`` or None.
    """
    x_lin = np.asarray(x_lin, float).reshape(N + 1, 3)
    w_lin = np.asarray(w_lin, float).reshape(Nc, 3)
    nx, nw, ns = 3 * (N + 1), 3 * Nc, N * n_hs
    n = nx + nw + ns

    def xi(k):
        return 3 * k

    def wi(j):
        return nx + 3 * j

    def si(k, o):  # k = 1..N
        return nx + nw + (k - 1) * n_hs + o

    zbar = np.zeros(n)
    zbar[:nx] = x_lin.ravel()
    zbar[nx:nx + nw] = w_lin.ravel()

    res: list[float] = []
    jac: list[np.ndarray] = []

    def add(value, entries):
        row = np.zeros(n)
        for index, coeff in entries:
            row[index] += coeff
        res.append(value)
        jac.append(row)

    for k in range(1, N + 1):
        j = min(k - 1, Nc - 1)
        e = x_lin[k] - ref[k]
        e[2] = wrap(e[2])
        for i in range(3):
            sw = math.sqrt(state_weight[k, i])
            add(sw * e[i], [(xi(k) + i, sw)])
        for i in range(3):
            sr = math.sqrt(R[i])
            add(sr * w_lin[j, i], [(wi(j) + i, sr)])
        if obstacles is not None and S > 0.0:
            a, b, radius, active = obstacles
            p = x_lin[k, :2]
            for o in range(len(radius)):
                if not active[o]:
                    continue
                c = nearest_point(p, a[o], b[o])
                dist = float(np.hypot(*(p - c)))
                d = dist - radius[o]
                if d >= obstacle_range:
                    continue
                dc = max(d, 0.0)
                g = 1.0 / math.sqrt(dc * dc + zeta)
                if math.isfinite(obstacle_range):
                    g -= 1.0 / math.sqrt(obstacle_range ** 2 + zeta)
                dg = -d / (d * d + zeta) ** 1.5 if d > 0.0 else 0.0
                normal = (p - c) / dist
                sq = math.sqrt(S)
                for axis in range(2):
                    speed = w_lin[j, axis]
                    add(sq * speed * g, [
                        (xi(k), sq * speed * dg * normal[0]),
                        (xi(k) + 1, sq * speed * dg * normal[1]),
                        (wi(j) + axis, sq * g),
                    ])
    for j in range(Nc):
        prev = nu_prev if j == 0 else w_lin[j - 1]
        for i in range(3):
            sd = math.sqrt(Rd[i])
            entries = [(wi(j) + i, sd)]
            if j > 0:
                entries.append((wi(j - 1) + i, -sd))
            add(sd * (w_lin[j, i] - prev[i]), entries)
    if lm > 0.0:
        for j in range(Nc):
            for i in range(3):
                add(0.0, [(wi(j) + i, math.sqrt(lm))])

    r = np.array(res)
    Jr = np.array(jac).reshape(len(res), n)
    H = 2.0 * Jr.T @ Jr
    q = 2.0 * Jr.T @ r - H @ zbar
    constant = float(r @ r - 2.0 * r @ Jr @ zbar + zbar @ Jr.T @ Jr @ zbar)
    for index in range(nx + nw, n):
        H[index, index] += 2.0 * slack_weight
        q[index] += slack_weight_linear

    # ---------------------------------------------------------- constraints
    rows_A, rows_l, rows_u = [], [], []

    def con(entries, lo, hi):
        row = np.zeros(n)
        for index, coeff in entries:
            row[index] += coeff
        rows_A.append(row)
        rows_l.append(lo)
        rows_u.append(hi)

    for i in range(3):
        con([(xi(0) + i, 1.0)], x0[i], x0[i])
    for k in range(N):
        j = min(k, Nc - 1)
        xb, nub = x_lin[k], w_lin[j]
        Ak = np.eye(3) + dt * np.outer(drot(xb[2]) @ nub, [0.0, 0.0, 1.0])
        Bk = dt * rot(xb[2])
        f = xb + dt * rot(xb[2]) @ nub
        rhs = f - Ak @ xb - Bk @ nub
        for i in range(3):
            entries = [(xi(k + 1) + i, 1.0)]
            entries += [(xi(k) + m, -Ak[i, m]) for m in range(3)]
            entries += [(wi(j) + m, -Bk[i, m]) for m in range(3)]
            con(entries, rhs[i], rhs[i])
    for j in range(Nc):
        for i in range(3):
            con([(wi(j) + i, 1.0)], -upper[i], upper[i])
    if has_rates:
        for j in range(Nc):
            for i in range(3):
                step = rate_upper[i] * dt
                entries = [(wi(j) + i, 1.0)]
                base = nu_prev[i] if j == 0 else 0.0
                if j > 0:
                    entries.append((wi(j - 1) + i, -1.0))
                if math.isfinite(step):
                    con(entries, base - step, base + step)
                else:
                    con(entries, -BIG, BIG)
    if n_hs:
        a, b, radius, active = obstacles
        for k in range(1, N + 1):
            p = x_lin[k, :2]
            for o in range(n_hs):
                if not active[o]:
                    con([(si(k, o), 1.0)], -BIG, BIG)
                    continue
                c = nearest_point(p, a[o], b[o])
                normal = (p - c) / np.hypot(*(p - c))
                con([(xi(k), normal[0]), (xi(k) + 1, normal[1]), (si(k, o), 1.0)],
                    radius[o] + margin + float(normal @ c), BIG)
        for k in range(1, N + 1):
            for o in range(n_hs):
                # an inactive obstacle's slack is held at zero (it has nothing to relax)
                con([(si(k, o), 1.0)], 0.0, BIG if active[o] else 0.0)

    return DenseQp(
        H=H, q=q, A=np.array(rows_A), l=np.array(rows_l), u=np.array(rows_u),
        constant=constant, zbar=zbar, cost_at_zbar=float(r @ r), residual=r, jacobian=Jr,
    )


def tracker_qp(settings, ref, x_lin, w_lin, x0, nu_prev) -> DenseQp:
    """Dense QP of the tracker (``TrackerSettings``) at the linearisation point."""
    N, Nc = settings.horizon, settings.control_horizon
    state_weight = np.zeros((N + 1, 3))
    state_weight[1:N] = settings.Q
    state_weight[N] = settings.Q_terminal
    lim = settings.limits
    return _assemble(
        N=N, Nc=Nc, dt=settings.dt, state_weight=state_weight, R=np.array(settings.R),
        Rd=np.array(settings.R_delta), lm=settings.solver.input_regularization,
        ref=np.asarray(ref, float), x_lin=x_lin, w_lin=w_lin, x0=np.asarray(x0, float),
        nu_prev=np.asarray(nu_prev, float), upper=lim.upper, rate_upper=lim.rate_upper,
        has_rates=lim.has_rate_limits,
    )


def replanner_qp(settings, ref, obstacles, x_lin, w_lin, x0, nu_prev) -> DenseQp:
    """Dense QP of the re-planner (``ReplannerSettings``) at the linearisation point.

    ``obstacles`` is ``(a (n,2), b (n,2), inflated radius (n,), active (n,))``.
    The half-plane normals are never tilted: use configurations where the
    library's tilt does not trigger.
    """
    N, Nc = settings.horizon, settings.control_horizon
    state_weight = np.zeros((N + 1, 3))
    state_weight[1:] = settings.Q
    lim = settings.limits
    a, b, radius, active = obstacles
    n_hs = len(radius) if settings.hard_clearance and len(radius) > 0 else 0
    solver = settings.solver
    return _assemble(
        N=N, Nc=Nc, dt=settings.dt, state_weight=state_weight, R=np.array(settings.R),
        Rd=np.array(settings.R_delta), lm=solver.input_regularization,
        ref=np.asarray(ref, float), x_lin=x_lin, w_lin=w_lin, x0=np.asarray(x0, float),
        nu_prev=np.asarray(nu_prev, float), upper=lim.upper, rate_upper=lim.rate_upper,
        has_rates=lim.has_rate_limits, obstacles=(a, b, radius, active), S=settings.S_obs,
        zeta=settings.zeta, obstacle_range=settings.obstacle_range, n_hs=n_hs,
        margin=settings.clearance_margin, slack_weight=solver.slack_weight,
        slack_weight_linear=solver.slack_weight_linear,
    )
