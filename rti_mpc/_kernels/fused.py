"""The controller's whole feedback phase in one compiled call (the fused feedback).

The feedback of a :class:`~rti_mpc.Controller` whose two layers solve their QPs with
the dense backend's own kernels is a dozen kernel calls (pin the measurement, solve,
accept, publish the plan, place it in the tracker's reference, refresh the tracker's
gradient, pin, solve, accept, clip, record the progress) with Python between them:
about half its latency is the calls' and the frames' own cost. :func:`controller_feedback`
makes the same calls, in the same order, on the same buffers, from compiled code, so
its numbers are those of the calls made one by one to the bit; the Python around it
(``rti_mpc/fused_feedback.py``) keeps the layers' bookkeeping.

It stops at the first QP its kernel does not solve, whose solution is refused or whose
plan stalls (``SolverSettings.stall_iterations``), and says where (:data:`DONE` ..
:data:`TRACKER_STALLED`): the rest of the phase is then the layers' own Python path
(which hands a failed QP to DAQP, or solves the stalled plan's second QP), continued
from there.

The buffer tables of all the calls are rows of one int64 array (each table's rows
start at ``params[P_TABLES + i]``), so the call unboxes three arrays. The clock is the
processor's cycle counter (:func:`ticks`), which the Python side converts to seconds;
numba has no other clock in compiled code.
"""

from __future__ import annotations

import math

from llvmlite import ir
from numba import njit, typeof, types
from numba.extending import intrinsic

from .box_qp import SOLVED, box_feedback_bound
from .buffers import check_layout, floats1, layout_id
from .condense import condensed_gradient
from .costs import stage_gradient_bound
from .phases import (
    accept_solution_bound,
    first_input_bound,
    pin_measurement,
    place_rows_bound,
    plan_stalls_bound,
    publish_plan_bound,
    record_progress_bound,
)
from .soft_qp import soft_feedback_bound

__all__ = ["controller_feedback", "compile_controller_feedback", "ticks", "now", "PIN_BUFFERS",
           "COPY_BUFFERS", "DONE", "PLANNER_FAILED", "PLANNER_REFUSED", "PLANNER_STALLED",
           "TRACKER_FAILED", "TRACKER_REFUSED", "TRACKER_STALLED"]

PIN_BUFFERS = "f1 f1 f1"
"""The buffers of a layer's pinning: the measurement, the QP's x0 and the predicted
state 0 (whose heading branch the measurement's joins)."""
_PIN_ID = layout_id(PIN_BUFFERS)
COPY_BUFFERS = "f1 f1"
"""The buffers of the final copy: the tracker's clipped input, the controller's."""
_COPY_ID = layout_id(COPY_BUFFERS)

# where the phase stopped
DONE = 0
PLANNER_FAILED = 1  # the re-planner's kernel did not solve its QP (nothing of it written)
PLANNER_REFUSED = 2  # solved, but the acceptance refused the solution
PLANNER_STALLED = 3  # solved and accepted (the damping not adapted), but its plan stalls
TRACKER_FAILED = 4  # the re-planner done; the tracker's gradient refreshed, its QP unsolved
TRACKER_REFUSED = 5
TRACKER_STALLED = 6

# the tables: each layer's pinning, solve, acceptance and stall check (a block each), then
# the rest
LAYER_PIN, LAYER_SOLVE, LAYER_ACCEPT, LAYER_STALL = range(4)
T_PLANNER, T_TRACKER = 0, 4
T_PUBLISH, T_PLACE, T_TRACKER_STAGE, T_TRACKER_GRADIENT, T_FIRST_INPUT, T_PROGRESS, T_COPY = (
    range(8, 15))
TABLES = 15

