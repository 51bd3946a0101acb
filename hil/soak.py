"""Soak: the closed loop (plant node + controller daemon) in real time for minutes to hours.

``run_soak(SoakConfig)`` runs, on one CAN channel (or two, with the fault injector between them):

- the controller daemon: ``truck-hil controller`` as its own OS process (socketcan), or the
  daemon's control loop in a thread of this process (``virtual``, the host-only quick soak);
- the plant node: :class:`SoakPlant` (hil.plant_node.PlantNode driven segment after segment
  with the state carried over, so the run has no length limit and bounded memory) as its own
  OS process (``python -m hil.soak plant ...``) or in this process (``virtual``);
- a recorder on the plant's channel: ``candump -L`` (kernel receive timestamps, C, cheap on
  UML's one CPU) when the log is a candump ``.log`` on socketcan, else a python-can Logger
  (any python-can format, chosen by the suffix);
- optionally the fault injector (hil/faults.py) between plant side and controller side;
- a memory sampler (VmRSS of the plant, the daemon and its solver process every few seconds);
- optionally (``kill_solver_every``) a killer that SIGKILLs the daemon's solver process at a
  fixed interval after the warm-up: the daemon must restart it (``worker_restarts``) while it
  answers every cycle with the passive fallback, and MPC must resume.

The road: ISO 8608 class-B random road at 70 km/h in segments of ``segment`` s (a few seeds,
cycled), each starting and ending flat (raised-cosine fade in and out), so the road height is
continuous across segments.

The report (JSON-ready dict) holds: cycles (states sent), commands, the bus-log audit
(hil.audit's object: states, commands, unmatched_commands, unanswered_states, non_passive,
fallbacks, e2e_errors, latency_ms, period_ms, ...), the plant's own audit of what the damper
received and applied, the daemon's exit summary (deadline misses, fallbacks by reason, input
faults), lost/invalid frames by cause, memory over time, the injector's counters and the
verdict. The soak fails (exit 1) when any command was non-passive (bus log or applied at the
damper), any cycle was left without a command (beyond the cycles the injector broke on purpose),
or a process's memory grew by more than ``memory_limit_mb`` after the warm-up; with the killer
also when the daemon restarted its solver fewer times than it was killed, when a kill found
no solver running, or when MPC did not answer again after a kill.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from array import array
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

# The python-can recorder of the rig (any interface, any log format): one class for the soak
# and the demo (hil/candump.py; stdlib-only at import).
from hil.candump import BusRecorder as PythonRecorder
from hil.candump import parse_summary as parse_recorder_summary

EXIT_OK, EXIT_VIOLATION, EXIT_INPUT, EXIT_BUS, EXIT_PROCESS = 0, 1, 2, 3, 4
FAULTS_RT_PRIORITY = 55  # --rt: the fault proxy is the wire: above the daemon (50), below the plant
SEGMENT_S = 30.0  # s of road per plant segment
FADE_OUT_S = 0.5  # s raised-cosine fade-out at the end of each segment
N_ROADS = 3  # distinct random-road segments, cycled
SLIP_AFTER_S = 0.005  # s: an instant later than one period re-bases the plant's clock
MIN_STATE_GAP_S = 0.0015  # s: the plant never sends two states closer than this
PLANT_ANSWER_WAIT_S = 0.003  # s: after a state the plant waits this long for its answer
MAX_SLIP_FRACTION = 0.02  # verdict: the plant's clock may slip by at most this share of the run
_DURATION_RE = re.compile(r"^\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*"
                          r"(?:(\d+(?:\.\d+)?)s?)?\s*$")


class SoakError(ValueError):
    """Bad soak input (names the option and the value)."""


def parse_duration(text: str | float | int) -> float:
    """Seconds from ``90s``, ``10m``, ``2h``, ``1h30m``, ``45`` (plain number = seconds)."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        m = _DURATION_RE.match(str(text))
        if not m or not any(m.groups()) or not str(text).strip():
            raise SoakError(f"duration {text!r}: expected e.g. 90s, 10m, 2h or 1h30m")
        h, mi, s = (float(g) if g else 0.0 for g in m.groups())
        value = 3600.0 * h + 60.0 * mi + s
    if not math.isfinite(value) or value <= 0:
        raise SoakError(f"duration {text!r}: must be a positive time")
    return value


# -- road segments ------------------------------------------------------------------------------
def soak_segments(params, dt: float, segment: float = SEGMENT_S, n_roads: int = N_ROADS,
                  seed: int = 0, speed_kmh: float = 70.0) -> list:
    """``n_roads`` random-road Excitations of ``segment`` s, flat at both ends.

    Each is build_scenario('random-road', t_start=0.2 s) multiplied by a raised-cosine window
    w(t) over its last FADE_OUT_S (road' = w road, rate' = w rate + w' road), so consecutive
    segments join at zero height. The segment length is a whole number of control periods."""
    from dbc import database as dbm
    from plant.scenarios import build_scenario

    per = int(round(dbm.CYCLE / dt))
    n_cycles = max(int(round(segment / dbm.CYCLE)), 2 * int(FADE_OUT_S / dbm.CYCLE) + 10)
    t_start = 0.2
    out = []
    for i in range(n_roads):
        exc = build_scenario("random-road", params, dt, speed_kmh=speed_kmh, seed=seed + i,
                             duration=n_cycles * dbm.CYCLE - t_start + 1e-9, t_start=t_start)
        n = n_cycles * per + 1  # the last sample is the next segment's first instant
        if exc.t.size < n:
            raise SoakError(f"segment {segment:g} s: scenario grid too short ({exc.t.size} < {n})")
        t = exc.t[:n]
        tau = np.clip((t[-1] - t) / FADE_OUT_S, 0.0, 1.0)
        w = 0.5 * (1.0 - np.cos(np.pi * tau))
        dw = np.where(tau < 1.0, -0.5 * np.pi / FADE_OUT_S * np.sin(np.pi * tau), 0.0)
        road = exc.road[:n] * w[:, None]
        rate = exc.road_rate[:n] * w[:, None] + exc.road[:n] * dw[:, None]
        out.append(type(exc)(name=f"soak-road-{seed + i}", dt=exc.dt, t=t.copy(), road=road,
                             road_rate=rate, speed=exc.speed[:n].copy(),
                             accel=exc.accel[:n].copy(), steer=exc.steer[:n].copy(),
                             t_start=0.0))
    return out


