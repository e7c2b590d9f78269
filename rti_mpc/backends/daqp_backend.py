"""The DAQP backend: the stage QP condensed onto its free inputs and slacks, solved exactly.

The states are eliminated (:mod:`rti_mpc._kernels.condense`), leaving a dense QP
in Nc nu + N nh variables that DAQP's dual active-set method solves to machine
precision in a few iterations. DAQP's tolerances are absolute, though, so inputs
far from unit size make it cycle: the supply vessel's tracker (forces of 1e5-1e7 N,
weights 1e-11-1e-15, condensed Hessian entries of 1e-13-1e-9) reached the cap of 1000
iterations at 7 to 96 of the 400 samples of supply-circle (measured at a 0.2 m/s
current), and each capped QP is a fallback. ``SolverSettings.unit_scaling`` hands it
the inputs in their bounds instead: a median of 1 iteration, none capped.
"""

from __future__ import annotations

import time
from typing import NamedTuple

import daqp
import numpy as np

from .._kernels import box_qp, soft_qp
from .._kernels.buffers import BufferTable
from .._kernels.condense import (
    CONDENSE_BUFFERS,
    CONDENSED_MEASUREMENT_BUFFERS,
    EXPAND_FINITE_BUFFERS,
    condensed_measurement_bound,
    condensing_kernels,
    expand_finite_bound,
    scale_condensed,
    scale_measurement,
)
from .._kernels.geometry import INF
from ..settings import SolverSettings
from ..stage_qp import StageQp
from .base import SolverStatus

__all__ = ["DaqpBackend", "KernelCall"]

_SOFT = 8  # DAQP's sense flag of a soft constraint
_UNIT_RANGE = (1e-2, 1e2)  # input bound magnitudes DAQP solves with as they are
# a QP with only bounds and at most this many variables is solved by the box kernel. It
# factorises anew at each iteration (n^3 / 6), and a cold start takes about n iterations:
# measured (a banded QP, nearly every bound active at its solution) cold, 27 us against
# DAQP's 28 at 20 variables, 165-205 against 74-101 at 40; warm (one iteration), 3 us at 20
# and 6-8 us at 60, where DAQP's interface alone costs more
BOX_KERNEL_LIMIT = 30

# an enum member's lookup costs 0.1 us, each time: the hot path's, looked up once
_SOLVED, _UNSOLVED = SolverStatus.SOLVED, SolverStatus.UNSOLVED
_KERNEL_SOLVED = box_qp.SOLVED

# DAQP exit flags (its documentation's "exitflag" table) onto ours
_STATUS = {
    1: SolverStatus.SOLVED, 2: SolverStatus.SOLVED,  # 2: optimal with soft constraints
    -1: SolverStatus.PRIMAL_INFEASIBLE, -3: SolverStatus.DUAL_INFEASIBLE,
    -4: SolverStatus.MAX_ITER_REACHED, -5: SolverStatus.NON_CONVEX,
    -7: SolverStatus.TIME_LIMIT_REACHED,
}
_BOX_STATUS = {
    box_qp.SOLVED: SolverStatus.SOLVED, box_qp.INFEASIBLE: SolverStatus.PRIMAL_INFEASIBLE,
    box_qp.MAX_ITER: SolverStatus.MAX_ITER_REACHED, box_qp.NOT_CONVEX: SolverStatus.NON_CONVEX,
    box_qp.NON_FINITE: SolverStatus.NON_FINITE_SOLUTION,
}  # the soft kernel's own two failures (DEGENERATE, UNSUPPORTED) map to UNSOLVED


class KernelCall(NamedTuple):
    """The arguments of a dense backend's feedback kernel (see ``DaqpBackend.kernel_call``)."""

    table: BufferTable
    """The kernel's buffers (``box_qp.BOX_FEEDBACK_BUFFERS`` or ``soft_qp.SOFT_FEEDBACK_BUFFERS``)."""
    soft: bool
    """The soft kernel (else the box kernel)."""
    first_position_row: int
    first_soft: int
    slack_quadratic: float
    slack_linear: float
    budget: int
    """The kernel's iteration budget."""
    condense_table: BufferTable
    """The buffers of ``condense.condensed_gradient`` (the refresh of the linear term, with
    ``slack_linear``)."""


