"""Kernels that write a stage QP into the fixed-pattern sparse form (OSQP's).

The pattern and index maps come from :mod:`rti_mpc.backends.sparse_layout`;
these kernels only write numbers through them, so the pattern never changes.
"""

from __future__ import annotations

import math

from numba import njit

from .buffers import (
    check_layout,
    floats1,
    floats2,
    floats3,
    integers1,
    integers2,
    integers3,
    layout_id,
)
from .geometry import INF


@njit(cache=True)
def fill_sparse(
    x_lin, w_lin, stage_hessian, stage_gradient, stage_cost,
    p_const, p_stage_map, w_diag_map, q_const, r_delta, lm_weight, u_prev,
    dyn_A, dyn_B, dyn_c, a_rows, a_cols, b_rows, b_cols, dyn_map, dyn_row,
    has_rates, rate_row, rate_step, normals, rhs, hs_map, hs_row, slack_row, w_offset,
    a_data, p_data, q, lower, upper,
):
    """Write ``P.data``, ``q``, ``A.data``, ``l``, ``u`` from the stage QP, in place.

    Every entry of the pattern is written (explicit zeros included), and the upper
    bound of each soft row's slack (0 for an inactive row, else none). The
    initial-state rows are left to the feedback phase. Returns the constant that
    turns the sparse objective ``1/2 z'Pz + q'z`` into the Gauss-Newton model.
    """
    n_stages = x_lin.shape[0] - 1
    nx = x_lin.shape[1]
    nu = w_lin.shape[1]
    nz = nx + nu
    n_free = w_lin.shape[0]
    p_data[:] = p_const
    # stage Gauss-Newton blocks over [x_k, u_{k-1}]
    for k in range(1, n_stages + 1):
        H = stage_hessian[k - 1]
        entry = 0
        for a in range(nz):
            for b in range(a, nz):
                p_data[p_stage_map[k - 1, entry]] += H[a, b]
                entry += 1
    # Levenberg-Marquardt damping of the free inputs around the linearisation point
    for i in range(nu):
        if lm_weight[i] > 0.0:
            for j in range(n_free):
                p_data[w_diag_map[nu * j + i]] += 2.0 * lm_weight[i]
    constant = sparse_gradient(x_lin, w_lin, stage_hessian, stage_gradient, stage_cost, q_const,
                               r_delta, lm_weight, u_prev, w_offset, q)
    # linearised dynamics: x_{k+1} - A_k x_k - B_k u_k = c_k
    n_a = a_rows.shape[0]
    n_b = b_rows.shape[0]
    for k in range(n_stages):
        m = dyn_map[k]
        for i in range(nx):
            a_data[m[i]] = 1.0
        for e in range(n_a):
            a_data[m[nx + e]] = -dyn_A[k, a_rows[e], a_cols[e]]
        for e in range(n_b):
            a_data[m[nx + n_a + e]] = -dyn_B[k, b_rows[e], b_cols[e]]
        row = dyn_row + nx * k
        for i in range(nx):
            lower[row + i] = dyn_c[k, i]
            upper[row + i] = dyn_c[k, i]
    # rate bounds: the first increment is from the last applied input
    if has_rates:
        for j in range(n_free):
            for i in range(nu):
                row = rate_row + nu * j + i
                step = rate_step[i]
                base = u_prev[i] if j == 0 else 0.0
                lower[row] = base - step if step < INF else -INF
                upper[row] = base + step if step < INF else INF
    # soft position rows (clearance half-planes)
    n_rows = rhs.shape[1]
    for k in range(n_stages):
        for o in range(n_rows):
            a_data[hs_map[k, o, 0]] = normals[k, o, 0]
            a_data[hs_map[k, o, 1]] = normals[k, o, 1]
            row = hs_row + k * n_rows + o
            lower[row] = rhs[k, o]
            upper[row] = INF
            # a row with no obstacle behind it (rhs -INF) pins its slack to zero: a free
            # slack still enters OSQP's residual norms and rho adaptation, so without
            # equilibration an empty obstacle slot moved the other inputs by up to 1e-2
            upper[slack_row + k * n_rows + o] = 0.0 if rhs[k, o] <= -INF else INF
    return constant


FILL_SPARSE_BUFFERS = ("f2 f2 f3 f2 f1 i2 i1 f1 f1 f1 f1 f3 f3 f2 i1 i1 i1 i1 i2 f1 f3 f2 i3"
                       " f1 f1 f1 f1 f1")
"""The buffers of :func:`fill_sparse_bound`: x_lin, w_lin, stage_hessian, stage_gradient,
p_const, p_stage_map, w_diag_map, q_const, r_delta, lm_weight, u_prev, dyn_A, dyn_B,
dyn_c, a_rows, a_cols, b_rows, b_cols, dyn_map, rate_step, normals, rhs, hs_map, a_data,
p_data, q, lower, upper."""
_FILL_SPARSE_ID = layout_id(FILL_SPARSE_BUFFERS)


