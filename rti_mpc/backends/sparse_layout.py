"""The fixed sparsity of a stage QP in sparse form and the index maps the kernels write through.

Built once per layer, for the OSQP backend (and the qpsolvers one, which reuses
the sparse form). Variables in :class:`~rti_mpc.stage_qp.StageQp` order::

    x_0 .. x_N              nx (N+1)   states (x_0 pinned to the measurement)
    w_0 .. w_{Nc-1}         nu Nc      free inputs (u_k = w_{min(k, Nc-1)})
    s_{1,0} .. s_{N,nh-1}   N nh       slacks of the soft rows (stage-major)

Constraint rows, in order: initial state (nx), linearised dynamics (nx N), input
box (nu Nc), optional rate bounds (nu Nc), soft position rows (N nh), slack
non-negativity (N nh).

Every entry the kernels may ever write is part of the pattern, stored as an
explicit zero when its value happens to vanish: OSQP's ``update`` keeps the
pattern of the setup and silently ignores a changed one. The dynamics blocks keep
only the entries the model's ``a_pattern``/``b_pattern`` allow.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..stage_qp import StageQp

__all__ = ["SparseLayout", "build_sparse_layout"]


@dataclass(frozen=True)
class SparseLayout:
    """Sizes, row offsets, patterns and index maps of one layer's sparse QP."""

    n_var: int
    n_con: int
    dyn_row: int
    input_row: int
    rate_row: int
    hs_row: int
    slack_row: int
    P: sp.csc_matrix
    A: sp.csc_matrix
    p_stage_map: np.ndarray  # (N, nz(nz+1)/2) indices into P.data
    dyn_map: np.ndarray  # (N, nx + |A pattern| + |B pattern|) indices into A.data
    a_rows: np.ndarray  # the A pattern's entries, row-major
    a_cols: np.ndarray
    b_rows: np.ndarray  # the B pattern's entries, row-major
    b_cols: np.ndarray
    hs_map: np.ndarray  # (N, nh, 2) indices into A.data
    p_const: np.ndarray  # constant part of P.data
    w_diag_map: np.ndarray  # (Nc nu,) indices into P.data of the free inputs' diagonal
    q_const: np.ndarray  # constant part of q
    dual_block_starts: np.ndarray
    dual_block_stages: np.ndarray
    dual_block_widths: np.ndarray


def _csc_with_positions(
    shape: tuple[int, int], entries: dict[tuple[int, int], float]
) -> tuple[sp.csc_matrix, dict[tuple[int, int], int]]:
    """A CSC matrix holding exactly ``entries`` (zeros kept) and each entry's data index."""
    keys = sorted(entries, key=lambda rc: (rc[1], rc[0]))
    rows = np.fromiter((r for r, _ in keys), dtype=np.int64, count=len(keys))
    cols = np.fromiter((c for _, c in keys), dtype=np.int64, count=len(keys))
    indptr = np.zeros(shape[1] + 1, dtype=np.int64)
    np.add.at(indptr, cols + 1, 1)
    indptr = np.cumsum(indptr)
    data = np.array([entries[k] for k in keys], dtype=float)
    matrix = sp.csc_matrix((data, rows, indptr), shape=shape)
    positions = {key: i for i, key in enumerate(keys)}
    return matrix, positions


