"""Kernels that do a phase's bookkeeping in one call.

Each call from Python into numba costs about 0.2 us plus 40-60 ns per array
argument, and a NumPy slice assignment on these small arrays about 0.4 us: as
much as the arithmetic they carry. The steps that run every sample after a solve
(and before it, on the measurement) are therefore gathered here, each one call,
doing exactly what the separate steps did, in the same order (the results are the
same numbers).
"""

from __future__ import annotations

import math

from numba import njit

from .buffers import check_layout, flags1, floats1, floats2, floats3, integers1, layout_id
from .costs import adapt_damping, gauss_newton_value
from .dynamics import clip_inputs, plan_stalls
from .geometry import min_active_clearance

_TWO_PI = 2.0 * math.pi


@njit(cache=True)
def pin_measurement(measured, x0, x_predicted, heading, offset, cold):
    """Copy the measurement into ``x0`` (nx,) with its heading on the prediction's branch.

    The heading (index ``heading``, none if negative) loses ``offset`` [rad] (the
    multiple of 2 pi the core keeps off its numbers); on a cold start ``offset`` is
    first set from the measurement, otherwise the heading moves by whole turns to the
    branch of ``x_predicted[heading]``. Returns the new offset.
    """
    for i in range(x0.shape[0]):
        x0[i] = measured[i]
    if heading < 0:
        return offset
    if cold:
        offset = _TWO_PI * round(x0[heading] / _TWO_PI)
    x0[heading] -= offset
    if not cold:
        turns = round((x0[heading] - x_predicted[heading]) / _TWO_PI)
        if turns != 0:
            x0[heading] -= turns * _TWO_PI
            offset += turns * _TWO_PI
    return offset


@njit(cache=True)
def accept_solution(
    x, w, slack, x0, x_lin, w_lin, stage_hessian, stage_gradient, stage_cost, r_delta, u_prev,
    lm_weight, slack_quadratic, slack_linear, adapt, last_input, last_change, threshold,
    damping, lm_base, u_lower, u_upper, rate_step, bound_slack,
):
    """Accept a solved QP's iterate if its inputs keep their bounds; its objective, else NaN.

    The free inputs ``w`` must lie in their box and their rate band (from ``u_prev``)
    within ``bound_slack`` (nu,) each: an iterative solver's "solved" can be far outside
    where its relative tolerance is dominated by large rows. Outside, NaN is returned
    and nothing is written. Inside, the predicted states start exactly at ``x0`` (an
    iterative solver meets the initial-state rows only to its tolerance) and with
    ``adapt`` the Levenberg-Marquardt weights are adapted to the new first input
    (:func:`~rti_mpc._kernels.costs.adapt_damping`).
    """
    for j in range(w.shape[0]):
        for i in range(w.shape[1]):
            value = w[j, i]
            step = value - (u_prev[i] if j == 0 else w[j - 1, i])
            tolerance = bound_slack[i]
            if (value < u_lower[i] - tolerance or value > u_upper[i] + tolerance
                    or abs(step) > rate_step[i] + tolerance):
                return math.nan
    for i in range(x0.shape[0]):
        x[0, i] = x0[i]
    value = gauss_newton_value(x, w, slack, x_lin, w_lin, stage_hessian, stage_gradient,
                               stage_cost, r_delta, u_prev, lm_weight, slack_quadratic,
                               slack_linear)
    if adapt:
        adapt_damping(w[0], last_input, last_change, threshold, damping, lm_base, lm_weight)
    return value


ACCEPT_SOLUTION_BUFFERS = "f2 f2 f2 f1 f2 f2 f3 f2 f1 f1 f1 f1 f1 f1 f1 f1 f1 f1 f1 f1"
"""The buffers of :func:`accept_solution_bound`: x, w, slack, x0, x_lin, w_lin,
stage_hessian, stage_gradient, r_delta, u_prev, lm_weight, last_input, last_change,
threshold, damping, lm_base, u_lower, u_upper, rate_step, bound_slack."""
_ACCEPT_SOLUTION_ID = layout_id(ACCEPT_SOLUTION_BUFFERS)


