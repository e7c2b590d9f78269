"""A campaign's summary: rates and quantiles per factor level, figures, the worst runs.

Works on the pyarrow table :func:`~rti_mpc.sweep.run_campaign` returns, with
numpy only (no pandas); the figures need matplotlib (``rti_mpc[plot]``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:  # pragma: no cover
    import pyarrow as pa

__all__ = ["save_plots", "summary_table", "worst_runs", "success"]

# Per metric: its column title and what to show. Quantiles of the tail that hurts:
# the high end of errors and times, the low end of clearance.
_SHOWN = {
    "rms_error_m": ("RMS err [m] p50/p90", (50, 90)),
    "min_clearance_m": ("clear [m] p10/p50", (10, 50)),
    "collisions": ("collided", "rate"),
    "fallbacks": ("fallbacks p50/p90", (50, 90)),
    "max_jump": ("jump p50/p90", (50, 90)),
    "step_median_us": ("step med [us] p50", (50,)),
    "step_p99_us": ("step p99 [us] p90", (90,)),
    "goal_reached": ("goal", "rate"),
}
RANDOM_BINS = 3
"""A random factor's runs are split into this many equal-count bins in the summary."""


def _column(table: "pa.Table", name: str) -> np.ndarray:
    """A column as a float array, NaN where null (bools as 0/1)."""
    values = table.column(name).to_pylist()
    return np.array([math.nan if v is None else float(v) for v in values], dtype=float)


def success(table: "pa.Table") -> np.ndarray:
    """Per row: the run finished (status ok) and, where recorded, without a collision."""
    ok = np.array([s == "ok" for s in table.column("status").to_pylist()], dtype=bool)
    if "collisions" in table.column_names:
        ok &= np.nan_to_num(_column(table, "collisions"), nan=1.0) == 0
    return ok


def _levels(table: "pa.Table", name: str) -> list[tuple[str, np.ndarray]]:
    """(label, row mask) per level of a factor column."""
    if name.startswith("grid."):
        values = table.column(name).to_pylist()
        seen: dict[Any, None] = dict.fromkeys(values)
        return [(str(level), np.array([v == level for v in values])) for level in seen]
    values = _column(table, name)
    edges = np.quantile(values, np.linspace(0, 1, RANDOM_BINS + 1))
    bins = np.clip(np.searchsorted(edges, values, side="right") - 1, 0, RANDOM_BINS - 1)
    return [(f"[{edges[b]:.3g}, {edges[b + 1]:.3g}]", bins == b) for b in range(RANDOM_BINS)
            if (bins == b).any()]


def _cell(values: np.ndarray, how: Any) -> str:
    finite = values[~np.isnan(values)]
    if how == "rate":
        return f"{np.mean(finite > 0):.0%}" if finite.size else "-"
    if not finite.size:
        return "-"
    return "/".join(f"{np.percentile(finite, q):.3g}" for q in how)


def _factors(table: "pa.Table") -> list[str]:
    import pyarrow as pa

    return [name for name in table.column_names if name.startswith("grid.")
            or (name.startswith("random.") and pa.types.is_floating(table.schema.field(name).type))]


def summary_table(table: "pa.Table") -> str:
    """Per factor level: runs, errors, success rate and the metrics' quantiles, as text.

    Success is a run that finished without an error and, when collisions are
    recorded, without one. Grid factors show each level; scalar random factors
    :data:`RANDOM_BINS` equal-count bins of their draws. Quantiles are over the
    runs that finished.
    """
    shown = [name for name in _SHOWN if name in table.column_names]
    header = ["factor", "level", "runs", "errors", "success"] + [_SHOWN[n][0] for n in shown]
    ok_all = success(table)
    errors = np.array([s != "ok" for s in table.column("status").to_pylist()])
    data = {name: _column(table, name) for name in shown}
    groups = [("all", "", np.ones(table.num_rows, dtype=bool))]
    groups += [(name.split(".", 1)[1], label, mask) for name in _factors(table)
               for label, mask in _levels(table, name)]
    body = []
    for factor, label, mask in groups:
        runs = int(mask.sum())
        body.append([factor, label, str(runs), str(int(errors[mask].sum())),
                     f"{ok_all[mask].mean():.0%}" if runs else "-"]
                    + [_cell(data[n][mask], _SHOWN[n][1]) for n in shown])
    widths = [max(len(row[i]) for row in [header, *body]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) if i < 2 else c.rjust(w) for i, (c, w) in
                       enumerate(zip(row, widths))) for row in [header, *body]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def worst_runs(table: "pa.Table", count: int = 5) -> list[dict[str, Any]]:
    """The ``count`` worst rows: failed runs first, then collisions, clearance, tracking error.

    Returns
    -------
    list of dict
        Each with ``run_id``, ``status`` and ``why`` (the error, or the metrics
        that ranked it).
    """
    rows = table.to_pylist()

    def badness(row: dict[str, Any]) -> tuple[float, ...]:
        def get(name: str, default: float) -> float:
            value = row.get(name)
            return default if value is None else float(value)

        return (row["status"] == "ok", -get("collisions", 0), get("min_clearance_m", math.inf),
                -get("rms_error_m", 0.0))

    worst = []
    for row in sorted(rows, key=badness)[:count]:
        if row["status"] != "ok":
            why = row["error"]
        else:
            why = ", ".join(f"{n} = {row[n]:.4g}" for n in ("collisions", "min_clearance_m",
                                                            "rms_error_m") if row.get(n) is not None)
        worst.append({"run_id": row["run_id"], "status": row["status"], "why": why})
    return worst


