"""The kernels' buffer tables: what they accept, and bound entry points that write what the kernels write.

A bound entry point (``*_bound``) rebuilds its kernel's arrays from a
``BufferTable`` of addresses. Each is checked here against its kernel called with the
arrays themselves, from the same state of a warmed-up closed loop (a re-planner
with clearance rows, a box-bounded tracker; DAQP and OSQP): every buffer either
writes must hold the same numbers, bit for bit, and the returned values must agree.
The plain kernels have their own references elsewhere (finite differences, numpy
QPs).
"""

from __future__ import annotations

import copy
import dataclasses
import importlib
import inspect
import math
import pickle
import re

import numpy as np
import pytest

import rti_mpc
from rti_mpc import _kernels as K
from rti_mpc._kernels import box_qp, soft_qp
from rti_mpc._kernels.buffers import BufferTable, layout_id
from rti_mpc._kernels.condense import (
    condensed_measurement,
    condensed_measurement_bound,
    expand_finite,
    expand_finite_bound,
)
from rti_mpc._kernels.sparse import (
    fill_scaled_bound,
    fill_sparse,
    fill_sparse_bound,
    scale_bounds,
    scale_data,
    scale_data_bound,
    scale_gradient,
    scale_iterate,
    scaled_feedback_bound,
    sparse_gradient,
    sparse_gradient_bound,
    unscale_iterate,
    unscale_iterate_bound,
)
from rti_mpc.backends.daqp_backend import _SOFT


@pytest.mark.parametrize("layout, arrays, message", [
    ("f1 f1", (np.zeros(3),), "names 2 buffers, got 1"),
    ("f2", (np.zeros(3),), "slot 0 expected float64 of 2 dimensions"),
    ("f1", (np.zeros(3, dtype=np.int64),), "slot 0 expected float64"),
    ("f1 b1", (np.zeros(3), np.zeros(3)), "slot 1 expected bool"),
    ("i2", ([[1, 2]],), "got list"),
    ("f1", (np.zeros(6)[::2],), "slot 0 is not C-contiguous"),
    ("f2", (np.zeros((3, 4)).T,), "slot 0 is not C-contiguous"),
    ("x1", (np.zeros(3),), "unknown kind 'x1'"),
    ("f1", (np.zeros(3).view(),), None),  # made read-only below
])
def test_a_table_refuses_what_its_layout_does_not_declare(layout, arrays, message):
    if message is None:  # a read-only array: the kernels' views of it would be writable
        arrays[0].flags.writeable = False
        message = "slot 0 is read-only"
    with pytest.raises(ValueError, match=message):
        BufferTable(layout, *arrays)


def test_a_table_holds_the_addresses_and_shapes_and_keeps_its_arrays():
    a, b, c = np.zeros((2, 3, 4)), np.zeros(5, dtype=np.bool_), np.zeros((0, 3))
    table = BufferTable("f3 b1 f2", a, b, c)
    np.testing.assert_array_equal(table.addresses[:3, 1:], [[2, 3, 4], [5, 1, 1], [0, 3, 1]])
    assert table.addresses[0, 0] == a.ctypes.data and table.addresses[1, 0] == b.ctypes.data
    # the last row: the layout's fingerprint (the same for any spacing) and the count
    assert table.addresses[3, 0] == layout_id("f3  b1 f2") and table.addresses[3, 1] == 3
    assert layout_id("f3 b1 f2") != layout_id("f3 f2 b1")
    assert not table.addresses.flags.writeable
    assert table.arrays[0] is a and table.arrays[2] is c


def test_a_bound_entry_point_refuses_a_table_of_another_layout(loops):
    """Its rows would be read as the kernel's buffers: an error, before anything is read."""
    controller, _ = loops["daqp"]
    backend = controller.replanner.core.backend
    with pytest.raises(ValueError, match="another layout"):
        expand_finite_bound(backend._measurement_buffers.addresses, np.zeros(backend.n_var),
                            backend.first_position_row)
    with pytest.raises(ValueError, match="another layout"):
        K.accept_solution_bound(controller.tracker.core._shift_buffers.addresses, 0.0, 1.0,
                                0.0, False)


@pytest.mark.parametrize("duplicate", [copy.copy, copy.deepcopy, pickle.dumps])
def test_a_table_refuses_to_be_copied(duplicate):
    """A copy's addresses would be the original arrays': its kernels would write there."""
    with pytest.raises(TypeError, match="cannot be copied or pickled"):
        duplicate(BufferTable("f1", np.zeros(3)))


