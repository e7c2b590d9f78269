"""The real-time-iteration core shared by every MPC layer.

One :class:`RtiCore` holds a nonlinear least-squares optimal control problem on
the kinematic model, the one OSQP instance that solves its QP, and every buffer
a step needs. A step is the real-time iteration:

1. *preparation* (needs no measurement): shift the previous solution one sample,
   let the layer's cost linearise its residuals there (Gauss-Newton), write the
   numbers into the fixed-pattern QP and hand P and A to OSQP (which
   refactorises now, not after the measurement arrives);
2. *feedback*: pin the initial state to the measurement, warm-start primal and
   dual from the shifted solution, solve.

Both phases run inside :meth:`RtiCore.step`, once the measurement is there (the
controllers' ``step(eta, t)`` gets both at once); they are timed separately
(``StepInfo.preparation_time``, ``feedback_time``), so the latency a split loop
would save can be read off, but they are not yet callable on their own.

The layer (tracker or re-planner) owns only its cost: an object with a
``linearise(core) -> float`` method that fills ``core.stage_hessian``,
``core.stage_gradient`` (and, for clearance, ``core.hs_normals`` and
``core.hs_rhs``) from ``core.x_lin`` and ``core.w_lin`` and returns the cost.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from enum import IntEnum
from typing import Protocol

import numpy as np
import osqp
import scipy.sparse as sp

from . import _kernels as K
from .errors import RtiMpcWarning
from .qp_layout import QpLayout, build_layout
from .settings import Limits, SolverSettings

__all__ = ["RtiCore", "StepInfo", "SolverStatus", "Cost"]

_TWO_PI = 2.0 * math.pi


class SolverStatus(IntEnum):
    """Status of a layer's step: OSQP's codes, plus our own below 1."""

    NOT_RUN = 0
    NON_FINITE_SOLUTION = -1
    SOLVED = 1
    SOLVED_INACCURATE = 2
    PRIMAL_INFEASIBLE = 3
    PRIMAL_INFEASIBLE_INACCURATE = 4
    DUAL_INFEASIBLE = 5
    DUAL_INFEASIBLE_INACCURATE = 6
    MAX_ITER_REACHED = 7
    TIME_LIMIT_REACHED = 8
    NON_CONVEX = 9
    SIGINT = 10
    UNSOLVED = 11


@dataclass(slots=True)
class StepInfo:
    """What one layer's last step did; one object per layer, updated in place.

    Attributes
    ----------
    status : SolverStatus
        Status of the last QP of the step.
    iterations : int
        OSQP iterations summed over the step's QPs.
    qp_count : int
        QPs solved in the step (1 for a real-time iteration).
    objective : float
        Gauss-Newton model of the layer's cost at the step's solution.
    preparation_time, feedback_time, qp_time, total_time : float
        Seconds spent linearising and filling the QP, in the feedback phase,
        inside OSQP's solve, and in the whole step.
    fallback : bool
        Whether the step fell back to the shifted previous solution.
    fallback_count : int
        Fallbacks since construction (or :meth:`RtiCore.reset`).
    consecutive_failures : int
        Failed QPs in a row up to this step.
    steps : int
        Steps since construction (or reset).
    """

    status: SolverStatus = SolverStatus.NOT_RUN
    iterations: int = 0
    qp_count: int = 0
    objective: float = math.nan
    preparation_time: float = 0.0
    feedback_time: float = 0.0
    qp_time: float = 0.0
    total_time: float = 0.0
    fallback: bool = False
    fallback_count: int = 0
    consecutive_failures: int = 0
    steps: int = 0


class Cost(Protocol):
    """What a layer gives the core: its Gauss-Newton linearisation."""

    def linearise(self, core: "RtiCore") -> float:
        """Fill the core's stage terms at its linearisation point; return the cost."""


_STATUS_BY_CODE = {int(s): s for s in SolverStatus}


