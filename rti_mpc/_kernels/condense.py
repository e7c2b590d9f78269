"""Kernels that condense a stage QP onto its free inputs and slacks (the dense backend's form).

The states are eliminated through the linearised dynamics,
``x_k = M_k x0 + G_k w + e_k``, so the QP keeps ``v = [w, s]`` (Nc nu + N nh
numbers). Everything that does not need the measurement ``x0`` is computed in
:func:`condense`; :func:`condensed_feedback` adds the ``x0`` terms (two small
matrix-vector products), and :func:`expand_condensed` rebuilds the states. A backend
takes :func:`condense` and :func:`condensed_gradient` from :func:`condensing_kernels`,
which has copies for the built-in models' sizes.
"""

from __future__ import annotations

import math
from typing import Any

from numba import njit

from .buffers import check_layout, floats1, floats2, floats3, int32s1, layout_id
from .dynamics import linear_rollout
from .geometry import INF
from .sparse import scale_bounds, scale_gradient


@njit(cache=True, inline="always")
def active(k, nu, n_free):
    """Columns of the free inputs that x_k depends on: those applied before stage k."""
    return nu * min(k, n_free)


@njit(cache=True, inline="always")
def _widen(Y, start, first):
    """Let ``Y``'s non-zero columns begin at ``start`` if before ``first``; the new beginning.

    The columns it gains are zeroed: they hold what the other buffer of the pair had.
    """
    if start >= first:
        return first
    for a in range(Y.shape[0]):
        for m in range(start, first):
            Y[a, m] = 0.0
    return start


@njit(cache=True, inline="always")
def _add_product(out, left, right, nx, transposed):
    """``out += left @ right`` (``left.T @ right`` if ``transposed``), skipping left's zeros."""
    for a in range(nx):
        for b in range(nx):
            c = left[b, a] if transposed else left[a, b]
            if c == 0.0:
                continue
            for p in range(nx):
                out[a, p] += c * right[b, p]


@njit(cache=True, inline="always")
def _next_w(W, W_tmp, A_k, Hk, nx):
    """``W <- Q_k + A_k' W A_k`` in place (``Q_k`` the state block of ``Hk``); ``W_tmp`` is scratch."""
    W_tmp[:, :] = 0.0
    _add_product(W_tmp, W, A_k, nx, False)
    for a in range(nx):
        for p in range(nx):
            W[a, p] = Hk[a, p]
    _add_product(W, A_k, W_tmp, nx, True)


