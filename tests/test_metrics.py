"""The paper's measures on small hand-made runs, against values worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rti_mpc import metrics
from rti_mpc.simulate import SimResult

LIMITS = np.array([2.0, 1.0, 0.5])


def make(inputs, *, dt: float = 0.25, limits=LIMITS, states=None, references=None, plans=None,
         clearance=None, turning_times=(), step_time=None, fallback=None) -> SimResult:
    """A SimResult from hand data; whatever is not given is zeros of the right shape."""
    inputs = np.asarray(inputs, dtype=float)
    n = inputs.shape[0]
    clearance = np.zeros((n + 1, 0)) if clearance is None else np.asarray(clearance, dtype=float)
    n_obs = clearance.shape[1]
    return SimResult(
        scenario="hand", controller="mpc", dt=dt, time=dt * np.arange(n + 1),
        states=np.zeros((n + 1, 3)) if states is None else np.asarray(states, dtype=float),
        measurements=np.zeros((n, 3)), inputs=inputs,
        references=np.zeros((n + 1, 3)) if references is None else np.asarray(references, float),
        plans=np.zeros((n, 3, 3)) if plans is None else np.asarray(plans, dtype=float),
        step_time=np.full(n, 1e-4) if step_time is None else np.asarray(step_time, dtype=float),
        replanner_time=np.zeros(n), tracker_time=np.zeros(n),
        replanner_status=np.ones(n, dtype=np.int64), tracker_status=np.ones(n, dtype=np.int64),
        iterations=np.zeros((n, 2), dtype=np.int64),
        fallback=np.zeros(n, bool) if fallback is None else np.asarray(fallback, dtype=bool),
        clearance=clearance, limits=np.asarray(limits, dtype=float),
        turning_times=np.asarray(turning_times, dtype=float),
        obstacle_a=np.zeros((n_obs, 2)), obstacle_b=np.zeros((n_obs, 2)),
        obstacle_radius=np.zeros(n_obs), obstacle_own_radius=np.zeros(n_obs),
    )


# 12 samples of 0.25 s (t = 0 ... 2.75 s); bounds [2, 1, 0.5]. Jumps / bound in the comments.
INPUTS = [
    [1.0, 0.5, 0.25],    # 0  t=0.00  ( 0.5,   0.5,  0.5)  from rest
    [1.5, 0.5, -0.25],   # 1  t=0.25  ( 0.25,  0.0, -1.0)
    [1.1, 0.2, -0.25],   # 2  t=0.50  (-0.2,  -0.3,  0.0)
    [1.0, 0.2, 0.0],     # 3  t=0.75  (-0.05,  0.0,  0.5)
    [2.0, 0.2, 0.0],     # 4  t=1.00  ( 0.5,   0.0,  0.0)
    [2.0, -0.6, 0.0],    # 5  t=1.25  ( 0.0,  -0.8,  0.0)
    [0.6, -0.6, 0.1],    # 6  t=1.50  (-0.7,   0.0,  0.2)
    [0.6, 0.0, 0.1],     # 7  t=1.75  ( 0.0,   0.6,  0.0)
    [0.6, 0.0, 0.4],     # 8  t=2.00  ( 0.0,   0.0,  0.6)
    [0.6, 0.1, 0.4],     # 9  t=2.25  ( 0.0,   0.1,  0.0)
    [0.0, 0.1, 0.4],     # 10 t=2.50  (-0.3,   0.0,  0.0)
    [0.0, 0.1, -0.4],    # 11 t=2.75  ( 0.0,   0.0, -1.6)
]
# obstacle 0: near at k=2 (the beginning: not counted), k=6, 7; exactly 1 m at k=8 (not
# near); the final state k=12 is near but has no jump. Obstacle 1: never near.
# Obstacle 2: near only during the beginning.
CLEARANCE = np.column_stack([
    [5, 5, 0.5, 5, 5, 5, 0.9, 0.4, 1.0, 5, 5, 5, 0.1],
    [3] * 13,
    [5, 0.2, 0.3, 0.4, 5, 5, 5, 5, 5, 5, 5, 5, 5],
])
TURNING = [2.0, 0.25]  # windows t in [1.5, 2.5] (k = 6..10) and [-0.25, 0.75] (k = 0..3)


@pytest.fixture(scope="module")
def hand() -> SimResult:
    return make(INPUTS, clearance=CLEARANCE, turning_times=TURNING)


def _jumps_by_loop(inputs, limits) -> np.ndarray:
    out = np.zeros((len(inputs), 3))
    previous = [0.0, 0.0, 0.0]
    for k, row in enumerate(inputs):
        for j in range(3):
            out[k, j] = (row[j] - previous[j]) / limits[j]
        previous = row
    return out


def _signed_max_by_loop(rows: list[np.ndarray]) -> np.ndarray:
    if not rows:
        return np.full(3, math.nan)
    best = np.zeros(3)
    for j in range(3):
        best[j] = max((row[j] for row in rows), key=abs)  # first of equal magnitudes
    return best


def test_normalised_inputs(hand) -> None:
    got = metrics.normalised_inputs(hand)
    assert got.shape == (12, 3)
    for k, row in enumerate(INPUTS):
        for j in range(3):
            assert got[k, j] == pytest.approx(row[j] / LIMITS[j], rel=1e-15)
    np.testing.assert_allclose(got[0], [0.5, 0.5, 0.5])
    np.testing.assert_allclose(got[11], [0.0, 0.1, -0.8])


def test_normalised_jumps_from_rest(hand) -> None:
    got = metrics.normalised_jumps(hand)
    assert got.shape == (12, 3)
    np.testing.assert_allclose(got[0], np.asarray(INPUTS[0]) / LIMITS, rtol=1e-15)
    np.testing.assert_allclose(got, _jumps_by_loop(INPUTS, LIMITS), rtol=1e-12, atol=1e-15)
    by_hand = [[0.5, 0.5, 0.5], [0.25, 0.0, -1.0], [-0.2, -0.3, 0.0], [-0.05, 0.0, 0.5],
               [0.5, 0.0, 0.0], [0.0, -0.8, 0.0], [-0.7, 0.0, 0.2], [0.0, 0.6, 0.0],
               [0.0, 0.0, 0.6], [0.0, 0.1, 0.0], [-0.3, 0.0, 0.0], [0.0, 0.0, -1.6]]
    np.testing.assert_allclose(got, by_hand, rtol=0, atol=1e-12)


def test_inputs_at_points_c_d() -> None:
    inputs = [[0.2, 0.1, 0.05], [0.4, -0.2, 0.1], [1.0, 0.5, -0.25], [2.0, 1.0, 0.5]]
    r = make(inputs, dt=0.05)
    got = metrics.inputs_at_points_c_d(r)
    assert set(got) == {"C", "D"}
    np.testing.assert_allclose(got["C"], [0.2, -0.2, 0.2], rtol=1e-15)   # index 1, t = 0.05 s
    np.testing.assert_allclose(got["D"], [0.5, 0.5, -0.5], rtol=1e-15)   # index 2, t = 0.1 s
    # a run too short for D has C only
    short = metrics.inputs_at_points_c_d(make(inputs[:2], dt=0.05))
    assert set(short) == {"C"}
    np.testing.assert_allclose(short["C"], [0.2, -0.2, 0.2], rtol=1e-15)


def test_max_jumps_windows_from_rest(hand) -> None:
    got = metrics.max_jumps(hand)
    assert list(got) == ["beginning", "obstacle 0", "obstacle 1", "obstacle 2",
                         "turning point 0", "turning point 1", "overall"]
    np.testing.assert_allclose(got["beginning"], [0.5, 0.5, -1.0], atol=1e-12)      # k = 0..3
    np.testing.assert_allclose(got["obstacle 0"], [-0.7, 0.6, 0.2], atol=1e-12)     # k = 6, 7
    assert np.all(np.isnan(got["obstacle 1"]))                                       # never near
    assert np.all(np.isnan(got["obstacle 2"]))                                       # only early
    np.testing.assert_allclose(got["turning point 0"], [-0.7, 0.6, 0.6], atol=1e-12)  # k = 6..10
    np.testing.assert_allclose(got["turning point 1"], [0.5, 0.5, -1.0], atol=1e-12)  # k = 0..3
    np.testing.assert_allclose(got["overall"], [-0.7, -0.8, -1.6], atol=1e-12)


def test_max_jumps_windows_without_the_jump_from_rest(hand) -> None:
    got = metrics.max_jumps(hand, from_rest=False)
    np.testing.assert_allclose(got["beginning"], [0.25, -0.3, -1.0], atol=1e-12)    # k = 1..3
    np.testing.assert_allclose(got["obstacle 0"], [-0.7, 0.6, 0.2], atol=1e-12)
    assert np.all(np.isnan(got["obstacle 1"])) and np.all(np.isnan(got["obstacle 2"]))
    np.testing.assert_allclose(got["turning point 0"], [-0.7, 0.6, 0.6], atol=1e-12)
    np.testing.assert_allclose(got["turning point 1"], [0.25, -0.3, -1.0], atol=1e-12)
    np.testing.assert_allclose(got["overall"], [-0.7, -0.8, -1.6], atol=1e-12)


@pytest.mark.parametrize("from_rest", [True, False])
def test_max_jumps_against_a_loop(hand, from_rest) -> None:
    """The windows' definitions, applied sample by sample."""
    jumps = _jumps_by_loop(INPUTS, LIMITS)
    first = 0 if from_rest else 1
    samples = range(first, len(INPUTS))
    t = [0.25 * k for k in range(len(INPUTS))]
    expected = {"beginning": _signed_max_by_loop([jumps[k] for k in samples if t[k] < 1.0])}
    for i in range(CLEARANCE.shape[1]):
        expected[f"obstacle {i}"] = _signed_max_by_loop(
            [jumps[k] for k in samples if t[k] >= 1.0 and CLEARANCE[k, i] < 1.0])
    for j, t_turn in enumerate(TURNING):
        expected[f"turning point {j}"] = _signed_max_by_loop(
            [jumps[k] for k in samples if abs(t[k] - t_turn) <= 0.5])
    expected["overall"] = _signed_max_by_loop([jumps[k] for k in samples])
    got = metrics.max_jumps(hand, from_rest=from_rest)
    assert set(got) == set(expected)
    for key, value in expected.items():
        np.testing.assert_allclose(got[key], value, rtol=1e-12, atol=1e-15, err_msg=key)


