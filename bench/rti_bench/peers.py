"""Peer controllers: rti_mpc's two-layer optimal control problem solved by other means.

Every peer has :class:`rti_mpc.Controller`'s verb ``step(eta, t) -> nu`` and runs
the same closed loop: each sample the re-planner plans from the measured state
against the global reference, the tracker follows that plan, and the tracker's
first input (clipped to the bounds) is applied. Both layers solve the problem
below, each warm-started from its own previous solution shifted by one sample.

The optimal control problem of one layer (N stages, Nc free inputs W, the input
of stage k is ``nu_k = W[min(k, Nc-1)]``, states by explicit Euler from the
measured state ``x_0``)::

    sum_{k=1}^{N} e_k' Wx_k e_k                  e_k = x_k - ref_k, heading wrapped
  + sum_{k=0}^{N-1} nu_k' R nu_k
  + sum_{j=0}^{Nc-1} dW_j' Rd dW_j               dW_j = W_j - W_{j-1}, W_{-1} = last input
  + sum_{k=1}^{N} sum_o S_obs (u_{k-1}^2 + v_{k-1}^2) g(d_{k,o})^2
  + sum_{k,o} (slack_weight s_{k,o}^2 + slack_weight_linear s_{k,o})
  s.t. |W_j| <= limits, |dW_j| <= rate * dt (if set),
       d_{k,o} + s_{k,o} >= clearance_margin, s >= 0 (with hard clearance)

``Wx_k`` is Q for the re-planner (k = 1..N) and Q, ..., Q, Q0 for the tracker;
``d_{k,o}`` is the distance of (x_k, y_k) to obstacle o's core segment minus its
inflated radius and ``g`` the shifted potential of ``rti_mpc._kernels.potential_shape``.
The tracker has no obstacle terms. This is what rti_mpc linearises once per
sample (its clearance half-planes additionally tilt the normal of an obstacle
dead ahead, ``ReplannerSettings.symmetry_angle``, which is not part of the NLP).

Peers:

- :class:`SlsqpPeer` -- full NLP per layer with ``scipy.optimize.minimize``
  (SLSQP), single shooting over W with analytic gradients (forward sensitivities);
  what the paper did in MATLAB.
- :class:`IpoptPeer` -- CasADi ``nlpsol`` with IPOPT, multiple shooting, built once
  with parameters (x0, reference, last input), primal-dual warm start; what do-mpc does.
- :class:`SqpPeer` -- CasADi ``nlpsol`` with ``sqpmethod`` and the ``qrqp`` QP
  solver, exact Hessian, built once, primal-dual warm start.
- :class:`CvxpyPeer` -- the common linear-MPC recipe: a cvxpy model rebuilt every
  sample from the linearisation around the shifted previous solution (one
  Gauss-Newton QP per layer per sample, like rti_mpc), solved by OSQP.

Each layer counts its failures (solver status not success). On a failure it
keeps its shifted previous inputs, clipped to the bounds, rolled out from the
measured state (the tracker then applies their first), and goes on.
"""

from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
from scipy.optimize import minimize

import rti_mpc
from rti_mpc.geometry import pack_obstacles, path_reference_time

__all__ = [
    "LayerProblem",
    "PeerController",
    "SlsqpPeer",
    "IpoptPeer",
    "SqpPeer",
    "CvxpyPeer",
    "PEERS",
    "PeerSpec",
    "available_peers",
    "rollout",
    "layer_cost",
    "constraint_violation",
]

_TWO_PI = 2.0 * math.pi
_TINY = 1e-12


# --------------------------------------------------------------------------- problem


@dataclass(frozen=True, eq=False)
class LayerProblem:
    """One layer's optimal control problem as plain arrays.

    Attributes
    ----------
    name : str
        ``"replanner"`` or ``"tracker"``.
    N, Nc : int
        Horizon (stages) and free inputs.
    dt : float
        Sample time [s].
    state_weight : ndarray, shape (N+1, 3)
        Weight of each stage's state error (row 0 unused, zero).
    R, Rd : ndarray, shape (3,)
        Input and input-increment weights.
    upper : ndarray, shape (3,)
        Input bounds [u, v, r].
    rate_step : ndarray, shape (3,)
        Largest change of each input over one sample; ``inf`` where unbounded.
    obs_a, obs_b : ndarray, shape (n, 2)
        Obstacle core segments [m].
    obs_radius : ndarray, shape (n,)
        Inflated radius of each obstacle [m].
    S_obs, zeta, obstacle_range : float
        Potential weight, regulariser [m^2] and range [m].
    hard : bool
        Whether the clearance constraints (with slack) are on.
    margin : float
        Clearance the constraints keep beyond the inflated radius [m].
    slack_weight, slack_weight_linear : float
        Quadratic and linear slack weights.
    solver : rti_mpc.SolverSettings
        The layer's rti_mpc solver settings (the cvxpy peer reads its
        ``first_step_iterations``).
    """

    name: str
    N: int
    Nc: int
    dt: float
    state_weight: np.ndarray
    R: np.ndarray
    Rd: np.ndarray
    upper: np.ndarray
    rate_step: np.ndarray
    obs_a: np.ndarray
    obs_b: np.ndarray
    obs_radius: np.ndarray
    S_obs: float
    zeta: float
    obstacle_range: float
    hard: bool
    margin: float
    slack_weight: float
    slack_weight_linear: float
    solver: rti_mpc.SolverSettings

    @classmethod
    def tracker(cls, settings: rti_mpc.TrackerSettings) -> "LayerProblem":
        """The tracker's problem (eqs. 6-10)."""
        N = settings.horizon
        weight = np.tile(np.asarray(settings.Q, dtype=float), (N + 1, 1))
        weight[N] = settings.Q_terminal
        weight[0] = 0.0
        return cls._common("tracker", settings, weight, np.zeros((0, 2)), np.zeros((0, 2)),
                           np.zeros(0), S_obs=0.0, zeta=1.0, obstacle_range=math.inf,
                           hard=False, margin=0.0)

    @classmethod
    def replanner(cls, settings: rti_mpc.ReplannerSettings, obstacles: Sequence,
                  vehicle_radius: float) -> "LayerProblem":
        """The re-planner's problem (eq. 12 with the clearance constraints)."""
        N = settings.horizon
        weight = np.tile(np.asarray(settings.Q, dtype=float), (N + 1, 1))
        weight[0] = 0.0
        packed = pack_obstacles(obstacles, vehicle_radius)
        return cls._common(
            "replanner", settings, weight, packed.a, packed.b, packed.radius,
            S_obs=settings.S_obs, zeta=settings.zeta, obstacle_range=settings.obstacle_range,
            hard=bool(settings.hard_clearance and packed.count > 0),
            margin=settings.clearance_margin,
        )

    @classmethod
    def _common(cls, name, settings, weight, a, b, radius, **kw) -> "LayerProblem":
        return cls(
            name=name, N=settings.horizon, Nc=settings.control_horizon, dt=settings.dt,
            state_weight=weight, R=np.asarray(settings.R, dtype=float),
            Rd=np.asarray(settings.R_delta, dtype=float), upper=settings.limits.upper,
            rate_step=settings.limits.rate_upper * settings.dt,
            obs_a=np.asarray(a, dtype=float), obs_b=np.asarray(b, dtype=float),
            obs_radius=np.asarray(radius, dtype=float),
            slack_weight=settings.solver.slack_weight,
            slack_weight_linear=settings.solver.slack_weight_linear,
            solver=settings.solver, **kw,
        )

    @property
    def n_obs(self) -> int:
        """Number of obstacles."""
        return int(self.obs_radius.shape[0])

    @property
    def n_slack(self) -> int:
        """Clearance slacks (one per stage and obstacle with hard clearance, else 0)."""
        return self.N * self.n_obs if self.hard else 0

    @property
    def has_potential(self) -> bool:
        """Whether the obstacle potential is on."""
        return self.S_obs > 0.0 and self.n_obs > 0

    @property
    def has_rates(self) -> bool:
        """Whether any rate bound is set."""
        return bool(np.isfinite(self.rate_step).any())

    @property
    def stage_input(self) -> np.ndarray:
        """Free-input index of stages 0..N-1, shape (N,)."""
        return np.minimum(np.arange(self.N), self.Nc - 1)

    @property
    def input_count(self) -> np.ndarray:
        """Stages each free input is applied in, shape (Nc,)."""
        return np.bincount(self.stage_input, minlength=self.Nc).astype(float)


