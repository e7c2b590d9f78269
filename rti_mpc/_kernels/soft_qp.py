"""An exact solver for the condensed QP of a layer whose general rows are all soft, in one kernel.

A re-planner without rate limits (the built-ins') condenses to simple bounds on its
free inputs and one clearance row per obstacle and stage, each soft: a violation
``s = max(0, b - a'v)`` costs ``quadratic s^2 + linear s``. With the slacks eliminated,

    min 1/2 v'Hv + f'v + sum_i (quadratic s_i^2 + linear s_i),  s_i = max(0, b_i - a_i'v),
    subject to lower <= v <= upper,

a convex objective, quadratic on each piece between the rows' kinks. A primal active-set
method walks it: each row is inactive (``a'v >= b``, no cost), violated (``a'v <= b``,
its quadratic piece in the model) or held at its kink (``a'v = b``, in the working set
with the bounds held). Each iteration minimises the current piece's model over the
working set (a Cholesky factor of the free block of the piece's Hessian, and the kinks'
rows orthonormalised in its metric), then stops at the first bound or kink in the way,
or, at the minimum, releases the bound or kink whose multiplier has the wrong sign: a
kink's multiplier must lie in ``[0, linear]`` (the penalty's subgradient there); below,
the row goes inactive, above, violated.

It solves what DAQP solves with its soft constraints, exactly in the same sense: the
solution satisfies the optimality conditions of its final working set to rounding (checked
before it returns), each sign judged against the size of the terms its gradient entry
sums. Eliminating the slacks costs conditioning: a violated row adds ``2 quadratic a a'``
to H, and where that exceeds H by 1e8 on a free variable's diagonal (rows or weights far
from H's scale) the factor keeps too little of H to trust; the kernel then says so
(``DEGENERATE``) and DAQP, which keeps the slacks, solves the QP. Run in the feedback's
one kernel call with the measurement's terms and the expansion of the solution, it
replaces DAQP's Python interface in both phases, which costs more than the QP: on the
circle's re-planner 25 us a sample through the interface (its two updates and its solve),
of which DAQP's own solve time is 1.2 us.
"""

from __future__ import annotations

import math

from numba import njit

from .box_qp import (
    _AT_LOWER,
    _FREE,
    _ROUNDING,
    INFEASIBLE,
    MAX_ITER,
    NON_FINITE,
    NOT_CONVEX,
    SOLVED,
    _cholesky_free,
    back_substitute,
    expand_scaled,
    first_bound,
    forward_substitute,
    start_from_guess,
    start_in_box,
    take_step,
)
from .buffers import check_layout, floats1, floats2, floats3, int32s1, integers1, layout_id
from .condense import condensed_measurement, offset_product, scale_measurement
from .geometry import INF

__all__ = ["SOLVED", "INFEASIBLE", "MAX_ITER", "NOT_CONVEX", "NON_FINITE", "DEGENERATE",
           "UNSUPPORTED", "solve_soft_qp", "soft_feedback", "soft_feedback_bound",
           "SOFT_FEEDBACK_BUFFERS"]  # the statuses are the box kernel's and two more

DEGENERATE = -6
"""The working set's rows became dependent to rounding, the violated rows' terms dwarf H,
or the final optimality check failed: the kernel's answer is not trusted and DAQP solves
the QP instead."""
UNSUPPORTED = -7
"""A soft row with a finite upper bound: not the one-sided rows this kernel prices."""

_INACTIVE, _KINK, _VIOLATED = 0, 1, 2
_STATIONARITY = 1e-9  # the final check: free gradient minus the rows' share, of its size
# a row this close to the span of the kinks held (a sine, in the free block's metric) does
# not join them
_DEPENDENT = 1e-10
# kinks held this close to the earlier ones' span are not trusted: smaller than the above,
# as the span and the metric change while bounds and violated rows come and go
_PIVOT = 1e-12
# the largest ratio of the violated rows' 2 quadratic a a' to H, on a free variable's
# diagonal: beyond it the piece's Hessian keeps too little of H (its factor rounds H's share
# off by 1e-16 of the rows' terms), and the step may end far from the minimum with no
# gradient precise enough to tell
_CONDITION = 1e8


