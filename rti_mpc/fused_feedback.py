"""The controller's feedback phase as one compiled call, where both layers solve in our kernels.

:class:`FusedFeedback` gathers the buffer tables of every call of a
:class:`~rti_mpc.Controller`'s feedback into one array and makes the phase with one
call of :func:`rti_mpc._kernels.fused.controller_feedback`; then it does the layers'
bookkeeping (their step information, the heading offsets, the tracker's refresh, the
stall watch) as their own feedbacks do. The numbers are those of the layers' own
path to the bit (``tests/test_fused_feedback.py`` runs both side by side).

It applies where both layers' QPs go to the dense backend's box or soft kernel
(``backend = "daqp"``, no rate rows, at most 30 variables: ``DaqpBackend.kernel_call``),
with one model for both layers, a re-plan every sample and no disturbance estimate,
and on each sample where both layers take their one-QP path (warm, one QP a sample, no
advanced step); any other sample takes the layers' path. A QP its kernel does not
solve, a solution the acceptance refuses, or one whose plan stalls, ends the compiled
call there, and the layers' path goes on from that point (DAQP, a rescue, the fallback,
the stalled plan's second QP). It is built at the
end of the first sample (the cold start), and takes each layer's kernel and iteration
budget as its backend had them then (``DaqpBackend.box``, ``soft``: construction's).

The kernel's times come from the processor's cycle counter, calibrated against
``time.perf_counter_ns`` once per process; without a cycle counter there is no fused
feedback.
"""

from __future__ import annotations

import platform
import time
from typing import TYPE_CHECKING

import numpy as np

from . import _kernels as K
from ._kernels import fused as F

if TYPE_CHECKING:  # pragma: no cover
    from .backends.daqp_backend import KernelCall
    from .controller import Controller

__all__ = ["FusedFeedback", "LAYERS", "DONE", "PLANNER_FAILED", "PLANNER_REFUSED",
           "PLANNER_STALLED", "TRACKER_FAILED", "TRACKER_REFUSED", "TRACKER_STALLED"]

# where a feedback stopped: LAYERS, not run (the layers' path made it all), else the
# compiled call's stop
LAYERS = -1
DONE, PLANNER_FAILED, PLANNER_REFUSED = F.DONE, F.PLANNER_FAILED, F.PLANNER_REFUSED
PLANNER_STALLED = F.PLANNER_STALLED
TRACKER_FAILED, TRACKER_REFUSED, TRACKER_STALLED = (F.TRACKER_FAILED, F.TRACKER_REFUSED,
                                                    F.TRACKER_STALLED)

_CALIBRATION_NS = 5_000_000
_SECONDS_PER_TICK: list[float] = []  # once per process
_CYCLE_COUNTER_MACHINES = ("x86_64", "amd64")
# a layer's rescue or fallback warning points at the code that called the controller's
# step or feedback: the frames from the function that warns (the core's _rescue or
# _fall_back, _conclude, _feedback_made, run, Controller._feedback_checked, step or
# feedback) up to it (a stalled plan's second QP adds the core's _iterate)
_CALLER = 7
# the order of the compiled call's out, which run() unpacks in one statement
_OUT_ORDER = (
    *(F.O_PLANNER + k for k in range(5)), *(F.O_TRACKER + k for k in range(5)), F.O_STOP,
    F.O_TRACKER_STAGE_COST, F.O_CLEARANCE, F.O_MOVED, F.O_REFERENCE_MOVED, F.O_LAG,
    F.O_TICKS_START, F.O_TICKS_PLANNER_DONE, F.O_TICKS_REFRESHED, F.O_TICKS_END)
_LAYER_ORDER = (F.LAYER_STATUS, F.LAYER_ITERATIONS, F.LAYER_OBJECTIVE, F.LAYER_OFFSET,
                F.LAYER_SOLVED_TICKS)
if _OUT_ORDER != tuple(range(F.O_COUNT)) or _LAYER_ORDER != tuple(range(5)):
    raise ImportError("rti_mpc._kernels.fused: its out layout is not the one "
                      "FusedFeedback.run unpacks")


def seconds_per_tick() -> float:
    """The cycle counter's period [s], measured once per process (0.0: none to use).

    x86-64 only (its time-stamp counter, readable from user code): older LLVMs lower
    the counter on AArch64 to a register Linux keeps from user code (the process would
    die of SIGILL), and where it is readable it runs at tens of MHz.
    """
    if platform.machine().lower() not in _CYCLE_COUNTER_MACHINES:
        return 0.0
    if not _SECONDS_PER_TICK:
        F.now()  # compiled (or loaded) before it is timed
        t0, c0 = time.perf_counter_ns(), F.now()
        while time.perf_counter_ns() - t0 < _CALIBRATION_NS:
            pass
        t1, c1 = time.perf_counter_ns(), F.now()
        _SECONDS_PER_TICK.append((t1 - t0) * 1e-9 / (c1 - c0) if c1 > c0 else 0.0)
    return _SECONDS_PER_TICK[0]


