"""An exact solver for the condensed QP of a layer with only simple bounds, inside one kernel.

A layer without rate limits and clearance rows (every tracker of the built-in
scenarios) condenses to ``min 1/2 v'Hv + f'v`` over a box: no general rows. For
that QP a primal active-set method needs nothing but Cholesky factorisations of
``H``'s free block, a few per sample when warm-started from the shifted solution.
Run in the same kernel as the measurement's terms and the expansion of the solution,
it replaces three calls into DAQP's Python interface (its update of H alone cost
8.5 us for the REMUS tracker's 20 variables), and it is exact in the same sense as
DAQP: the solution of the equality-constrained QP on the final active set, whose
multipliers have the right signs.
"""

from __future__ import annotations

import math

from numba import njit

from .buffers import check_layout, floats1, floats2, floats3, int32s1, integers1, layout_id
from .condense import condensed_measurement, expand_finite, offset_product, scale_measurement
from .geometry import INF

SOLVED, INFEASIBLE, MAX_ITER, NOT_CONVEX, NON_FINITE = 1, -1, -4, -5, -9
_AT_LOWER, _FREE, _AT_UPPER = -1, 0, 1
_ROUNDING = 1e-12  # multipliers this small against their terms' size count as zero


@njit(cache=True)
def _cholesky_free(H, state, index, L):
    """Factor ``H[F, F] = L L'`` for the free set F (``state == 0``), listed into ``index``.

    Returns the number of free variables, or -1 if the block is not positive definite.
    """
    n_free = 0
    for i in range(H.shape[0]):
        if state[i] == _FREE:
            index[n_free] = i
            n_free += 1
    for a in range(n_free):
        for b in range(a + 1):
            value = H[index[a], index[b]]
            for c in range(b):
                value -= L[a, c] * L[b, c]
            if a == b:
                if not value > 0.0:  # NaN too
                    return -1
                L[a, a] = math.sqrt(value)
            else:
                L[a, b] = value / L[b, b]
    return n_free


@njit(cache=True)
def start_in_box(f, lower, upper, state, v):
    """Check the box and ``f``, and put the start ``v`` into the box as ``state`` holds it.

    A bound held at infinity is let go, a variable whose bounds are equal is held, and a
    start that is not finite starts from the box's point nearest zero. Returns
    ``SOLVED`` (all is well), ``INFEASIBLE`` or ``NON_FINITE``. (Shared with
    ``soft_qp``, whose cache a change here must renew: touch that file too.)
    """
    for i in range(v.shape[0]):
        if not lower[i] <= upper[i]:
            return INFEASIBLE
        if not math.isfinite(f[i]):
            return NON_FINITE
        if state[i] == _AT_LOWER and lower[i] <= -INF or state[i] == _AT_UPPER and upper[i] >= INF:
            state[i] = _FREE
        if lower[i] == upper[i] and -INF < lower[i] < INF:
            state[i] = _AT_LOWER
        if state[i] == _AT_LOWER:
            v[i] = lower[i]
        elif state[i] == _AT_UPPER:
            v[i] = upper[i]
        else:
            start = v[i] if math.isfinite(v[i]) else 0.0
            v[i] = min(max(start, lower[i]), upper[i])
    return SOLVED


@njit(cache=True)
def forward_substitute(L, index, n_free, y, out):
    """``L x = y_F`` into ``out[:n_free]``, ``y_F`` the entries of ``y`` on the free list ``index``.

    Returns the norm of ``x``.
    """
    norm = 0.0
    for a in range(n_free):
        value = y[index[a]]
        for c in range(a):
            value -= L[a, c] * out[c]
        out[a] = value / L[a, a]
        norm += out[a] * out[a]
    return math.sqrt(norm)


@njit(cache=True)
def back_substitute(L, n_free, y):
    """``L' x = y`` for the first ``n_free`` entries, in place."""
    for a in range(n_free - 1, -1, -1):
        value = y[a]
        for c in range(a + 1, n_free):
            value -= L[c, a] * y[c]
        y[a] = value / L[a, a]


@njit(cache=True)
def first_bound(index, n_free, step, v, lower, upper):
    """The share of ``step`` (on the free list ``index``) ``v`` may go before a bound.

    Returns it (1 for the whole step) and the free variable that meets it there (its
    place in ``index``), -1 for none.
    """
    length = 1.0
    blocking = -1
    for a in range(n_free):
        i, p = index[a], step[a]
        if p < 0.0 and lower[i] > -INF:
            reach = (lower[i] - v[i]) / p
            if reach < length:
                length, blocking = reach, a
        elif p > 0.0 and upper[i] < INF:
            reach = (upper[i] - v[i]) / p
            if reach < length:
                length, blocking = reach, a
    return length, blocking