@njit(cache=True)
def _piece_gradient(H, f, A, b, quadratic, linear, row_state, v, gradient):
    """The gradient at ``v`` of the model of the current piece (violated rows priced)."""
    n = v.shape[0]
    offset_product(f, H, v, gradient)
    for r in range(b.shape[0]):
        if row_state[r] != _VIOLATED:
            continue
        gap = b[r]
        for j in range(n):
            gap -= A[r, j] * v[j]
        weight = 2.0 * quadratic * gap + linear
        for i in range(n):
            gradient[i] -= weight * A[r, i]


@njit(cache=True)
def _term_sizes(H, f, A, b, quadratic, linear, row_state, v, kinks, n_kinks, mu, size):
    """Per variable, the size of the terms its gradient sums, into ``size`` (n,).

    ``|f_i| + sum_j |H_ij v_j|``, each violated row's ``|a_i| (2 quadratic (|b| + sum_j
    |a_j v_j|) + linear)`` (its gap is a difference of those) and each kink's ``|mu a_i|``:
    what the rounding of the gradient's i-th entry scales with. Per variable, as a
    variable that no violated row reaches keeps a small gradient exact while another's
    is large and rounded (one size for all had let a bound held with the wrong sign pass).
    """
    n = v.shape[0]
    for i in range(n):
        value = abs(f[i])
        for j in range(n):
            value += abs(H[i, j] * v[j])
        size[i] = value
    for r in range(b.shape[0]):
        if row_state[r] != _VIOLATED:
            continue
        reach = abs(b[r])
        for j in range(n):
            reach += abs(A[r, j] * v[j])
        weight = 2.0 * quadratic * reach + linear
        for i in range(n):
            size[i] += abs(A[r, i]) * weight
    for k in range(n_kinks):
        for i in range(n):
            size[i] += abs(mu[k] * A[kinks[k], i])


@njit(cache=True)
def _piece_hessian(H, A, quadratic, row_state, Hm):
    """``H`` plus ``2 quadratic a a'`` of each violated row, into ``Hm``."""
    n = H.shape[0]
    for i in range(n):
        for j in range(n):
            Hm[i, j] = H[i, j]
    for r in range(A.shape[0]):
        if row_state[r] != _VIOLATED:
            continue
        for i in range(n):
            ai = 2.0 * quadratic * A[r, i]
            if ai != 0.0:
                for j in range(n):
                    Hm[i, j] += ai * A[r, j]


@njit(cache=True)
def _orthogonalise(Q, k, n_free, coefficients, y):
    """``y`` less its projection on ``Q``'s first ``k`` (orthonormal) columns; its norm.

    Gram-Schmidt twice (once leaves rounding of the order of the columns' condition),
    the projections' coefficients summed into ``coefficients[:k]``.
    """
    for i in range(k):
        coefficients[i] = 0.0
    for _ in range(2):
        for i in range(k):
            dot = 0.0
            for a in range(n_free):
                dot += Q[a, i] * y[a]
            coefficients[i] += dot
            for a in range(n_free):
                y[a] -= dot * Q[a, i]
    norm = 0.0
    for a in range(n_free):
        norm += y[a] * y[a]
    norm = math.sqrt(norm)
    coefficients[k] = norm
    return norm


@njit(cache=True)
def _depends_on_kinks(A, r, index, n_free, L, Q, n_kinks, y, t):
    """Whether row ``r``'s free part lies in the span of the kinks' (to rounding).

    Such a row is met with equality wherever the kinks are (the clearance rows of one
    obstacle at successive stages nearly are: each stage's position is the last one's
    plus a step, so a few stages' rows span the rest to a few digits): its slope along
    the step is rounding, and holding it as well would make the kinks dependent.
    Measured in the metric of the free block: the sine of the angle between
    ``L^-1 a_F`` and the span of the kinks' (``Q``'s columns); ``y``, ``t`` are scratch.
    """
    if n_kinks == 0:
        return False
    size = forward_substitute(L, index, n_free, A[r], y)
    return _orthogonalise(Q, n_kinks, n_free, t, y) <= _DEPENDENT * size


