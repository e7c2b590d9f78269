"""Figures of the paper's section 4 for any :class:`~rti_mpc.simulate.SimResult`.

Every function returns a :class:`matplotlib.figure.Figure` built without pyplot
(so no GUI backend and no global figure state is involved); save it with
``fig.savefig(...)`` or write all five at once with :func:`save_all`.
matplotlib is an optional dependency, imported only when a figure is built::

    pip install "rti_mpc[plot]"
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Any, Sequence

import numpy as np

from .metrics import normalised_inputs, normalised_jumps
from .simulate import SimResult

if TYPE_CHECKING:  # pragma: no cover
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

__all__ = [
    "plot_replanned_trajectory",
    "plot_tracking",
    "plot_normalised_velocities",
    "plot_speed_jumps",
    "plot_step_times",
    "plot_forces_and_velocities",
    "save_all",
    "animate",
]

LABELS = {"mpc": "MPC", "backstepping": "backstepping"}
COLORS = {"mpc": "tab:blue", "backstepping": "tab:orange"}
REFERENCE_STYLE = dict(color="0.35", linestyle="--", linewidth=1.2, label="global reference")
REPLANNED_STYLE = dict(color="tab:green", linewidth=5.0, alpha=0.4, solid_capstyle="round",
                       label="re-planned trajectory")
POINTS_C_D = (("C", 0.05), ("D", 0.1))
"""The paper's points C and D: times [s] at which the first inputs are compared."""
CAP_VERTICES = 64
"""Vertices per half-circle cap of a segment's inflated (capsule) shape."""


def _figure(**kwargs: Any) -> "Figure":
    try:
        from matplotlib.figure import Figure
    except ImportError as exc:
        raise ImportError(
            'rti_mpc.plotting needs matplotlib: pip install "rti_mpc[plot]"'
        ) from exc
    return Figure(layout="constrained", **kwargs)


def _as_list(results: SimResult | Sequence[SimResult]) -> list[SimResult]:
    items = [results] if isinstance(results, SimResult) else list(results)
    if not items:
        raise ValueError("results: expected at least one SimResult")
    return items


def _label(result: SimResult) -> str:
    return LABELS.get(result.controller, result.controller)


def _color(result: SimResult, index: int) -> str:
    return COLORS.get(result.controller, f"C{index + 2}")


def _capsule(a: Sequence[float], b: Sequence[float], radius: float,
             cap_vertices: int = CAP_VERTICES) -> np.ndarray:
    """Outline of the set of points within ``radius`` of the segment ``a``-``b``.

    Parameters
    ----------
    a, b : array_like, shape (2,)
        Segment ends [m]; ``a == b`` gives a circle.
    radius : float
        Distance from the segment [m], > 0.
    cap_vertices : int
        Vertices per half-circle cap.

    Returns
    -------
    ndarray, shape (2 * cap_vertices, 2)
        Counter-clockwise polygon: a cap around ``b``, the offset line back to
        ``a``, a cap around ``a`` (the closing edge is the other offset line).
    """
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    d = b - a
    heading = np.arctan2(d[1], d[0]) if np.any(d) else 0.0
    sweep = np.linspace(-np.pi / 2, np.pi / 2, cap_vertices)
    cap_b = b + radius * np.column_stack([np.cos(heading + sweep), np.sin(heading + sweep)])
    cap_a = a + radius * np.column_stack([np.cos(heading + np.pi + sweep),
                                          np.sin(heading + np.pi + sweep)])
    return np.vstack([cap_b, cap_a])