PLAN_STALL_BUFFERS = "f2 f2"
"""The buffers of :func:`plan_stalls_bound`: the plan x and the layer's reference."""
_PLAN_STALL_ID = layout_id(PLAN_STALL_BUFFERS)


@njit(cache=True)
def plan_stalls_bound(buffers, position_x, position_y, stage_way, share):
    """:func:`~rti_mpc._kernels.dynamics.plan_stalls` on the buffers of a ``BufferTable``."""
    check_layout(buffers, _PLAN_STALL_ID)
    return plan_stalls(floats2(buffers, 0), floats2(buffers, 1), position_x, position_y,
                       stage_way, share)


@njit(cache=True)
def accept_solution_bound(buffers, stage_cost, slack_quadratic, slack_linear, adapt):
    """:func:`accept_solution` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _ACCEPT_SOLUTION_ID)
    b = buffers
    return accept_solution(
        floats2(b, 0), floats2(b, 1), floats2(b, 2), floats1(b, 3), floats2(b, 4),
        floats2(b, 5), floats3(b, 6), floats2(b, 7), stage_cost, floats1(b, 8),
        floats1(b, 9), floats1(b, 10), slack_quadratic, slack_linear, adapt, floats1(b, 11),
        floats1(b, 12), floats1(b, 13), floats1(b, 14), floats1(b, 15), floats1(b, 16),
        floats1(b, 17), floats1(b, 18), floats1(b, 19),
    )


@njit(cache=True)
def publish_plan(
    x_solution, heading, offset, measured, plan, side_memory, side_chosen, preferred_side,
    encounter_side, encounter_next, position_x, position_y, obs_a, obs_b, obs_radius,
    obs_active,
):
    """The re-planner's output: ``plan`` (N+1, nx) and the clearance [m] of the measurement.

    ``plan`` is the prediction with its headings on the caller's branch (plus
    ``offset``) and row 0 the measurement itself. The sides chosen this sample become
    the remembered ones, obstacles with none taking ``preferred_side`` (0: none), and
    the encounter sides decided this sample (``encounter_next``) the latched ones.
    """
    for o in range(side_memory.shape[0]):
        side = side_chosen[o]
        side_memory[o] = preferred_side if side == 0.0 else side
    for o in range(encounter_side.shape[0]):
        encounter_side[o] = encounter_next[o]
    for k in range(plan.shape[0]):
        for i in range(plan.shape[1]):
            plan[k, i] = x_solution[k, i]
        if heading >= 0:
            plan[k, heading] += offset
    for i in range(plan.shape[1]):
        plan[0, i] = measured[i]
    return min_active_clearance(measured[position_x], measured[position_y], obs_a, obs_b,
                                obs_radius, obs_active)


@njit(cache=True)
def first_input(w, lower, upper, u_prev, rate_step, out):
    """The first free input (w[0]) clipped into the rate band from ``u_prev`` and the box, into ``out``."""
    for i in range(out.shape[0]):
        out[i] = w[0, i]
    clip_inputs(out.reshape((1, out.shape[0])), lower, upper, u_prev, rate_step)


FIRST_INPUT_BUFFERS = "f2 f1 f1 f1 f1 f1"
"""The buffers of :func:`first_input_bound`: w, lower, upper, u_prev, rate_step, out."""
_FIRST_INPUT_ID = layout_id(FIRST_INPUT_BUFFERS)


@njit(cache=True)
def first_input_bound(buffers):
    """:func:`first_input` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _FIRST_INPUT_ID)
    b = buffers
    first_input(floats2(b, 0), floats1(b, 1), floats1(b, 2), floats1(b, 3), floats1(b, 4),
                floats1(b, 5))


@njit(cache=True)
def place_rows(source, rows, cols, out):
    """``out[k, cols[i]] = source[rows[k], i]``: rows of ``source`` into columns of ``out``.

    NumPy's fancy indexing does this with a temporary and ten times the overhead.
    """
    for k in range(out.shape[0]):
        for i in range(cols.shape[0]):
            out[k, cols[i]] = source[rows[k], i]