def test_max_jumps_without_obstacles_or_turning_points() -> None:
    got = metrics.max_jumps(make(INPUTS))
    assert list(got) == ["beginning", "overall"]


TRACK_STATES = [[3.0, 4.0, 3.0], [1.0, 1.0, 0.5], [1.0, 0.0, 0.0], [0.0, 2.0, -0.1]]
TRACK_REFS = [[0.0, 0.0, -3.0], [1.0, 1.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.1]]
# position errors 5, 0, 1, 2; heading errors wrap(6) = 6 - 2 pi, 0.5, 0, -0.2
# plans[k, 1] vs states[k + 1]: distances 1, 0, 3


@pytest.fixture(scope="module")
def tracked() -> SimResult:
    plans = np.zeros((3, 3, 3))
    plans[0, 1] = [1.0, 0.0, 0.0]   # states[1] = (1, 1): distance 1
    plans[1, 1] = [1.0, 0.0, 0.0]   # states[2] = (1, 0): distance 0
    plans[2, 1] = [0.0, 5.0, 0.0]   # states[3] = (0, 2): distance 3
    return make(np.zeros((3, 3)), dt=1.0, states=TRACK_STATES, references=TRACK_REFS,
                plans=plans)


def test_tracking_error(tracked) -> None:
    got = metrics.tracking_error(tracked)
    assert set(got) == {"rms_position", "final_position", "max_position", "rms_heading",
                        "rms_plan_following"}
    assert got["rms_position"] == pytest.approx(math.sqrt((25 + 0 + 1 + 4) / 4), rel=1e-14)
    assert got["final_position"] == pytest.approx(2.0, rel=1e-14)
    assert got["max_position"] == pytest.approx(5.0, rel=1e-14)
    heading = [6.0 - 2 * math.pi, 0.5, 0.0, -0.2]
    assert got["rms_heading"] == pytest.approx(math.sqrt(sum(h * h for h in heading) / 4),
                                               rel=1e-12)
    assert got["rms_plan_following"] == pytest.approx(math.sqrt((1 + 0 + 9) / 3), rel=1e-14)


