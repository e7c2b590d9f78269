"""The section-4 figures: structure, units, legends, obstacles to scale, PNG output."""

from __future__ import annotations

import dataclasses
import re
import sys

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Circle, Polygon  # noqa: E402

import rti_mpc  # noqa: E402
from rti_mpc import plotting  # noqa: E402
from rti_mpc.geometry import CircleObstacle  # noqa: E402

STEPS = 40
UNITS = re.compile(r"\[.+\]")
# function -> number of axes of its figure (the velocities carry a zoom column)
AXES = {
    plotting.plot_tracking: 1,
    plotting.plot_normalised_velocities: 6,
    plotting.plot_speed_jumps: 3,
    plotting.plot_step_times: 1,
}


def _scenario(name: str) -> rti_mpc.Scenario:
    scenario = rti_mpc.load_scenario(name)
    if name == "polyline":  # add a circle obstacle, off the path, to draw its core too
        scenario = dataclasses.replace(
            scenario, obstacles=(*scenario.obstacles, CircleObstacle((12.0, 1.0), 0.5)))
    return scenario


@pytest.fixture(scope="module", params=["circle", "polyline"])
def results(request) -> list[rti_mpc.SimResult]:
    scenario = _scenario(request.param)
    return [rti_mpc.simulate(scenario, "mpc", steps=STEPS),
            rti_mpc.simulate(scenario, "backstepping", steps=STEPS)]


def _legend_texts(fig: Figure) -> list[str]:
    legends = [*fig.legends, *(ax.get_legend() for ax in fig.axes)]
    return [t.get_text() for leg in legends if leg is not None for t in leg.get_texts()]


def _check_labels(fig: Figure) -> None:
    labels = [label for ax in fig.axes for label in (ax.get_xlabel(), ax.get_ylabel())]
    assert any(labels)
    for label in filter(None, labels):
        assert UNITS.search(label), label
    bottom = [ax for ax in fig.axes if ax.get_subplotspec().is_last_row()]
    assert all(ax.get_xlabel() for ax in bottom)
    left = [ax for ax in fig.axes if ax.get_subplotspec().is_first_col()]
    assert all(ax.get_ylabel() for ax in left)


def _inflated_and_cores(result: rti_mpc.SimResult) -> int:
    return result.obstacle_radius.size + int(np.count_nonzero(result.obstacle_own_radius > 0))


def _segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    s = np.clip(((p - a) @ d) / (d @ d), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * d), axis=1)


@pytest.mark.parametrize("function", list(AXES), ids=lambda f: f.__name__)
def test_figure_axes_labels_legend(results, function) -> None:
    fig = function(results)
    assert isinstance(fig, Figure)
    assert len(fig.axes) == AXES[function]
    _check_labels(fig)
    texts = " | ".join(_legend_texts(fig))
    assert "MPC" in texts and "backstepping" in texts


def test_replanned_trajectory(results) -> None:
    mpc = results[0]
    fig = plotting.plot_replanned_trajectory(mpc)
    assert isinstance(fig, Figure) and len(fig.axes) == 1
    ax = fig.axes[0]
    _check_labels(fig)
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    assert mpc.scenario in ax.get_title()
    assert ax.get_aspect() == 1.0
    texts = _legend_texts(fig)
    assert any("MPC" in t for t in texts)
    assert {"global reference", "re-planned trajectory", "start", "end"} <= set(texts)
    # the re-planned line is the plans' first points after the current state
    line = next(ln for ln in ax.get_lines() if ln.get_label() == "re-planned trajectory")
    np.testing.assert_allclose(line.get_xydata(), mpc.plans[:, 1, :2])


@pytest.mark.parametrize("function", [plotting.plot_replanned_trajectory, plotting.plot_tracking])
def test_obstacle_patches(results, function) -> None:
    result = results[0]
    ax = function(result).axes[0]
    assert len(ax.patches) == _inflated_and_cores(result)
    circles = [p for p in ax.patches if isinstance(p, Circle)]
    polygons = [p for p in ax.patches if isinstance(p, Polygon)]
    segment = ~np.all(np.isclose(result.obstacle_a, result.obstacle_b), axis=1)
    assert len(polygons) == int(segment.sum())
    radii = sorted(c.get_radius() for c in circles)
    expected = sorted([*result.obstacle_radius[~segment],
                       *result.obstacle_own_radius[result.obstacle_own_radius > 0]])
    np.testing.assert_allclose(radii, expected)


