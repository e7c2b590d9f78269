"""Campaigns (``rti-mpc sweep``): the table against runs by hand, failures as rows, resume
after a kill, refusals naming the file and the key, lazy optional dependencies."""

from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest
import scipy.stats

from rti_mpc import Disturbances, ScenarioError, scenario_from_dict, simulate

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")
pytest.importorskip("distributed")

from test_cli import _main  # noqa: E402 - the CLI run in-process, output captured

from rti_mpc import sweep  # noqa: E402 - after the skips: it is for the campaign extra

HERE = Path(__file__).resolve().parent
CAMPAIGNS = HERE / "campaigns"
SMALL = CAMPAIGNS / "small.toml"
LONG = CAMPAIGNS / "long.toml"
ROOT = HERE.parent
HORIZONS, SPEEDS, SEEDS, STEPS = (0, 5, 8), (2.0, 3.0, 4.0), 2, 40
TIMED = ("step_median_us", "step_p99_us", "run_time_s")  # wall-clock: differ run to run


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """The small campaign run once through the CLI on a real 2-process LocalCluster."""
    out = tmp_path_factory.mktemp("small") / "small.parquet"
    code, stdout, stderr = _main(["sweep", str(SMALL), "--workers", "2", "--out", str(out)])
    assert code == 0, stderr
    return pq.read_table(out).to_pylist(), stdout, out


# --------------------------------------------------------------------------- by hand


def _expected_id(grid: dict, seed_index: int) -> str:
    # The documented formula, written out again here rather than called.
    text = json.dumps([7, grid, seed_index], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:12]


def _by_hand(row: dict) -> dict:
    """The row's run rebuilt from the base file and its recorded draws; metrics by numpy."""
    data = tomllib.loads((CAMPAIGNS / "base.toml").read_text())
    data["replanner"]["horizon"] = row["grid.replanner.horizon"]
    data["limits"]["u"] = row["grid.limits.u"]
    jitter = row["random.obstacle_jitter"]
    point, segment = data["obstacles"]
    point["position"] = [point["position"][0] + jitter[0], point["position"][1] + jitter[1]]
    for end in ("start", "end"):
        segment[end] = [segment[end][0] + jitter[2], segment[end][1] + jitter[3]]
    x, y, psi = data["vehicle"]["initial_state"]
    dx, dy = row["random.start_position"]
    data["vehicle"]["initial_state"] = [x + dx, y + dy, psi + row["random.start_heading"]]
    try:
        scenario = scenario_from_dict(data, "by hand")
    except ScenarioError as err:
        return {"status": "error", "error": str(err)}
    speed, direction = row["random.current_speed"], row["random.current_direction"]
    noise = row["random.noise_position"]
    result = simulate(scenario, steps=STEPS, disturbances=Disturbances(
        noise_std=(noise, noise, 0.0), seed=row["noise_seed"],
        current=(speed * math.cos(direction), speed * math.sin(direction))))
    error = result.states[:, :2] - result.references[:, :2]
    nearest = result.clearance.min(axis=1)
    jumps = np.diff(np.vstack([np.zeros(3), result.inputs]), axis=0) / result.limits
    return {
        "status": "ok",
        "rms_error_m": float(np.sqrt(np.mean(np.sum(error ** 2, axis=1)))),
        "min_clearance_m": float(nearest.min()),
        "collisions": int(np.count_nonzero(nearest < 0)),
        "fallbacks": int(np.count_nonzero(result.fallback)),
        "max_jump": float(np.abs(jumps).max()),
        "goal_reached": bool(np.linalg.norm(result.states[-1, :2] - [4.5, 1.5]) <= 0.5),
    }


def test_table_is_the_runs_by_hand_row_for_row(small) -> None:
    rows, _, _ = small
    expected_order = [(h, u, i) for h, u in itertools.product(HORIZONS, SPEEDS)
                      for i in range(SEEDS)]
    assert [(r["grid.replanner.horizon"], r["grid.limits.u"], r["seed_index"]) for r in rows] \
        == expected_order
    assert [r["run_id"] for r in rows] == [
        _expected_id({"replanner.horizon": h, "limits.u": u}, i) for h, u, i in expected_order]
    for row in rows:
        hand = _by_hand(row)
        assert row["status"] == hand["status"], row
        if hand["status"] == "error":
            # The same refusal, from the same loader; only the source named differs.
            assert row["error"].endswith(hand["error"].removeprefix("by hand"))
            continue
        for name, value in hand.items():
            if isinstance(value, float):
                assert row[name] == pytest.approx(value, rel=1e-12, abs=1e-12), name
            else:
                assert row[name] == value, name
        for name in TIMED:
            assert math.isfinite(row[name]) and row[name] > 0, name


