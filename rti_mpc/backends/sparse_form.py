"""The stage QP written into a fixed-pattern sparse QP ``min 1/2 z'Pz + q'z, l <= Az <= u``."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from .._kernels.buffers import BufferTable
from .._kernels.geometry import INF
from .._kernels.sparse import (
    FILL_SPARSE_BUFFERS,
    SPARSE_GRADIENT_BUFFERS,
    fill_scaled_bound,
    fill_sparse_bound,
    sparse_gradient_bound,
)
from ..stage_qp import StageQp
from .sparse_layout import SparseLayout, build_sparse_layout

__all__ = ["SparseForm"]


class SparseForm:
    """Buffers of the sparse QP of one stage QP, refreshed in place.

    Parameters
    ----------
    qp : StageQp
        The stage QP it is written from.
    """

    def __init__(self, qp: StageQp) -> None:
        self.qp = qp
        self.layout: SparseLayout = build_sparse_layout(qp)
        lay = self.layout
        self.p_data = lay.P.data.copy()
        self.a_data = lay.A.data.copy()
        self.q = lay.q_const.copy()
        self.lower = np.full(lay.n_con, -INF)
        self.upper = np.full(lay.n_con, INF)
        Nc = qp.n_free
        self.lower[lay.input_row : lay.rate_row] = np.tile(qp.u_lower, Nc)
        self.upper[lay.input_row : lay.rate_row] = np.tile(qp.u_upper, Nc)
        self.lower[lay.slack_row :] = 0.0
        self.upper[lay.slack_row :] = INF
        self._fill_buffers = BufferTable(
            FILL_SPARSE_BUFFERS, qp.x, qp.w, qp.cost_H, qp.cost_g, lay.p_const, lay.p_stage_map,
            lay.w_diag_map, lay.q_const, qp.r_delta, qp.lm_weight, qp.u_prev, qp.dyn_A, qp.dyn_B,
            qp.dyn_c, lay.a_rows, lay.a_cols, lay.b_rows, lay.b_cols, lay.dyn_map, qp.rate_step,
            qp.row_normals, qp.row_rhs, lay.hs_map, self.a_data, self.p_data, self.q, self.lower,
            self.upper,
        )
        self._gradient_buffers = BufferTable(
            SPARSE_GRADIENT_BUFFERS, qp.x, qp.w, qp.cost_H, qp.cost_g, lay.q_const, qp.r_delta,
            qp.lm_weight, qp.u_prev, self.q,
        )

    def fill(self, scaled: BufferTable | None = None) -> float:
        """Write every number but the initial-state rows; return the objective's constant.

        ``scaled``, a table of :data:`rti_mpc._kernels.sparse.SCALE_DATA_BUFFERS` on these
        ``p_data``, ``a_data`` and ``q``, also writes their scaled copies, in the same call.
        """
        qp, lay = self.qp, self.layout
        if scaled is not None:
            return fill_scaled_bound(self._fill_buffers.addresses, scaled.addresses,
                                     qp.stage_cost, lay.dyn_row, qp.has_rates, lay.rate_row,
                                     lay.hs_row, lay.slack_row, qp.w_offset)
        return fill_sparse_bound(self._fill_buffers.addresses, qp.stage_cost, lay.dyn_row,
                                 qp.has_rates, lay.rate_row, lay.hs_row, lay.slack_row,
                                 qp.w_offset)

    def refresh_gradient(self) -> None:
        """Rewrite ``q`` alone: the stage gradients changed since :meth:`fill`, the Hessians not."""
        sparse_gradient_bound(self._gradient_buffers.addresses, self.qp.stage_cost,
                              self.qp.w_offset)

    def pin_initial_state(self) -> None:
        """Write ``qp.x0`` into the initial-state rows."""
        nx = self.qp.nx
        self.lower[:nx] = self.qp.x0
        self.upper[:nx] = self.qp.x0

    def matrices(self) -> tuple[sp.csc_matrix, np.ndarray, sp.csc_matrix, np.ndarray, np.ndarray]:
        """Copies of the current ``P`` (upper triangle), ``q``, ``A``, ``l``, ``u``."""
        P = self.layout.P.copy()
        P.data[:] = self.p_data
        A = self.layout.A.copy()
        A.data[:] = self.a_data
        return P, self.q.copy(), A, self.lower.copy(), self.upper.copy()