@njit(cache=True, inline="always")
def _condense(stage, scratch, out, gradient, nx, nu):
    """:func:`condense` with the state and input sizes ``nx`` and ``nu`` given."""
    (x_lin, w_lin, dyn_A, dyn_B, dyn_c, stage_hessian, stage_gradient, r_delta, lm_weight,
     u_prev, slack_quadratic, slack_linear, normals, rhs, position_x, position_y, has_rates,
     rate_step, u_lower, u_upper) = stage
    M, G, e, W, Y, WB, D, lam, lin = scratch
    H, f0, F, A, lower0, upper0, Bx = out
    n_stages = x_lin.shape[0] - 1
    n_free = w_lin.shape[0]
    last = n_free - 1
    n_w = n_free * nu
    n_rows = rhs.shape[1]
    n_var = H.shape[0]
    H[:, :] = 0.0
    A[:, :] = 0.0
    # the free response: e_{k+1} = A_k e_k + c_k
    e[0, :] = 0.0
    for k in range(n_stages):
        for i in range(nx):
            value = dyn_c[k, i]
            for j in range(nx):
                value += dyn_A[k, i, j] * e[k, j]
            e[k + 1, i] = value
    if n_rows > 0:
        _sensitivities(dyn_A, dyn_B, n_free, M, G, nx, nu)
    # backward, from W_{N+1} = 0 and Y_{N+1} = 0. Every inner loop runs along a row
    # (independent multiply-adds, which the compiler vectorises; dot products would
    # chain their additions). H first collects the upper block triangle U of the
    # cross terms S_k' B_k' Y_{k+1}; the diagonal blocks' symmetric terms wait in D.
    W_now, W_tmp = W[0], W[1]
    W_now[:, :] = 0.0
    Y_now, Y_next = Y[0], Y[1]
    Y_now[:, :] = 0.0
    D[:, :, :] = 0.0
    first = n_w  # the columns of Y from ``first`` on may be non-zero
    for k in range(n_stages, -1, -1):
        if k < n_stages:
            col = nu * min(k, last)
            block = min(k, last)
            WB[:, :] = 0.0
            for a in range(nx):
                for b in range(nx):
                    c = W_now[a, b]
                    if c == 0.0:  # the zeros of sparse models (and of W_N for unweighted states)
                        continue
                    for j in range(nu):
                        WB[a, j] += c * dyn_B[k, b, j]
            for a in range(nx):
                for i in range(nu):
                    c = dyn_B[k, a, i]
                    if c == 0.0:
                        continue
                    for j in range(nu):
                        D[block, i, j] += c * WB[a, j]
                    for m in range(first, n_w):
                        H[col + i, m] += c * Y_now[a, m]
            # Y_k = A_k' (W_{k+1} B_k S_k + Y_{k+1}) (+ stage k's cross term, below)
            first = _widen(Y_now, col, first)
            for a in range(nx):
                for j in range(nu):
                    Y_now[a, col + j] += WB[a, j]
            for p in range(nx):
                for m in range(first, n_w):
                    Y_next[p, m] = 0.0
            for a in range(nx):
                for p in range(nx):
                    c = dyn_A[k, a, p]
                    if c == 0.0:
                        continue
                    for m in range(first, n_w):
                        Y_next[p, m] += c * Y_now[a, m]
            Y_now, Y_next = Y_next, Y_now
        if k >= 1:
            Hk = stage_hessian[k - 1]
            block = min(k - 1, last)
            col = nu * block
            # stage k's own terms: S_{k-1}' R_k S_{k-1} and the cross term Sx_k S_{k-1}
            first = _widen(Y_now, col, first)
            for i in range(nu):
                for j in range(nu):
                    D[block, i, j] += Hk[nx + i, nx + j]
            for p in range(nx):
                for i in range(nu):
                    Y_now[p, col + i] += Hk[p, nx + i]
            # W_k = Q_k + A_k' W_{k+1} A_k (W_N = Q_N)
            if k < n_stages:
                _next_w(W_now, W_tmp, dyn_A[k], Hk, nx)
            else:
                for a in range(nx):
                    for p in range(nx):
                        W_now[a, p] = Hk[a, p]
    # H = U + U' + D: symmetric to the last bit
    for m in range(n_w):
        H[m, m] = 2.0 * H[m, m]
        for m2 in range(m + 1, n_w):
            value = H[m, m2] + H[m2, m]
            H[m, m2] = value
            H[m2, m] = value
    for block in range(n_free):
        for i in range(nu):
            for j in range(nu):
                H[nu * block + i, nu * block + j] += 0.5 * (D[block, i, j] + D[block, j, i])
    for m in range(n_w):
        for p in range(nx):
            F[m, p] = Y_now[p, m]
    for m in range(n_w, n_var):
        for p in range(nx):
            F[m, p] = 0.0
    # increment weights (first increment from the last applied input) and LM damping
    for j in range(n_free):
        for i in range(nu):
            m = nu * j + i
            H[m, m] += 2.0 * r_delta[i] + 2.0 * lm_weight[i]
            if j >= 1:
                H[m - nu, m - nu] += 2.0 * r_delta[i]
                H[m - nu, m] -= 2.0 * r_delta[i]
                H[m, m - nu] -= 2.0 * r_delta[i]
    # slacks
    for m in range(n_w, n_var):
        H[m, m] += 2.0 * slack_quadratic
    if gradient:
        _condensed_gradient(stage, scratch, out, nx, nu)
    # simple bounds
    for j in range(n_free):
        for i in range(nu):
            lower0[nu * j + i] = u_lower[i]
            upper0[nu * j + i] = u_upper[i]
    for m in range(n_w, n_var):
        lower0[m] = 0.0
        upper0[m] = INF
    # rate rows
    row = 0
    if has_rates:
        for j in range(n_free):
            for i in range(nu):
                A[row, nu * j + i] = 1.0
                base = u_prev[i]
                if j >= 1:
                    A[row, nu * (j - 1) + i] = -1.0
                    base = 0.0
                step = rate_step[i]
                lower0[n_var + row] = base - step if step < INF else -INF
                upper0[n_var + row] = base + step if step < INF else INF
                row += 1
    # soft position rows on x_{k+1}: n . (G w + M x0 + e) + s >= rhs
    for k in range(n_stages):
        for o in range(n_rows):
            nx_, ny_ = normals[k, o, 0], normals[k, o, 1]
            r = row + k * n_rows + o
            for m in range(n_w):
                A[r, m] = nx_ * G[k + 1, position_x, m] + ny_ * G[k + 1, position_y, m]
            if n_var > n_w:
                A[r, n_w + k * n_rows + o] = 1.0
            for p in range(nx):
                Bx[k * n_rows + o, p] = nx_ * M[k + 1, position_x, p] + ny_ * M[k + 1, position_y, p]
            if rhs[k, o] <= -INF:
                lower0[n_var + r] = -INF
            else:
                lower0[n_var + r] = rhs[k, o] - nx_ * e[k + 1, position_x] - ny_ * e[k + 1, position_y]
            upper0[n_var + r] = INF