@njit(cache=True)
def solve_soft_qp(H, f, lower, upper, A, b, quadratic, linear, var_state, row_state, v, Hm,
                  gradient, step, index, kinks, L, Y, S, mu, work, max_iter):
    """The QP above, ``H`` positive definite, ``quadratic > 0``, ``linear >= 0``.

    ``v`` (n,) holds the start on entry (clipped into the box here) and the solution on
    return; ``var_state`` (n,) the bounds held on entry (-1 lower, 1 upper, 0 free, as
    :func:`~rti_mpc._kernels.box_qp.solve_box_qp`) and on return. ``A`` (m, n) and
    ``b`` (m,) are the soft rows ``a'v >= b`` (a row with ``b = -inf`` never binds);
    ``row_state`` (m,) gets each row's final state (0 inactive, 1 at its kink, 2
    violated). The start holds no kink (a kink must hold with equality): each row
    starts inactive or violated as ``v`` puts it. ``Hm``, ``L``, ``Y``, ``S`` (n, n),
    ``gradient``, ``step``, ``mu``, ``work`` (n,), ``index``, ``kinks`` (n,) int64 are
    scratch.

    Returns
    -------
    status, iterations : int, int
        ``SOLVED``; ``INFEASIBLE`` if a lower bound exceeds its upper one (or one is
        NaN); ``NOT_CONVEX`` if a free block of the piece's Hessian is not positive
        definite; ``NON_FINITE`` if a number is not finite; ``DEGENERATE`` if the
        kinks held became dependent, the violated rows' terms dwarf H (above) or the
        final optimality check failed; ``MAX_ITER`` after ``max_iter`` iterations.
    """
    n, m = v.shape[0], b.shape[0]
    status = start_in_box(f, lower, upper, var_state, v)
    if status != SOLVED:
        return status, 0
    for r in range(m):
        if math.isnan(b[r]):
            return NON_FINITE, 0
        value = 0.0
        for j in range(n):
            if not math.isfinite(A[r, j]):
                return NON_FINITE, 0
            value += A[r, j] * v[j]
        row_state[r] = _VIOLATED if b[r] > -INF and value < b[r] else _INACTIVE
    # the kinks held, in the order they were met: each one's pivot below is then the
    # distance from the earlier ones' span that let it in (see _depends_on_kinks)
    n_kinks = 0
    for iteration in range(1, max_iter + 1):
        _piece_hessian(H, A, quadratic, row_state, Hm)
        _piece_gradient(H, f, A, b, quadratic, linear, row_state, v, gradient)
        n_free = _cholesky_free(Hm, var_state, index, L)
        if n_free < 0:
            return NOT_CONVEX, iteration
        for a in range(n_free):
            i = index[a]
            if Hm[i, i] - H[i, i] > _CONDITION * H[i, i]:
                return DEGENERATE, iteration
        if n_kinks > n_free:  # a bound held since: the kinks cannot all hold
            return DEGENERATE, iteration
        # Q R = L^-1 A_KF' (column k: the k-th kink's free part): Q into Y, R into S
        for k in range(n_kinks):
            size = forward_substitute(L, index, n_free, A[kinks[k]], Y[:, k])
            if not _orthogonalise(Y, k, n_free, S[:, k], Y[:, k]) > _PIVOT * size:
                return DEGENERATE, iteration  # dependent to rounding (or NaN)
            for a in range(n_free):
                Y[a, k] /= S[k, k]
        forward_substitute(L, index, n_free, gradient, work)
        # the kinks' multipliers solve R mu = Q' L^-1 g_F, and the step to the working
        # set's minimum is p_F = L^-T (Q Q' - I) L^-1 g_F
        for k in range(n_kinks):
            value = 0.0
            for a in range(n_free):
                value += Y[a, k] * work[a]
            mu[k] = value
        for a in range(n_free):
            value = -work[a]
            for k in range(n_kinks):
                value += Y[a, k] * mu[k]
            step[a] = value
        for i in range(n_kinks - 1, -1, -1):
            value = mu[i]
            for c in range(i + 1, n_kinks):
                value -= S[i, c] * mu[c]
            mu[i] = value / S[i, i]
        back_substitute(L, n_free, step)
        # the first bound or kink in the way, if any
        length, blocking_var = first_bound(index, n_free, step, v, lower, upper)
        blocking_row = -1
        # as many kinks as free variables fix the point: the step is zero, up to rounding
        # that must not reach another row
        for r in range(m if n_kinks < n_free else 0):
            state = row_state[r]
            if state == _KINK or b[r] <= -INF:
                continue
            slope = 0.0
            size = 0.0
            gap = -b[r]
            reach_size = abs(b[r])
            for a in range(n_free):
                term = A[r, index[a]] * step[a]
                slope += term
                size += abs(term)
            for j in range(n):
                term = A[r, j] * v[j]
                gap += term
                reach_size += abs(term)
            # a slope at rounding level, of the step's terms or of the row's own, moves
            # along the kink (or nowhere), not onto it
            if abs(slope) <= 1e-12 * size or abs(slope) <= 1e-15 * reach_size:
                continue
            if state == _INACTIVE and slope < 0.0:
                reach = max(gap, 0.0) / -slope
            elif state == _VIOLATED and slope > 0.0:
                reach = max(-gap, 0.0) / slope
            else:
                continue
            if reach < length and not _depends_on_kinks(A, r, index, n_free, L, Y, n_kinks,
                                                        gradient, work):
                length, blocking_var, blocking_row = reach, -1, r
        take_step(index, n_free, step, length, blocking_var, v, lower, upper, var_state)
        if blocking_var >= 0:
            continue
        if blocking_row >= 0:
            if linear == 0.0:
                # no kink (the penalty's slope is 0 at 0): a breakpoint the step goes
                # through, the row's piece switched (a kink held would be let go next)
                row_state[blocking_row] = (_VIOLATED if row_state[blocking_row] == _INACTIVE
                                           else _INACTIVE)
                continue
            row_state[blocking_row] = _KINK
            kinks[n_kinks] = blocking_row
            n_kinks += 1
            continue
        # at the working set's minimum: the multipliers of the bounds and kinks held, each
        # judged against the size of the terms it balances (the rounding's scale)
        _piece_gradient(H, f, A, b, quadratic, linear, row_state, v, gradient)
        _term_sizes(H, f, A, b, quadratic, linear, row_state, v, kinks, n_kinks, mu, work)
        for i in range(n):
            if not math.isfinite(work[i]):
                return NON_FINITE, iteration
        worst_value = _ROUNDING
        worst_var = -1
        worst_kink = -1
        for k in range(n_kinks):
            # at its kink a row's multiplier lies in the penalty's subgradient [0, linear];
            # its size: that of the terms it balances, per unit of its row
            row_size = 0.0
            balanced = 0.0
            for i in range(n):
                if A[kinks[k], i] != 0.0:
                    row_size = max(row_size, abs(A[kinks[k], i]))
                    balanced = max(balanced, work[i])
            excess = max(-mu[k], mu[k] - linear) / (linear + balanced / row_size + 1e-300)
            if excess > worst_value:
                worst_value, worst_var, worst_kink = excess, -1, k
        for i in range(n):
            if var_state[i] == _FREE or lower[i] == upper[i]:
                continue
            value = gradient[i]
            for k in range(n_kinks):
                value -= mu[k] * A[kinks[k], i]
            # held at the lower bound the cost must not fall as v_i grows; at the upper
            # one, as it shrinks
            wrong = (-value if var_state[i] == _AT_LOWER else value) / (work[i] + 1e-300)
            if wrong > worst_value:
                worst_value, worst_var, worst_kink = wrong, i, -1
        if worst_var >= 0:
            var_state[worst_var] = _FREE
            continue
        if worst_kink >= 0:
            r = kinks[worst_kink]
            row_state[r] = _INACTIVE if mu[worst_kink] < 0.0 else _VIOLATED
            n_kinks -= 1
            for k in range(worst_kink, n_kinks):
                kinks[k] = kinks[k + 1]
            continue
        # optimal on this working set: its stationarity to rounding, or not trusted
        for a in range(n_free):
            i = index[a]
            value = gradient[i]
            for k in range(n_kinks):
                value -= mu[k] * A[kinks[k], i]
            if not abs(value) <= _STATIONARITY * work[i]:
                return DEGENERATE, iteration
        return SOLVED, iteration
    return MAX_ITER, max_iter