def test_draws_respect_their_distributions(small) -> None:
    rows, _, _ = small
    ok = rows
    assert all(0 <= r["random.current_speed"] <= 0.5 for r in ok)
    assert all(0 <= r["random.noise_position"] <= 0.03 for r in ok)
    assert all(len(r["random.obstacle_jitter"]) == 4 for r in ok)
    assert all(abs(v) <= 0.3 for r in ok for v in r["random.obstacle_jitter"])
    # Different seeds of one grid point draw differently.
    assert len({r["random.current_speed"] for r in ok}) == len(ok)


def test_a_failing_level_is_a_row_and_the_others_complete(small) -> None:
    rows, _, _ = small
    failed = [r for r in rows if r["grid.replanner.horizon"] == 0]
    assert len(failed) == len(SPEEDS) * SEEDS
    for row in failed:
        assert row["status"] == "error"
        assert "replanner.horizon" in row["error"] and "got 0" in row["error"]
        assert row["rms_error_m"] is None and row["collisions"] is None
    done = [r for r in rows if r["grid.replanner.horizon"] != 0]
    assert len(done) == 12 and all(r["status"] == "ok" and r["error"] is None for r in done)


def test_only_replays_one_run_alone(small) -> None:
    rows, _, _ = small
    row = rows[-1]
    code, stdout, _ = _main(["sweep", str(SMALL), "--only", row["run_id"]])
    assert code == 0
    replay = json.loads(stdout)
    for name, value in row.items():
        if name not in TIMED:
            assert replay[name] == value, name
    assert _main(["sweep", str(SMALL), "--only", "nosuchrun"])[0] == 2


def test_summary_counts_levels_and_lists_worst_runs(small) -> None:
    rows, stdout, out = small
    lines = stdout.splitlines()
    for horizon in HORIZONS:
        line = next(li for li in lines if li.split()[:2] == ["replanner.horizon", str(horizon)])
        level = [r for r in rows if r["grid.replanner.horizon"] == horizon]
        errors = sum(r["status"] != "ok" for r in level)
        good = sum(r["status"] == "ok" and r["collisions"] == 0 for r in level)
        assert line.split()[2:5] == [str(len(level)), str(errors),
                                     f"{round(100 * good / len(level))}%"]
    # The worst runs are the failed ones, each with the command that replays it.
    failed = {r["run_id"] for r in rows if r["status"] != "ok"}
    commands = [li.split() for li in lines if "--only" in li]
    assert commands and all(c[:3] == ["rti-mpc", "sweep", str(SMALL)] for c in commands)
    assert {c[-1] for c in commands} <= failed
    for name in ("collision_rate", "clearance", "step_times"):
        assert (out.parent / f"small_{name}.png").read_bytes()[:4] == b"\x89PNG"


# --------------------------------------------------------------------------- resume


