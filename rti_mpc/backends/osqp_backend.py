"""The OSQP backend: the stage QP as one fixed-pattern sparse QP, one OSQP instance per layer.

The default backend. Settings, chosen from measurements (see the README):
``adaptive_rho_interval = 25`` and ``check_termination = 5`` make runs
deterministic (OSQP's default adapts rho on measured time); polishing is off
(it costs a second factorisation per step); the tolerances, iteration cap, rho,
relaxation, equilibration passes (none by default: the unit-scaled QP needs none, and OSQP
redoes them at every matrix update) and time budget come from
:class:`~rti_mpc.SolverSettings`.
"""

from __future__ import annotations

import time

import numpy as np
import osqp

from .._kernels import all_finite, shift_duals
from .._kernels.buffers import BufferTable
from .._kernels.sparse import (
    SCALE_DATA_BUFFERS,
    SCALED_FEEDBACK_BUFFERS,
    UNSCALE_ITERATE_BUFFERS,
    scale_bounds,
    scaled_feedback_bound,
    unscale_iterate_bound,
)
from ..settings import SolverSettings
from ..stage_qp import StageQp
from .base import SolverStatus
from .sparse_form import SparseForm

__all__ = ["OsqpBackend"]

# an enum member's lookup costs 0.1 us, each time: the hot path's, looked up once
_SOLVED, _UNSOLVED = SolverStatus.SOLVED, SolverStatus.UNSOLVED

# OSQP 1.x status values (osqp.SolverStatus) onto ours
_STATUS = {
    1: SolverStatus.SOLVED, 2: SolverStatus.SOLVED_INACCURATE,
    3: SolverStatus.PRIMAL_INFEASIBLE, 4: SolverStatus.PRIMAL_INFEASIBLE_INACCURATE,
    5: SolverStatus.DUAL_INFEASIBLE, 6: SolverStatus.DUAL_INFEASIBLE_INACCURATE,
    7: SolverStatus.MAX_ITER_REACHED, 8: SolverStatus.TIME_LIMIT_REACHED,
    9: SolverStatus.NON_CONVEX, 10: SolverStatus.SIGINT, 11: SolverStatus.UNSOLVED,
}


