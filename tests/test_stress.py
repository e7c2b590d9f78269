"""Issue 10's stress criteria on a fast subset of the stress set (bench/stress/run.py).

Three scenes, shortened where the failure shows early, on the Euler plant, both backends:
the real-time loop against the converged loop (30 SQP iterations, eps 1e-7, on DAQP: see
CONVERGED_BACKEND) on each of issue 10's criteria. A criterion that the library fails today is marked
``xfail(strict=True)`` with what was measured, so the lead sees exactly what breaks, and
the mark turns into a failure (XPASS strict) the moment a fix makes it pass: then remove
the mark. The full set (eight scenes, two plants) is ``python bench/stress/run.py``.

The scenes are copies in ``tests/stress_scenes`` (the tests ship their fixtures); a test
checks they have not drifted from the bench's.
"""

from __future__ import annotations

import importlib.util
import json
import math
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import rti_mpc

ROOT = Path(__file__).resolve().parents[1]
SCENES = Path(__file__).resolve().parent / "stress_scenes"
RUNNER = ROOT / "bench" / "stress" / "run.py"


def _load_runner():
    # bench/stress is a folder of scripts, not a package: load the runner by its path
    spec = importlib.util.spec_from_file_location("stress_run", RUNNER)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


run = _load_runner()

# Steps per scene: long enough that each verdict is clear of its threshold where it can
# be (dense_field's fallbacks start within 8 s, fast_reference chatters from its second
# second on, the hairpin needs its whole run to leave and rejoin the reference).
SUBSET = {"dense_field": 160, "hairpin": 320, "fast_reference": 120}
BACKENDS = ("osqp", "daqp")

# Measured on main at 0a440dd plus the unit-free QP by default (2-core VM, Python 3.11.7),
# Euler plant, these steps. Before that default (SI units) hairpin/osqp failed "rms" (1.53x)
# and "scaled" (the x25 copy 1.4 % of the scene off). Before the rescue backend (8d129c8)
# dense_field/osqp failed "fallbacks" (3.75 % of steps at the iteration cap) and "scaled"
# (the x25 copy froze, 42 % of the scene size off); before the side hysteresis (fc966c7)
# hairpin/daqp failed "yaw_flips" (21 against 1); before the adaptive damping, hairpin/osqp
# (9 against 1) and fast_reference on both backends (59 in 60 steps against 0) failed
# "yaw_flips"; before the stalled plan's second QP (SolverSettings.stall_iterations)
# hairpin/daqp failed "rms" (0.573 m against 0.378 m converged, 1.515x): those cases now
# guard the fixes. Nothing fails today; a criterion that does goes here, with what was
# measured.
KNOWN_FAILURES: dict[tuple[str, str, str], str] = {}

_ROWS: dict[tuple[str, str], dict] = {}


# The converged loop is DAQP's for both backends here (the bench's table runs each
# backend's own): its QPs are solved exactly, where OSQP's converged loop (eps 1e-7) took
# 80 s of dense_field's 160 steps against DAQP's 0.5 s, and it is the more converged of the
# two (measured on these steps: the two converged loops within 1e-4 m on the hairpin and
# 0.15 and 0.28 m on fast_reference and dense_field, their RMS errors within 1 and 2 %, the
# same yaw flips; test_converged_loops_of_both_backends_agree holds the cheap two).
CONVERGED_BACKEND = "daqp"


def _row(scene: str, backend: str) -> dict:
    """One (scene, backend) of the runner on the Euler plant, computed once per session."""
    key = (scene, backend)
    if key not in _ROWS:
        _ROWS[key] = run.evaluate(scene, SCENES / f"{scene}.toml", backend, "euler",
                                  steps=SUBSET[scene], converged_backend=CONVERGED_BACKEND)
    return _ROWS[key]


def _cases():
    for scene in SUBSET:
        for backend in BACKENDS:
            for criterion in run.CRITERIA:
                reason = KNOWN_FAILURES.get((scene, backend, criterion))
                marks = [pytest.mark.xfail(strict=True, reason=reason)] if reason else []
                yield pytest.param(scene, backend, criterion, marks=marks,
                                   id=f"{scene}-{backend}-{criterion}")


@pytest.mark.parametrize(("scene", "backend", "criterion"), list(_cases()))
def test_stress_criterion(scene: str, backend: str, criterion: str) -> None:
    row = _row(scene, backend)
    verdict = row["criteria"][criterion]
    if verdict["ok"] is None:
        # only "collisions" can be undefined: the converged loop itself touches an obstacle
        pytest.skip(f"{criterion}: not judged ({verdict['limit']})")
    assert verdict["ok"], (f"{scene}/{backend}: {criterion} = {verdict['value']!r}, "
                           f"limit {verdict['limit']!r}; rt {row['rt']}, conv {row['conv']}")


# --------------------------------------------------------------------------- the harness


def test_converged_reference_is_trustworthy() -> None:
    # The criteria compare against the converged loop: if it failed its QPs or collided the
    # ratios would hold the real-time loop to a broken yardstick.
    for scene in SUBSET:
        for backend in BACKENDS:
            conv = _row(scene, backend)["conv"]
            assert conv["replanner_fallback_pct"] == 0.0 and conv["tracker_fallback_pct"] == 0.0
            assert conv["collision_steps"] == 0


@pytest.mark.parametrize("scene, tolerance, rms_ratio", [("hairpin", 1e-3, 0.001),
                                                         ("fast_reference", 0.3, 0.02)])