def test_capsule_contains_exactly_the_inflated_segment(results) -> None:
    result = results[0]
    ax = plotting.plot_replanned_trajectory(result).axes[0]
    polygons = [p for p in ax.patches if isinstance(p, Polygon)]
    segments = [(a, b, r) for a, b, r in zip(result.obstacle_a, result.obstacle_b,
                                             result.obstacle_radius) if not np.allclose(a, b)]
    assert len(polygons) == len(segments) >= 1
    rng = np.random.default_rng(1)
    for patch, (a, b, radius) in zip(polygons, segments):
        path = patch.get_path().transformed(patch.get_patch_transform())
        lo = np.minimum(a, b) - 2 * radius
        hi = np.maximum(a, b) + 2 * radius
        points = rng.uniform(lo, hi, size=(4000, 2))
        distance = _segment_distance(points, a, b)
        inside = [path.contains_point(p) for p in points]
        for p, d, hit in zip(points, distance, inside):
            if d < 0.99 * radius:
                assert hit, (p, d, radius)
            elif d > 1.01 * radius:
                assert not hit, (p, d, radius)
        # the core segment's ends and midpoint are inside, far beyond the caps is not
        for p in (a, b, (a + b) / 2):
            assert path.contains_point(p)
        along = (b - a) / np.linalg.norm(b - a)
        assert not path.contains_point(b + 1.05 * radius * along)
        assert path.contains_point(b + 0.95 * radius * along)


def test_speed_jumps_turning_points(results) -> None:
    fig = plotting.plot_speed_jumps(results)
    vertical = [ln for ln in fig.axes[0].get_lines() if ln.get_label() == "turning point"]
    assert vertical == []  # none within 2 s (polyline turns at 5 s and 10 s)
    assert fig.axes[0].get_xlim()[1] < results[0].time[-1] + 0.5
    turning = [dataclasses.replace(r, turning_times=np.array([0.5, 1.0, 99.0])) for r in results]
    fig = plotting.plot_speed_jumps(turning)
    for ax in fig.axes:
        xs = sorted(ln.get_xdata()[0] for ln in ax.get_lines()
                    if ln.get_linestyle() == ":")
        assert xs == [0.5, 1.0]
    assert "turning point" in _legend_texts(fig)


def test_velocities_mark_points_c_and_d(results) -> None:
    fig = plotting.plot_normalised_velocities(results)
    texts = _legend_texts(fig)
    assert any(t.startswith("C (t = 0.05 s)") for t in texts)
    assert any(t.startswith("D (t = 0.1 s)") for t in texts)
    nu = rti_mpc.metrics.normalised_inputs(results[1])
    markers = [ln.get_xydata()[0] for ln in fig.axes[0].get_lines()
               if ln.get_marker() in ("o", "D") and len(ln.get_xdata()) == 1]
    for k in (1, 2):
        assert any(np.allclose(m, (results[1].time[k], nu[k, 0])) for m in markers)


def test_step_times_log_scale_and_sample_time(results) -> None:
    fig = plotting.plot_step_times(results)
    ax = fig.axes[0]
    assert ax.get_yscale() == "log"
    dt_lines = [ln for ln in ax.get_lines() if ln.get_label().startswith("sample time")]
    assert len(dt_lines) == 1
    np.testing.assert_allclose(dt_lines[0].get_ydata(), 1e3 * results[0].dt)
    labels = {ln.get_label() for ln in ax.get_lines()}
    assert {"MPC step", "MPC re-planner", "MPC tracker", "backstepping step"} <= labels


def test_step_times_leave_out_the_first_step_and_say_so(results) -> None:
    # a first step that paid a 4 s JIT compile must not be drawn as a missed deadline
    slow_start = [dataclasses.replace(r, step_time=np.r_[4.0, r.step_time[1:]]) for r in results]
    fig = plotting.plot_step_times(slow_start)
    ax = fig.axes[0]
    for line in ax.get_lines():
        if line.get_label().endswith(" step"):
            assert line.get_xdata()[0] == results[0].time[1]
            assert max(line.get_ydata()) < 4000.0
    legend = " ".join(_legend_texts(fig))
    assert legend.count("first step left out (JIT compile included): 4000.0 ms") == 2


def test_single_result_accepted(results) -> None:
    fig = plotting.plot_tracking(results[1])
    assert "backstepping" in " ".join(_legend_texts(fig))
    with pytest.raises(ValueError):
        plotting.plot_step_times([])


def test_save_all_writes_five_pngs(results, tmp_path) -> None:
    paths = plotting.save_all(results, tmp_path / "out", "run")
    names = ["run_replanned.png", "run_tracking.png", "run_velocities.png", "run_jumps.png",
             "run_step_times.png"]
    assert [p.name for p in paths] == names
    for path in paths:
        assert path.parent == tmp_path / "out"
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert path.stat().st_size > 1000