@njit(cache=True, inline="always")
def _sensitivities(dyn_A, dyn_B, n_free, M, G, nx, nu):
    """``M_{k+1} = A_k M_k`` and ``G_{k+1} = A_k G_k + B_k S_k`` from ``M_0 = I``, ``G_0 = 0``.

    x_k depends on the inputs applied before stage k only: columns of G_k from
    ``nu min(k, Nc)`` on are zero, and their products are not formed. ``nx``, ``nu``:
    the sizes (constants in the sized copies of :func:`condense`).
    """
    n_stages = dyn_B.shape[0]
    last = n_free - 1
    M[0, :, :] = 0.0
    G[0, :, :] = 0.0
    for i in range(nx):
        M[0, i, i] = 1.0
    for k in range(n_stages):
        col = nu * min(k, last)
        n_act = active(k, nu, n_free)
        for i in range(nx):
            for m in range(nx):
                value = 0.0
                for j in range(nx):
                    value += dyn_A[k, i, j] * M[k, j, m]
                M[k + 1, i, m] = value
            for m in range(G.shape[2]):
                G[k + 1, i, m] = 0.0
            for j in range(nx):
                a = dyn_A[k, i, j]
                if a != 0.0:
                    for m in range(n_act):
                        G[k + 1, i, m] += a * G[k, j, m]
            for j in range(nu):
                G[k + 1, i, col + j] += dyn_B[k, i, j]


@njit(cache=True, inline="always")
def _condensed_gradient(stage, scratch, out, nx, nu):
    """:func:`condensed_gradient` with the sizes ``nx`` and ``nu`` given."""
    (x_lin, w_lin, dyn_A, dyn_B, _, stage_hessian, stage_gradient, r_delta, lm_weight, u_prev,
     _, slack_linear) = stage[:12]
    e, lam, lin = scratch[2], scratch[7], scratch[8]
    _gradient(x_lin, w_lin, dyn_A, dyn_B, stage_hessian, stage_gradient, r_delta, lm_weight,
              u_prev, slack_linear, e, lam, lin, out[1], nx, nu)