def test_converged_loops_of_both_backends_agree(scene: str, tolerance: float,
                                                rms_ratio: float) -> None:
    # the yardstick above: OSQP's own converged loop would hold its rows to nearly the same
    # numbers (the 0.15 m measured on fast_reference is on a reference twice as fast as the
    # vehicle can go, which the converged loops trail by an RMS of 5.6 m)
    base = rti_mpc.load_scenario(str(SCENES / f"{scene}.toml"))
    loops = [run.run_one(run.converged(run.with_solver(base, backend=b)), "euler", SUBSET[scene])
             for b in BACKENDS]
    assert np.abs(loops[0].states - loops[1].states).max() < tolerance
    rms = [run.measure(loop)["rms_m"] for loop in loops]
    assert abs(rms[0] / rms[1] - 1.0) < rms_ratio


def test_scaled_copy_is_the_same_problem() -> None:
    # DAQP solves each QP exactly, so on a correctly scaled copy it must retrace the original
    # to rounding: a weight the scaling missed shows here (as percents of the scene), not as
    # "unit dependence". The adaptive damping's min/max kinks amplify rounding somewhat:
    # measured 4e-6 of the scene size on fast_reference, hence 1e-4.
    for scene in SUBSET:
        row = _row(scene, "daqp")
        assert row["scaled_max_deviation_m"] < 1e-4 * row["scene_size_m"], scene


def test_scaled_copy_scales_every_length_and_time() -> None:
    base = rti_mpc.load_scenario(str(SCENES / "dense_field.toml"))
    big = run.scaled(base, 25.0)
    assert big.dt == pytest.approx(25 * base.dt)
    assert big.vehicle_radius == pytest.approx(25 * base.vehicle_radius)
    assert big.limits.u == base.limits.u and big.limits.r == pytest.approx(base.limits.r / 25)
    assert big.limits.dr == pytest.approx(base.limits.dr / 625)
    t = base.dt * np.arange(50)
    np.testing.assert_allclose(big.reference.evaluate(25 * t)[:, :2],
                               25 * base.reference.evaluate(t)[:, :2])
    assert big.replanner.Q[0] == pytest.approx(base.replanner.Q[0] / 625)
    assert big.replanner.R[2] == pytest.approx(base.replanner.R[2] * 625)
    assert big.replanner.obstacle_range == pytest.approx(25 * base.replanner.obstacle_range)


def test_yaw_flips_count_sign_changes_outside_the_deadband() -> None:
    n = 40
    inputs = np.zeros((n, 3))
    inputs[n // 2:, 2] = 0.6 * (-1.0) ** np.arange(n // 2)  # period-2 chatter at the bound
    assert run.yaw_flips(SimpleNamespace(inputs=inputs, steps=n)) == n // 2 - 1
    inputs[n // 2:, 2] = 0.04 * (-1.0) ** np.arange(n // 2)  # noise inside the deadband
    assert run.yaw_flips(SimpleNamespace(inputs=inputs, steps=n)) == 0
    inputs[:n // 2, 2] = 0.6 * (-1.0) ** np.arange(n // 2)  # the first half does not count
    assert run.yaw_flips(SimpleNamespace(inputs=inputs, steps=n)) == 0
    inputs[n // 2:, 2] = np.linspace(0.5, -0.5, n // 2)  # one slow sweep through zero: one flip
    assert run.yaw_flips(SimpleNamespace(inputs=inputs, steps=n)) == 1


def test_judge_applies_the_issue_thresholds() -> None:
    rt = dict(collision_steps=3, replanner_fallback_pct=0.4, tracker_fallback_pct=0.6,
              yaw_flips=12, rms_m=1.5)
    conv = dict(collision_steps=0, yaw_flips=10, rms_m=1.0)
    c = run.judge(rt, conv, 0.02)
    assert (c["collisions"]["ok"], c["fallbacks"]["ok"], c["yaw_flips"]["ok"], c["rms"]["ok"],
            c["scaled"]["ok"]) == (False, False, True, True, False)
    # where the converged loop collides too, a collision is not held against the controller
    assert run.judge(rt, dict(conv, collision_steps=2), 0.0)["collisions"]["ok"] is None


def test_bench_scenes_and_test_copies_agree() -> None:
    # the copies are the bench's scenes; a scene edited in one place only would make the
    # tests and the table measure different things
    for scene in SUBSET:
        assert (SCENES / f"{scene}.toml").read_text() == (
            ROOT / "bench" / "stress" / f"{scene}.toml").read_text(), scene


def test_runner_writes_table_and_json(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    assert run.main(["--scene", "hairpin", "--backend", "daqp", "--plant", "euler", "--quick",
                     "--out", str(tmp_path)]) == 0
    text = (tmp_path / "stress.md").read_text()
    lines = [line for line in text.splitlines() if line.startswith("| hairpin | daqp | euler")]
    assert len(lines) == 1 and lines[0].count("PASS") + lines[0].count("FAIL") == 5
    data = json.loads((tmp_path / "stress.json").read_text())
    (row,) = data["rows"]
    assert data["quick"] is True and row["steps"] == max(60, int(run.QUICK_FRACTION * 320))
    assert all(math.isfinite(row["rt"][k]) for k in ("rms_m", "min_clearance_m", "step_median_us"))
    assert text in capsys.readouterr().out


def test_runner_help_prints_and_exits_cleanly(capsys: pytest.CaptureFixture) -> None:
    # argparse formats help strings with %: a bare percent sign made --help a traceback
    with pytest.raises(SystemExit) as stop:
        run.main(["--help"])
    assert stop.value.code == 0
    assert "% of each scene's steps" in capsys.readouterr().out