# -- the plant, segment after segment -----------------------------------------------------------
def _agg_class():
    """_Agg, built on first use (hil.audit loads the DBC, numpy and the plant parameters)."""
    from hil.audit import RecordTally, _is_answer

    class _Agg(RecordTally):
        """Bounded-memory running audit of what the damper ECU received and applied: the
        audit object's counts (RecordTally, latency and period in histograms) plus how the
        damper applied each matched answer."""

        def __init__(self, tolerance: float) -> None:
            super().__init__(tolerance, exact=False)
            self.frames = 0
            self.non_passive_applied = 0
            self.applied: Counter = Counter()  # how -> count (on_time / late)
            self.saturated = 0
            self.margin_min_applied = math.inf

        def add_all(self, recs) -> None:
            for r in recs:
                self.frames += 1
                self.add(r)
                if not _is_answer(r) or r.state_n is None or r.duplicate or not r.applied:
                    continue
                self.applied[r.applied] += 1
                if r.margin is not None:
                    self.margin_min_applied = min(self.margin_min_applied, r.margin)
                    self.non_passive_applied += r.margin < -self.tol
                self.saturated += bool(r.saturated)

        def summary(self, n_states: int, e2e_errors=None, unanswered=None) -> dict[str, Any]:
            out = super().summary(n_states, e2e_errors,
                                  max(n_states - self.matched, 0) if unanswered is None
                                  else unanswered)
            out.update({
                "command_frames": self.frames, "non_passive_applied": self.non_passive_applied,
                "applied": dict(self.applied), "saturated_at_application": self.saturated,
                "margin_min_applied_N": (None if self.margin_min_applied == math.inf
                                         else self.margin_min_applied)})
            return out

    return _Agg


def _make_soak_plant_class():
    from hil.plant_node import REALIAS_CHAIN, PlantNode

    class SoakPlant(PlantNode):
        """PlantNode run segment after segment (state, sequence and wall clock carried over).

        Each control instant is PlantNode.on_instant (the same damper ECU, sensors and
        timing as ``truck-hil plant``); between segments only the aggregates are kept
        (PlantNode.prune: records that can no longer change go into the running audit), so
        memory is bounded."""

        def cache_rows(self, segments: list) -> None:
            """Compute the plant's excitation rows of every (cycled) segment once, before real
            time: building them (a few MB of fresh arrays) at every segment start stalled the
            node for ~0.5 s inside UML, where page faults are dear. Rows are a pure function of
            the excitation; the segments list keeps the objects (and their ids) alive."""
            plant = self.plant
            orig = plant.excitation_rows
            cache = {id(e): orig(e) for e in segments}

            def rows(exc):
                r = cache.get(id(exc))
                return orig(exc) if r is None else r

            plant.excitation_rows = rows  # type: ignore[method-assign]

        def run_soak(self, segments: list, duration: float,
                     prune_every: int = 200) -> dict[str, Any]:
            """``prune_every`` instants the records that can no longer change go into the
            running audit (small pieces in the slack after an instant, not one long pause per
            segment)."""
            from hil.audit import force_tolerance, percentiles_ms

            cfg = self.cfg
            n_ctrl, delay = self.n_ctrl, self.delay_cycles
            realtime = cfg.clock == "realtime"
            agg = _agg_class()(force_tolerance(self.codec))
            how_total: Counter = Counter()
            n_total = int(round(duration / cfg.period))
            self._drain(None)
            self.start_clock()
            state = None
            n0 = 0
            seg_i = 0
            t_wall0 = time.time()
            c_wall0 = time.process_time()
            stopped = False
            # records of the last REALIAS_CHAIN states stay: an aliased tail can still be
            # re-attributed (PlantNode._realias) before they go into the running audit
            keep = max(cfg.max_age_cycles, delay + 2, REALIAS_CHAIN)
            # s of wall from a segment's last instant (its exit) to the next segment's first
            # (its hook, before it waits for its due time): the switch's own work
            switch = array("d")
            t_last = [0.0]
            while n0 < n_total and not self.stop.is_set():
                exc = segments[seg_i % len(segments)]
                seg_i += 1
                self.exc = exc
                t_grid = exc.t
                t_off = n0 * cfg.period

                k_join = t_grid.size - 1  # the next segment's first instant: sent there

                def hook(k: int, s: np.ndarray, n0=n0, t_off=t_off, t_grid=t_grid,
                         k_join=k_join) -> None:
                    nonlocal stopped
                    # (at k_join the state is the next segment's state0: acting here too
                    # sent that instant's state twice, a REPEATED E2E counter that degraded
                    # the daemon for 20 cycles at every join)
                    if k % n_ctrl or stopped or k == k_join:
                        return
                    n = n0 + k // n_ctrl
                    if n >= n_total or self.stop.is_set():
                        stopped = True
                        return
                    if k == 0 and n:
                        switch.append(time.monotonic() - t_last[0])
                    self.on_instant(n, k, t_off + float(t_grid[k]), s)
                    if n % prune_every == 0:
                        how_total.update(self._how)
                        agg.add_all(self.prune(self._n_next - 1 - keep))
                    t_last[0] = self._t_exit or 0.0

                raw = self.plant.simulate(exc, hook=hook, state0=state)
                state = raw.states[-1].copy()
                n0 += (exc.t.size - 1) // n_ctrl
                del raw
                if stopped:
                    break
            self._drain(time.monotonic() + (0.02 if realtime else 0.05))
            how_total.update(self._how)
            agg.add_all(self.prune(self._n_next + 1))
            return {
                "clock": cfg.clock, "states_sent": self._n_next, "segments": seg_i,
                "wall_start": t_wall0, "wall_s": time.time() - t_wall0,
                "cpu_s": time.process_time() - c_wall0,
                "actuation": dict(how_total), "overruns": self.overruns,
                "max_lateness_ms": 1e3 * self.max_lateness, "tx_errors": self.tx_errors,
                "other_frames": self.other_frames, "states_clipped": self.clipped_states,
                "states_skipped_late": self.states_skipped,
                "skip_after_s": cfg.skip_state_after,
                "clock_slips": self.clock_slips, "clock_slip_s": self.slip_s,
                "slip_after_s": cfg.slip_after, "min_state_gap_s": cfg.min_state_gap,
                "answer_wait_s": cfg.answer_wait,
                "realiased_commands": self.realiased,
                "realiased_applied": self.realiased_applied,
                "state_send_lateness_ms": percentiles_ms(self.send_lateness.values()),
                "busy_cpu_ms": percentiles_ms(self.busy_cpu.values()),
                "segment_switch_ms": percentiles_ms(np.frombuffer(switch, dtype=float)
                                                    if switch else []),
                "bus": getattr(self.bus, "channel_info", type(self.bus).__name__),
                "audit": agg.summary(self._n_next - self.states_skipped),
            }

    return SoakPlant


