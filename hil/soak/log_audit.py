"""The soak's bus-log audit in bounded memory, with each solver kill's recovery
(``SolverRecovery``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.soak.config import SoakConfig


@dataclass
class _KillWindow:
    """The commands between one solver kill and the next (SolverRecovery)."""

    n: int = 0  # commands so far
    fallbacks: int = 0  # FALLBACK_SOLVER_FAILURE so far
    active: float | None = None  # bus s of the first ACTIVE but the window's first command
    active_after_fallback: float | None = None  # of the first ACTIVE after a fallback


class SolverRecovery:
    """Per kill: how long MPC took to come back, from the log's command records one at a
    time (bus-time order), in fixed memory. ``finish()`` writes into each kill (in place):

    - ``resumed_after_s``: bus s from the kill to the first ACTIVE command after its first
      FALLBACK_SOLVER_FAILURE, before the next kill (None: MPC did not resume in that window;
      with no such fallback, the first ACTIVE but the window's first command);
    - ``solver_failure_fallbacks``: the FALLBACK_SOLVER_FAILURE commands in that window.

    An ACTIVE command right after the kill may be an answer solved before it: MPC is back
    at the first ACTIVE after the first solver-failure fallback (the daemon saw it die)."""

    def __init__(self, kills: list[dict[str, Any]]) -> None:
        self.kills = kills  # SolverKiller.kills (with a pid), in time order
        self._i = -1  # the window the last record fell in
        self._win = [_KillWindow() for _ in kills]

    def add(self, t: float, mode: str) -> None:
        if not mode:
            return
        while self._i + 1 < len(self.kills) and t >= self.kills[self._i + 1]["wall"]:
            self._i += 1
        if self._i < 0:
            return
        w = self._win[self._i]
        if mode == "FALLBACK_SOLVER_FAILURE":
            w.fallbacks += 1
        elif mode == "ACTIVE":
            if w.n and w.active is None:
                w.active = t
            if w.fallbacks and w.active_after_fallback is None:
                w.active_after_fallback = t
        w.n += 1

    def finish(self) -> None:
        for k, w in zip(self.kills, self._win, strict=True):
            t = w.active_after_fallback if w.fallbacks else w.active
            k["resumed_after_s"] = None if t is None else round(float(t - k["wall"]), 3)
            k["solver_failure_fallbacks"] = w.fallbacks


class ActiveAfter:
    """For each of the wall times ``after`` (e.g. the last frame of each sensor fault): the
    bus time of the first ACTIVE command after it (``first``, None until one came), from the
    log's command records one at a time, in fixed memory."""

    def __init__(self, after: list[float | None]) -> None:
        self.after = after
        self.first: list[float | None] = [None] * len(after)

    def add(self, t: float, mode: str) -> None:
        if mode != "ACTIVE":
            return
        for i, a in enumerate(self.after):
            if self.first[i] is None and a is not None and t > a:
                self.first[i] = float(t)


def solver_recovery(records: list, kills: list[dict[str, Any]]) -> None:
    """SolverRecovery over a list of records (bus-time order), in place on ``kills``."""
    rec = SolverRecovery(kills)
    for r in records:
        rec.add(r.t_bus, r.mode)
    rec.finish()


def audit_soak_log(cfg: SoakConfig, log_path: Path, rep: dict[str, Any],
                   active_after: ActiveAfter | None = None):
    """The soak's bus-log audit in bounded memory (hil.audit.StreamAudit): the audit, and
    latency and period of the answers after the warm-up; fills in the solver kills'
    recovery. The log of a 60-min soak has 4.4 M frames: holding a record per frame filled
    UML's 3 GB. ``active_after``: fed every command record (first ACTIVE after
    each of its times)."""
    from hil.audit import DurationHistogram, Periods, StreamAudit, stream_log

    latency, period = DurationHistogram(), Periods(exact=False)
    kills = [k for k in (rep.get("solver_kills") or {}).get("at", []) if k["pid"] is not None]
    recovery = SolverRecovery(kills)

    def on_record(r) -> None:
        recovery.add(r.t_bus, r.mode)
        if active_after is not None:
            active_after.add(r.t_bus, r.mode)
        first = audit.first_state_t
        if (r.state_n is not None and not r.duplicate and first is not None
                and r.t_bus >= first + cfg.warmup):
            if r.latency is not None:
                latency.add(r.latency)
            period.add(r.t_bus)

    audit = StreamAudit(on_record=on_record)
    aud = stream_log(log_path, audit)
    recovery.finish()
    return aud, latency.summary(), period.summary()