# params, the constants (the per-call values are the call's scalar arguments): each layer's
# block (its KernelCall's numbers first), then the rest; indices as floats; a stall share
# of 0 checks no stall
(LAYER_SOFT, LAYER_FIRST_POSITION_ROW, LAYER_FIRST_SOFT, LAYER_SLACK_QUADRATIC,
 LAYER_SLACK_LINEAR, LAYER_BUDGET, LAYER_WARM, LAYER_ADAPT, LAYER_HEADING, LAYER_STALL_SHARE,
 LAYER_STAGE_WAY) = range(11)
P_PLANNER, P_TRACKER = 0, 11
P_PREFERRED_SIDE, P_POSITION_X, P_POSITION_Y, P_TABLES = range(22, 26)
P_COUNT = P_TABLES + TABLES + 1  # the table starts, and the end of the last

# out: each layer's outcome (a block each: the cycle counter after its solve last), then
# where the call stopped, the tracker's refreshed stage cost, the clearance, the progress
# and the cycle counter at the start, after the re-planner's part, after the refresh, at
# the end
LAYER_STATUS, LAYER_ITERATIONS, LAYER_OBJECTIVE, LAYER_OFFSET, LAYER_SOLVED_TICKS = range(5)
O_PLANNER, O_TRACKER = 0, 5
(O_STOP, O_TRACKER_STAGE_COST, O_CLEARANCE, O_MOVED, O_REFERENCE_MOVED, O_LAG, O_TICKS_START,
 O_TICKS_PLANNER_DONE, O_TICKS_REFRESHED, O_TICKS_END) = range(10, 20)
O_COUNT = 20


@intrinsic
def ticks(typingctx):
    """The processor's cycle counter (LLVM's ``readcyclecounter``; 0 where it has none)."""
    def codegen(context, builder, signature, args):
        counter = builder.module.declare_intrinsic(
            "llvm.readcyclecounter", fnty=ir.FunctionType(ir.IntType(64), []))
        return builder.call(counter, [])
    return types.int64(), codegen


@njit(cache=True)
def now():  # pragma: no cover - compiled
    """:func:`ticks` from Python: the Python side's calibration against its clock."""
    return ticks()


@njit(cache=True)
def _table(tables, params, i):  # pragma: no cover - compiled
    return tables[int(params[P_TABLES + i]):int(params[P_TABLES + i + 1])]


@njit(cache=True)
def _layer(tables, p, first_table, first_param, out, first_out, offset,
           stage_cost):  # pragma: no cover - compiled
    """A layer's core feedback: pin, solve, check for a stall, accept; its outcome into ``out``.

    Returns ``DONE`` if its solution was accepted, else where it stopped
    (``PLANNER_FAILED``, ``PLANNER_REFUSED`` or ``PLANNER_STALLED``, which the caller
    shifts for the tracker). A stalled plan is accepted without adapting the damping:
    the adaptation is left to the QP the layer's path solves next, as in its SQP loop.
    """
    pin = _table(tables, p, first_table + LAYER_PIN)
    check_layout(pin, _PIN_ID)
    out[first_out + LAYER_OFFSET] = pin_measurement(
        floats1(pin, 0), floats1(pin, 1), floats1(pin, 2), int(p[first_param + LAYER_HEADING]),
        offset, False)
    solve = _table(tables, p, first_table + LAYER_SOLVE)
    warm = p[first_param + LAYER_WARM] != 0.0
    first_position_row = int(p[first_param + LAYER_FIRST_POSITION_ROW])
    quadratic = p[first_param + LAYER_SLACK_QUADRATIC]
    linear = p[first_param + LAYER_SLACK_LINEAR]
    budget = int(p[first_param + LAYER_BUDGET])
    if p[first_param + LAYER_SOFT] != 0.0:
        status, iterations = soft_feedback_bound(
            solve, warm, first_position_row, int(p[first_param + LAYER_FIRST_SOFT]), quadratic,
            linear, budget)
    else:
        status, iterations = box_feedback_bound(solve, warm, first_position_row, budget)
    out[first_out + LAYER_SOLVED_TICKS] = ticks()
    out[first_out + LAYER_STATUS] = status
    out[first_out + LAYER_ITERATIONS] = iterations
    if status != SOLVED:
        return PLANNER_FAILED
    share = p[first_param + LAYER_STALL_SHARE]
    stalled = share > 0.0 and plan_stalls_bound(
        _table(tables, p, first_table + LAYER_STALL), int(p[P_POSITION_X]),
        int(p[P_POSITION_Y]), p[first_param + LAYER_STAGE_WAY], share)
    objective = accept_solution_bound(
        _table(tables, p, first_table + LAYER_ACCEPT), stage_cost, quadratic, linear,
        p[first_param + LAYER_ADAPT] != 0.0 and not stalled)
    out[first_out + LAYER_OBJECTIVE] = objective
    if math.isnan(objective):
        return PLANNER_REFUSED
    return PLANNER_STALLED if stalled else DONE