@njit(cache=True)
def take_step(index, n_free, step, length, blocking, v, lower, upper, state):
    """``v`` moved ``length`` (clipped at 0) of ``step``, the ``blocking`` variable held.

    ``blocking`` is the variable's place in ``index`` (none if negative); it is held at
    the bound it meets there.
    """
    length = max(length, 0.0)
    for a in range(n_free):
        i = index[a]
        # in the box up to rounding already: the clip keeps it there to the last bit
        v[i] = min(max(v[i] + length * step[a], lower[i]), upper[i])
    if blocking >= 0:
        i = index[blocking]
        state[i] = _AT_LOWER if step[blocking] < 0.0 else _AT_UPPER
        v[i] = lower[i] if state[i] == _AT_LOWER else upper[i]


@njit(cache=True)
def solve_box_qp(H, f, lower, upper, state, v, gradient, step, index, L, max_iter):
    """``min 1/2 v'Hv + f'v`` subject to ``lower <= v <= upper``, H positive definite.

    A primal active-set method. ``v`` (n,) holds the start on entry (clipped into the
    box here) and the solution on return; ``state`` (n,) the working set on entry
    (-1: held at its lower bound, 1: at its upper bound, 0: free; a bound that is
    infinite is never held) and the final active set on return. Each iteration
    minimises over the free variables with the others held (a Cholesky factorisation
    of their block of H), then either stops at the first bound in the way (which joins
    the working set) or, at the minimum, frees the held variable whose multiplier has
    the wrong sign (the most negative, relative to the size of the terms it sums),
    until none has. ``gradient``, ``step`` (n,), ``index`` (n,) int64 and ``L`` (n, n)
    are scratch.

    A variable whose bounds are equal is held throughout; a start that is not finite
    starts from the box's point nearest zero.

    Returns
    -------
    status, iterations : int, int
        ``SOLVED``; ``INFEASIBLE`` if a lower bound exceeds its upper one (or one is
        NaN); ``NOT_CONVEX`` if a free block of H is not positive definite;
        ``NON_FINITE`` if ``f`` or a multiplier is not finite; ``MAX_ITER`` after
        ``max_iter`` iterations.
    """
    n = v.shape[0]
    status = start_in_box(f, lower, upper, state, v)
    if status != SOLVED:
        return status, 0
    for iteration in range(1, max_iter + 1):
        offset_product(f, H, v, gradient)
        n_free = _cholesky_free(H, state, index, L)
        if n_free < 0:
            return NOT_CONVEX, iteration
        # the step to the minimum over the free variables: L L' p = -g (on F); the sign
        # after the solve, exactly as before it (rounding is symmetric)
        forward_substitute(L, index, n_free, gradient, step)
        for a in range(n_free):
            step[a] = -step[a]
        back_substitute(L, n_free, step)
        length, blocking = first_bound(index, n_free, step, v, lower, upper)
        take_step(index, n_free, step, length, blocking, v, lower, upper, state)
        if blocking >= 0:
            continue
        # at the minimum on this working set: the held variables' multipliers
        worst = -1
        worst_value = 0.0
        for i in range(n):
            if state[i] == _FREE or lower[i] == upper[i]:  # held for good (finite: above)
                continue
            value = f[i]
            size = abs(f[i])
            for j in range(n):
                term = H[i, j] * v[j]
                value += term
                size += abs(term)
            # held at the lower bound, the cost must not fall with v_i (g_i >= 0); at
            # the upper bound it must not fall as v_i shrinks (g_i <= 0)
            signed = value if state[i] == _AT_LOWER else -value
            relative = signed / (size + 1e-300)
            if not math.isfinite(relative):  # NaN or inf in H: no sign to trust
                return NON_FINITE, iteration
            if relative < -_ROUNDING and relative < worst_value:
                worst, worst_value = i, relative
        if worst < 0:
            return SOLVED, iteration
        state[worst] = _FREE
    return MAX_ITER, max_iter