@njit(cache=True, inline="always")
def _gradient(x_lin, w_lin, dyn_A, dyn_B, stage_hessian, stage_gradient, r_delta, lm_weight,
              u_prev, slack_linear, e, lam, lin, f0, nx, nu):
    """:func:`condensed_gradient` on the arrays it reads and writes, the sizes given."""
    n_stages = x_lin.shape[0] - 1
    n_free = w_lin.shape[0]
    nz = nx + nu
    last = n_free - 1
    f0[:] = 0.0
    adjoint, tmp = lam[0], lam[1]
    adjoint[:] = 0.0
    for k in range(n_stages, 0, -1):
        Hk = stage_hessian[k - 1]
        gk = stage_gradient[k - 1]
        col = nu * min(k - 1, last)
        # the stage's linear term Hk ze + gk - Hk zl, with ze = [e_k, 0] (Hk's zeros,
        # which add exact zeros, left out)
        for a in range(nz):
            value = gk[a]
            for b in range(nx):
                h = Hk[a, b]
                if h != 0.0:
                    value += h * (e[k, b] - x_lin[k, b])
            for j in range(nu):
                h = Hk[a, nx + j]
                if h != 0.0:
                    value -= h * w_lin[min(k - 1, last), j]
            lin[a] = value
        # lambda_k = l_k + A_k' lambda_{k+1} (lambda_{N+1} = 0), along rows of A_k
        for p in range(nx):
            tmp[p] = lin[p]
        if k < n_stages:
            for a in range(nx):
                c = adjoint[a]
                for p in range(nx):
                    tmp[p] += c * dyn_A[k, a, p]
        for p in range(nx):
            adjoint[p] = tmp[p]
        # the input applied at stage k - 1: its own weight and B_{k-1}' lambda_k
        for j in range(nu):
            f0[col + j] += lin[nx + j]
        for a in range(nx):
            c = adjoint[a]
            for j in range(nu):
                f0[col + j] += c * dyn_B[k - 1, a, j]
    # Levenberg-Marquardt damping, the first increment from the last applied input, slacks
    for j in range(n_free):
        for i in range(nu):
            f0[nu * j + i] -= 2.0 * lm_weight[i] * w_lin[j, i]
    for i in range(nu):
        f0[i] -= 2.0 * r_delta[i] * u_prev[i]
    for m in range(n_free * nu, f0.shape[0]):
        f0[m] += slack_linear


CONDENSE_BUFFERS = ("f2 f2 f3 f3 f2 f3 f2 f1 f1 f1 f3 f2 f1 f1 f1"  # the stage QP's
                    " f3 f3 f2 f3 f3 f2 f3 f2 f1"  # scratch
                    " f2 f1 f2 f2 f1 f1 f2")  # the condensed QP
"""The buffers of the condensing entry points, for a ``BufferTable``: the stage QP's
x_lin, w_lin, dyn_A, dyn_B, dyn_c, stage_hessian, stage_gradient, r_delta, lm_weight,
u_prev, normals, rhs, rate_step, u_lower, u_upper; the scratch M, G, e, W, Y, WB, D,
lam, lin; the condensed QP's H, f0, F, A, lower0, upper0, Bx."""


_CONDENSE_ID = layout_id(CONDENSE_BUFFERS)


@njit(cache=True, inline="always")
def _tuples(b, slack_quadratic, slack_linear, position_x, position_y, has_rates):
    """The (stage, scratch, out) tuples the inlined bodies read, rebuilt from ``b``."""
    check_layout(b, _CONDENSE_ID)
    stage = (floats2(b, 0), floats2(b, 1), floats3(b, 2), floats3(b, 3), floats2(b, 4),
             floats3(b, 5), floats2(b, 6), floats1(b, 7), floats1(b, 8), floats1(b, 9),
             slack_quadratic, slack_linear, floats3(b, 10), floats2(b, 11), position_x,
             position_y, has_rates, floats1(b, 12), floats1(b, 13), floats1(b, 14))
    scratch = (floats3(b, 15), floats3(b, 16), floats2(b, 17), floats3(b, 18), floats3(b, 19),
               floats2(b, 20), floats3(b, 21), floats2(b, 22), floats1(b, 23))
    out = (floats2(b, 24), floats1(b, 25), floats2(b, 26), floats2(b, 27), floats1(b, 28),
           floats1(b, 29), floats2(b, 30))
    return stage, scratch, out


