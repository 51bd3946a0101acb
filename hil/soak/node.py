"""The soak's plant node: ``SoakPlant`` (hil.plant_node.PlantNode run segment after segment,
memory bounded by a running audit) and that running audit, ``SoakTally``. Imported by
``run_plant`` when the plant starts (hil/soak/plant.py): hil.audit and hil.plant_node load
the DBC, numpy and the plant parameters, which the soak's other processes do not need."""

from __future__ import annotations

import math
import time
from array import array
from collections import Counter
from typing import Any

import numpy as np

from hil.audit import RecordTally, force_tolerance, is_answer
from hil.plant_node import REALIAS_CHAIN, PlantNode
from hil.stats import percentiles_ms

ACTIVE_LISTED = 10  # active answers the running audit describes (state, mode, forces, v)


class SoakTally(RecordTally):
    """Bounded-memory running audit of what the damper ECU received and applied: the
    audit object's counts (RecordTally, latency and period in histograms) plus how the
    damper applied each matched answer, and the first active answers (``active_commands``:
    state, mode, forces and the damper velocity they were judged at; with the sensor frames
    the true one)."""

    def __init__(self, tolerance: float) -> None:
        super().__init__(tolerance, exact=False)
        self.frames = 0
        self.non_passive_applied = 0
        self.applied: Counter = Counter()  # how -> count (on_time / late)
        self.saturated = 0
        self.margin_min_applied = math.inf
        self.active: list[dict[str, Any]] = []  # the first ACTIVE_LISTED active answers

    def add_all(self, recs) -> None:
        for r in recs:
            self.frames += 1
            n_active = self.non_passive_active
            self.add(r)
            if self.non_passive_active > n_active and len(self.active) < ACTIVE_LISTED:
                self.active.append({
                    "state_n": r.state_n, "mode": r.mode, "reason": r.reason,
                    "forces_N": [float(f) for f in r.forces],
                    "v_mps": [round(float(v), 5) for v in r.v_state],
                    "applied": r.applied or None})
            if not is_answer(r) or r.state_n is None or r.duplicate or not r.applied:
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
                                     else self.margin_min_applied),
            "saturated_commands": self.saturated, "active_commands": self.active})
        return out


class SoakPlant(PlantNode):
    """PlantNode run segment after segment (state, sequence and wall clock carried over).

    Each control instant is PlantNode.on_instant (the same damper ECU, sensors and
    timing as ``truck-hil plant``); between segments only the aggregates are kept
    (PlantNode.prune: records that can no longer change go into the running audit), so
    memory is bounded. With ``outputs="sensors"`` every integration point feeds the sensor
    model (PlantNode.on_sample, the segment's excitation rows), and each sensor fault's
    window is kept in wall time (``sensor_fault_windows``: the first and last frame it acted
    on) for the log's recovery check (hil/soak/log_audit.py)."""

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
        """Run ``segments`` (cycled) for ``duration`` s of states and return the summary.
        ``prune_every`` instants the records that can no longer change go into the running
        audit (small pieces in the slack after an instant, not one long pause per
        segment)."""

        loop = _SoakLoop(self, duration, prune_every)
        self._drain(None)
        self.start_clock()
        state = None
        n0 = 0
        seg_i = 0
        t_wall0 = time.time()
        c_wall0 = time.process_time()
        while n0 < loop.n_total and not self.stop.is_set():
            exc = segments[seg_i % len(segments)]
            seg_i += 1
            self.exc = exc
            if loop.sensors:  # the sensor signals of this segment's road (cached: cache_rows)
                self._exc_rows = self.plant.excitation_rows(exc)
            loop.begin(exc, n0)
            raw = self.plant.simulate(exc, hook=loop.hook, state0=state, sub=self.sub)
            state = raw.states[-1].copy()
            n0 += (exc.t.size - 1) // self.n_ctrl
            del raw
            if loop.stopped:
                break
        self._drain(time.monotonic() + (0.02 if self.cfg.clock == "realtime" else 0.05))
        loop.prune(self._n_next + 1)
        return self._soak_summary(loop, seg_i, t_wall0, c_wall0)

    def _soak_summary(self, loop: _SoakLoop, segments: int, t_wall0: float,
                      c_wall0: float) -> dict[str, Any]:
        """The plant's report of a soak (``segments`` run, started at wall ``t_wall0`` and
        process time ``c_wall0``)."""
        cfg = self.cfg
        switch = loop.switch
        return {
            "clock": cfg.clock, "states_sent": self._n_next, "segments": segments,
            "wall_start": t_wall0, "wall_s": time.time() - t_wall0,
            "cpu_s": time.process_time() - c_wall0,
            "actuation": dict(loop.how_total), "overruns": self.overruns,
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
            "outputs": cfg.outputs,
            **self._sensor_summary(),
            **({"sensor_fault_windows": [
                {"wall_first": w[0], "wall_last": w[1], "n_first": w[2], "n_last": w[3]}
                for w in loop.windows]} if loop.sensors else {}),
            "audit": loop.agg.summary(self._n_next - self.states_skipped),
        }


