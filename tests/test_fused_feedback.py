"""The controller's fused feedback (one compiled call) against the layers' own path.

The reference is the same controller with the fused feedback never built: each layer's
feedback through its Python path, kernel by kernel. The two must give the same numbers
to the bit (positions, inputs, every step-information field but the times) over whole
closed loops, on the samples where the compiled call stops early too (a QP its kernel
does not solve goes to DAQP, a refused solution to the fallback), which are provoked
here by an iteration budget of 0 and by a negative bound tolerance.
"""

import dataclasses
import math
import platform
import time
import warnings

import numpy as np
import pytest

import rti_mpc
from rti_mpc import _kernels as K
from rti_mpc._kernels import fused as F
from rti_mpc.fused_feedback import LAYERS, FusedFeedback, seconds_per_tick
from rti_mpc.model import euler_step

_TIMES = {"preparation_time", "feedback_time", "total_time", "qp_time"}


def _untimed(info):
    return tuple(value for field, value in
                 ((f.name, getattr(info, f.name)) for f in dataclasses.fields(info))
                 if field not in _TIMES)


def _scenario(name):
    if name != "otter-both":
        return rti_mpc.load_scenario(name)
    # the Otter in both layers, re-planning every sample: the dynamic model's sizes
    # (6 states, 2 inputs) through the fused call
    base = rti_mpc.load_scenario("otter-circle")
    tracker = base.tracker
    planner = dataclasses.replace(base.replanner, model=tracker.model, dt=base.dt, R=tracker.R,
                                  R_delta=tracker.R_delta, limits=tracker.limits)
    return dataclasses.replace(base, replanner=planner)


def _controller(name, fused, **solver):
    scenario = _scenario(name).with_solver(backend="daqp", **solver)
    controller = rti_mpc.Controller.from_scenario(scenario)
    if not fused:
        controller._fused_tried = True  # never built: the layers' path every sample
    return scenario, controller


def _loop(name, fused, steps=None, split=False, tamper=None, tamper_step=1, **solver):
    """Positions, inputs, untimed step information and warnings of a closed loop; the fused runs."""
    scenario, controller = _controller(name, fused, **solver)
    runs = []
    if fused:
        original = FusedFeedback.run

        def counted(self, t_start):
            stop = original(self, t_start)
            runs.append(stop)
            return stop

        FusedFeedback.run = counted
    x = np.array(scenario.initial_state, float)
    rows = []
    try:
        for k in range(steps or scenario.steps):
            if k == tamper_step and tamper is not None:
                tamper(controller)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                if split:
                    controller.prepare(k * scenario.dt)
                    nu = controller.feedback(x).copy()
                else:
                    nu = controller.step(x, k * scenario.dt).copy()
            info = controller.info
            rows.append((x.copy(), nu, _untimed(info.replanner), _untimed(info.tracker),
                         info.clearance, info.stalled, info.replanned,
                         [str(w.message) for w in caught]))
            x = controller.tracker.model.step(x, nu, scenario.dt)
    finally:
        if fused:
            FusedFeedback.run = original
    return rows, runs, controller


def _same(a, b):
    assert len(a) == len(b)
    for k, (row_a, row_b) in enumerate(zip(a, b)):
        for item_a, item_b in zip(row_a, row_b):
            if isinstance(item_a, np.ndarray):
                np.testing.assert_array_equal(item_a, item_b, err_msg=f"step {k}")
            elif isinstance(item_a, float) and math.isnan(item_a):
                assert math.isnan(item_b), f"step {k}"
            else:
                assert item_a == item_b, f"step {k}: {item_a} != {item_b}"


@pytest.mark.parametrize("name, steps", [("circle", None), ("polyline", None),
                                         ("otter-both", 150)])
@pytest.mark.parametrize("split", [False, True])
def test_the_fused_feedback_is_the_layers_path_to_the_bit(name, steps, split):
    fused, runs, controller = _loop(name, True, steps=steps, split=split)
    layers, no_runs, reference = _loop(name, False, steps=steps, split=split)
    _same(fused, layers)
    # every sample but the cold first one went through the compiled call, to its end or
    # (where a plan stalls) to the layers' path for the second QP
    assert len(runs) == len(fused) - 1 and F.DONE in runs
    assert set(runs) <= {F.DONE, F.PLANNER_STALLED, F.TRACKER_STALLED}
    assert controller._fused is not None and reference._fused is None and not no_runs
    # compiled at the build for the very types of the calls: no compile in a latency
    assert len(F.controller_feedback.signatures) == 1


def _budget_zero(layer, slot):
    def tamper(controller):
        backend = getattr(controller, layer).core.backend
        for attribute in ("_soft_iterations", "_box_iterations"):
            if hasattr(backend, attribute):
                setattr(backend, attribute, 0)
        if controller._fused is not None:
            controller._fused._params[slot] = 0
    return tamper