@njit(cache=True)
def controller_feedback(tables, params, out, planner_offset, tracker_offset, planner_stage_cost,
                        progress_row, progress_full):  # pragma: no cover - compiled
    """The controller's feedback phase (see the module's summary); ``out[O_STOP]`` says where it stopped.

    ``tables`` (rows, 4) int64: the :data:`TABLES` buffer tables stacked; ``params``
    (:data:`P_COUNT`,): the constants (indices as floats); ``out`` (:data:`O_COUNT`,):
    what the Python side reads back. Then the layers' heading offsets [rad], the
    re-planner's stage cost at its linearisation (the tracker's is its refresh's,
    ``O_TRACKER_STAGE_COST``) and the progress ring's row and whether it is full.
    """
    p = params
    out[O_TICKS_START] = ticks()
    stop = _layer(tables, p, T_PLANNER, P_PLANNER, out, O_PLANNER, planner_offset,
                  planner_stage_cost)
    out[O_STOP] = stop
    if stop != DONE:
        return
    px, py = int(p[P_POSITION_X]), int(p[P_POSITION_Y])
    measured = floats1(_table(tables, p, T_PLANNER + LAYER_PIN), 0)
    out[O_CLEARANCE] = publish_plan_bound(
        _table(tables, p, T_PUBLISH), measured, int(p[P_PLANNER + LAYER_HEADING]),
        out[O_PLANNER + LAYER_OFFSET], p[P_PREFERRED_SIDE], px, py)
    out[O_TICKS_PLANNER_DONE] = ticks()
    place_rows_bound(_table(tables, p, T_PLACE))
    stage_cost = stage_gradient_bound(_table(tables, p, T_TRACKER_STAGE),
                                      int(p[P_TRACKER + LAYER_HEADING]))
    out[O_TRACKER_STAGE_COST] = stage_cost
    condensed_gradient(_table(tables, p, T_TRACKER_GRADIENT), p[P_TRACKER + LAYER_SLACK_LINEAR])
    out[O_TICKS_REFRESHED] = ticks()
    stop = _layer(tables, p, T_TRACKER, P_TRACKER, out, O_TRACKER, tracker_offset, stage_cost)
    if stop != DONE:
        out[O_STOP] = stop - PLANNER_FAILED + TRACKER_FAILED
        return
    first_input_bound(_table(tables, p, T_FIRST_INPUT))
    copy = _table(tables, p, T_COPY)
    check_layout(copy, _COPY_ID)
    floats1(copy, 1)[:] = floats1(copy, 0)
    out[O_MOVED], out[O_REFERENCE_MOVED], out[O_LAG] = record_progress_bound(
        _table(tables, p, T_PROGRESS), progress_row, progress_full, px, py)
    out[O_TICKS_END] = ticks()


def compile_controller_feedback(tables, params, out) -> None:
    """Compile (or load from the cache) :func:`controller_feedback` for these arrays, without calling it."""
    controller_feedback.compile((typeof(tables), typeof(params), typeof(out), types.float64,
                                 types.float64, types.float64, types.int64, types.boolean))