def run_plant(interface: str, channel: str, duration: float, params_path: str | None = None,
              segment: float = SEGMENT_S, seed: int = 0, timeout_cycles: int = 2,
              stop: threading.Event | None = None, rt_priority: int = 0,
              ready=None, skip_after: float | None = None,
              slip_after: float | None = SLIP_AFTER_S,
              min_gap: float | None = MIN_STATE_GAP_S,
              answer_wait: float | None = None) -> dict[str, Any]:
    """The plant node of a soak on ``interface:channel`` for ``duration`` s (real time)."""
    from dbc.bus import open_node_bus
    from hil.faults import raise_receive_buffer
    from hil.offline import PLANT_DT
    from hil.plant_node import PLANT_RECEIVE_IDS, NodeConfig
    from hil.sched import try_sched_fifo
    from plant.params import load_params

    params = load_params(params_path)
    segs = soak_segments(params, PLANT_DT, segment, seed=seed)
    if rt_priority:
        try_sched_fifo(rt_priority, "soak plant")
    bus = open_node_bus(interface, channel, PLANT_RECEIVE_IDS)
    raise_receive_buffer(bus)
    try:
        cls = _make_soak_plant_class()
        node = cls(params, segs[0], bus, NodeConfig(clock="realtime",
                                                    command_timeout_cycles=timeout_cycles,
                                                    skip_state_after=skip_after,
                                                    slip_after=slip_after,
                                                    min_state_gap=min_gap,
                                                    answer_wait=answer_wait),
                   stop=stop)
        # warm the numerical path once before real time (numpy lazy imports, caches)
        node.plant.simulate(segs[0].__class__(name="warm", dt=segs[0].dt, t=segs[0].t[:41],
                                              road=segs[0].road[:41],
                                              road_rate=segs[0].road_rate[:41],
                                              speed=segs[0].speed[:41],
                                              accel=segs[0].accel[:41],
                                              steer=segs[0].steer[:41], t_start=0.0))
        node.plant.set_command(None)
        node.cache_rows(segs)
        gc.collect()
        gc.freeze()  # what exists now is never scanned again by the cyclic GC
        if ready is not None:
            ready()
        out = node.run_soak(segs, duration)
    finally:
        bus.shutdown()
    out["pid"] = os.getpid()
    return out


