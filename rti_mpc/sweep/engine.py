"""Run a campaign on Dask and stream its rows into Parquet.

Dask and pyarrow are optional (``pip install "rti_mpc[campaign]"``) and are
imported only inside the functions that need them.

Rows land as part files ``<out>.parts/part-*.parquet``, each written to a
hidden temporary name and renamed, so a killed campaign leaves every finished
batch readable (:func:`read_results`); a finished campaign combines them, in
campaign order, into the one table ``<out>`` and removes the parts.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .campaign import RANDOM_FACTORS, Campaign, load_campaign
from .runs import Run, execute, expand

if TYPE_CHECKING:  # pragma: no cover
    import pyarrow as pa

__all__ = ["QUIET_WORKERS", "STATS_KEY", "read_results", "run_campaign", "schema"]

STATS_KEY = b"rti_mpc.sweep.stats"
"""Schema metadata key of :func:`run_campaign`'s timings (JSON)."""
_INSTALL = 'pip install "rti_mpc[campaign]"'
QUIET_WORKERS = {
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
}
"""Dask settings of the local cluster's workers: fewer wake-ups of their own threads."""
# A worker's statistical profiler (every 10 ms), event-loop tick (20 ms) and monitors
# wake threads that take the GIL from the run's thread. Measured on the 2-core VM, a
# batch of 300-step circle runs took 70 ms a run in a plain process, 103 ms in a
# default worker and 74 ms in a worker with these settings (median of 3 clusters).
_INTS = ("index", "seed_index", "noise_seed", "collisions", "fallbacks")


def _pyarrow() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet  # noqa: F401 - registers pa.parquet
    except ImportError as err:
        raise ImportError(f"campaigns need pyarrow ({err}): {_INSTALL}") from err
    return pa


def _distributed() -> Any:
    try:
        import distributed
    except ImportError as err:
        raise ImportError(f"campaigns need dask[distributed] ({err}): {_INSTALL}") from err
    return distributed


def _level_type(pa: Any, levels: tuple[Any, ...]) -> Any:
    """The Arrow type of a grid column: its levels' scalar type, else their JSON text."""
    if all(isinstance(v, bool) for v in levels):
        return pa.bool_()
    if all(isinstance(v, int) and not isinstance(v, bool) for v in levels):
        return pa.int64()
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in levels):
        return pa.float64()
    if all(isinstance(v, str) for v in levels):
        return pa.string()
    return None  # arrays and tables: stored as JSON text


def schema(campaign: Campaign) -> "pa.Schema":
    """The Arrow schema of the campaign's table (one column per factor and metric)."""
    pa = _pyarrow()
    fields = [("run_id", pa.string()), ("index", pa.int64()), ("seed_index", pa.int64())]
    for key, levels in campaign.grid:
        fields.append((f"grid.{key}", _level_type(pa, levels) or pa.string()))
    for name, _ in campaign.random:
        many = RANDOM_FACTORS[name][0] != 1
        fields.append((f"random.{name}", pa.list_(pa.float64()) if many else pa.float64()))
    fields += [("noise_seed", pa.int64()), ("status", pa.string()), ("error", pa.string())]
    for name in campaign.metrics:
        kind = pa.bool_() if name == "goal_reached" else pa.int64() if name in _INTS else pa.float64()
        fields.append((name, kind))
    fields.append(("run_time_s", pa.float64()))
    return pa.schema(fields)


def _storable(campaign: Campaign, row: dict[str, Any]) -> dict[str, Any]:
    """``row`` with grid levels that have no scalar Arrow type turned into JSON text."""
    pa = _pyarrow()
    out = dict(row)
    for key, levels in campaign.grid:
        if _level_type(pa, levels) is None:
            out[f"grid.{key}"] = json.dumps(row[f"grid.{key}"])
    return out


def _parts_dir(out: Path) -> Path:
    return out.with_name(out.name + ".parts")


def _write_atomic(table: "pa.Table", path: Path) -> None:
    pa = _pyarrow()
    hidden = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    pa.parquet.write_table(table, hidden)
    # rename is atomic: a reader (or a resume after a kill) sees the whole file or none.
    os.replace(hidden, path)