_VIEW_KINDS = {"floats1": "f1", "floats2": "f2", "floats3": "f3", "flags1": "b1",
               "integers1": "i1", "integers2": "i2", "integers3": "i3", "int32s1": "j1"}
_BOUND = [  # (module, bound entry point or the function that reads its table, its layout)
    ("costs", "stage_gauss_newton_bound", "STAGE_GAUSS_NEWTON_BUFFERS"),
    ("costs", "clearance_halfspaces_bound", "CLEARANCE_HALFSPACES_BUFFERS"),
    ("dynamics", "shift_and_linearise_bound", "SHIFT_AND_LINEARISE_BUFFERS"),
    ("phases", "accept_solution_bound", "ACCEPT_SOLUTION_BUFFERS"),
    ("phases", "publish_plan_bound", "PUBLISH_PLAN_BUFFERS"),
    ("phases", "first_input_bound", "FIRST_INPUT_BUFFERS"),
    ("phases", "place_rows_bound", "PLACE_ROWS_BUFFERS"),
    ("phases", "record_progress_bound", "RECORD_PROGRESS_BUFFERS"),
    ("condense", "_tuples", "CONDENSE_BUFFERS"),
    ("condense", "condensed_measurement_bound", "CONDENSED_MEASUREMENT_BUFFERS"),
    ("condense", "expand_finite_bound", "EXPAND_FINITE_BUFFERS"),
    ("box_qp", "box_feedback_bound", "BOX_FEEDBACK_BUFFERS"),
    ("soft_qp", "soft_feedback_bound", "SOFT_FEEDBACK_BUFFERS"),
    ("sparse", "fill_sparse_bound", "FILL_SPARSE_BUFFERS"),
    ("sparse", "sparse_gradient_bound", "SPARSE_GRADIENT_BUFFERS"),
    ("sparse", "scale_data_bound", "SCALE_DATA_BUFFERS"),
    ("sparse", "scaled_feedback_bound", "SCALED_FEEDBACK_BUFFERS"),
    ("sparse", "unscale_iterate_bound", "UNSCALE_ITERATE_BUFFERS"),
]


@pytest.mark.parametrize("module, function, layout", _BOUND, ids=[b[1] for b in _BOUND])
def test_each_entry_point_reads_every_slot_of_its_layout_once_as_its_kind(module, function,
                                                                          layout):
    """The views in the source against the declared layout: a view of another kind than
    its slot's (a 2-D buffer read as 3-D) would read the wrong memory, which no table check
    can see (the table checks the arrays against the layout, not the kernel's views)."""
    source = importlib.import_module(f"rti_mpc._kernels.{module}")
    code = inspect.getsource(getattr(source, function).py_func)
    views = re.findall(r"\b(" + "|".join(_VIEW_KINDS) + r")\((?:b|buffers), (\d+)\)", code)
    kinds = getattr(source, layout).split()
    assert sorted(int(i) for _, i in views) == list(range(len(kinds)))
    assert all(_VIEW_KINDS[view] == kinds[int(i)] for view, i in views)
    assert f"check_layout({'b' if function == '_tuples' else 'buffers'}, " in code


def _controller(backend, name="circle", pass_side=None):
    """A closed loop, 40 samples in (its buffers as a step leaves them)."""
    scenario = rti_mpc.load_scenario(name).with_solver(backend=backend)
    if pass_side is not None:  # the encounter rule's buffers are then not empty
        scenario = dataclasses.replace(scenario, replanner=dataclasses.replace(
            scenario.replanner, pass_side=pass_side))
    controller = rti_mpc.Controller.from_scenario(scenario)
    model = controller.tracker.model  # the plant: the tracker's own prediction model
    x = np.array(scenario.initial_state, float)
    for n in range(40):  # past the first obstacle's approach: clearance rows are active
        x = model.step(x, controller.step(x, n * scenario.dt), scenario.dt)
    return controller, x


@pytest.fixture(scope="module")
def loops():
    return {"daqp": _controller("daqp"), "osqp": _controller("osqp"),
            "port": _controller("daqp", pass_side="port"),
            "supply": _controller("daqp", "supply-circle")}


