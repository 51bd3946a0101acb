"""SCHED_FIFO for the rig's own processes (plant node, fault proxy, bench source), where allowed.

The daemon has its own real-time set-up (controller/daemon/loop.py, worker.py: reset-on-fork,
affinity); the HIL tools only need "this process at FIFO priority N, or a warning"."""

from __future__ import annotations

import os
import sys


def try_sched_fifo(priority: int, who: str | None = None) -> bool:
    """Put the calling process (its threads started later inherit it) under SCHED_FIFO at
    ``priority`` (1-99); True if granted. Not permitted (no root / CAP_SYS_NICE, or no
    SCHED_FIFO on this OS): False, with a warning on stderr naming ``who`` unless it is None."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError) as exc:
        if who is not None:
            print(f"{who}: SCHED_FIFO {priority} not permitted ({exc}); running at normal "
                  "priority", file=sys.stderr)
        return False
