"""Kernels that evaluate a model over the horizon, and the iterate's shift and clip.

The model's functions arrive as their entry points, ``functions`` (int64 (6,),
``Model.kernel_functions``; see :mod:`rti_mpc.models.functions`), which keeps these
kernels cached and cheap to call for any model. The input applied at stage ``k`` is
``w[min(k, Nc-1)]``.
"""

from __future__ import annotations

import math

from numba import njit, types
from numba.core import cgutils
from numba.extending import intrinsic

from ..models.functions import DYNAMICS_TYPE, JACOBIANS_TYPE, LINEARISATION_TYPE
from .buffers import check_layout, floats1, floats2, floats3, integers1, layout_id
from .geometry import wrap_angle

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------- the model's functions
# Decoded here, beside every kernel that inlines them, from the layout
# rti_mpc.models.functions writes (a change of it edits both files; see there).


def _function_from(function_type):
    @intrinsic
    def build(typingctx, c_address, jit_address):
        """The first-class function value with these entry points (no Python object)."""
        def codegen(context, builder, signature, args):
            value = cgutils.create_struct_proxy(function_type)(context, builder)
            pointer = context.get_value_type(types.voidptr)
            value.c_addr = builder.inttoptr(args[0], pointer)
            # calls go through the numba entry point, which is never null here, so the
            # Python object (used only without one, or to box the value) is not needed
            value.py_addr = cgutils.get_null_value(pointer)
            value.jit_addr = builder.inttoptr(args[1], pointer)
            return value._getvalue()

        return function_type(types.int64, types.int64), codegen

    return build


_dynamics_from = _function_from(DYNAMICS_TYPE)
_jacobians_from = _function_from(JACOBIANS_TYPE)
_linearisation_from = _function_from(LINEARISATION_TYPE)


@njit(cache=True, inline="always")
def _dynamics_of(functions):  # pragma: no cover - compiled
    return _dynamics_from(functions[0], functions[1])


@njit(cache=True, inline="always")
def _jacobians_of(functions):  # pragma: no cover - compiled
    return _jacobians_from(functions[2], functions[3])


@njit(cache=True, inline="always")
def _linearisation_of(functions):  # pragma: no cover - compiled
    """Call the result only where :func:`_has_linearisation` says there is one."""
    return _linearisation_from(functions[4], functions[5])


@njit(cache=True, inline="always")
def _has_linearisation(functions):  # pragma: no cover - compiled
    return functions[5] != 0


# --------------------------------------------------------------------- the kernels


@njit(cache=True)
def linearise_dynamics(functions, x_lin, w_lin, h, A, B, c, x_next):
    """``x_{k+1} ~ A[k] x_k + B[k] u_k + c[k]`` around (x_lin[k], u_k), k = 0..N-1.

    Writes A (N, nx, nx), B (N, nx, nu) and c (N, nx); ``x_next`` (nx,) is scratch.
    """
    _linearise(functions, x_lin, w_lin, h, A, B, c, x_next)


@njit(cache=True)
def _linearise(functions, x_lin, w_lin, h, A, B, c, x_next):
    n_stages = x_lin.shape[0] - 1
    nx = x_lin.shape[1]
    nu = w_lin.shape[1]
    last = w_lin.shape[0] - 1
    f = _dynamics_of(functions)
    jac = _jacobians_of(functions)
    both = _linearisation_of(functions)
    fused = _has_linearisation(functions)
    for k in range(n_stages):
        u = w_lin[min(k, last)]
        x = x_lin[k]
        if fused:
            both(x, u, h, x_next, A[k], B[k])
        else:
            jac(x, u, h, A[k], B[k])
            f(x, u, h, x_next)
        for i in range(nx):
            value = x_next[i]
            for j in range(nx):
                value -= A[k, i, j] * x[j]
            for j in range(nu):
                value -= B[k, i, j] * u[j]
            c[k, i] = value


@njit(cache=True)
def shift_and_linearise(functions, z, x_view, w_view, slack_offset, n_slack_stages,
                        slack_per_stage, h, heading, A, B, c, x_next, z_lin):
    """The preparation phase's model work in one call: shift, heading branch, linearise.

    Shifts the primal iterate (:func:`_shift`), moves the predicted headings
    (state ``heading``, -1 for none) to the branch nearest zero, linearises the model
    there (:func:`linearise_dynamics`) and copies the iterate into ``z_lin``. Returns
    the whole turns subtracted from the headings.
    """
    f = _dynamics_of(functions)
    _shift(f, z, x_view, w_view, slack_offset, n_slack_stages, slack_per_stage, h)
    turns = 0.0
    if heading >= 0:
        turns = float(round(x_view[0, heading] / _TWO_PI))
        if turns != 0.0:
            for k in range(x_view.shape[0]):
                x_view[k, heading] -= turns * _TWO_PI
    _linearise(functions, x_view, w_view, h, A, B, c, x_next)
    z_lin[:] = z
    return turns


