"""Campaigns: many simulations from one YAML spec, run as Dask tasks, kept in a Parquet table.

    from hil.campaign import load_campaign, run_and_report
    summary = run_and_report(load_campaign("examples/campaign-load-cases.yaml"), "out/c")

Modules: ``spec`` (the YAML spec, validation, expansion into runs), ``runner`` (one run: the
Dask task ``execute_run`` and the in-process ``run_in_process`` / ``run_serial``), ``warmup``
(the workers' warm-up plugin), ``engine`` (the cluster and the loop that sends the runs and
writes the rows), ``table`` (the Parquet results table),
``stats`` (paired change vs passive with 95 % CIs over seeds), ``plots`` (trade-off plots),
``evaluate`` (``truck-hil evaluate --seeds``), ``sweep`` (``truck-hil sweep``), ``bench``
(``truck-hil bench campaign``). docs/campaign.md is the user's page.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, TextIO

from hil.campaign.engine import CampaignResult, execute_run, run_campaign, run_serial
from hil.campaign.spec import Campaign, RunSpec, SpecError, campaign_from_dict, load_campaign
from hil.campaign.stats import format_summary, summarise, summary_json
from hil.campaign.table import ResultStore

__all__ = ["Campaign", "CampaignResult", "ResultStore", "RunSpec", "SpecError",
           "campaign_from_dict", "execute_run", "load_campaign", "run_and_report",
           "run_campaign", "run_serial", "write_report"]


def write_report(campaign: Campaign, result: CampaignResult, out: str | Path) -> dict[str, Any]:
    """Summary (DIR/summary.json, DIR/summary.txt) and trade-off PNGs of a finished campaign."""
    outdir = Path(out)
    groups = summarise(result.rows, campaign.report.metrics)
    files: list[str] = []
    if campaign.report.plots and groups:
        from hil.campaign.plots import save_tradeoff_plots

        files = [p.name for p in save_tradeoff_plots(groups, outdir)]
    errors = [{"key": r["key"], "label": r["label"], "scenario": r["scenario"],
               "seed": r["seed"], "error": r["error"]}
              for r in result.rows if r.get("status") != "ok"]
    extra = {"runs": len(campaign.runs), "ran": result.ran, "skipped": result.skipped,
             "failed": result.failed, "errors": errors, "workers": result.workers,
             "scheduler": result.scheduler, "wall_time_s": result.wall_time_s,
             "table": str(outdir / "runs"), "plots": files}
    summary = summary_json(groups, campaign.name, extra)
    (outdir / "summary.json").write_text(json.dumps(summary, indent=1, allow_nan=False) + "\n")
    (outdir / "summary.txt").write_text(format_summary(groups, campaign.report.metrics))
    return summary


def run_and_report(campaign: Campaign, out: str | Path, *, scheduler: str | None = None,
                   workers: int | None = None, rerun: bool = False, progress: bool = True,
                   stream: TextIO | None = None) -> dict[str, Any]:
    """run_campaign then write_report: the whole of ``truck-hil campaign``."""
    result = run_campaign(campaign, out, scheduler=scheduler, workers=workers, rerun=rerun,
                          progress=progress, stream=stream)
    return write_report(campaign, result, out)