class DaqpBackend:
    """Condensed dense QP solved by DAQP; the clearance rows are DAQP soft constraints.

    A soft row's violation ``s`` costs ``slack_quadratic s^2 + slack_linear s``, which
    DAQP prices itself (its per-row reciprocal quadratic and linear weights), so the
    slacks need no variables: the QP keeps only the Nc nu free inputs, and its
    solution is the stage QP's (each slack at the optimum equals its row's
    violation). With ``slack_quadratic = 0`` the slacks are explicit variables.

    A QP with only simple bounds (a layer without rate limits and clearance rows, as
    every built-in tracker) of at most ``BOX_KERNEL_LIMIT`` variables, and no
    ``time_limit``, is not handed to DAQP: :func:`rti_mpc._kernels.box_qp.box_feedback`
    solves it exactly (a primal active-set method on the same condensed QP, warm-started
    from the same shifted solution) in the feedback's one kernel call, which costs less
    than DAQP's Python interface alone. Should it stop without a solution (its budget of
    ``min(max_iter, 5 n + 10)`` iterations spent, a Hessian that is not positive
    definite, bounds that admit nothing, numbers that are not finite), DAQP solves the
    same QP in the same call.

    Likewise a QP of simple bounds and soft rows only (a layer with clearance rows but
    no rate limits, as every built-in re-planner; implicit slacks, at most
    ``BOX_KERNEL_LIMIT`` variables, no ``time_limit``):
    :func:`rti_mpc._kernels.soft_qp.soft_feedback` solves it exactly (a primal
    active-set method over the rows' kinks, the slacks eliminated) in the feedback's one
    call, and the preparation hands DAQP nothing. Should it stop without a solution
    (its budget of ``min(max_iter, 5 (n + m) + 10)`` iterations for m rows spent, the
    kinks it holds dependent to rounding, a soft row bounded above, or a failure as
    the box kernel's), DAQP is handed the prepared matrices and solves the same QP in
    the same call.

    Parameters
    ----------
    qp : StageQp
        The stage QP.
    settings : SolverSettings
        ``max_iter`` becomes DAQP's iteration limit and ``time_limit`` its time limit;
        DAQP's own tolerances are used (it is exact up to them: 1e-6 primal feasibility).
        The box kernel stops after ``min(max_iter, 5 n + 10)`` active-set iterations (the
        soft kernel after ``min(max_iter, 5 (n + m) + 10)``), and DAQP may then take up
        to ``max_iter`` more; neither kernel can keep a time limit, so a ``time_limit``
        leaves every QP to DAQP.
        With ``unit_scaling`` DAQP solves for each free input divided by its larger bound
        magnitude (``StageQp.input_scales``) if any of those lies outside [0.01, 100]
        (forces in newtons; not the kinematic model's speeds and rates, whose QP is then
        unchanged); the slacks and every general row keep their units, and the solution
        is scaled back before anything else sees it.
    """

    name = "daqp"

    def __init__(self, qp: StageQp, settings: SolverSettings) -> None:
        self.qp = qp
        self.settings = settings
        N, Nc, nh, nx, nu, nz = qp.n_stages, qp.n_free, qp.n_rows, qp.nx, qp.nu, qp.nz
        self.n_w = Nc * nu
        self.explicit_slacks = qp.slack_quadratic <= 0.0 and nh > 0
        self.n_var = self.n_w + (N * nh if self.explicit_slacks else 0)
        self.n_rate_rows = self.n_w if qp.has_rates else 0
        n_general = self.n_rate_rows + N * nh
        self.first_position_row = self.n_var + self.n_rate_rows
        # the states' sensitivities are read only by soft rows (the re-planner's)
        stages = N + 1 if nh else 0
        self._M = np.zeros((stages, nx, nx))
        self._G = np.zeros((stages, nx, self.n_w))
        self._e = np.zeros((N + 1, nx))
        self._W = np.zeros((2, nx, nx))
        self._Y = np.zeros((2, nx, self.n_w))
        self._WB = np.zeros((nx, nu))
        self._D = np.zeros((Nc, nu, nu))
        self._lam = np.zeros((2, nx))
        self._lin = np.zeros(nz)
        self.H = np.zeros((self.n_var, self.n_var))
        self.f0 = np.zeros(self.n_var)
        self.F = np.zeros((self.n_var, nx))
        self.f = np.zeros(self.n_var)
        self.A = np.zeros((n_general, self.n_var))
        self.lower0 = np.full(self.n_var + n_general, -INF)
        self.upper0 = np.full(self.n_var + n_general, INF)
        self.lower = self.lower0.copy()
        self.Bx = np.zeros((N * nh, nx))
        self.sense = np.zeros(self.n_var + n_general, dtype=np.int32)
        # what the condensing kernels read and write, gathered once (the buffers are fixed)
        self._buffers = BufferTable(
            CONDENSE_BUFFERS, qp.x, qp.w, qp.dyn_A, qp.dyn_B, qp.dyn_c, qp.cost_H, qp.cost_g,
            qp.r_delta, qp.lm_weight, qp.u_prev, qp.row_normals, qp.row_rhs, qp.rate_step,
            qp.u_lower, qp.u_upper, self._M, self._G, self._e, self._W, self._Y, self._WB,
            self._D, self._lam, self._lin, self.H, self.f0, self.F, self.A, self.lower0,
            self.upper0, self.Bx,
        )
        px, py = qp.position_indices
        self._scalars = (qp.slack_quadratic, qp.slack_linear, px, py, qp.has_rates)
        self._condense, self._condensed_gradient = condensing_kernels(nx, nu)
        self.box = (n_general == 0 and self.n_var <= BOX_KERNEL_LIMIT
                    and settings.time_limit is None)
        """Whether the QP (only simple bounds) is solved by the box kernel, not by DAQP
        (fixed at construction; tests switch it off to compare with DAQP)."""
        if self.box:
            n = self.n_var
            # the scaled measurement's terms, then the solver's state, v, gradient, step,
            # index and factor
            self._box_work = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.int64),
                              np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, dtype=np.int64),
                              np.zeros((n, n)))
            self._box_scales = np.ones(n)
            # a budget: each iteration frees or holds one bound, so a warm start needs a
            # few and a cold one about n (an ill-conditioned QP may need more: DAQP then
            # takes it over)
            self._box_iterations = min(settings.max_iter, 5 * n + 10)
        self.first_soft = self.sense.shape[0] if self.explicit_slacks else self.first_position_row
        # (soft rows are general rows: never a box QP)
        self.soft = (self.n_rate_rows == 0 and not self.explicit_slacks and N * nh > 0
                     and self.n_var <= BOX_KERNEL_LIMIT and settings.time_limit is None)
        """Whether the QP (simple bounds and soft rows only) is solved by the soft kernel,
        not by DAQP (fixed at construction; tests switch it off to compare with DAQP)."""
        self.sense[self.first_soft:] = _SOFT
        self.iterations = 0
        self.solve_time = 0.0
        scales = qp.input_scales()
        # bounds near unit size (kinematic speeds and rates) gain nothing from scaling,
        # which costs about 2 us a call in each phase
        self._unit = settings.unit_scaling and bool(
            np.any((scales < _UNIT_RANGE[0]) | (scales > _UNIT_RANGE[1])))
        if self._unit:
            self._scales()
            if self.box:
                self._box_scales = self._d
        self._H_solved = self._Hs if self._unit else self.H  # the H and A the solvers are given
        self._A_solved = self._As if self._unit else self.A
        # unscaled, the upper bounds need no measurement: DAQP gets them with H (off the
        # latency); scaled, the feedback hands over their scaled copy with the lower ones
        self._upper_prepared = None if self._unit else self.upper0
        self._measurement_buffers = BufferTable(
            CONDENSED_MEASUREMENT_BUFFERS, self.f0, self.F, self.lower0, self.Bx, qp.x0, self.f,
            self.lower, qp.w, qp.slack, self.A, self.upper0, self.sense,
        )
        self._expand_buffers = BufferTable(
            EXPAND_FINITE_BUFFERS, qp.x0, qp.dyn_A, qp.dyn_B, qp.dyn_c, self.A, self.lower, qp.w,
            qp.slack, qp.x,
        )
        if self.box:
            self._box_buffers = BufferTable(
                box_qp.BOX_FEEDBACK_BUFFERS, self.f0, self.F, self._H_solved, self.lower0,
                self.upper0, self.Bx, self.A, self._box_scales, qp.x0, qp.w, qp.slack, qp.dyn_A,
                qp.dyn_B, qp.dyn_c, qp.x, self.f, self.lower, self.sense, *self._box_work,
            )
        if self.soft:
            self._soft_buffers = self._soft_table()
        self._setup()

    def _soft_table(self) -> BufferTable:
        """The soft kernel's buffers: the QP's, then its scratch (see ``soft_qp``)."""
        qp, n, m = self.qp, self.n_var, self.A.shape[0]
        if self._unit:
            d, e = self._d, self._bound_scale
        else:
            d, e = np.ones(n), np.ones(n + m)
        # the QP as the kernel gets it (f, lower and upper scaled), the bounds' and rows'
        # states, v, the piece's Hessian, gradient, step, free list, kink list, and the
        # factors L, Y, S with the multipliers and a right-hand side
        work = (np.zeros(n), np.zeros(n + m), np.zeros(n + m), np.zeros(n, dtype=np.int64),
                np.zeros(m, dtype=np.int64), np.zeros(n), np.zeros((n, n)), np.zeros(n),
                np.zeros(n), np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64),
                np.zeros((n, n)), np.zeros((n, n)), np.zeros((n, n)), np.zeros(n), np.zeros(n))
        # a budget: each iteration holds or releases one bound or kink; beyond it DAQP
        # takes the QP over
        self._soft_iterations = min(self.settings.max_iter, 5 * (n + m) + 10)
        return BufferTable(
            soft_qp.SOFT_FEEDBACK_BUFFERS, self.f0, self.F, self._H_solved, self.lower0,
            self.upper0, self.Bx, self.A, self._A_solved, d, e, qp.x0, qp.w, qp.slack, qp.dyn_A,
            qp.dyn_B, qp.dyn_c, qp.x, self.f, self.lower, self.sense, *work,
        )

    def _scales(self) -> None:
        """Variable scales d (DAQP solves for ``v / d``) and the scaled copies DAQP is given."""
        d = np.ones(self.n_var)
        d[: self.n_w] = np.tile(self.qp.input_scales(), self.qp.n_free)
        self._d = d
        # bounds on v are divided by d; the general rows' (rates, clearance) keep their units
        self._bound_scale = np.concatenate([d, np.ones(self.A.shape[0])])
        self._Hs = np.zeros_like(self.H)
        self._As = np.zeros_like(self.A)
        self._fs = np.zeros_like(self.f)
        self._ls = np.zeros_like(self.lower)
        self._us = np.zeros_like(self.upper0)
        self._v = np.zeros(self.n_var)

    def _setup(self) -> None:
        qp, settings = self.qp, self.settings
        # a positive definite placeholder: the real H arrives with each prepare
        self.H[:] = np.eye(self.n_var)
        model = daqp.Model()
        model.setup(self.H, self.f, self.A, self.upper0, self.lower, self.sense)
        options = {"iter_limit": settings.max_iter}
        if settings.time_limit is not None:
            options["time_limit"] = settings.time_limit
        model.settings = options
        if not self.explicit_slacks and self.sense.shape[0] > self.first_soft:
            count = self.sense.shape[0]
            rho = np.full(count, 1.0)
            linear = np.zeros(count)
            rho[self.first_soft:] = 1.0 / (2.0 * qp.slack_quadratic)
            linear[self.first_soft:] = qp.slack_linear
            model.soft_weights(rho_l=rho, w_l=linear)
        self._model = model

    def prepare(self, gradient: bool = True) -> None:
        """Condense the stage QP and hand H and A to DAQP (everything but the measurement's terms).

        ``gradient`` false leaves the condensed linear term to :meth:`refresh_gradient`.
        """
        self._condense(self._buffers.addresses, *self._scalars, gradient)
        if self._unit:
            # D H D and A D: the QP in v / d (A's columns are v's)
            scale_condensed(self.H, self.A, self._d, self._Hs, self._As)
        if self.box or self.soft:
            return  # the feedback's kernel factorises H itself
        self._hand_matrices()

    def _hand_matrices(self) -> None:
        """Hand DAQP the prepared H and A (as it solves them) and the unscaled upper bounds."""
        if self._A_solved.shape[0]:
            self._model.update(H=self._H_solved, A=self._A_solved, bupper=self._upper_prepared)
        else:  # DAQP refuses an empty A in an update: only simple bounds here
            self._model.update(H=self._H_solved, bupper=self._upper_prepared)

    def refresh_gradient(self) -> None:
        """Recompute the condensed linear term (the stage gradients changed, the Hessians not)."""
        self._condensed_gradient(self._buffers.addresses, self._scalars[1])

    def feedback(self, warm_start: bool) -> SolverStatus:
        """Add the measurement's terms, solve, and expand the solution into ``qp.z``."""
        if self.box or self.soft:
            status = self._box_feedback(warm_start) if self.box else self._soft_feedback(warm_start)
            return self._after_kernel(status, warm_start)
        return self._daqp_feedback(warm_start)

    def kernel_call(self) -> KernelCall | None:
        """The feedback's kernel call as numbers, for a caller that makes it from compiled code.

        None unless the QP is solved by the box or the soft kernel. The caller (the
        controller's fused feedback) calls ``box_feedback_bound`` or ``soft_feedback_bound``
        with these arguments after pinning ``qp.x0``, then hands the outcome to
        :meth:`conclude_kernel`.
        """
        if not (self.box or self.soft):
            return None
        if self.box:
            table, budget, first_soft = self._box_buffers, self._box_iterations, 0
        else:
            table, budget, first_soft = self._soft_buffers, self._soft_iterations, self.first_soft
        return KernelCall(table, self.soft, self.first_position_row, first_soft,
                          self.qp.slack_quadratic, self.qp.slack_linear, budget, self._buffers)

    def conclude_kernel(self, code: int, iterations: int, solve_time: float,
                        warm_start: bool) -> tuple[SolverStatus, bool]:
        """Take the outcome of the kernel :meth:`kernel_call` describes, made by the caller.

        Returns the status of the feedback (the kernel's, or DAQP's if the kernel did not
        solve: then DAQP solves the QP here, as in :meth:`feedback`) and whether the
        kernel's solution is the one in ``qp.z``.
        """
        self.iterations, self.solve_time = iterations, solve_time
        if code == _KERNEL_SOLVED:
            return _SOLVED, True
        return self._after_kernel(_BOX_STATUS.get(code, _UNSOLVED), warm_start), False

    def _after_kernel(self, status: SolverStatus, warm_start: bool) -> SolverStatus:
        """The kernel's outcome; if it did not solve, DAQP's on the same QP."""
        if status is _SOLVED:
            return status
        # the budget spent, H not positive definite, numbers not finite (or, soft,
        # rows dependent to rounding): the same QP to DAQP, which the preparation
        # left out
        kernel_iterations, kernel_time = self.iterations, self.solve_time
        self._hand_matrices()
        status = self._daqp_feedback(warm_start)
        self.iterations += kernel_iterations
        self.solve_time += kernel_time
        return status

    def _daqp_feedback(self, warm_start: bool) -> SolverStatus:
        """:meth:`feedback` by DAQP."""
        condensed_measurement_bound(self._measurement_buffers.addresses,
                                    self.first_position_row, warm_start, self.first_soft, _SOFT)
        t0 = time.perf_counter_ns()
        model = self._model
        f, lower, upper = self.f, self.lower, None  # unscaled, the preparation's upper bounds
        if self._unit:
            # the active-set guess above is made in the inputs' own units: the same set
            scale_measurement(self.f, self.lower, self.upper0, self._d, self._bound_scale,
                              self._fs, self._ls, self._us)
            f, lower, upper = self._fs, self._ls, self._us
        model.update(f=f, bupper=upper, blower=lower, sense=self.sense)
        x, fval, exitflag, info = model.solve()
        self.solve_time = (time.perf_counter_ns() - t0) * 1e-9
        self.iterations = info["iterations"]
        status = _STATUS.get(exitflag, _UNSOLVED)
        if status is not _SOLVED:
            return status
        if self._unit:
            x = np.multiply(x, self._d, out=self._v)
        if not expand_finite_bound(self._expand_buffers.addresses, x, self.first_position_row):
            return SolverStatus.NON_FINITE_SOLUTION
        return status

    def _box_feedback(self, warm_start: bool) -> SolverStatus:
        """:meth:`feedback` by the box kernel (``box``): one call, DAQP not involved.

        ``solve_time`` is that whole call's (the measurement's terms and the states'
        rollout included).
        """
        t0 = time.perf_counter_ns()
        status, self.iterations = box_qp.box_feedback_bound(
            self._box_buffers.addresses, warm_start, self.first_position_row,
            self._box_iterations,
        )
        self.solve_time = (time.perf_counter_ns() - t0) * 1e-9
        return _BOX_STATUS.get(status, _UNSOLVED)

    def _soft_feedback(self, warm_start: bool) -> SolverStatus:
        """:meth:`feedback` by the soft kernel (``soft``): one call, DAQP not involved.

        ``solve_time`` is that whole call's (the measurement's terms and the states'
        rollout included).
        """
        t0 = time.perf_counter_ns()
        status, self.iterations = soft_qp.soft_feedback_bound(
            self._soft_buffers.addresses, warm_start, self.first_position_row, self.first_soft,
            self.qp.slack_quadratic, self.qp.slack_linear, self._soft_iterations,
        )
        self.solve_time = (time.perf_counter_ns() - t0) * 1e-9
        return _BOX_STATUS.get(status, _UNSOLVED)

    def shift_duals(self) -> None:
        """Nothing to shift: the active set is guessed from the shifted primal iterate."""

    def forget_duals(self) -> None:
        """Nothing to forget: no duals are kept."""

    def save_duals(self) -> None:
        """Nothing to save: no duals are kept."""

    def restore_duals(self) -> None:
        """Nothing to restore: no duals are kept."""

    def reset(self, cold: bool) -> None:
        """``cold`` sets DAQP's workspace up anew; otherwise nothing is kept between solves."""
        if cold:
            self._setup()