def read_results(out: str | os.PathLike[str]) -> "pa.Table | None":
    """Every row written so far to ``out``: its combined table plus any part files.

    Parameters
    ----------
    out : str or os.PathLike
        The campaign's output path (``<out>.parts/`` is read too).

    Returns
    -------
    pyarrow.Table or None
        None if nothing has been written yet.
    """
    pa = _pyarrow()
    out = Path(out)
    files = [out] if out.is_file() else []
    parts = _parts_dir(out)
    if parts.is_dir():
        files += sorted(p for p in parts.glob("part-*.parquet"))
    if not files:
        return None
    return pa.concat_tables([pa.parquet.read_table(f) for f in files], promote_options="default")


def _warm_up(campaign: Campaign) -> float:
    """One short simulate of the base scenario: the JIT and imports, once per worker [s]."""
    from ..scenario import scenario_from_dict
    from ..simulate import simulate

    start = time.perf_counter()
    simulate(scenario_from_dict(campaign.base, campaign.base_source), campaign.controller, steps=3)
    return time.perf_counter() - start


def _warm_up_all(client: Any, campaign: Campaign) -> dict[str, float]:
    """Warm every worker up once; returns seconds per worker address."""
    from urllib.parse import urlsplit

    # First one worker per host, then the others: the first compiles and fills numba's
    # on-disk cache, the others load from it. With a cold cache on the 2-core VM, two
    # workers compiling side by side took 13 s each; one after the other 6.5 s + 0.2 s.
    first: dict[str, str] = {}
    addresses = list(client.scheduler_info(n_workers=-1)["workers"])
    for address in addresses:
        first.setdefault(urlsplit(address).hostname or address, address)
    seconds = client.run(_warm_up, campaign, workers=list(first.values()))
    rest = [a for a in addresses if a not in seconds]
    if rest:
        seconds.update(client.run(_warm_up, campaign, workers=rest))
    return seconds


class _Client:
    """A Dask client on a scheduler address, or on a local cluster it owns."""

    def __init__(self, workers: int | None, scheduler: str | None, runs: int) -> None:
        distributed = _distributed()
        self.cluster = None
        if scheduler is None:
            count = workers or max(1, min(os.cpu_count() or 1, runs))
            # One thread per process: numba's dispatchers and each run's OSQP instances then
            # live in one process each, and no two runs share a GIL.
            # No dashboard; the scheduler's small HTTP server (health routes) on a free port
            # rather than 8787, which another cluster on the machine may hold (Dask would
            # then warn on every campaign).
            import dask

            with dask.config.set(QUIET_WORKERS):  # the nanny hands its config to the worker
                self.cluster = distributed.LocalCluster(
                    n_workers=count, threads_per_worker=1, processes=True,
                    dashboard_address=None, scheduler_kwargs={"dashboard_address": ":0"})
            self.client = distributed.Client(self.cluster)
        else:
            self.client = distributed.Client(scheduler)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def _error_row(campaign: Campaign, run: Run, error: BaseException) -> dict[str, Any]:
    return {"run_id": run.run_id, "index": run.index, "seed_index": run.seed_index,
            **{f"grid.{key}": level for key, level in run.grid},
            "status": "error", "error": f"worker failed: {type(error).__name__}: {error}"}