# -- processes, recorder, memory ----------------------------------------------------------------
def rss_kb(pid: int) -> int | None:
    """VmRSS of a process in kB (None if gone)."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        return None
    return None


def cpu_s(pid: int) -> float | None:
    """utime + stime of a process in s (None if gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields_ = f.read().rsplit(")", 1)[1].split()
        return (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def children(pid: int) -> list[int]:
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def is_spawned_worker(pid: int) -> bool:
    """Whether the process was started by multiprocessing's spawn (the daemon's solver with
    ``controller.worker_start: spawn``); False for a zombie (no command line) or a gone one."""
    cmd = _cmdline(pid)
    return b"spawn_main" in cmd and b"--multiprocessing-fork" in cmd


def is_forkserver(pid: int) -> bool:
    """Whether the process runs a multiprocessing forkserver's command line
    (``controller.worker_start: forkserver``, the default). A daemon's child that does is its
    forkserver; the forkserver's children (forked, no exec: the same command line) are the
    daemon's solver processes."""
    return b"multiprocessing.forkserver" in _cmdline(pid)


def solver_pids(daemon_pid: int) -> list[int]:
    """The daemon's solver processes: its spawned children, or the children of its
    forkserver (controller.daemon.worker.SolverWorker), oldest first."""
    out = []
    for c in children(daemon_pid):
        if is_spawned_worker(c):
            out.append(c)
        elif is_forkserver(c):
            out.extend(g for g in children(c) if _cmdline(g))
    return out


def solver_pid(daemon_pid: int) -> int | None:
    """The daemon's running solver process, None if none is running (the newest, if a killed
    one is not reaped yet: a zombie has no command line and is not listed)."""
    pids = solver_pids(daemon_pid)
    return pids[-1] if pids else None


class SolverKiller:
    """SIGKILLs the daemon's solver process every ``every`` s from ``start`` on (the soak's
    solver-restart check): ``poll`` is called from the soak's wait loop."""

    def __init__(self, daemon_pid: int, every: float, start: float) -> None:
        self.daemon_pid, self.every = daemon_pid, every
        self.t0 = time.monotonic()
        self.next = self.t0 + start + every
        # t_s (since the plant's start), wall (time.time(), the bus log's clock), pid (None:
        # no solver was running)
        self.kills: list[dict[str, Any]] = []

    def poll(self) -> None:
        now = time.monotonic()
        if now < self.next:
            return
        self.next += self.every
        pid = solver_pid(self.daemon_pid)
        if pid is not None:
            try:
                os.kill(pid, signal.SIGKILL)
            except OSError:
                pid = None
        self.kills.append({"t_s": round(now - self.t0, 3), "wall": time.time(), "pid": pid})

    def report(self) -> dict[str, Any]:
        done = [k for k in self.kills if k["pid"] is not None]
        return {"every_s": self.every, "kills": len(done),
                "no_solver_running": len(self.kills) - len(done), "at": self.kills}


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


def solver_recovery(records: list, kills: list[dict[str, Any]]) -> None:
    """SolverRecovery over a list of records (bus-time order), in place on ``kills``."""
    rec = SolverRecovery(kills)
    for r in records:
        rec.add(r.t_bus, r.mode)
    rec.finish()


def _audit_soak_log(cfg: SoakConfig, log_path: Path, rep: dict[str, Any]):
    """The soak's bus-log audit in bounded memory (hil.audit.StreamAudit): the audit, and
    latency and period of the answers after the warm-up; fills in the solver kills'
    recovery. The log of a 60-min soak has 4.4 M frames: holding a record per frame filled
    UML's 3 GB (session 7)."""
    from hil.audit import DurationHistogram, Periods, StreamAudit, stream_log

    latency, period = DurationHistogram(), Periods(exact=False)
    kills = [k for k in (rep.get("solver_kills") or {}).get("at", []) if k["pid"] is not None]
    recovery = SolverRecovery(kills)

    def on_record(r) -> None:
        recovery.add(r.t_bus, r.mode)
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


class MemorySampler:
    """Samples VmRSS of named processes (and their children) every ``interval`` s."""

    def __init__(self, pids: dict[str, int], interval: float) -> None:
        self.pids = dict(pids)
        self.interval = interval
        self.samples: list[dict[str, Any]] = []
        self.cpu: dict[str, float] = {}  # process -> CPU s (utime + stime) at the last sample
        self.cpu0: dict[str, float] = {}  # process -> CPU s at its first sample (window start)
        self.t_cpu0: dict[str, float] = {}  # process -> monotonic s of that first sample
        self._stop = threading.Event()
        self._t0 = time.monotonic()
        self._labels: dict[int, str] = {}  # child pid -> its series name (stable across restarts)
        self.thread = threading.Thread(target=self._run, name="memory", daemon=True)

    def add(self, name: str, pid: int) -> None:
        self.pids[name] = pid

    def sample(self) -> None:
        row: dict[str, Any] = {"t_s": round(time.monotonic() - self._t0, 3)}
        for name, pid in list(self.pids.items()):
            row[name] = rss_kb(pid)
            self._cpu(name, cpu_s(pid))
            kids: list[tuple[int, str | None]] = [(c, None) for c in children(pid)]
            for c, role in kids:
                if role is None and is_forkserver(c):  # its children are the solvers
                    role = "forkserver"
                    kids.extend((g, "solver") for g in children(c))
                label = self._labels.get(c) or self._label(name, c, role)
                row[label] = rss_kb(c)
                self._cpu(label, cpu_s(c))
        self.samples.append(row)

    def _label(self, parent: str, pid: int, role: str | None = None) -> str:
        """Series name of a new child: ``parent.solver`` for the solver process, then
        ``parent.solver.2``, ``.3`` ... for the ones a restart started; ``parent.forkserver``
        for the forkserver they are forked from; ``parent.childN`` for any other child (e.g.
        multiprocessing's resource tracker). Each is its own series with its own warm-up
        (memory_report), so a fresh solver is not read as growth."""
        taken = [v for v in self._labels.values() if v.startswith(parent + ".")]
        if role == "forkserver":
            label = f"{parent}.forkserver"
        elif role == "solver" or is_spawned_worker(pid):
            k = sum(v.startswith(f"{parent}.solver") for v in taken)
            label = f"{parent}.solver" + (f".{k + 1}" if k else "")
        else:
            label = f"{parent}.child{sum('.child' in v for v in taken)}"
        self._labels[pid] = label
        return label

    def _cpu(self, name: str, cpu: float | None) -> None:
        if cpu is None:
            return
        self.cpu[name] = cpu
        if name not in self.cpu0:
            self.cpu0[name], self.t_cpu0[name] = cpu, time.monotonic()

    def cpu_window(self) -> dict[str, dict[str, float]]:
        """Per process: CPU s used between its first and its last sample, the wall s of that
        window and the fraction of one CPU (what the rig leaves of UML's single CPU)."""
        now = time.monotonic()
        out = {}
        for name, c in self.cpu.items():
            wall = max(now - self.t_cpu0[name], 1e-9)
            used = c - self.cpu0[name]
            out[name] = {"cpu_s": round(used, 3), "wall_s": round(wall, 3),
                         "cpu_fraction": round(used / wall, 4)}
        return out

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            self.sample()

    def start(self) -> MemorySampler:
        self._t0 = time.monotonic()
        self.sample()
        self.thread.start()
        return self

    def stop(self) -> list[dict[str, Any]]:
        self._stop.set()
        if self.thread.ident is not None:
            self.thread.join(2.0)
            self.sample()
        return self.samples


def memory_report(samples: list[dict[str, Any]], warmup: float, limit_mb: float,
                  ready: dict[str, float] | None = None) -> dict[str, Any]:
    """Per process: RSS at the end of its warm-up (``warmup`` s from its first sample: a
    solver process started by a restart mid-run has its own; ``ready``: series -> t_s from
    which it counts instead, e.g. when a restarted solver answered again), max after it,
    growth (MB); over = growth > limit."""
    names = sorted({k for s in samples for k in s if k != "t_s"})
    out: dict[str, Any] = {"limit_mb": limit_mb, "warmup_s": warmup, "processes": {},
                           "samples": samples}
    over = []
    for name in names:
        pts = [(s["t_s"], s[name]) for s in samples if s.get(name) is not None]
        if not pts:
            continue
        t_warm = max(pts[0][0] + warmup, (ready or {}).get(name, -math.inf))
        after = [v for t, v in pts if t >= t_warm] or [pts[-1][1]]
        base = after[0]
        growth = (max(after) - base) / 1024.0
        out["processes"][name] = {"from_s": pts[0][0], "baseline_s": round(t_warm, 3),
                                  "rss_start_mb": pts[0][1] / 1024.0,
                                  "rss_after_warmup_mb": base / 1024.0,
                                  "rss_max_mb": max(v for _, v in pts) / 1024.0,
                                  "rss_end_mb": pts[-1][1] / 1024.0, "growth_mb": growth}
        if growth > limit_mb:
            over.append(f"{name} grew {growth:.1f} MB after the warm-up (limit {limit_mb:g} MB)")
    out["over_limit"] = over
    return out


# The daemon's config in a socketcan soak (unless --config is given): kernel acceptance filters
# (not woken for DamperStatus), and states are answered up to 45 ms (9 cycles) after arrival
# (older than the 4 ms deadline: at once, with the passive deadline-miss fallback) instead of
# being skipped from 4 ms on: on a machine that stalls the rig for a few cycles (User-Mode
# Linux on a shared host) every state is still answered, and 9 cycles stay below both the
# plant's 10-cycle match window and the 15-cycle limit where the 4-bit sequence aliases.
DAEMON_SOCKETCAN_YAML = "bus:\n  filter_pgns: true\ntiming:\n  max_state_age: 0.045\n"
# glibc malloc: no heap trimming and no mmap for mid-sized arrays, so a process does not hand
# pages back and fault them in again every cycle (a page fault is dear inside UML).
MALLOC_ENV = {"MALLOC_TRIM_THRESHOLD_": str(512 << 20), "MALLOC_MMAP_THRESHOLD_": str(64 << 20),
              "MALLOC_TOP_PAD_": str(16 << 20)}


def rig_env() -> dict[str, str]:
    """Environment of the rig's processes: ours plus :data:`MALLOC_ENV` (caller's wins)."""
    env = dict(MALLOC_ENV)
    env.update(os.environ)
    return env


def start_lean_recorder(channel: str, log_path: Path, err_files: dict, workdir: Path,
                        timeout: float = 60.0) -> subprocess.Popen:
    """``python -m hil.candump CHANNEL LOG`` (hil/candump.py), returned once it records."""
    if log_path.exists():
        log_path.unlink()
    err = open(workdir / "recorder.err", "wb")
    err_files["recorder"] = err
    p = subprocess.Popen([sys.executable, "-m", "hil.candump", channel, str(log_path)],
                         stdout=subprocess.DEVNULL, stderr=err, env=rig_env())
    t_end = time.monotonic() + timeout
    while not log_path.exists():
        if p.poll() is not None or time.monotonic() > t_end:
            raise RuntimeError(f"the recorder did not start on {channel}: "
                               + (workdir / "recorder.err").read_text()[-2000:])
        time.sleep(0.05)
    return p


@dataclass
class SoakConfig:
    duration: float
    interface: str = "socketcan"
    channel: str = "vcan0"
    controller_channel: str | None = None  # with faults: the daemon's side (default vcan1)
    controller: str = "mpc"
    daemon_config: str | None = None
    params: str | None = None
    faults: str | None = None  # schedule YAML
    log: str | None = None
    warmup: float = 5.0
    memory_limit_mb: float = 50.0
    memory_interval: float | None = None
    segment: float = SEGMENT_S
    seed: int = 0
    rt: bool = False
    plant_rt_priority: int = 60  # with rt: the plant above the daemon loop (50) and solver (49)
    plant_answer_wait: float | None = PLANT_ANSWER_WAIT_S  # s: the plant yields this long for
    # each state's answer before integrating on (None: it does not wait)
    command_timeout_cycles: int = 2
    slip_after: float | None = SLIP_AFTER_S  # s (None: never re-base; catch up in a burst)
    max_slip_fraction: float = MAX_SLIP_FRACTION
    kill_solver_every: float | None = None  # s: SIGKILL the daemon's solver process this often
    # (after the warm-up; the daemon must restart it and answer every cycle meanwhile)
    extra: dict[str, Any] = field(default_factory=dict)


def _wait_for_frame(interface: str, channel: str, frame_id: int, timeout: float,
                    proc: subprocess.Popen | None = None) -> bool:
    from dbc.bus import open_bus

    bus = open_bus(interface, channel)
    try:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            if proc is not None and proc.poll() is not None:
                return False
            msg = bus.recv(0.2)
            if msg is not None and msg.arbitration_id == frame_id:
                return True
        return False
    finally:
        bus.shutdown()


def _terminate(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return int(proc.returncode)


def _cli() -> list[str]:
    exe = shutil.which("truck-hil", path=str(Path(sys.executable).parent)) or ""
    return [exe] if exe else [sys.executable, "-m", "hil"]


def run_soak(cfg: SoakConfig, progress=None) -> tuple[int, dict[str, Any]]:
    """Run the soak; returns (exit code, report)."""

    say = progress or (lambda text: None)
    if cfg.interface == "udp_multicast":
        raise SoakError("--interface udp_multicast is refused (it leaves the host)")
    workdir = Path(tempfile.mkdtemp(prefix="truck-hil-soak-"))
    log_path = Path(cfg.log) if cfg.log else workdir / "soak.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    schedule = None
    if cfg.faults:
        from hil.faults import load_schedule

        schedule = load_schedule(cfg.faults)
    ctrl_channel = cfg.channel
    if schedule is not None:
        ctrl_channel = cfg.controller_channel or ("vcan1" if cfg.interface == "socketcan"
                                                  else f"{cfg.channel}-controller")
    interval = cfg.memory_interval or max(1.0, min(10.0, cfg.duration / 30.0))
    t_start = time.time()
    env = {"machine": os.uname().machine, "kernel": os.uname().release,
           "nodename": os.uname().nodename, "cpus": os.cpu_count(),
           "runner": os.environ.get("TRUCK_HIL_VCAN_RUNNER", "") or "host",
           "python": sys.version.split()[0]}
    if cfg.interface == "virtual":
        code, rep = _run_inprocess(cfg, ctrl_channel, schedule, log_path, interval, say)
    else:
        code, rep = _run_processes(cfg, ctrl_channel, schedule, log_path, interval, say, workdir)
    if code not in (EXIT_OK, EXIT_VIOLATION):
        return code, rep
    say("auditing the bus log ...")
    aud, warm_latency, warm_period = _audit_soak_log(cfg, log_path, rep)
    s = aud.summary
    rep.update({
        "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t_start)),
        "duration_s": cfg.duration, "environment": env,
        "config": {k: v for k, v in asdict(cfg).items() if k != "extra"},
        "log": str(log_path), "log_bytes": log_path.stat().st_size if log_path.exists() else 0,
        "cycles": s["states"], "commands": s["commands"], "audit": s,
        "frames": aud.stats,
        "timing_after_warmup": {
            "warmup_s": cfg.warmup,
            "latency_ms": warm_latency, "period_ms": warm_period,
            "source": ("bus timestamps of the log (kernel receive timestamps)"
                       if cfg.interface == "socketcan" else
                       f"bus timestamps of the log ({cfg.interface}: python-can's receive "
                       "time)") + "; percentiles to 10 us bins (the audit streams the log)"},
    })
    d = rep.get("daemon") or {}
    rep["unanswered_by_cause"] = unanswered_causes(s, d)
    rep["unanswered_stalls"] = unanswered_stalls(s, d, aud.first_state_t)
    rep["alias_check"] = alias_check(d)
    rep["deadline_misses"] = d.get("deadline_misses")
    rep["fallbacks"] = s["fallbacks"]
    rep["lost_invalid_frames"] = {"e2e_errors_on_plant_side": s["e2e_errors"],
                                  "daemon_input_faults": d.get("input_faults"),
                                  "daemon_unknown_frames": d.get("unknown_frames"),
                                  "daemon_own_id_frames": d.get("own_id_frames"),
                                  "plant_e2e_errors": (rep.get("plant") or {}).get(
                                      "audit", {}).get("e2e_errors")}
    rep["cpu_budget"] = cpu_budget(rep.get("cpu_window") or {}, rep.get("plant") or {})
    rep["memory"] = memory_report(rep.pop("memory_samples", []), cfg.warmup,
                                  cfg.memory_limit_mb, solver_ready(rep))
    rep["verdict"] = verdict(rep)
    return (EXIT_OK if rep["verdict"]["ok"] else EXIT_VIOLATION), rep


def solver_ready(rep: dict[str, Any]) -> dict[str, float]:
    """Memory series of the solver processes the soak's kills started (``daemon.solver.2``
    for the first kill's restart, ...) -> t_s when MPC answered again (the kill's t_s +
    ``resumed_after_s``): a fresh solver builds its controller for seconds (in UML 1.6-1.9 s
    forked from the forkserver, 3.9-21.9 s spawned), which is start-up, not growth. Only when
    every restart was a kill's."""
    kills = [k for k in (rep.get("solver_kills") or {}).get("at", []) if k["pid"] is not None]
    if not kills or int((rep.get("daemon") or {}).get("worker_restarts") or 0) != len(kills):
        return {}
    return {f"daemon.solver.{i + 2}": k["t_s"] + k["resumed_after_s"]
            for i, k in enumerate(kills) if k.get("resumed_after_s") is not None}


def cpu_budget(window: dict[str, dict[str, float]], plant: dict[str, Any],
               period: float = 0.005) -> dict[str, Any]:
    """CPU each rig process used per control cycle (ms) over the run, and the sum as a fraction
    of one CPU (inside User-Mode Linux the whole rig shares its single CPU)."""
    per = {name: {"ms_per_cycle": round(w["cpu_fraction"] * period * 1e3, 4),
                  "cpu_fraction": w["cpu_fraction"], "cpu_s": w["cpu_s"]}
           for name, w in sorted(window.items())}
    total = sum(w["cpu_fraction"] for w in window.values())
    return {"processes": per, "total_fraction": round(total, 4),
            "total_ms_per_cycle": round(total * period * 1e3, 4),
            "plant_cpu_s_own": plant.get("cpu_s"),
            "note": "utime+stime from /proc/PID/stat between the first and the last memory "
                    "sample (plant real-time start to end), one CPU = 1.0"}


def unanswered_causes(audit: dict[str, Any], daemon: dict[str, Any]) -> dict[str, Any]:
    """The log audit's cycles without a command, split by what the daemon says of them (its
    exit summary): skipped as stale and left unanswered (``daemon_skipped_stale``: picked up
    older than timing.max_state_age, or a newer state already read, and too old to answer
    within the alias window; ``daemon_skipped_answered`` counts the skipped states that did
    get a passive fallback, and ``daemon_skipped_superseded`` / ``_too_old`` split all skipped
    states), not answered for bad input, and the rest (the daemon never saw the state, or
    its answer was lost, unmatched or ambiguous on the bus). Each of them is a cycle without
    a command; this says why, it forgives none."""
    total = int(audit["unanswered_states"])
    if not daemon or daemon.get("unanswered_states") is None:
        return {"total": total}
    skipped = int(daemon.get("stale_skipped") or 0)
    superseded = int(daemon.get("stale_superseded") or 0)
    answered = int(daemon.get("stale_answered") or 0)
    unans = int(daemon["unanswered_states"])
    return {"total": total, "daemon_skipped_stale": skipped - answered,
            "daemon_skipped_answered": answered,
            "daemon_skipped_superseded": superseded,
            "daemon_skipped_too_old": skipped - superseded,
            "daemon_stale_age_max_ms": daemon.get("stale_age_max_ms"),
            "daemon_not_answered_other": unans - (skipped - answered),
            "not_accounted_by_daemon": total - unans,
            "daemon_states": daemon.get("states")}


def unanswered_stalls(audit: dict[str, Any], daemon: dict[str, Any],
                      first_wall: float | None, window: float = 0.5) -> list[dict[str, Any]]:
    """Each listed run of unanswered states (the log audit's ``unanswered_at``) with what
    stopped: ``machine`` when the plant's own state stream was silent for at least half of
    the command silence around it (the whole guest or host stopped), else ``controller``
    (the daemon was silent while the plant ran). Beside it the daemon's own worst pick-up
    delay and command gap (its summary's ``worst``, wall clock) within ``window`` s of the
    run: a long pick-up delay says the daemon's loop did not get to the state (not
    scheduled, or blocked before reading); none says it was not among the daemon's 10
    worst. The bus times are wall clock (kernel receive stamps), as the daemon's."""
    worst = (daemon or {}).get("worst") or {}

    def near(kind: str, t: float) -> float | None:
        ms = [e["ms"] for e in worst.get(kind, []) if abs(e["wall"] - t) <= window]
        return max(ms) if ms else None

    out = []
    for u in audit.get("unanswered_at") or []:
        t = (first_wall or 0.0) + u["t_s"]
        machine = u["max_state_gap_ms"] >= 0.5 * u["max_command_gap_ms"]
        out.append({**u, "stopped": "machine" if machine else "controller",
                    "daemon_worst_pickup_ms": near("pickup", t),
                    "daemon_worst_period_ms": near("period", t)})
    return out


def alias_check(daemon: dict[str, Any], period: float = 0.005) -> dict[str, Any]:
    """The log audit attributes an answer to the newest state of its 4-bit sequence, relying
    on the daemon never sending one 14 periods or more after its state arrived. The daemon
    enforces that with an age check right before each send (no answer 13 periods old or more
    is sent): ``answer_age_max_ms`` in its summary, the oldest answer at that check, is the
    basis. ``daemon_latency_max_ms`` (arrival to the return of the send, its own clock) is
    reported beside it: a stall inside or after the send call inflates it without the frame
    being late on the bus (the bus latency is the audit's). An answer that did alias would
    also show in the audit as ambiguous, out of order or duplicated (the verdict checks
    those). Daemons without the key: the latency maximum is the basis."""
    d = daemon or {}
    mx = (d.get("latency") or {}).get("max_ms")
    age = d.get("answer_age_max_ms")
    basis = "answer_age_max_ms" if age is not None else "daemon_latency_max_ms"
    value = age if age is not None else mx
    limit = 14 * period * 1e3
    return {"daemon_latency_max_ms": mx, "answer_age_max_ms": age, "basis": basis,
            "limit_ms": limit, "ok": None if value is None else bool(value < limit)}


def allowed_unanswered(inj: dict[str, Any] | None) -> int:
    """Cycles the injector broke on purpose: frames it dropped, delayed, reordered or flipped
    (each breaks at most one state or one answer)."""
    if not inj:
        return 0
    return int(sum(f["applied"] for f in inj.get("faults", [])
                   if f["kind"] in ("drop", "delay", "reorder", "bitflip")))


def verdict(rep: dict[str, Any]) -> dict[str, Any]:
    a = rep["audit"]
    plant = (rep.get("plant") or {}).get("audit") or {}
    allow = allowed_unanswered(rep.get("injector"))
    problems = []
    if a["non_passive"]:
        problems.append(f"{a['non_passive']} non-passive command(s) on the bus")
    if plant.get("non_passive_applied"):
        problems.append(f"{plant['non_passive_applied']} non-passive command(s) applied by the "
                        "damper ECU")
    if a["unanswered_states"] > allow:
        c = rep.get("unanswered_by_cause") or {}
        why = ""
        if "daemon_skipped_stale" in c:
            why = (f": {c['daemon_skipped_stale']} skipped by the daemon as stale "
                   f"and left unanswered ({c['daemon_skipped_superseded']} skipped as "
                   f"superseded, {c.get('daemon_skipped_answered', 0)} answered with a "
                   "passive fallback), "
                   f"{c['daemon_not_answered_other']} not answered for bad input, "
                   f"{c['not_accounted_by_daemon']} not accounted for by the daemon")
        problems.append(f"{a['unanswered_states']} cycle(s) without a command"
                        + (f" (more than the {allow} the injector broke)" if allow else "")
                        + why)
    if not rep.get("injector") and (a["unmatched_commands"] or a["duplicates"]):
        problems.append(f"{a['unmatched_commands']} unmatched and {a['duplicates']} duplicated "
                        "command(s)")
    skipped = (rep.get("plant") or {}).get("states_skipped_late", 0)
    if skipped:
        problems.append(f"{skipped} cycle(s) without a state: the plant node was more than "
                        f"{((rep.get('plant') or {}).get('skip_after_s') or 0) * 1e3:.1f} ms late "
                        "(the machine could not keep real time)")
    pl = rep.get("plant") or {}
    slip, dur = float(pl.get("clock_slip_s") or 0.0), float(rep.get("duration_s") or 0.0)
    max_slip = float((rep.get("config") or {}).get("max_slip_fraction", MAX_SLIP_FRACTION))
    if dur and slip > max_slip * dur:
        problems.append(f"the plant's clock slipped {slip:.2f} s in {pl.get('clock_slips')} "
                        f"stall(s), more than {100 * max_slip:g} % of the run (the machine "
                        "could not keep real time)")
    if a.get("ambiguous_commands"):
        problems.append(f"{a['ambiguous_commands']} answer(s) whose state the 4-bit sequence "
                        "cannot tell (an alias or a burst)")
    if a.get("out_of_order_commands"):
        problems.append(f"{a['out_of_order_commands']} answer(s) to an older state than the "
                        "answer before")
    al = rep.get("alias_check") or {}
    if al.get("ok") is False:
        value = al.get(al.get("basis") or "daemon_latency_max_ms")
        problems.append(f"the daemon sent an answer {value:.1f} ms after "
                        f"its state arrived (>= {al['limit_ms']:g} ms: it could carry a newer "
                        "state's 4-bit sequence)")
    if rep.get("recorder_dropped"):
        problems.append(f"the recorder lost {rep['recorder_dropped']} frame(s) (its receive "
                        "queue was full: it was not scheduled for seconds): the log and its "
                        "audit are incomplete")
    kills = rep.get("solver_kills")
    if kills:
        restarts = int((rep.get("daemon") or {}).get("worker_restarts") or 0)
        if restarts < kills["kills"]:
            problems.append(f"the daemon restarted its solver {restarts} time(s) after "
                            f"{kills['kills']} kill(s)")
        if kills["no_solver_running"]:
            problems.append(f"{kills['no_solver_running']} time(s) no solver process was "
                            f"running {kills['every_s']:g} s after the previous kill (its "
                            "restart had not finished)")
        stuck = [k for k in kills["at"] if k["pid"] is not None and "resumed_after_s" in k
                 and k["resumed_after_s"] is None]
        if stuck:
            problems.append(f"MPC did not resume after {len(stuck)} solver kill(s) (no ACTIVE "
                            f"command within {kills['every_s']:g} s)")
    problems += rep["memory"]["over_limit"]
    problems += rep.get("process_errors", [])
    return {"ok": not problems, "problems": problems, "unanswered_allowed": allow}


def _run_processes(cfg: SoakConfig, ctrl_channel: str, schedule, log_path: Path,
                   interval: float, say, workdir: Path) -> tuple[int, dict[str, Any]]:
    from dbc import database as dbm

    cli = _cli()
    rep: dict[str, Any] = {"process_errors": []}
    daemon_json = workdir / "daemon.json"
    plant_json = workdir / "plant.json"
    inj_json = workdir / "faults.json"
    procs: dict[str, subprocess.Popen] = {}
    err_files = {}

    def spawn(name: str, argv: list[str]) -> subprocess.Popen:
        err_files[name] = open(workdir / f"{name}.err", "wb")
        p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err_files[name],
                             env=rig_env())
        procs[name] = p
        return p

    try:
        dargv = cli + ["controller", "--interface", cfg.interface, "--channel", ctrl_channel,
                       "--controller", cfg.controller, "--metrics-port", "0",
                       "--log-level", "warning", "--summary-json", str(daemon_json)]
        if cfg.daemon_config:
            dargv += ["--config", cfg.daemon_config]
        elif cfg.interface == "socketcan":
            # kernel acceptance filters: the daemon is not woken for DamperStatus frames
            dcfg = workdir / "daemon.yaml"
            dcfg.write_text(DAEMON_SOCKETCAN_YAML)
            dargv += ["--config", str(dcfg)]
        if cfg.rt:
            dargv += ["--sched-fifo"]
        say(f"starting the daemon ({cfg.controller}) on {cfg.interface}:{ctrl_channel} ...")
        daemon = spawn("daemon", dargv)
        if schedule is not None:
            sched_file = workdir / "faults.yaml"
            import yaml

            sched_file.write_text(Path(cfg.faults).read_text() if cfg.faults else
                                  yaml.safe_dump({"faults": []}))
            spawn("faults", cli + ["faults", "--interface", cfg.interface, "--plant-side",
                                   cfg.channel, "--controller-side", ctrl_channel,
                                   "--schedule", str(sched_file), "--stats-json",
                                   str(inj_json)]
                  + (["--rt-priority", str(FAULTS_RT_PRIORITY)] if cfg.rt else []))
        if not _wait_for_frame(cfg.interface, cfg.channel, dbm.ID_CONTROLLER_STATUS, 180.0,
                               daemon):
            rep["process_errors"].append("the daemon did not come up (no ControllerStatus "
                                         f"frame on {cfg.channel}): "
                                         + (workdir / "daemon.err").read_text()[-2000:])
            return EXIT_PROCESS, rep
        say("daemon ready; starting the recorder and the plant node ...")
        recorder = None
        if log_path.suffix == ".log" and cfg.interface == "socketcan":
            procs["recorder"] = start_lean_recorder(cfg.channel, log_path, err_files, workdir)
            rep["recorder"] = "hil.candump (raw AF_CAN socket, candump -L format)"
        else:
            recorder = PythonRecorder(cfg.interface, cfg.channel, log_path)
            rep["recorder"] = "python-can Logger"
        time.sleep(0.2)
        pargv = [sys.executable, "-m", "hil.soak", "plant", "--interface", cfg.interface,
                 "--channel", cfg.channel, "--duration", str(cfg.duration), "--segment",
                 str(cfg.segment), "--seed", str(cfg.seed), "--out", str(plant_json),
                 "--command-timeout-cycles", str(cfg.command_timeout_cycles)]
        if cfg.slip_after is not None:
            pargv += ["--slip-after", str(cfg.slip_after)]
        if cfg.plant_answer_wait:
            pargv += ["--answer-wait", str(cfg.plant_answer_wait)]
        if cfg.params:
            pargv += ["--params", cfg.params]
        if cfg.rt:
            # The emulated truck keeps real time first: its work per instant is short (~1 ms
            # in UML) and ends in a sleep, so above the daemon it delays an answer by at most
            # that, while below it every long daemon cycle made the plant's clock slip.
            pargv += ["--rt-priority", str(cfg.plant_rt_priority)]
        ready_file = workdir / "plant.ready"
        pargv += ["--ready-file", str(ready_file)]
        plant = spawn("plant", pargv)
        while not ready_file.exists() and plant.poll() is None:
            time.sleep(0.1)  # memory and time are measured from the plant's real-time start
        watched = {"plant": plant.pid, "daemon": daemon.pid}
        if "recorder" in procs:
            watched["recorder"] = procs["recorder"].pid
        mem = MemorySampler(watched, interval).start()
        killer = (SolverKiller(daemon.pid, cfg.kill_solver_every, cfg.warmup)
                  if cfg.kill_solver_every else None)
        t_end = time.monotonic() + cfg.duration + 120.0
        # every kill leaves a whole interval before the end for the restart and MPC's return
        t_last = time.monotonic() + cfg.duration - (cfg.kill_solver_every or 0.0)
        while plant.poll() is None and time.monotonic() < t_end:
            if daemon.poll() is not None:
                rep["process_errors"].append(f"the daemon exited early with {daemon.returncode}")
                break
            if killer is not None and time.monotonic() < t_last:
                killer.poll()
            time.sleep(0.5 if killer is None else 0.1)
        if killer is not None:
            rep["solver_kills"] = killer.report()
        rep["memory_samples"] = mem.stop()
        rep["cpu_s"] = dict(mem.cpu)
        rep["cpu_window"] = mem.cpu_window()
        if plant.poll() is None:
            rep["process_errors"].append("the plant node did not finish in time")
            _terminate(plant)
        elif plant.returncode != 0:
            rep["process_errors"].append(f"the plant node exited with {plant.returncode}: "
                                         + (workdir / "plant.err").read_text()[-2000:])
        time.sleep(0.1)
        drc = _terminate(daemon)
        if drc != 0:
            rep["process_errors"].append(f"the daemon exited with {drc}: "
                                         + (workdir / "daemon.err").read_text()[-2000:])
        if "faults" in procs:
            _terminate(procs["faults"])
        time.sleep(0.2)
        if recorder is not None:
            recorder.stop()
        elif "recorder" in procs:
            _terminate(procs["recorder"])
            counts = parse_recorder_summary((workdir / "recorder.err").read_text(
                errors="replace"))
            if counts is None:
                rep["process_errors"].append("the recorder printed no summary: "
                                             + (workdir / "recorder.err").read_text()[-2000:])
            else:
                rep["recorder_frames"], rep["recorder_dropped"] = counts
        for name, path in (("plant", plant_json), ("daemon", daemon_json),
                           ("injector", inj_json)):
            if path.exists():
                rep[name] = json.loads(path.read_text())
        rep["workdir"] = str(workdir)
        return EXIT_OK, rep
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5.0)
        for f in err_files.values():
            f.close()


def _run_inprocess(cfg: SoakConfig, ctrl_channel: str, schedule, log_path: Path,
                   interval: float, say) -> tuple[int, dict[str, Any]]:
    """The host-only quick soak: everything in this process on the in-process virtual bus."""
    from dbc.bus import open_bus
    from hil.faults import FaultInjector
    from hil.rig import DaemonThread

    rep: dict[str, Any] = {"process_errors": []}
    overrides: dict[str, dict] = {}
    if cfg.daemon_config:
        from controller.daemon.config import load_config

        loaded = load_config(cfg.daemon_config)
        overrides = {k: {f: getattr(getattr(loaded, k), f) for f in
                         getattr(loaded, k).__dataclass_fields__} for k in
                     ("timing", "watchdog", "plausibility", "safety", "controller")}
    daemon = DaemonThread("virtual", ctrl_channel, cfg.controller, cfg.params, overrides)
    injector = None
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)
    try:
        say(f"starting the daemon thread ({cfg.controller}) on virtual:{ctrl_channel} ...")
        daemon.start()
        if schedule is not None:
            injector = FaultInjector(open_bus("virtual", cfg.channel),
                                     open_bus("virtual", ctrl_channel), schedule.faults,
                                     seed=schedule.seed).start()
        recorder = PythonRecorder("virtual", cfg.channel, log_path)
        rep["recorder"] = "python-can Logger"
        mem = MemorySampler({"soak": os.getpid()}, interval)
        try:
            rep["plant"] = run_plant("virtual", cfg.channel, cfg.duration, cfg.params,
                                     cfg.segment, cfg.seed, cfg.command_timeout_cycles,
                                     ready=mem.start, slip_after=cfg.slip_after)
        except Exception as exc:  # noqa: BLE001 - reported as a process error
            rep["process_errors"].append(f"plant node failed: {exc!r}")
        rep["memory_samples"] = mem.stop()
        rep["cpu_s"] = dict(mem.cpu)
        rep["cpu_window"] = mem.cpu_window()
        time.sleep(0.05)
    finally:
        sys.setswitchinterval(old)
        try:
            rep["daemon"] = daemon.stop()
        except RuntimeError as exc:
            rep["process_errors"].append(str(exc))
        if injector is not None:
            rep["injector"] = injector.stop()
            for b in injector.buses.values():
                b.shutdown()
        if "recorder" in rep:
            recorder.stop()
    return EXIT_OK, rep