SHIFT_AND_LINEARISE_BUFFERS = "i1 f1 f2 f2 f3 f3 f2 f1 f1"
"""The buffers of :func:`shift_and_linearise_bound`: functions, z, x_view, w_view, A, B,
c, x_next, z_lin."""
_SHIFT_AND_LINEARISE_ID = layout_id(SHIFT_AND_LINEARISE_BUFFERS)


@njit(cache=True)
def shift_and_linearise_bound(buffers, slack_offset, n_slack_stages, slack_per_stage, h,
                              heading):
    """:func:`shift_and_linearise` on the buffers of a ``BufferTable`` (see ``buffers``)."""
    check_layout(buffers, _SHIFT_AND_LINEARISE_ID)
    b = buffers
    return shift_and_linearise(
        integers1(b, 0), floats1(b, 1), floats2(b, 2), floats2(b, 3), slack_offset,
        n_slack_stages, slack_per_stage, h, heading, floats3(b, 4), floats3(b, 5),
        floats2(b, 6), floats1(b, 7), floats1(b, 8),
    )


@njit(cache=True)
def rollout(functions, x0, w, h, d, out):
    """States from ``x0`` under the held inputs ``w`` (Nc, nu), into ``out`` (N+1, nx).

    Each step is ``f(x, u) + d``, ``d`` (nx,) a constant disturbance (zeros for the
    model alone: adding 0.0 leaves every number as it is).
    """
    f = _dynamics_of(functions)
    n_stages = out.shape[0] - 1
    last = w.shape[0] - 1
    out[0, :] = x0
    for k in range(n_stages):
        f(out[k], w[min(k, last)], h, out[k + 1])
        for i in range(out.shape[1]):
            out[k + 1, i] += d[i]


@njit(cache=True)
def linear_rollout(x0, w, A, B, c, out):
    """States of the linearised dynamics from ``x0`` under ``w``, into ``out`` (N+1, nx)."""
    n_stages = out.shape[0] - 1
    nx = out.shape[1]
    nu = w.shape[1]
    last = w.shape[0] - 1
    out[0, :] = x0
    for k in range(n_stages):
        u = w[min(k, last)]
        for i in range(nx):
            value = c[k, i]
            for j in range(nx):
                value += A[k, i, j] * out[k, j]
            for j in range(nu):
                value += B[k, i, j] * u[j]
            out[k + 1, i] = value


@njit(cache=True)
def _shift(f, z, x_view, w_view, slack_offset, n_slack_stages, slack_per_stage, h):
    """Shift a primal iterate one sample forward, in place.

    ``x_view`` (N+1, nx) and ``w_view`` (Nc, nu) are views into ``z``; the last
    state is extrapolated with the held input ``f`` steps, the last free input is kept.
    """
    n_stages = x_view.shape[0] - 1
    last = w_view.shape[0] - 1
    for k in range(n_stages):
        x_view[k, :] = x_view[k + 1, :]
    if n_stages >= 1:
        f(x_view[n_stages - 1], w_view[last], h, x_view[n_stages])
    for j in range(last):
        w_view[j, :] = w_view[j + 1, :]
    shift_block(z, slack_offset, n_slack_stages, slack_per_stage)


@njit(cache=True, inline="always")
def shift_block(vec, start, n_stages, per_stage):
    """Move ``n_stages`` stage blocks of ``per_stage`` entries one stage down; keep the last."""
    for i in range(start, start + (n_stages - 1) * per_stage):
        vec[i] = vec[i + per_stage]


@njit(cache=True)
def shift_duals(y, block_starts, block_stages, block_widths):
    """Shift every stage-structured block of a dual vector one stage down."""
    for b in range(block_starts.shape[0]):
        if block_stages[b] > 1:
            shift_block(y, block_starts[b], block_stages[b], block_widths[b])