def _refusing(layer):
    def tamper(controller):
        getattr(controller, layer).core._bound_slack[:] = -1.0
    return tamper


@pytest.mark.parametrize("tamper, stop, share", [
    (_budget_zero("replanner", F.P_PLANNER + F.LAYER_BUDGET), F.PLANNER_FAILED, 0.5),
    (_budget_zero("tracker", F.P_TRACKER + F.LAYER_BUDGET), F.TRACKER_FAILED, 0.5),
    (_refusing("replanner"), F.PLANNER_REFUSED, 1.0),
    (_refusing("tracker"), F.TRACKER_REFUSED, 1.0),
], ids=["planner-unsolved", "tracker-unsolved", "planner-refused", "tracker-refused"])
def test_a_stop_of_the_compiled_call_goes_on_as_the_layers_path(tamper, stop, share):
    fused, runs, _ = _loop("circle", True, steps=60, tamper=tamper)
    layers, _, _ = _loop("circle", False, steps=60, tamper=tamper)
    _same(fused, layers)
    # the stop was met: an unsolved QP on most of the compiled calls (a budget of 0 lets a
    # guess that is already optimal through), a refusal on every one (the samples after a
    # fallback's cold restart take the layers' path)
    made = [s for s in runs if s != LAYERS]
    assert len(made) >= 10 and sum(s == stop for s in made) >= share * len(made)


def _stalling(layer):
    # before the build: the layer judges its plan against a reference 1 km a stage ahead,
    # as due 100 m a stage (its "speed bound"), all of it (a share of 1): every plan stalls
    def tamper(controller):
        core = getattr(controller, layer).core
        racing = np.zeros(core.qp.x.shape)
        racing[:, controller._px] = 1000.0 * np.arange(racing.shape[0])
        core._stall_buffers = K.BufferTable(K.PLAN_STALL_BUFFERS, core.qp.x, racing)
        core._stall_addresses = core._stall_buffers.addresses
        core._stall_share = core._stall_check = 1.0
        core._stage_way = 100.0
    return tamper


@pytest.mark.parametrize("layer, stop", [("replanner", F.PLANNER_STALLED),
                                         ("tracker", F.TRACKER_STALLED)])
def test_a_stalled_plan_leaves_the_compiled_call_for_its_second_qp(layer, stop):
    fused, runs, controller = _loop("circle", True, steps=60, tamper=_stalling(layer),
                                    tamper_step=0)
    layers, _, _ = _loop("circle", False, steps=60, tamper=_stalling(layer), tamper_step=0)
    _same(fused, layers)
    made = [s for s in runs if s != LAYERS]
    assert len(made) >= 50 and all(s == stop for s in made)
    # each of those samples solved the second QP (its step information says two)
    assert getattr(controller.info, layer).qp_count == 2
    assert getattr(controller.info, "replanner" if layer == "tracker" else "tracker").qp_count == 1


@pytest.mark.parametrize("changes, share", [(dict(stall_share=0.7), 0.7),
                                            (dict(stall_iterations=0), 0.0)])
def test_stall_settings_set_anew_reach_the_compiled_call(changes, share):
    _, _, controller = _loop("circle", True, steps=3)
    fused = controller._fused
    default = rti_mpc.SolverSettings().stall_share
    for slot in (F.P_PLANNER, F.P_TRACKER):
        assert fused._params[slot + F.LAYER_STALL_SHARE] == default
    core = controller.tracker.core
    core.solver_settings = dataclasses.replace(core.solver_settings, **changes)
    controller.prepare(3 * controller.tracker.settings.dt)
    assert fused.ready()
    assert fused._params[F.P_TRACKER + F.LAYER_STALL_SHARE] == share
    assert fused._params[F.P_PLANNER + F.LAYER_STALL_SHARE] == default


def test_the_unsolved_qps_went_to_daqp_and_the_refused_to_the_fallback():
    _, _, controller = _loop("circle", True, steps=30,
                             tamper=_budget_zero("replanner", F.P_PLANNER + F.LAYER_BUDGET))
    assert controller.info.replanner.status is rti_mpc.SolverStatus.SOLVED
    _, _, controller = _loop("circle", True, steps=30, tamper=_refusing("tracker"))
    assert controller.info.tracker.fallback and controller.info.tracker.fallback_count >= 28


