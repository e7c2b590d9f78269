"""A user's model (the unicycle of ``examples/custom_model.py``) on the core, against SLSQP.

The reference is written here from the problem statement in plain numpy: single
shooting over the free inputs of the same tracking NLP, solved by SciPy's SLSQP.
"""

from __future__ import annotations

import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize

import rti_mpc

_SPEC = importlib.util.spec_from_file_location(
    "custom_model", Path(__file__).resolve().parents[1] / "examples" / "custom_model.py"
)
custom_model = importlib.util.module_from_spec(_SPEC)
# registered before it runs: numba's cache records the module its kernels live in, and
# one missing from sys.modules is recorded as '<dynamic>', which the next run (loading
# the cache) cannot import
sys.modules[_SPEC.name] = custom_model
_SPEC.loader.exec_module(custom_model)
MODEL = custom_model.unicycle_model()


def plain_unicycle(x, u, dt):
    return np.array([x[0] + dt * u[0] * math.cos(x[2]), x[1] + dt * u[0] * math.sin(x[2]),
                     x[2] + dt * u[1]])


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=3, max_size=3),
       st.lists(st.floats(-3, 3), min_size=2, max_size=2), st.floats(0.01, 0.5))
def test_unicycle_jacobians_match_finite_differences(x, u, dt):
    assert rti_mpc.check_jacobians(MODEL, x, u, dt) <= 1e-6
    np.testing.assert_allclose(MODEL.step(x, u, dt), plain_unicycle(np.array(x), u, dt),
                               rtol=1e-14, atol=1e-13)


def test_check_jacobians_catches_a_wrong_jacobian():
    from numba import njit

    from rti_mpc.models import JACOBIANS_SIGNATURE

    @njit(JACOBIANS_SIGNATURE)
    def wrong(x, u, dt, A, B):
        custom_model.unicycle_jacobians(x, u, dt, A, B)
        B[2, 1] = 2.0 * dt  # twice the true turn-rate gain

    broken = rti_mpc.Model(
        name="broken", state_names=MODEL.state_names, state_units=MODEL.state_units,
        input_names=MODEL.input_names, input_units=MODEL.input_units,
        input_lower=MODEL.input_lower, input_upper=MODEL.input_upper,
        dynamics=custom_model.unicycle_step, jacobians=wrong, speed_indices=(3, None),
    )
    assert rti_mpc.check_jacobians(broken, [0.0, 0.0, 0.3], [1.0, 0.2], 0.1) > 0.05