PLACE_ROWS_BUFFERS = "f2 i1 i1 f2"
"""The buffers of :func:`place_rows_bound`: source, rows, cols, out."""
_PLACE_ROWS_ID = layout_id(PLACE_ROWS_BUFFERS)


@njit(cache=True)
def place_rows_bound(buffers):
    """:func:`place_rows` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _PLACE_ROWS_ID)
    place_rows(floats2(buffers, 0), integers1(buffers, 1), integers1(buffers, 2),
               floats2(buffers, 3))


PUBLISH_PLAN_BUFFERS = "f2 f2 f1 f1 f1 f1 f2 f2 f1 b1"
"""The buffers of :func:`publish_plan_bound`: x_solution, plan, side_memory, side_chosen,
encounter_side, encounter_next, obs_a, obs_b, obs_radius, obs_active."""
_PUBLISH_PLAN_ID = layout_id(PUBLISH_PLAN_BUFFERS)


@njit(cache=True)
def publish_plan_bound(buffers, measured, heading, offset, preferred_side, position_x,
                       position_y):
    """:func:`publish_plan` on the buffers of a ``BufferTable`` and the measurement."""
    check_layout(buffers, _PUBLISH_PLAN_ID)
    b = buffers
    return publish_plan(
        floats2(b, 0), heading, offset, measured, floats2(b, 1), floats1(b, 2), floats1(b, 3),
        preferred_side, floats1(b, 4), floats1(b, 5), position_x, position_y, floats2(b, 6),
        floats2(b, 7), floats1(b, 8), flags1(b, 9),
    )


@njit(cache=True)
def record_progress(history, row, full, x, position_x, position_y, reference):
    """Write the vehicle's and the reference's positions into ``history[row]`` (a ring).

    Returns how far the vehicle and the reference moved [m] since the oldest row and
    how far the reference is ahead now; all three are 0 until the ring is ``full``.
    """
    history[row, 0] = x[position_x]
    history[row, 1] = x[position_y]
    history[row, 2] = reference[position_x]
    history[row, 3] = reference[position_y]
    if not full:
        return 0.0, 0.0, 0.0
    oldest = (row + 1) % history.shape[0]
    moved = math.hypot(history[row, 0] - history[oldest, 0], history[row, 1] - history[oldest, 1])
    reference_moved = math.hypot(history[row, 2] - history[oldest, 2],
                                 history[row, 3] - history[oldest, 3])
    lag = math.hypot(history[row, 2] - history[row, 0], history[row, 3] - history[row, 1])
    return moved, reference_moved, lag


RECORD_PROGRESS_BUFFERS = "f2 f1 f1"
"""The buffers of :func:`record_progress_bound`: history, x, reference."""
_RECORD_PROGRESS_ID = layout_id(RECORD_PROGRESS_BUFFERS)


@njit(cache=True)
def record_progress_bound(buffers, row, full, position_x, position_y):
    """:func:`record_progress` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _RECORD_PROGRESS_ID)
    b = buffers
    return record_progress(floats2(b, 0), row, full, floats1(b, 1), position_x, position_y,
                           floats1(b, 2))


@njit(cache=True)
def sample_plan(plan, lo, hi, w, heading, columns, out):
    """``out[j, columns[c]]`` = the plan's column c interpolated at row j of (lo, hi, w).

    The heading column ``heading`` (-1: none) is interpolated on the shortest arc from
    the ``lo`` row's branch, so the result stays on the plan's branch.
    """
    for j in range(lo.shape[0]):
        a, b, f = lo[j], hi[j], w[j]
        for c in range(columns.shape[0]):
            d = plan[b, c] - plan[a, c]
            if c == heading:
                d -= _TWO_PI * math.floor((d + math.pi) / _TWO_PI)
            out[j, columns[c]] = plan[a, c] + f * d