def _same_writes(arrays, plain, bound):
    """Run ``plain`` and ``bound`` from the same state of ``arrays``; both must write the same.

    The loop's state is perturbed first (by 1e-6 relative, 1e-9 absolute, in every float
    buffer), so that a buffer a kernel writes never holds its result already: each
    comparison sees the writes.
    """
    rng = np.random.default_rng(1)
    writable = [a for a in arrays if a.flags.writeable]
    for array in writable:
        if array.dtype == np.float64:
            noise = rng.normal(size=array.shape)
            with np.errstate(invalid="ignore"):
                array *= 1.0 + 1e-6 * noise
                array += 1e-9 * noise
    start = [a.copy() for a in writable]
    expected = plain()
    after = [a.copy() for a in writable]
    assert any(not np.array_equal(a, b, equal_nan=True) for a, b in zip(after, start))
    for array, value in zip(writable, start):
        array[...] = value
    got = bound()
    for array, value in zip(writable, after):
        np.testing.assert_array_equal(array, value)
    if isinstance(expected, float) and math.isnan(expected):
        assert math.isnan(got)
    else:
        assert got == expected


@pytest.mark.parametrize("loop", ["daqp", "port"])
def test_stage_terms_and_clearance_rows(loops, loop):
    controller, _ = loops[loop]
    for layer in (controller.replanner, controller.tracker):
        cost = layer.cost
        s = getattr(cost, "settings", None)
        table = cost._stage_buffers
        arrays = table.arrays
        scalars = ((cost._heading, cost._px, cost._py, cost._speed_u, cost._speed_v)
                   + ((s.S_obs, s.zeta, s.obstacle_range) if hasattr(s, "S_obs")
                      else (0.0, 1.0, math.inf)))
        _same_writes(
            arrays,
            lambda: K.stage_gauss_newton(*arrays[:5], *scalars[:5], *arrays[5:9], *scalars[5:],
                                         *arrays[9:]),
            lambda: K.stage_gauss_newton_bound(table.addresses, *scalars),
        )
    cost = controller.replanner.cost
    s = cost.settings
    arrays = cost._clearance_buffers.arrays
    assert cost.hard_clearance and arrays[-1].shape[1] > 0
    assert (arrays[8].shape[0] > 0) == (loop == "port")  # the encounter rule's sides
    _same_writes(
        arrays,
        lambda: K.clearance_halfspaces(arrays[0], arrays[1], cost._px, cost._py, cost._heading,
                                       *arrays[2:6], s.clearance_margin, cost.sin_tilt,
                                       *arrays[6:]),
        lambda: K.clearance_halfspaces_bound(cost._clearance_buffers.addresses, cost._px,
                                             cost._py, cost._heading, s.clearance_margin,
                                             cost.sin_tilt),
    )


@pytest.mark.parametrize("backend", ["daqp", "osqp", "port", "supply"])
def test_shift_acceptance_and_the_published_plan(loops, backend):
    controller, x = loops[backend]
    for layer in (controller.replanner, controller.tracker):
        core, qp = layer.core, layer.core.qp
        table = core._shift_buffers
        a = table.arrays
        _same_writes(
            a,
            lambda: K.shift_and_linearise(a[0], a[1], a[2], a[3], qp.slack_offset, qp.n_stages,
                                          qp.n_rows, core.dt, core._heading, *a[4:]),
            lambda: K.shift_and_linearise_bound(table.addresses, qp.slack_offset, qp.n_stages,
                                                qp.n_rows, core.dt, core._heading),
        )
        table = core._accept_buffers
        a = table.arrays
        for adapt in (False, True):
            _same_writes(
                a,
                lambda: K.accept_solution(*a[:8], qp.stage_cost, *a[8:11], qp.slack_quadratic,
                                          qp.slack_linear, adapt, *a[11:]),
                lambda: K.accept_solution_bound(table.addresses, qp.stage_cost,
                                                qp.slack_quadratic, qp.slack_linear, adapt),
            )
    replanner = controller.replanner
    cost, core = replanner.cost, replanner.core
    table = replanner._publish_buffers
    a = table.arrays
    px, py = replanner.model.position_indices
    scalars = (replanner._heading_index, core.heading_offset)
    _same_writes(
        a + (x,),
        lambda: K.publish_plan(a[0], *scalars, x, a[1], a[2], a[3], cost.preferred_side, a[4],
                               a[5], px, py, *a[6:]),
        lambda: K.publish_plan_bound(table.addresses, x, *scalars, cost.preferred_side, px, py),
    )