def format_report(rep: dict[str, Any]) -> str:
    from hil.audit import _fmt, format_summary

    a = rep["audit"]
    env = rep.get("environment", {})
    tw = rep.get("timing_after_warmup", {})
    lines = [f"Soak {rep.get('duration_s', 0):g} s on {rep['config']['interface']}:"
             f"{rep['config']['channel']} ({env.get('runner')}, kernel {env.get('kernel')}, "
             f"{env.get('cpus')} CPU), controller {rep['config']['controller']}",
             f"  cycles {rep['cycles']}, commands {rep['commands']}, deadline misses "
             f"{rep.get('deadline_misses')}",
             f"  after {tw.get('warmup_s')} s warm-up: latency {_fmt(tw.get('latency_ms', {}))}",
             f"                         period  {_fmt(tw.get('period_ms', {}))}"]
    for name, p in rep["memory"]["processes"].items():
        lines.append(f"  memory {name:16s} {p['rss_after_warmup_mb']:.1f} MB after warm-up, max "
                     f"{p['rss_max_mb']:.1f} MB, growth {p['growth_mb']:.2f} MB")
    if rep.get("injector"):
        for f in rep["injector"]["faults"]:
            lines.append(f"  fault {f['kind']:9s} {','.join(map(str, f['frames'])) or 'all':10s}"
                         f" selected {f['selected']}, applied {f['applied']}")
    k = rep.get("solver_kills")
    if k:
        lines.append(f"  solver killed {k['kills']} time(s) every {k['every_s']:g} s, daemon "
                     f"restarts {(rep.get('daemon') or {}).get('worker_restarts')}")
    stalls = rep.get("unanswered_stalls") or []
    for u in stalls[:5]:
        pick = u.get("daemon_worst_pickup_ms")
        lines.append(f"  unanswered at {u['t_s']:.2f} s: {u['states']} state(s), stopped: "
                     f"{u['stopped']} (commands silent {u['max_command_gap_ms']:.0f} ms, states "
                     f"{u['max_state_gap_ms']:.0f} ms; daemon's worst pick-up near: "
                     + ("-" if pick is None else f"{pick:.0f} ms") + ")")
    if len(stalls) > 5:
        lines.append(f"  ... {len(stalls) - 5} more (--json: unanswered_stalls)")
    lines.append(format_summary(a))
    v = rep["verdict"]
    lines.append("SOAK OK" if v["ok"] else "SOAK FAILED: " + "; ".join(v["problems"]))
    return "\n".join(lines)