def test_tracking_error_since(tracked) -> None:
    got = metrics.tracking_error(tracked, since=1.0)  # samples t = 1, 2, 3
    assert got["rms_position"] == pytest.approx(math.sqrt((0 + 1 + 4) / 3), rel=1e-14)
    assert got["max_position"] == pytest.approx(2.0, rel=1e-14)
    assert got["final_position"] == pytest.approx(2.0, rel=1e-14)
    assert got["rms_heading"] == pytest.approx(math.sqrt((0.25 + 0 + 0.04) / 3), rel=1e-12)
    # plan following at states[k + 1] for t_(k+1) >= 1: all three
    assert got["rms_plan_following"] == pytest.approx(math.sqrt(10 / 3), rel=1e-14)
    later = metrics.tracking_error(tracked, since=2.5)  # t = 3 only
    assert later["rms_position"] == pytest.approx(2.0, rel=1e-14)
    assert later["rms_plan_following"] == pytest.approx(3.0, rel=1e-14)


def test_min_clearance(hand) -> None:
    np.testing.assert_array_equal(metrics.min_clearance(hand), [0.1, 3.0, 0.2])
    empty = metrics.min_clearance(make(INPUTS))
    assert empty.shape == (0,)


STEP_TIMES = [5e-3, 1e-4, 2e-4, 1.5e-4, 3e-4, 1.2e-4, 1.1e-4, 2.5e-4, 1.3e-4, 4e-4, 1.0e-4, 1.4e-4]