@pytest.mark.parametrize("backend", ["daqp", "osqp", "supply"])
def test_the_output_the_plan_into_the_tracker_and_the_progress_ring(loops, backend):
    """The tracker's clipped first input, the plan placed into the tracker's reference and
    the stall detector's ring: each table holds its owner's own buffers, and writes what
    the plain kernel writes. (The supply vessel's re-planner is kinematic: its plan fills
    three of the tracker's six reference columns.)"""
    controller, _ = loops[backend]
    tracker, core = controller.tracker, controller.tracker.core
    table = tracker._first_input_buffers
    owned = (core.qp.w, core.input_lower, core.input_upper, core.qp.u_prev, core.rate_step,
             tracker._output)
    assert all(a is b for a, b in zip(table.arrays, owned))
    assert tracker._u_prev is core.qp.u_prev
    a = table.arrays
    _same_writes(a, lambda: K.first_input(*a), lambda: K.first_input_bound(table.addresses))
    table = controller._place_buffers
    owned = (controller.replanner._plan, controller._plan_rows, controller._plan_state_cols,
             tracker.cost.reference)
    assert all(a is b for a, b in zip(table.arrays, owned))
    assert controller.replanner.plan.base is controller.replanner._plan  # what _replan returns
    assert (backend == "supply") == (table.arrays[3].shape[1] > table.arrays[0].shape[1])
    a = table.arrays
    _same_writes(a, lambda: K.place_rows(*a), lambda: K.place_rows_bound(table.addresses))
    table = controller._progress_buffers
    history, x, now = table.arrays
    assert history is controller._history and x is controller._x
    reference = controller.replanner.cost.reference
    assert now.base is reference and now.ctypes.data == reference.ctypes.data  # its row 0
    px, py = controller._px, controller._py
    for row, full in ((0, False), (0, True), (history.shape[0] - 1, True)):
        _same_writes(table.arrays, lambda: K.record_progress(history, row, full, x, px, py, now),
                     lambda: K.record_progress_bound(table.addresses, row, full, px, py))


@pytest.mark.parametrize("loop", ["daqp", "supply"])
def test_the_dense_backend_feedback_kernels(loops, loop):
    """The supply vessel's tracker solves in its inputs' bounds (unit scaling): the box
    kernel reads the scaled H and the scales through its table."""
    controller, _ = loops[loop]
    backend = controller.replanner.core.backend
    a = backend._measurement_buffers.arrays
    for warm in (False, True):
        _same_writes(
            a,
            lambda: condensed_measurement(*a[:5], backend.first_position_row, a[5], a[6], warm,
                                          *a[7:11], backend.first_soft, _SOFT, a[11]),
            lambda: condensed_measurement_bound(backend._measurement_buffers.addresses,
                                                backend.first_position_row, warm,
                                                backend.first_soft, _SOFT),
        )
    a = backend._expand_buffers.arrays
    v = np.random.default_rng(0).normal(size=backend.n_var)
    _same_writes(
        a,
        lambda: expand_finite(v, *a[:6], backend.first_position_row, *a[6:]),
        lambda: expand_finite_bound(backend._expand_buffers.addresses, v,
                                    backend.first_position_row),
    )
    box = controller.tracker.core.backend
    assert box.box and box._unit == (loop == "supply")
    a = box._box_buffers.arrays
    for warm in (False, True):
        _same_writes(
            a,
            lambda: box_qp.box_feedback(*a[:9], warm, box.first_position_row, *a[9:],
                                        box._box_iterations),
            lambda: box_qp.box_feedback_bound(box._box_buffers.addresses, warm,
                                              box.first_position_row, box._box_iterations),
        )
    soft = controller.replanner.core.backend
    assert soft.soft
    a = soft._soft_buffers.arrays
    scalars = (soft.first_position_row, soft.first_soft, soft.qp.slack_quadratic,
               soft.qp.slack_linear)
    for warm in (False, True):
        _same_writes(
            a,
            lambda: soft_qp.soft_feedback(*a[:11], warm, *scalars, *a[11:],
                                          soft._soft_iterations),
            lambda: soft_qp.soft_feedback_bound(soft._soft_buffers.addresses, warm, *scalars,
                                                soft._soft_iterations),
        )


def _plain_fill(form, qp):
    """:func:`fill_sparse` called with the arrays of ``form``'s fill table."""
    a, lay = form._fill_buffers.arrays, form.layout
    return fill_sparse(*a[:4], qp.stage_cost, *a[4:18], a[18], lay.dyn_row, qp.has_rates,
                       lay.rate_row, a[19], a[20], a[21], a[22], lay.hs_row, lay.slack_row,
                       qp.w_offset, *a[23:])