def test_resume_after_a_kill_completes_without_repeating(tmp_path) -> None:
    out = tmp_path / "long.parquet"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    # A session of its own, so the kill reaches the Dask worker processes it spawns too.
    proc = subprocess.Popen([sys.executable, "-m", "rti_mpc", "sweep", str(LONG), "--workers", "1",
                             "--out", str(out)], env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    parts = out.with_name(out.name + ".parts")
    deadline = time.monotonic() + 60
    try:
        while not list(parts.glob("part-*.parquet")):
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "no rows landed"
            time.sleep(0.05)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    before = sweep.read_results(out).to_pylist()
    total = sweep.load_campaign(LONG).runs
    assert 0 < len(before) < total
    with pytest.raises(FileExistsError, match="resume"):
        sweep.run_campaign(LONG, workers=1, out=out)

    table = sweep.run_campaign(LONG, workers=1, out=out, resume=True)
    ids = table.column("run_id").to_pylist()
    assert len(ids) == len(set(ids)) == total
    assert ids == [run.run_id for run in sweep.expand(sweep.load_campaign(LONG))]
    stats = json.loads(table.schema.metadata[sweep.STATS_KEY])
    assert stats["executed"] == total - len(before)
    # The rows from before the kill are the very same rows (a re-run would time differently).
    final = {r["run_id"]: r for r in table.to_pylist()}
    assert all(final[r["run_id"]] == r for r in before)
    assert pq.read_table(out).num_rows == total and not parts.exists()


# --------------------------------------------------------------------------- refusals

GOOD = """
name = "bad"
scenario = "circle"
seeds = 2
[grid]
"replanner.horizon" = [5, 6]
[random.current_speed]
distribution = "uniform"
low = 0.0
high = 0.5
"""


def _edit(old: str, new: str) -> str:
    assert old in GOOD
    return GOOD.replace(old, new)


@pytest.mark.parametrize("text, key", [
    (GOOD.replace("seeds = 2", "seedz = 2"), "seedz"),
    (GOOD.replace("seeds = 2", ""), "seeds"),
    (GOOD.replace("seeds = 2", "seeds = 0"), "seeds"),
    (GOOD.replace('name = "bad"', 'name = "bad"\nsteps = 2.5'), "steps"),
    (GOOD.replace('"circle"', '"nowhere.toml"'), "scenario"),
    (_edit("[5, 6]", "5"), 'grid."replanner.horizon"'),
    (_edit("[5, 6]", "[]"), 'grid."replanner.horizon"'),
    (_edit("[5, 6]", "[5, 5]"), 'grid."replanner.horizon"'),
    (_edit('"replanner.horizon"', '"replanner..horizon"'), 'grid."replanner..horizon"'),
    (_edit('"replanner.horizon"', '"obstacles[9].position"'), 'grid."obstacles[9].position"'),
    (_edit("random.current_speed", "random.wind"), "random.wind"),
    (_edit('"uniform"', '"beta"'), "random.current_speed.distribution"),
    (_edit("high = 0.5", "high = 0.0"), "random.current_speed.high"),
    (_edit("low = 0.0", "low = 0.0\nstd = 1.0"), "random.current_speed.std"),
    (GOOD.replace("seeds = 2", 'seeds = 2\nmetrics = ["rms"]'), "metrics"),
    (GOOD.replace("seeds = 2", 'seeds = 2\ntimeout = -1'), "timeout"),
    (GOOD + "\n[grid", ""),
])
def test_bad_campaign_files_are_refused_naming_file_and_key(tmp_path, text, key) -> None:
    path = tmp_path / "campaign.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        sweep.load_campaign(path)
    assert info.value.path == str(path) and info.value.key == key
    code, _, stderr = _main(["sweep", str(path)])
    assert code == 2 and stderr.startswith(f"error: {path}: ")


def test_grid_keys_may_be_quoted_or_dotted() -> None:
    quoted = sweep.campaign_from_dict(tomllib.loads(GOOD), "inline")
    dotted = sweep.campaign_from_dict(tomllib.loads(
        GOOD.replace('"replanner.horizon"', "replanner.horizon")), "inline")
    assert quoted.grid == dotted.grid == (("replanner.horizon", (5, 6)),)


def test_a_bad_base_scenario_is_refused_naming_its_file_and_key(tmp_path) -> None:
    base = (CAMPAIGNS / "base.toml").read_text().replace("u = 3.0", "u = -3.0")
    (tmp_path / "base.toml").write_text(base)
    (tmp_path / "c.toml").write_text(GOOD.replace('"circle"', '"base.toml"'))
    with pytest.raises(ScenarioError) as info:
        sweep.load_campaign(tmp_path / "c.toml")
    assert info.value.path == str(tmp_path / "base.toml") and info.value.key == "limits.u"


# --------------------------------------------------------------------------- pieces


def test_a_run_over_its_timeout_is_a_row() -> None:
    data = tomllib.loads(GOOD)
    data["timeout"] = 1e-6
    campaign = sweep.campaign_from_dict(data, "inline")
    row = sweep.execute(sweep.expand(campaign)[0], campaign)
    assert row["status"] == "timeout" and row["error"].startswith("timeout: over 1e-06 s at step")
    assert row["rms_error_m"] is None


def test_truncated_normal_matches_scipy() -> None:
    dist = sweep.Distribution("normal", low=-0.5, high=2.0, mean=0.3, std=1.2)
    draws = dist.sample(np.random.default_rng(1), 20000)
    reference = scipy.stats.truncnorm((-0.5 - 0.3) / 1.2, (2.0 - 0.3) / 1.2, loc=0.3, scale=1.2)
    assert draws.min() >= -0.5 and draws.max() <= 2.0
    assert scipy.stats.kstest(draws, reference.cdf).pvalue > 1e-3
    # Same generator state, same draws: runs are reproducible from their seed alone.
    assert np.array_equal(draws, dist.sample(np.random.default_rng(1), 20000))


@pytest.mark.parametrize("kwargs, field", [
    (dict(kind="beta", low=0.0, high=1.0), "kind"),
    (dict(kind="uniform", low=1.0, high=1.0), "high"),
    (dict(kind="uniform", low=-math.inf, high=1.0), "low"),
    (dict(kind="normal", low=0.0, high=1.0, std=0.0), "std"),
])
def test_distribution_validates_naming_the_field(kwargs, field) -> None:
    with pytest.raises(ValueError, match=rf"^Distribution\.{field}: "):
        sweep.Distribution(**kwargs)


def test_draws_do_not_depend_on_the_other_factors() -> None:
    data = tomllib.loads(GOOD)
    one = sweep.campaign_from_dict(data, "inline")
    more = copy.deepcopy(data)
    more["random"]["noise_heading"] = {"distribution": "uniform", "low": 0.0, "high": 0.1}
    two = sweep.campaign_from_dict(more, "inline")
    for a, b in zip(sweep.expand(one), sweep.expand(two)):
        assert a.run_id == b.run_id
        assert sweep.draw_random(one, a)["current_speed"] == sweep.draw_random(two, b)["current_speed"]


def test_import_needs_neither_dask_nor_pyarrow() -> None:
    code = ("import sys, rti_mpc, rti_mpc.cli, rti_mpc.sweep; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'dask', 'distributed', 'pyarrow'}))")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          check=True)
    assert done.stdout.strip() == "[]"