def _draw_obstacles(ax: "Axes", result: SimResult) -> None:
    """Draw each obstacle's core and its inflated region, to scale.

    A point is a marker, a segment a line, a circle obstacle a disc of its own
    radius (a patch); the inflated region is a circle patch for points and
    circles and a capsule polygon for segments. So the axes gain one patch per
    obstacle plus one per circle obstacle.
    """
    from matplotlib.patches import Circle, Polygon

    core = dict(color="0.15", zorder=4)
    zone = dict(facecolor="tab:red", edgecolor="tab:red", alpha=0.3, linewidth=1.0, zorder=3)
    labelled = {"core": False, "zone": False, "trail": False}

    def label(key: str, text: str) -> str:
        first = not labelled[key]
        labelled[key] = True
        return text if first else "_nolegend_"

    for a, b, radius, own in zip(result.obstacle_a, result.obstacle_b,
                                 result.obstacle_radius, result.obstacle_own_radius):
        if np.allclose(a, b):
            ax.add_patch(Circle(a, radius, label=label("zone", "inflated obstacle"), **zone))
            if own > 0:
                ax.add_patch(Circle(a, own, label=label("core", "obstacle"),
                                    facecolor="0.15", edgecolor="none", zorder=4))
            else:
                ax.plot(*a, marker="x", markersize=6, linestyle="none",
                        label=label("core", "obstacle"), **core)
        else:
            ax.add_patch(Polygon(_capsule(a, b, radius), closed=True,
                                 label=label("zone", "inflated obstacle"), **zone))
            ax.plot(*np.column_stack([a, b]), linewidth=2.0, solid_capstyle="butt",
                    label=label("core", "obstacle"), **core)
    # moving obstacles: drawn above where they start; their path as a dotted trail and
    # their inflated region again, fainter, where they end
    track = getattr(result, "obstacle_track", np.zeros((0, 0, 2)))
    for o in range(track.shape[1] if track.ndim == 3 else 0):
        path = track[:, o]
        if np.allclose(path, path[0]):
            continue
        ax.plot(path[:, 0], path[:, 1], linestyle=":", color="tab:red", zorder=3,
                label=label("trail", "obstacle path"))
        ax.add_patch(Circle(path[-1], result.obstacle_radius[o], facecolor="none",
                            edgecolor="tab:red", linestyle="--", zorder=3))


def _legend(ax: "Axes", where: str = "right", ncols: int = 1) -> None:
    """One entry per distinct label, outside the data so that it hides nothing.

    ``where="right"`` puts it right of ``ax``; ``where="bottom"`` puts it below
    all axes of the figure, in ``ncols`` columns.
    """
    handles, labels = ax.get_legend_handles_labels()
    unique = dict(zip(labels, handles))
    if where == "bottom":
        ax.figure.legend(list(unique.values()), list(unique.keys()), loc="outside lower center",
                         ncols=ncols, fontsize="small", frameon=False)
    else:
        ax.legend(list(unique.values()), list(unique.keys()), loc="upper left",
                  bbox_to_anchor=(1.02, 1.0), borderaxespad=0.0, fontsize="small")


def _plan_axes(result: SimResult, title: str, obstacles: bool = True,
               **figure: Any) -> tuple["Figure", "Axes"]:
    """Make a figure sized to the scenario's extent, with the global reference and obstacles.

    ``obstacles=False`` leaves the obstacles out (the animation draws them per frame);
    ``figure`` goes to the figure (e.g. ``dpi``).
    """
    xy = np.vstack([result.references[:, :2], result.states[:, :2],
                    result.obstacle_a, result.obstacle_b])
    width, height = np.ptp(xy, axis=0) + 2 * max(result.obstacle_radius, default=0.0) + 1e-9
    fig = _figure(figsize=(9.0, float(np.clip(6.0 * height / width + 1.3, 3.5, 7.5))), **figure)
    ax = fig.add_subplot()
    ax.plot(result.references[:, 0], result.references[:, 1], **REFERENCE_STYLE)
    if obstacles:
        _draw_obstacles(ax, result)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    return fig, ax


def _start_end(ax: "Axes", result: SimResult) -> None:
    ax.plot(*result.states[0, :2], marker="o", color="tab:green", markeredgecolor="k",
            linestyle="none", zorder=6, label="start")
    ax.plot(*result.states[-1, :2], marker="s", color="tab:red", markeredgecolor="k",
            linestyle="none", zorder=6, label="end")