@njit(cache=True)
def soft_feedback(f0, F, H, lower0, upper0, Bx, A, A_solved, d, e, x0, warm, first_position_row,
                  first_soft, quadratic, linear, w, slack, dyn_A, dyn_B, dyn_c, x_out, f, lower,
                  sense, f_s, lower_s, upper_s, var_state, row_state, v, Hm, gradient, step,
                  index, kinks, L, Y, S, mu, work, max_iter):
    """The dense backend's feedback for a QP of simple bounds and soft rows, in one call.

    What the DAQP path does, through the same kernels: the measurement's terms and the
    warm start's bounds from the shifted inputs ``w`` (:func:`condensed_measurement`
    into ``f``, ``lower`` and the bounds' entries of ``sense``: the rows' are DAQP's
    alone, which gets them anew if it takes the QP over); the QP in ``v / d``
    (:func:`scale_measurement` into ``f_s``, ``lower_s``, ``upper_s``, with ``e`` the
    bounds' scales: ``d``, then ones for the rows, which keep their units; ``H`` and
    ``A_solved`` are already ``D H D`` and ``A D``, ``d`` ones for none); then
    :func:`solve_soft_qp` on the rows from ``first_soft`` (every general row: the kernel
    takes no hard ones) and the solution expanded into ``w``, ``slack`` and ``x_out``
    (:func:`expand_finite`, with the unscaled ``A``). Returns the status
    (``UNSUPPORTED`` if a soft row has a finite upper bound; ``NON_FINITE`` if the
    solution is not finite, and then nothing is written) and the iterations.
    """
    n = f0.shape[0]
    # the rows' states come from the start itself (solve_soft_qp): the guess is the bounds'
    condensed_measurement(f0, F, lower0, Bx, x0, first_position_row, f, lower, warm, w, slack,
                          A, upper0, first_soft, 8, sense, False)
    scale_measurement(f, lower, upper0, d, e, f_s, lower_s, upper_s)
    for i in range(first_soft, upper_s.shape[0]):
        if upper_s[i] < INF:
            return UNSUPPORTED, 0
    start_from_guess(sense, w, d, var_state, v)
    status, iterations = solve_soft_qp(
        H, f_s, lower_s[:n], upper_s[:n], A_solved, lower_s[first_soft:], quadratic, linear,
        var_state, row_state, v, Hm, gradient, step, index, kinks, L, Y, S, mu, work, max_iter)
    if status != SOLVED:
        return status, iterations
    return expand_scaled(v, d, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w, slack,
                         x_out), iterations