class _SoakLoop:
    """One :meth:`SoakPlant.run_soak`: the segment being run (``begin``), the plant's hook at
    each integration point (``hook``: sensors, the control instant, the sensor faults'
    windows, the running audit) and what the run collects between segments."""

    def __init__(self, node: SoakPlant, duration: float, prune_every: int) -> None:
        cfg = node.cfg
        self.node, self.n_ctrl, self.prune_every = node, node.n_ctrl, prune_every
        self.n_total = int(round(duration / cfg.period))
        self.agg = SoakTally(force_tolerance(node.codec))
        self.how_total: Counter = Counter()
        # records of the last REALIAS_CHAIN states stay: an aliased tail can still be
        # re-attributed (PlantNode._realias) before they go into the running audit
        self.keep = max(cfg.max_age_cycles, node.delay_cycles + 2, REALIAS_CHAIN)
        # s of wall from a segment's last instant (its exit) to the next segment's first
        # (its hook, before it waits for its due time): the switch's own work
        self.switch = array("d")
        self.t_last = 0.0
        self.sensors = node.sensors_mode
        self.faults = node._sensor_faults.faults if self.sensors else ()
        # per sensor fault: [wall s of the first frame it acted on, of the last, n first, last]
        self.windows: list[list[float | int | None]] = [[None] * 4 for _ in self.faults]
        self.stopped = False
        # the segment being run: its first state's number, sim time offset, grid, join index
        self.n0, self.t_off, self.t_grid, self.k_join = 0, 0.0, np.zeros(1), 0

    def begin(self, exc, n0: int) -> None:
        """The next segment (``exc``), whose first instant is state ``n0``."""
        self.n0, self.t_off, self.t_grid = n0, n0 * self.node.cfg.period, exc.t
        self.k_join = exc.t.size - 1  # the next segment's first instant: sent there

    def hook(self, k: int, s: np.ndarray) -> None:
        """The plant's hook at integration point ``k`` of the segment (state ``s``)."""
        # (at k_join the state is the next segment's state0: acting here too sent that
        # instant's state twice, a REPEATED E2E counter that degraded the daemon for 20
        # cycles at every join; the sensors are fed there once too, at the next segment's
        # k = 0)
        if self.stopped or k == self.k_join:
            return
        node = self.node
        if self.sensors and k % 2 == 0:  # the sensors' stream steps 2 samples
            node.on_sample(k, s)
        m = node.actuation_between(k)
        if m is not None and self.n0 + m >= 0:
            node.on_actuation(self.n0 + m, self.t_off + float(self.t_grid[k]), s)
        if k % self.n_ctrl:
            return
        n = self.n0 + k // self.n_ctrl
        if n >= self.n_total or node.stop.is_set():
            self.stopped = True
            return
        if k == 0 and n:
            self.switch.append(time.monotonic() - self.t_last)
        t_sim = self.t_off + float(self.t_grid[k])
        node.on_instant(n, k, t_sim, s)
        if self.faults:
            self._track_faults(n, t_sim)
        if n % self.prune_every == 0:
            self.prune(node._n_next - 1 - self.keep)
        self.t_last = node._t_exit or 0.0

    def _track_faults(self, n: int, t_sim: float) -> None:
        """Widen each active sensor fault's window to state ``n`` once it is on the bus."""
        sent = self.node._sent
        for f, w in zip(self.faults, self.windows, strict=True):
            if f.active(t_sim) and n in sent:
                wall = sent[n][1]
                if w[0] is None:
                    w[0], w[2] = wall, n
                w[1], w[3] = wall, n

    def prune(self, upto: int) -> None:
        """Records of states up to ``upto`` into the running audit (and their actuation)."""
        self.how_total.update(self.node._how)
        self.agg.add_all(self.node.prune(upto))