def test_missing_matplotlib_names_the_extra(results, monkeypatch) -> None:
    monkeypatch.setitem(sys.modules, "matplotlib.figure", None)
    with pytest.raises(ImportError, match=re.escape('pip install "rti_mpc[plot]"')):
        plotting.plot_step_times(results)


def test_package_imports_without_matplotlib() -> None:
    import subprocess

    code = ("import sys; sys.modules['matplotlib'] = None; import rti_mpc, rti_mpc.plotting; "
            "assert 'matplotlib.figure' not in sys.modules or sys.modules['matplotlib.figure'] "
            "is None")
    subprocess.run([sys.executable, "-c", code], check=True)


# ------------------------------------------------------------------ animation


def _moving_result(steps: int = 12) -> rti_mpc.SimResult:
    """The polyline with a disc crossing it (moving) and one that appears late."""
    scenario = rti_mpc.load_scenario("polyline")
    scenario = dataclasses.replace(
        scenario, obstacles=(*scenario.obstacles,
                             CircleObstacle((5.0, 4.0), 0.3, velocity=(0.0, -1.0))),
        appears_at=(0.0,) * len(scenario.obstacles) + (0.3,))
    return rti_mpc.simulate(scenario, "mpc", steps=steps)


@pytest.mark.parametrize("stride", [1, 5])
def test_animate_writes_a_gif_with_a_frame_per_stride(tmp_path, stride) -> None:
    from PIL import Image

    result = _moving_result()
    path = plotting.animate(result, tmp_path / "run.gif", fps=10, stride=stride, dpi=40)
    assert path == tmp_path / "run.gif"
    with Image.open(path) as image:
        assert image.format == "GIF"
        # samples 0, stride, ... <= 12; Pillow merges identical consecutive frames, and
        # every frame here differs (the clock and the vehicle move)
        assert image.n_frames == 12 // stride + 1


def test_animate_draws_each_obstacle_where_it_was(tmp_path, monkeypatch) -> None:
    from matplotlib.animation import PillowWriter

    result = _moving_result()
    seen: list[list[tuple[tuple[float, float], bool]]] = []
    original = PillowWriter.grab_frame

    def grab(writer, **kwargs):  # record the discs' centres and visibility at each frame
        ax = writer.fig.axes[0]
        seen.append([(tuple(p.center), p.get_visible()) for p in ax.patches
                     if isinstance(p, Circle)])
        original(writer, **kwargs)

    monkeypatch.setattr(PillowWriter, "grab_frame", grab)
    plotting.animate(result, tmp_path / "run.gif", stride=3, dpi=40)
    frames = list(range(0, result.steps + 1, 3))
    assert len(seen) == len(frames)
    moving = result.obstacle_radius.size - 1  # the last obstacle: the moving disc
    for frame, k in zip(seen, frames):
        circles = [i for i in range(result.obstacle_radius.size)
                   if np.allclose(result.obstacle_a[i], result.obstacle_b[i])]
        centre, visible = frame[circles.index(moving)]
        np.testing.assert_allclose(centre, result.obstacle_track[k, moving], rtol=0, atol=1e-12)
        assert visible == (result.time[k] >= 0.3)  # not there before it appears


@pytest.mark.parametrize("kwargs, name", [
    (dict(path="run.png"), "path"),
    (dict(path="run"), "path"),
    (dict(path="run.gif", fps=0), "fps"),
    (dict(path="run.gif", fps=float("nan")), "fps"),
    (dict(path="run.gif", stride=0), "stride"),
    (dict(path="run.gif", stride=1.5), "stride"),
    (dict(path="run.gif", dpi=-1), "dpi"),
])
def test_animate_refuses_bad_arguments_naming_them(results, tmp_path, kwargs, name) -> None:
    kwargs = dict(kwargs, path=tmp_path / kwargs["path"])
    with pytest.raises(ValueError, match=rf"^{name}: "):
        plotting.animate(results[0], **kwargs)
    assert not list(tmp_path.iterdir())


def test_animate_mp4_without_ffmpeg_says_so(results, tmp_path, monkeypatch) -> None:
    from matplotlib import animation

    monkeypatch.setattr(animation.writers, "is_available", lambda name: name != "ffmpeg")
    with pytest.raises(RuntimeError, match="ffmpeg"):
        plotting.animate(results[0], tmp_path / "run.mp4")