def test_the_sparse_form(loops):
    controller, _ = loops["osqp"]
    for layer in (controller.replanner, controller.tracker):
        form, qp = layer.core.backend.form, layer.core.qp
        lay = form.layout
        a = form._fill_buffers.arrays
        _same_writes(
            a,
            lambda: _plain_fill(form, qp),
            lambda: fill_sparse_bound(form._fill_buffers.addresses, qp.stage_cost, lay.dyn_row,
                                      qp.has_rates, lay.rate_row, lay.hs_row, lay.slack_row,
                                      qp.w_offset),
        )


def test_the_sparse_gradient_and_the_osqp_scaling(loops):
    """The OSQP backend's scaling in its bound entry points, each against the plain kernels
    it replaces: the preparation's fill and scaled copies (one call), the feedback's pinned
    and scaled bounds, linear term and warm start (one call), the solution scaled back."""
    controller, _ = loops["osqp"]
    for layer in (controller.replanner, controller.tracker):
        backend = layer.core.backend
        form, qp = backend.form, layer.core.qp
        lay = form.layout
        assert backend._unit  # the default: the QP in scaled variables
        # each table holds the backend's own buffers in its layout's slots (the kernels
        # check shapes, not which buffer fills a slot: a swap of two alike would pass below)
        tables = {
            "gradient": (form._gradient_buffers, (qp.x, qp.w, qp.cost_H, qp.cost_g,
                         lay.q_const, qp.r_delta, qp.lm_weight, qp.u_prev, form.q)),
            "scale": (backend._scale_data_buffers, (
                form.p_data, backend._p_factor, form.a_data, backend._a_factor, form.q,
                backend._d, backend._ps, backend._as, backend._qs)),
            "feedback": (backend._feedback_buffers, (
                qp.x0, form.lower, form.upper, backend._e, backend._ls, backend._us, form.q,
                backend._d, backend._qs, qp.z, backend.y, backend._zs, backend._ys)),
            "unscale": (backend._unscale_buffers, (backend._d, backend._e, qp.z, backend.y)),
        }
        for name, (table, expected) in tables.items():
            assert len(table.arrays) == len(expected), name
            assert all(a is b for a, b in zip(table.arrays, expected)), name
        a = form._gradient_buffers.arrays
        _same_writes(
            a,
            lambda: sparse_gradient(*a[:4], qp.stage_cost, *a[4:8], qp.w_offset, a[8]),
            lambda: sparse_gradient_bound(form._gradient_buffers.addresses, qp.stage_cost,
                                          qp.w_offset),
        )
        s = backend._scale_data_buffers.arrays
        _same_writes(s, lambda: scale_data(*s),
                     lambda: scale_data_bound(backend._scale_data_buffers.addresses))
        f = form._fill_buffers.arrays

        def fill_then_scale():
            constant = _plain_fill(form, qp)
            scale_data(*s)
            return constant
        _same_writes(
            f + s, fill_then_scale,
            lambda: fill_scaled_bound(form._fill_buffers.addresses,
                                      backend._scale_data_buffers.addresses, qp.stage_cost,
                                      lay.dyn_row, qp.has_rates, lay.rate_row, lay.hs_row,
                                      lay.slack_row, qp.w_offset),
        )
        b = backend._feedback_buffers.arrays  # x0, l, u, e, l~, u~, q, d, q~, z, y, z~, y~
        for gradient in (False, True):
            def plain(gradient=gradient):
                b[1][: qp.nx] = b[0]
                b[2][: qp.nx] = b[0]
                scale_bounds(b[1], b[2], b[3], b[4], b[5])
                if gradient:
                    scale_gradient(b[6], b[7], b[8])
                scale_iterate(b[9], b[7], b[10], b[3], b[11], b[12])
            _same_writes(b, plain, lambda gradient=gradient: scaled_feedback_bound(
                backend._feedback_buffers.addresses, gradient))
        u = backend._unscale_buffers.arrays  # d, e, z, y
        rng = np.random.default_rng(2)
        solved = (rng.normal(size=u[2].shape), rng.normal(size=u[3].shape))
        _same_writes(u, lambda: unscale_iterate(*solved, *u),
                     lambda: unscale_iterate_bound(backend._unscale_buffers.addresses, *solved))
        # a solution that is not finite writes nothing, through the table as without it
        solved[0][3] = math.nan
        z_before = u[2].copy()
        assert not unscale_iterate_bound(backend._unscale_buffers.addresses, *solved)
        np.testing.assert_array_equal(u[2], z_before)
