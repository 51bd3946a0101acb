"""Daemon statistics: plain counters and preallocated ring buffers written by the control loop
(no locks, no allocation per cycle), exported as Prometheus text by a custom collector that
runs only when the endpoint is scraped, and summarised on exit.
"""

from __future__ import annotations

import bisect
import math
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.ring import Ring

# Histogram buckets, s: fine around the 0.1-5 ms region of interest.
BUCKETS: tuple[float, ...] = (5e-5, 1e-4, 2e-4, 3e-4, 5e-4, 7.5e-4, 1e-3, 1.5e-3, 2e-3, 3e-3,
                              4e-3, 5e-3, 7.5e-3, 1e-2, 2e-2, 5e-2)


class Histogram:
    """Cumulative histogram with fixed buckets (Prometheus semantics)."""

    __slots__ = ("counts", "sum", "n")

    def __init__(self) -> None:
        self.counts = [0] * (len(BUCKETS) + 1)
        self.sum = 0.0
        self.n = 0

    def observe(self, x: float) -> None:
        """Count one sample ``x``, s (the unit of BUCKETS)."""
        self.counts[bisect.bisect_left(BUCKETS, x)] += 1
        self.sum += x
        self.n += 1


class Worst:
    """The ``k`` largest values of one duration (s), one per episode, with when they happened
    and the state's 64-bit sequence number. ``t`` is the loop's own clock (CLOCK_MONOTONIC,
    the default ``ControlLoop`` clock): the cycle already holds it, so an offer costs no clock
    read; ``summary`` turns it into wall time (s since the epoch, to find the episode in a bus
    log). Values within ``episode_s`` of a kept one are one episode (a stall delays a run of
    states): only its largest is kept, so the list names ``k`` distinct episodes. One
    comparison per cycle once ``k`` episodes are kept; before that (the first seconds of a run)
    a scan of at most ``k`` tuples."""

    __slots__ = ("k", "episode_s", "items", "floor")

    def __init__(self, k: int = 10, episode_s: float = 1.0) -> None:
        self.k = k
        self.episode_s = episode_s
        self.items: list[tuple[float, float, int]] = []  # (value s, loop time s, seq64)
        self.floor = -math.inf

    def offer(self, value: float, seq64: int, t: float) -> None:
        """Keep ``value`` if it is the largest of its episode and among the ``k`` largest.

        Args:
            value: the duration, s.
            seq64: the state's unwrapped sequence number.
            t: when, loop time s (CLOCK_MONOTONIC).
        """
        if value <= self.floor:
            return
        for i, (v, w, _) in enumerate(self.items):
            if abs(t - w) <= self.episode_s:  # the same episode: keep its largest
                if value > v:
                    self.items[i] = (value, t, seq64)
                    self._trim()
                return
        self.items.append((value, t, seq64))
        self._trim()

    def _trim(self) -> None:
        self.items.sort(reverse=True)
        del self.items[self.k:]
        if len(self.items) == self.k:
            self.floor = self.items[-1][0]

    def summary(self, wall_offset: float | None = None) -> list[dict[str, float | int]]:
        """The kept episodes, largest first.

        Args:
            wall_offset: s from loop time to wall time; None: time.time() - time.monotonic()
                now.

        Returns:
            One {"ms": value ms, "wall": s since the epoch, "seq64"} dict per episode.
        """
        off = time.time() - time.monotonic() if wall_offset is None else wall_offset
        return [{"ms": round(v * 1e3, 3), "wall": round(w + off, 4), "seq64": q}
                for v, w, q in sorted(self.items, reverse=True)]


# The percentiles of every duration statistic, the daemon's and hil's (hil/stats.py): numpy's
# linear rule over the finite samples, under these keys.
PERCENTILES = (("p50", 50.0), ("p99", 99.0), ("p999", 99.9))
STAT_KEYS = ("n", *(k for k, _ in PERCENTILES), "max")


def percentile_stats(values: Sequence[float] | np.ndarray,
                     scale: float = 1.0) -> dict[str, float | int | None]:
    """Percentiles and maximum of the finite ``values``, each times ``scale``.

    The one percentile computation (``hil.stats.percentiles``; :func:`percentiles` puts the
    daemon's keys on it).

    Returns:
        {n, p50, p99, p999, max}; all but n None when no value is finite.
    """
    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    out: dict[str, float | int | None] = {"n": int(v.size)}
    for key, q in PERCENTILES:
        out[key] = float(np.percentile(v, q) * scale) if v.size else None
    out["max"] = float(v.max() * scale) if v.size else None
    return out