# The entry points take the buffers as one table (a backend builds it once: its buffers are
# fixed) and the stage QP's scalars: slack_quadratic, slack_linear, position_x, position_y
# and has_rates. Each is one call of an inlined body.


@njit(cache=True)
def condense(buffers, slack_quadratic, slack_linear, position_x, position_y, has_rates,
             gradient=True):
    """Write the condensed QP ``min 1/2 v'Hv + (f0 + F x0)'v, lower <= [v; A v] <= upper``.

    ``buffers`` holds the arrays of :data:`CONDENSE_BUFFERS` (sizes below). ``v = [w, s]``
    when H has room for the slacks (n = Nc nu + N nh): then each soft row carries its
    slack explicitly; with ``v = w`` (n = Nc nu) the soft rows are written without
    slacks, for a solver that prices their violation itself.
    ``lower0``/``upper0`` (n + m,) hold the simple bounds on v, then the general rows
    (rate rows, then soft position rows); the position rows' lower bound still lacks
    ``- Bx x0`` (Bx (N nh, nx)). Scratch: ``e`` (N+1, nx), the free response of the
    linearised dynamics; ``M`` (N+1, nx, nx) and ``G`` (N+1, nx, n_w), the states'
    sensitivities to x0 and w (written only where soft rows read them); ``W`` (2, nx,
    nx), ``Y`` (2, nx, n_w), ``WB`` (nx, nu), ``D`` (Nc, nu, nu), ``lam`` (2, nx) and
    ``lin`` (nz,). See :mod:`rti_mpc.stage_qp` for the QP. ``gradient`` false leaves
    ``f0`` unwritten, for a caller that writes it with :func:`condensed_gradient` once
    the stage gradients are final. The stage Hessians must be symmetric (Gauss-Newton
    Hessians are).

    The Hessian comes from a backward recursion over the stages instead of summing
    ``G_k' Q_k G_k``: with ``W_k = Q_k + A_k' W_{k+1} A_k`` and ``Y_k = Sx_k S_{k-1} +
    A_k' (W_{k+1} B_k S_k + Y_{k+1})`` (``Q``, ``Sx`` the stage Hessian's state and
    state-input blocks, ``S_k`` the selection of the input applied at stage k), the
    cost's Hessian in w collects ``S_{k-1}' R_k S_{k-1} + S_k' B_k' W_{k+1} B_k S_k +
    S_k' B_k' Y_{k+1} + Y_{k+1}' B_k S_k`` and ``F = Y_0'``. That is N nx^2 (nx + n_w)
    operations, not N nx n_w^2; past the control horizon ``Y`` has one input's columns.
    """
    stage, scratch, out = _tuples(buffers, slack_quadratic, slack_linear, position_x,
                                  position_y, has_rates)
    _condense(stage, scratch, out, gradient, stage[0].shape[1], stage[1].shape[1])


@njit(cache=True)
def condensed_gradient(buffers, slack_linear):
    """The condensed linear term ``f0`` from the stage terms and the free response ``e`` of :func:`condense`.

    Apart from :func:`condense` (which calls it) so that a cost whose gradient changed
    after the preparation, and not its Hessian (a tracker's new reference), refreshes
    ``f0`` (n,) alone: ``e`` is still the one :func:`condense` wrote. The stage terms
    ``l_k`` reach the inputs through the adjoint ``lambda_k = l_k + A_k' lambda_{k+1}``:
    ``f0`` collects ``B_{k-1}' lambda_k`` (N nx^2 operations, no sensitivities).
    It reads ``e`` and writes ``lam`` (2, nx), ``lin`` (nz,) and ``f0`` (the buffers of
    :func:`condense`).
    """
    stage, scratch, out = _tuples(buffers, 0.0, slack_linear, 0, 1, False)
    _condensed_gradient(stage, scratch, out, stage[0].shape[1], stage[1].shape[1])