@njit(cache=True)
def fill_sparse_bound(buffers, stage_cost, dyn_row, has_rates, rate_row, hs_row, slack_row,
                      w_offset):
    """:func:`fill_sparse` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _FILL_SPARSE_ID)
    b = buffers
    return fill_sparse(
        floats2(b, 0), floats2(b, 1), floats3(b, 2), floats2(b, 3), stage_cost, floats1(b, 4),
        integers2(b, 5), integers1(b, 6), floats1(b, 7), floats1(b, 8), floats1(b, 9),
        floats1(b, 10), floats3(b, 11), floats3(b, 12), floats2(b, 13), integers1(b, 14),
        integers1(b, 15), integers1(b, 16), integers1(b, 17), integers2(b, 18), dyn_row,
        has_rates, rate_row, floats1(b, 19), floats3(b, 20), floats2(b, 21), integers3(b, 22),
        hs_row, slack_row, w_offset, floats1(b, 23), floats1(b, 24), floats1(b, 25),
        floats1(b, 26),
        floats1(b, 27),
    )


@njit(cache=True)
def sparse_gradient(x_lin, w_lin, stage_hessian, stage_gradient, stage_cost, q_const, r_delta,
                    lm_weight, u_prev, w_offset, q):
    """Write the sparse form's ``q`` from the stage terms; return the objective's constant.

    Apart from :func:`fill_sparse` (which calls it) so that a cost whose gradient
    changed after the preparation, and not its Hessian (a tracker's new reference),
    refreshes ``q`` alone.
    """
    n_stages = x_lin.shape[0] - 1
    nx = x_lin.shape[1]
    n_free, nu = w_lin.shape
    nz = nx + nu
    last = n_free - 1
    q[:] = q_const
    constant = stage_cost
    for k in range(1, n_stages + 1):
        H = stage_hessian[k - 1]
        g = stage_gradient[k - 1]
        j = min(k - 1, last)
        xk = nx * k
        wj = w_offset + nu * j
        for a in range(nz):
            hz = 0.0
            for b in range(nz):
                zb = x_lin[k, b] if b < nx else w_lin[j, b - nx]
                hz += H[a, b] * zb
            za = x_lin[k, a] if a < nx else w_lin[j, a - nx]
            index = xk + a if a < nx else wj + a - nx
            q[index] += g[a] - hz
            constant += -g[a] * za + 0.5 * hz * za
    # increment weights: the first increment is from the last applied input
    for i in range(nu):
        q[w_offset + i] -= 2.0 * r_delta[i] * u_prev[i]
        constant += r_delta[i] * u_prev[i] * u_prev[i]
    for i in range(nu):
        if lm_weight[i] > 0.0:
            for j in range(n_free):
                q[w_offset + nu * j + i] -= 2.0 * lm_weight[i] * w_lin[j, i]
                constant += lm_weight[i] * w_lin[j, i] * w_lin[j, i]
    return constant


@njit(cache=True)
def scale_data(p_data, p_factor, a_data, a_factor, q, d, p_out, a_out, q_out):
    """The sparse QP in scaled variables ``z = D z~`` and rows ``E^-1``: D P D, E^-1 A D, D q."""
    for i in range(p_data.shape[0]):
        p_out[i] = p_data[i] * p_factor[i]
    for i in range(a_data.shape[0]):
        a_out[i] = a_data[i] * a_factor[i]
    scale_gradient(q, d, q_out)


@njit(cache=True)
def scale_gradient(q, d, q_out):
    """The scaled linear term ``D q``."""
    for i in range(q.shape[0]):
        q_out[i] = q[i] * d[i]


@njit(cache=True)
def scale_bounds(lower, upper, e, lower_out, upper_out):
    """Row bounds divided by their row scales ``e``, infinite ones kept infinite."""
    for r in range(lower.shape[0]):
        lower_out[r] = -INF if lower[r] <= -INF else lower[r] / e[r]
        upper_out[r] = INF if upper[r] >= INF else upper[r] / e[r]


@njit(cache=True)
def scale_iterate(z, d, y, e, z_out, y_out):
    """A primal-dual iterate in scaled variables: ``z / d`` and ``y e``."""
    for i in range(z.shape[0]):
        z_out[i] = z[i] / d[i]
    for r in range(y.shape[0]):
        y_out[r] = y[r] * e[r]


@njit(cache=True)
def unscale_iterate(z_scaled, y_scaled, d, e, z, y):
    """A solution in scaled variables back in the stage QP's units.

    Returns False, writing nothing, if any primal entry is not finite (``z`` is the
    fallback's starting point and must stay whole).
    """
    for i in range(z.shape[0]):
        if not math.isfinite(z_scaled[i]):
            return False
    for i in range(z.shape[0]):
        z[i] = d[i] * z_scaled[i]
    for r in range(y.shape[0]):
        y[r] = y_scaled[r] / e[r]
    return True


SPARSE_GRADIENT_BUFFERS = "f2 f2 f3 f2 f1 f1 f1 f1 f1"
"""The buffers of :func:`sparse_gradient_bound`: x_lin, w_lin, stage_hessian,
stage_gradient, q_const, r_delta, lm_weight, u_prev, q."""
_SPARSE_GRADIENT_ID = layout_id(SPARSE_GRADIENT_BUFFERS)


@njit(cache=True)
def sparse_gradient_bound(buffers, stage_cost, w_offset):
    """:func:`sparse_gradient` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _SPARSE_GRADIENT_ID)
    return sparse_gradient(
        floats2(buffers, 0), floats2(buffers, 1), floats3(buffers, 2), floats2(buffers, 3),
        stage_cost, floats1(buffers, 4), floats1(buffers, 5), floats1(buffers, 6),
        floats1(buffers, 7), w_offset, floats1(buffers, 8),
    )


SCALE_DATA_BUFFERS = "f1 f1 f1 f1 f1 f1 f1 f1 f1"
"""The buffers of :func:`scale_data_bound`: p_data, p_factor, a_data, a_factor, q, d,
p_out, a_out, q_out."""
_SCALE_DATA_ID = layout_id(SCALE_DATA_BUFFERS)


@njit(cache=True)
def scale_data_bound(buffers):
    """:func:`scale_data` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _SCALE_DATA_ID)
    scale_data(floats1(buffers, 0), floats1(buffers, 1), floats1(buffers, 2),
               floats1(buffers, 3), floats1(buffers, 4), floats1(buffers, 5),
               floats1(buffers, 6), floats1(buffers, 7), floats1(buffers, 8))


@njit(cache=True)
def fill_scaled_bound(fill_buffers, scale_buffers, stage_cost, dyn_row, has_rates, rate_row,
                      hs_row, slack_row, w_offset):
    """:func:`fill_sparse_bound`, then :func:`scale_data_bound`: the preparation's one call."""
    constant = fill_sparse_bound(fill_buffers, stage_cost, dyn_row, has_rates, rate_row,
                                 hs_row, slack_row, w_offset)
    scale_data_bound(scale_buffers)
    return constant


SCALED_FEEDBACK_BUFFERS = "f1 f1 f1 f1 f1 f1 f1 f1 f1 f1 f1 f1 f1"
"""The buffers of :func:`scaled_feedback_bound`: x0, lower, upper, e, lower_out, upper_out,
q, d, q_out, z, y, z_out, y_out."""
_SCALED_FEEDBACK_ID = layout_id(SCALED_FEEDBACK_BUFFERS)


@njit(cache=True)
def scaled_feedback_bound(buffers, gradient):
    """The feedback's data in scaled variables, in one call.

    Pins the measurement ``x0`` into the initial-state rows of ``lower`` and ``upper``,
    writes the scaled bounds (:func:`scale_bounds`), the scaled linear term
    (:func:`scale_gradient`) if ``gradient``, and the scaled warm start
    (:func:`scale_iterate`).
    """
    check_layout(buffers, _SCALED_FEEDBACK_ID)
    x0 = floats1(buffers, 0)
    lower = floats1(buffers, 1)
    upper = floats1(buffers, 2)
    e = floats1(buffers, 3)
    for i in range(x0.shape[0]):
        lower[i] = x0[i]
        upper[i] = x0[i]
    scale_bounds(lower, upper, e, floats1(buffers, 4), floats1(buffers, 5))
    q = floats1(buffers, 6)
    d = floats1(buffers, 7)
    q_out = floats1(buffers, 8)
    if gradient:
        scale_gradient(q, d, q_out)
    scale_iterate(floats1(buffers, 9), d, floats1(buffers, 10), e, floats1(buffers, 11),
                  floats1(buffers, 12))


UNSCALE_ITERATE_BUFFERS = "f1 f1 f1 f1"
"""The buffers of :func:`unscale_iterate_bound`: d, e, z, y."""
_UNSCALE_ITERATE_ID = layout_id(UNSCALE_ITERATE_BUFFERS)


@njit(cache=True)
def unscale_iterate_bound(buffers, z_scaled, y_scaled):
    """:func:`unscale_iterate` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _UNSCALE_ITERATE_ID)
    return unscale_iterate(z_scaled, y_scaled, floats1(buffers, 0), floats1(buffers, 1),
                           floats1(buffers, 2), floats1(buffers, 3))