def run_campaign(campaign: Campaign | str | os.PathLike[str], *, workers: int | None = None,
                 scheduler: str | None = None, out: str | os.PathLike[str] | None = None,
                 resume: bool = False, progress: Callable[[int, int], None] | None = None,
                 flush_seconds: float = 0.5) -> "pa.Table":
    """Run every run of a campaign as one Dask task each and return the table.

    Parameters
    ----------
    campaign : Campaign or path
        A campaign, or its file (see :func:`~rti_mpc.sweep.load_campaign`).
    workers : int, optional
        Worker processes of the local cluster (default: the cores, at most one
        per run); ignored with ``scheduler``.
    scheduler : str, optional
        Address of a running Dask scheduler (``tcp://host:8786``) instead of a
        local cluster; its workers need rti_mpc installed.
    out : path, optional
        The Parquet table (default: the campaign's ``out``).
    resume : bool
        Skip the runs whose ``run_id`` is already in ``out`` (or its parts).
        Without it, an ``out`` that holds rows is refused.
    progress : callable, optional
        Called as ``progress(done, total)`` after every finished run.
    flush_seconds : float
        Finished rows are written at least this often [s].

    Returns
    -------
    pyarrow.Table
        One row per run in campaign order (see :func:`~rti_mpc.sweep.execute`);
        its schema metadata :data:`STATS_KEY` holds the timings as JSON:
        ``cluster_start_s``, ``warm_up_s`` (per worker), ``first_result_s``
        (from the call to the first row), ``wall_s`` and ``executed``.

    Raises
    ------
    FileExistsError
        If ``out`` holds rows and ``resume`` is false.
    ImportError
        If Dask or pyarrow is missing.
    """
    start = time.perf_counter()
    pa = _pyarrow()
    distributed = _distributed()  # refuse before touching any file
    if not isinstance(campaign, Campaign):
        campaign = load_campaign(campaign)
    out = Path(campaign.out if out is None else out)
    runs = expand(campaign)
    done_before = read_results(out)
    if done_before is not None and not resume:
        raise FileExistsError(f"{out} already holds {done_before.num_rows} rows: resume to "
                              f"complete it (--resume), or remove it")
    done = set() if done_before is None else set(done_before.column("run_id").to_pylist())
    todo = [run for run in runs if run.run_id not in done]
    table_schema = schema(campaign)
    parts = _parts_dir(out)
    parts.mkdir(parents=True, exist_ok=True)
    stats: dict[str, Any] = {"runs": len(runs), "executed": len(todo), "warm_up_s": {}}
    finished = len(runs) - len(todo)
    if progress is not None:
        progress(finished, len(runs))
    if todo:
        session = time.strftime("%Y%m%dT%H%M%S")
        buffer: list[dict[str, Any]] = []
        written = 0

        def flush() -> None:
            nonlocal written
            if buffer:
                rows = [_storable(campaign, row) for row in buffer]
                name = f"part-{session}-{os.getpid()}-{written:06d}.parquet"
                _write_atomic(pa.Table.from_pylist(rows, schema=table_schema), parts / name)
                written += 1
                buffer.clear()

        engine = _Client(workers, scheduler, len(todo))
        try:
            stats["cluster_start_s"] = time.perf_counter() - start
            stats["warm_up_s"] = _warm_up_all(engine.client, campaign)
            futures = engine.client.map(execute, todo, campaign=campaign,
                                        key=[f"rti-mpc-run-{run.run_id}" for run in todo])
            by_key = {future.key: run for future, run in zip(futures, todo)}
            last_flush = time.perf_counter()
            arrived = distributed.as_completed(futures)
            while not arrived.is_empty():
                # Poll rather than block, so that finished rows reach the disk on time even
                # while the next run takes minutes.
                batch = arrived.next_batch(block=False)
                if not batch:
                    time.sleep(0.02)
                for future in batch:
                    try:
                        row = future.result()
                    except distributed.CancelledError:
                        continue  # the cluster is going away: no row, so --resume runs it again
                    except Exception as err:  # noqa: BLE001 - a run that kills its worker is a row
                        # execute() catches what a run raises: this is a worker that died on it
                        # (dask gave up after its allowed-failures retries).
                        row = _error_row(campaign, by_key[future.key], err)
                    future.release()
                    stats.setdefault("first_result_s", time.perf_counter() - start)
                    buffer.append(row)
                    finished += 1
                    if progress is not None:
                        progress(finished, len(runs))
                if buffer and time.perf_counter() - last_flush >= flush_seconds:
                    flush()
                    last_flush = time.perf_counter()
        finally:
            # Whatever stopped us (Ctrl-C included), keep what finished.
            flush()
            engine.close()
    table = _combine(out, runs, table_schema)
    stats["wall_s"] = time.perf_counter() - start
    return table.replace_schema_metadata({STATS_KEY: json.dumps(stats).encode()})


def _combine(out: Path, runs: tuple[Run, ...], table_schema: "pa.Schema") -> "pa.Table":
    """Write every row so far as the one table ``out``, in campaign order, and drop the parts."""
    pa = _pyarrow()
    table = read_results(out)
    table = pa.Table.from_pylist([], schema=table_schema) if table is None else table
    # A kill between writing ``out`` and dropping the parts leaves rows twice: keep the first.
    ids = table.column("run_id").to_pylist()
    first = {rid: i for i, rid in reversed(list(enumerate(ids)))}
    table = table.take(sorted(first.values()))
    order = {run.run_id: run.index for run in runs}
    # Rows of runs the campaign no longer has (it was edited) are kept, after the others.
    keys = [order.get(rid, len(runs) + i) for i, rid in enumerate(table.column("run_id").to_pylist())]
    table = table.take(sorted(range(table.num_rows), key=keys.__getitem__))
    _write_atomic(table, out)
    parts = _parts_dir(out)
    for part in parts.glob("part-*.parquet"):
        part.unlink()
    try:
        parts.rmdir()
    except OSError:  # someone else's file in there: leave it
        pass
    return table
