"""Percentiles: the one schema of hil's duration statistics, as pure functions.

The schema is ``{n, p50, p99, p999, max}`` (values in the unit of the key that holds the
object, e.g. ``latency_ms``; None when there are no samples): the audit object's
``latency_ms`` / ``period_ms``, the plant node's and the soak plant's timing. ``percentiles``
computes it from samples (numpy's linear rule), ``binned_percentiles`` from a histogram of
fixed bins (the same rule, each sample read as its bin's centre). The computation and the
quantiles have one home, shared with the daemon: ``controller.daemon.metrics``
(``percentile_stats``, ``PERCENTILES``). The daemon's metrics carry the unit in every key
(``{n, p50_ms, p99_ms, p999_ms, max_ms}``, a JSON contract): ``plain_keys`` reads it at that
edge.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from controller.daemon.metrics import PERCENTILES, STAT_KEYS
from controller.daemon.metrics import percentile_stats as percentiles


def percentiles_ms(values_s: Sequence[float] | np.ndarray) -> dict[str, float | int | None]:
    """{n, p50, p99, p999, max} in ms of durations given in s (None when empty)."""
    return percentiles(values_s, 1e3)


def unit_stats(values: Sequence[float] | np.ndarray, unit: str,
               scale: float = 1.0) -> dict[str, float | int | None]:
    """``percentiles`` of ``values`` times ``scale`` with ``unit`` in every key but ``n``
    ({n, p50_<unit>, p99_<unit>, p999_<unit>, max_<unit>}): the benches' schema, e.g.
    ``unit_stats(seconds, "ms", 1e3)`` is the daemon's."""
    return {k if k == "n" else f"{k}_{unit}": v for k, v in percentiles(values, scale).items()}


def binned_percentiles(counts: np.ndarray, step: float, n: int, vmax: float,
                       scale: float = 1.0) -> dict[str, float | int | None]:
    """``percentiles`` of ``n`` samples held as counts in bins of width ``step`` (bin i holds
    [i step, (i + 1) step)) with their exact maximum ``vmax``: numpy's linear rule, the
    q-quantile interpolates the samples of rank floor and ceil of q (n - 1), each read as
    its bin's centre, capped at the maximum."""
    out: dict[str, float | int | None] = {"n": n}
    cum = np.cumsum(counts)
    for key, q in PERCENTILES:
        if not n:
            out[key] = None
            continue
        h = q / 100.0 * (n - 1)
        ranks = np.array([math.floor(h), math.ceil(h)], dtype=float) + 1.0
        bins = np.searchsorted(cum, ranks, side="left")
        lo, hi = np.minimum((bins + 0.5) * step, vmax)
        out[key] = float(lo + (h - math.floor(h)) * (hi - lo)) * scale
    out["max"] = vmax * scale if n else None
    return out


def plain_keys(d: Mapping[str, Any], unit: str = "ms") -> dict[str, Any]:
    """This schema from one with the unit in every key but ``n`` (the daemon's
    {n, p50_ms, p99_ms, p999_ms, max_ms}): {n, p50, p99, p999, max}, the keys it has."""
    named = {k: k if k == "n" else f"{k}_{unit}" for k in STAT_KEYS}
    return {k: d[u] for k, u in named.items() if u in d}