def test_step_time_percentiles() -> None:
    r = make(INPUTS, step_time=STEP_TIMES)
    got = metrics.step_time_percentiles(r)
    micro = np.array(STEP_TIMES[1:]) * 1e6  # the first (JIT) step is skipped
    assert set(got) == {"median_us", "p90_us", "p99_us", "max_us"}
    assert got["median_us"] == pytest.approx(np.median(micro), rel=1e-12)
    assert got["median_us"] == pytest.approx(140.0, rel=1e-12)  # 11 samples: the 6th smallest
    assert got["p90_us"] == pytest.approx(np.percentile(micro, 90), rel=1e-12)
    assert got["p99_us"] == pytest.approx(np.percentile(micro, 99), rel=1e-12)
    assert got["max_us"] == pytest.approx(400.0, rel=1e-12)
    whole = metrics.step_time_percentiles(r, skip=0)
    assert whole["max_us"] == pytest.approx(5000.0, rel=1e-12)
    assert whole["median_us"] == pytest.approx(np.median(np.array(STEP_TIMES) * 1e6), rel=1e-12)
    three = metrics.step_time_percentiles(r, skip=3)
    assert three["p90_us"] == pytest.approx(np.percentile(np.array(STEP_TIMES[3:]) * 1e6, 90),
                                            rel=1e-12)
    # skipping everything falls back to all samples
    assert metrics.step_time_percentiles(r, skip=100) == whole


def test_summary(hand) -> None:
    states = np.zeros((13, 3))
    states[-1, :2] = [0.3, 0.4]   # final error 0.5 m, RMS sqrt(0.25 / 13)
    fallback = np.zeros(12, bool)
    fallback[[3, 7]] = True
    r = make(INPUTS, clearance=CLEARANCE, turning_times=TURNING, states=states,
             step_time=STEP_TIMES, fallback=fallback)
    got = metrics.summary(r)
    assert list(got) == ["rms_error_m", "final_error_m", "min_clearance_m",
                         "max_abs_normalised_input", "max_abs_normalised_jump",
                         "step_median_us", "step_p99_us", "fallbacks"]
    assert got["rms_error_m"] == pytest.approx(math.sqrt(0.25 / 13), rel=1e-14)
    assert got["final_error_m"] == pytest.approx(0.5, rel=1e-14)
    assert got["min_clearance_m"] == 0.1
    assert got["max_abs_normalised_input"] == pytest.approx(1.0, rel=1e-15)  # u = 2 of 2
    assert got["max_abs_normalised_jump"] == pytest.approx(1.6, rel=1e-12)   # r: 0.4 -> -0.4
    micro = np.array(STEP_TIMES[1:]) * 1e6
    assert got["step_median_us"] == pytest.approx(np.median(micro), rel=1e-12)
    assert got["step_p99_us"] == pytest.approx(np.percentile(micro, 99), rel=1e-12)
    assert got["fallbacks"] == 2 and isinstance(got["fallbacks"], int)
    for key, value in got.items():
        assert isinstance(value, (int, float)), key
    assert metrics.summary(make(INPUTS))["min_clearance_m"] == math.inf
