"""The OSQP backend: the stage QP as one fixed-pattern sparse QP, one OSQP instance per layer.

The default backend. Settings, chosen from measurements (see the README):
``adaptive_rho_interval = 25`` and ``check_termination = 5`` make runs
deterministic (OSQP's default adapts rho on measured time); polishing is off
(it costs a second factorisation per step); the tolerances, iteration cap, rho
and time budget come from :class:`~rti_mpc.SolverSettings`.
"""

from __future__ import annotations

import time

import numpy as np
import osqp

from .._kernels import all_finite, shift_duals
from ..settings import SolverSettings
from ..stage_qp import StageQp
from .base import SolverStatus
from .sparse_form import SparseForm

__all__ = ["OsqpBackend"]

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
        Tolerances, iteration cap, rho, polishing, time limit.
    """

    name = "osqp"

    def __init__(self, qp: StageQp, settings: SolverSettings) -> None:
        self.qp = qp
        self.settings = settings
        self.form = SparseForm(qp)
        self.y = np.zeros(self.form.layout.n_con)
        self._zeros_n = np.zeros(qp.n_primal)
        self._zeros_m = np.zeros(self.form.layout.n_con)
        self.iterations = 0
        self.solve_time = 0.0
        self._setup()

    def _setup(self) -> None:
        s = self.settings
        self.form.fill()
        P, q, A, lower, upper = self.form.matrices()
        solver = osqp.OSQP()
        solver.setup(
            P, q, A, lower, upper,
            verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel, max_iter=s.max_iter,
            polishing=s.polishing, rho=s.rho, warm_starting=True, scaling=s.scaling,
            adaptive_rho_interval=25, check_termination=5,
            time_limit=1e10 if s.time_limit is None else s.time_limit,
        )
        self._solver = solver
        # the extension object takes arrays as they are; the Python wrapper copies
        # and clips them on every call, which costs more than the QP data itself
        self._ext = getattr(solver, "_solver", None)

    def prepare(self) -> None:
        """Write the sparse QP and hand P, A and q to OSQP, which refactorises now."""
        form = self.form
        form.fill()
        if self._ext is not None:
            self._ext.update_data_mat(P_x=form.p_data, P_i=None, A_x=form.a_data, A_i=None)
            self._ext.update_data_vec(q=form.q, l=None, u=None)
        else:  # pragma: no cover - only if osqp's wrapper changes shape
            self._solver.update(Px=form.p_data, Ax=form.a_data, q=form.q)

    def feedback(self, warm_start: bool) -> SolverStatus:
        """Pin x0, warm-start from ``qp.z`` and the shifted duals, solve."""
        form, qp = self.form, self.qp
        form.pin_initial_state()
        t0 = time.perf_counter_ns()
        if self._ext is not None:
            ext = self._ext
            ext.update_data_vec(q=None, l=form.lower, u=form.upper)
            if warm_start:
                ext.warm_start(qp.z, self.y)
            else:
                ext.warm_start(self._zeros_n, self._zeros_m)
            ext.solve()
            result = ext.info
            solution = ext.solution
        else:  # pragma: no cover
            self._solver.update(l=form.lower, u=form.upper)
            self._solver.warm_start(x=qp.z if warm_start else self._zeros_n,
                                    y=self.y if warm_start else self._zeros_m)
            out = self._solver.solve(raise_error=False)
            result, solution = out.info, out
        self.solve_time = (time.perf_counter_ns() - t0) * 1e-9
        self.iterations = int(result.iter)
        status = _STATUS.get(int(result.status_val), SolverStatus.UNSOLVED)
        if status is not SolverStatus.SOLVED:
            return status
        x = solution.x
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