class FusedFeedback:
    """A controller's feedback phase in one compiled call (see the module's summary).

    Build it with :meth:`build`, which returns None where it does not apply, and call
    :meth:`run` for each feedback: it makes the ones :meth:`ready` admits.
    """

    def __init__(self, controller: Controller, planner_call: KernelCall,
                 tracker_call: KernelCall, period: float) -> None:
        c = controller
        planner, tracker = c.replanner, c.tracker
        rc, tc = planner.core, tracker.core
        px, py = c._px, c._py
        heading = rc._heading
        self._controller = c
        self._seconds_per_tick = period
        tables = [None] * F.TABLES
        for first, call, core in ((F.T_PLANNER, planner_call, rc), (F.T_TRACKER, tracker_call, tc)):
            tables[first + F.LAYER_PIN] = K.BufferTable(F.PIN_BUFFERS, c._x, core.qp.x0,
                                                        core.qp.x[0])
            tables[first + F.LAYER_SOLVE] = call.table
            tables[first + F.LAYER_ACCEPT] = core._accept_buffers
            tables[first + F.LAYER_STALL] = core._stall_buffers
        tables[F.T_COPY] = K.BufferTable(F.COPY_BUFFERS, tracker._output, c._nu)
        tables[F.T_PUBLISH] = planner._publish_buffers
        tables[F.T_PLACE] = c._place_buffers
        tables[F.T_TRACKER_STAGE] = tracker.cost._stage_buffers
        tables[F.T_TRACKER_GRADIENT] = tracker_call.condense_table
        tables[F.T_FIRST_INPUT] = tracker._first_input_buffers
        tables[F.T_PROGRESS] = c._progress_buffers
        self._tables_kept = tables  # they keep the arrays the addresses are of alive
        self._tables = np.ascontiguousarray(np.vstack([t.addresses for t in tables]))
        # read-only as each table is: the bound entry points' compiled copies serve its rows
        self._tables.flags.writeable = False
        params = np.zeros(F.P_COUNT)
        params[F.P_TABLES:] = np.cumsum([0] + [t.addresses.shape[0] for t in tables])
        for first, call, core in ((F.P_PLANNER, planner_call, rc), (F.P_TRACKER, tracker_call, tc)):
            # the KernelCall's numbers first (its order), then the core's
            params[first:first + 6] = call[1:7]
            params[first + F.LAYER_ADAPT] = core._adaptive
            params[first + F.LAYER_HEADING] = heading
            params[first + F.LAYER_STAGE_WAY] = core._stage_way
        params[F.P_POSITION_X], params[F.P_POSITION_Y] = px, py
        self._params = params
        self._out = np.zeros(F.O_COUNT)
        self._cores = (rc, tc)
        self._costs = (planner.cost, tracker.cost)
        self._planner_cost = planner.cost
        self._take_constants(self._current_constants())
        self.progress = (0.0, 0.0, 0.0)
        """The last fused sample's progress [m]: moved, reference moved, lag (``record_progress``)."""

    @classmethod
    def build(cls, controller: Controller) -> FusedFeedback | None:
        """The fused feedback of ``controller`` (warm: its layers have linearised), or None."""
        c = controller
        planner, tracker = c.replanner, c.tracker
        rc, tc = planner.core, tracker.core
        planner_call = getattr(rc.backend, "kernel_call", lambda: None)()
        tracker_call = getattr(tc.backend, "kernel_call", lambda: None)()
        if (planner_call is None or tracker_call is None or c._sampler is not None
                or not c._same_models or tracker._gain > 0.0
                or getattr(tracker.cost, "_bound_core", None) is not tc
                or rc._stall_buffers is None or tc._stall_buffers is None):
            return None
        # the kernel takes one set of indices for both layers
        px, py = c._px, c._py
        if ((px, py) != tuple(planner._position_indices)
                or (tracker.cost._px, tracker.cost._py) != (px, py)
                or not (rc._heading == tc._heading == planner._heading_index
                        == tracker.cost._heading)):
            return None
        period = seconds_per_tick()
        if period <= 0.0:
            return None
        fused = cls(c, planner_call, tracker_call, period)
        fused._compile()
        return fused

    def _compile(self) -> None:
        """Compile (or load from numba's cache) the call for its arguments, without making it."""
        F.compile_controller_feedback(self._tables, self._params, self._out)

    def ready(self) -> bool:
        """Whether this sample's feedback is the fused one (both layers' one-QP path, warm)."""
        rc, tc = self._cores
        # inline: this is on the latency
        if not (rc._prepared and tc._prepared and not (rc._cold or tc._cold)
                and rc._single_qp and tc._single_qp and tc._gradient_pending
                and not (rc._gradient_pending or rc._advanced_qps or tc._advanced_qps
                         or tc._advanced_step)):
            return False
        constants = (rc._warm_start, tc._warm_start, self._planner_cost.preferred_side,
                     rc._stall_check, tc._stall_check)
        if constants != self._constants:  # set anew since the build: the call takes them
            self._take_constants(constants)
        return True

    def _current_constants(self) -> tuple[bool, bool, float, float, float]:
        rc, tc = self._cores
        return (rc._warm_start, tc._warm_start, self._planner_cost.preferred_side,
                rc._stall_check, tc._stall_check)

    def _take_constants(self, constants: tuple[bool, bool, float, float, float]) -> None:
        """The layers' warm-start flags, the preferred side and the stall shares into the params."""
        p = self._params
        (p[F.P_PLANNER + F.LAYER_WARM], p[F.P_TRACKER + F.LAYER_WARM], p[F.P_PREFERRED_SIDE],
         p[F.P_PLANNER + F.LAYER_STALL_SHARE], p[F.P_TRACKER + F.LAYER_STALL_SHARE]) = constants
        self._constants = constants

    def run(self, t_start: int) -> int:
        """The feedback from the measurement in ``controller._x``, from ``t_start`` [ns] on.

        Returns ``LAYERS`` (nothing done) if the sample is not one :meth:`ready` admits,
        else where the compiled call stopped. Whatever it returns, the re-planner's
        feedback is complete (through the layers' path if the call stopped there: its
        plan published, not yet placed in the tracker's reference). From
        ``TRACKER_FAILED`` on, the tracker's refresh and its core's feedback are
        complete too (the controller clips its input); at ``DONE`` the controller's input
        is in ``controller._nu`` and :attr:`progress` holds the sample's progress.
        """
        if not self.ready():
            return LAYERS
        c = self._controller
        rc, tc = self._cores
        recorded = c._recorded
        F.controller_feedback(self._tables, self._params, self._out, rc.heading_offset,
                              tc.heading_offset, rc.qp.stage_cost, recorded % c._window,
                              recorded > c._window)
        # one statement for the whole of out (in _OUT_ORDER): on the latency, each read
        # of an entry by its index costs as much as the arithmetic around it
        (planner_status, planner_iterations, planner_objective, planner_offset, planner_solved,
         tracker_status, tracker_iterations, tracker_objective, tracker_offset, tracker_solved,
         stop, tracker_stage_cost, clearance, moved, reference_moved, lag,
         t0, t_planner_done, t_refreshed, t_end) = self._out.tolist()
        stop = int(stop)
        ns = self._seconds_per_tick * 1e9
        # each layer's times as its own feedback would measure them, apart: the
        # re-planner's without the tracker's part of the call (its refresh counts in its
        # preparation), the tracker's that part and its own bookkeeping
        # (a value the call did not reach this time is the last call's: not read)
        planner_failed = PLANNER_FAILED <= stop <= PLANNER_STALLED
        if planner_failed:
            planner_start = t_start  # the call ended in the re-planner's part
        else:
            if stop != DONE:
                t_end = tracker_solved
            planner_start = t_start + int((t_end - t_planner_done) * ns)
        rc._feedback_made(planner_start, planner_offset, int(planner_status),
                          int(planner_iterations), (planner_solved - t0) * ns * 1e-9,
                          planner_objective, _CALLER, self._costs[0], stop == PLANNER_STALLED)
        if planner_failed:
            c.replanner._publish(c._x)
            return stop
        c.replanner.clearance = clearance
        tc._gradient_refreshed(tracker_stage_cost, (t_refreshed - t_planner_done) * ns * 1e-9)
        tc._feedback_made(time.perf_counter_ns() - int((t_end - t_refreshed) * ns),
                          tracker_offset, int(tracker_status), int(tracker_iterations),
                          (tracker_solved - t_refreshed) * ns * 1e-9, tracker_objective,
                          _CALLER, self._costs[1], stop == TRACKER_STALLED)
        self.progress = (moved, reference_moved, lag)
        return stop