def percentiles(x: np.ndarray) -> dict[str, float]:
    """The daemon's schema of :func:`percentile_stats` (a JSON contract: the summary, the benches).

    Args:
        x: samples, s (NaN dropped).

    Returns:
        {n, p50_ms, p99_ms, p999_ms, max_ms}, ms; {"n": 0} when empty.
    """
    stats = percentile_stats(x, 1e3)
    return {k if k == "n" else f"{k}_ms": v for k, v in stats.items() if v is not None}


@dataclass
class Stats:
    """Everything the loop counts. Counters keyed by label value."""

    ring_size: int = 131072
    states: int = 0  # complete states received
    commands: Counter = field(default_factory=Counter)  # by command mode name
    fallbacks: Counter = field(default_factory=Counter)  # by reason
    input_faults: Counter = field(default_factory=Counter)  # by kind
    safety_rejections: Counter = field(default_factory=Counter)  # by reason
    unanswered: int = 0  # states not answered (repeated / bad content / stale)
    stale_skipped: int = 0  # states too old at pick-up or superseded: not solved
    stale_superseded: int = 0  # ... of them superseded: a newer state read in the same batch
    stale_answered: int = 0  # ... of them answered at once with a passive fallback
    stale_age_max: float = 0.0  # s, oldest of them
    late_unsent: int = 0  # answers not sent: older than the alias window at the send (stall)
    late_sends: int = 0  # ACTIVE answers past the deadline at the send: sent as the fallback
    answer_age_max: float = 0.0  # s, oldest answer sent, at its last age check before the send
    deadline_misses: int = 0  # a command put on the bus after its deadline
    unknown_frames: int = 0
    own_id_frames: int = 0
    foreign_status_frames: int = 0  # status PGNs from another source (wire.FOREIGN_STATUS)
    tx_blocked: int = 0  # frames the whitelist refused
    tx_errors: int = 0  # bus.send raised
    status_frames: int = 0
    failsafe_frames: int = 0
    late_answers: int = 0
    demands_saturated: int = 0  # demands moved onto the region (safety.saturate_demand)
    worker_restarts: int = 0
    mode: int = 0
    # road preview (DbcWire.preview_counts): profiles, invalid, partial, bad_frame, bad_header,
    # internal_error, stale
    preview: Counter = field(default_factory=Counter)
    # estimated state (controller/daemon/sensor_wire.py): (sensor, kind) -> states
    sensor_faults: Counter = field(default_factory=Counter)
    sensor_faults_of: Any = None  # the wire's sensor_stats() (assembly counts), if any
    latency: Histogram = field(default_factory=Histogram)
    solve: Histogram = field(default_factory=Histogram)
    roundtrip: Histogram = field(default_factory=Histogram)

    def __post_init__(self) -> None:
        self.r_latency = Ring(self.ring_size)  # state arrival -> command sent, s
        self.r_period = Ring(self.ring_size)  # between consecutive commands, s
        self.r_solve = Ring(self.ring_size)  # solver time inside the worker, s
        self.r_roundtrip = Ring(self.ring_size)  # request sent -> answer read, s
        self.r_solve_cpu = Ring(self.ring_size)  # thread CPU time of the solve, s
        # where the worst cycles were: what to look at in the bus log around a stall
        self.worst_pickup = Worst()  # state arrival (kernel timestamp) -> the loop took it
        self.worst_cycle = Worst()  # the loop took the state -> its command was sent
        self.worst_period = Worst()  # between consecutive commands

    def summary(self) -> dict:
        """The exit summary (``--summary-json``): counts, timing percentiles in ms, worst cycles."""
        return {
            "states": self.states,
            "commands": dict(self.commands),
            "fallbacks": dict(self.fallbacks),
            "input_faults": dict(self.input_faults),
            "safety_rejections": dict(self.safety_rejections),
            "unanswered_states": self.unanswered,
            "stale_skipped": self.stale_skipped,
            "stale_superseded": self.stale_superseded,
            "stale_answered": self.stale_answered,
            "stale_age_max_ms": self.stale_age_max * 1e3,
            "late_unsent": self.late_unsent,
            "late_sends": self.late_sends,
            "answer_age_max_ms": self.answer_age_max * 1e3,
            "deadline_misses": self.deadline_misses,
            "unknown_frames": self.unknown_frames,
            "own_id_frames": self.own_id_frames,
            "foreign_status_frames": self.foreign_status_frames,
            "tx_blocked": self.tx_blocked,
            "tx_errors": self.tx_errors,
            "status_frames": self.status_frames,
            "failsafe_frames": self.failsafe_frames,
            "late_answers_discarded": self.late_answers,
            "demands_saturated": self.demands_saturated,
            "worker_restarts": self.worker_restarts,
            "preview": dict(self.preview),
            "sensor_faults": {f"{c}/{k}": n for (c, k), n in sorted(self.sensor_faults.items())},
            "sensor_frames": self.sensor_faults_of() if self.sensor_faults_of else {},
            "latency": percentiles(self.r_latency.values()),
            "period": percentiles(self.r_period.values()),
            "solve": percentiles(self.r_solve.values()),
            "roundtrip": percentiles(self.r_roundtrip.values()),
            "solve_cpu": percentiles(self.r_solve_cpu.values()),
            "worst": {"pickup": self.worst_pickup.summary(),
                      "cycle": self.worst_cycle.summary(),
                      "period": self.worst_period.summary()},
        }


