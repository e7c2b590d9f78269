"""Kernels that condense a stage QP onto its free inputs and slacks (the dense backend's form).

The states are eliminated through the linearised dynamics,
``x_k = M_k x0 + G_k w + e_k``, so the QP keeps ``v = [w, s]`` (Nc nu + N nh
numbers). Everything that does not need the measurement ``x0`` is computed in
:func:`condense`; :func:`condensed_feedback` adds the ``x0`` terms (two small
matrix-vector products), and :func:`expand_condensed` rebuilds the states.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .dynamics import linear_rollout
from .geometry import INF


@njit(cache=True, inline="always")
def active(k, nu, n_free):
    """Columns of the free inputs that x_k depends on: those applied before stage k."""
    return nu * min(k, n_free)


@njit(cache=True, inline="always")
def _three(rows, count, t):
    """Entries t, t + 1, t + 2 of ``rows[:count]`` and whether the last two exist.

    A missing entry repeats entry t (its term then gets a zero coefficient).
    """
    r0 = rows[t]
    r1 = rows[t + 1] if t + 1 < count else r0
    r2 = rows[t + 2] if t + 2 < count else r0
    return r0, r1, r2, t + 1 < count, t + 2 < count


@njit(cache=True, inline="always")
def _add_three_rows(out, row, width, src, c0, r0, c1, r1, c2, r2):
    """``out[row, :width] += c0 src[r0] + c1 src[r1] + c2 src[r2]``, the terms added one by one.

    Three row updates in one pass over ``out``, in a loop the compiler vectorises:
    each entry gets the same three additions in the same order as in three passes,
    so the same number. A padding term ``0 * src`` adds an exact zero.
    """
    for m in range(width):
        out[row, m] = out[row, m] + c0 * src[r0, m] + c1 * src[r1, m] + c2 * src[r2, m]


@njit(cache=True)
def condense(
    x_lin, w_lin, dyn_A, dyn_B, dyn_c, stage_hessian, stage_gradient,
    r_delta, lm_weight, u_prev, slack_quadratic, slack_linear, normals, rhs,
    position_x, position_y, has_rates, rate_step, u_lower, u_upper,
    M, G, e, T, HM, lin, H, f0, F, A, lower0, upper0, Bx, gradient=True,
):
    """Write the condensed QP ``min 1/2 v'Hv + (f0 + F x0)'v, lower <= [v; A v] <= upper``.

    ``v = [w, s]`` when H has room for the slacks (n = Nc nu + N nh): then each soft
    row carries its slack explicitly; with ``v = w`` (n = Nc nu) the soft rows are
    written without slacks, for a solver that prices their violation itself.
    ``lower0``/``upper0`` (n + m,) hold the simple bounds on v, then the general rows
    (rate rows, then soft position rows); the position rows' lower bound still lacks
    ``- Bx x0`` (Bx (N nh, nx)). ``M`` (N+1, nx, nx), ``G`` (N+1, nx, n_w), ``e``
    (N+1, nx), ``T`` (nz, n_w), ``HM`` (nz, nx) and ``lin`` (nz,) are scratch. See
    :mod:`rti_mpc.stage_qp` for the QP. ``gradient`` false leaves ``f0`` unwritten, for
    a caller that writes it with :func:`condensed_gradient` once the stage gradients
    are final.
    """
    n_stages = x_lin.shape[0] - 1
    nx = x_lin.shape[1]
    nu = w_lin.shape[1]
    nz = nx + nu
    n_free = w_lin.shape[0]
    last = n_free - 1
    n_w = n_free * nu
    n_rows = rhs.shape[1]
    n_var = H.shape[0]
    H[:, :] = 0.0
    F[:, :] = 0.0
    A[:, :] = 0.0
    # state sensitivities: M_{k+1} = A_k M_k, G_{k+1} = A_k G_k + B_k S_k, e_{k+1} = A_k e_k + c_k
    M[0, :, :] = 0.0
    G[0, :, :] = 0.0
    e[0, :] = 0.0
    for i in range(nx):
        M[0, i, i] = 1.0
    rows = np.empty(nx, dtype=np.int64)  # non-zero columns of a row of A_k, weighted states
    for k in range(n_stages):
        col = nu * min(k, last)
        # x_k depends on the inputs applied before stage k only: columns from
        # active(k) on are zero (so are their products, which are not formed)
        n_act = active(k, nu, n_free)
        M_k, G_k, M_next, G_next = M[k], G[k], M[k + 1], G[k + 1]
        for i in range(nx):
            value = dyn_c[k, i]
            for j in range(nx):
                value += dyn_A[k, i, j] * e[k, j]
            e[k + 1, i] = value
            # rows i of A_k M_k and A_k G_k: the rows of M_k and G_k times the non-zeros of
            # row i of A_k, three at a time, in order (each entry is the dot product's
            # sum less its exact zeros: the same number, with vectorised loops)
            count = 0
            for j in range(nx):
                if dyn_A[k, i, j] != 0.0:
                    rows[count] = j
                    count += 1
            for m in range(nx):
                M_next[i, m] = 0.0
            for m in range(n_w):
                G_next[i, m] = 0.0
            for t in range(0, count, 3):
                r0, r1, r2, has1, has2 = _three(rows, count, t)
                c0 = dyn_A[k, i, r0]
                c1 = dyn_A[k, i, r1] if has1 else 0.0
                c2 = dyn_A[k, i, r2] if has2 else 0.0
                _add_three_rows(M_next, i, nx, M_k, c0, r0, c1, r1, c2, r2)
                _add_three_rows(G_next, i, n_act, G_k, c0, r0, c1, r1, c2, r2)
            for j in range(nu):
                G_next[i, col + j] += dyn_B[k, i, j]
    # stage costs over z_k = [x_k, u_{k-1}] = Zx x0 + Zw w + ze, in absolute variables
    for k in range(1, n_stages + 1):
        Hk = stage_hessian[k - 1]
        col = nu * min(k - 1, last)
        # T = Hk Zw (nz, n_w): Zw = [G_k; selection of w_{k-1}], and HM = Hk Zx (nz, nx):
        # Zx = [M_k; 0]; the tracker's Hk is diagonal, so its zeros are skipped (adding
        # their products would add exact zeros: the sums are the same numbers)
        n_act = active(k, nu, n_free)
        for a in range(nz):  # the columns from n_act on are not read
            for m in range(n_act):
                T[a, m] = 0.0
            for p in range(nx):
                HM[a, p] = 0.0
        for a in range(nz):
            for b in range(nx):
                h = Hk[a, b]
                if h == 0.0:
                    continue
                for m in range(n_act):
                    T[a, m] += h * G[k, b, m]
                for p in range(nx):
                    HM[a, p] += h * M[k, b, p]
            for j in range(nu):
                T[a, col + j] += Hk[a, nx + j]
        # H += Zw' T, F += Zw' HM: the state rows of Zw are G_k (rows of an unweighted
        # state, zero in T and HM, are skipped; the weighted ones are taken three at a
        # time, in order: the same sums as one at a time) ...
        count = 0
        for b in range(nx):
            for a in range(nz):
                if Hk[b, a] != 0.0:
                    rows[count] = b
                    count += 1
                    break
        for t in range(0, count, 3):
            r0, r1, r2, has1, has2 = _three(rows, count, t)
            for m in range(n_act):
                c0 = G[k, r0, m]
                c1 = G[k, r1, m] if has1 else 0.0
                c2 = G[k, r2, m] if has2 else 0.0
                _add_three_rows(H, m, n_act, T, c0, r0, c1, r1, c2, r2)
                _add_three_rows(F, m, nx, HM, c0, r0, c1, r1, c2, r2)
        # ... and its input rows select w_{k-1}
        for j in range(nu):
            m = col + j
            for m2 in range(n_act):
                H[m, m2] += T[nx + j, m2]
            for p in range(nx):
                F[m, p] += HM[nx + j, p]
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
        condensed_gradient(x_lin, w_lin, stage_hessian, stage_gradient, r_delta, lm_weight,
                           u_prev, slack_linear, G, e, lin, f0)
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


@njit(cache=True)
def condensed_gradient(x_lin, w_lin, stage_hessian, stage_gradient, r_delta, lm_weight, u_prev,
                       slack_linear, G, e, lin, f0):
    """The condensed linear term ``f0`` from the stage terms and the sensitivities of :func:`condense`.

    Apart from :func:`condense` (which calls it) so that a cost whose gradient changed
    after the preparation, and not its Hessian (a tracker's new reference), refreshes
    ``f0`` (n,) alone: ``G`` and ``e`` are still those :func:`condense` wrote.
    ``lin`` (nz,) is scratch.
    """
    n_stages = x_lin.shape[0] - 1
    nx = x_lin.shape[1]
    n_free, nu = w_lin.shape
    nz = nx + nu
    last = n_free - 1
    f0[:] = 0.0
    for k in range(1, n_stages + 1):
        Hk = stage_hessian[k - 1]
        gk = stage_gradient[k - 1]
        col = nu * min(k - 1, last)
        # the stage's linear term Hk ze + gk - Hk zl, with ze = [e_k, 0] (Hk's zeros,
        # which add exact zeros, left out) ...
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
        # ... through Zw: its state rows are G_k, its input rows select w_{k-1} (no test
        # on G's zeros: they add exact zeros, and the loop vectorises without the test)
        for b in range(nx):
            lb = lin[b]
            if lb == 0.0:  # an unweighted state
                continue
            for m in range(active(k, nu, n_free)):
                f0[m] += G[k, b, m] * lb
        for j in range(nu):
            f0[col + j] += lin[nx + j]
    # Levenberg-Marquardt damping, the first increment from the last applied input, slacks
    for j in range(n_free):
        for i in range(nu):
            f0[nu * j + i] -= 2.0 * lm_weight[i] * w_lin[j, i]
    for i in range(nu):
        f0[i] -= 2.0 * r_delta[i] * u_prev[i]
    for m in range(n_free * nu, f0.shape[0]):
        f0[m] += slack_linear


@njit(cache=True)
def condensed_feedback(f0, F, lower0, Bx, x0, first_position_row, f, lower):
    """The measurement's terms: ``f = f0 + F x0`` and the position rows' ``lower -= Bx x0``."""
    n = f0.shape[0]
    nx = x0.shape[0]
    for m in range(n):
        value = f0[m]
        for p in range(nx):
            value += F[m, p] * x0[p]
        f[m] = value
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


@njit(cache=True)
def guess_active_set(w, slack, A, lower, upper, first_soft, tolerance, sense):
    """DAQP's warm start: mark the constraints active at the warm-start point.

    ``sense`` (n + m,) gets 3 (active at the lower bound), 1 (active at the upper
    bound) or 0 per simple bound and general row, from the shifted previous
    solution ``[w, s]`` (``s`` only where the slacks are variables); entries from
    ``first_soft`` on are soft rows and keep DAQP's soft flag (8). DAQP corrects a
    wrong guess itself; a good one saves most iterations.
    """
    n_free, nu = w.shape
    n_w = n_free * nu
    n_stages, n_rows = slack.shape
    n_var = lower.shape[0] - A.shape[0]
    for i in range(n_var + A.shape[0]):
        if i < n_var:
            if i < n_w:
                value = w[i // nu, i % nu]
            else:
                value = slack[(i - n_w) // n_rows, (i - n_w) % n_rows]
        else:
            value = 0.0
            r = i - n_var
            for m in range(n_var):
                a = A[r, m]
                if a != 0.0:
                    value += a * (w[m // nu, m % nu] if m < n_w
                                  else slack[(m - n_w) // n_rows, (m - n_w) % n_rows])
        flag = 8 if i >= first_soft else 0
        if lower[i] > -INF and value <= lower[i] + tolerance:
            sense[i] = flag | 3
        elif upper[i] < INF and value >= upper[i] - tolerance:
            sense[i] = flag | 1
        else:
            sense[i] = flag


@njit(cache=True)
def condensed_measurement(f0, F, lower0, Bx, x0, first_position_row, f, lower, warm, w, slack, A,
                          upper, first_soft, soft_flag, sense):
    """:func:`condensed_feedback`, then the warm start's active set (or none), in one call.

    Cold (``warm`` false), every constraint starts inactive and the soft rows from
    ``first_soft`` on keep ``soft_flag``.
    """
    condensed_feedback(f0, F, lower0, Bx, x0, first_position_row, f, lower)
    if warm:
        guess_active_set(w, slack, A, lower, upper, first_soft, 1e-9, sense)
    else:
        for i in range(sense.shape[0]):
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