def plot_replanned_trajectory(result: SimResult, horizon_plans: int = 6) -> "Figure":
    """Plot the re-planned trajectory around the obstacles (paper Figs. 7 and 12).

    Parameters
    ----------
    result : SimResult
        One run (usually the MPC one).
    horizon_plans : int
        How many full horizon plans, evenly spaced over the run, to draw faintly
        (0 for none).

    Returns
    -------
    matplotlib.figure.Figure
        One axes: the global reference, the re-planned trajectory (each step's
        first planned point after the current state), the vehicle path, the
        obstacles to scale, and start and end markers.
    """
    fig, ax = _plan_axes(result, f"Re-planned trajectory: {result.scenario} ({_label(result)})")
    if horizon_plans > 0 and result.steps:
        picks = np.linspace(0, result.steps - 1, horizon_plans + 2).astype(int)[1:-1]
        for n, k in enumerate(np.unique(picks)):
            ax.plot(result.plans[k, :, 0], result.plans[k, :, 1], color="tab:purple",
                    alpha=0.6, linewidth=1.0, marker=".", markersize=4, zorder=5,
                    label="horizon plan" if n == 0 else "_nolegend_")
    ax.plot(result.plans[:, 1, 0], result.plans[:, 1, 1], **REPLANNED_STYLE)
    ax.plot(result.states[:, 0], result.states[:, 1], color=_color(result, 0),
            linewidth=0.9, zorder=4, label=f"vehicle path ({_label(result)})")
    _start_end(ax, result)
    _legend(ax)
    return fig


def plot_tracking(results: SimResult | Sequence[SimResult]) -> "Figure":
    """Plot each vehicle path against its re-planned trajectory (Figs. 8, 13).

    Parameters
    ----------
    results : SimResult or sequence of SimResult
        Runs of one scenario (MPC and backstepping); obstacles and the global
        reference are taken from the first.

    Returns
    -------
    matplotlib.figure.Figure
        One axes with the global reference, every run's re-planned trajectory
        (a wide pale band in the run's colour) and vehicle path (a thin line on
        it), and the obstacles.
    """
    items = _as_list(results)
    fig, ax = _plan_axes(items[0], f"Tracking: {items[0].scenario}")
    for i, result in enumerate(items):
        color = _color(result, i)
        ax.plot(result.plans[:, 1, 0], result.plans[:, 1, 1], color=color, linewidth=5.0,
                alpha=0.3, solid_capstyle="round", label=f"re-planned ({_label(result)})")
    for i, result in enumerate(items):
        ax.plot(result.states[:, 0], result.states[:, 1], color=_color(result, i),
                linewidth=1.2, label=f"path ({_label(result)})")
    _start_end(ax, items[0])
    _legend(ax)
    return fig


def _stacked(items: list[SimResult], values: list[np.ndarray], ylabels: Sequence[str],
             title: str, zoom: float | None = None) -> tuple["Figure", np.ndarray, np.ndarray]:
    """Three time plots sharing the time axis, one line per run, ±1 dashed.

    With ``zoom`` [s], a narrow second column repeats the first ``zoom`` seconds
    sample by sample (its axes are returned second, else an empty array).
    """
    fig = _figure(figsize=(9.0, 7.0))
    if zoom is None:
        axes, zoomed = fig.subplots(3, 1, sharex=True), np.zeros(0, dtype=object)
    else:
        grid = fig.subplots(3, 2, sharex="col", sharey="row", width_ratios=(4, 1))
        axes, zoomed = grid[:, 0], grid[:, 1]
    for i, (result, value) in enumerate(zip(items, values)):
        t = result.time[: result.steps]
        for j, ax in enumerate(axes):
            ax.plot(t, value[:, j], color=_color(result, i), linewidth=1.2,
                    label=_label(result))
            if zoomed.size:
                first = t <= zoom + 1e-9
                zoomed[j].plot(t[first], value[first, j], color=_color(result, i),
                               linewidth=1.2, marker=".", markersize=5)
    for ax in [*axes, *zoomed]:
        for level in (-1.0, 1.0):
            ax.axhline(level, color="k", linestyle="--", linewidth=0.8)
        ax.grid(True, alpha=0.3)
    for ax, ylabel in zip(axes, ylabels):
        ax.set_ylabel(ylabel)
    axes[-1].set_xlabel("time [s]")
    if zoomed.size:
        zoomed[-1].set_xlabel(f"time [s] (first {zoom:g} s)")
        zoomed[-1].set_xlim(-0.1 * zoom, 1.1 * zoom)
        for ax in zoomed:
            ax.tick_params(labelleft=False)
    fig.suptitle(title)
    return fig, axes, zoomed


