"""The fixed sparsity of the RTI QP and the index maps the kernels write through.

Built once per layer. Variables, in order::

    x_0 .. x_N              3 (N+1)   states (x_0 pinned to the measurement)
    w_0 .. w_{Nc-1}         3 Nc      free inputs (nu_k = w_{min(k, Nc-1)})
    s_{1,0} .. s_{N,n-1}    N n_hs    clearance slacks (stage-major)

Constraint rows, in order: initial state (3), linearised dynamics (3 N), input
box (3 Nc), optional rate bounds (3 Nc), clearance half-planes (N n_hs), slack
non-negativity (N n_hs).

Every entry the kernels may ever write is part of the pattern, stored as an
explicit zero when its value happens to vanish: OSQP's ``update`` keeps the
pattern of the setup and silently ignores a changed one.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = ["QpLayout", "build_layout", "STAGE_PAIRS"]

# The 21 upper-triangle pairs of a stage's local 6x6 Hessian, in kernel order.
STAGE_PAIRS = tuple((a, b) for a in range(6) for b in range(a, 6))


@dataclass(frozen=True)
class QpLayout:
    """Sizes, row offsets, patterns and index maps of one layer's QP."""

    n_stages: int
    n_free: int
    n_halfspaces: int
    has_rates: bool
    n_var: int
    n_con: int
    w_offset: int
    slack_offset: int
    dyn_row: int
    input_row: int
    rate_row: int
    hs_row: int
    slack_row: int
    P: sp.csc_matrix
    A: sp.csc_matrix
    p_stage_map: np.ndarray  # (N, 21) indices into P.data
    dyn_map: np.ndarray  # (N, 13) indices into A.data
    hs_map: np.ndarray  # (N, n_hs, 2) indices into A.data
    p_const: np.ndarray  # constant part of P.data
    q_const: np.ndarray  # constant part of q
    dual_block_starts: np.ndarray
    dual_block_stages: np.ndarray
    dual_block_widths: np.ndarray

    def state_index(self, k: int) -> int:
        """First variable index of x_k."""
        return 3 * k

    def input_index(self, j: int) -> int:
        """First variable index of w_j."""
        return self.w_offset + 3 * j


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


