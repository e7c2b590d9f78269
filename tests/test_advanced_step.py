"""The advanced step (``SolverSettings.advanced_step``): one QP at the predicted state in
the preparation, the feedback's one QP from the linearisation at its solution.

The references: a layer with two SQP iterations per sample, which the advanced step must
equal wherever the prediction comes true; a layer without the option, which a failed
preparation QP must leave the sample to; the stress runner's converged loop on the
hairpin.
"""

from __future__ import annotations

import dataclasses
import importlib.util
from pathlib import Path

import numpy as np
import pytest
from closed_loop import phased_loop, replanner

import rti_mpc
from rti_mpc.backends import SolverStatus
from rti_mpc.model import euler_step

SCENES = Path(__file__).resolve().parent / "stress_scenes"
RUNNER = Path(__file__).resolve().parents[1] / "bench" / "stress" / "run.py"

# Where a preparation QP is dropped or made anew, the layer must give the numbers it gives
# without it (or of one preparation with the new data). DAQP is exact and keeps no duals:
# to the bit. OSQP, converged tightly, to 1e-6 in metres and the inputs' units: its rho is
# reset after a failure and is the first advance's in a redo (measured: up to 3e-7).
_TIGHT = {"daqp": {}, "osqp": dict(eps_abs=1e-10, eps_rel=1e-10, max_iter=100000)}
_TOLERANCE = {"daqp": 0.0, "osqp": 1e-6}


def _hairpin(backend: str = "daqp") -> rti_mpc.Scenario:
    # the advanced step alone: a stalled plan's QP (stall_iterations) would add a QP to
    # some samples of one layer and not of the layer it is compared with
    return rti_mpc.load_scenario(str(SCENES / "hairpin.toml")).with_solver(backend=backend,
                                                                          stall_iterations=0)


# (backend, OSQP's equilibration passes or None for the default, rescues expected): with 10
# passes some of OSQP's "solved" hairpin QPs miss their bounds and are rescued, in the
# preparation too, so the bookkeeping of rescues is checked there; the default solves all
@pytest.mark.parametrize(("backend", "scaling", "rescues"),
                         [("daqp", None, False), ("osqp", None, False), ("osqp", 10, True)])
def test_where_the_prediction_comes_true_it_is_a_second_sqp_iteration(backend, scaling, rescues):
    """A re-planner whose every measurement is the state it predicted and whose input is
    its own first one: the preparation's QP is then the first of two SQP iterations at the
    measurement, so the plans equal a two-iteration layer's; a one-QP layer's differ."""
    scenario = _hairpin(backend)
    if scaling is not None:
        scenario = scenario.with_solver(scaling=scaling)
    advanced = replanner(scenario, advanced_step=True)
    twice = replanner(scenario, sqp_iterations=2)
    once = replanner(scenario)
    solves = _record_solves(advanced.core)
    eta, u_prev = np.array(scenario.initial_state, dtype=float), np.zeros(3)
    apart, rescued = 0.0, 0
    for n in range(200):
        t = n * scenario.dt
        solves.clear()
        plan = advanced.step(eta, t, u_prev).copy()
        np.testing.assert_array_equal(plan, twice.step(eta, t, u_prev))
        apart = max(apart, float(np.abs(plan - once.step(eta, t, u_prev)).max()))
        info = advanced.info
        if n:
            assert info.advanced_status is SolverStatus.SOLVED
            assert info.qp_count == twice.info.qp_count == 2
        else:  # the cold first sample has nothing to predict from
            assert info.advanced_status is SolverStatus.NOT_RUN
        # the step information holds both phases' solves, the rescue's among them
        assert info.iterations == sum(i for _, i, _ in solves) == twice.info.iterations
        assert info.qp_time == pytest.approx(sum(seconds for *_, seconds in solves), rel=1e-12)
        assert info.rescued == twice.info.rescued == any(name != backend for name, *_ in solves)
        rescued += info.rescued
        eta, u_prev = plan[1].copy(), advanced.core.w_solution[0].copy()
    assert apart > 1e-2  # the option is not a no-op on this scene
    # OSQP's inaccurate QPs are rescued in the preparation as in the feedback (exactly)
    assert advanced.info.rescue_count == twice.info.rescue_count >= rescued
    assert (rescued > 0) == rescues


def _record_solves(core) -> list:
    """Every backend solve of ``core`` (the primary's and the rescue's) as (name,
    iterations, seconds), appended as it happens."""
    solves = []
    for backend in filter(None, (core.backend, core.rescue)):
        def recorded(warm_start, backend=backend, solve=backend.feedback):
            status = solve(warm_start)
            solves.append((backend.name, backend.iterations, backend.solve_time))
            return status
        backend.feedback = recorded
    return solves


