"""The stage-structured QP: the boundary between costs and models above, solvers below.

One :class:`StageQp` per layer, built once and refreshed in place every step.
Costs and the model write it (linearised dynamics, Gauss-Newton stage terms,
soft position rows); a backend (:mod:`rti_mpc.backends`) reads it and writes the
solution back into :attr:`StageQp.z`. Nothing in it knows a vehicle or a solver.

The QP, in the absolute variables ``x_0..x_N`` (nx each), ``w_0..w_{Nc-1}`` (nu each,
the input applied at stage k is ``u_k = w_{min(k, Nc-1)}``) and slacks
``s_{k,o} >= 0`` (N x nh)::

    min   sum_{k=1..N} [ g_k'(z_k - zl_k) + 1/2 (z_k - zl_k)' H_k (z_k - zl_k) ]     z_k = [x_k, u_{k-1}]
        + sum_{j} r_delta . (w_j - w_{j-1})^2        (w_{-1} = u_prev, the last applied input)
        + sum_j lm_weight . (w_j - w_lin,j)^2 + sum (slack_quadratic s^2 + slack_linear s)
    s.t.  x_0 = x0 (the measurement)
          x_{k+1} = A_k x_k + B_k u_k + c_k
          u_lower <= w_j <= u_upper
          |w_j - w_{j-1}| <= rate_step                (when has_rates)
          n_{k,o} . p(x_{k+1}) + s_{k,o} >= rhs_{k,o}  (soft position rows, p = the model's position)

``zl`` is the linearisation point, held in :attr:`z` until the backend overwrites it
with the solution.
"""

from __future__ import annotations

import numpy as np

from ._kernels.dynamics import linearise_dynamics
from ._kernels.geometry import INF
from .models import Model

__all__ = ["StageQp"]


class StageQp:
    """Buffers of one layer's stage-structured QP (see the module docstring).

    Parameters
    ----------
    model : Model
        The prediction model (sizes, position indices, input bounds).
    horizon : int
        Stages N.
    control_horizon : int
        Free inputs Nc (1 <= Nc <= N).
    dt : float
        Sample time [s] the model steps by.
    n_rows : int
        Soft position rows per stage (clearance half-planes), >= 0.
    rate_step : array_like, shape (nu,)
        Largest input change per sample (``inf`` for none).
    r_delta : array_like, shape (nu,)
        Weights on input increments.
    lm_weight : float or array_like, shape (nu,)
        Levenberg-Marquardt weights on the change of each free input.
    slack_quadratic, slack_linear : float
        Weights of the slacks of the soft rows.

    Attributes
    ----------
    z : ndarray, shape (n_primal,)
        The primal iterate ``[x_0..x_N, w_0..w_{Nc-1}, s]``: the linearisation point
        before a solve, the solution after one. ``x``, ``w`` and ``slack`` are views.
    dyn_A, dyn_B, dyn_c : ndarray, shapes (N, nx, nx), (N, nx, nu), (N, nx)
        Linearised dynamics.
    cost_H, cost_g : ndarray, shapes (N, nz, nz), (N, nz)
        Gauss-Newton Hessian and gradient of stage k = 1..N over ``[x_k, u_{k-1}]``
        (row k - 1), nz = nx + nu.
    stage_cost : float
        The cost at the linearisation point (the Gauss-Newton model's constant).
    row_normals, row_rhs : ndarray, shapes (N, nh, 2), (N, nh)
        Soft position rows of stages 1..N (row k - 1); ``rhs = -INF`` switches a row off.
    u_prev : ndarray, shape (nu,)
        The last applied input.
    x0 : ndarray, shape (nx,)
        The measured state (set in the feedback phase).
    """

    def __init__(
        self,
        model: Model,
        horizon: int,
        control_horizon: int,
        dt: float,
        n_rows: int,
        rate_step: np.ndarray,
        r_delta: np.ndarray,
        lm_weight: float | np.ndarray,
        slack_quadratic: float,
        slack_linear: float,
    ) -> None:
        N, Nc, nh = int(horizon), int(control_horizon), int(n_rows)
        nx, nu = model.nx, model.nu
        self.model = model
        self.dt = float(dt)
        self.n_stages, self.n_free, self.n_rows = N, Nc, nh
        self.nx, self.nu, self.nz = nx, nu, nx + nu
        self.position_indices = model.position_indices
        self.heading_index = -1 if model.heading_index is None else model.heading_index
        self.u_lower = np.array(model.input_lower, dtype=float).clip(-INF, INF)
        self.u_upper = np.array(model.input_upper, dtype=float).clip(-INF, INF)
        self.rate_step = np.minimum(np.asarray(rate_step, dtype=float), INF)
        self.has_rates = bool(np.any(self.rate_step < INF))
        self.r_delta = np.asarray(r_delta, dtype=float).copy()
        if self.r_delta.shape != (nu,) or self.rate_step.shape != (nu,):
            raise ValueError(f"r_delta, rate_step: expected shape ({nu},)")
        self.lm_weight = np.broadcast_to(np.asarray(lm_weight, dtype=float), (nu,)).copy()
        self.slack_quadratic = float(slack_quadratic)
        self.slack_linear = float(slack_linear)
        self.length_scale = 1.0
        """A length [m] typical of the problem (the way covered over the horizon at the
        speed bound): backends that need a scale for the positions use it."""

        self.x_offset = 0
        self.w_offset = nx * (N + 1)
        self.slack_offset = self.w_offset + nu * Nc
        self.n_primal = self.slack_offset + N * nh
        self.z = np.zeros(self.n_primal)
        self.x = self.z[: self.w_offset].reshape(N + 1, nx)
        self.w = self.z[self.w_offset : self.slack_offset].reshape(Nc, nu)
        self.slack = self.z[self.slack_offset :].reshape(N, nh)
        self.x0 = np.zeros(nx)
        self.u_prev = np.zeros(nu)

        self.dyn_A = np.zeros((N, nx, nx))
        self.dyn_B = np.zeros((N, nx, nu))
        self.dyn_c = np.zeros((N, nx))
        self.cost_H = np.zeros((N, nx + nu, nx + nu))
        self.cost_g = np.zeros((N, nx + nu))
        self.stage_cost = 0.0
        self.row_normals = np.zeros((N, nh, 2))
        self.row_rhs = np.full((N, nh), -INF)
        self._x_next = np.zeros(nx)

    def input_scales(self) -> np.ndarray:
        """Each input's unit for a backend that solves in scaled variables, shape (nu,).

        The larger magnitude of its two bounds, or 1 for an input without a finite,
        non-zero bound: a scaled input then lies in [-1, 1].
        """
        bound = np.maximum(np.abs(self.u_lower), np.abs(self.u_upper))
        # a bound clipped to INF is no bound
        return np.where(np.isfinite(bound) & (bound > 0) & (bound < 1e29), bound, 1.0)

    def linearise_dynamics(self) -> None:
        """Write ``dyn_A``, ``dyn_B``, ``dyn_c`` around the current iterate ``z``."""
        linearise_dynamics(self.model.kernel_functions, self.x, self.w, self.dt, self.dyn_A,
                           self.dyn_B, self.dyn_c, self._x_next)