# ---------------------------------------------------------------- numpy evaluation


def wrap(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles into [-pi, pi) (the sign at +-pi does not matter in a square)."""
    return np.mod(np.asarray(angle) + math.pi, _TWO_PI) - math.pi


def rollout(x0: np.ndarray, W: np.ndarray, N: int, dt: float) -> np.ndarray:
    """Euler states x_0..x_N from ``x0`` under the held inputs ``W`` (Nc, 3)."""
    X = np.empty((N + 1, 3))
    X[0] = x0
    last = W.shape[0] - 1
    for k in range(N):
        u, v, r = W[min(k, last)]
        c, s = math.cos(X[k, 2]), math.sin(X[k, 2])
        X[k + 1, 0] = X[k, 0] + dt * (c * u - s * v)
        X[k + 1, 1] = X[k, 1] + dt * (s * u + c * v)
        X[k + 1, 2] = X[k, 2] + dt * r
    return X


def _rollout_sensitivities(x0: np.ndarray, W: np.ndarray, N: int,
                           dt: float) -> tuple[np.ndarray, np.ndarray]:
    """States (N+1, 3) and their derivatives by W.ravel(), shape (N+1, 3, 3 Nc)."""
    Nc = W.shape[0]
    X = np.empty((N + 1, 3))
    D = np.zeros((N + 1, 3, 3 * Nc))
    X[0] = x0
    for k in range(N):
        j = min(k, Nc - 1)
        u, v, r = W[j]
        c, s = math.cos(X[k, 2]), math.sin(X[k, 2])
        X[k + 1, 0] = X[k, 0] + dt * (c * u - s * v)
        X[k + 1, 1] = X[k, 1] + dt * (s * u + c * v)
        X[k + 1, 2] = X[k, 2] + dt * r
        Dk, Dn = D[k], D[k + 1]
        Dn[:] = Dk
        Dn[0] += dt * (-s * u - c * v) * Dk[2]
        Dn[1] += dt * (c * u - s * v) * Dk[2]
        col = 3 * j
        Dn[0, col] += dt * c
        Dn[0, col + 1] -= dt * s
        Dn[1, col] += dt * s
        Dn[1, col + 1] += dt * c
        Dn[2, col + 2] += dt
    return X, D


def clearances(points: np.ndarray, a: np.ndarray, b: np.ndarray,
               radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Clearances (m, n) of points (m, 2) to inflated segments and unit normals (m, n, 2).

    The normal points from the nearest core point to the point; it is the
    gradient of the clearance (zero where the point is on the core).
    """
    seg = b - a
    length2 = np.einsum("ij,ij->i", seg, seg)
    rel = points[:, None, :] - a[None, :, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        s = np.where(length2 > 0, np.einsum("mnj,nj->mn", rel, seg) / length2, 0.0)
    s = np.clip(s, 0.0, 1.0)
    diff = rel - s[:, :, None] * seg[None, :, :]
    dist = np.sqrt(np.einsum("mnj,mnj->mn", diff, diff))
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = np.where(dist[:, :, None] > _TINY, diff / dist[:, :, None], 0.0)
    return dist - radius[None, :], normal


def potential_factor(clearance: np.ndarray, zeta: float,
                     obstacle_range: float) -> tuple[np.ndarray, np.ndarray]:
    """The potential's factor g(d) and dg/dd, elementwise (see ``potential_shape``)."""
    offset = 1.0 / math.sqrt(obstacle_range ** 2 + zeta) if math.isfinite(obstacle_range) else 0.0
    d = np.maximum(clearance, 0.0)
    denom = d * d + zeta
    inside = clearance < obstacle_range
    g = np.where(inside, 1.0 / np.sqrt(denom) - offset, 0.0)
    dg = np.where(inside & (clearance > 0.0), -d / (denom * np.sqrt(denom)), 0.0)
    return g, dg


def _increments(W: np.ndarray, nu_prev: np.ndarray) -> np.ndarray:
    return W - np.vstack([nu_prev[None, :], W[:-1]])


def layer_cost(p: LayerProblem, X: np.ndarray, W: np.ndarray, S: np.ndarray | None,
               ref: np.ndarray, nu_prev: np.ndarray) -> float:
    """The layer's NLP cost at states X (N+1, 3), inputs W (Nc, 3) and slacks S (N, n_obs)."""
    e = X[1:] - ref[1:]
    e[:, 2] = wrap(e[:, 2])
    f = float(np.sum(p.state_weight[1:] * e * e))
    f += float(np.sum(p.input_count[:, None] * p.R * W * W))
    dW = _increments(W, nu_prev)
    f += float(np.sum(p.Rd * dW * dW))
    if p.has_potential:
        clear, _ = clearances(X[1:, :2], p.obs_a, p.obs_b, p.obs_radius)
        g, _ = potential_factor(clear, p.zeta, p.obstacle_range)
        nu = W[p.stage_input]
        speed2 = nu[:, 0] ** 2 + nu[:, 1] ** 2
        f += p.S_obs * float(np.sum(speed2[:, None] * g * g))
    if p.n_slack and S is not None:
        f += p.slack_weight * float(np.sum(S * S)) + p.slack_weight_linear * float(np.sum(S))
    return f


def constraint_violation(p: LayerProblem, X: np.ndarray, W: np.ndarray,
                         S: np.ndarray | None, nu_prev: np.ndarray) -> float:
    """Largest violation of the layer's bounds and clearance constraints (0 if feasible)."""
    worst = float(np.max(np.abs(W) - p.upper, initial=0.0))
    if p.has_rates:
        worst = max(worst, float(np.max(np.abs(_increments(W, nu_prev)) - p.rate_step)))
    if p.n_slack:
        S = np.zeros((p.N, p.n_obs)) if S is None else S
        clear, _ = clearances(X[1:, :2], p.obs_a, p.obs_b, p.obs_radius)
        worst = max(worst, float(np.max(p.margin - clear - S)), float(np.max(-S)))
    return max(worst, 0.0)


def _fallback_inputs(p: LayerProblem, W: np.ndarray, nu_prev: np.ndarray) -> np.ndarray:
    """Clip inputs into the box and, in sequence, into the rate bounds."""
    out = W.copy()
    for j in range(out.shape[0]):
        base = nu_prev if j == 0 else out[j - 1]
        out[j] = np.clip(np.clip(out[j], base - p.rate_step, base + p.rate_step),
                         -p.upper, p.upper)
    return out


# --------------------------------------------------------------------------- layers


class _Layer:
    """Warm start, shift and fallback shared by every peer's layer solver."""

    def __init__(self, problem: LayerProblem) -> None:
        self.p = problem
        self.X: np.ndarray | None = None  # (N+1, 3) states of the last solution
        self.W: np.ndarray | None = None  # (Nc, 3) free inputs
        self.S: np.ndarray | None = None  # (N, n_obs) slacks (or (N, 0))
        self.failures = 0
        self.solves = 0
        self.last_ok = True
        self.last_status = ""
        self.failure_log: dict[str, int] = {}  # status -> count of failed solves
        self.failure_steps: list[int] = []  # solve index (0-based) of every failure

    @property
    def cold(self) -> bool:
        return self.W is None

    def _guess(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The previous solution shifted one sample (or a cold guess at rest)."""
        p = self.p
        n_s = p.n_obs if p.hard else 0
        if self.cold:
            return np.tile(x0, (p.N + 1, 1)), np.zeros((p.Nc, 3)), np.zeros((p.N, n_s))
        X = np.empty_like(self.X)
        X[:-1] = self.X[1:]
        X[-1] = rollout(self.X[-1], self.W[-1:], 1, p.dt)[1]
        W = np.vstack([self.W[1:], self.W[-1:]])
        S = np.vstack([self.S[1:], self.S[-1:]]) if self.S.shape[0] else self.S.copy()
        turns = round((x0[2] - X[0, 2]) / _TWO_PI)
        if turns:
            X[:, 2] += turns * _TWO_PI
        return X, W, S

    def solve(self, x0: np.ndarray, ref: np.ndarray, nu_prev: np.ndarray) -> np.ndarray:
        """Solve from ``x0`` against ``ref`` (N+1, 3); return the states (N+1, 3)."""
        x0 = np.asarray(x0, dtype=float)
        guess = self._guess(x0)
        self.solves += 1
        try:
            ok, X, W, S = self._solve(x0, ref, nu_prev, guess)
        except Exception as err:  # a peer's crash is counted as its failure, never ours
            ok, X, W, S = False, None, None, None
            self.last_status = f"exception: {type(err).__name__}: {err}"
        if ok and not (np.all(np.isfinite(W)) and np.all(np.isfinite(X))):
            ok = False
            self.last_status = "non-finite solution"
        self.last_ok = ok
        if not ok:
            self.failures += 1
            key = self.last_status.split("\n")[0][:120]
            self.failure_log[key] = self.failure_log.get(key, 0) + 1
            self.failure_steps.append(self.solves - 1)
            W = _fallback_inputs(self.p, guess[1], nu_prev)
            X = rollout(x0, W, self.p.N, self.p.dt)
            S = guess[2]
            self._forget_duals()
        self.X, self.W, self.S = X, W, S
        return X

    # subclasses
    def _solve(self, x0, ref, nu_prev, guess):  # pragma: no cover - abstract
        raise NotImplementedError

    def _forget_duals(self) -> None:
        pass


class SlsqpLayer(_Layer):
    """Full NLP by SLSQP, single shooting over W (and the slacks), analytic gradients.

    Parameters
    ----------
    problem : LayerProblem
    ftol : float
        SLSQP's precision goal on the objective.
    maxiter : int
        SLSQP's iteration cap.
    """

    def __init__(self, problem: LayerProblem, ftol: float = 1e-8, maxiter: int = 200) -> None:
        super().__init__(problem)
        p = problem
        self.ftol, self.maxiter = float(ftol), int(maxiter)
        n_w, n_s = 3 * p.Nc, p.n_slack
        self.n_w = n_w
        # SLSQP starts its BFGS from the identity: scale the slacks so their curvature
        # (2 slack_weight, 2e4 by default) is O(1) like the inputs'; unscaled, it
        # stalls ("positive directional derivative") well before the optimum.
        slack_scale = (1.0 / math.sqrt(p.slack_weight) if p.slack_weight > 0
                       else 1.0 / max(p.slack_weight_linear, 1.0))
        self.scale = np.concatenate([np.ones(n_w), np.full(n_s, slack_scale)])
        self.bounds = ([(-p.upper[i % 3], p.upper[i % 3]) for i in range(n_w)]
                       + [(0.0, None)] * n_s)
        self._key: bytes | None = None
        self._ctx: dict = {}
        # rate bounds as linear inequalities  step -/+ (W_j - W_{j-1}) >= 0
        rows, steps, signs = [], [], []
        for j in range(p.Nc):
            for i in range(3):
                if math.isfinite(p.rate_step[i]):
                    for sign in (1.0, -1.0):
                        rows.append((j, i))
                        steps.append(p.rate_step[i])
                        signs.append(sign)
        self._rate_rows = rows
        self._rate_steps = np.asarray(steps)
        self._rate_signs = np.asarray(signs)
        A = np.zeros((len(rows), n_w + n_s))
        for r, ((j, i), sign) in enumerate(zip(rows, signs)):
            A[r, 3 * j + i] = -sign
            if j >= 1:
                A[r, 3 * (j - 1) + i] = sign
        self._rate_A = A

    def _evaluate(self, z: np.ndarray) -> dict:
        key = z.tobytes()
        if key == self._key:
            return self._ctx
        p = self.p
        x0, ref, nu_prev = self._x0, self._ref, self._nu_prev
        W = z[: self.n_w].reshape(p.Nc, 3)
        S = z[self.n_w:].reshape(p.N, -1) if p.n_slack else None
        X, D = _rollout_sensitivities(x0, W, p.N, p.dt)
        e = X[1:] - ref[1:]
        e[:, 2] = wrap(e[:, 2])
        wx = p.state_weight[1:]
        f = float(np.sum(wx * e * e))
        gX = np.zeros((p.N + 1, 3))
        gX[1:] = 2.0 * wx * e
        cnt = p.input_count[:, None]
        f += float(np.sum(cnt * p.R * W * W))
        gW = 2.0 * cnt * p.R * W
        dW = _increments(W, nu_prev)
        f += float(np.sum(p.Rd * dW * dW))
        gd = 2.0 * p.Rd * dW
        gW += gd
        gW[:-1] -= gd[1:]
        clear = normal = None
        if p.has_potential or p.n_slack:
            clear, normal = clearances(X[1:, :2], p.obs_a, p.obs_b, p.obs_radius)
        if p.has_potential:
            g, dg = potential_factor(clear, p.zeta, p.obstacle_range)
            jsel = p.stage_input
            nu = W[jsel]
            speed2 = nu[:, 0] ** 2 + nu[:, 1] ** 2
            f += p.S_obs * float(np.sum(speed2[:, None] * g * g))
            coef = p.S_obs * speed2[:, None] * 2.0 * g * dg  # (N, n)
            gX[1:, :2] += np.einsum("kn,knj->kj", coef, normal)
            gsum = np.sum(g * g, axis=1)
            np.add.at(gW[:, 0], jsel, 2.0 * p.S_obs * nu[:, 0] * gsum)
            np.add.at(gW[:, 1], jsel, 2.0 * p.S_obs * nu[:, 1] * gsum)
        grad = np.empty_like(z)
        grad[: self.n_w] = gW.ravel() + np.einsum("ki,kij->j", gX, D)
        if p.n_slack:
            f += p.slack_weight * float(np.sum(S * S)) + p.slack_weight_linear * float(np.sum(S))
            grad[self.n_w:] = (2.0 * p.slack_weight * S + p.slack_weight_linear).ravel()
        self._key, self._ctx = key, dict(f=f, grad=grad, X=X, D=D, clear=clear, normal=normal,
                                         W=W, S=S)
        return self._ctx

    # SLSQP sees the scaled variables y, z = y * scale
    def _fun(self, y):
        return self._evaluate(y * self.scale)["f"]

    def _jac(self, y):
        return self._evaluate(y * self.scale)["grad"] * self.scale

    def _clear_fun(self, y):
        ctx = self._evaluate(y * self.scale)
        return (ctx["clear"] + ctx["S"] - self.p.margin).ravel()

    def _clear_jac(self, y):
        p = self.p
        ctx = self._evaluate(y * self.scale)
        dW = np.einsum("knj,kjw->knw", ctx["normal"], ctx["D"][1:, :2, :])
        return np.hstack([dW.reshape(p.n_slack, self.n_w), np.eye(p.n_slack)]) * self.scale

    def _rate_fun(self, y):
        W = y[: self.n_w].reshape(self.p.Nc, 3)
        dW = _increments(W, self._nu_prev)
        values = np.array([dW[j, i] for j, i in self._rate_rows])
        return self._rate_steps - self._rate_signs * values

    def _rate_jac(self, y):
        return self._rate_A

    def _solve(self, x0, ref, nu_prev, guess):
        p = self.p
        self._x0, self._ref, self._nu_prev = x0, np.asarray(ref, dtype=float), np.asarray(nu_prev)
        self._key = None
        _, W0, S0 = guess
        z0 = np.concatenate([np.clip(W0, -p.upper, p.upper).ravel(), np.maximum(S0, 0).ravel()])
        constraints = []
        if p.n_slack:
            constraints.append({"type": "ineq", "fun": self._clear_fun, "jac": self._clear_jac})
        if self._rate_rows:
            constraints.append({"type": "ineq", "fun": self._rate_fun, "jac": self._rate_jac})
        res = minimize(self._fun, z0 / self.scale, jac=self._jac, method="SLSQP",
                       bounds=self.bounds, constraints=constraints,
                       options={"ftol": self.ftol, "maxiter": self.maxiter})
        self.last_status = f"{res.status}: {res.message}"
        self.last_iterations = int(res.nit)
        z = res.x * self.scale
        W = z[: self.n_w].reshape(p.Nc, 3).copy()
        S = z[self.n_w:].reshape(p.N, -1).copy() if p.n_slack else np.zeros((p.N, 0))
        return bool(res.success), rollout(x0, W, p.N, p.dt), W, S


# ------------------------------------------------------------------------- CasADi


def _casadi_nlp(p: LayerProblem, shooting: str):
    """The layer's NLP as CasADi SX expressions, with its variable and constraint layout.

    Variables: [X (3(N+1)), if multiple shooting] [W (3 Nc)] [S (N n_obs)].
    Parameters: [x0 (3), ref (3(N+1)), nu_prev (3)].
    Constraints: [x_0 - x0 (3), dynamics (3N), if multiple shooting]
    [clearance + s - margin >= 0 (N n_obs)] [rates (3 Nc), if any].
    """
    import casadi as ca

    N, Nc, dt = p.N, p.Nc, p.dt
    multiple = shooting == "multiple"
    x0 = ca.SX.sym("x0", 3)
    ref = ca.SX.sym("ref", 3 * (N + 1))
    nu_prev = ca.SX.sym("nu_prev", 3)
    Wv = ca.SX.sym("W", 3 * Nc)
    Sv = ca.SX.sym("S", p.n_slack)
    W = [Wv[3 * j: 3 * j + 3] for j in range(Nc)]

    def euler(x, nu):
        c, s = ca.cos(x[2]), ca.sin(x[2])
        return ca.vertcat(x[0] + dt * (c * nu[0] - s * nu[1]),
                          x[1] + dt * (s * nu[0] + c * nu[1]),
                          x[2] + dt * nu[2])

    g, lbg, ubg = [], [], []
    blocks_x, blocks_g = [], []  # (start, stages, width) for shifting warm starts
    if multiple:
        Xv = ca.SX.sym("X", 3 * (N + 1))
        X = [Xv[3 * k: 3 * k + 3] for k in range(N + 1)]
        g.append(X[0] - x0)
        for k in range(N):
            g.append(X[k + 1] - euler(X[k], W[min(k, Nc - 1)]))
        lbg += [0.0] * 3 * (N + 1)
        ubg += [0.0] * 3 * (N + 1)
        blocks_g.append((3, N, 3))
        variables = [Xv, Wv, Sv]
        n_x = 3 * (N + 1)
    else:
        X = [x0]
        for k in range(N):
            X.append(euler(X[k], W[min(k, Nc - 1)]))
        variables = [Wv, Sv]
        n_x = 0
    blocks_x.append((n_x, Nc, 3))
    if p.n_slack:
        blocks_x.append((n_x + 3 * Nc, N, p.n_obs))

    def clearance(k: int, o: int):
        px, py = X[k][0], X[k][1]
        ax, ay = p.obs_a[o]
        bx, by = p.obs_b[o]
        sx, sy = bx - ax, by - ay
        length2 = sx * sx + sy * sy
        if length2 > 0.0:
            s = ca.fmin(ca.fmax(((px - ax) * sx + (py - ay) * sy) / length2, 0.0), 1.0)
            cx, cy = ax + s * sx, ay + s * sy
        else:
            cx, cy = ax, ay
        return ca.sqrt((px - cx) ** 2 + (py - cy) ** 2 + _TINY ** 2) - p.obs_radius[o]

    f = 0
    for k in range(1, N + 1):
        e = X[k] - ref[3 * k: 3 * k + 3]
        e_psi = ca.atan2(ca.sin(e[2]), ca.cos(e[2]))
        wx = p.state_weight[k]
        f += wx[0] * e[0] ** 2 + wx[1] * e[1] ** 2 + wx[2] * e_psi ** 2
    for k in range(N):
        nu = W[min(k, Nc - 1)]
        f += p.R[0] * nu[0] ** 2 + p.R[1] * nu[1] ** 2 + p.R[2] * nu[2] ** 2
    previous = nu_prev
    for j in range(Nc):
        d = W[j] - previous
        f += p.Rd[0] * d[0] ** 2 + p.Rd[1] * d[1] ** 2 + p.Rd[2] * d[2] ** 2
        previous = W[j]
    clear_expr = {}
    if p.has_potential or p.n_slack:
        for k in range(1, N + 1):
            for o in range(p.n_obs):
                clear_expr[k, o] = clearance(k, o)
    if p.has_potential:
        rng = p.obstacle_range
        offset = 1.0 / math.sqrt(rng ** 2 + p.zeta) if math.isfinite(rng) else 0.0
        for k in range(1, N + 1):
            nu = W[min(k - 1, Nc - 1)]
            speed2 = nu[0] ** 2 + nu[1] ** 2
            for o in range(p.n_obs):
                d = ca.fmax(clear_expr[k, o], 0.0)
                if math.isfinite(rng):
                    d = ca.fmin(d, rng)
                factor = 1.0 / ca.sqrt(d * d + p.zeta) - offset
                f += p.S_obs * speed2 * factor ** 2
    if p.n_slack:
        f += p.slack_weight * ca.sumsqr(Sv) + p.slack_weight_linear * ca.sum1(Sv)
        start = len(lbg)
        for k in range(1, N + 1):
            for o in range(p.n_obs):
                g.append(clear_expr[k, o] + Sv[(k - 1) * p.n_obs + o] - p.margin)
                lbg.append(0.0)
                ubg.append(math.inf)
        blocks_g.append((start, N, p.n_obs))
    if p.has_rates:
        start = len(lbg)
        previous = nu_prev
        for j in range(Nc):
            d = W[j] - previous
            g.append(d)
            for i in range(3):
                step = p.rate_step[i]
                lbg.append(-step if math.isfinite(step) else -math.inf)
                ubg.append(step if math.isfinite(step) else math.inf)
            previous = W[j]
        blocks_g.append((start, Nc, 3))
    nlp = {"x": ca.vertcat(*variables), "p": ca.vertcat(x0, ref, nu_prev), "f": f,
           "g": ca.vertcat(*g) if g else ca.SX(0, 1)}
    n_var = n_x + 3 * Nc + p.n_slack
    lbx = np.full(n_var, -math.inf)
    ubx = np.full(n_var, math.inf)
    lbx[n_x: n_x + 3 * Nc] = -np.tile(p.upper, Nc)
    ubx[n_x: n_x + 3 * Nc] = np.tile(p.upper, Nc)
    lbx[n_x + 3 * Nc:] = 0.0
    layout = dict(n_x=n_x, n_var=n_var, n_con=len(lbg), blocks_x=blocks_x, blocks_g=blocks_g)
    return nlp, lbx, ubx, np.asarray(lbg, dtype=float), np.asarray(ubg, dtype=float), layout


def _shift_blocks(vec: np.ndarray, blocks) -> np.ndarray:
    """Move each stage-structured block one stage down, keeping its last stage."""
    out = vec.copy()
    for start, stages, width in blocks:
        if stages > 1:
            out[start: start + (stages - 1) * width] = vec[start + width: start + stages * width]
    return out


class CasadiLayer(_Layer):
    """A layer solved by a CasADi ``nlpsol`` built once with parameters.

    Parameters
    ----------
    problem : LayerProblem
    plugin : str
        ``"ipopt"`` or ``"sqpmethod"``.
    options : dict
        nlpsol options.
    shooting : {"multiple", "single"}
        Multiple shooting (states as variables with dynamics equalities) or single.
    """

    def __init__(self, problem: LayerProblem, plugin: str, options: dict,
                 shooting: str = "multiple") -> None:
        import casadi as ca

        super().__init__(problem)
        nlp, self.lbx, self.ubx, self.lbg, self.ubg, self.layout = _casadi_nlp(problem, shooting)
        self.shooting = shooting
        self.solver = ca.nlpsol(f"{problem.name}_{plugin}", plugin, nlp, options)
        self.lam_x = np.zeros(self.layout["n_var"])
        self.lam_g = np.zeros(self.layout["n_con"])
        self.last_iterations = 0

    def _forget_duals(self) -> None:
        self.lam_x[:] = 0.0
        self.lam_g[:] = 0.0

    def _solve(self, x0, ref, nu_prev, guess):
        p, lay = self.p, self.layout
        Xg, Wg, Sg = guess
        Wg = np.clip(Wg, -p.upper, p.upper)
        parts = ([Xg.ravel()] if lay["n_x"] else []) + [Wg.ravel(), Sg.ravel()]
        z0 = np.concatenate(parts)
        if self.cold:
            lam_x, lam_g = np.zeros_like(self.lam_x), np.zeros_like(self.lam_g)
        else:
            lam_x = _shift_blocks(self.lam_x, lay["blocks_x"])
            lam_g = _shift_blocks(self.lam_g, lay["blocks_g"])
        params = np.concatenate([x0, np.asarray(ref, dtype=float).ravel(), nu_prev])
        sol = self.solver(x0=z0, p=params, lbx=self.lbx, ubx=self.ubx, lbg=self.lbg,
                          ubg=self.ubg, lam_x0=lam_x, lam_g0=lam_g)
        stats = self.solver.stats()
        self.last_status = str(stats.get("return_status", ""))
        self.last_iterations = int(stats.get("iter_count", 0))
        ok = bool(stats.get("success", False))
        z = np.asarray(sol["x"]).ravel()
        self.lam_x = np.asarray(sol["lam_x"]).ravel().copy()
        self.lam_g = np.asarray(sol["lam_g"]).ravel().copy()
        n_x = lay["n_x"]
        W = z[n_x: n_x + 3 * p.Nc].reshape(p.Nc, 3).copy()
        S = z[n_x + 3 * p.Nc:].reshape(p.N, -1).copy() if p.n_slack else np.zeros((p.N, 0))
        X = z[:n_x].reshape(p.N + 1, 3).copy() if n_x else rollout(x0, W, p.N, p.dt)
        return ok, X, W, S


IPOPT_OPTIONS = {
    "print_time": False,
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 200,
    "ipopt.warm_start_init_point": "yes",
    "ipopt.warm_start_bound_push": 1e-6,
    "ipopt.warm_start_mult_bound_push": 1e-6,
    "ipopt.mu_init": 1e-4,
}
"""IPOPT options of the benchmark (quiet, warm-started from the shifted primal-dual).

The primal-dual warm start with a small initial barrier parameter takes ~8-10
iterations per solve on the built-in scenarios, against ~15-18 from the primal
guess alone with IPOPT's default barrier start.
"""

SQP_OPTIONS = {
    "qpsol": "qrqp",
    "qpsol_options": {"print_iter": False, "print_header": False, "error_on_fail": False,
                      "min_lam": 1e-6},
    "print_header": False,
    "print_iteration": False,
    "print_status": False,
    "print_time": False,
    "error_on_fail": False,
    "hessian_approximation": "exact",
    "convexify_strategy": "eigen-reflect",
    "max_iter": 50,
    "max_iter_ls": 10,
    "tol_pr": 1e-8,
    "tol_du": 1e-8,
}
"""sqpmethod options of the benchmark (exact Hessian, negative eigenvalues reflected).

Chosen on the built-in scenarios (fewest failures, then time): ``"regularize"``
(a Gershgorin shift) converges only linearly, the slack curvature dwarfing the
rest; ``"eigen-clip"`` and the default 3 line-search steps oscillate at some
obstacle passes; qrqp's default ``min_lam = 0`` puts every shifted multiplier,
however small, into the initial active set and then declares a QP that still
violates a clearance row converged; L-BFGS needs ~15x the time on the circle.
"""


class CvxpyLayer(_Layer):
    """The linear-MPC recipe: one Gauss-Newton QP per sample, rebuilt in cvxpy, OSQP.

    The model is linearised around the shifted previous solution (dynamics,
    tracking and obstacle-potential residuals, clearance) and rebuilt from
    scratch every sample; the first sample repeats it ``first_step_iterations``
    times like rti_mpc. OSQP runs with cvxpy's defaults.
    """

    def __init__(self, problem: LayerProblem, solver_options: dict | None = None) -> None:
        import cvxpy  # noqa: F401  (fail early if missing)

        super().__init__(problem)
        self.solver_options = dict(solver_options or {})
        p = problem
        self._sel = np.zeros((p.N, p.Nc))
        self._sel[np.arange(p.N), p.stage_input] = 1.0

    def _solve(self, x0, ref, nu_prev, guess):
        X, W, S = guess
        iterations = self.p.solver.first_step_iterations if self.cold else 1
        for _ in range(iterations):
            ok, X, W, S = self._qp(x0, np.asarray(ref, dtype=float), nu_prev, X, W, S)
            if not ok:
                return False, X, W, S
        return True, X, W, S

    def _qp(self, x0, ref, nu_prev, X_lin, W_lin, S_lin):
        import cvxpy as cp

        p = self.p
        N, Nc, dt = p.N, p.Nc, p.dt
        X = cp.Variable((N + 1, 3))
        W = cp.Variable((Nc, 3))
        sel = self._sel
        U, V, Rr = sel @ W[:, 0], sel @ W[:, 1], sel @ W[:, 2]
        psi = X_lin[:-1, 2]
        c, s = np.cos(psi), np.sin(psi)
        nu_lin = W_lin[p.stage_input]
        a02 = dt * (-s * nu_lin[:, 0] - c * nu_lin[:, 1])
        a12 = dt * (c * nu_lin[:, 0] - s * nu_lin[:, 1])
        constraints = [
            X[0] == x0,
            X[1:, 0] == X[:-1, 0] + cp.multiply(dt * c, U) - cp.multiply(dt * s, V)
            + cp.multiply(a02, X[:-1, 2] - psi),
            X[1:, 1] == X[:-1, 1] + cp.multiply(dt * s, U) + cp.multiply(dt * c, V)
            + cp.multiply(a12, X[:-1, 2] - psi),
            X[1:, 2] == X[:-1, 2] + dt * Rr,
            W <= np.tile(p.upper, (Nc, 1)),
            W >= -np.tile(p.upper, (Nc, 1)),
        ]
        dW = W - cp.vstack([nu_prev[None, :], W[:-1]]) if Nc > 1 else W - nu_prev[None, :]
        if p.has_rates:
            step = np.tile(np.minimum(p.rate_step, 1e30), (Nc, 1))
            constraints += [dW <= step, dW >= -step]
        # tracking error with the heading wrapped at the linearisation point
        target = ref.copy()
        target[:, 2] = X_lin[:, 2] - wrap(X_lin[:, 2] - ref[:, 2])
        cost = cp.sum_squares(cp.multiply(np.sqrt(p.state_weight[1:]), X[1:] - target[1:]))
        cost += cp.sum_squares(cp.multiply(np.sqrt(p.input_count[:, None] * p.R), W))
        cost += cp.sum_squares(cp.multiply(np.tile(np.sqrt(p.Rd), (Nc, 1)), dW))
        clear = normal = None
        if p.has_potential or p.n_slack:
            clear, normal = clearances(X_lin[1:, :2], p.obs_a, p.obs_b, p.obs_radius)
        if p.has_potential:
            g, dg = potential_factor(clear, p.zeta, p.obstacle_range)
            ks, os_ = np.nonzero((g != 0.0) | (dg != 0.0))
            if ks.size:
                sqrt_s = math.sqrt(p.S_obs)
                T = 2 * ks.size
                Mx = np.zeros((T, N + 1))
                My = np.zeros((T, N + 1))
                Mu = np.zeros((T, Nc))
                Mv = np.zeros((T, Nc))
                b = np.zeros(T)
                for t, (k0, o) in enumerate(zip(ks, os_)):
                    k = k0 + 1
                    j = min(k - 1, Nc - 1)
                    nx, ny = normal[k0, o]
                    for axis, M in ((0, Mu), (1, Mv)):
                        row = 2 * t + axis
                        speed = W_lin[j, axis]
                        r0 = sqrt_s * speed * g[k0, o]
                        jx = sqrt_s * speed * dg[k0, o] * nx
                        jy = sqrt_s * speed * dg[k0, o] * ny
                        jv = sqrt_s * g[k0, o]
                        Mx[row, k] = jx
                        My[row, k] = jy
                        M[row, j] = jv
                        b[row] = r0 - jx * X_lin[k, 0] - jy * X_lin[k, 1] - jv * speed
                residual = Mx @ X[:, 0] + My @ X[:, 1] + Mu @ W[:, 0] + Mv @ W[:, 1] + b
                cost += cp.sum_squares(residual)
        Svar = None
        if p.n_slack:
            Svar = cp.Variable((N, p.n_obs), nonneg=True)
            cost += p.slack_weight * cp.sum_squares(Svar) + p.slack_weight_linear * cp.sum(Svar)
            for o in range(p.n_obs):
                nx, ny = normal[:, o, 0], normal[:, o, 1]
                offset = clear[:, o] - nx * X_lin[1:, 0] - ny * X_lin[1:, 1]
                constraints.append(cp.multiply(nx, X[1:, 0]) + cp.multiply(ny, X[1:, 1])
                                   + offset + Svar[:, o] >= p.margin)
        problem = cp.Problem(cp.Minimize(cost), constraints)
        problem.solve(solver=cp.OSQP, **self.solver_options)
        self.last_status = str(problem.status)
        ok = problem.status == cp.OPTIMAL and W.value is not None
        if not ok:
            return False, X_lin, W_lin, S_lin
        S = Svar.value.copy() if Svar is not None else np.zeros((N, 0))
        return True, np.asarray(X.value).copy(), np.asarray(W.value).copy(), S


# ---------------------------------------------------------------------- controllers


class PeerController:
    """Re-planner then tracker, every sample, like :class:`rti_mpc.Controller`.

    Parameters
    ----------
    scenario : rti_mpc.Scenario
        The run: reference, obstacles and both layers' settings.
    """

    label = "peer"

    def __init__(self, scenario: rti_mpc.Scenario) -> None:
        rp, tk = scenario.replanner, scenario.tracker
        if rp.dt != tk.dt:
            raise ValueError("tracker.dt: expected the re-planner's dt")
        self.dt = rp.dt
        self.reference = scenario.reference
        self.replanner_settings = rp
        self.replanner_problem = LayerProblem.replanner(rp, scenario.obstacles,
                                                        scenario.vehicle_radius)
        self.tracker_problem = LayerProblem.tracker(tk)
        self.replanner = self._layer(self.replanner_problem)
        self.tracker = self._layer(self.tracker_problem)
        self._offsets = rp.dt * np.arange(rp.horizon + 1)
        self._plan_rows = np.minimum(np.arange(tk.horizon + 1), rp.horizon)
        self.limits = tk.limits.upper
        self._nu = np.zeros(3)
        self.plan = np.zeros((rp.horizon + 1, 3))

    def _layer(self, problem: LayerProblem) -> _Layer:  # pragma: no cover - abstract
        raise NotImplementedError

    @property
    def failures(self) -> int:
        """Failed solves of both layers since construction."""
        return self.replanner.failures + self.tracker.failures

    def reference_window(self, eta: np.ndarray, t: float) -> np.ndarray:
        """The global reference over the re-planner's horizon, shape (Np+1, 3)."""
        start = t
        if self.replanner_settings.reference == "path":
            start = path_reference_time(self.reference, eta[:2], t)
        return np.asarray(self.reference.evaluate(start + self._offsets), dtype=float)

    def step(self, eta: Sequence[float] | np.ndarray, t: float) -> np.ndarray:
        """Re-plan, track and return the input [u, v, r] to apply now (a new array)."""
        eta = np.asarray(eta, dtype=float)
        ref = self.reference_window(eta, float(t))
        plan = self.replanner.solve(eta, ref, self._nu)
        self.plan = plan
        target = plan[self._plan_rows]
        self.tracker.solve(eta, target, self._nu)
        nu = np.clip(self.tracker.W[0], -self.limits, self.limits)
        self._nu = nu
        return nu.copy()


class SlsqpPeer(PeerController):
    """Full NLP per layer by scipy's SLSQP, single shooting, analytic gradients."""

    label = "SLSQP (scipy, full NLP)"
    ftol = 1e-8
    maxiter = 200

    def _layer(self, problem):
        return SlsqpLayer(problem, ftol=self.ftol, maxiter=self.maxiter)


class IpoptPeer(PeerController):
    """CasADi + IPOPT, multiple shooting, built once, primal-dual warm start."""

    label = "IPOPT (CasADi, multiple shooting)"
    options = IPOPT_OPTIONS

    def _layer(self, problem):
        return CasadiLayer(problem, "ipopt", dict(self.options), "multiple")


class SqpPeer(PeerController):
    """CasADi sqpmethod + qrqp, exact Hessian, built once, primal-dual warm start."""

    label = "SQP qrqp (CasADi sqpmethod)"
    options = SQP_OPTIONS
    # single shooting: with multiple shooting and eigen-clip, casadi 3.8's sqpmethod
    # ends without converging and its stats() raises (null return status)
    shooting = "single"

    def _layer(self, problem):
        return CasadiLayer(problem, "sqpmethod", dict(self.options), self.shooting)


class CvxpyPeer(PeerController):
    """One Gauss-Newton QP per layer per sample, rebuilt in cvxpy, solved by OSQP."""

    label = "cvxpy + OSQP (rebuilt per step)"
    solver_options: dict = {}

    def _layer(self, problem):
        return CvxpyLayer(problem, self.solver_options)


# ------------------------------------------------------------------------ registry


def _missing_modules(*names: str) -> list[str]:
    return [n for n in names if importlib.util.find_spec(n) is None]


def _casadi_reason(plugin: str, qp: str | None = None) -> str | None:
    missing = _missing_modules("casadi")
    if missing:
        return "casadi is not installed"
    import casadi as ca

    if not ca.has_nlpsol(plugin):
        return f"casadi has no nlpsol plugin {plugin!r}"
    if qp is not None and not ca.has_conic(qp):
        return f"casadi has no QP plugin {qp!r}"
    return None


def _cvxpy_reason() -> str | None:
    if _missing_modules("cvxpy"):
        return "cvxpy is not installed"
    import cvxpy as cp

    if "OSQP" not in cp.installed_solvers():
        return "cvxpy has no OSQP solver"
    return None


@dataclass(frozen=True)
class PeerSpec:
    """A peer: its class and a check that says why it cannot run (None if it can)."""

    key: str
    cls: type
    unavailable: Callable[[], str | None]

    @property
    def label(self) -> str:
        """The peer's name in tables."""
        return self.cls.label


PEERS: tuple[PeerSpec, ...] = (
    PeerSpec("slsqp", SlsqpPeer, lambda: None),
    PeerSpec("ipopt", IpoptPeer, lambda: _casadi_reason("ipopt")),
    PeerSpec("sqp_qrqp", SqpPeer, lambda: _casadi_reason("sqpmethod", "qrqp")),
    PeerSpec("cvxpy_osqp", CvxpyPeer, _cvxpy_reason),
)


def available_peers() -> list[tuple[PeerSpec, str | None]]:
    """Every peer with the reason it is skipped (``None`` when it can run)."""
    out = []
    for spec in PEERS:
        try:
            reason = spec.unavailable()
        except Exception as err:  # a broken install is a skip, with its reason
            reason = f"{type(err).__name__}: {err}"
        out.append((spec, reason))
    return out