def plot_normalised_velocities(results: SimResult | Sequence[SimResult],
                               zoom: float = 0.3) -> "Figure":
    """Plot the inputs over their bounds, u/u_max, v/v_max, r/r_max (Figs. 9, 14).

    Parameters
    ----------
    results : SimResult or sequence of SimResult
        Runs to compare.
    zoom : float
        Length [s] of the run's start shown enlarged in a narrow right column,
        where the points C and D are labelled.

    Returns
    -------
    matplotlib.figure.Figure
        Three stacked axes against time with dashed lines at ±1 (the bounds),
        each with its zoom on the start (six axes in all), and the paper's
        points C (t = 0.05 s, circle) and D (t = 0.1 s, diamond) on every run.
    """
    items = _as_list(results)
    values = [normalised_inputs(r) for r in items]
    ylabels = (r"$u/u_{\max}$ [-]", r"$v/v_{\max}$ [-]", r"$r/r_{\max}$ [-]")
    fig, axes, zoomed = _stacked(items, values, ylabels,
                                 f"Normalised velocities: {items[0].scenario}", zoom=zoom)
    for name, t_mark in POINTS_C_D:
        marker = "o" if name == "C" else "D"
        axes[0].plot([], [], marker=marker, color="0.7", markeredgecolor="k",
                     linestyle="none", label=f"{name} (t = {t_mark:g} s)")
        for i, (result, value) in enumerate(zip(items, values)):
            k = int(round(t_mark / result.dt))
            if k >= result.steps:
                continue
            for j in range(3):
                for ax in (axes[j], zoomed[j]):
                    ax.plot(result.time[k], value[k, j], marker=marker, markersize=6,
                            color=_color(result, i), markeredgecolor="k",
                            linestyle="none", zorder=5)
        for ax in zoomed:
            ax.axvline(t_mark, color="0.5", linestyle=":", linewidth=1.0)
            ax.text(t_mark, 1.02, name, transform=ax.get_xaxis_transform(),
                    ha="center", va="bottom", fontsize="small")
    _legend(axes[0], where="bottom", ncols=4)
    return fig


def plot_speed_jumps(results: SimResult | Sequence[SimResult]) -> "Figure":
    """Plot the normalised input change per sample, Δu/u_max, Δv/v_max, Δr/r_max (Figs. 10, 15).

    Parameters
    ----------
    results : SimResult or sequence of SimResult
        Runs to compare.

    Returns
    -------
    matplotlib.figure.Figure
        Three stacked axes against time (see
        :func:`~rti_mpc.metrics.normalised_jumps`), dashed lines at ±1, and the
        reference's turning points within the run as dotted vertical lines.
    """
    items = _as_list(results)
    ylabels = (r"$\Delta u/u_{\max}$ [-]", r"$\Delta v/v_{\max}$ [-]",
               r"$\Delta r/r_{\max}$ [-]")
    fig, axes, _ = _stacked(items, [normalised_jumps(r) for r in items], ylabels,
                            f"Normalised speed jumps per sample: {items[0].scenario}")
    t_end = max(r.time[-1] for r in items)
    for n, t_turn in enumerate(t for t in items[0].turning_times if t <= t_end):
        for ax in axes:
            ax.axvline(t_turn, color="tab:purple", linestyle=":", linewidth=1.5,
                       label="turning point" if n == 0 else "_nolegend_")
    _legend(axes[0], where="bottom", ncols=3)
    return fig