@pytest.mark.parametrize("change", ["osqp", "replan_every", "sqp_iterations"])
def test_where_the_fused_feedback_does_not_apply_the_layers_path_runs(change):
    scenario = rti_mpc.load_scenario("circle")
    if change == "osqp":
        scenario = scenario.with_solver(backend="osqp")
    else:
        scenario = scenario.with_solver(backend="daqp")
    if change == "replan_every":
        scenario = dataclasses.replace(scenario, replanner=dataclasses.replace(
            scenario.replanner, dt=2 * scenario.dt))
    controller = rti_mpc.Controller.from_scenario(scenario)
    x = np.array(scenario.initial_state, float)
    for k in range(6):
        if k == 3 and change == "sqp_iterations":
            for layer in (controller.replanner, controller.tracker):
                layer.core.solver_settings = dataclasses.replace(layer.core.solver_settings,
                                                                 sqp_iterations=2)
        x = euler_step(x, controller.step(x, k * scenario.dt), scenario.dt)
        if change in ("osqp", "replan_every"):
            assert controller._fused is None
        elif k >= 3:
            assert controller._fused is not None and not controller._fused.ready()


def _cold_warm_starts(controller):
    # the warm start switched off in both layers: the compiled call takes it at once
    for layer in (controller.replanner, controller.tracker):
        layer.core.solver_settings = dataclasses.replace(layer.core.solver_settings,
                                                         warm_start=False)


def test_settings_set_anew_reach_the_compiled_call():
    fused, runs, _ = _loop("circle", True, steps=80, tamper=_cold_warm_starts)
    layers, _, _ = _loop("circle", False, steps=80, tamper=_cold_warm_starts)
    _same(fused, layers)
    assert set(runs) == {F.DONE} and len(runs) == 79


def test_a_fallback_s_warning_points_at_the_controller_s_caller():
    scenario, controller = _controller("circle", True)
    x = np.array(scenario.initial_state, float)
    for k in range(4):
        if k == 2:
            controller.tracker.core._bound_slack[:] = -1.0
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            x = euler_step(x, controller.step(x, k * scenario.dt), scenario.dt)
        if k == 2:
            assert controller.info.tracker.fallback
            assert [w.filename for w in caught] == [__file__], [str(w.message) for w in caught]


def _rescue_warnings(layer, fused, stalls):
    """Where the rescue warnings of a circle's sample 2 point: that sample's QPs in
    ``layer`` fail on DAQP and OSQP rescues them; with ``stalls`` every plan stalls."""
    scenario, controller = _controller("circle", fused, rescue="osqp")
    if stalls:
        _stalling(layer)(controller)
    core = getattr(controller, layer).core
    solve = core.backend.feedback
    x = np.array(scenario.initial_state, float)
    for k in range(3):
        if k == 2:
            core.backend.feedback = lambda warm: rti_mpc.SolverStatus.MAX_ITER_REACHED
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            x = euler_step(x, controller.step(x, k * scenario.dt), scenario.dt)
        core.backend.feedback = solve
    info = getattr(controller.info, layer)
    assert info.qp_count == (2 if stalls else 1) and info.rescued and not info.fallback
    assert (controller._fused is not None) is fused
    return [(w.filename, w.lineno) for w in caught]


@pytest.mark.parametrize("layer", ["replanner", "tracker"])
def test_a_stalled_plan_s_rescued_second_qp_warns_where_any_rescue_does(layer):
    """Through the compiled call the warning points at the controller's caller (here); on
    the layers' path where that path's rescues point (one warning a streak, either way)."""
    fused = _rescue_warnings(layer, True, stalls=True)
    assert [name for name, _ in fused] == [__file__]
    assert _rescue_warnings(layer, False, stalls=True) == _rescue_warnings(layer, False,
                                                                           stalls=False)


def test_the_fused_feedback_reports_the_layers_times():
    _, _, controller = _loop("circle", True, steps=40)
    info = controller.info
    for layer in (info.replanner, info.tracker):
        assert 0.0 < layer.qp_time < layer.feedback_time < info.feedback_time
    assert info.replanner.feedback_time + info.tracker.feedback_time <= info.feedback_time * 1.01
    assert info.tracker.preparation_time > 0.0


def test_the_cycle_counter_is_calibrated_against_the_clock():
    period = seconds_per_tick()
    if platform.machine().lower() not in ("x86_64", "amd64"):
        # no counter to trust: no fused feedback
        assert period == 0.0
        _, _, controller = _loop("circle", True, steps=3)
        assert controller._fused is None
        return
    assert 1e-11 < period < 1e-8  # a counter of 0.1 to 100 GHz
    t0, c0 = time.perf_counter_ns(), F.now()
    while time.perf_counter_ns() - t0 < 20_000_000:
        pass
    t1, c1 = time.perf_counter_ns(), F.now()
    assert (c1 - c0) * period == pytest.approx((t1 - t0) * 1e-9, rel=0.02)
