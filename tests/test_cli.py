"""The ``rti-mpc`` command line: files written, the summary table, refusals, help, progress."""

from __future__ import annotations

import contextlib
import csv
import functools
import io
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import rti_mpc
from rti_mpc import cli, metrics
from rti_mpc.simulate import SimResult

pytest.importorskip("matplotlib")

BUILTINS = ("circle", "polyline")
CONTROLLERS = ("mpc", "backstepping")
PLOTS = ("replanned", "tracking", "velocities", "jumps", "step_times")
STEPS = 60
FORMATS = {key: fmt for key, _, fmt in cli._COLUMNS}


def _main(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = cli.main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def full_runs(tmp_path_factory) -> dict[str, tuple[int, str, str, Path]]:
    runs = {}
    for name in BUILTINS:
        out = tmp_path_factory.mktemp(f"cli_{name}")
        runs[name] = (*_main(["run", name, "--out", str(out), "--steps", str(STEPS)]), out)
    return runs


@pytest.fixture(params=BUILTINS)
def full(request, full_runs):
    return request.param, *full_runs[request.param]


def _table_rows(stdout: str) -> dict[str, list[str]]:
    """Rows of the printed table, keyed by controller: the cells as printed."""
    lines = stdout.splitlines()
    dashes = next(i for i, line in enumerate(lines) if set(line.replace(" ", "")) == {"-"})
    header = lines[dashes - 1]
    assert "controller" in header
    rows = {}
    for line in lines[dashes + 1:]:
        cells = line.split()
        if not cells or cells[0] not in CONTROLLERS:
            break
        rows[cells[0]] = cells[1:]
    return rows


# --------------------------------------------------------------------------- run


def test_run_writes_the_promised_files(full) -> None:
    name, code, _, err, out = full
    assert code == 0, err
    expected = {f"{name}_{c}{suffix}" for c in CONTROLLERS for suffix in (".npz", ".csv")}
    expected |= {"summary.json"} | {f"{name}_{plot}.png" for plot in PLOTS}
    assert {p.name for p in out.iterdir()} == expected
    for file in expected:
        assert (out / file).stat().st_size > 0, file
    for plot in PLOTS:
        assert (out / f"{name}_{plot}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_run_saves_the_requested_steps(full) -> None:
    name, code, _, _, out = full
    assert code == 0
    for controller in CONTROLLERS:
        result = SimResult.load_npz(out / f"{name}_{controller}.npz")
        assert (result.scenario, result.controller, result.steps) == (name, controller, STEPS)
        with open(out / f"{name}_{controller}.csv", newline="") as handle:
            rows = list(csv.reader(handle))
        assert rows[0][0] == "t" and len(rows) == STEPS + 1
        np.testing.assert_allclose([float(row[1]) for row in rows[1:]], result.states[:-1, 0],
                                   rtol=1e-9, atol=0)


def test_summary_table_equals_summary_json_and_metrics(full) -> None:
    name, code, stdout, _, out = full
    assert code == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scenario"] == name and summary["source"] == f"builtin:{name}"
    runs = {run["controller"]: run for run in summary["runs"]}
    assert list(runs) == list(CONTROLLERS)
    table = _table_rows(stdout)
    assert sorted(table) == sorted(CONTROLLERS)
    keys = [key for key, _, _ in cli._COLUMNS][1:]
    for controller in CONTROLLERS:
        row = runs[controller]
        # the saved data, loaded back, gives the same numbers
        recomputed = metrics.summary(SimResult.load_npz(out / f"{name}_{controller}.npz"))
        assert {k: row[k] for k in recomputed} == recomputed
        # the printed cells are those numbers, as formatted
        cells = table[controller]
        assert len(cells) == len(keys)
        for key, cell in zip(keys, cells):
            assert cell == FORMATS[key].format(row[key]), key
            decimals = len(cell.partition(".")[2])
            assert float(cell) == pytest.approx(row[key], abs=0.5 * 10.0 ** -decimals + 1e-12)
    assert f"{name}: {STEPS} samples of 0.05 s" in stdout
    assert f"wrote {4 + 1 + len(PLOTS)} files to {out}" in stdout


def test_no_plots_writes_no_png(tmp_path) -> None:
    code, _, err = _main(["run", "polyline", "--out", str(tmp_path), "--steps", "10",
                          "--no-plots"])
    assert code == 0, err
    assert not list(tmp_path.glob("*.png"))
    assert {p.name for p in tmp_path.iterdir()} == {
        "polyline_mpc.npz", "polyline_mpc.csv", "polyline_backstepping.npz",
        "polyline_backstepping.csv", "summary.json"}


def test_controller_mpc_writes_only_mpc_files(tmp_path) -> None:
    code, stdout, err = _main(["run", "circle", "--out", str(tmp_path), "--steps", "10",
                               "--controller", "mpc"])
    assert code == 0, err
    names = {p.name for p in tmp_path.iterdir()}
    assert {"circle_mpc.npz", "circle_mpc.csv", "summary.json"} <= names
    assert not any("backstepping" in n for n in names)
    assert {n for n in names if n.endswith(".png")} == {f"circle_{p}.png" for p in PLOTS}
    runs = json.loads((tmp_path / "summary.json").read_text())["runs"]
    assert [run["controller"] for run in runs] == ["mpc"]
    assert list(_table_rows(stdout)) == ["mpc"]


def test_controller_backstepping_writes_only_its_files(tmp_path) -> None:
    code, _, err = _main(["run", "circle", "--out", str(tmp_path), "--steps", "10",
                          "--controller", "backstepping", "--no-plots"])
    assert code == 0, err
    assert {p.name for p in tmp_path.iterdir()} == {
        "circle_backstepping.npz", "circle_backstepping.csv", "summary.json"}


def test_scenario_file_path(tmp_path) -> None:
    path = tmp_path / "mine.toml"
    path.write_text((Path(rti_mpc.__file__).parent / "scenarios" / "polyline.toml").read_text())
    code, stdout, err = _main(["run", str(path), "--out", str(tmp_path / "o"), "--steps", "5",
                               "--no-plots", "--controller", "mpc"])
    assert code == 0, err
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["source"] == str(path)
    assert (tmp_path / "o" / "polyline_mpc.npz").exists()


# --------------------------------------------------------------------------- refusals


def test_bad_scenario_file(tmp_path, capsys) -> None:
    text = (Path(rti_mpc.__file__).parent / "scenarios" / "polyline.toml").read_text()
    assert "u = 3.0" in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("u = 3.0", "u = -1", 1))
    out = tmp_path / "out"
    code = cli.main(["run", str(path), "--out", str(out)])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("error: ")
    assert "limits.u" in lines[0] and str(path) in lines[0]
    assert "Traceback" not in captured.err
    assert not out.exists()


def test_missing_file(tmp_path, capsys) -> None:
    path = tmp_path / "nope.toml"
    code = cli.main(["run", str(path), "--out", str(tmp_path / "out")])
    captured = capsys.readouterr()
    assert code == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and str(path) in lines[0]
    assert "not found" in lines[0]


def test_unknown_builtin_name(capsys) -> None:
    assert cli.main(["run", "no_such_scenario"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "circle" in err and "polyline" in err


@pytest.mark.parametrize("steps", ["0", "-4", "100000000"])
def test_bad_steps(tmp_path, capsys, steps) -> None:
    code = cli.main(["run", "circle", "--out", str(tmp_path / "out"), "--steps", steps])
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.startswith("error: --steps") and len(captured.err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_check(capsys) -> None:
    assert cli.main(["check", "circle"]) == 0
    out = capsys.readouterr().out
    assert out.splitlines()[0] == ("# circle (builtin:circle): 300 steps of 0.05 s, 4 obstacles; "
                                   "every key with its effective value")
    # every key with its value: the listing is TOML that loads back as the same scenario
    listed = tomllib.loads(out)
    assert rti_mpc.scenario_from_dict(listed, "builtin:circle") == rti_mpc.load_scenario("circle")
    assert listed["replanner"]["obstacle_range"] == 0.5
    assert listed["tracker"]["solver"]["backend"] == "osqp"
    assert "# time_limit not set: no time limit" in out


def test_check_lists_the_defaults_a_file_leaves_out(tmp_path, capsys) -> None:
    text = (Path(rti_mpc.__file__).parent / "scenarios" / "polyline.toml").read_text()
    path = tmp_path / "paper.toml"
    path.write_text('profile = "paper"\n' + text.replace("obstacle_range = 0.5", "")
                    .replace("zeta = 1.0", ""))
    assert cli.main(["check", str(path)]) == 0
    listed = tomllib.loads(capsys.readouterr().out)
    assert listed["profile"] == "paper"
    assert listed["replanner"]["obstacle_range"] == float("inf")
    assert listed["replanner"]["zeta"] == 0.01
    assert listed["replanner"]["solver"]["sqp_iterations"] == 20


# --------------------------------------------------------------------------- help and list


def test_help_mentions_every_command(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for word in ("rti-mpc", "run", "list", "check", "--version", "--help"):
        assert word in out, word


def test_run_help_mentions_every_option(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["run", "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for word in ("scenario", "--controller", "mpc", "backstepping", "both", "--out", "DIR",
                 "--no-plots", "--steps", "--progress", "--no-progress", "circle", "polyline"):
        assert word in out, word


def test_version(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"rti-mpc {rti_mpc.__version__}"


def test_list(capsys) -> None:
    assert cli.main(["list"]) == 0
    assert capsys.readouterr().out.split() == list(rti_mpc.list_builtin_scenarios())
    assert {"circle", "polyline"} <= set(rti_mpc.list_builtin_scenarios())


# --------------------------------------------------------------------------- process and progress


def test_module_entry_point(tmp_path) -> None:
    done = subprocess.run([sys.executable, "-m", "rti_mpc", "run", "polyline", "--steps", "20",
                           "--no-plots", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert "polyline: 20 samples" in done.stdout
    assert SimResult.load_npz(tmp_path / "polyline_mpc.npz").steps == 20
    assert done.stderr == ""  # not a terminal: no progress bar by default


def test_module_entry_point_exit_code_on_error(tmp_path) -> None:
    done = subprocess.run([sys.executable, "-m", "rti_mpc", "run", str(tmp_path / "x.toml")],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert done.stderr.startswith("error: ")


@pytest.fixture
def eager_progress(monkeypatch):
    monkeypatch.setattr(cli, "_Progress", functools.partial(cli._Progress, delay=0.0))


@pytest.mark.parametrize("flag", ["--progress", "--no-progress", None])
def test_progress_bar(tmp_path, capsys, eager_progress, flag) -> None:
    argv = ["run", "polyline", "--steps", "20", "--no-plots", "--controller", "mpc",
            "--out", str(tmp_path)]
    code = cli.main(argv + ([flag] if flag else []))
    captured = capsys.readouterr()
    assert code == 0
    if flag == "--progress":
        assert "polyline mpc [" in captured.err
        assert f"[{'#' * 30}] 20/20\n" in captured.err
        assert "\r" in captured.err
    else:  # off, and off by default when stderr is not a terminal
        assert captured.err == ""
    assert "[#" not in captured.out


@pytest.mark.parametrize("name, stem", [("sub/dir", "sub_dir"), ("../up", "up"), ("..", "scenario"),
                                        ("a b:c", "a_b_c")])
def test_a_scenario_name_is_made_safe_for_file_names(tmp_path, name, stem) -> None:
    base = (Path(rti_mpc.__file__).parent / "scenarios" / "polyline.toml").read_text()
    path = tmp_path / "named.toml"
    path.write_text(base.replace('name = "polyline"', f'name = "{name}"'))
    out = tmp_path / "out"
    assert cli.main(["run", str(path), "--steps", "5", "--no-plots", "--controller", "mpc",
                     "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == sorted(
        [f"{stem}_mpc.npz", f"{stem}_mpc.csv", "summary.json"])
    assert not (tmp_path / "up_mpc.npz").exists()


# --------------------------------------------------------------------------- bench


def test_bench_without_the_bench_code_fails_in_one_line(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(cli, "_BENCH_DIR", tmp_path / "no-checkout")
    assert cli.main(["bench", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the benchmark code is not installed") and len(err.splitlines()) == 1
    assert not (tmp_path / "out").exists()


def test_bench_without_the_bench_extra_fails_in_one_line(tmp_path, monkeypatch, capsys) -> None:
    monkeypatch.setattr(cli, "_BENCH_EXTRA", ("casadi", "no_such_peer_package_xyz"))
    assert cli.main(["bench", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: the bench extra is missing") and len(err.splitlines()) == 1
    assert "no_such_peer_package_xyz" in err and "--no-peers" in err


def test_bench_writes_into_a_new_folder(tmp_path, monkeypatch) -> None:
    # The timing itself takes minutes: stub the measurements, keep the order of writes.
    from rti_bench import step_time

    for name in ("bench_tracker", "bench_obstacles", "bench_horizon", "bench_memory"):
        monkeypatch.setattr(step_time, name, lambda steps: {})
    monkeypatch.setattr(step_time, "run_controller", lambda *a, **k: {})
    monkeypatch.setattr(step_time, "bench_jit", lambda: {})
    monkeypatch.setattr(step_time, "markdown", lambda results: "")
    # the plot is written beside the JSON, like savefig: it needs the folder to exist
    monkeypatch.setattr(step_time, "plot_scaling", lambda results, path: path.write_bytes(b"png"))
    out = tmp_path / "new" / "folder"
    assert cli.main(["bench", "--no-peers", "--steps", "1", "--out", str(out)]) == 0
    assert (out / "scaling.png").read_bytes() == b"png"
    assert json.loads((out / "step_time.json").read_text())["controller"] == {
        name: {} for name in rti_mpc.list_builtin_scenarios()}


# --------------------------------------------------------------------------- small fixes


def test_no_command_prints_the_help_and_exits_2() -> None:
    code, out, err = _main([])
    assert code == 2 and out == ""
    assert err.startswith("usage: rti-mpc") and all(c in err for c in ("run", "check", "bench"))


def test_no_command_as_a_process_exits_2() -> None:
    done = subprocess.run([sys.executable, "-m", "rti_mpc"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2 and "usage: rti-mpc" in done.stderr


def test_run_warns_when_the_start_is_inside_an_obstacle(tmp_path) -> None:
    text = (Path(rti_mpc.__file__).parent / "scenarios" / "polyline.toml").read_text()
    path = tmp_path / "inside.toml"
    # 0.1 m from the point obstacle at (5, 2), inflated by the hull radius 0.2 m
    path.write_text(text.replace("initial_state = [1.0, 1.0,", "initial_state = [5.1, 2.0,"))
    code, out, err = _main(["run", str(path), "--steps", "3", "--no-plots", "--controller", "mpc",
                            "--out", str(tmp_path / "out")])
    assert code == 0
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    assert len(warnings) == 1, err
    assert "obstacles[0]" in warnings[0] and "clearance -0.100 m" in warnings[0]
    assert str(path) in warnings[0]


def test_run_of_a_clear_start_prints_no_warning(tmp_path) -> None:
    code, _, err = _main(["run", "polyline", "--steps", "3", "--no-plots", "--controller", "mpc",
                          "--out", str(tmp_path)])
    assert code == 0 and "warning" not in err


def test_animate_writes_the_mpc_run_as_a_gif(tmp_path) -> None:
    from PIL import Image

    gif = tmp_path / "circle.gif"
    code, stdout, err = _main(["run", "circle", "--out", str(tmp_path / "o"), "--steps", "8",
                               "--no-plots", "--animate", str(gif), "--animate-stride", "4"])
    assert code == 0, err
    with Image.open(gif) as image:
        assert image.n_frames == 3  # samples 0, 4, 8
    assert "wrote 6 files" in stdout  # two runs' .npz and .csv, summary.json, the GIF


@pytest.mark.parametrize("argv, key", [
    (["--animate", "run.png"], "--animate"),
    (["--animate", "run.gif", "--animate-stride", "0"], "--animate-stride"),
])
def test_bad_animation_options_are_refused_before_the_run(tmp_path, argv, key) -> None:
    code, stdout, err = _main(["run", "circle", "--out", str(tmp_path / "o"), "--steps", "5",
                               "--no-plots", *argv])
    assert code == 2
    assert err.startswith(f"error: {key}: ") and stdout == ""
    assert not (tmp_path / "o").exists()