# The built-in models' sizes (the kinematic model's; the Otter's and the REMUS'; the
# supply vessel's) as constants, whose short loops the compiler unrolls: condensing runs
# 1.15-1.25x faster. One entry point per size, so that a process compiles only those
# of the models it uses (each unrolled copy takes about 10 s to compile).


@njit(cache=True)
def _condense_3x3(buffers, slack_quadratic, slack_linear, position_x, position_y, has_rates,
                  gradient=True):
    stage, scratch, out = _tuples(buffers, slack_quadratic, slack_linear, position_x,
                                  position_y, has_rates)
    _condense(stage, scratch, out, gradient, 3, 3)


@njit(cache=True)
def _gradient_3x3(buffers, slack_linear):
    stage, scratch, out = _tuples(buffers, 0.0, slack_linear, 0, 1, False)
    _condensed_gradient(stage, scratch, out, 3, 3)


@njit(cache=True)
def _condense_6x2(buffers, slack_quadratic, slack_linear, position_x, position_y, has_rates,
                  gradient=True):
    stage, scratch, out = _tuples(buffers, slack_quadratic, slack_linear, position_x,
                                  position_y, has_rates)
    _condense(stage, scratch, out, gradient, 6, 2)


@njit(cache=True)
def _gradient_6x2(buffers, slack_linear):
    stage, scratch, out = _tuples(buffers, 0.0, slack_linear, 0, 1, False)
    _condensed_gradient(stage, scratch, out, 6, 2)


@njit(cache=True)
def _condense_6x3(buffers, slack_quadratic, slack_linear, position_x, position_y, has_rates,
                  gradient=True):
    stage, scratch, out = _tuples(buffers, slack_quadratic, slack_linear, position_x,
                                  position_y, has_rates)
    _condense(stage, scratch, out, gradient, 6, 3)


@njit(cache=True)
def _gradient_6x3(buffers, slack_linear):
    stage, scratch, out = _tuples(buffers, 0.0, slack_linear, 0, 1, False)
    _condensed_gradient(stage, scratch, out, 6, 3)


_UNROLLED = {
    (3, 3): (_condense_3x3, _gradient_3x3),
    (6, 2): (_condense_6x2, _gradient_6x2),
    (6, 3): (_condense_6x3, _gradient_6x3),
}


def condensing_kernels(nx: int, nu: int) -> tuple[Any, Any]:
    """:func:`condense` and :func:`condensed_gradient` for a model of ``nx`` states and ``nu`` inputs.

    The same numbers to the bit; for the built-in models' sizes, copies compiled with the
    sizes as constants (faster), otherwise the generic kernels.
    """
    return _UNROLLED.get((int(nx), int(nu)), (condense, condensed_gradient))


@njit(cache=True)
def offset_product(offset, M, x, out):
    """``out = offset + M x`` (M of shape (len(out), len(x)))."""
    for i in range(out.shape[0]):
        value = offset[i]
        for j in range(x.shape[0]):
            value += M[i, j] * x[j]
        out[i] = value


@njit(cache=True)
def condensed_feedback(f0, F, lower0, Bx, x0, first_position_row, f, lower):
    """The measurement's terms: ``f = f0 + F x0`` and the position rows' ``lower -= Bx x0``."""
    nx = x0.shape[0]
    offset_product(f0, F, x0, f)
    lower[:] = lower0
    for r in range(Bx.shape[0]):
        if lower0[first_position_row + r] <= -INF:
            continue
        value = 0.0
        for p in range(nx):
            value += Bx[r, p] * x0[p]
        lower[first_position_row + r] -= value


