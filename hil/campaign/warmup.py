"""The engine's Dask worker plugin: every worker warms up before it takes a task.

``WarmUp(runs).setup(worker)`` calls ``hil.campaign.runner.warm_up``: the imports the runs need
and one build of each controller of the campaign, so that these one-off costs (about 1 s of CPU
per worker process, most of it scipy) fall in the cluster's start, which run_campaign reports
as ``start_s``, and not in the first runs. Registered by run_campaign on every worker of the
cluster, also on workers that join later (``Client.register_plugin``).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from typing import Any

from distributed import WorkerPlugin

from hil.campaign.runner import warm_up
from hil.campaign.spec import RunSpec

NAME = "truck-hil-warm-up"


def first_of_each_controller(runs: Sequence[RunSpec]) -> list[RunSpec]:
    """One run per controller name (its first), in run order: what the warm-up builds."""
    firsts: dict[str, RunSpec] = {}
    for r in runs:
        firsts.setdefault(r.controller.name, r)
    return list(firsts.values())


class WarmUp(WorkerPlugin):
    """warm_up(runs) when a worker starts (or the plugin is registered); the seconds taken go
    to the worker's log."""

    name = NAME
    idempotent = False  # a new campaign brings its own controllers

    def __init__(self, runs: Sequence[RunSpec]) -> None:
        self.runs = first_of_each_controller(runs)

    def setup(self, worker: Any) -> None:
        seconds = warm_up(self.runs)
        logging.getLogger("distributed.worker").info("truck-hil warm-up: %.2f s", seconds)
