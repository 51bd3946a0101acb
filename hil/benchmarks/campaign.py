"""Campaign engine: the same campaign on 1 worker and on all cores vs a bare loop, one run.

    truck-hil bench campaign [--runs 20] [--duration 10] [--workers 1 2] [--repeat 1] [--cold]
        [--json]

The measurement is ``hil.campaign.bench`` (docs/campaign.md): the bare loop (the runs one after
another in this process), the engine on each worker count (a new LocalCluster on 127.0.0.1
each, start and close included), per-run wall time p50/p99/max, the speed-up of the most
workers against 1 (issue 21's goal: >= 1.7x on 2 cores) and the engine's overhead per run on
1 worker against the bare loop (goal: < 5 %), all measured in the same invocation.
"""

from __future__ import annotations

from hil.campaign.bench import add_arguments, format_report, run

__all__ = ["add_arguments", "format_report", "run"]