@njit(cache=True)
def expand_condensed(v, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w_out, slack_out,
                     x_out):
    """Split the solution ``v`` into ``w_out`` (Nc, nu) and ``slack_out`` (N, nh), roll the states out.

    With explicit slacks (``v = [w, s]``) they are read off ``v``; otherwise each is
    the violation of its soft row, ``max(0, lower - A w)``, which is what the slack
    of that row is at the optimum. The states ``x_out`` (N+1, nx) follow the
    linearised dynamics from ``x0`` exactly.
    """
    n_free, nu = w_out.shape
    n_w = n_free * nu
    for j in range(n_free):
        for i in range(nu):
            w_out[j, i] = v[nu * j + i]
    n_stages, n_rows = slack_out.shape
    n_var = v.shape[0]
    first_row = first_position_row - n_var
    for k in range(n_stages):
        for o in range(n_rows):
            if n_var > n_w:
                slack_out[k, o] = v[n_w + k * n_rows + o]
                continue
            r = first_row + k * n_rows + o
            value = 0.0
            for m in range(n_w):
                value += A[r, m] * v[m]
            bound = lower[first_position_row + k * n_rows + o]
            slack_out[k, o] = max(0.0, bound - value) if bound > -INF else 0.0
    linear_rollout(x0, w_out, dyn_A, dyn_B, dyn_c, x_out)


@njit(cache=True, inline="always")
def _add_row_product(A, r, first, block, value):
    """``value`` plus row ``r`` of ``A``, from column ``first`` on, times ``block`` read row-major.

    In nested loops: an index split by division per entry cost the re-planner's guess half
    its time (36 rows of 6). Zeros of the row are skipped (most rows read few inputs).
    """
    m = first
    for j in range(block.shape[0]):
        for q in range(block.shape[1]):
            a = A[r, m]
            if a != 0.0:
                value += a * block[j, q]
            m += 1
    return value


