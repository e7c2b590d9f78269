"""The real-time-iteration core shared by every MPC layer, for any model and any backend.

One :class:`RtiCore` holds a nonlinear least-squares optimal control problem on a
:class:`~rti_mpc.models.Model`, its stage-structured QP
(:class:`~rti_mpc.stage_qp.StageQp`), the backend that solves it and every
buffer a step needs. A step is the real-time iteration, in two public phases:

1. :meth:`RtiCore.prepare` (needs no measurement): shift the previous solution
   one sample, let the layer's cost linearise its residuals there (Gauss-Newton),
   linearise the model, and let the backend do its expensive work (OSQP
   refactorises, DAQP condenses); with ``SolverSettings.advanced_step`` also solve
   that QP at the predicted state and linearise again at its solution;
2. :meth:`RtiCore.feedback`: pin the initial state to the measurement, solve,
   and fall back safely if the solve fails.

:meth:`RtiCore.step` is both. ``prepare`` assumes the vehicle is near where the
previous solution predicted it (that is where it linearises); the heading's
branch is matched to the measurement in ``feedback``. The very first step (and
the first after a cold restart) has nothing to shift: ``prepare`` then does
nothing and ``feedback`` linearises at the measurement itself.

The layer (tracker or re-planner) owns only its cost: an object with a
``linearise(core) -> float`` method that fills ``core.stage_hessian``,
``core.stage_gradient`` (and, for clearance, ``core.hs_normals`` and
``core.hs_rhs``) from ``core.x_lin`` and ``core.w_lin`` and returns the cost.
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import scipy.sparse as sp

from . import _kernels as K
from .backends import SolverStatus, make_backend
from .errors import RtiMpcWarning
from .models import Model
from .settings import SolverSettings
from .stage_qp import StageQp

__all__ = ["RtiCore", "StepInfo", "SolverStatus", "Cost"]

_TWO_PI = 2.0 * math.pi
# an enum member's lookup costs 0.1 us, each time: the hot path's statuses, looked up once
_SOLVED, _SOLVED_INACCURATE = SolverStatus.SOLVED, SolverStatus.SOLVED_INACCURATE


@dataclass(slots=True)
class StepInfo:
    """What one layer's last step did; one object per layer, updated in place.

    Attributes
    ----------
    status : SolverStatus
        Status of the last QP of the step.
    iterations : int
        Backend iterations summed over the step's QPs.
    qp_count : int
        QPs solved in the step: ``sqp_iterations`` (1 for a real-time iteration), plus
        any extra iterations (``SolverSettings.extra_iterations``, ``stall_iterations``),
        plus the advanced step's in the preparation (``SolverSettings.advanced_step``).
    objective : float
        Gauss-Newton model of the layer's cost at the step's solution.
    preparation_time : float
        Seconds spent in the preparation phase (linearising, filling the QP, the
        backend's preparation, the advanced step's QP and linearisation), including
        the re-linearisations of extra SQP iterations.
    feedback_time : float
        Seconds from the measurement to the solution: the latency of
        :meth:`RtiCore.feedback`.
    qp_time : float
        Seconds inside the backend's solver (the advanced step's QP in the preparation
        included, though it is outside the feedback latency).
    total_time : float
        Seconds of the whole step (both phases).
    fallback : bool
        Whether the step fell back to the shifted previous solution (after an advanced
        step, to that step's solution, a QP solved at the predicted state).
    rescued : bool
        Whether a QP of the step (the advanced step's included) failed on the backend
        and was solved by the rescue backend (``SolverSettings.rescue``) instead.
    rescue_count : int
        Rescued QPs since construction (or :meth:`RtiCore.reset`).
    fallback_count : int
        Fallbacks since construction (or :meth:`RtiCore.reset`).
    consecutive_failures : int
        Failed QPs in a row up to this step.
    steps : int
        Steps since construction (or reset).
    backend : str
        The backend that solved the step's QPs.
    advanced_status : SolverStatus
        Status of the preparation's QP at the predicted state
        (``SolverSettings.advanced_step``); ``NOT_RUN`` where there was none (the option
        off, a cold step). A failed one is dropped: the feedback starts from the shifted
        previous solution, as without the option.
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
    rescued: bool = False
    rescue_count: int = 0
    fallback_count: int = 0
    consecutive_failures: int = 0
    steps: int = 0
    backend: str = ""
    advanced_status: SolverStatus = SolverStatus.NOT_RUN


class Cost(Protocol):
    """What a layer gives the core: its Gauss-Newton linearisation."""

    def linearise(self, core: "RtiCore") -> float:
        """Fill the core's stage terms at its linearisation point; return the cost."""


class RtiCore:
    """Stage QP, backend and buffers of one MPC layer.

    Parameters
    ----------
    model : Model
        Prediction model; its input bounds are the QP's input box.
    horizon : int
        Prediction horizon N (stages).
    control_horizon : int
        Free inputs Nc; inputs after Nc are held at the last free one.
    dt : float
        Sample time [s].
    solver : SolverSettings
        Backend, tolerances and iteration settings.
    r_delta : array_like, shape (nu,), optional
        Weights on input increments (the first from the last applied input).
    n_halfspaces : int, optional
        Clearance constraints per stage (0 for none).
    rate_limits : array_like, shape (nu,), optional
        Largest input rate of change [input unit / s] (``inf`` for none).
    damping : array_like, shape (nu,), optional
        Levenberg-Marquardt weights per input, added to the solver's
        ``input_regularization``.
    adaptive_damping : bool, optional
        Apply ``damping`` to an input only while its first planned value alternates
        from sample to sample (see ``_kernels.adapt_damping``).
    length_scale : float, optional
        The way [m] covered over the horizon at the speed bound (the layers pass
        ``settings.length_scale``): the OSQP backend measures positions in it (unit-free
        solving), and its share of one sample, ``length_scale / horizon``, is the way
        ``SolverSettings.linearisation_tolerance`` is a share of.
    stage_reference : ndarray, shape (N+1, nx), optional
        The layer's reference over the horizon, which the layer writes before each
        feedback (the re-planner its reference poses, the tracker the plan it follows):
        ``SolverSettings.stall_iterations`` compares the plan's advance with its way.
        None (default): no stall is ever seen.
    disturbance : bool, optional
        Predict with ``f(x, u) + d``: the constant :attr:`disturbance` d, which the layer
        writes (an estimate of what its model leaves out), enters every stage's
        linearised offset ``c_k``, the shift's extrapolated last state and the
        fallback's rollout, from the next preparation on. Off (default), nothing is added
        anywhere: the numbers are those of the model alone.
    """

    def __init__(
        self,
        model: Model,
        horizon: int,
        control_horizon: int,
        dt: float,
        solver: SolverSettings,
        r_delta: np.ndarray | tuple[float, ...] | None = None,
        n_halfspaces: int = 0,
        rate_limits: np.ndarray | tuple[float, ...] | None = None,
        damping: np.ndarray | tuple[float, ...] | None = None,
        adaptive_damping: bool = False,
        length_scale: float = 1.0,
        disturbance: bool = False,
        stage_reference: np.ndarray | None = None,
    ) -> None:
        if not isinstance(model, Model):
            raise ValueError(f"model: expected a Model, got {type(model).__name__}")
        nu = model.nu
        self.model = model
        self.horizon = int(horizon)
        self.control_horizon = int(control_horizon)
        self.dt = float(dt)
        self.solver_settings = solver
        r_delta = np.zeros(nu) if r_delta is None else np.asarray(r_delta, dtype=float)
        rates = np.full(nu, math.inf) if rate_limits is None else np.asarray(rate_limits, dtype=float)
        if r_delta.shape != (nu,):
            raise ValueError(f"r_delta: expected {nu} weights, got shape {r_delta.shape}")
        if rates.shape != (nu,):
            raise ValueError(f"rate_limits: expected {nu} numbers, got shape {rates.shape}")
        self.r_delta = r_delta.copy()
        self.qp = StageQp(
            model, self.horizon, self.control_horizon, self.dt, int(n_halfspaces),
            rates * self.dt, self.r_delta,
            solver.input_regularization
            + (0.0 if damping is None or adaptive_damping else np.asarray(damping, float)),
            solver.slack_weight, solver.slack_weight_linear,
        )
        qp = self.qp
        qp.length_scale = float(length_scale)
        self.input_lower = qp.u_lower
        self.input_upper = qp.u_upper
        self.rate_step = rates * self.dt
        self._heading = qp.heading_index
        self._functions = model.kernel_functions  # the model is fixed: the QP is sized from it
        self._x_next = np.zeros(model.nx)
        self._x_view = qp.x.view()
        self._x_view.flags.writeable = False
        self._w_view = qp.w.view()
        self._w_view.flags.writeable = False
        self._z_lin = np.zeros(qp.n_primal)
        self._z_shifted = np.zeros(qp.n_primal)  # before an advanced step, to redo it
        self._x_lin_saved = self._z_lin[: qp.w_offset].reshape(qp.x.shape)
        self._w_lin_saved = self._z_lin[qp.w_offset : qp.slack_offset].reshape(qp.w.shape)
        self._adaptive = adaptive_damping and damping is not None
        self._lm_base = qp.lm_weight.copy()
        self._damping = np.zeros(nu) if damping is None else np.asarray(damping, dtype=float)
        span = qp.u_upper - qp.u_lower
        # an alternation counts once the input swings by a tenth of its range
        self._chatter_threshold = 0.1 * np.where(span < 1e29, span, 10.0)
        # the length scale is the horizon's way at the speed bound: one sample's, and a
        # share of it
        self._stage_way = float(length_scale) / max(self.horizon, 1)
        self._defect_limit = solver.linearisation_tolerance * self._stage_way
        # a "solved" input may miss its box or rate band by this much, in its own unit: a
        # share of its bound (of 1 where it has no finite, non-zero one)
        # (input_scales are positive, so an infinite tolerance gives no check, never NaN)
        self._bound_slack = solver.bound_tolerance * qp.input_scales()
        self._last_first_input = np.zeros(nu)
        self._last_change = np.zeros(nu)
        self.heading_offset = 0.0
        """Multiple of 2 pi [rad] subtracted from the caller's heading: ``x_solution``
        headings plus this are on the caller's branch."""
        self._disturbed = bool(disturbance)
        self.disturbance = np.zeros(model.nx)
        """d, shape (nx,) [state units per sample]: added to every predicted state update
        when the core was built with ``disturbance``; read at each linearisation (write it
        before :meth:`prepare`)."""
        # what the model's own rollouts add to f(x, u): d where the QP predicts with it
        self._model_offset = self.disturbance if self._disturbed else np.zeros(model.nx)
        self._shift_buffers = K.BufferTable(
            # a copy: the model's own array is read-only, which a table refuses (its views write)
            K.SHIFT_AND_LINEARISE_BUFFERS, self._functions.copy(), qp.z, qp.x, qp.w, qp.dyn_A,
            qp.dyn_B, qp.dyn_c, self._x_next, self._z_lin,
        )
        self._accept_buffers = K.BufferTable(
            K.ACCEPT_SOLUTION_BUFFERS, qp.x, qp.w, qp.slack, qp.x0, self._x_lin_saved,
            self._w_lin_saved, qp.cost_H, qp.cost_g, qp.r_delta, qp.u_prev, qp.lm_weight,
            self._last_first_input, self._last_change, self._chatter_threshold, self._damping,
            self._lm_base, qp.u_lower, qp.u_upper, qp.rate_step, self._bound_slack,
        )
        self._stall_buffers: K.BufferTable | None = None
        if stage_reference is not None:
            if (not isinstance(stage_reference, np.ndarray)
                    or stage_reference.shape != qp.x.shape or stage_reference.dtype != np.float64):
                raise ValueError(f"stage_reference: expected a float64 array of shape "
                                 f"{qp.x.shape}, got {getattr(stage_reference, 'shape', None)}")
            self._stall_buffers = K.BufferTable(K.PLAN_STALL_BUFFERS, qp.x, stage_reference)
            self._stall_addresses = self._stall_buffers.addresses
        self._stall_px, self._stall_py = qp.position_indices
        self._take_stall_settings(solver)
        self.info = StepInfo()
        self._nominal()
        self.backend = make_backend(qp, solver)
        self.info.backend = self.backend.name
        # built now, not at the first failure: a failing step must not allocate a solver
        self.rescue = (None if solver.rescue in (None, solver.backend)
                       else make_backend(qp, dataclasses.replace(solver, backend=solver.rescue,
                                                                 rescue=None)))
        self._cold = True
        self._prepared = False
        self._gradient_pending = False
        self._clear_advanced()
        self._rescued_last = False

    # ------------------------------------------------------------ the stage QP

    @property
    def x_lin(self) -> np.ndarray:
        """Linearisation point's states, shape (N+1, nx) (writable: costs read, the core writes)."""
        return self.qp.x

    @property
    def w_lin(self) -> np.ndarray:
        """Linearisation point's free inputs, shape (Nc, nu)."""
        return self.qp.w

    @property
    def stage_hessian(self) -> np.ndarray:
        """Gauss-Newton Hessians the cost writes, shape (N, nz, nz)."""
        return self.qp.cost_H

    @property
    def stage_gradient(self) -> np.ndarray:
        """Gauss-Newton gradients the cost writes, shape (N, nz)."""
        return self.qp.cost_g

    @property
    def hs_normals(self) -> np.ndarray:
        """Clearance normals the cost writes, shape (N, n_halfspaces, 2)."""
        return self.qp.row_normals

    @property
    def hs_rhs(self) -> np.ndarray:
        """Clearance right-hand sides the cost writes, shape (N, n_halfspaces)."""
        return self.qp.row_rhs

    @property
    def x_solution(self) -> np.ndarray:
        """Predicted states of the last step, shape (N+1, nx), read-only.

        The next step overwrites it. Headings are on the branch nearest zero: add
        ``heading_offset`` for the caller's.
        """
        return self._x_view

    @property
    def w_solution(self) -> np.ndarray:
        """Free inputs of the last step, shape (Nc, nu), read-only; the next step overwrites it."""
        return self._w_view

    @property
    def solver_settings(self) -> SolverSettings:
        """The solver settings.

        Set anew, the iteration counts, ``warm_start``, ``advanced_step`` and
        ``max_consecutive_failures`` act from the next phase on; the backends, the rescue,
        the tolerances and the weights are the construction's.
        """
        return self._solver_settings

    @solver_settings.setter
    def solver_settings(self, settings: SolverSettings) -> None:
        self._solver_settings = settings
        # one QP a sample, the real-time iteration's common case: the feedback's short path
        self._single_qp = settings.sqp_iterations == 1 and settings.extra_iterations == 0
        self._take_stall_settings(settings)
        self._warm_start = settings.warm_start
        self._advanced_step = settings.advanced_step

    def _take_stall_settings(self, settings: SolverSettings) -> None:
        """The stall check's budget and share; none without a stage reference to judge by."""
        judged = getattr(self, "_stall_buffers", None) is not None
        self._stall_iterations = settings.stall_iterations if judged else 0
        self._stall_share = settings.stall_share
        # what the fused feedback checks: the share, 0 for no check
        self._stall_check = settings.stall_share if self._stall_iterations > 0 else 0.0

    def _nominal(self) -> None:
        """The stage QP at rest at the origin, with no cost: what a backend is set up on."""
        qp = self.qp
        qp.z[:] = 0.0
        qp.u_prev[:] = 0.0
        qp.cost_H[:] = 0.0
        qp.cost_g[:] = 0.0
        qp.stage_cost = 0.0
        qp.row_normals[:] = 0.0
        qp.row_rhs[:] = -K.INF
        qp.linearise_dynamics()

    def qp_matrices(
        self, cost: Cost, x0: np.ndarray, u_prev: np.ndarray
    ) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray, float]:
        """The sparse QP the next solve would see at the current linearisation point.

        For inspection and tests: linearises the cost and the model at
        ``x_lin``/``w_lin`` as they are now (no shift) and returns copies of the sparse
        form (whatever the backend). It overwrites the initial state and the
        linearisation's terms (the next preparation writes them anew), not the last
        input the layer's command is rate-limited from.

        Parameters
        ----------
        cost : Cost
            The layer's cost.
        x0 : ndarray, shape (nx,)
            The state the initial-state rows pin.
        u_prev : ndarray, shape (nu,)
            The last applied input (increments and rate rows start from it).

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
        from .backends.sparse_form import SparseForm

        qp = self.qp
        # the core's last input is its layer's (the rate band of the command): kept
        kept = qp.u_prev.copy()
        qp.x0[:] = x0
        qp.u_prev[:] = u_prev
        self._linearise_terms(cost)
        form = getattr(self.backend, "form", None) or SparseForm(qp)
        constant = form.fill()
        form.pin_initial_state()
        P, q, A, lower, upper = form.matrices()
        qp.u_prev[:] = kept
        return P, q, A, lower, upper, constant

    # ------------------------------------------------------------------ phases

    def reset(self) -> None:
        """Forget the previous solution; the next step starts cold, as after construction."""
        self._cold = True
        self._prepared = False
        self._gradient_pending = False
        self._clear_advanced()
        self._rescued_last = False
        self.heading_offset = 0.0
        self._nominal()
        self.backend.reset(cold=True)
        self.qp.lm_weight[:] = self._lm_base
        self._last_first_input[:] = 0.0
        self._last_change[:] = 0.0
        self.info.fallback_count = 0
        self.info.rescue_count = 0
        self.info.consecutive_failures = 0
        self.info.steps = 0
        self.info.status = SolverStatus.NOT_RUN

    def prepare(self, cost: Cost, u_prev: np.ndarray, refresh_follows: bool = False) -> None:
        """The preparation phase: everything that needs no measurement.

        Parameters
        ----------
        cost : Cost
            The layer's cost (its data for this step already set).
        u_prev : ndarray, shape (nu,)
            Input applied in the previous sample (increments and rate rows start from it).
        refresh_follows : bool, optional
            :meth:`refresh_gradient` will be called before :meth:`feedback` (new cost
            data on the way): the backend then leaves the QP's linear term to it, which
            would otherwise be computed twice. :meth:`feedback` refuses to run until it
            has been called.
        """
        t_start = time.perf_counter_ns()
        qp = self.qp
        if u_prev is not qp.u_prev:  # the layers hand the core its own array
            qp.u_prev[:] = u_prev
        if self._advanced_qps and not self._prepared:
            self._clear_advanced()  # only after an advanced step: the default path calls nothing
        if not self._cold and not self._prepared:
            # shift, keep the prediction on the heading branch nearest zero (the backends'
            # tolerances are absolute, so the numbers must not grow with every turn) and
            # linearise the model, in one kernel call
            turns = K.shift_and_linearise_bound(
                self._shift_buffers.addresses, qp.slack_offset, qp.n_stages, qp.n_rows,
                self.dt, self._heading,
            )
            self.heading_offset += turns * _TWO_PI
            if self._disturbed:
                K.add_disturbance(self.disturbance, qp.dyn_c, qp.x, self._x_lin_saved, True)
            self.backend.shift_duals()
            qp.stage_cost = cost.linearise(self)
            self.backend.prepare(gradient=not refresh_follows)
            self._gradient_pending = refresh_follows
            if self._advanced_step and not refresh_follows:
                self._advance(cost)
        elif not self._cold:
            # a second prepare before the feedback re-linearises (new data) without a second
            # shift, the linear term included
            if self._advanced_qps:
                self._advance_anew(cost)
            else:
                self._linearise(cost)
                if self._advanced_step:
                    self._advance(cost)
            self._gradient_pending = False
        self._prepared = True
        self.info.preparation_time = (time.perf_counter_ns() - t_start) * 1e-9
        self.info.feedback_time = 0.0

    def _clear_advanced(self) -> None:
        """No preparation QP yet this sample (what the feedback's step info starts from)."""
        self.info.advanced_status = SolverStatus.NOT_RUN
        self._advanced_qps = 0
        self._advanced_iterations = 0
        self._advanced_qp_time = 0.0
        self._advanced_rescued = False

    def _advance(self, cost: Cost) -> None:
        """The advanced step: solve the prepared QP at the predicted state and linearise there.

        The predicted state is the shifted solution's first, where the previous sample's
        solution puts the system now (the re-planner's preparation already assumes it:
        it sets the reference there). The feedback's one QP then starts from a
        linearisation point a Gauss-Newton step closer to this sample's solution. The QP
        is checked and rescued as the feedback's are; one that still fails leaves the
        shifted solution, its linearisation and the backend's duals as they were (no
        fallback: the feedback has its own QP to solve). The step information stays the
        last step's until the feedback, which adds this QP's count, iterations, time and
        rescue to its own.
        """
        qp, info = self.qp, self.info
        self._z_shifted[:] = qp.z
        self.backend.save_duals()
        kept = (info.status, info.iterations, info.qp_time, info.rescued, info.objective)
        qp.x0[:] = qp.x[0]
        status = self.backend.feedback(self._warm_start)
        info.iterations, info.qp_time = self.backend.iterations, self.backend.solve_time
        info.rescued = False
        if status is _SOLVED and not self._accept(False):
            status = _SOLVED_INACCURATE
        if status is not _SOLVED and self.rescue is not None:
            status, _, _ = self._rescue(status, False, 0, 0)
        self._advanced_qps += 1
        self._advanced_iterations += info.iterations
        self._advanced_qp_time += info.qp_time
        self._advanced_rescued = self._advanced_rescued or info.rescued
        info.status, info.iterations, info.qp_time, info.rescued, info.objective = kept
        info.advanced_status = status
        if status is _SOLVED:
            self._linearise(cost)
        else:
            qp.z[:] = self._z_shifted
            self.backend.reset(cold=False)  # the failed solve's adapted rho goes, its duals too
            self.backend.restore_duals()

    def _advance_anew(self, cost: Cost) -> None:
        """New data after an advanced step: back to the shifted solution, linearise, advance.

        The QPs of the first advance still count (they were solved); DAQP gives the
        numbers of one preparation with the new data to the bit, OSQP to its tolerance
        (its adapted rho is the first advance's).
        """
        self.qp.z[:] = self._z_shifted
        self.backend.restore_duals()
        self._linearise(cost)
        self._advance(cost)

    def refresh_gradient(self, cost: Cost) -> None:
        """Take in cost data that arrived after :meth:`prepare` and change only its gradient.

        For a cost whose Hessian and clearance rows do not depend on the new data (the
        tracker's: its reference enters the residuals linearly, see
        :class:`~rti_mpc.tracker.TrackingCost`, and it has no clearance rows), so the
        backend keeps its factorisation and only its linear term is rewritten: the QP is
        the one a preparation with these data would have made, to the last bit. Call it
        between :meth:`prepare` and :meth:`feedback`; it does nothing before the first
        step (or after a cold restart), whose feedback linearises with the data it
        finds. Its time counts in ``info.preparation_time``. With
        ``SolverSettings.advanced_step`` the advanced step follows here (after
        ``prepare(refresh_follows=True)``), or, where ``prepare`` made one with the old
        data, is made anew from the shifted solution: then the whole QP is prepared
        again (see :meth:`_advance_anew`).

        Parameters
        ----------
        cost : Cost
            The layer's cost, its new data set. If it has a method
            ``linearise_gradient(core) -> float``, that is called instead of
            ``linearise``: it fills the stage gradients alone, the Hessians kept as the
            last ``linearise`` wrote them, and returns the cost (the tracker's, whose
            Hessians are its weights).
        """
        if self._cold or not self._prepared:
            return
        t_start = time.perf_counter_ns()
        if self._advanced_qps:
            # the preparation's advanced step used the old data: made anew with the new
            self._advance_anew(cost)
        else:
            # a cost may write the gradients alone (the Hessians are the last linearise's)
            linearise_gradient = getattr(cost, "linearise_gradient", None)
            self.qp.stage_cost = (cost.linearise(self) if linearise_gradient is None
                                  else linearise_gradient(self))
            self.backend.refresh_gradient()
            if self._advanced_step:
                self._advance(cost)
        self._gradient_pending = False
        self.info.preparation_time += (time.perf_counter_ns() - t_start) * 1e-9

    def feedback(self, x0: np.ndarray, cost: Cost) -> StepInfo:
        """The feedback phase: pin the measured state, solve, fall back if the solve fails.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            Measured state (heading on any branch).
        cost : Cost
            The layer's cost (used again only for extra SQP iterations, a stalled plan's
            second QP or a cold start).

        Returns
        -------
        StepInfo
            This core's step information (the same object every call).

        Raises
        ------
        RuntimeError
            If :meth:`prepare` was not called since the last feedback.
        """
        t_start = time.perf_counter_ns()
        if not self._prepared:
            raise RuntimeError("RtiCore.feedback: call prepare() first (once per sample)")
        if self._gradient_pending:
            raise RuntimeError("RtiCore.feedback: prepare(refresh_follows=True) needs "
                               "refresh_gradient() before the feedback")
        self._prepared = False
        qp = self.qp
        cold = self._cold
        self.heading_offset = K.pin_measurement(x0, qp.x0, qp.x[0], self._heading,
                                                self.heading_offset, cold)
        info = self.info
        if self._single_qp and not cold:
            # the loop below for one QP (the default sample): its bookkeeping for any count
            # of iterations costs more Python than the QP's own kernels; the same steps
            # (tests/test_reliability.py runs both side by side)
            status = self.backend.feedback(self._warm_start)
            stalled = status is _SOLVED and self._stall_iterations > 0 and self._stalls()
            accepted = status is _SOLVED and self._accept(self._adaptive and not stalled)
            return self._conclude(t_start, status, accepted, cost=cost, stalled=stalled)
        if cold:
            qp.z[:] = 0.0
            qp.x[:] = qp.x0
            # start from the last applied input, not from rest: after a cold restart a
            # guess of zero would pull the first command toward a jump to zero
            qp.w[:] = qp.u_prev
            self.backend.forget_duals()
            self._cold = False
            iterations = self.solver_settings.first_step_iterations
            linearised = False
        else:
            iterations = self.solver_settings.sqp_iterations
            linearised = True
        info.iterations = self._advanced_iterations
        info.qp_count = self._advanced_qps
        info.qp_time = self._advanced_qp_time
        info.fallback = False
        info.rescued = self._advanced_rescued
        extra = 0 if cold else self.solver_settings.extra_iterations
        stall = 0 if cold else self._stall_iterations
        return self._iterate(t_start, cost, 0, iterations, iterations, extra, stall, linearised,
                             math.nan, 4, 5)

    def _iterate(self, t_start: int, cost: Cost, it: int, iterations: int, planned: int,
                 extra: int, stall: int, linearised: bool, kept_objective: float,
                 fall_back_level: int, rescue_level: int) -> StepInfo:
        """The SQP loop from its QP ``it`` until ``iterations`` are solved; the feedback's end.

        ``planned``: the QPs the sample must solve (the ones after it are optional: a
        failure there keeps the solution before it, whose objective is
        ``kept_objective``); ``extra`` and ``stall``: the QPs it may still add where a
        solution strays from the model or its plan stalls; ``linearised``: QP ``it``'s
        linearisation is made. ``fall_back_level``, ``rescue_level``: the stack levels
        of a fallback's and a rescue's warnings from here.
        """
        qp = self.qp
        info = self.info
        warm = self._warm_start
        relinearising = 0.0
        unadapted = False  # the step's final inputs were not accepted through _accept
        while it < iterations:
            if not linearised:
                t_prep = time.perf_counter_ns()
                self._linearise(cost)
                t_lin = (time.perf_counter_ns() - t_prep) * 1e-9
                info.preparation_time += t_lin
                relinearising += t_lin
            linearised = False
            status = self.backend.feedback(warm)
            info.qp_time += self.backend.solve_time
            info.qp_count += 1
            info.iterations += self.backend.iterations
            last = it == iterations - 1
            strays = stalls = False
            if status is _SOLVED:
                accepted, strays, stalls = self._take(last, extra, stall)
                if not accepted:
                    status = _SOLVED_INACCURATE
            info.status = status
            if status is not _SOLVED and self.rescue is not None:
                status, strays, stalls = self._rescue(status, last, extra, stall, rescue_level)
            if status is not _SOLVED:
                if it >= planned:
                    # an extra QP is optional: the sample keeps the solution it had, whose
                    # acceptance left the damping's adaptation to the extra QP
                    qp.z[:] = self._z_lin
                    info.status = _SOLVED
                    info.objective = kept_objective
                    self.backend.reset(cold=False)
                    unadapted = True
                    break
                self._fall_back(fall_back_level)
                unadapted = True
                break
            info.consecutive_failures = 0
            if strays or stalls:
                if strays:
                    extra -= 1
                else:
                    stall -= 1
                iterations += 1
                kept_objective = info.objective
            it += 1
        self._rescued_last = info.rescued
        if self._adaptive and unadapted:
            self._adapt_damping()
        info.steps += 1
        info.feedback_time = (time.perf_counter_ns() - t_start) * 1e-9
        # the re-linearisations inside the feedback count once, in its latency
        info.total_time = info.preparation_time - relinearising + info.feedback_time
        return info

    def _feedback_made(self, t_start: int, offset: float, kernel_status: int, iterations: int,
                       solve_time: float, objective: float, stacklevel: int, cost: Cost,
                       stalled: bool) -> StepInfo:
        """The feedback's end, its pinning, solve and acceptance made by the caller's compiled code.

        For the controller's fused feedback (``rti_mpc/fused_feedback.py``), which makes
        the calls of :meth:`feedback`'s one-QP path itself (the backend's feedback
        kernel, see ``kernel_call``); only where that path applies (warm, prepared, one
        QP a sample, no advanced step: ``FusedFeedback.ready``).

        Parameters
        ----------
        t_start : int
            ``time.perf_counter_ns()`` at the feedback's start.
        offset : float
            The heading offset the pinning returned [rad].
        kernel_status, iterations : int
            The backend kernel's status code and iterations.
        solve_time : float
            The kernel's time [s].
        objective : float
            The acceptance's result (NaN: refused); ignored if the kernel did not solve.
        stacklevel : int
            Where a rescue's or a fallback's warning points (``warnings.warn``'s, from
            the function that warns, one frame below :meth:`_conclude`).
        cost : Cost
            The layer's cost (for a stalled plan's extra QP).
        stalled : bool
            Whether the kernel found the solved plan stalled (and so accepted it
            without adapting the damping): the sample solves one more QP.
        """
        self._prepared = False
        self.heading_offset = offset
        status, by_kernel = self.backend.conclude_kernel(kernel_status, iterations, solve_time,
                                                         self._warm_start)
        if status is not _SOLVED:
            accepted = stalled = False
        elif by_kernel:
            accepted = self._accepted(objective)
        else:  # solved by the backend's fallback solver: accepted here, as by feedback
            stalled = self._stall_iterations > 0 and self._stalls()
            accepted = self._accept(self._adaptive and not stalled)
        return self._conclude(t_start, status, accepted, cost, stalled, stacklevel)

    def _gradient_refreshed(self, stage_cost: float, seconds: float) -> None:
        """:meth:`refresh_gradient`'s end, its kernels called by the fused feedback."""
        self.qp.stage_cost = stage_cost
        self._gradient_pending = False
        self.info.preparation_time += seconds

    def _conclude(self, t_start: int, status: SolverStatus, accepted: bool, cost: Cost,
                  stalled: bool, stacklevel: int | None = None) -> StepInfo:
        """The one-QP feedback's end: the step information, a rescue or the fallback.

        ``stalled``: the accepted plan stalls, so the SQP loop solves one more QP (see
        ``SolverSettings.stall_iterations``). ``stacklevel``: where the warnings point
        (None: where the SQP loop's do).
        """
        backend = self.backend
        info = self.info
        info.fallback = False
        info.rescued = self._advanced_rescued
        info.qp_time = self._advanced_qp_time + backend.solve_time
        info.qp_count = self._advanced_qps + 1
        info.iterations = self._advanced_iterations + backend.iterations
        if status is _SOLVED and not accepted:
            status = _SOLVED_INACCURATE
            stalled = False
        info.status = status
        if status is not _SOLVED and self.rescue is not None:
            # the warning points where the SQP loop's does (one frame more here)
            status, _, stalled = self._rescue(status, True, 0, self._stall_iterations,
                                              stacklevel=stacklevel or 5)
        if status is _SOLVED:
            info.consecutive_failures = 0
            if stalled:
                # the loop's second QP, as if it had solved the first (one frame deeper)
                return self._iterate(t_start, cost, 1, 2, 1, 0, self._stall_iterations - 1,
                                     False, info.objective, (stacklevel or 4) + 1,
                                     (stacklevel or 5) + 1)
        else:
            self._fall_back(stacklevel=stacklevel or 4)
            if self._adaptive:
                self._adapt_damping()
        self._rescued_last = info.rescued
        info.steps += 1
        info.feedback_time = (time.perf_counter_ns() - t_start) * 1e-9
        info.total_time = info.preparation_time + info.feedback_time
        return info

    def _adapt_damping(self) -> None:
        """Adapt the damping to the inputs the sample keeps, which no acceptance adapted to."""
        qp = self.qp
        K.adapt_damping(qp.w[0], self._last_first_input, self._last_change,
                        self._chatter_threshold, self._damping, self._lm_base, qp.lm_weight)

    def step(self, x0: np.ndarray, u_prev: np.ndarray, cost: Cost) -> StepInfo:
        """Both phases: :meth:`prepare` then :meth:`feedback`.

        Parameters
        ----------
        x0 : ndarray, shape (nx,)
            Measured state (heading on any branch).
        u_prev : ndarray, shape (nu,)
            Input applied in the previous sample.
        cost : Cost
            The layer's cost.

        Returns
        -------
        StepInfo
            This core's step information (the same object every call).
        """
        self.prepare(cost, u_prev)
        return self.feedback(x0, cost)

    def _linearise(self, cost: Cost) -> None:
        self._linearise_terms(cost)
        self._z_lin[:] = self.qp.z
        self.backend.prepare()

    def _linearise_terms(self, cost: Cost) -> None:
        """The cost's and the model's linearisation at the current iterate (no shift)."""
        qp = self.qp
        qp.stage_cost = cost.linearise(self)
        qp.linearise_dynamics()
        if self._disturbed:
            K.add_disturbance(self.disturbance, qp.dyn_c, qp.x, self._x_lin_saved, False)

    def _strays(self) -> bool:
        """Whether the solution's positions stray from the model beyond ``linearisation_tolerance``."""
        qp = self.qp
        px, py = qp.position_indices
        defect = K.position_defect(self._functions, qp.x, qp.w, self.dt, px, py,
                                   self._model_offset, self._x_next)
        return defect > self._defect_limit

    def _stalls(self) -> bool:
        """Whether the solution's plan stalls (``SolverSettings.stall_share``).

        Only called with a stall budget, which a core without a stage reference never has.
        """
        return K.plan_stalls_bound(self._stall_addresses, self._stall_px, self._stall_py,
                                   self._stage_way, self._stall_share)

    def _take(self, last: bool, extra: int, stall: int) -> tuple[bool, bool, bool]:
        """Accept a solved iterate (:meth:`_accept`); whether it was, and whether one more QP follows.

        One more QP follows the sample's last planned one where ``extra`` allows and the
        solution strays from the model, or else where ``stall`` allows and its plan
        stalls; the damping adapts only to the final solution. Returns (accepted,
        strays, stalls).
        """
        strays = last and extra > 0 and self._strays()
        stalls = last and not strays and stall > 0 and self._stalls()
        if not self._accept(self._adaptive and last and not (strays or stalls)):
            return False, False, False
        return True, strays, stalls

    def _accept(self, adapt: bool) -> bool:
        """Take the solved iterate in ``qp.z`` if its inputs keep their bounds (see ``bound_tolerance``).

        A refused iterate is replaced by the linearisation point (the shifted previous
        solution, or this sample's accepted one before an extra QP), which a rescue or
        the fallback then starts from.
        """
        qp = self.qp
        return self._accepted(K.accept_solution_bound(
            self._accept_buffers.addresses, qp.stage_cost, qp.slack_quadratic, qp.slack_linear,
            adapt))

    def _accepted(self, objective: float) -> bool:
        """The acceptance's outcome: its objective kept, or (NaN, refused) the iterate replaced."""
        if math.isnan(objective):
            self.qp.z[:] = self._z_lin
            return False
        self.info.objective = objective
        return True

    def _rescue(self, failed: SolverStatus, last: bool, extra: int, stall: int,
                stacklevel: int = 4) -> tuple[SolverStatus, bool, bool]:
        """Solve the same stage QP on the rescue backend and accept it as :meth:`_take` does.

        Returns the status (``SOLVED`` once accepted, else ``failed``) and whether one more
        QP follows (:meth:`_take`'s two reasons). Only an accepted rescue counts and warns
        as one.
        """
        info = self.info
        rescue = self.rescue
        rescue.prepare()
        status = rescue.feedback(True)
        info.qp_time += rescue.solve_time
        info.iterations += rescue.iterations
        if status is not _SOLVED:
            return failed, False, False
        accepted, strays, stalls = self._take(last, extra, stall)
        if not accepted:
            return failed, False, False
        info.rescued = True
        info.rescue_count += 1
        if not self._rescued_last:  # once per streak of rescued steps
            warnings.warn(
                f"QP {failed.name} ({self.backend.name}): solved by the rescue backend "
                f"{rescue.name} (see StepInfo.rescued)", RtiMpcWarning, stacklevel=stacklevel,
            )
        self._rescued_last = True
        # the primary's duals and adapted rho belong to the failed solve
        self.backend.reset(cold=False)
        info.status = _SOLVED
        return _SOLVED, strays, stalls

    def _fall_back(self, stacklevel: int = 3) -> None:
        """Keep the linearisation point's inputs, clipped to the bounds, rolled out from x0.

        They are the shifted previous solution's (after an advanced step, its solution's).
        """
        info = self.info
        qp = self.qp
        info.fallback = True
        info.fallback_count += 1
        info.consecutive_failures += 1
        if info.consecutive_failures == 1:
            # once per streak: a control loop must not drown in warnings, nor miss one
            warnings.warn(
                f"QP {info.status.name} ({self.backend.name}): fell back to the shifted "
                "previous solution (see StepInfo.fallback)", RtiMpcWarning, stacklevel=stacklevel,
            )
        K.clip_inputs(qp.w, qp.u_lower, qp.u_upper, qp.u_prev, qp.rate_step)
        K.rollout(self._functions, qp.x0, qp.w, self.dt, self._model_offset, qp.x)
        info.objective = math.nan
        if info.consecutive_failures % self.solver_settings.max_consecutive_failures == 0:
            self._cold = True
            self.backend.reset(cold=True)
        else:
            self.backend.reset(cold=False)