# -- `python -m hil.soak plant ...` (the plant process of a soak) --------------------------------
def _plant_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.soak plant")
    p.add_argument("--interface", default="socketcan")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--params")
    p.add_argument("--segment", type=float, default=SEGMENT_S)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--command-timeout-cycles", type=int, default=2)
    p.add_argument("--rt-priority", type=int, default=0)
    p.add_argument("--slip-after", type=float, default=None,
                   help="s: an instant later than this re-bases the clock (default: never)")
    p.add_argument("--answer-wait", type=float, default=None,
                   help="s: after each state wait this long for its answer (default: no)")
    p.add_argument("--out", required=True)
    p.add_argument("--ready-file", help="touched when the plant enters real time")
    a = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    out = run_plant(a.interface, a.channel, a.duration, a.params, a.segment, a.seed,
                    a.command_timeout_cycles, stop=stop, rt_priority=a.rt_priority,
                    slip_after=a.slip_after, answer_wait=a.answer_wait,
                    ready=(lambda: Path(a.ready_file).touch()) if a.ready_file else None)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "plant":
        sys.exit(_plant_main(sys.argv[2:]))
    print("usage: python -m hil.soak plant ... (use `truck-hil soak` to run a soak)",
          file=sys.stderr)
    sys.exit(2)