def slsqp_tracking(settings, x0, reference, u_prev):
    """The tracker's NLP by single shooting: min sum Q|pose err|^2 + R|u|^2 + R_delta|du|^2."""
    N, Nc, dt = settings.horizon, settings.control_horizon, settings.dt
    Q, Q_end, R = np.array(settings.Q), np.array(settings.Q_terminal), np.array(settings.R)
    Rd = np.array(settings.R_delta)

    def cost(flat):
        w = flat.reshape(Nc, 2)
        x, total = np.array(x0, float), 0.0
        for k in range(N):
            u = w[min(k, Nc - 1)]
            x = plain_unicycle(x, u, dt)
            error = x - reference[k + 1]
            error[2] = (error[2] + math.pi) % (2 * math.pi) - math.pi
            total += float(((Q_end if k + 1 == N else Q) * error * error).sum())
            total += float((R * u * u).sum())
        increments = np.diff(np.vstack([u_prev, w]), axis=0)
        return total + float((Rd * increments * increments).sum())

    bounds = list(zip(MODEL.input_lower, MODEL.input_upper)) * Nc
    result = minimize(cost, np.zeros(2 * Nc), method="SLSQP", bounds=bounds,
                      options=dict(ftol=1e-14, maxiter=2000))
    assert result.success
    return result.x.reshape(Nc, 2), result.fun


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
@pytest.mark.parametrize("case", ["turn", "speed-bound", "reverse-wanted"])
def test_converged_tracker_on_the_unicycle_matches_slsqp(backend, case):
    solver = rti_mpc.SolverSettings(backend=backend, sqp_iterations=40, first_step_iterations=40,
                                    eps_abs=1e-10, eps_rel=1e-10, max_iter=100000,
                                    input_regularization=1e-3)
    settings = rti_mpc.TrackerSettings(model=MODEL, horizon=8, control_horizon=3, R=(0.01, 0.01),
                                       R_delta=(0.05, 0.05), solver=solver)
    N, dt = settings.horizon, settings.dt
    t = dt * np.arange(N + 1)
    reference = np.zeros((N + 1, 3))
    speed = {"turn": 1.0, "speed-bound": 3.0, "reverse-wanted": -0.5}[case]
    reference[:, 0] = speed * t
    reference[:, 1] = 0.3 * t * t if case == "turn" else 0.0
    reference[:, 2] = 0.5 * t if case == "turn" else 0.0
    x0 = np.array([0.0, 0.05, 0.1])
    u_prev = np.array([0.5, 0.0])
    tracker = rti_mpc.Tracker(settings)
    tracker.step(x0, reference, u_prev)
    expected, _ = slsqp_tracking(settings, x0, reference, u_prev)
    np.testing.assert_allclose(tracker.core.w_solution, expected, atol=2e-4)
    if case != "turn":  # a bound is active: the speed box, or V >= 0 when reversing is wanted
        assert np.isclose(expected[:, 0], MODEL.input_upper[0] if case == "speed-bound" else 0.0,
                          atol=1e-6).any()


def test_example_reaches_the_goal_around_the_obstacle(capsys):
    custom_model.main()
    out = capsys.readouterr().out
    final = [float(v) for v in out.split("final position [")[1].split("]")[0].split()]
    assert math.hypot(final[0] - 10.0, final[1] - 6.0) < 0.1
    closest = float(out.split("closest approach to the obstacle ")[1].split(" m")[0])
    assert closest > 0.0
    assert "fallbacks 0" in out


def test_a_kinematic_replanner_over_a_dynamic_tracker_follows_a_circle():
    """Mixed layers: the re-planner plans poses with velocity inputs, the tracker drives the
    Otter's two propellers (forces) on its 6-state model; states and inputs meet by name."""
    from rti_mpc.models import preset

    otter = preset("otter")
    reference = rti_mpc.CircleReference(10.0, 0.1)
    controller = rti_mpc.Controller(
        reference,
        replanner=rti_mpc.ReplannerSettings(limits=rti_mpc.Limits(2.0, 0.5, 0.3), horizon=20,
                                            dt=0.1),
        tracker=rti_mpc.TrackerSettings(model=otter, horizon=20, dt=0.1, R=(1e-4, 1e-4),
                                        solver=rti_mpc.SolverSettings(backend="daqp")),
    )
    x = np.array([0.0, -10.0, 0.0, 0.0, 0.0, 0.0])
    for n in range(300):
        thrust = controller.step(x, n * 0.1)
        assert np.all(thrust >= np.array(otter.input_lower) - 1e-9)
        assert np.all(thrust <= np.array(otter.input_upper) + 1e-9)
        x = otter.step(x, thrust, 0.1)
    assert controller.plan.shape == (21, 3)
    final = reference.evaluate(np.array([30.0]))[0, :2]
    assert math.hypot(*(x[:2] - final)) < 0.3
    assert controller.info.replanner.fallback_count == 0


def test_layers_whose_states_do_not_match_by_name_are_refused():
    with pytest.raises(ValueError, match=r"replanner\.model"):
        rti_mpc.Controller(
            rti_mpc.CircleReference(10.0, 0.1),
            tracker=rti_mpc.TrackerSettings(model=MODEL, R=(0.01, 0.01)),  # unicycle: no v, r states
        )