def format_summary(s: dict) -> str:
    """Human-readable exit summary of ``s``, a :meth:`Stats.summary` dict."""
    def line(name: str, d: dict) -> str:
        """The timing line ``name`` of ``d``, a :func:`percentiles` dict (ms)."""
        if not d.get("n"):
            return f"  {name:<10} (no samples)"
        return (f"  {name:<10} p50 {d['p50_ms']:7.3f}  p99 {d['p99_ms']:7.3f}  "
                f"p99.9 {d['p999_ms']:7.3f}  max {d['max_ms']:7.3f} ms  (n={d['n']})")

    out = [f"controller daemon summary: {s['states']} states, "
           f"{sum(s['commands'].values())} commands, {s['deadline_misses']} deadline misses",
           "  commands by mode: " + (", ".join(f"{k}={v}" for k, v in
                                               sorted(s["commands"].items())) or "none"),
           "  fallbacks: " + (", ".join(f"{k}={v}" for k, v in sorted(s["fallbacks"].items()))
                              or "none"),
           "  input faults: " + (", ".join(f"{k}={v}" for k, v in
                                           sorted(s["input_faults"].items())) or "none"),
           *(["  sensor faults: " + ", ".join(f"{k}={v}" for k, v in
                                             s["sensor_faults"].items())]
             if s.get("sensor_faults") else []),
           "  safety rejections: " + (", ".join(f"{k}={v}" for k, v in
                                                sorted(s["safety_rejections"].items()))
                                      or "none"),
           f"  unanswered states {s['unanswered_states']} (stale skipped {s['stale_skipped']}, "
           f"{s['stale_superseded']} of them superseded, {s['stale_answered']} of them "
           "answered with a passive fallback"
           f", oldest {s['stale_age_max_ms']:.1f} ms), unknown frames "
           f"{s['unknown_frames']}, own-id frames {s['own_id_frames']}, foreign status frames "
           f"{s.get('foreign_status_frames', 0)}, tx blocked "
           f"{s['tx_blocked']}, late answers discarded {s['late_answers_discarded']}, "
           f"worker restarts {s['worker_restarts']}",
           *preview_line(s.get("preview") or {}),
           line("latency", s["latency"]), line("period", s["period"]),
           line("solve", s["solve"]), line("roundtrip", s["roundtrip"])]
    worst = s.get("worst") or {}
    if worst.get("pickup") and worst.get("period"):
        p, g = worst["pickup"][0], worst["period"][0]
        out.append(f"  worst: pick-up {p['ms']:.1f} ms (state {p['seq64']}), command gap "
                   f"{g['ms']:.1f} ms (state {g['seq64']}); --summary-json: worst")
    return "\n".join(out)


PREVIEW_IGNORED = ("bad_frame", "partial", "bad_header", "internal_error")  # wire.py kinds


def preview_line(p: dict) -> list[str]:
    """The summary's road preview line ([] when no preview frame ever arrived).

    Args:
        p: the summary's ``preview`` counts (DbcWire.preview_counts).
    """
    if not any(p.values()):
        return []
    ignored = ", ".join(f"{k}={p.get(k, 0)}" for k in PREVIEW_IGNORED)
    return [f"  road preview: {p.get('profiles', 0)} profiles ({p.get('invalid', 0)} invalid), "
            f"{p.get('stale', 0)} dropped stale, ignored: {ignored}"]


