"""What the core checks in a "solved" QP before acting on it, and when it solves once more.

- ``SolverSettings.bound_tolerance``: a solution whose free inputs miss their box or rate
  band by more than that share of the bound is not acted on (``SOLVED_INACCURATE``):
  the rescue backend solves the QP, or the layer falls back to the shifted previous
  solution, never to the inaccurate one.
- ``SolverSettings.extra_iterations``: where the solution's positions stray from the
  model by more than ``linearisation_tolerance`` of a sample's way, the sample solves a
  second QP, exactly as a layer with one more SQP iteration would.
- ``SolverSettings.stall_iterations``: where the solution's plan stalls (a stage advancing
  less than ``stall_share`` of its due), likewise.

The references are computed here: the shifted, clipped previous inputs in numpy; the
defect from :func:`rti_mpc.model.euler_step`; the stall from the plan's and the
reference's stage ways in numpy; a layer that runs one more SQP iteration.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from closed_loop import replanner
from hypothesis import given
from hypothesis import settings as hypothesis_settings
from hypothesis import strategies as st

import rti_mpc
from rti_mpc import SolverSettings, Tracker, TrackerSettings
from rti_mpc._kernels import plan_stalls, position_defect
from rti_mpc._kernels.sparse import scale_iterate, unscale_iterate
from rti_mpc.backends import SolverStatus
from rti_mpc.backends.osqp_backend import OsqpBackend
from rti_mpc.model import euler_step

SCENES = Path(__file__).resolve().parent / "stress_scenes"


# --------------------------------------------------------------------------- bound check


def _tracker_run(solver: SolverSettings, corrupt_from: int, share: float, steps: int):
    """A tracker following a straight plan at 0.6 m/s; from step ``corrupt_from`` on its
    backend's solutions miss a bound by ``share`` (see :func:`_corrupt`).

    Yields (step, tracker, output) after each step, the output before the vehicle moves.
    """
    settings = TrackerSettings(solver=solver)
    tracker = Tracker(settings)
    eta = np.zeros(3)
    for n in range(steps):
        if n == corrupt_from:
            _corrupt(tracker.core, share)
        times = (n + np.arange(settings.horizon + 1)) * settings.dt
        plan = np.column_stack([0.6 * times, 0.2 * np.ones_like(times), np.zeros_like(times)])
        nu = tracker.step(eta, plan).copy()
        yield n, tracker, nu
        eta = euler_step(eta, nu, settings.dt)


def _corrupt(core, share: float, backend=None, rate: bool = False) -> None:
    """Make ``backend``'s (the core's) solved first surge input miss its upper bound by
    ``share`` of it, or with ``rate`` its rate band (from the last applied input)."""
    backend = core.backend if backend is None else backend
    solve = backend.feedback

    def feedback(warm_start):
        status = solve(warm_start)
        if status is SolverStatus.SOLVED:
            qp = core.qp
            miss = share * qp.u_upper[0]
            qp.w[0, 0] = (qp.u_prev[0] + qp.rate_step[0] + miss) if rate else qp.u_upper[0] + miss
        return status
    backend.feedback = feedback


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
def test_an_input_outside_its_bound_is_rescued(backend):
    solver = SolverSettings(backend=backend, rescue="daqp" if backend == "osqp" else "osqp")
    for n, tracker, _ in _tracker_run(solver, 6, 10 * solver.bound_tolerance, 12):
        info = tracker.info
        assert info.rescued is (n >= 6)
        assert not info.fallback and info.status is SolverStatus.SOLVED
        upper = tracker.core.qp.u_upper
        assert np.all(tracker.core.w_solution <= upper * (1 + solver.bound_tolerance))
    assert tracker.info.rescue_count == 6


def test_without_a_rescue_an_input_outside_its_bound_falls_back_to_the_shifted_solution():
    solver = SolverSettings(rescue=None)
    solutions = {}
    for n, tracker, nu in _tracker_run(solver, 6, 10 * solver.bound_tolerance, 8):
        solutions[n] = tracker.core.w_solution.copy()
        info = tracker.info
        assert info.fallback is (n >= 6)
        if n >= 6:
            assert info.status is SolverStatus.SOLVED_INACCURATE
            # the shifted previous inputs, clipped into the box (no rate bounds here)
            upper = tracker.core.qp.u_upper
            previous = solutions[n - 1]
            shifted = np.clip(np.vstack([previous[1:], previous[-1:]]), -upper, upper)
            np.testing.assert_array_equal(solutions[n], shifted)
            assert np.all(np.abs(nu) <= upper)


def test_a_refused_rescue_is_a_fallback_not_a_rescue():
    solver = SolverSettings()
    for n, tracker, _ in _tracker_run(solver, 6, 10 * solver.bound_tolerance, 8):
        if n == 5:
            _corrupt(tracker.core, 10 * solver.bound_tolerance, backend=tracker.core.rescue)
        info = tracker.info
        assert info.fallback is (n >= 6) and not info.rescued
        if n >= 6:
            assert info.status is SolverStatus.SOLVED_INACCURATE
    assert tracker.info.rescue_count == 0 and tracker.info.fallback_count == 2


def test_an_increment_outside_its_rate_band_is_refused():
    solver = SolverSettings(rescue=None)
    settings = TrackerSettings(limits=rti_mpc.Limits(1.0, 0.5, 0.5, du=2.0), solver=solver)
    tolerance = solver.bound_tolerance
    for share, refused in ((0.5 * tolerance, False), (2 * tolerance, True)):
        tracker = Tracker(settings)
        eta = np.zeros(3)
        for n in range(7):
            if n == 6:
                _corrupt(tracker.core, share, rate=True)
            times = (n + np.arange(settings.horizon + 1)) * settings.dt
            plan = np.column_stack([0.6 * times, 0.2 * np.ones_like(times),
                                    np.zeros_like(times)])
            nu = tracker.step(eta, plan).copy()
            eta = euler_step(eta, nu, settings.dt)
        assert tracker.info.fallback is refused
        assert tracker.core.qp.rate_step[0] < tracker.core.qp.u_upper[0]  # the band binds


@pytest.mark.parametrize("share, tolerance, accepted", [
    (0.5e-3, 1e-3, True),     # inside the tolerance: acted on as solved
    (2e-3, 1e-3, False),
    (0.5, math.inf, True),    # no check
])
def test_the_bound_tolerance_is_a_share_of_the_bound(share, tolerance, accepted):
    solver = SolverSettings(bound_tolerance=tolerance, rescue=None)
    for n, tracker, nu in _tracker_run(solver, 6, share, 7):
        pass
    info = tracker.info
    upper = tracker.core.qp.u_upper[0]
    assert info.fallback is not accepted
    if accepted:
        assert info.status is SolverStatus.SOLVED
        assert tracker.core.w_solution[0, 0] == upper * (1 + share)
        # the command is clipped into the box all the same
        assert nu[0] == upper


# --------------------------------------------------------------------------- extra iterations


def test_position_defect_against_the_model_step():
    rng = np.random.default_rng(4)
    model = TrackerSettings().prediction_model
    functions = model.kernel_functions
    for _ in range(20):
        x = rng.normal(size=(10, 3)) * [3.0, 3.0, 2.0]
        w = rng.normal(size=(4, 3))
        expected = max(
            float(np.hypot(*(euler_step(x[k], w[min(k, 3)], 0.1)[:2] - x[k + 1, :2])))
            for k in range(9))
        assert position_defect(functions, x, w, 0.1, 0, 1, np.zeros(3), np.zeros(3)) == pytest.approx(
            expected, rel=1e-12)
    # states that follow the model have no defect
    x[0] = [1.0, -2.0, 0.3]
    for k in range(9):
        x[k + 1] = euler_step(x[k], w[min(k, 3)], 0.1)
    assert position_defect(functions, x, w, 0.1, 0, 1, np.zeros(3), np.zeros(3)) <= 1e-12
    # ... and states that follow the model plus a constant offset have none against it
    offset = np.array([0.02, -0.01, 0.0])
    for k in range(9):
        x[k + 1] = euler_step(x[k], w[min(k, 3)], 0.1) + offset
    assert position_defect(functions, x, w, 0.1, 0, 1, offset, np.zeros(3)) <= 1e-12
    assert position_defect(functions, x, w, 0.1, 0, 1, np.zeros(3), np.zeros(3)) == pytest.approx(
        np.hypot(0.02, 0.01), rel=1e-9)


def _hairpin_measurements(**solver):
    """The hairpin stress scene's closed loop: measured states and applied inputs.

    Without a stalled plan's QP unless ``solver`` says otherwise: the extra iterations'
    tests see theirs alone.
    """
    scenario = rti_mpc.load_scenario(str(SCENES / "hairpin.toml")).with_solver(
        backend="daqp", **{"stall_iterations": 0, **solver})
    result = rti_mpc.simulate(scenario, steps=200)
    return scenario, result.states, result.inputs


@pytest.mark.parametrize("backend", ["daqp", "osqp"])
def test_an_extra_iteration_is_one_more_sqp_iteration_where_the_model_strays(backend):
    scenario, states, inputs = _hairpin_measurements()
    scenario = scenario.with_solver(backend=backend)
    extra = replanner(scenario, extra_iterations=1)
    single = replanner(scenario)
    assert single.core.solver_settings.extra_iterations == 0  # the default
    triggered = None
    for n in range(states.shape[0] - 1):
        t, u_prev = n * scenario.dt, inputs[n - 1] if n else np.zeros(3)
        if triggered is None:
            # until the first extra QP both do the same; there the single-QP layer is
            # given a second SQP iteration for this one sample
            last = single.core.solver_settings
            single.core.solver_settings = dataclasses.replace(last, sqp_iterations=2)
            probe = extra.step(states[n], t, u_prev).copy()
            if extra.info.qp_count == 2:
                triggered = n
                assert np.array_equal(probe, single.step(states[n], t, u_prev))
                break
            single.core.solver_settings = last
            assert np.array_equal(probe, single.step(states[n], t, u_prev))
            assert single.info.qp_count == (last.first_step_iterations if n == 0 else 1)
    assert triggered is not None and triggered > 1  # the turn, not the cold start


@pytest.mark.parametrize("trigger", ["extra", "stall"])
def test_a_failed_extra_qp_keeps_the_sample_s_solution(trigger):
    """An extra QP that fails (no rescue), where the model strays or where the plan stalls,
    is no fallback: the sample keeps its first solution, so the layer retraces one without
    extra QPs to the bit (DAQP keeps no duals to reset)."""
    if trigger == "extra":
        scenario, states, inputs = _hairpin_measurements()
        extra = replanner(scenario, extra_iterations=1, rescue=None)
        single = replanner(scenario, rescue=None)
    else:
        scenario, states, inputs = _hairpin_measurements(stall_iterations=1)
        extra = replanner(scenario, rescue=None)
        single = replanner(scenario, rescue=None, stall_iterations=0)
    solve, core = extra.core.backend.feedback, extra.core
    solved = [0]  # QPs of this sample

    def failing_second(warm_start):
        solved[0] += 1
        # after the cold first sample (its QPs are planned ones), a sample's second QP fails
        if core.info.steps >= 1 and solved[0] >= 2:
            return SolverStatus.MAX_ITER_REACHED
        return solve(warm_start)
    core.backend.feedback = failing_second
    tried = 0
    for n in range(states.shape[0] - 1):
        t, u_prev = n * scenario.dt, inputs[n - 1] if n else np.zeros(3)
        solved[0] = 0
        plan = extra.step(states[n], t, u_prev).copy()
        tried += n > 0 and extra.info.qp_count == 2
        assert np.array_equal(plan, single.step(states[n], t, u_prev))
        assert not extra.info.fallback and extra.info.status is SolverStatus.SOLVED
        assert extra.info.objective == single.info.objective
    assert tried > 0 and extra.info.fallback_count == 0


def test_an_estimated_disturbance_is_not_a_straying_model():
    """With the offset-free estimate the QP predicts with f + d: its solution follows that,
    so a steady current makes no extra QPs."""
    settings = TrackerSettings(disturbance_time_constant=1.0,
                               solver=SolverSettings(backend="daqp", extra_iterations=1))
    tracker = Tracker(settings)
    eta, drift = np.zeros(3), np.array([0.0, 0.2 * settings.dt, 0.0])
    extra = 0
    for n in range(120):
        times = (n + np.arange(settings.horizon + 1)) * settings.dt
        plan = np.column_stack([0.6 * times, np.zeros_like(times), np.zeros_like(times)])
        nu = tracker.step(eta, plan).copy()
        extra += n > 0 and tracker.info.qp_count == 2
        eta = euler_step(eta, nu, settings.dt) + drift  # a 0.2 m/s current across the line
    assert extra <= 3, extra


def test_no_extra_iteration_with_zero_budget_and_a_few_in_the_hairpin():
    scenario, states, inputs = _hairpin_measurements()
    counts = {}
    for budget in (0, 1):
        layer = replanner(scenario, extra_iterations=budget)
        qps = []
        for n in range(states.shape[0] - 1):
            layer.step(states[n], n * scenario.dt, inputs[n - 1] if n else np.zeros(3))
            qps.append(layer.info.qp_count)
        qps = qps[1:]  # the cold first sample solves first_step_iterations QPs
        counts[budget] = np.bincount(qps, minlength=3)[:3]
    assert counts[0][2] == 0 and counts[0][1] == len(qps)
    # the turn only: measured 5 of 199 samples at the default tolerance
    assert 0 < counts[1][2] <= 0.1 * len(qps)


# --------------------------------------------------------------------------- stalled plans


def _stalls(plan, reference, stage_way, share):
    """The stall rule in numpy: stages whose reference moves at least share * stage_way and
    whose plan advances less than share of the shorter of the two ways."""
    plan_way = np.hypot(*np.diff(plan[:, :2], axis=0).T)
    reference_way = np.hypot(*np.diff(reference[:, :2], axis=0).T)
    judged = reference_way >= share * stage_way
    return bool(np.any(judged & (plan_way < share * np.minimum(reference_way, stage_way))))


@st.composite
def _plans(draw):
    n = draw(st.integers(2, 12))
    way = st.floats(0.0, 0.3, allow_nan=False)
    angle = st.floats(-math.pi, math.pi, allow_nan=False)
    rows = []
    for _ in range(2):
        steps = np.array([draw(way) for _ in range(n)])
        headings = np.array([draw(angle) for _ in range(n)])
        xy = np.vstack([[draw(st.floats(-50, 50)), draw(st.floats(-50, 50))],
                        np.column_stack([steps * np.cos(headings), steps * np.sin(headings)])])
        rows.append(np.column_stack([np.cumsum(xy, axis=0), np.zeros(n + 1)]))
    return rows[0], rows[1], draw(st.floats(0.01, 0.3)), draw(st.floats(0.05, 1.0))


@hypothesis_settings(max_examples=300, deadline=None)
@given(_plans())
def test_the_stall_kernel_is_the_rule(case):
    plan, reference, stage_way, share = case
    assert plan_stalls(plan, reference, 0, 1, stage_way, share) == _stalls(
        plan, reference, stage_way, share)


@pytest.mark.parametrize("plan_speed, reference_speed, stalled", [
    (0.0, 2.4, True),     # halted, the reference at speed
    (0.9, 2.4, False),    # 0.9 m/s against a due of 2.4: above 0.3 of it
    (0.6, 2.4, True),
    (2.0, 5.0, False),    # trailing a reference faster than the bound (2.5 m/s) near the bound
    (0.6, 5.0, True),     # ... or far below it: the due is the bound's way
    (0.0, 0.5, False),    # a reference creeping at a fifth of the bound is not judged
    (0.0, 0.0, False),
])
def test_what_counts_as_a_stall(plan_speed, reference_speed, stalled):
    dt, share, stage_way = 0.05, 0.3, 2.5 * 0.05
    t = np.arange(13) * dt
    plan = np.column_stack([plan_speed * t, np.zeros(13), np.zeros(13)])
    reference = np.column_stack([reference_speed * t, np.ones(13), np.zeros(13)])
    assert plan_stalls(plan, reference, 0, 1, stage_way, share) is stalled


def test_a_stalled_plan_gets_one_more_sqp_iteration():
    """Where the default's plan stalls (the hairpin's, in front of the obstacle inside the
    U) its sample solves exactly what a layer with two SQP iterations there solves."""
    scenario, states, inputs = _hairpin_measurements(stall_iterations=1)
    stalling = replanner(scenario)
    plain = replanner(scenario, stall_iterations=0)
    assert stalling.core.solver_settings.stall_iterations == 1  # the default
    seen = []
    for n in range(states.shape[0] - 1):
        t, u_prev = n * scenario.dt, inputs[n - 1] if n else np.zeros(3)
        last = plain.core.solver_settings
        probe = stalling.step(states[n], t, u_prev).copy()
        if n and stalling.info.qp_count == 2:
            seen.append(n)
            plain.core.solver_settings = dataclasses.replace(last, sqp_iterations=2)
        np.testing.assert_array_equal(probe, plain.step(states[n], t, u_prev))
        plain.core.solver_settings = last
    # the dance in front of the point obstacle, 5.7-6.9 s into the run, and nowhere else
    times = np.array(seen) * scenario.dt
    assert 3 <= len(seen) <= 0.1 * states.shape[0] and times.min() > 5.5 and times.max() < 7.0


def test_a_stall_qp_follows_only_a_stalled_plan():
    """Each sample's first solution is judged by the numpy rule on the very arrays the core
    judges, and a second QP is solved exactly where the rule says stalled."""
    scenario, states, inputs = _hairpin_measurements(stall_iterations=1)
    layer = replanner(scenario)
    core, share = layer.core, scenario.replanner.solver.stall_share
    verdicts = []
    judged = core._stalls

    def spy():
        verdict = judged()
        assert verdict is _stalls(core.qp.x, layer.cost.reference, core._stage_way, share)
        verdicts.append(verdict)
        return verdict
    core._stalls = spy
    stalled = 0
    for n in range(states.shape[0] - 1):
        verdicts.clear()
        layer.step(states[n], n * scenario.dt, inputs[n - 1] if n else np.zeros(3))
        if n:  # the cold first sample solves first_step_iterations QPs and judges none
            # one judgement a sample (its first QP's; a budget of 1 judges no more)
            assert verdicts == [layer.info.qp_count == 2], n
            stalled += verdicts[0]
    assert stalled >= 3


@pytest.mark.parametrize("budget", [0, 1, 2])
def test_the_stall_budget_bounds_the_qps_of_a_sample(budget):
    scenario, states, inputs = _hairpin_measurements(stall_iterations=1)
    layer = replanner(scenario, stall_iterations=budget)
    counts = []
    for n in range(states.shape[0] - 1):
        layer.step(states[n], n * scenario.dt, inputs[n - 1] if n else np.zeros(3))
        counts.append(layer.info.qp_count)
    # past the cold first sample: up to the budget's QPs more where the plan stalls
    assert max(counts[1:]) == 1 + budget


# --------------------------------------------------------------------------- scaled iterates


def test_a_scaled_solution_comes_back_whole_or_not_at_all():
    rng = np.random.default_rng(7)
    d, e = rng.uniform(0.1, 10.0, 6), rng.uniform(0.1, 10.0, 4)
    z, y = rng.normal(size=6), rng.normal(size=4)
    zs, ys = np.empty(6), np.empty(4)
    scale_iterate(z, d, y, e, zs, ys)
    np.testing.assert_allclose(zs, z / d, rtol=1e-15)
    np.testing.assert_allclose(ys, y * e, rtol=1e-15)
    z_back, y_back = np.empty(6), np.empty(4)
    assert unscale_iterate(zs, ys, d, e, z_back, y_back)
    np.testing.assert_allclose(z_back, z, rtol=1e-14)
    np.testing.assert_allclose(y_back, y, rtol=1e-14)
    # a non-finite entry anywhere: nothing is written (the fallback starts from z)
    zs[4] = math.nan
    kept = z_back.copy()
    assert not unscale_iterate(zs, ys, d, e, z_back, y_back)
    np.testing.assert_array_equal(z_back, kept)


def test_simulate_records_the_rescued_steps_of_each_layer(monkeypatch):
    """``SimResult.rescued`` is each layer's ``info.rescued``, step by step: with the
    re-planner's OSQP failing every QP (the layer with clearance rows), DAQP solves them;
    the tracker's own OSQP solves all of its QPs."""
    scenario = rti_mpc.load_scenario("circle")
    assert not rti_mpc.simulate(scenario, steps=40).rescued.any()
    solve = OsqpBackend.feedback

    def failing_on_the_replanner(self, warm_start):
        if self.qp.n_rows > 0:
            return SolverStatus.MAX_ITER_REACHED
        return solve(self, warm_start)
    monkeypatch.setattr(OsqpBackend, "feedback", failing_on_the_replanner)
    with pytest.warns(rti_mpc.RtiMpcWarning, match="rescue"):
        result = rti_mpc.simulate(scenario, steps=40)
    assert result.rescued.shape == (40, 2)
    assert result.rescued[:, 0].all() and not result.rescued[:, 1].any()
    assert not result.fallback.any()