@njit(cache=True)
def guess_active_set(w, slack, A, lower, upper, first_soft, tolerance, sense, rows=True):
    """DAQP's warm start: mark the constraints active at the warm-start point.

    ``sense`` (n + m,) gets 3 (active at the lower bound), 1 (active at the upper
    bound) or 0 per simple bound and general row, from the shifted previous
    solution ``[w, s]`` (``s`` only where the slacks are variables); entries from
    ``first_soft`` on are soft rows and keep DAQP's soft flag (8). DAQP corrects a
    wrong guess itself; a good one saves most iterations. With ``rows`` false only the
    simple bounds' n entries are written (for a solver that reads no more of it: the
    rows' products are most of the guess's time).
    """
    n_free, nu = w.shape
    n_w = n_free * nu
    n_stages, n_rows = slack.shape
    n_var = lower.shape[0] - A.shape[0]
    explicit_slacks = n_var > n_w
    for i in range(n_var + A.shape[0] if rows else n_var):
        if i < n_var:
            if i < n_w:
                value = w[i // nu, i % nu]
            else:
                value = slack[(i - n_w) // n_rows, (i - n_w) % n_rows]
        else:
            r = i - n_var
            value = _add_row_product(A, r, 0, w, 0.0)
            if explicit_slacks:
                value = _add_row_product(A, r, n_w, slack, value)
        flag = 8 if i >= first_soft else 0
        if lower[i] > -INF and value <= lower[i] + tolerance:
            sense[i] = flag | 3
        elif upper[i] < INF and value >= upper[i] - tolerance:
            sense[i] = flag | 1
        else:
            sense[i] = flag


@njit(cache=True)
def condensed_measurement(f0, F, lower0, Bx, x0, first_position_row, f, lower, warm, w, slack, A,
                          upper, first_soft, soft_flag, sense, rows=True):
    """:func:`condensed_feedback`, then the warm start's active set (or none), in one call.

    Cold (``warm`` false), every constraint starts inactive and the soft rows from
    ``first_soft`` on keep ``soft_flag``. With ``rows`` false the general rows' entries
    of ``sense`` are left as they are (see :func:`guess_active_set`).
    """
    condensed_feedback(f0, F, lower0, Bx, x0, first_position_row, f, lower)
    if warm:
        guess_active_set(w, slack, A, lower, upper, first_soft, 1e-9, sense, rows)
    else:
        for i in range(sense.shape[0] if rows else lower.shape[0] - A.shape[0]):
            sense[i] = soft_flag if i >= first_soft else 0


@njit(cache=True)
def expand_finite(v, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w_out, slack_out,
                  x_out):
    """:func:`expand_condensed` if every entry of ``v`` is finite; returns whether it was."""
    for value in v:
        if not math.isfinite(value):
            return False
    expand_condensed(v, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w_out, slack_out,
                     x_out)
    return True


CONDENSED_MEASUREMENT_BUFFERS = "f1 f2 f1 f2 f1 f1 f1 f2 f2 f2 f1 j1"
"""The buffers of :func:`condensed_measurement_bound`: f0, F, lower0, Bx, x0, f, lower, w,
slack, A, upper, sense."""
_CONDENSED_MEASUREMENT_ID = layout_id(CONDENSED_MEASUREMENT_BUFFERS)


@njit(cache=True)
def condensed_measurement_bound(buffers, first_position_row, warm, first_soft, soft_flag):
    """:func:`condensed_measurement` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _CONDENSED_MEASUREMENT_ID)
    b = buffers
    condensed_measurement(floats1(b, 0), floats2(b, 1), floats1(b, 2), floats2(b, 3),
                          floats1(b, 4), first_position_row, floats1(b, 5), floats1(b, 6), warm,
                          floats2(b, 7), floats2(b, 8), floats2(b, 9), floats1(b, 10),
                          first_soft, soft_flag, int32s1(b, 11))


EXPAND_FINITE_BUFFERS = "f1 f3 f3 f2 f2 f1 f2 f2 f2"
"""The buffers of :func:`expand_finite_bound`: x0, dyn_A, dyn_B, dyn_c, A, lower, w_out,
slack_out, x_out."""
_EXPAND_FINITE_ID = layout_id(EXPAND_FINITE_BUFFERS)


@njit(cache=True)
def expand_finite_bound(buffers, v, first_position_row):
    """:func:`expand_finite` of the solution ``v`` on the buffers of a ``BufferTable``.

    ``v`` is an argument of its own: a solver's solution may be a new array each solve.
    """
    check_layout(buffers, _EXPAND_FINITE_ID)
    b = buffers
    return expand_finite(v, floats1(b, 0), floats3(b, 1), floats3(b, 2), floats2(b, 3),
                         floats2(b, 4), floats1(b, 5), first_position_row, floats2(b, 6),
                         floats2(b, 7), floats2(b, 8))


@njit(cache=True)
def scale_condensed(H, A, d, H_out, A_out):
    """The condensed QP's matrices in ``v / d``: ``D H D`` into ``H_out``, ``A D`` into ``A_out``.

    ``d`` (n,) holds the variables' scales. One call for what two NumPy products cost
    twice as much in calls.
    """
    n = d.shape[0]
    for i in range(n):
        for j in range(n):
            H_out[i, j] = H[i, j] * (d[i] * d[j])
    for r in range(A.shape[0]):
        for j in range(n):
            A_out[r, j] = A[r, j] * d[j]


@njit(cache=True)
def scale_measurement(f, lower, upper, d, e, f_out, lower_out, upper_out):
    """The measurement's terms in ``v / d``: ``f d``, and the bounds divided by ``e``.

    ``lower``/``upper`` (n + m,) are the simple bounds on v, then the general rows';
    ``e`` is ``d`` then ones (the rows keep their units). The sparse form's kernels,
    in one call.
    """
    scale_gradient(f, d, f_out)
    scale_bounds(lower, upper, e, lower_out, upper_out)