class StatsCollector:
    """prometheus_client custom collector over :class:`Stats` (runs in the HTTP thread)."""

    def __init__(self, stats: Stats) -> None:
        self.stats = stats

    def collect(self):
        """Yield the metric families of the stats now (prometheus_client calls it per scrape)."""
        from prometheus_client.core import (
            CounterMetricFamily,
            GaugeMetricFamily,
            HistogramMetricFamily,
        )

        s = self.stats
        c = CounterMetricFamily("truckhil_states", "Complete truck states received")
        c.add_metric([], s.states)
        yield c
        for name, doc, label, counter in (
                ("truckhil_commands", "Damper commands sent", "mode", s.commands),
                ("truckhil_fallbacks", "Fallback commands sent", "reason", s.fallbacks),
                ("truckhil_input_faults", "Input faults seen", "kind", s.input_faults),
                ("truckhil_safety_rejections", "Commands replaced by the safety layer",
                 "reason", s.safety_rejections)):
            fam = CounterMetricFamily(name, doc, labels=[label])
            for k, v in sorted(counter.items()):
                fam.add_metric([str(k)], v)
            yield fam
        for name, doc, value in (
                ("truckhil_deadline_misses", "Commands sent after their deadline",
                 s.deadline_misses),
                ("truckhil_unanswered_states", "States not answered", s.unanswered),
                ("truckhil_stale_states", "States too old at pick-up or superseded, not "
                 "solved", s.stale_skipped),
                ("truckhil_stale_answered", "Stale states answered at once with a passive "
                 "fallback", s.stale_answered),
                ("truckhil_unknown_frames", "Frames with unknown ids", s.unknown_frames),
                ("truckhil_own_id_frames", "Our command id from another sender",
                 s.own_id_frames),
                ("truckhil_foreign_status_frames", "DamperStatus / ControllerStatus frames "
                 "from a foreign source address", s.foreign_status_frames),
                ("truckhil_tx_blocked", "Frames refused by the TX whitelist", s.tx_blocked),
                ("truckhil_late_answers", "Solver answers discarded as late", s.late_answers),
                ("truckhil_late_sends", "Solver answers found past the deadline at the send, "
                 "sent as the deadline fallback", s.late_sends),
                ("truckhil_demands_saturated", "Demands saturated onto the region",
                 s.demands_saturated),
                ("truckhil_worker_restarts", "Solver process restarts", s.worker_restarts)):
            fam = CounterMetricFamily(name, doc)
            fam.add_metric([], value)
            yield fam
        yield from self._preview(CounterMetricFamily)
        fam = CounterMetricFamily("truckhil_sensor_faults", "Estimated states with a faulty "
                                  "sensor (controller/estimation/monitor.py)",
                                  labels=["sensor", "kind"])
        for (c, k), v in sorted(s.sensor_faults.items()):
            fam.add_metric([c, k], v)
        yield fam
        g = GaugeMetricFamily("truckhil_mode", "Daemon mode (0 INIT, 1 ACTIVE, 2 DEGRADED, "
                              "3 FAILSAFE, 4 FAULT)")
        g.add_metric([], s.mode)
        yield g
        for name, doc, h in (
                ("truckhil_latency_seconds", "State arrival to command on the bus", s.latency),
                ("truckhil_solve_seconds", "Controller time in the solver process", s.solve),
                ("truckhil_roundtrip_seconds", "Solver request to answer (IPC + solve)",
                 s.roundtrip)):
            counts = list(h.counts)
            cum, buckets = 0, []
            for bound, n in zip(BUCKETS, counts, strict=False):
                cum += n
                buckets.append((repr(bound), cum))
            buckets.append(("+Inf", cum + counts[-1]))
            fam = HistogramMetricFamily(name, doc)
            fam.add_metric([], buckets=buckets, sum_value=h.sum)
            yield fam


    def _preview(self, family):
        """The road preview counters (DbcWire.preview_counts)."""
        p = self.stats.preview
        for name, doc, key in (
                ("truckhil_preview_profiles", "Complete road preview profiles received",
                 "profiles"),
                ("truckhil_preview_invalid", "Road preview profiles received marked invalid",
                 "invalid"),
                ("truckhil_preview_stale", "Road preview profiles dropped for age", "stale")):
            fam = family(name, doc)
            fam.add_metric([], p.get(key, 0))
            yield fam
        fam = family("truckhil_preview_ignored", "Road preview frames or profiles ignored",
                     labels=["kind"])
        for k in PREVIEW_IGNORED:
            fam.add_metric([k], p.get(k, 0))
        yield fam


def start_http(stats: Stats, host: str, port: int):
    """Serve /metrics on ``host``:``port`` (loopback) from a daemon thread.

    Returns:
        What prometheus_client's start_http_server returns: (server, thread).
    """
    from prometheus_client import CollectorRegistry, start_http_server

    registry = CollectorRegistry(auto_describe=False)
    registry.register(StatsCollector(stats))
    return start_http_server(port, addr=host, registry=registry)