def save_plots(table: "pa.Table", folder: str | os.PathLike[str],
               stem: str = "campaign") -> list[Path]:
    """Draw the campaign's figures as PNG into ``folder``; returns the files written.

    ``<stem>_collision_rate.png`` (collision rate [%] against the current
    speed [m/s] if it is a random factor, else against the first grid
    factor's levels), ``<stem>_clearance.png`` (distribution of the minimum
    clearance [m]) and ``<stem>_step_times.png`` (histograms of the per-run
    step-time median and p99 [us]); each only if its metrics are recorded.
    """
    from ..plotting import _figure

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    ok = np.array([s == "ok" for s in table.column("status").to_pylist()], dtype=bool)
    written = []

    def save(fig: Any, name: str) -> None:
        path = folder / f"{stem}_{name}.png"
        fig.savefig(path, dpi=110)
        written.append(path)

    grid = [n for n in table.column_names if n.startswith("grid.")]
    if "collisions" in table.column_names and ok.any() and (
            "random.current_speed" in table.column_names or grid):
        collided = _column(table, "collisions")[ok] > 0
        fig = _figure(figsize=(6, 3.5))
        ax = fig.add_subplot()
        if "random.current_speed" in table.column_names:
            speed = _column(table, "random.current_speed")[ok]
            edges = np.linspace(speed.min(), speed.max() + 1e-12, 6)
            which = np.clip(np.searchsorted(edges, speed, side="right") - 1, 0, 4)
            centres = 0.5 * (edges[:-1] + edges[1:])
            rates = [100 * collided[which == b].mean() if (which == b).any() else np.nan
                     for b in range(5)]
            ax.plot(centres, rates, "o-")
            ax.set_xlabel("current speed [m/s]")
        else:
            levels = _levels(table.filter(ok), grid[0])
            ax.bar([label for label, _ in levels], [100 * collided[m].mean() for _, m in levels])
            ax.set_xlabel(grid[0].split(".", 1)[1])
        ax.set_ylabel("collision rate [%]")
        # A fixed floor of the scale, so that "no collisions" reads as a flat line at 0.
        ax.set_ylim(0, max(10.0, 1.1 * 100 * collided.mean() if collided.size else 0.0,
                           *(ax.get_ylim()[1:])))
        ax.set_title("collision rate (finished runs)")
        save(fig, "collision_rate")
    if "min_clearance_m" in table.column_names:
        clearance = _column(table, "min_clearance_m")
        clearance = clearance[np.isfinite(clearance)]
        if clearance.size:
            fig = _figure(figsize=(6, 3.5))
            ax = fig.add_subplot()
            ax.hist(clearance, bins=min(30, max(5, clearance.size // 2)), color="tab:blue")
            ax.axvline(0.0, color="tab:red", linestyle="--", label="contact")
            ax.set_xlabel("minimum clearance of a run [m]")
            ax.set_ylabel("runs")
            ax.legend()
            save(fig, "clearance")
    times = [n for n in ("step_median_us", "step_p99_us") if n in table.column_names]
    if times and ok.any():
        fig = _figure(figsize=(6, 3.5))
        ax = fig.add_subplot()
        values = {name: _column(table, name)[ok] for name in times}
        every = np.concatenate(list(values.values()))
        # Median and p99 differ by an order of magnitude or more: shared bins on a log scale.
        edges = np.geomspace(every.min(), every.max() * 1.001 + 1e-9, 30)
        for name, column in values.items():
            ax.hist(column, bins=edges, alpha=0.6, label=name.replace("_us", "").replace("_", " "))
        ax.set_xscale("log")
        ax.set_xlabel("step time per run [us]")
        ax.set_ylabel("runs")
        ax.legend()
        save(fig, "step_times")
    return written