class OsqpBackend:
    """ADMM on the sparse QP; refactorises in :meth:`prepare`, solves in :meth:`feedback`.

    Parameters
    ----------
    qp : StageQp
        The stage QP, holding a nominal linearisation (the set-up needs real numbers).
    settings : SolverSettings
        Tolerances, iteration cap, rho, relaxation, polishing, time limit.
    """

    name = "osqp"

    def __init__(self, qp: StageQp, settings: SolverSettings) -> None:
        self.qp = qp
        self.settings = settings
        self.form = SparseForm(qp)
        self._unit = settings.unit_scaling
        self.y = np.zeros(self.form.layout.n_con)
        if self._unit:
            self._scales()
        self._y_saved = np.zeros_like(self.y)
        self._zeros_n = np.zeros(qp.n_primal)
        self._zeros_m = np.zeros(self.form.layout.n_con)
        self.iterations = 0
        self.solve_time = 0.0
        self._q_pending = False
        self._setup()

    def _scales(self) -> None:
        """Variable scales d and row scales e: OSQP solves for ``z~ = z / d`` with rows ``/ e``.

        A position (and a clearance slack) is measured in the layer's length scale, an
        input in its bound, a heading in radians; each row in the unit of the quantity it
        constrains. The same problem in other units is then the same numbers to OSQP.
        (Solving for the step from the linearisation point instead was tried: OSQP's
        relative tolerances then scale with the step, not with the data, which took 2-4
        times the iterations on the stress scenes at eps 1e-4 and did not converge at
        the converged loops' 1e-7.)
        """
        qp, lay = self.qp, self.form.layout
        nx, N, Nc, nh = qp.nx, qp.n_stages, qp.n_free, qp.n_rows
        state = np.ones(nx)
        state[list(qp.position_indices)] = qp.length_scale
        inputs = qp.input_scales()
        slack = qp.length_scale
        d = np.concatenate([np.tile(state, N + 1), np.tile(inputs, Nc), np.full(N * nh, slack)])
        rows = [np.tile(state, N + 1), np.tile(inputs, Nc)]  # x0 + dynamics rows, input box
        if qp.has_rates:
            rows.append(np.tile(inputs, Nc))
        rows += [np.full(N * nh, slack), np.full(N * nh, slack)]  # clearance, slack >= 0
        e = np.concatenate(rows)
        assert d.shape == (lay.n_var,) and e.shape == (lay.n_con,)
        P, A = lay.P.tocoo(), lay.A.tocoo()
        self._d, self._e = d, e
        # per stored entry, in CSC order (tocoo keeps it): D P D and E^-1 A D
        self._p_factor = d[P.row] * d[P.col]
        self._a_factor = d[A.col] / e[A.row]
        self._ps = np.zeros_like(self.form.p_data)
        self._as = np.zeros_like(self.form.a_data)
        self._qs = np.zeros(lay.n_var)
        self._ls = np.zeros(lay.n_con)
        self._us = np.zeros(lay.n_con)
        self._zs = np.zeros(lay.n_var)
        self._ys = np.zeros(lay.n_con)
        form = self.form
        # what each phase's scaling kernel reads and writes, gathered once (fixed buffers)
        self._scale_data_buffers = BufferTable(
            SCALE_DATA_BUFFERS, form.p_data, self._p_factor, form.a_data, self._a_factor,
            form.q, d, self._ps, self._as, self._qs,
        )
        self._feedback_buffers = BufferTable(
            SCALED_FEEDBACK_BUFFERS, qp.x0, form.lower, form.upper, e, self._ls, self._us,
            form.q, d, self._qs, qp.z, self.y, self._zs, self._ys,
        )
        self._unscale_buffers = BufferTable(UNSCALE_ITERATE_BUFFERS, d, e, qp.z, self.y)

    def _fill(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Write the sparse form; return P.data, A.data and q as OSQP gets them.

        Unit-scaled, the scaled copies are written in the same kernel call and returned;
        otherwise the sparse form's own arrays.
        """
        form = self.form
        if not self._unit:
            form.fill()
            return form.p_data, form.a_data, form.q
        form.fill(self._scale_data_buffers)
        return self._ps, self._as, self._qs

    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        form = self.form
        if not self._unit:
            return form.lower, form.upper
        scale_bounds(form.lower, form.upper, self._e, self._ls, self._us)
        return self._ls, self._us

    def _setup(self) -> None:
        s = self.settings
        p_data, a_data, q = self._fill()
        lower, upper = self._bounds()
        lay = self.form.layout
        P, A = lay.P.copy(), lay.A.copy()
        P.data[:] = p_data
        A.data[:] = a_data
        q, lower, upper = q.copy(), lower.copy(), upper.copy()
        solver = osqp.OSQP()
        solver.setup(
            P, q, A, lower, upper,
            verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
            polishing=s.polishing, rho=s.rho, alpha=s.relaxation, warm_starting=True,
            scaling=s.scaling,
            adaptive_rho_interval=25, check_termination=5,
            time_limit=1e10 if s.time_limit is None else s.time_limit,
        )
        self._solver = solver
        # the extension object takes arrays as they are; the Python wrapper copies
        # and clips them on every call, which costs more than the QP data itself
        self._ext = getattr(solver, "_solver", None)

    def prepare(self, gradient: bool = True) -> None:
        """Write the sparse QP and hand P, A and q to OSQP, which refactorises now.

        ``gradient`` is not used: the sparse form writes q with P, in one pass.
        """
        self._q_pending = False
        p_data, a_data, q = self._fill()
        if self._ext is not None:
            self._ext.update_data_mat(P_x=p_data, P_i=None, A_x=a_data, A_i=None)
            self._ext.update_data_vec(q=q, l=None, u=None)
        else:  # pragma: no cover - only if osqp's wrapper changes shape
            self._solver.update(Px=p_data, Ax=a_data, q=q)

    def refresh_gradient(self) -> None:
        """Rewrite ``q`` (the stage gradients changed, the Hessians not); OSQP gets it with the bounds."""
        self.form.refresh_gradient()
        self._q_pending = True

    def feedback(self, warm_start: bool) -> SolverStatus:
        """Pin x0, warm-start from ``qp.z`` and the shifted duals, solve."""
        form, qp = self.form, self.qp
        pending = self._q_pending
        self._q_pending = False
        if self._unit:
            # x0 pinned, the bounds, q (if refreshed) and the warm start scaled: one call
            scaled_feedback_bound(self._feedback_buffers.addresses, pending)
            lower, upper, z, y = self._ls, self._us, self._zs, self._ys
            q = self._qs if pending else None
        else:
            form.pin_initial_state()
            lower, upper, z, y = form.lower, form.upper, qp.z, self.y
            q = form.q if pending else None
        t0 = time.perf_counter_ns()
        if self._ext is not None:
            ext = self._ext
            ext.update_data_vec(q=q, l=lower, u=upper)
            if warm_start:
                ext.warm_start(z, y)
            else:
                ext.warm_start(self._zeros_n, self._zeros_m)
            ext.solve()
            result = ext.info
            solution = ext.solution
        else:  # pragma: no cover
            self._solver.update(l=lower, u=upper, **({} if q is None else {"q": q}))
            self._solver.warm_start(x=z if warm_start else self._zeros_n,
                                    y=y if warm_start else self._zeros_m)
            out = self._solver.solve(raise_error=False)
            result, solution = out.info, out
        self.solve_time = (time.perf_counter_ns() - t0) * 1e-9
        self.iterations = int(result.iter)
        status = _STATUS.get(int(result.status_val), _UNSOLVED)
        if status is not _SOLVED:
            return status
        x = solution.x
        if self._unit:
            if not unscale_iterate_bound(self._unscale_buffers.addresses, x, solution.y):
                return SolverStatus.NON_FINITE_SOLUTION
            return status
        if not all_finite(x):
            return SolverStatus.NON_FINITE_SOLUTION
        qp.z[:] = x
        self.y[:] = solution.y
        return status

    def shift_duals(self) -> None:
        """Shift every stage block of the dual iterate one sample."""
        lay = self.form.layout
        shift_duals(self.y, lay.dual_block_starts, lay.dual_block_stages, lay.dual_block_widths)

    def forget_duals(self) -> None:
        """Zero the dual iterate (a cold start has no duals to shift)."""
        self.y[:] = 0.0

    def save_duals(self) -> None:
        """Copy the dual iterate aside (OSQP's adapted rho is not kept: it has no getter)."""
        self._y_saved[:] = self.y

    def restore_duals(self) -> None:
        """Copy the saved dual iterate back."""
        self.y[:] = self._y_saved

    def reset(self, cold: bool) -> None:
        """Zero the duals; ``cold`` builds a new OSQP instance, else restores rho.

        A failed solve can leave OSQP's adapted rho far off (1e-6 after non-finite
        data), which would spoil the next, healthy QP; OSQP keeps more state than
        rho, so a cold reset sets it up anew from the current data.
        """
        self.y[:] = 0.0
        if cold:
            self._setup()
        elif self._ext is not None:
            self._ext.update_rho(self.settings.rho)
        else:  # pragma: no cover
            self._solver.update_settings(rho=self.settings.rho)

    def matrices(self):
        """The sparse QP the next solve sees: copies of ``P`` (upper), ``q``, ``A``, ``l``, ``u``."""
        self.form.pin_initial_state()
        return self.form.matrices()