@njit(cache=True)
def box_feedback(f0, F, H, lower0, upper0, Bx, A, d, x0, warm, first_position_row, w, slack,
                 dyn_A, dyn_B, dyn_c, x_out, f, lower, sense, f_s, lower_s, upper_s, state, v,
                 gradient, step, index, L, max_iter):
    """The dense backend's feedback for a QP with only simple bounds, in one call.

    What the DAQP path does, through the same kernels: the measurement's terms and the
    warm start's active set from the shifted inputs ``w`` (:func:`condensed_measurement`
    into ``f``, ``lower``, ``sense``; none held with ``warm`` false); the QP in ``v / d``
    (:func:`scale_measurement` into ``f_s``, ``lower_s``, ``upper_s``; ``H`` is already
    ``D H D``, ``d`` (n,) the variables' scales, ones for none); then
    :func:`solve_box_qp` and the solution expanded into ``w``, ``slack`` and ``x_out``
    (:func:`expand_finite`). ``A`` and ``Bx`` have no rows (no general rows: that is
    what makes the QP a box). ``state``, ``v``, ``gradient``, ``step``, ``index``, ``L``
    are the solver's scratch. Returns the status (``NON_FINITE`` if the solution is not
    finite, and then nothing is written) and the iterations.
    """
    n = f0.shape[0]
    condensed_measurement(f0, F, lower0, Bx, x0, first_position_row, f, lower, warm, w, slack,
                          A, upper0, n, 0, sense)
    scale_measurement(f, lower, upper0, d, d, f_s, lower_s, upper_s)
    start_from_guess(sense, w, d, state, v)
    status, iterations = solve_box_qp(H, f_s, lower_s, upper_s, state, v, gradient, step,
                                      index, L, max_iter)
    if status != SOLVED:
        return status, iterations
    return expand_scaled(v, d, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w, slack,
                         x_out), iterations


@njit(cache=True)
def start_from_guess(sense, w, d, state, v):
    """The warm start: the bounds held that DAQP's guess marks (``sense``), ``v = w / d``."""
    for i in range(v.shape[0]):
        # DAQP's flags: bit 0 active, bit 1 at the lower bound
        active, at_lower = (sense[i] & 1) != 0, (sense[i] & 2) != 0
        state[i] = (_AT_LOWER if at_lower else _AT_UPPER) if active else _FREE
        v[i] = w[i // w.shape[1], i % w.shape[1]] / d[i]


@njit(cache=True)
def expand_scaled(v, d, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w, slack, x_out):
    """The solution ``v`` in its units (times ``d``), expanded (:func:`expand_finite`).

    Returns ``SOLVED``, or ``NON_FINITE`` if it is not finite (and then nothing is written).
    """
    for i in range(v.shape[0]):
        v[i] *= d[i]
    if not expand_finite(v, x0, dyn_A, dyn_B, dyn_c, A, lower, first_position_row, w, slack,
                         x_out):
        return NON_FINITE
    return SOLVED


BOX_FEEDBACK_BUFFERS = ("f1 f2 f2 f1 f1 f2 f2 f1 f1 f2 f2 f3 f3 f2 f2 f1 f1 j1"
                        " f1 f1 f1 i1 f1 f1 f1 i1 f2")
"""The buffers of :func:`box_feedback_bound`: f0, F, H, lower0, upper0, Bx, A, d, x0, w,
slack, dyn_A, dyn_B, dyn_c, x_out, f, lower, sense, then the scratch f_s, lower_s,
upper_s, state, v, gradient, step, index, L."""
_BOX_FEEDBACK_ID = layout_id(BOX_FEEDBACK_BUFFERS)


@njit(cache=True)
def box_feedback_bound(buffers, warm, first_position_row, max_iter):
    """:func:`box_feedback` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _BOX_FEEDBACK_ID)
    b = buffers
    return box_feedback(
        floats1(b, 0), floats2(b, 1), floats2(b, 2), floats1(b, 3), floats1(b, 4),
        floats2(b, 5), floats2(b, 6), floats1(b, 7), floats1(b, 8), warm, first_position_row,
        floats2(b, 9), floats2(b, 10), floats3(b, 11), floats3(b, 12), floats2(b, 13),
        floats2(b, 14), floats1(b, 15), floats1(b, 16), int32s1(b, 17), floats1(b, 18),
        floats1(b, 19), floats1(b, 20), integers1(b, 21), floats1(b, 22), floats1(b, 23),
        floats1(b, 24), integers1(b, 25), floats2(b, 26), max_iter,
    )