@pytest.mark.parametrize("missing", ["pyarrow", "distributed"])
def test_missing_extra_says_what_to_install(monkeypatch, tmp_path, missing) -> None:
    monkeypatch.setitem(sys.modules, missing, None)  # makes `import missing` fail
    with pytest.raises(ImportError, match=r'pip install "rti_mpc\[campaign\]"'):
        sweep.run_campaign(SMALL, out=tmp_path / "t.parquet")


def test_a_scheduler_address_runs_on_its_workers(tmp_path) -> None:
    distributed = pytest.importorskip("distributed")
    data = tomllib.loads(GOOD)
    data["steps"] = 5
    campaign = sweep.campaign_from_dict(data, "inline")
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                                  dashboard_address=None,
                                  scheduler_kwargs={"dashboard_address": ":0"}) as cluster:
        table = sweep.run_campaign(campaign, scheduler=cluster.scheduler_address,
                                   out=tmp_path / "t.parquet")
    stats = json.loads(table.schema.metadata[sweep.STATS_KEY])
    assert table.num_rows == campaign.runs == 4
    assert set(table.column("status").to_pylist()) == {"ok"}
    # The engine warmed the one worker of the cluster it was pointed at.
    assert len(stats["warm_up_s"]) == 1


def test_worst_runs_rank_failures_then_collisions_then_clearance() -> None:
    table = pa.Table.from_pylist([
        {"run_id": "fine", "status": "ok", "error": None, "collisions": 0,
         "min_clearance_m": 0.9, "rms_error_m": 0.1},
        {"run_id": "close", "status": "ok", "error": None, "collisions": 0,
         "min_clearance_m": 0.05, "rms_error_m": 0.1},
        {"run_id": "hit", "status": "ok", "error": None, "collisions": 3,
         "min_clearance_m": -0.1, "rms_error_m": 0.1},
        {"run_id": "failed", "status": "error", "error": "ScenarioError: x", "collisions": None,
         "min_clearance_m": None, "rms_error_m": None},
    ])
    worst = sweep.worst_runs(table, count=3)
    assert [w["run_id"] for w in worst] == ["failed", "hit", "close"]
    assert worst[0]["why"] == "ScenarioError: x" and "collisions = 3" in worst[1]["why"]