def test_the_feedback_solves_one_qp_and_the_preparation_the_other():
    scenario = _hairpin().with_solver(("replanner",), advanced_step=True)
    controller = rti_mpc.Controller.from_scenario(scenario)
    core = controller.replanner.core
    calls = []
    solve = core.backend.feedback

    def counted(warm_start):
        calls.append(phase)
        return solve(warm_start)
    core.backend.feedback = counted
    x = np.array(scenario.initial_state, dtype=float)
    for n in range(40):
        calls.clear()
        phase = "prepare"
        last = _fields(controller.replanner.info)
        controller.prepare(n * scenario.dt)
        # until the feedback the step information is the last step's
        assert _fields(controller.replanner.info) == last
        phase = "feedback"
        nu = controller.feedback(x)
        if n == 0:  # cold: nothing predicted, every QP waits for the measurement
            assert calls and set(calls) == {"feedback"}
        else:
            assert calls == ["prepare", "feedback"]
        assert controller.tracker.info.advanced_status is SolverStatus.NOT_RUN
        x = euler_step(x, nu, scenario.dt)
    info = controller.replanner.info
    assert info.qp_count == 2 and info.preparation_time > 0 and info.feedback_time > 0


def _fields(info) -> tuple:
    return info.status, info.iterations, info.qp_count, info.qp_time, info.rescued, info.objective


@pytest.mark.parametrize(("backend", "rescue"), [("daqp", None), ("osqp", None),
                                                 ("osqp", "daqp")])
@pytest.mark.parametrize("failure", ["max_iter", "out_of_bounds"])
def test_a_failed_preparation_qp_leaves_the_sample_as_without_it(failure, backend, rescue):
    """A QP of the preparation that fails, or whose inputs miss their bounds (on the
    rescue backend too, where there is one), is dropped: the layer retraces one without
    the option (the same warm start: OSQP's duals are put back) and says so in
    ``advanced_status``; it is no fallback."""
    scenario = _hairpin()
    result = rti_mpc.simulate(scenario, steps=200)
    states, inputs = result.states, result.inputs
    tight = _TIGHT[backend]
    advanced = replanner(scenario, advanced_step=True, rescue=rescue, backend=backend, **tight)
    plain = replanner(scenario, rescue=None, backend=backend, **tight)
    core = advanced.core
    preparing = [False]

    duals_before = []

    def failing(solve):
        def solved_badly(warm_start):
            if not preparing[0]:
                return solve(warm_start)
            if not duals_before and hasattr(core.backend, "y"):
                duals_before.append(core.backend.y.copy())  # the shifted duals
            # either way the backend has written an iterate the core must not act on
            status = solve(warm_start)
            if failure == "max_iter":
                return SolverStatus.MAX_ITER_REACHED
            core.qp.w[0, 0] = 3.0 * core.qp.u_upper[0]
            return status
        return solved_badly
    for solver in filter(None, (core.backend, core.rescue)):
        solver.feedback = failing(solver.feedback)
    prepare = core.prepare

    def flagged(*args, **kwargs):
        preparing[0] = True
        duals_before.clear()
        try:
            prepare(*args, **kwargs)
        finally:
            preparing[0] = False
        if duals_before:  # OSQP's: the feedback warm-starts from them, not from zero
            np.testing.assert_array_equal(core.backend.y, duals_before[0])
    core.prepare = flagged
    expected = (SolverStatus.MAX_ITER_REACHED if failure == "max_iter"
                else SolverStatus.SOLVED_INACCURATE)
    for n in range(states.shape[0] - 1):
        t, u_prev = n * scenario.dt, inputs[n - 1] if n else np.zeros(3)
        plan = advanced.step(states[n], t, u_prev).copy()
        np.testing.assert_allclose(plan, plain.step(states[n], t, u_prev), rtol=0,
                                   atol=_TOLERANCE[backend])
        assert advanced.info.status is SolverStatus.SOLVED and not advanced.info.fallback
        assert advanced.info.advanced_status is (expected if n else SolverStatus.NOT_RUN)
    assert advanced.info.fallback_count == 0 and advanced.info.rescue_count == 0


@pytest.mark.parametrize("layers", ["replanner", "both"])
@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_in_a_controller_each_layer_advances_once_a_sample(backend, layers):
    """The tracker's advanced step runs once its plan is in (``refresh_gradient``), the
    re-planner's in ``prepare``: one preparation QP each, never one made with old data."""
    scenario = _hairpin(backend)
    if layers == "both":
        scenario = scenario.with_solver(advanced_step=True)
    scenario = dataclasses.replace(scenario.with_solver(("replanner",), advanced_step=True),
                                   steps=160)
    _, controller = phased_loop(scenario, True)
    assert controller.replanner.info.advanced_status is SolverStatus.SOLVED
    assert controller.replanner.info.qp_count == 2
    tracked = controller.tracker.info
    assert tracked.advanced_status is (SolverStatus.SOLVED if layers == "both"
                                       else SolverStatus.NOT_RUN)
    assert tracked.qp_count == (2 if layers == "both" else 1)