def plot_step_times(results: SimResult | Sequence[SimResult]) -> "Figure":
    """Plot the computation time per step against the sample time (Figs. 11, 17).

    Parameters
    ----------
    results : SimResult or sequence of SimResult
        Runs to compare.

    Returns
    -------
    matplotlib.figure.Figure
        One axes, log time scale [ms]: every run's whole step, for MPC runs also
        the re-planner and tracker parts, and the sample time ``dt``. The first
        step is left out of the curves: it includes the numba JIT compilation (or
        loading its cache), seconds that say nothing about the deadline of later
        steps; the legend says so and gives its time.
    """
    items = _as_list(results)
    fig = _figure(figsize=(9.0, 4.5))
    ax = fig.add_subplot()
    for i, result in enumerate(items):
        # from the second step on: the first one pays the JIT (see the docstring)
        t = result.time[1: result.steps]
        color = _color(result, i)
        ax.plot(t, 1e3 * result.step_time[1:], color=color, linewidth=1.2,
                label=f"{_label(result)} step")
        if result.controller == "mpc":
            ax.plot(t, 1e3 * result.replanner_time[1:], color=color, linewidth=0.8,
                    linestyle="--", alpha=0.8, label=f"{_label(result)} re-planner")
            ax.plot(t, 1e3 * result.tracker_time[1:], color=color, linewidth=0.8,
                    linestyle=":", alpha=0.8, label=f"{_label(result)} tracker")
        if result.steps:
            ax.plot([], [], linestyle="none",  # a legend entry only
                    label=f"{_label(result)} first step left out (JIT compile included): "
                          f"{1e3 * result.step_time[0]:.1f} ms")
    ax.axhline(1e3 * items[0].dt, color="tab:red", linewidth=1.2,
               label=f"sample time dt = {1e3 * items[0].dt:g} ms")
    ax.set_yscale("log")
    ax.set_ylim(top=3e3 * items[0].dt)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("computation time [ms]")
    ax.set_title(f"Computation time per step: {items[0].scenario}")
    ax.grid(True, which="major", alpha=0.4)
    ax.grid(True, which="minor", alpha=0.15)
    _legend(ax)
    return fig


def plot_forces_and_velocities(result: SimResult) -> "Figure":
    """Plot a dynamic vehicle's commanded vs achieved velocities and inputs (issue 11).

    Parameters
    ----------
    result : SimResult
        A run of a dynamic vehicle (``result.dynamic``).

    Returns
    -------
    matplotlib.figure.Figure
        Left: the re-planner's first planned velocity and the vehicle's velocity,
        u [m/s], v [m/s], r [rad/s], with the plan's bounds dashed. Right: per input
        of the model, the tracker's command and what the actuators delivered, with
        the input's bounds dashed.

    Raises
    ------
    ValueError
        If the run is of the kinematic model (it has no forces).
    """
    if not result.dynamic:
        raise ValueError("result: expected a run of a dynamic vehicle (result.dynamic), "
                         f"got one of the kinematic model ({result.scenario!r})")
    nf = result.forces.shape[1]
    rows = max(3, nf)
    fig = _figure(figsize=(11.0, 2.2 * rows))
    axes = fig.subplots(rows, 2, sharex=True, squeeze=False)
    t = result.time[: result.steps]
    for j, label in enumerate((r"$u$ [m/s]", r"$v$ [m/s]", r"$r$ [rad/s]")):
        ax = axes[j, 0]
        ax.plot(t, result.planned_velocities[:, j], color="tab:blue", label="planned")
        ax.plot(t, result.inputs[:, j], color="tab:orange", label="achieved")
        for bound in (-result.limits[j], result.limits[j]):
            ax.axhline(bound, color="0.5", linestyle="--", linewidth=1.0)
        ax.set_ylabel(label)
    for j in range(nf):
        ax = axes[j, 1]
        ax.plot(t, result.forces[:, j], color="tab:blue", label="commanded")
        ax.plot(t, result.forces_applied[:, j], color="tab:orange", label="delivered")
        for bound in (result.force_lower[j], result.force_upper[j]):
            ax.axhline(bound, color="0.5", linestyle="--", linewidth=1.0)
        ax.set_ylabel(str(result.input_names[j]))
    for ax in axes[3:, 0]:
        ax.set_visible(False)
    for ax in axes[nf:, 1]:
        ax.set_visible(False)
    axes[rows - 1, 0].set_xlabel("t [s]")
    axes[rows - 1, 1].set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize="small")
    axes[0, 1].legend(loc="best", fontsize="small")
    fig.suptitle(f"Velocities and inputs: {result.scenario}")
    return fig