class RtiCore:
    """Fixed-pattern QP, one OSQP instance and the buffers of one MPC layer.

    Parameters
    ----------
    horizon : int
        Prediction horizon N (stages).
    control_horizon : int
        Free inputs Nc; inputs after Nc are held at the last free one.
    dt : float
        Sample time [s] (the Euler step).
    limits : Limits
        Input box and optional rate bounds.
    solver : SolverSettings
        OSQP and iteration settings.
    r_delta : array_like, shape (3,)
        Weights on input increments (the first from the last applied input).
    n_halfspaces : int
        Clearance constraints per stage (0 for none).
    """

    def __init__(
        self,
        horizon: int,
        control_horizon: int,
        dt: float,
        limits: Limits,
        solver: SolverSettings,
        r_delta: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 0.0),
        n_halfspaces: int = 0,
    ) -> None:
        self.horizon = int(horizon)
        self.control_horizon = int(control_horizon)
        self.dt = float(dt)
        self.limits = limits
        self.solver_settings = solver
        self.r_delta = np.asarray(r_delta, dtype=float).copy()
        self.layout: QpLayout = build_layout(
            self.horizon, self.control_horizon, int(n_halfspaces), limits.has_rate_limits,
            self.r_delta, solver.input_regularization, solver.slack_weight,
            solver.slack_weight_linear,
        )
        lay = self.layout
        N, Nc, nh = self.horizon, self.control_horizon, lay.n_halfspaces
        self.input_upper = limits.upper
        self.input_lower = -self.input_upper
        self.rate_step = limits.rate_upper * self.dt
        self._rate_step_capped = np.minimum(self.rate_step, K.OSQP_INF)

        # primal and dual iterate: the solution after a step, the linearisation point
        # after the shift at the start of the next one
        self.z = np.zeros(lay.n_var)
        self.y = np.zeros(lay.n_con)
        self.x_lin = self.z[: lay.w_offset].reshape(N + 1, 3)
        self.w_lin = self.z[lay.w_offset : lay.slack_offset].reshape(Nc, 3)
        self._x_view = self.x_lin.view()
        self._x_view.flags.writeable = False
        self._w_view = self.w_lin.view()
        self._w_view.flags.writeable = False
        self.stage_hessian = np.zeros((N, 6, 6))
        self.stage_gradient = np.zeros((N, 6))
        self.hs_normals = np.zeros((N, nh, 2))
        self.hs_rhs = np.full((N, nh), -K.OSQP_INF)
        self.p_data = lay.P.data.copy()
        self.a_data = lay.A.data.copy()
        self.q = lay.q_const.copy()
        self.lower = np.full(lay.n_con, -K.OSQP_INF)
        self.upper = np.full(lay.n_con, K.OSQP_INF)
        self._fill_constant_bounds()
        self._nu_prev = np.zeros(3)
        self._x0 = np.zeros(3)
        self.heading_offset = 0.0
        """Multiple of 2 pi [rad] subtracted from the caller's heading in the last step:
        ``x_solution`` headings plus this are on the caller's branch."""
        self.info = StepInfo()
        self._zeros_n = np.zeros(lay.n_var)
        self._zeros_m = np.zeros(lay.n_con)
        self._solver = self._setup_osqp()
        self._cold = True

    # ----------------------------------------------------------------- set-up

    def _fill_constant_bounds(self) -> None:
        lay = self.layout
        self.lower[lay.input_row : lay.rate_row] = np.tile(self.input_lower, self.control_horizon)
        self.upper[lay.input_row : lay.rate_row] = np.tile(self.input_upper, self.control_horizon)
        self.lower[lay.slack_row :] = 0.0
        self.upper[lay.slack_row :] = K.OSQP_INF

    def _setup_osqp(self) -> osqp.OSQP:
        s = self.solver_settings
        # a nominal linearisation (at rest, at the origin) gives the setup real numbers
        self._fill(self._zero_cost_linearise())
        P = self.layout.P.copy()
        P.data[:] = self.p_data
        A = self.layout.A.copy()
        A.data[:] = self.a_data
        solver = osqp.OSQP()
        solver.setup(
            P, self.q, A, self.lower, self.upper,
            verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
            polishing=s.polishing, rho=s.rho, warm_starting=True,
            # iteration-based rho adaptation and termination checks keep runs
            # deterministic (OSQP's default adapts on measured time)
            adaptive_rho_interval=25, check_termination=5,
            time_limit=1e10 if s.time_limit is None else s.time_limit,
        )
        # the extension object takes arrays as they are; the Python wrapper copies
        # and clips them on every call, which costs more than the QP data itself
        self._ext = getattr(solver, "_solver", None)
        return solver

    def _zero_cost_linearise(self) -> float:
        self.stage_hessian[:] = 0.0
        self.stage_gradient[:] = 0.0
        return 0.0

    # ----------------------------------------------------------------- public

    @property
    def x_solution(self) -> np.ndarray:
        """Predicted states of the last step, shape (N+1, 3), read-only.

        The next step overwrites it. Headings are on the branch nearest zero: add
        ``heading_offset`` for the caller's.
        """
        return self._x_view

    @property
    def w_solution(self) -> np.ndarray:
        """Free inputs of the last step, shape (Nc, 3), read-only; the next step overwrites it."""
        return self._w_view

    def qp_matrices(
        self, cost: Cost, x0: np.ndarray, nu_prev: np.ndarray
    ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray, float]:
        """The QP the next solve would see at the current linearisation point.

        For inspection and tests: linearises ``cost`` at ``x_lin``/``w_lin`` as they
        are now (no shift), pins the initial state to ``x0`` (shape (3,)), starts the
        increments from ``nu_prev`` (shape (3,)) and returns copies.

        Returns
        -------
        P : scipy.sparse.csc_matrix, shape (n, n)
            Upper triangle of the Hessian.
        q : ndarray, shape (n,)
        A : scipy.sparse.csc_matrix, shape (m, n)
        l, u : ndarray, shape (m,)
        constant : float
            Added to ``0.5 z'Pz + q'z`` it gives the Gauss-Newton model of the cost.
        """
        self._x0[:] = x0
        self._nu_prev[:] = nu_prev
        constant = self._fill(cost.linearise(self))
        self.lower[:3] = self._x0
        self.upper[:3] = self._x0
        P = self.layout.P.copy()
        P.data[:] = self.p_data
        A = self.layout.A.copy()
        A.data[:] = self.a_data
        return P, self.q.copy(), A, self.lower.copy(), self.upper.copy(), constant

    def reset(self) -> None:
        """Forget the previous solution; the next step starts cold, as after construction."""
        self._cold = True
        self.z[:] = 0.0
        self.y[:] = 0.0
        self._nu_prev[:] = 0.0
        self.heading_offset = 0.0
        # OSQP keeps state across solves (rho and more): a new instance, set up as at
        # construction, makes a reset run repeat a fresh one exactly
        self._solver = self._setup_osqp()
        self.info.fallback_count = 0
        self.info.consecutive_failures = 0
        self.info.steps = 0
        self.info.status = SolverStatus.NOT_RUN

    def step(self, x0: np.ndarray, nu_prev: np.ndarray, cost: Cost) -> StepInfo:
        """One real-time iteration (or ``sqp_iterations`` of them) from state ``x0``.

        Parameters
        ----------
        x0 : ndarray, shape (3,)
            Measured state [x, y, psi] (heading on any branch).
        nu_prev : ndarray, shape (3,)
            Input applied in the previous sample (increments start from it).
        cost : Cost
            The layer's cost.

        Returns
        -------
        StepInfo
            This core's step information (the same object every call).
        """
        t_start = time.perf_counter_ns()
        info = self.info
        self._x0[:] = x0
        # work on the heading branch nearest zero, so OSQP sees the same numbers
        # whatever branch the caller's heading is on (its tolerances are absolute)
        self.heading_offset = _TWO_PI * round(float(self._x0[2]) / _TWO_PI)
        self._x0[2] -= self.heading_offset
        self._nu_prev[:] = nu_prev
        if self._cold:
            self._initialise(self._x0)
            iterations = self.solver_settings.first_step_iterations
        else:
            K.shift_solution(
                self.z, self.x_lin, self.w_lin, self.horizon, self.layout.slack_offset,
                self.layout.n_halfspaces, self.dt,
            )
            lay = self.layout
            K.shift_duals(self.y, lay.dual_block_starts, lay.dual_block_stages,
                          lay.dual_block_widths)
            iterations = self.solver_settings.sqp_iterations
        # follow the measurement across +-pi: a 2 pi shift of every linearised
        # heading changes nothing but the branch
        turns = round(float(self._x0[2] - self.x_lin[0, 2]) / _TWO_PI)
        if turns != 0:
            self.x_lin[:, 2] += turns * _TWO_PI

        info.iterations = 0
        info.qp_count = 0
        info.preparation_time = 0.0
        info.feedback_time = 0.0
        info.qp_time = 0.0
        info.fallback = False
        for _ in range(iterations):
            t_prep = time.perf_counter_ns()
            constant = self._fill(cost.linearise(self))
            self._upload_matrices()
            t_feedback = time.perf_counter_ns()
            ok = self._feedback(constant)
            t_end = time.perf_counter_ns()
            info.preparation_time += (t_feedback - t_prep) * 1e-9
            info.feedback_time += (t_end - t_feedback) * 1e-9
            if not ok:
                self._fall_back()
                break
        info.steps += 1
        info.total_time = (time.perf_counter_ns() - t_start) * 1e-9
        return info

    # ---------------------------------------------------------------- phases

    def _initialise(self, x0: np.ndarray) -> None:
        self.z[:] = 0.0
        self.y[:] = 0.0
        self.x_lin[:] = x0
        self._cold = False

    def _fill(self, stage_cost: float) -> float:
        lay = self.layout
        return K.fill_qp(
            self.x_lin, self.w_lin, self.z, self.dt, self.stage_hessian, self.stage_gradient,
            stage_cost, lay.p_const, lay.p_stage_map, lay.q_const, self.r_delta,
            self.solver_settings.input_regularization, self._nu_prev,
            self.a_data, lay.dyn_map, lay.has_rates, lay.dyn_row, lay.rate_row,
            self._rate_step_capped, self.hs_normals, self.hs_rhs, lay.hs_map, lay.hs_row,
            lay.w_offset, self.p_data, self.q, self.lower, self.upper,
        )

    def _upload_matrices(self) -> None:
        if self._ext is not None:
            self._ext.update_data_mat(P_x=self.p_data, P_i=None, A_x=self.a_data, A_i=None)
            self._ext.update_data_vec(q=self.q, l=None, u=None)
        else:  # pragma: no cover - only if osqp's wrapper changes shape
            self._solver.update(Px=self.p_data, Ax=self.a_data, q=self.q)

    def _feedback(self, constant: float) -> bool:
        info = self.info
        self.lower[:3] = self._x0
        self.upper[:3] = self._x0
        t_qp = time.perf_counter_ns()
        if self._ext is not None:
            ext = self._ext
            ext.update_data_vec(q=None, l=self.lower, u=self.upper)
            if self.solver_settings.warm_start:
                ext.warm_start(self.z, self.y)
            else:
                ext.warm_start(self._zeros_n, self._zeros_m)
            ext.solve()
            result = ext.info
            solution = ext.solution
        else:  # pragma: no cover
            self._solver.update(l=self.lower, u=self.upper)
            self._solver.warm_start(x=self.z, y=self.y)
            out = self._solver.solve(raise_error=False)
            result, solution = out.info, out
        info.qp_time += (time.perf_counter_ns() - t_qp) * 1e-9
        info.qp_count += 1
        info.iterations += int(result.iter)
        code = int(result.status_val)
        info.status = _STATUS_BY_CODE.get(code, SolverStatus.UNSOLVED)
        if info.status is not SolverStatus.SOLVED:
            return False
        x = solution.x
        if not K.all_finite(x):
            info.status = SolverStatus.NON_FINITE_SOLUTION
            return False
        self.z[:] = x
        # the initial state is pinned by an equality row that OSQP meets only to its
        # tolerance: make the prediction start exactly at the measurement
        self.x_lin[0] = self._x0
        self.y[:] = solution.y
        info.objective = float(result.obj_val) + constant
        info.consecutive_failures = 0
        return True

    def _fall_back(self) -> None:
        """Keep the shifted previous inputs, clipped to the bounds, rolled out from x0."""
        info = self.info
        info.fallback = True
        info.fallback_count += 1
        info.consecutive_failures += 1
        if info.consecutive_failures == 1:
            # once per streak: a control loop must not drown in warnings, nor miss one
            warnings.warn(
                f"QP {info.status.name}: fell back to the shifted previous solution "
                "(see StepInfo.fallback)", RtiMpcWarning, stacklevel=2,
            )
        K.clip_inputs(self.w_lin, self.input_lower, self.input_upper, self._nu_prev,
                          self.rate_step)
        K.rollout(self._x0, self.w_lin, self.dt, self.x_lin)
        self.y[:] = 0.0
        info.objective = math.nan
        if info.consecutive_failures % self.solver_settings.max_consecutive_failures == 0:
            self._cold = True
            self._solver = self._setup_osqp()
        else:
            # a failed solve can leave OSQP's adapted rho far off (1e-6 after
            # non-finite data), which would spoil the next, healthy QP
            self._restore_rho()

    def _restore_rho(self) -> None:
        if self._ext is not None:
            self._ext.update_rho(self.solver_settings.rho)
        else:  # pragma: no cover
            self._solver.update_settings(rho=self.solver_settings.rho)