@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_a_second_prepare_makes_the_advanced_step_anew(backend):
    """New data before the feedback (``prepare`` again, here for another time): the
    layer gives what one preparation with the new data gives, and counts every QP."""
    scenario = _hairpin()
    result = rti_mpc.simulate(scenario, steps=160)
    twice = replanner(scenario, advanced_step=True, backend=backend, **_TIGHT[backend])
    once = replanner(scenario, advanced_step=True, backend=backend, **_TIGHT[backend])
    for n in range(result.steps):
        t, u_prev = n * scenario.dt, result.inputs[n - 1] if n else np.zeros(3)
        twice.prepare(max(t - 0.5, 0.0), u_prev)
        twice.prepare(t, u_prev)
        plan = twice.feedback(result.states[n])
        np.testing.assert_allclose(plan, once.step(result.states[n], t, u_prev), rtol=0,
                                   atol=_TOLERANCE[backend])
        if n:
            assert twice.info.qp_count == 3 and once.info.qp_count == 2


@pytest.mark.parametrize("late_plan", ["update_plan", "prepare_again"])
@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_a_plan_after_the_tracker_s_preparation_makes_the_advanced_step_anew(backend, late_plan):
    """``Tracker.prepare`` with the last plan, then ``update_plan`` with the new one (or
    ``prepare(plan_follows=True)``, then ``prepare`` with the new one): the numbers of
    ``step`` with the new plan (the advanced step made again, or made at last)."""
    settings = rti_mpc.TrackerSettings(solver=rti_mpc.SolverSettings(
        backend=backend, advanced_step=True, **_TIGHT[backend]))
    late, direct = rti_mpc.Tracker(settings), rti_mpc.Tracker(settings)
    eta, last_plan = np.zeros(3), None
    for n in range(120):
        times = (n + np.arange(settings.horizon + 1)) * settings.dt
        # a plan that turns: the advanced step has something to do
        plan = np.column_stack([2.0 * np.sin(0.3 * times), 2.0 - 2.0 * np.cos(0.3 * times),
                                0.3 * times])
        first = plan if last_plan is None else last_plan
        if late_plan == "update_plan":
            late.prepare(first)
            late.update_plan(plan)
        else:  # the first preparation leaves its advanced step to the plan that follows
            late.prepare(first, plan_follows=True)
            late.prepare(plan)
        nu = late.feedback(eta).copy()
        np.testing.assert_allclose(nu, direct.step(eta, plan), rtol=0,
                                   atol=_TOLERANCE[backend])
        if n:
            assert late.info.advanced_status is SolverStatus.SOLVED
            assert late.info.qp_count == (3 if late_plan == "update_plan" else 2)
            assert direct.info.qp_count == 2
        last_plan = plan
        eta = euler_step(eta, nu, settings.dt)


def test_a_cold_restart_after_advanced_steps_starts_clean():
    scenario = _hairpin()
    layer = replanner(scenario, advanced_step=True)
    eta, u_prev = np.array(scenario.initial_state, dtype=float), np.zeros(3)
    for n in range(60):
        if n == 30:
            layer.reset()
        plan = layer.step(eta, n * scenario.dt, u_prev)
        cold = n in (0, 30)
        assert layer.info.qp_count == (scenario.replanner.solver.first_step_iterations
                                       if cold else 2)
        assert layer.info.advanced_status is (SolverStatus.NOT_RUN if cold
                                              else SolverStatus.SOLVED)
        eta, u_prev = plan[1].copy(), layer.core.w_solution[0].copy()


def test_the_scenario_key_sets_one_layer(tmp_path):
    text = (SCENES / "hairpin.toml").read_text() + "\n[replanner.solver]\nadvanced_step = true\n"
    path = tmp_path / "hairpin_advanced.toml"
    path.write_text(text)
    scenario = rti_mpc.load_scenario(str(path))
    assert scenario.replanner.solver.advanced_step is True
    assert scenario.tracker.solver.advanced_step is False
    assert rti_mpc.SolverSettings().advanced_step is False  # the default, as in the file


def _load_runner():
    spec = importlib.util.spec_from_file_location("stress_run", RUNNER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_on_the_hairpin_the_advanced_step_meets_the_stress_rms_criterion():
    """One Gauss-Newton step per sample decides to back out of the U a sample late (1.515
    times the converged loop's RMS before a stalled plan's QP, ``stall_iterations``, was
    the default); one more in the preparation decides in time. Measured: 1.20x without
    the stalled plan's QP."""
    run = _load_runner()
    # the advanced step alone, without a stalled plan's QP (which passes the hairpin itself)
    row = run.evaluate("hairpin", SCENES / "hairpin.toml", "daqp", "euler", steps=320,
                       advanced_step=True, solver=dict(stall_iterations=0))
    for criterion in run.CRITERIA:
        assert row["criteria"][criterion]["ok"] is not False, (criterion, row["criteria"][criterion])
    assert row["rt"]["rms_m"] <= 1.3 * row["conv"]["rms_m"]
