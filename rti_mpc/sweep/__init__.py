"""Monte-Carlo campaigns: many closed-loop runs of one scenario on Dask (``rti-mpc sweep``).

A campaign file (``docs/campaign-format.md``) names a base scenario, grid
factors (any scenario key with a list of levels), random factors (noise,
current, obstacle jitter, start spread), seeds and metrics. Each run is one
Dask task, deterministic from the campaign seed, its grid levels and its seed
index; rows stream into one Parquet table. Not imported by ``import rti_mpc``;
Dask and pyarrow are needed only to run a campaign::

    pip install "rti_mpc[campaign]"
"""

from .campaign import METRICS, RANDOM_FACTORS, Campaign, Distribution, campaign_from_dict, load_campaign
from .engine import QUIET_WORKERS, STATS_KEY, read_results, run_campaign, schema
from .report import save_plots, summary_table, worst_runs
from .runs import Run, RunTimeout, build_run, draw_random, execute, expand, make_run_id

__all__ = [
    "METRICS",
    "QUIET_WORKERS",
    "RANDOM_FACTORS",
    "STATS_KEY",
    "Campaign",
    "Distribution",
    "Run",
    "RunTimeout",
    "build_run",
    "campaign_from_dict",
    "draw_random",
    "execute",
    "expand",
    "load_campaign",
    "make_run_id",
    "read_results",
    "run_campaign",
    "save_plots",
    "schema",
    "summary_table",
    "worst_runs",
]