def save_all(results: SimResult | Sequence[SimResult], directory: str | os.PathLike,
             prefix: str) -> list[Path]:
    """Write the five figures as PNG files (dpi 120).

    Parameters
    ----------
    results : SimResult or sequence of SimResult
        Runs of one scenario; the re-planned figure uses the first MPC run (or
        the first run if none is MPC).
    directory : str or path-like
        Where to write (created if missing).
    prefix : str
        File name prefix: ``{prefix}_replanned.png``, ``{prefix}_tracking.png``,
        ``{prefix}_velocities.png``, ``{prefix}_jumps.png``,
        ``{prefix}_step_times.png``, and for a dynamic vehicle ``{prefix}_forces.png``
        (:func:`plot_forces_and_velocities` of that run).

    Returns
    -------
    list of pathlib.Path
        The files written, in that order.
    """
    items = _as_list(results)
    main = next((r for r in items if r.controller == "mpc"), items[0])
    figures = {
        "replanned": lambda: plot_replanned_trajectory(main),
        "tracking": lambda: plot_tracking(items),
        "velocities": lambda: plot_normalised_velocities(items),
        "jumps": lambda: plot_speed_jumps(items),
        "step_times": lambda: plot_step_times(items),
    }
    if main.dynamic:
        figures["forces"] = lambda: plot_forces_and_velocities(main)
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for name, build in figures.items():
        path = out / f"{prefix}_{name}.png"
        build().savefig(path, dpi=120)
        paths.append(path)
    return paths


ANIMATION_FORMATS = {".gif": "pillow", ".mp4": "ffmpeg"}
"""Animation file types :func:`animate` writes, and the matplotlib writer each needs."""