def build_sparse_layout(qp: StageQp) -> SparseLayout:
    """Build the pattern and index maps for the stage QP ``qp`` (its sizes and weights)."""
    N, Nc, nh, nx, nu = qp.n_stages, qp.n_free, qp.n_rows, qp.nx, qp.nu
    nz = nx + nu
    w_offset, slack_offset, n_var = qp.w_offset, qp.slack_offset, qp.n_primal
    r_delta = qp.r_delta
    px, py = qp.position_indices

    def xi(k: int) -> int:
        return nx * k

    def wi(j: int) -> int:
        return w_offset + nu * j

    def si(k: int, o: int) -> int:  # k = 1..N
        return slack_offset + (k - 1) * nh + o

    # ------------------------------------------------------------------ P (upper)
    p_entries: dict[tuple[int, int], float] = {}

    def p_add(r: int, c: int, value: float = 0.0) -> None:
        key = (min(r, c), max(r, c))
        p_entries[key] = p_entries.get(key, 0.0) + value

    def local(k: int, a: int) -> int:
        return xi(k) + a if a < nx else wi(min(k - 1, Nc - 1)) + a - nx

    stage_pairs = [(a, b) for a in range(nz) for b in range(a, nz)]
    for k in range(1, N + 1):
        for a, b in stage_pairs:
            p_add(local(k, a), local(k, b))
    for j in range(Nc):
        for i in range(nu):
            # the Levenberg-Marquardt part is added at every fill: it may change
            p_add(wi(j) + i, wi(j) + i, 2.0 * r_delta[i])
            if j >= 1:
                p_add(wi(j - 1) + i, wi(j - 1) + i, 2.0 * r_delta[i])
                p_add(wi(j - 1) + i, wi(j) + i, -2.0 * r_delta[i])
    for k in range(1, N + 1):
        for o in range(nh):
            p_add(si(k, o), si(k, o), 2.0 * qp.slack_quadratic)
    P, p_pos = _csc_with_positions((n_var, n_var), p_entries)
    p_const = P.data.copy()
    p_stage_map = np.array(
        [[p_pos[(min(local(k, a), local(k, b)), max(local(k, a), local(k, b)))]
          for a, b in stage_pairs] for k in range(1, N + 1)],
        dtype=np.int64,
    ).reshape(N, len(stage_pairs))
    w_diag_map = np.array([p_pos[(wi(j) + i, wi(j) + i)] for j in range(Nc) for i in range(nu)],
                          dtype=np.int64)
    q_const = np.zeros(n_var)
    q_const[slack_offset:] = qp.slack_linear

    # ------------------------------------------------------------------------- A
    a_rows, a_cols = np.nonzero(qp.model.a_pattern)
    b_rows, b_cols = np.nonzero(qp.model.b_pattern)
    dyn_row = nx
    input_row = dyn_row + nx * N
    rate_row = input_row + nu * Nc
    hs_row = rate_row + (nu * Nc if qp.has_rates else 0)
    slack_row = hs_row + N * nh
    n_con = slack_row + N * nh
    a_entries: dict[tuple[int, int], float] = {}
    for i in range(nx):
        a_entries[(i, xi(0) + i)] = 1.0
    dyn_keys = []
    for k in range(N):
        row, j = dyn_row + nx * k, min(k, Nc - 1)
        keys = [(row + i, xi(k + 1) + i) for i in range(nx)]
        keys += [(row + r, xi(k) + c) for r, c in zip(a_rows, a_cols)]
        keys += [(row + r, wi(j) + c) for r, c in zip(b_rows, b_cols)]
        for key in keys:
            a_entries[key] = 0.0
        dyn_keys.append(keys)
    for j in range(Nc):
        for i in range(nu):
            a_entries[(input_row + nu * j + i, wi(j) + i)] = 1.0
            if qp.has_rates:
                a_entries[(rate_row + nu * j + i, wi(j) + i)] = 1.0
                if j >= 1:
                    a_entries[(rate_row + nu * j + i, wi(j - 1) + i)] = -1.0
    hs_keys = []
    for k in range(1, N + 1):
        stage_keys = []
        for o in range(nh):
            row = hs_row + (k - 1) * nh + o
            pair = [(row, xi(k) + px), (row, xi(k) + py)]
            for key in pair:
                a_entries[key] = 0.0
            a_entries[(row, si(k, o))] = 1.0
            a_entries[(slack_row + (k - 1) * nh + o, si(k, o))] = 1.0
            stage_keys.append(pair)
        hs_keys.append(stage_keys)
    A, a_pos = _csc_with_positions((n_con, n_var), a_entries)
    dyn_map = np.array([[a_pos[key] for key in keys] for keys in dyn_keys], dtype=np.int64)
    hs_map = np.zeros((N, nh, 2), dtype=np.int64)
    for k, stage_keys in enumerate(hs_keys):
        for o, pair in enumerate(stage_keys):
            hs_map[k, o] = [a_pos[pair[0]], a_pos[pair[1]]]

    starts = [dyn_row, input_row] + ([rate_row] if qp.has_rates else []) + [hs_row, slack_row]
    stages = [N, Nc] + ([Nc] if qp.has_rates else []) + [N, N]
    widths = [nx, nu] + ([nu] if qp.has_rates else []) + [nh, nh]
    keep = [i for i, width in enumerate(widths) if width > 0]
    as_index = lambda values: np.ascontiguousarray(values, dtype=np.int64)  # noqa: E731
    return SparseLayout(
        n_var=n_var, n_con=n_con, dyn_row=dyn_row, input_row=input_row, rate_row=rate_row,
        hs_row=hs_row, slack_row=slack_row, P=P, A=A, p_stage_map=p_stage_map,
        dyn_map=dyn_map, a_rows=as_index(a_rows), a_cols=as_index(a_cols),
        b_rows=as_index(b_rows), b_cols=as_index(b_cols), hs_map=hs_map,
        p_const=p_const, w_diag_map=w_diag_map, q_const=q_const,
        dual_block_starts=as_index([starts[i] for i in keep]),
        dual_block_stages=as_index([stages[i] for i in keep]),
        dual_block_widths=as_index([widths[i] for i in keep]),
    )