def build_layout(
    n_stages: int,
    n_free: int,
    n_halfspaces: int,
    has_rates: bool,
    r_delta: np.ndarray,
    lm_weight: float,
    slack_weight: float,
    slack_weight_linear: float,
) -> QpLayout:
    """Build the pattern and index maps for one layer.

    Parameters
    ----------
    n_stages, n_free : int
        Horizon N and control horizon Nc.
    n_halfspaces : int
        Clearance constraints per stage (0 for none).
    has_rates : bool
        Whether rate-bound rows exist.
    r_delta : ndarray, shape (3,)
        Increment weights (their Hessian is constant).
    lm_weight : float
        Levenberg-Marquardt weight on the free inputs.
    slack_weight, slack_weight_linear : float
        Quadratic and linear slack weights.
    """
    N, Nc, nh = n_stages, n_free, n_halfspaces
    w_offset = 3 * (N + 1)
    slack_offset = w_offset + 3 * Nc
    n_var = slack_offset + N * nh

    def xi(k: int) -> int:
        return 3 * k

    def wi(j: int) -> int:
        return w_offset + 3 * j

    def si(k: int, o: int) -> int:  # k = 1..N
        return slack_offset + (k - 1) * nh + o

    # ------------------------------------------------------------------ P (upper)
    p_entries: dict[tuple[int, int], float] = {}

    def p_add(r: int, c: int, value: float = 0.0) -> None:
        key = (min(r, c), max(r, c))
        p_entries[key] = p_entries.get(key, 0.0) + value

    def local(k: int, a: int) -> int:
        return xi(k) + a if a < 3 else wi(min(k - 1, Nc - 1)) + a - 3

    for k in range(1, N + 1):
        for a, b in STAGE_PAIRS:
            p_add(local(k, a), local(k, b))
    for j in range(Nc):
        for i in range(3):
            p_add(wi(j) + i, wi(j) + i, 2.0 * r_delta[i] + 2.0 * lm_weight)
            if j >= 1:
                p_add(wi(j - 1) + i, wi(j - 1) + i, 2.0 * r_delta[i])
                p_add(wi(j - 1) + i, wi(j) + i, -2.0 * r_delta[i])
    for k in range(1, N + 1):
        for o in range(nh):
            p_add(si(k, o), si(k, o), 2.0 * slack_weight)
    P, p_pos = _csc_with_positions((n_var, n_var), p_entries)
    p_const = P.data.copy()
    p_stage_map = np.array(
        [[p_pos[(min(local(k, a), local(k, b)), max(local(k, a), local(k, b)))]
          for a, b in STAGE_PAIRS] for k in range(1, N + 1)],
        dtype=np.int64,
    )
    q_const = np.zeros(n_var)
    q_const[slack_offset:] = slack_weight_linear

    # ------------------------------------------------------------------------- A
    dyn_row = 3
    input_row = dyn_row + 3 * N
    rate_row = input_row + 3 * Nc
    hs_row = rate_row + (3 * Nc if has_rates else 0)
    slack_row = hs_row + N * nh
    n_con = slack_row + N * nh
    a_entries: dict[tuple[int, int], float] = {}
    for i in range(3):
        a_entries[(i, xi(0) + i)] = 1.0
    dyn_keys = []
    for k in range(N):
        row, j = dyn_row + 3 * k, min(k, Nc - 1)
        keys = [
            (row, xi(k + 1)), (row + 1, xi(k + 1) + 1), (row + 2, xi(k + 1) + 2),
            (row, xi(k)), (row + 1, xi(k) + 1), (row + 2, xi(k) + 2),
            (row, xi(k) + 2), (row + 1, xi(k) + 2),
            (row, wi(j)), (row, wi(j) + 1), (row + 1, wi(j)), (row + 1, wi(j) + 1),
            (row + 2, wi(j) + 2),
        ]
        for key in keys:
            a_entries[key] = 0.0
        dyn_keys.append(keys)
    for j in range(Nc):
        for i in range(3):
            a_entries[(input_row + 3 * j + i, wi(j) + i)] = 1.0
            if has_rates:
                a_entries[(rate_row + 3 * j + i, wi(j) + i)] = 1.0
                if j >= 1:
                    a_entries[(rate_row + 3 * j + i, wi(j - 1) + i)] = -1.0
    hs_keys = []
    for k in range(1, N + 1):
        stage_keys = []
        for o in range(nh):
            row = hs_row + (k - 1) * nh + o
            pair = [(row, xi(k)), (row, xi(k) + 1)]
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

    starts = [dyn_row, input_row] + ([rate_row] if has_rates else []) + [hs_row, slack_row]
    stages = [N, Nc] + ([Nc] if has_rates else []) + [N, N]
    widths = [3, 3] + ([3] if has_rates else []) + [nh, nh]
    keep = [i for i, width in enumerate(widths) if width > 0]
    return QpLayout(
        n_stages=N, n_free=Nc, n_halfspaces=nh, has_rates=has_rates,
        n_var=n_var, n_con=n_con, w_offset=w_offset, slack_offset=slack_offset,
        dyn_row=dyn_row, input_row=input_row, rate_row=rate_row, hs_row=hs_row,
        slack_row=slack_row, P=P, A=A, p_stage_map=p_stage_map, dyn_map=dyn_map,
        hs_map=hs_map, p_const=p_const, q_const=q_const,
        dual_block_starts=np.array([starts[i] for i in keep], dtype=np.int64),
        dual_block_stages=np.array([stages[i] for i in keep], dtype=np.int64),
        dual_block_widths=np.array([widths[i] for i in keep], dtype=np.int64),
    )