def animate(result: SimResult, path: str | os.PathLike, fps: float = 20.0, stride: int = 1,
            dpi: float = 80.0) -> Path:
    """Write a run as an animation: the vehicle, its plan and the obstacles at each time.

    Each frame shows the global reference, the path so far, the vehicle (a marker
    and a heading line), the last plan made at or before that sample, and every obstacle
    where it was then (its inflated region; moving ones follow ``result.obstacle_track``;
    one that does not exist yet, under ``appears_at``, is left out), with the time.

    Parameters
    ----------
    result : SimResult
        One run with n samples.
    path : str or path-like
        File to write: ``.gif`` (matplotlib's Pillow writer; Pillow comes with
        matplotlib) or ``.mp4`` (needs ``ffmpeg`` on the PATH).
    fps : float
        Frames per second of the file, > 0. ``fps = 1 / (stride * result.dt)`` plays
        in real time.
    stride : int
        Samples per frame, >= 1: frames at samples ``0, stride, 2 stride, ... <= n``,
        so ``n // stride + 1`` frames.
    dpi : float
        Pixels per inch of the 9-inch-wide figure, > 0.

    Returns
    -------
    pathlib.Path
        ``path``.

    Raises
    ------
    ValueError
        If ``path`` has another extension, or ``fps``, ``stride`` or ``dpi`` is out of
        range (the message names the argument).
    RuntimeError
        If ``path`` is an MP4 file and matplotlib finds no ffmpeg.
    """
    out = Path(path)
    writer_name = ANIMATION_FORMATS.get(out.suffix.lower())
    if writer_name is None:
        raise ValueError(f"path: expected a file ending in {' or '.join(ANIMATION_FORMATS)}, "
                         f"got {str(path)!r}")
    for name, value in (("fps", fps), ("dpi", dpi)):
        if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
                or not np.isfinite(value) or value <= 0:
            raise ValueError(f"{name}: expected a positive number, got {value!r}")
    if isinstance(stride, (bool, np.bool_)) or not isinstance(stride, (int, np.integer)) \
            or stride < 1:
        raise ValueError(f"stride: expected an integer >= 1, got {stride!r}")
    fig, ax = _plan_axes(result, f"{result.scenario} ({_label(result)})", obstacles=False,
                         dpi=float(dpi))
    from matplotlib import animation
    from matplotlib.patches import Circle, Polygon

    if not animation.writers.is_available(writer_name):
        raise RuntimeError(f"writing {out.suffix} needs {writer_name}, which matplotlib "
                           f"cannot find (install it, or write a .gif)")
    track = result.obstacle_track
    zone = dict(facecolor="tab:red", edgecolor="tab:red", alpha=0.3, linewidth=1.0, zorder=3)
    discs: list[tuple[int, Any]] = []
    segments: list[tuple[int, Any]] = []
    for o, (a, b, radius) in enumerate(zip(result.obstacle_a, result.obstacle_b,
                                           result.obstacle_radius)):
        label = "inflated obstacle" if o == 0 else "_nolegend_"
        if np.allclose(a, b):
            discs.append((o, ax.add_patch(Circle(track[0, o], radius, label=label, **zone))))
        else:  # segments do not move
            segments.append((o, ax.add_patch(Polygon(_capsule(a, b, radius), closed=True,
                                                     label=label, **zone))))
    # fixed limits: the frames must not rescale, and the moving discs must stay in view
    reach = max(result.obstacle_radius, default=0.0)
    xy = np.vstack([result.references[:, :2], result.states[:, :2], result.obstacle_a,
                    result.obstacle_b, track.reshape(-1, 2)])
    low, high = xy.min(axis=0) - reach - 0.5, xy.max(axis=0) + reach + 0.5
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    color = _color(result, 0)
    (trail,) = ax.plot([], [], color=color, linewidth=0.9, zorder=4, label="vehicle path")
    (plan,) = ax.plot([], [], color="tab:purple", marker=".", markersize=4, linewidth=1.0,
                      zorder=5, label="horizon plan")
    (vehicle,) = ax.plot([], [], marker="o", color=color, markeredgecolor="k",
                         linestyle="none", zorder=6, label="vehicle")
    (heading,) = ax.plot([], [], color="k", linewidth=1.5, zorder=6)
    clock = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize="small")
    _legend(ax)
    arrow = 0.05 * float(np.max(high - low))
    n = result.steps
    # lay the figure out once: the constrained layout would be solved again at every frame
    fig.canvas.draw()
    fig.set_layout_engine("none")
    writer = animation.writers[writer_name](fps=float(fps))
    with writer.saving(fig, str(out), float(dpi)):
        for k in range(0, n + 1, stride):
            x, y, psi = result.states[k, :3]
            trail.set_data(result.states[: k + 1, 0], result.states[: k + 1, 1])
            planned = result.plans[min(k, n - 1)] if n else result.states[:1]
            plan.set_data(planned[:, 0], planned[:, 1])
            vehicle.set_data([x], [y])
            heading.set_data([x, x + arrow * np.cos(psi)], [y, y + arrow * np.sin(psi)])
            # an obstacle that does not exist yet has no clearance (inf)
            exists = np.isfinite(result.clearance[k]) if result.clearance.size else ()
            for o, patch in discs:
                patch.center = tuple(track[k, o])
                patch.set_visible(bool(exists[o]))
            for o, patch in segments:
                patch.set_visible(bool(exists[o]))
            clock.set_text(f"t = {result.time[k]:.2f} s")
            writer.grab_frame()
    return out