SOFT_FEEDBACK_BUFFERS = ("f1 f2 f2 f1 f1 f2 f2 f2 f1 f1 f1 f2 f2 f3 f3 f2 f2 f1 f1 j1"
                         " f1 f1 f1 i1 i1 f1 f2 f1 f1 i1 i1 f2 f2 f2 f1 f1")
"""The buffers of :func:`soft_feedback_bound`: f0, F, H, lower0, upper0, Bx, A, A_solved,
d, e, x0, w, slack, dyn_A, dyn_B, dyn_c, x_out, f, lower, sense, then the scratch f_s,
lower_s, upper_s, var_state, row_state, v, Hm, gradient, step, index, kinks, L, Y, S,
mu, work."""
_SOFT_FEEDBACK_ID = layout_id(SOFT_FEEDBACK_BUFFERS)


@njit(cache=True)
def soft_feedback_bound(buffers, warm, first_position_row, first_soft, quadratic, linear, max_iter):
    """:func:`soft_feedback` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _SOFT_FEEDBACK_ID)
    b = buffers
    return soft_feedback(
        floats1(b, 0), floats2(b, 1), floats2(b, 2), floats1(b, 3), floats1(b, 4),
        floats2(b, 5), floats2(b, 6), floats2(b, 7), floats1(b, 8), floats1(b, 9),
        floats1(b, 10), warm, first_position_row, first_soft, quadratic, linear, floats2(b, 11),
        floats2(b, 12), floats3(b, 13), floats3(b, 14), floats2(b, 15), floats2(b, 16),
        floats1(b, 17), floats1(b, 18), int32s1(b, 19), floats1(b, 20), floats1(b, 21),
        floats1(b, 22), integers1(b, 23), integers1(b, 24), floats1(b, 25), floats2(b, 26),
        floats1(b, 27), floats1(b, 28), integers1(b, 29), integers1(b, 30), floats2(b, 31),
        floats2(b, 32), floats2(b, 33), floats1(b, 34), floats1(b, 35), max_iter,
    )
