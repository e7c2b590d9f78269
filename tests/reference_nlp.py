"""Independent reference implementation of the tracker and re-planner NLPs.

This module is deliberately written from the mathematical problem statement
only, in plain numpy/scipy, without importing anything from ``rti_mpc``.  It is
used by the test-suite as a slow but trustworthy oracle: the library's
converged solutions are compared against the solutions computed here.

Model
-----
State ``x = [px, py, psi]``, input ``nu = [u, v, r]`` and explicit Euler
integration of the planar kinematic model::

    x_{k+1} = x_k + dt * J(psi_k) @ nu_k,
    J(psi) = [[cos psi, -sin psi, 0],
              [sin psi,  cos psi, 0],
              [0,        0,       1]].

The decision variables are ``W`` with shape ``(Nc, 3)``; the input applied at
step ``k = 0..N-1`` is ``nu_k = W[min(k, Nc - 1)]`` (inputs after the control
horizon are held).  ``x_0 = eta0`` is given.

Costs
-----
With ``e_k = x_k - ref_k`` (heading component wrapped into ``(-pi, pi]``) and
the increment term
``D = sum_{j=0}^{Nc-1} (W_j - W_{j-1})' diag(Rd) (W_j - W_{j-1})``,
``W_{-1} = nu_prev``:

* tracker:
  ``sum_{k=1}^{N-1} e_k' diag(Q) e_k + e_N' diag(Q0) e_N
  + sum_{k=0}^{N-1} nu_k' diag(R) nu_k + D``;
* re-planner:
  ``sum_{k=1}^{N} e_k' diag(Q) e_k + sum_{k=0}^{N-1} nu_k' diag(R) nu_k + D
  + sum_{k=1}^{N} sum_o S (u_{k-1}^2 + v_{k-1}^2) g(d_{k,o})^2``
  with ``d_{k,o} = max(dist((px_k, py_k), [a_o, b_o]) - rho_o, 0)`` and
  ``g(d) = 1/sqrt(d^2 + zeta) - 1/sqrt(rng^2 + zeta)`` if ``d < rng`` else 0.

Constraints
-----------
Box bounds ``|W[:, i]| <= ubound[i]``, optional rate bounds
``|W_j - W_{j-1}| <= dmax * dt`` (component-wise, ``inf`` entries are ignored)
and, for the re-planner, optional clearance constraints
``dist_{k,o} - rho_o >= margin`` for ``k = 1..N`` and every obstacle ``o``.

Gradients are computed analytically by reverse accumulation (adjoint) through
the rollout; constraint jacobians use forward sensitivities of the rollout.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import minimize, nnls

__all__ = [
    "TrackerProblem",
    "ReplannerProblem",
    "wrap",
    "rotation",
    "rollout",
    "rollout_sensitivity",
    "segment_distance",
    "tracker_cost",
    "replanner_cost",
    "cost_function",
    "gradient",
    "rate_constraints",
    "rate_constraints_jacobian",
    "clearance_constraints",
    "clearance_constraints_jacobian",
    "box_bounds",
    "solve",
    "kkt_residual",
    "constrained_kkt_residual",
]


# ---------------------------------------------------------------------------
# Problem data
# ---------------------------------------------------------------------------


def _vec3(value, name):
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.full(3, float(arr[0]))
    if arr.shape != (3,):
        raise ValueError(f"{name} must have 3 entries, got shape {arr.shape}")
    return arr


@dataclass
class TrackerProblem:
    """Data of the tracker optimal control problem.

    Parameters
    ----------
    eta0 : array_like, shape (3,)
        Initial state ``[px, py, psi]``.
    ref : array_like, shape (N + 1, 3)
        Reference states; row 0 is unused.
    N : int
        Prediction horizon.
    Nc : int
        Control horizon, ``1 <= Nc <= N``.
    dt : float
        Euler step [s].
    Q : array_like, shape (3,)
        Diagonal stage state weight (steps ``1..N-1``).
    Q0 : array_like, shape (3,) or None
        Diagonal terminal state weight (step ``N``); ``None`` means ``Q``.
    R : array_like, shape (3,)
        Diagonal input weight.
    Rd : array_like, shape (3,)
        Diagonal input-increment weight.
    nu_prev : array_like, shape (3,)
        Previously applied input, ``W_{-1}``.
    ubound : array_like, shape (3,)
        Box bound ``|W[:, i]| <= ubound[i]`` (``inf`` allowed).
    dmax : array_like, shape (3,) or None
        Rate bound ``|W_j - W_{j-1}| <= dmax * dt``; ``None`` or ``inf``
        entries mean no bound.
    """

    eta0: np.ndarray
    ref: np.ndarray
    N: int
    Nc: int
    dt: float
    Q: np.ndarray
    Q0: np.ndarray | None
    R: np.ndarray
    Rd: np.ndarray
    nu_prev: np.ndarray
    ubound: np.ndarray
    dmax: np.ndarray | None = None

    def __post_init__(self):
        self.N = int(self.N)
        self.Nc = int(self.Nc)
        self.dt = float(self.dt)
        if not 1 <= self.Nc <= self.N:
            raise ValueError("need 1 <= Nc <= N")
        self.eta0 = _vec3(self.eta0, "eta0")
        self.ref = np.asarray(self.ref, dtype=float).reshape(self.N + 1, 3)
        self.Q = _vec3(self.Q, "Q")
        self.Q0 = self.Q.copy() if self.Q0 is None else _vec3(self.Q0, "Q0")
        self.R = _vec3(self.R, "R")
        self.Rd = _vec3(self.Rd, "Rd")
        self.nu_prev = _vec3(self.nu_prev, "nu_prev")
        self.ubound = _vec3(self.ubound, "ubound")
        self.dmax = np.full(3, np.inf) if self.dmax is None else _vec3(self.dmax, "dmax")

    def state_weights(self):
        """Return the per-step diagonal state weights, shape ``(N + 1, 3)``."""
        w = np.zeros((self.N + 1, 3))
        w[1 : self.N] = self.Q
        w[self.N] = self.Q0
        return w


@dataclass
class ReplannerProblem:
    """Data of the re-planner optimal control problem.

    Parameters
    ----------
    eta0, ref, N, Nc, dt, Q, R, Rd, nu_prev, ubound, dmax
        As in :class:`TrackerProblem` (``Q`` weighs steps ``1..N``).
    S : float
        Obstacle-penalty weight.
    zeta : float
        Smoothing constant of the potential ``g``.
    rng : float
        Obstacle range; ``inf`` means ``g`` is never cut.
    a, b : array_like, shape (n, 2) or (N + 1, n, 2)
        Segment end points of the ``n`` obstacles (``a == b`` for a point); with a
        leading stage axis, step ``k`` uses ``a[k], b[k]`` (moving obstacles, where
        they are at step k's time).
    rho : array_like, shape (n,)
        Inflated radii.
    clearance : bool
        Whether to impose ``dist_{k,o} - rho_o >= margin``.
    margin : float
        Clearance margin.
    """

    eta0: np.ndarray
    ref: np.ndarray
    N: int
    Nc: int
    dt: float
    Q: np.ndarray
    R: np.ndarray
    Rd: np.ndarray
    nu_prev: np.ndarray
    ubound: np.ndarray
    dmax: np.ndarray | None = None
    S: float = 0.0
    zeta: float = 1.0
    rng: float = np.inf
    a: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    b: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    rho: np.ndarray = field(default_factory=lambda: np.zeros(0))
    clearance: bool = False
    margin: float = 0.0

    def __post_init__(self):
        self.N = int(self.N)
        self.Nc = int(self.Nc)
        self.dt = float(self.dt)
        if not 1 <= self.Nc <= self.N:
            raise ValueError("need 1 <= Nc <= N")
        self.eta0 = _vec3(self.eta0, "eta0")
        self.ref = np.asarray(self.ref, dtype=float).reshape(self.N + 1, 3)
        self.Q = _vec3(self.Q, "Q")
        self.R = _vec3(self.R, "R")
        self.Rd = _vec3(self.Rd, "Rd")
        self.nu_prev = _vec3(self.nu_prev, "nu_prev")
        self.ubound = _vec3(self.ubound, "ubound")
        self.dmax = np.full(3, np.inf) if self.dmax is None else _vec3(self.dmax, "dmax")
        self.S = float(self.S)
        self.zeta = float(self.zeta)
        self.rng = float(self.rng)
        self.a = np.asarray(self.a, dtype=float)
        self.b = np.asarray(self.b, dtype=float)
        if self.a.ndim == 3:
            if self.a.shape[0] != self.N + 1 or self.b.shape != self.a.shape:
                raise ValueError("per-step a, b must have shape (N + 1, n, 2)")
        else:
            self.a = self.a.reshape(-1, 2)
            self.b = self.b.reshape(-1, 2)
        self.rho = np.asarray(self.rho, dtype=float).reshape(-1)
        if not (self.a.shape[-2] == self.b.shape[-2] == self.rho.shape[0]):
            raise ValueError("a, b and rho must describe the same number of obstacles")
        self.clearance = bool(self.clearance)
        self.margin = float(self.margin)

    def state_weights(self):
        """Return the per-step diagonal state weights, shape ``(N + 1, 3)``."""
        w = np.zeros((self.N + 1, 3))
        w[1:] = self.Q
        return w

    def segments(self, k):
        """Obstacle segment ends ``(a, b)``, each ``(n, 2)``, at step ``k``."""
        if self.a.ndim == 3:
            return self.a[k], self.b[k]
        return self.a, self.b


# ---------------------------------------------------------------------------
# Model
# ---------------------------------------------------------------------------


def wrap(angle):
    """Wrap angles into ``(-pi, pi]``.

    Parameters
    ----------
    angle : float or array_like
        Angle(s) in radians.

    Returns
    -------
    float or numpy.ndarray
        Equivalent angle(s) in ``(-pi, pi]``.
    """
    return np.pi - np.mod(np.pi - np.asarray(angle, dtype=float), 2.0 * np.pi)


def rotation(psi):
    """Return the kinematic rotation matrix ``J(psi)``.

    Parameters
    ----------
    psi : float
        Heading [rad].

    Returns
    -------
    numpy.ndarray, shape (3, 3)
        ``[[cos, -sin, 0], [sin, cos, 0], [0, 0, 1]]``.
    """
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _input_index(N, Nc):
    """Index of the decision row used at each step ``k = 0..N-1``."""
    return np.minimum(np.arange(N), Nc - 1)


def _as_W(W):
    return np.asarray(W, dtype=float).reshape(-1, 3)


def rollout(eta0, W, N, dt):
    """Simulate the explicit-Euler kinematic model.

    Parameters
    ----------
    eta0 : array_like, shape (3,)
        Initial state.
    W : array_like, shape (Nc, 3) or (3 * Nc,)
        Decision inputs; row ``min(k, Nc - 1)`` is applied at step ``k``.
    N : int
        Number of steps.
    dt : float
        Step length.

    Returns
    -------
    numpy.ndarray, shape (N + 1, 3)
        States ``x_0 .. x_N`` (heading not wrapped).
    """
    W = _as_W(W)
    idx = _input_index(int(N), W.shape[0])
    X = np.zeros((int(N) + 1, 3))
    X[0] = np.asarray(eta0, dtype=float)
    for k in range(int(N)):
        X[k + 1] = X[k] + dt * rotation(X[k, 2]) @ W[idx[k]]
    return X


def rollout_sensitivity(eta0, W, N, dt):
    """Rollout and its forward sensitivity with respect to ``W``.

    Parameters
    ----------
    eta0, W, N, dt
        As in :func:`rollout`.

    Returns
    -------
    X : numpy.ndarray, shape (N + 1, 3)
        States.
    dX : numpy.ndarray, shape (N + 1, 3, 3 * Nc)
        ``dX[k] = d x_k / d vec(W)`` (row-major flattening of ``W``).
    """
    W = _as_W(W)
    Nc = W.shape[0]
    idx = _input_index(int(N), Nc)
    X = rollout(eta0, W, N, dt)
    dX = np.zeros((int(N) + 1, 3, 3 * Nc))
    for k in range(int(N)):
        psi = X[k, 2]
        c, s = np.cos(psi), np.sin(psi)
        u, v, _ = W[idx[k]]
        # A_k = I + dt * (dJ/dpsi nu_k) e_3'
        dcol = dt * np.array([-s * u - c * v, c * u - s * v, 0.0])
        dX[k + 1] = dX[k] + np.outer(dcol, dX[k, 2])
        j = idx[k]
        dX[k + 1][:, 3 * j : 3 * j + 3] += dt * rotation(psi)
    return X, dX


def segment_distance(p, a, b):
    """Distance from a point to segments, and its gradient.

    Parameters
    ----------
    p : array_like, shape (2,)
        Point.
    a, b : array_like, shape (n, 2)
        Segment end points (``a == b`` describes a point).

    Returns
    -------
    dist : numpy.ndarray, shape (n,)
        Euclidean distances.
    grad : numpy.ndarray, shape (n, 2)
        ``d dist / d p`` (zero where the distance is zero).
    """
    p = np.asarray(p, dtype=float)
    a = np.asarray(a, dtype=float).reshape(-1, 2)
    b = np.asarray(b, dtype=float).reshape(-1, 2)
    ab = b - a
    L2 = np.sum(ab * ab, axis=1)
    safe = np.where(L2 > 0.0, L2, 1.0)
    t = np.where(L2 > 0.0, np.sum((p - a) * ab, axis=1) / safe, 0.0)
    t = np.clip(t, 0.0, 1.0)
    closest = a + t[:, None] * ab
    diff = p - closest
    dist = np.sqrt(np.sum(diff * diff, axis=1))
    grad = np.where(dist[:, None] > 0.0, diff / np.where(dist > 0.0, dist, 1.0)[:, None], 0.0)
    return dist, grad


# ---------------------------------------------------------------------------
# Costs and analytic gradients
# ---------------------------------------------------------------------------


def _potential(d, zeta, rng):
    """Return ``g(d)`` and ``g'(d)`` (vectorised)."""
    offset = 0.0 if np.isinf(rng) else 1.0 / np.sqrt(rng * rng + zeta)
    inside = d < rng
    base = d * d + zeta
    g = np.where(inside, base**-0.5 - offset, 0.0)
    dg = np.where(inside, -d * base**-1.5, 0.0)
    return g, dg


def _value_and_gradient(problem, Wflat, with_obstacles, need_grad=True):
    """Shared cost/gradient evaluation (adjoint through the rollout)."""
    p = problem
    W = _as_W(Wflat)
    if W.shape != (p.Nc, 3):
        raise ValueError(f"W must have shape ({p.Nc}, 3), got {W.shape}")
    N, dt = p.N, p.dt
    idx = _input_index(N, p.Nc)
    nu = W[idx]  # (N, 3)
    X = rollout(p.eta0, W, N, dt)

    # State tracking term.
    Qk = p.state_weights()
    E = X - p.ref
    E[:, 2] = wrap(X[:, 2] - p.ref[:, 2])
    E[0] = 0.0
    cost = float(np.sum(Qk * E * E))
    dLdx = 2.0 * Qk * E  # d/dx_k of the stage term (wrap has derivative 1)

    # Input term.
    cost += float(np.sum(p.R * nu * nu))
    dLdnu = 2.0 * p.R * nu  # (N, 3)

    # Obstacle term: for k = 1..N, S (u_{k-1}^2 + v_{k-1}^2) sum_o g(d_{k,o})^2.
    if with_obstacles and p.S != 0.0 and p.rho.size > 0:
        for k in range(1, N + 1):
            dist, ddist = segment_distance(X[k, :2], *p.segments(k))
            excess = dist - p.rho
            d = np.maximum(excess, 0.0)
            dd = np.where(excess > 0.0, 1.0, 0.0)[:, None] * ddist  # (n, 2)
            g, dg = _potential(d, p.zeta, p.rng)
            speed2 = nu[k - 1, 0] ** 2 + nu[k - 1, 1] ** 2
            sum_g2 = float(np.sum(g * g))
            cost += p.S * speed2 * sum_g2
            dLdx[k, :2] += p.S * speed2 * np.sum((2.0 * g * dg)[:, None] * dd, axis=0)
            dLdnu[k - 1, 0] += 2.0 * p.S * nu[k - 1, 0] * sum_g2
            dLdnu[k - 1, 1] += 2.0 * p.S * nu[k - 1, 1] * sum_g2

    # Increment term D.
    dW = np.diff(np.vstack([p.nu_prev, W]), axis=0)  # (Nc, 3): W_j - W_{j-1}
    cost += float(np.sum(p.Rd * dW * dW))

    if not need_grad:
        return cost, None

    # Reverse accumulation: lam_k = dCost/dx_k.
    grad_nu = np.zeros((N, 3))
    lam = dLdx[N].copy()
    for k in range(N - 1, -1, -1):
        psi = X[k, 2]
        c, s = np.cos(psi), np.sin(psi)
        u, v, _ = nu[k]
        grad_nu[k] = dt * rotation(psi).T @ lam + dLdnu[k]
        dpsi = dt * (lam[0] * (-s * u - c * v) + lam[1] * (c * u - s * v))
        lam = dLdx[k] + lam
        lam[2] += dpsi

    grad_W = np.zeros((p.Nc, 3))
    np.add.at(grad_W, idx, grad_nu)
    gD = 2.0 * p.Rd * dW  # d/d(W_j - W_{j-1})
    grad_W += gD
    grad_W[:-1] -= gD[1:]
    return cost, grad_W.reshape(-1)


def tracker_cost(Wflat, problem):
    """Tracker objective.

    Parameters
    ----------
    Wflat : array_like, shape (3 * Nc,) or (Nc, 3)
        Decision variables.
    problem : TrackerProblem
        Problem data.

    Returns
    -------
    float
        Cost value.
    """
    return _value_and_gradient(problem, Wflat, with_obstacles=False, need_grad=False)[0]


def replanner_cost(Wflat, problem):
    """Re-planner objective (tracking, input, increment and obstacle terms).

    Parameters
    ----------
    Wflat : array_like, shape (3 * Nc,) or (Nc, 3)
        Decision variables.
    problem : ReplannerProblem
        Problem data.

    Returns
    -------
    float
        Cost value.
    """
    return _value_and_gradient(problem, Wflat, with_obstacles=True, need_grad=False)[0]


def cost_function(problem):
    """Return the objective matching the problem type.

    Parameters
    ----------
    problem : TrackerProblem or ReplannerProblem
        Problem data.

    Returns
    -------
    callable
        :func:`tracker_cost` or :func:`replanner_cost`.
    """
    if isinstance(problem, TrackerProblem):
        return tracker_cost
    if isinstance(problem, ReplannerProblem):
        return replanner_cost
    raise TypeError(f"unknown problem type {type(problem).__name__}")


def gradient(cost, Wflat, problem):
    """Analytic gradient of ``cost`` (adjoint through the rollout).

    Parameters
    ----------
    cost : callable
        :func:`tracker_cost` or :func:`replanner_cost`.
    Wflat : array_like, shape (3 * Nc,) or (Nc, 3)
        Decision variables.
    problem : TrackerProblem or ReplannerProblem
        Problem data.

    Returns
    -------
    numpy.ndarray, shape (3 * Nc,)
        Gradient with respect to the row-major flattened ``W``.
    """
    if cost is tracker_cost:
        return _value_and_gradient(problem, Wflat, with_obstacles=False)[1]
    if cost is replanner_cost:
        return _value_and_gradient(problem, Wflat, with_obstacles=True)[1]
    raise ValueError("cost must be tracker_cost or replanner_cost")


# ---------------------------------------------------------------------------
# Constraints
# ---------------------------------------------------------------------------


def box_bounds(problem):
    """Lower and upper bounds of the flattened decision vector.

    Parameters
    ----------
    problem : TrackerProblem or ReplannerProblem
        Problem data.

    Returns
    -------
    lower, upper : numpy.ndarray, shape (3 * Nc,)
        ``-ubound`` and ``ubound`` tiled over the control horizon.
    """
    upper = np.tile(problem.ubound, problem.Nc)
    return -upper, upper


def _rate_selection(problem):
    """Finite rate bounds as (row j, component i, limit) triples."""
    lim = problem.dmax * problem.dt
    return [(j, i, lim[i]) for j in range(problem.Nc) for i in range(3) if np.isfinite(lim[i])]


def rate_constraints(Wflat, problem):
    """Rate-bound inequalities ``c(W) >= 0``.

    For every finite ``dmax[i]`` and ``j = 0..Nc-1`` two entries are returned:
    ``dmax[i] dt - (W_j - W_{j-1})_i`` and ``dmax[i] dt + (W_j - W_{j-1})_i``.

    Parameters
    ----------
    Wflat : array_like
        Decision variables.
    problem : TrackerProblem or ReplannerProblem
        Problem data.

    Returns
    -------
    numpy.ndarray
        Constraint values (empty if no finite rate bound).
    """
    W = _as_W(Wflat)
    dW = np.diff(np.vstack([problem.nu_prev, W]), axis=0)
    out = []
    for j, i, lim in _rate_selection(problem):
        out += [lim - dW[j, i], lim + dW[j, i]]
    return np.array(out, dtype=float)


def rate_constraints_jacobian(Wflat, problem):
    """Jacobian of :func:`rate_constraints`.

    Parameters
    ----------
    Wflat : array_like
        Decision variables (unused, the constraints are linear).
    problem : TrackerProblem or ReplannerProblem
        Problem data.

    Returns
    -------
    numpy.ndarray, shape (m, 3 * Nc)
        Constant jacobian.
    """
    sel = _rate_selection(problem)
    jac = np.zeros((2 * len(sel), 3 * problem.Nc))
    for r, (j, i, _) in enumerate(sel):
        jac[2 * r, 3 * j + i] = -1.0
        jac[2 * r + 1, 3 * j + i] = 1.0
        if j > 0:
            jac[2 * r, 3 * (j - 1) + i] = 1.0
            jac[2 * r + 1, 3 * (j - 1) + i] = -1.0
    return jac


def _has_clearance(problem):
    return isinstance(problem, ReplannerProblem) and problem.clearance and problem.rho.size > 0


def clearance_constraints(Wflat, problem):
    """Clearance inequalities ``dist_{k,o} - rho_o - margin >= 0``.

    Parameters
    ----------
    Wflat : array_like
        Decision variables.
    problem : ReplannerProblem
        Problem data.

    Returns
    -------
    numpy.ndarray, shape (N * n,)
        Values ordered step-major (``k = 1..N``, then obstacle).
    """
    X = rollout(problem.eta0, Wflat, problem.N, problem.dt)
    vals = [
        segment_distance(X[k, :2], *problem.segments(k))[0] - problem.rho - problem.margin
        for k in range(1, problem.N + 1)
    ]
    return np.concatenate(vals) if vals else np.zeros(0)


def clearance_constraints_jacobian(Wflat, problem):
    """Jacobian of :func:`clearance_constraints` (forward sensitivities).

    Parameters
    ----------
    Wflat : array_like
        Decision variables.
    problem : ReplannerProblem
        Problem data.

    Returns
    -------
    numpy.ndarray, shape (N * n, 3 * Nc)
        Jacobian.
    """
    X, dX = rollout_sensitivity(problem.eta0, Wflat, problem.N, problem.dt)
    rows = []
    for k in range(1, problem.N + 1):
        _, ddist = segment_distance(X[k, :2], *problem.segments(k))
        rows.append(ddist @ dX[k, :2, :])
    return np.vstack(rows)


def _inequality_constraints(problem):
    """List of ``(fun, jac)`` pairs for SciPy and for the KKT check."""
    cons = []
    if _rate_selection(problem):
        cons.append((rate_constraints, rate_constraints_jacobian))
    if _has_clearance(problem):
        cons.append((clearance_constraints, clearance_constraints_jacobian))
    return cons


# ---------------------------------------------------------------------------
# Optimality measures
# ---------------------------------------------------------------------------


def kkt_residual(problem, W):
    """Projected-gradient residual for box-constrained problems.

    Only meaningful when no rate or clearance constraint is active.

    Parameters
    ----------
    problem : TrackerProblem or ReplannerProblem
        Problem data.
    W : array_like, shape (Nc, 3) or (3 * Nc,)
        Candidate solution.

    Returns
    -------
    float
        ``|| W - clip(W - grad, lower, upper) ||_inf``.
    """
    w = np.asarray(W, dtype=float).reshape(-1)
    g = gradient(cost_function(problem), w, problem)
    lower, upper = box_bounds(problem)
    return float(np.max(np.abs(w - np.clip(w - g, lower, upper))))


def _constraint_system(problem, w):
    """All inequalities ``c(w) >= 0`` (finite box bounds first) and their jacobian."""
    n = w.size
    lower, upper = box_bounds(problem)
    eye = np.eye(n)
    lo, up = np.isfinite(lower), np.isfinite(upper)
    vals = [w[lo] - lower[lo], upper[up] - w[up]]
    jacs = [eye[lo], -eye[up]]
    for fun, jac in _inequality_constraints(problem):
        vals.append(fun(w, problem))
        jacs.append(jac(w, problem).reshape(-1, n))
    return np.concatenate(vals), np.vstack(jacs)


def _multipliers(problem, w, active_tol):
    """NNLS multiplier estimate on the nearly active constraints."""
    g = gradient(cost_function(problem), w, problem)
    vals, jacs = _constraint_system(problem, w)
    violation = float(np.max(np.maximum(-vals, 0.0), initial=0.0))
    active = np.flatnonzero(vals < active_tol)
    lam = np.zeros(active.size)
    if active.size:
        A = jacs[active].T  # (n, m_active)
        lam, _ = nnls(A, g, maxiter=50 * max(A.shape))
        stationarity = float(np.max(np.abs(g - A @ lam)))
    else:
        stationarity = float(np.max(np.abs(g)))
    return stationarity, violation, active, lam


def constrained_kkt_residual(problem, W, active_tol=1e-7):
    """Stationarity residual with all constraints (box, rate, clearance).

    The multipliers of the (nearly) active constraints are estimated by
    non-negative least squares; the result is
    ``|| grad f - sum_i lam_i grad c_i ||_inf`` with ``lam >= 0``, together
    with the largest constraint violation.

    Parameters
    ----------
    problem : TrackerProblem or ReplannerProblem
        Problem data.
    W : array_like, shape (Nc, 3) or (3 * Nc,)
        Candidate solution.
    active_tol : float, optional
        Constraints with value below this are treated as active.

    Returns
    -------
    stationarity : float
        Infinity norm of the Lagrangian gradient.
    violation : float
        Largest constraint violation (0 if feasible).
    """
    w = np.asarray(W, dtype=float).reshape(-1)
    stationarity, violation, _, _ = _multipliers(problem, w, active_tol)
    return stationarity, violation


# ---------------------------------------------------------------------------
# Solver
# ---------------------------------------------------------------------------

_LINESEARCH_STATUS = 8  # "Positive directional derivative for linesearch"


def _default_start(problem):
    lower, upper = box_bounds(problem)
    return np.clip(np.tile(problem.nu_prev, problem.Nc), lower, upper)


def _slsqp(problem, x0, ftol, maxiter):
    cost = cost_function(problem)
    with_obstacles = cost is replanner_cost

    def fun(w):
        return _value_and_gradient(problem, w, with_obstacles=with_obstacles)

    lower, upper = box_bounds(problem)
    bounds = list(zip(lower, upper))
    constraints = [
        {"type": "ineq", "fun": f, "jac": j, "args": (problem,)}
        for f, j in _inequality_constraints(problem)
    ]
    return minimize(
        fun,
        x0,
        jac=True,
        method="SLSQP",
        bounds=bounds,
        constraints=constraints,
        options={"ftol": ftol, "maxiter": maxiter},
    )


def _is_converged(problem, w, tol):
    stat, viol = constrained_kkt_residual(problem, w)
    g = gradient(cost_function(problem), w, problem)
    scale = 1.0 + float(np.max(np.abs(g)))
    return stat <= tol * scale and viol <= tol


def _lagrangian_gradient(problem, w, rows, lam):
    g = gradient(cost_function(problem), w, problem)
    if rows.size:
        g = g - _constraint_system(problem, w)[1][rows].T @ lam
    return g


def _newton_step(problem, w, rows, lam, h=1e-6):
    """Equality-constrained Newton (SQP) step on the working set ``rows``."""
    n = w.size
    H = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        H[:, i] = (
            _lagrangian_gradient(problem, w + e, rows, lam)
            - _lagrangian_gradient(problem, w - e, rows, lam)
        ) / (2.0 * h)
    H = 0.5 * (H + H.T)
    g = gradient(cost_function(problem), w, problem)
    vals, jacs = _constraint_system(problem, w)
    G, c = jacs[rows], vals[rows]
    m = rows.size
    K = np.block([[H, -G.T], [G, np.zeros((m, m))]])
    sol = np.linalg.lstsq(K, -np.concatenate([g, c]), rcond=None)[0]
    return sol[:n], sol[n:]


def _newton_polish(problem, w, active_tol=1e-7, iters=10, max_move=1e-3):
    """Polish a (nearly) converged SLSQP point with active-set Newton steps.

    SLSQP's line search works on function values, which limits the attainable
    stationarity to roughly ``sqrt(eps)``.  Here the working set (nearly
    active constraints with positive multipliers) is held as equalities and
    Newton steps on the KKT system, with a finite-difference Hessian of the
    analytic Lagrangian gradient, drive the KKT residual down to round-off.
    A step is accepted only if it lowers ``max(stationarity, violation)``
    and the point stays within ``max_move`` of the SLSQP result.
    """
    lower, upper = box_bounds(problem)
    w0 = w.copy()
    stat, viol, active, lam = _multipliers(problem, w, active_tol)
    merit = max(stat, viol)
    for _ in range(iters):
        keep = lam > 0.0
        rows, lam_w = active[keep], lam[keep]
        for _ in range(5):  # add constraints the step would violate
            dw, lam_new = _newton_step(problem, w, rows, lam_w)
            trial = np.clip(w + dw, lower, upper)
            vals = _constraint_system(problem, trial)[0]
            violated = np.setdiff1d(np.flatnonzero(vals < -1e-13), rows)
            if violated.size == 0:
                break
            rows = np.concatenate([rows, violated])
            lam_w = np.concatenate([lam_w, np.zeros(violated.size)])
        t_stat, t_viol, t_active, t_lam = _multipliers(problem, trial, active_tol)
        t_merit = max(t_stat, t_viol)
        if not (t_merit < merit and np.max(np.abs(trial - w0)) <= max_move):
            break
        w, merit, active, lam = trial, t_merit, t_active, t_lam
    return w


def solve(problem, W0=None, ftol=1e-14, maxiter=1000, converged_tol=1e-6, polish=True):
    """Solve the NLP with SciPy SLSQP (analytic gradient), then refine.

    SLSQP is run a second time from the first result, and the result is then
    polished by a few active-set Newton steps on the KKT system (accepted only
    if they lower the KKT residual, see :func:`constrained_kkt_residual`); this
    takes the stationarity from SLSQP's ~1e-8 down to round-off.  An SLSQP
    run ending with "positive directional derivative in linesearch" is
    accepted only if the point satisfies the KKT conditions to
    ``converged_tol``; any other failure raises.

    Parameters
    ----------
    problem : TrackerProblem or ReplannerProblem
        Problem data.
    W0 : array_like, shape (Nc, 3), optional
        Initial guess; default ``nu_prev`` (clipped to the box) held over the
        control horizon.
    ftol : float, optional
        SLSQP ``ftol``.
    maxiter : int, optional
        SLSQP iteration limit per run.
    converged_tol : float, optional
        Relative KKT tolerance used to accept a linesearch-stall exit.
    polish : bool, optional
        Whether to apply the Newton polish after SLSQP.

    Returns
    -------
    numpy.ndarray, shape (Nc, 3)
        Solution.

    Raises
    ------
    RuntimeError
        If SLSQP fails.
    """
    x0 = _default_start(problem) if W0 is None else np.asarray(W0, dtype=float).reshape(-1)
    if x0.size != 3 * problem.Nc:
        raise ValueError("W0 has the wrong size")
    x = x0
    for run in range(2):
        res = _slsqp(problem, x, ftol, maxiter)
        if res.status != 0:
            stalled = res.status == _LINESEARCH_STATUS
            if not (stalled and _is_converged(problem, res.x, converged_tol)):
                raise RuntimeError(
                    f"SLSQP failed (run {run + 1}, status {res.status}): {res.message}"
                )
        x = res.x
    if polish:
        x = _newton_polish(problem, x)
    return np.asarray(x, dtype=float).reshape(problem.Nc, 3)