@njit(cache=True)
def clip_inputs(w, lower, upper, u_prev, rate_step):
    """Clip inputs (n, nu) in place into the rate band of their predecessor, then the box.

    Row 0's predecessor is ``u_prev``; the box wins where the two disagree.
    """
    for j in range(w.shape[0]):
        for i in range(w.shape[1]):
            base = u_prev[i] if j == 0 else w[j - 1, i]
            value = min(max(w[j, i], base - rate_step[i]), base + rate_step[i])
            w[j, i] = min(max(value, lower[i]), upper[i])


@njit(cache=True)
def all_finite(values):
    """Whether every entry of a 1-D array is finite."""
    for v in values:
        if not math.isfinite(v):
            return False
    return True


# --------------------------------------------------------------------- an additive disturbance
# The prediction model x_{k+1} = f(x_k, u_k) + d with a constant d (nx,) estimated by a layer
# from its one-step prediction errors (offset-free tracking); these run only where d is on,
# so a layer without it computes exactly what it did before (rollout and position_defect
# take d as an argument: zeros there).


@njit(cache=True)
def estimate_disturbance(functions, x_last, u, h, x, heading, gain, d, predicted):
    """First-order filter of the one-step prediction error into ``d`` (nx,), in place.

    The error is ``x - f(x_last, u)`` (the heading's wrapped into (-pi, pi], ``heading``
    -1 for none): the measured state against the model's prediction from the last
    measurement under the input applied since. ``d += gain (error - d)``; ``predicted``
    (nx,) receives ``f(x_last, u)``.
    """
    _dynamics_of(functions)(x_last, u, h, predicted)
    for i in range(x.shape[0]):
        error = x[i] - predicted[i]
        if i == heading:
            error = wrap_angle(error)
        d[i] += gain * (error - d[i])


@njit(cache=True)
def add_disturbance(d, c, x, x_saved, shifted):
    """Add ``d`` to every stage's offset ``c`` (N, nx), and to the shifted last state.

    With ``shifted`` the last state of the iterate ``x`` (N+1, nx) and of its saved copy
    ``x_saved`` was just extrapolated by the model alone (:func:`_shift`): it gets ``d``
    too, as the disturbed model would have predicted it.
    """
    for k in range(c.shape[0]):
        for i in range(c.shape[1]):
            c[k, i] += d[i]
    if shifted:
        last = x.shape[0] - 1
        for i in range(x.shape[1]):
            x[last, i] += d[i]
            x_saved[last, i] += d[i]


@njit(cache=True)
def position_defect(functions, x, w, h, position_x, position_y, offset, x_next):
    """Largest one-step defect [m] of the positions in ``x`` (N+1, nx) under ``w`` (Nc, nu).

    ``max_k |p(f(x_k, u_k) + offset) - p(x_{k+1})|``: zero where the states follow the
    model (plus a constant ``offset`` (nx,), an estimated disturbance), the
    linearisation's error where they follow its linearisation (a QP's solution).
    ``x_next`` (nx,) is scratch.
    """
    f = _dynamics_of(functions)
    last = w.shape[0] - 1
    worst = 0.0
    for k in range(x.shape[0] - 1):
        f(x[k], w[min(k, last)], h, x_next)
        dx = x_next[position_x] + offset[position_x] - x[k + 1, position_x]
        dy = x_next[position_y] + offset[position_y] - x[k + 1, position_y]
        worst = max(worst, math.sqrt(dx * dx + dy * dy))
    return worst


@njit(cache=True)
def plan_stalls(x, reference, position_x, position_y, stage_way, share):
    """Whether some stage of the plan ``x`` (N+1, nx) advances less than ``share`` of its due.

    A stage's due is the way of ``reference`` (N+1, nx) over it, or ``stage_way`` [m]
    (the way at the speed bound in one sample) where that is shorter: a plan that
    trails a reference faster than the bounds at full speed is not stalled. A stage
    whose reference moves less than ``share`` of ``stage_way`` is not judged: a plan
    settling onto a reference that creeps or stands is not stalled either.
    """
    least = share * stage_way
    for k in range(x.shape[0] - 1):
        rx = reference[k + 1, position_x] - reference[k, position_x]
        ry = reference[k + 1, position_y] - reference[k, position_y]
        way = math.sqrt(rx * rx + ry * ry)
        if way < least:
            continue
        dx = x[k + 1, position_x] - x[k, position_x]
        dy = x[k + 1, position_y] - x[k, position_y]
        if math.sqrt(dx * dx + dy * dy) < share * min(way, stage_way):
            return True
    return False
