"""Kinematic backstepping baseline: the law by hand, its Lyapunov decrease, the paper's finding.

The law is ``nu = J(psi)' (eta_d_dot + K wrap(eta_d - eta))``, ``K = diag(k1, k1, k2)``,
with ``eta_d = plan[0]`` and ``eta_d_dot = (plan[1] - plan[0]) / dt``.

Lyapunov decrease, derived: the Euler plant gives
``eta_{k+1} = eta_k + dt J(psi_k) nu_k = eta_k + (plan_k[1] - plan_k[0]) + dt K wrap(plan_k[0] - eta_k)``,
so with ``z_k = wrap(eta_k - plan_k[0])`` and the pose the law aims at next, ``plan_k[1]``,

    wrap(eta_{k+1} - plan_k[1]) = (I - dt K) z_k        (exactly, heading modulo 2 pi).

If the desired trajectory is followed exactly (``plan_{k+1}[0] = plan_k[1]``) the left side
is ``z_{k+1}`` and ``V_{k+1} = (1 - k dt)^2 V_k`` for ``k1 = k2 = k``.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from rti_mpc import load_scenario, scenario_from_dict
from rti_mpc.backstepping import Backstepping
from rti_mpc.geometry import WaypointReference
from rti_mpc.model import rotation, wrap_angle
from rti_mpc.settings import BacksteppingSettings
from rti_mpc.simulate import simulate

BUILTINS = ("circle", "polyline")
LAW_TOL = 1e-12
LYAPUNOV_RTOL = 1e-9
V_FLOOR = 1e-6  # ratios are checked while V_k is above this (round-off stays < 1e-11 relative)


def straight(k1: float = 12.0, k2: float = 12.0, initial_state=(1.0, -2.0, 0.5), steps: int = 60):
    """A straight 2 m/s reference along x without obstacles."""
    data = {
        "name": "straight", "dt": 0.05, "steps": steps,
        "reference": {"type": "waypoints", "points": [[0.0, 0.0], [20.0, 0.0]],
                      "times": [0.0, 10.0]},
        "vehicle": {"initial_state": list(initial_state), "radius": 0.0},
        "limits": {"u": 3.0, "v": 3.0, "r": 1.0},
        "replanner": {"horizon": 8, "control_horizon": 2, "Q": [10.0, 10.0, 0.1],
                      "R": [0.01, 0.01, 0.01], "S_obs": 0.0, "zeta": 1.0},
        "tracker": {"horizon": 8, "control_horizon": 2, "Q": [10.0, 10.0, 1.0],
                    "Q_terminal": [10.0, 10.0, 1.0], "R": [0.01, 0.01, 0.01]},
        "backstepping": {"k1": k1, "k2": k2},
    }
    return scenario_from_dict(data, "test:straight")


def law_by_hand(eta, plan, dt, k1, k2) -> np.ndarray:
    eta_d, eta_d_dot = plan[0], (plan[1] - plan[0]) / dt
    error = eta_d - np.asarray(eta, dtype=float)
    error[2] = wrap_angle(error[2])
    return rotation(float(eta[2])).T @ (eta_d_dot + np.diag([k1, k1, k2]) @ error)


def wrapped(z: np.ndarray) -> np.ndarray:
    z = np.array(z, dtype=float)
    z[..., 2] = wrap_angle(z[..., 2])
    return z


# --------------------------------------------------------------------------- the law


@pytest.mark.parametrize("name", ["circle", "polyline", "straight"])
def test_law_by_hand(name) -> None:
    scenario = straight(k1=7.0, k2=3.0) if name == "straight" else load_scenario(name)
    bs = Backstepping.from_scenario(scenario)
    dt, k1, k2 = scenario.dt, scenario.backstepping.k1, scenario.backstepping.k2
    assert bs.dt == dt

    eta0 = np.array(scenario.initial_state)
    nu0 = bs.step(eta0, 0.0)
    plan0 = bs.plan.copy()
    # the desired trajectory starts at the reference's start pose
    np.testing.assert_allclose(plan0[0], scenario.reference.evaluate(0.0), rtol=0, atol=1e-3)
    np.testing.assert_allclose(nu0, law_by_hand(eta0, plan0, dt, k1, k2), rtol=0, atol=LAW_TOL)
    # after a step the desired pose is the plan's next point
    np.testing.assert_array_equal(bs.desired, plan0[1])

    # a second step from an arbitrary state whose heading error needs wrapping
    eta1 = plan0[1] + np.array([0.3, -0.4, -3.0 - 2 * math.pi])
    nu1 = bs.step(eta1, dt)
    plan1 = bs.plan.copy()
    assert abs(wrap_angle(plan1[0, 2] - eta1[2]) - 3.0) < 0.1
    np.testing.assert_allclose(nu1, law_by_hand(eta1, plan1, dt, k1, k2), rtol=0, atol=LAW_TOL)
    # written out without matrices
    c, s = math.cos(eta1[2]), math.sin(eta1[2])
    wx = (plan1[1, 0] - plan1[0, 0]) / dt + k1 * (plan1[0, 0] - eta1[0])
    wy = (plan1[1, 1] - plan1[0, 1]) / dt + k1 * (plan1[0, 1] - eta1[1])
    wr = (plan1[1, 2] - plan1[0, 2]) / dt + k2 * wrap_angle(plan1[0, 2] - eta1[2])
    np.testing.assert_allclose(nu1, [c * wx + s * wy, -s * wx + c * wy, wr], rtol=0, atol=LAW_TOL)


def test_reset_starts_again_from_the_reference() -> None:
    scenario = straight()
    bs = Backstepping.from_scenario(scenario)
    eta = np.array(scenario.initial_state)
    first = bs.step(eta, 0.0)
    plan = bs.plan.copy()
    bs.step(eta + 0.1, 0.05)
    bs.reset()
    again = bs.step(eta, 0.0)  # time may start again after a reset
    # equal to the re-planner's QP tolerance, not bit-identical (measured 2.6e-5)
    np.testing.assert_allclose(bs.plan[0], scenario.reference.evaluate(0.0), rtol=0, atol=1e-3)
    np.testing.assert_allclose(again, first, rtol=0, atol=1e-3)
    np.testing.assert_allclose(bs.plan, plan, rtol=0, atol=1e-3)


# --------------------------------------------------------------------------- Lyapunov


LYAPUNOV_CASES = {
    "k=12": dict(k1=12.0, k2=12.0),
    "k=5": dict(k1=5.0, k2=5.0),
    "k=12, heading + 2 pi": dict(k1=12.0, k2=12.0, initial_state=(1.0, -2.0, 0.5 + 2 * math.pi)),
    "k1=8, k2=4": dict(k1=8.0, k2=4.0),
}


@pytest.fixture(scope="module")
def lyapunov_runs():
    return {label: (straight(**case), simulate(straight(**case), "backstepping"))
            for label, case in LYAPUNOV_CASES.items()}


@pytest.mark.parametrize("label", list(LYAPUNOV_CASES))
def test_error_contracts_by_one_minus_k_dt_per_step(lyapunov_runs, label) -> None:
    """wrap(eta_{k+1} - plan_k[1]) = (I - dt K) wrap(eta_k - plan_k[0]), to round-off."""
    scenario, r = lyapunov_runs[label]
    k1, k2 = scenario.backstepping.k1, scenario.backstepping.k2
    factor = 1 - scenario.dt * np.array([k1, k1, k2])
    z = wrapped(r.states[:-1] - r.plans[:, 0])
    z_next = wrapped(r.states[1:] - r.plans[:, 1])
    np.testing.assert_allclose(z_next, factor * z, rtol=0, atol=LAW_TOL)
    if k1 == k2:
        v, v_next = 0.5 * (z ** 2).sum(axis=1), 0.5 * (z_next ** 2).sum(axis=1)
        big = v > V_FLOOR
        assert big.sum() >= 6
        np.testing.assert_allclose(v_next[big] / v[big], (1 - k1 * scenario.dt) ** 2,
                                   rtol=LYAPUNOV_RTOL, atol=0)


@pytest.mark.parametrize("label", [label for label, c in LYAPUNOV_CASES.items()
                                   if c["k1"] == c["k2"]])
def test_lyapunov_function_decreases_by_one_minus_k_dt_squared(lyapunov_runs, label) -> None:
    """V_k = |wrap(eta_d,k - eta_k)|^2 / 2 with eta_d,k = plan_k[0], along the closed loop."""
    scenario, r = lyapunov_runs[label]
    k = scenario.backstepping.k1
    z = wrapped(r.states[:-1] - r.plans[:, 0])
    v = 0.5 * (z ** 2).sum(axis=1)
    big = v[:-1] > V_FLOOR
    assert big.sum() >= 6
    ratio = v[1:][big] / v[:-1][big]
    expected = (1 - k * scenario.dt) ** 2
    # whether the desired trajectory is followed exactly decides exactness
    gap = np.abs(r.plans[1:, 0] - r.plans[:-1, 1]).max()
    worst = np.abs(ratio / expected - 1).max()
    assert worst <= LYAPUNOV_RTOL, (
        f"V_(k+1)/V_k deviates from (1 - k dt)^2 = {expected:.4g} by up to {worst:.3g} relative; "
        f"the desired trajectory is not followed exactly: |plan_(k+1)[0] - plan_k[1]| up to "
        f"{gap:.3g}")


# --------------------------------------------------------------------------- built-ins


@pytest.fixture(scope="module")
def builtin_runs():
    return {name: (load_scenario(name), simulate(load_scenario(name), "backstepping"))
            for name in BUILTINS}


@pytest.mark.parametrize("name", BUILTINS)
def test_inputs_leave_the_bounds_at_the_start(builtin_runs, name) -> None:
    scenario, r = builtin_runs[name]
    normalised = r.inputs / np.asarray(scenario.limits.upper)
    start = r.time[:-1] < 1.0
    assert np.abs(normalised[start]).max() > 1.0
    assert np.abs(normalised[0]).max() > 1.0  # the very first step
    assert np.all(np.isfinite(r.inputs))


@pytest.mark.parametrize("name", BUILTINS)
def test_unbounded_by_design(builtin_runs, name) -> None:
    scenario, r = builtin_runs[name]
    assert np.any(np.abs(r.inputs) > np.asarray(scenario.limits.upper))


@pytest.mark.parametrize("name", BUILTINS)
def test_converges(builtin_runs, name) -> None:
    scenario, r = builtin_runs[name]
    to_desired = np.hypot(*(r.states[:-1, :2] - r.plans[:, 0, :2]).T)
    last = r.time[:-1] >= r.time[-1] - 2.0
    assert to_desired[last].max() < 1e-3, f"{to_desired[last].max():.3g} m"
    final = math.hypot(*(r.states[-1, :2] - scenario.reference.evaluate(r.time[-1])[:2]))
    assert final < 0.05
    assert r.clearance.min() > 0


# --------------------------------------------------------------------------- refusals


@pytest.mark.parametrize("eta", [[0.0, 0.0], [0.0, 0.0, 0.0, 0.0], [math.nan, 0.0, 0.0],
                                 [0.0, math.inf, 0.0], "abc", [[0.0, 0.0, 0.0]], None])
def test_bad_eta(eta) -> None:
    bs = Backstepping.from_scenario(straight())
    with pytest.raises(ValueError, match="eta"):
        bs.step(eta, 0.0)


@pytest.mark.parametrize("t", [math.nan, math.inf, -math.inf])
def test_bad_t(t) -> None:
    bs = Backstepping.from_scenario(straight())
    with pytest.raises(ValueError, match=r"^t: expected a finite time"):
        bs.step([0.0, 0.0, 0.0], t)


def test_time_must_not_decrease() -> None:
    bs = Backstepping.from_scenario(straight())
    bs.step([0.0, 0.0, 0.0], 1.0)
    bs.step([0.0, 0.0, 0.0], 1.0)  # equal is fine
    with pytest.raises(ValueError, match=r"^t: time went backwards \(0.5 after 1.0\)"):
        bs.step([0.0, 0.0, 0.0], 0.5)


def test_bad_gains() -> None:
    reference = WaypointReference(points=((0.0, 0.0), (1.0, 0.0)), times=(0.0, 1.0))
    with pytest.raises(ValueError, match="gains"):
        Backstepping(reference, gains=(12.0, 12.0))
    for name in ("k1", "k2"):
        for value in (0.0, -1.0, math.nan, math.inf):
            with pytest.raises(ValueError, match=f"BacksteppingSettings.{name}"):
                BacksteppingSettings(**{name: value})


def test_step_returns_a_read_only_buffer_and_desired_is_read_only() -> None:
    bs = Backstepping.from_scenario(straight())
    nu = bs.step([0.0, 0.0, 0.0], 0.0)
    assert not nu.flags.writeable and not bs.desired.flags.writeable
    again = bs.step([0.1, 0.0, 0.0], 0.05)
    # one buffer, overwritten by the next call (as Controller.step's)
    assert np.shares_memory(again, nu)
