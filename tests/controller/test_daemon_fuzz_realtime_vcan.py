"""Seeded real-time fuzz of the controller daemon in its own process on a real SocketCAN vcan0
(issue 22; the lockstep fuzz is tests/controller/test_daemon_fuzz_vcan.py).

``truck-hil controller`` (mpc, the rig's real-time config, no kernel receive filters: it sees
and counts every foreign frame) runs as a separate OS process, with ``hil.candump`` recording
vcan0 and a stall canary (hil/stall_canary.py) beside them. From a seeded
``numpy.random.Generator`` the test builds a script of 5 ms ticks and sends it at that cadence
for FUZZ_S seconds (absolute schedule, SCHED_FIFO at the plant's priority; after a stall of the
sender it slips its clock rather than bursting). Each tick is one E2E-valid TruckState cycle
(dbc.codec.Codec) whose values come from segments inside the DBC ranges - clean random walks
(a damped oscillator driven by white noise, deflection integrated from the velocity: consistent),
the same walks with garbage, white noise over every signal, steps of the damper velocities to
the plausibility limit and to the DBC limit - plus, in the garbage segments, frames on the state
ids that the receiver rejects (a flipped bit, a wrong DLC, a random payload, the invalid counter
15, a state PGN from another source address), a cycle with one frame dropped, ids of no DBC
message (29- and 11-bit) and status PGNs from other source addresses.

Judged only on what holds whatever the timing (the log through hil.audit, the daemon's summary,
the script):

- the daemon stays alive, answers SIGTERM with exit 0 and a SHUTDOWN frame last, no traceback;
- no command is active at the velocity of the state it answers (hil.audit's tally), every
  fail-safe frame is zero force, every answer is matched to a state, none twice;
- every answer names a state the test sent (its sequence and damper velocities are one of the
  script's states), never one with implausible content;
- no ACTIVE answer before recover_cycles states followed the last bad input (a rejected frame,
  a dropped frame, a sequence gap, an implausible state; a state inconsistent with the one
  before it is found so only if it arrived within watchdog.late_after of it, so it counts as
  a possibly clean state: the bound is the most clean states the watchdog can have seen);
- counts: states answered + unanswered = states received; answers on the bus = answers counted
  less send errors; input faults of the rejected frames (crc, length, wrong_source, missing),
  unknown frames and foreign status frames exactly as sent; inconsistent states at most the
  script's; timeouts at least the dropped cycles.

How many states were answered in time, and how many ACTIVE, depends on the machine: printed,
not judged. Received states = sent states, and the implausible ones counted exactly, need every
cycle assembled (its frames within the receiver's max_spread, 50 ms): judged unless the canary
saw the machine stop in the run (then an expected failure naming the canary's figures).

The seed is in the test id (``...::test_daemon_realtime_fuzz[seed5]``); run it under
``truck-hil vcan-run --vcans vcan0,vcan1 -- .venv/bin/python -m pytest -m vcan``.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from dataclasses import dataclass, field

import can
import numpy as np
import pytest

from controller import realtime
from controller.daemon import watchdog as W
from controller.daemon.config import load_config
from controller.daemon.logs import JsonLog
from controller.daemon.loop import ControlLoop
from controller.daemon.wire import DbcWire
from dbc import database as dbm
from dbc.bus import open_bus
from dbc.codec import TruckStateFrame
from dbc.e2e import p11_crc
from dbc.logs import read_messages
from hil.audit import audit_log
from hil.candump import parse_summary
from hil.stall_canary import StallCanary
from plant.state import DEFL, DEFL_RATE, N_STATES, Measurement
from tests.controller.daemon_bus import FAILSAFE_REQUESTS, PARAMS
from tests.controller.fuzz_frames import (
    CODEC,
    FRAME_FAULT,
    STATE_NAMES,
    foreign_status,
    msg,
    other_source,
    unknown_id,
    with_id,
)
from tests.hil.vcan_judging import machine_judged
from tests.hil.vcan_rig import Rig, daemon_config

pytestmark = pytest.mark.vcan

SEEDS = (5,)
TS = dbm.CYCLE  # s, the state period
FUZZ_S = 10.0  # s of fuzz on the bus (the vcan suite stays short)
TAIL_S = 0.75  # s of clean walk at the end
RECOVER = 20  # watchdog.recover_cycles (the daemon's default, set explicitly)
SLIP_S = 0.005  # s: the sender re-bases its clock when it is this late (no burst)
CONFIG = {"watchdog": {"recover_cycles": RECOVER}}
# x-order DBC bounds of the 22 states and the speed (TruckStateFrame: x, then speed)
LO, HI = np.empty(N_STATES + 1), np.empty(N_STATES + 1)
LO[CODEC.state_perm], HI[CODEC.state_perm] = CODEC.state.lo, CODEC.state.hi
# the signals other than the damper deflections and velocities (speed included)
REST = np.setdiff1d(np.arange(N_STATES + 1), np.r_[np.arange(DEFL.start, DEFL.stop),
                                                   np.arange(DEFL_RATE.start, DEFL_RATE.stop)])
V_QUANTUM = float(CODEC.layouts[STATE_NAMES[1]].scales[0])  # m/s, damper velocity resolution


def daemon_limits() -> W.PlausibilityLimits:
    """The plausibility limits of the daemon under test (its config over the rig's base), as
    its ControlLoop builds them."""
    cfg = load_config(None, {**daemon_config(CONFIG, filters=False),
                             "bus": {"interface": "virtual", "channel": "fuzz-limits"}})
    bus = can.Bus(interface="virtual", channel="fuzz-limits")
    try:
        return ControlLoop(cfg, bus, DbcWire(), None, PARAMS, JsonLog("error")).plaus
    finally:
        bus.shutdown()


@dataclass
class Sent:
    """One state of the script: its wire sequence and decoded damper velocities; ``bad``: the
    daemon surely finds it implausible; ``maybe``: inconsistent with the state before it."""

    seq: int
    v: np.ndarray
    bad: bool
    maybe: bool


def key(seq: int, v: np.ndarray) -> tuple[int, ...]:
    """A state's identity on the wire: sequence and damper velocities in DBC steps."""
    return (int(seq), *np.rint(np.asarray(v) / V_QUANTUM).astype(int).tolist())


@dataclass
class Tick:
    """The frames of one 5 ms slot, in bus order, and ``events``: what they are to the
    daemon, in the same order - None (nothing), "bad" (a rejected frame, or the cycle a
    dropped frame lost), a state's index (the frame completing it), ("gap", index) (a state
    behind a sequence gap)."""

    frames: list[can.Message] = field(default_factory=list)
    events: list[object] = field(default_factory=list)


class Script:
    """The seeded script: ticks, the states sent, and the counts the daemon must reach."""

    def __init__(self, seed: int, limits: W.PlausibilityLimits) -> None:
        self.rng = np.random.default_rng(seed)
        self.lim = limits
        self.ticks: list[Tick] = []
        self.states: list[Sent] = []
        self.keys: dict[tuple[int, ...], int] = {}
        self.counts: collections.Counter = collections.Counter()
        self.k = 0  # next wire state number
        self.x = np.zeros(N_STATES + 1)
        self.x[N_STATES] = 15.0
        self.prev_meas: Measurement | None = None  # the previous state sent, decoded
        self.after_gap = False  # a cycle was dropped: the next state is behind a gap
        n_fuzz = int(FUZZ_S / TS)
        while len(self.ticks) < n_fuzz:
            kind = ("walk", "dirty", "noise", "steps")[int(self.rng.choice(4, p=[.35, .35, .1,
                                                                                .2]))]
            getattr(self, f"_{kind}")(min(self._length(kind), n_fuzz - len(self.ticks)))
        self._walk(int(TAIL_S / TS))

    def _length(self, kind: str) -> int:
        lo, hi = {"walk": (40, 200), "dirty": (20, 100), "noise": (5, 30),
                  "steps": (20, 60)}[kind]
        return int(self.rng.integers(lo, hi))

    # -- state values -----------------------------------------------------------------------
    def _walk_step(self, accel_sd: float = 15.0) -> None:
        """A damped 1.5 Hz oscillator per damper driven by white noise; the deflection is the
        trapezoidal integral of the velocity (the daemon's consistency check); the other
        signals and the speed a random walk inside 80 % of their DBC range."""
        rng, x = self.rng, self.x
        w, zeta = 2 * np.pi * 1.5, 0.3
        y, v = x[DEFL], x[DEFL_RATE]
        a = -w * w * y - 2 * zeta * w * v + rng.normal(0.0, accel_sd, 4)
        v_new = np.clip(v + a * TS, -0.9 * self.lim.velocity_max, 0.9 * self.lim.velocity_max)
        self._integrate(v_new)
        span, mid = HI[REST] - LO[REST], 0.5 * (HI[REST] + LO[REST])
        x[REST] = np.clip(x[REST] + rng.normal(0.0, 0.01, REST.size) * span,
                          mid - 0.4 * span, mid + 0.4 * span)
        x[N_STATES] = min(x[N_STATES], 0.95 * self.lim.speed_max)

    def _integrate(self, v_new: np.ndarray) -> None:
        x = self.x
        x[DEFL] = np.clip(x[DEFL] + 0.5 * (v_new + x[DEFL_RATE]) * TS, LO[DEFL], HI[DEFL])
        x[DEFL_RATE] = v_new

    # -- segments ---------------------------------------------------------------------------
    def _walk(self, n: int) -> None:
        for _ in range(n):
            self._walk_step()
            self._tick()

    def _dirty(self, n: int) -> None:
        for _ in range(n):
            self._walk_step()
            self._tick(garbage=self.rng.random() < 0.3)

    def _noise(self, n: int) -> None:
        for _ in range(n):
            self.x = self.rng.uniform(LO, HI)
            self._tick()

    def _steps(self, n: int) -> None:
        """Each damper's velocity held at a level for 3..12 cycles, then stepped: to 0, to
        +-99 % of the plausibility limit, or to the DBC limit (implausible)."""
        rng, vmax = self.rng, self.lim.velocity_max
        levels = np.array([0.0, 0.99 * vmax, -0.99 * vmax, HI[DEFL_RATE.start],
                           LO[DEFL_RATE.start]])
        v = self.x[DEFL_RATE].copy()
        hold = 0
        for _ in range(n):
            if hold == 0:
                v = levels[rng.integers(0, levels.size, 4)]
                hold = int(rng.integers(3, 13))
            hold -= 1
            self._integrate(v.copy())
            self._tick()

    # -- one tick ---------------------------------------------------------------------------
    def _state_frames(self) -> tuple[list[can.Message], int]:
        """The cycle of state self.k (its velocities nudged by one DBC step until its key is
        new) and its index in ``states``."""
        while True:
            frame = TruckStateFrame(seq=self.k, x=self.x[:N_STATES].copy(),
                                    speed=float(self.x[N_STATES]))
            q = CODEC.quantize_state(frame)
            kk = key(q.seq, q.x[DEFL_RATE])
            if kk not in self.keys:
                break
            self.x[DEFL_RATE.start] += V_QUANTUM if self.x[DEFL_RATE.start] < 0 else -V_QUANTUM
        meas = q.to_measurement()
        bad = bool(W.plausibility_faults(meas, None, self.lim))
        maybe = (not bad and self.prev_meas is not None
                 and bool(W.plausibility_faults(meas, self.prev_meas, self.lim)))
        self.prev_meas = meas
        self.k += 1
        self.keys[kk] = len(self.states)
        self.states.append(Sent(q.seq, q.x[DEFL_RATE].copy(), bad, maybe))
        self.counts["out_of_range"] += bad
        self.counts["maybe_inconsistent"] += maybe
        return CODEC.encode_state(frame), len(self.states) - 1

    def _tick(self, garbage: bool = False) -> None:
        frames, idx = self._state_frames()
        genuine = list(frames)
        # (frame or None, what it is to the daemon) in bus order
        parts: list[tuple[can.Message | None, object]] = [(m, None) for m in frames[:4]]
        parts.append((frames[4], ("gap", idx) if self.after_gap else idx))
        self.after_gap = False
        n = int(self.rng.integers(1, 4)) if garbage else 0
        if n and self.rng.random() < 0.1:  # one frame dropped: the cycle is never assembled
            j = int(self.rng.integers(0, 5))
            del genuine[j]
            parts = [(m, None) for m in genuine]
            parts.append((None, "bad"))  # (a receiver timeout when the next cycle begins)
            self._drop(idx)
        for _ in range(n):
            m, ev = self._garbage(int(self.rng.integers(0, 7)), genuine)
            parts.insert(int(self.rng.integers(0, len(parts) + 1)), (m, ev))
        self.ticks.append(Tick([m for m, _ in parts if m is not None], [e for _, e in parts]))

    def _drop(self, idx: int) -> None:
        """State ``idx`` is not sent whole: no answer can name it, it is not counted, and the
        next state is behind a sequence gap."""
        st = self.states[idx]
        del self.keys[key(st.seq, st.v)]
        self.counts["out_of_range"] -= st.bad
        st.seq = -1
        self.counts["dropped"] += 1
        self.after_gap = True

    def _garbage(self, what: int, genuine: list[can.Message]) -> tuple[can.Message, object]:
        """One injected frame (made from one of the cycle's ``genuine`` frames where it is a
        state frame) and what it is to the daemon ("bad" for a rejected state frame, counted
        by kind in ``counts``)."""
        rng = self.rng
        src = genuine[int(rng.integers(0, len(genuine)))]
        if what == 4:
            self.counts["unknown_frames"] += 1
            if rng.random() < 0.3:
                return msg(int(rng.integers(0, 0x800)), rng.integers(0, 256, 8, np.uint8),
                           extended=False), None
            return msg(unknown_id(rng), rng.integers(0, 256, int(rng.integers(0, 9)),
                                                     np.uint8)), None
        if what in (5, 6):
            self.counts["foreign_status"] += 1
            return foreign_status(rng), None
        fid = dbm.STATE_IDS[int(rng.integers(0, 5))]
        while True:
            data = bytearray(src.data)
            if what == 0:  # one bit flipped
                b = int(rng.integers(0, 64))
                data[b // 8] ^= 1 << (b % 8)
                m = msg(src.arbitration_id, data)
            elif what == 1:  # a wrong DLC
                m = msg(src.arbitration_id, data[:int(rng.integers(0, 8))])
            elif what == 2:  # a random payload on a state id
                m = msg(fid, rng.integers(0, 256, 8, np.uint8))
            elif what == 3 and rng.random() < 0.5:  # the invalid counter 15, valid CRC
                data[1] |= 0x0F
                data[0] = p11_crc(CODEC.by_id[src.arbitration_id].data_id, data)
                m = msg(src.arbitration_id, data)
            else:  # a state PGN from another source address
                m = with_id(src, other_source(rng, src.arbitration_id))
            status = CODEC.classify(m)[1]
            if status is not None:  # rejected (a random payload may pass its CRC: redrawn)
                break
        self.counts["input_faults", FRAME_FAULT[status]] += 1
        return m, "bad"

    def recovery(self) -> dict[int, int]:
        """For every state: the states since the last bad input, itself included (0 for a bad
        one) - the most clean states the watchdog can have seen in a row when it judges it."""
        out, run = {}, 0
        for tick in self.ticks:
            for ev in tick.events:
                if ev == "bad":
                    run = 0
                elif isinstance(ev, tuple):  # behind a gap: the watchdog degrades on it
                    run = 0
                    out[ev[1]] = 0
                elif isinstance(ev, int):
                    run = 0 if self.states[ev].bad else run + 1
                    out[ev] = run
        return out


def send_script(bus, script: Script, alive) -> dict:
    """Send every tick at its 5 ms slot (SCHED_FIFO at the plant's priority when permitted);
    after a stall of more than SLIP_S the schedule slips (no burst). Wall times of the first
    and last tick, slips, send errors."""
    out: dict[str, float] = {"slips": 0, "send_errors": 0, "fifo": realtime.set_fifo(
        realtime.PLANT_PRIORITY) is None}
    t0 = time.monotonic()
    out["wall0"] = time.time()
    for i, tick in enumerate(script.ticks):
        t_slot = t0 + i * TS
        now = time.monotonic()
        if now > t_slot + SLIP_S:
            out["slips"] += 1
            t0 += now - t_slot
        elif t_slot > now:
            time.sleep(t_slot - now)
        for m in tick.frames:
            try:
                bus.send(m, timeout=0.1)
            except can.CanError:
                out["send_errors"] += 1
        if i % 200 == 0 and not alive():
            out["died_at"] = i
            break
    out["wall1"] = time.time()
    return out


def _sender(bus, script, alive) -> dict:
    """send_script in its own thread (its SCHED_FIFO stays there)."""
    res: dict = {}
    t = threading.Thread(target=lambda: res.update(send_script(bus, script, alive)),
                         name="fuzz-sender")
    t.start()
    t.join()
    return res


def _commands(log) -> list:
    return [CODEC.decode_command(m) for m in read_messages(str(log))
            if m.arbitration_id == dbm.ID_COMMAND and m.is_extended_id
            and CODEC.classify(m)[1] is None]


@pytest.mark.parametrize("seed", SEEDS, ids=[f"seed{s}" for s in SEEDS])
def test_daemon_realtime_fuzz(vcan0, tmp_path, seed):
    t0 = time.monotonic()
    script = Script(seed, daemon_limits())
    phases = {"script": time.monotonic() - t0}
    rig = Rig(tmp_path, vcan0)
    bus = open_bus("socketcan", vcan0, can_filters=[{"can_id": 0x7FF, "can_mask": 0x7FF,
                                                     "extended": False}])
    try:
        with StallCanary(tmp_path / "canary.json") as canary:
            t1 = time.monotonic()
            d = rig.start_daemon("mpc", config=CONFIG, filters=False)
            rig.start_recorder()
            phases["start"] = time.monotonic() - t1
            sent = _sender(bus, script, lambda: d.poll() is None)
            time.sleep(0.5)  # the last answers on the bus, and some fail-safe frames
            alive = d.poll() is None
            summary = rig.stop_daemon()
            code = d.returncode
        time.sleep(0.2)
        rig.close()
    finally:
        bus.shutdown()
        rig.close()
    err = (tmp_path / "daemon.err").read_text(errors="replace")
    rec = parse_summary((tmp_path / "recorder.err").read_text(errors="replace"))
    t2 = time.monotonic()
    aud = audit_log(rig.log)
    a = aud.summary
    phases["audit"] = time.monotonic() - t2
    answers = [r for r in aud.records if r.mode and r.mode not in FAILSAFE_REQUESTS
               and r.state_n is not None]
    active = [r for r in answers if r.mode == "ACTIVE"]
    n_sent = sum(s.seq >= 0 for s in script.states)
    print(f"seed {seed}: {len(script.ticks)} ticks, {n_sent} states sent "
          f"({script.counts['out_of_range']} implausible, {script.counts['dropped']} dropped), "
          f"sender {json.dumps({k: v for k, v in sent.items() if 'wall' not in k})}; "
          f"daemon: {summary.get('states')} states, {summary.get('commands')}, "
          f"{summary.get('unanswered_states')} unanswered, stale {summary.get('stale_skipped')};"
          f" audit: {a['answers']} answers ({len(active)} ACTIVE), {a['states']} states; "
          f"recorder {rec}; {canary.report.describe() if canary.report else 'no canary'}; "
          f"phases (s) {json.dumps({k: round(v, 1) for k, v in phases.items()})}")

    # -- alive, clean exit ------------------------------------------------------------------
    assert alive and "died_at" not in sent, err[-3000:]
    assert code == 0, err[-3000:]
    assert "Traceback" not in err and '"crash"' not in err, err[-3000:]
    cmds = _commands(rig.log)
    assert cmds and cmds[-1].mode.name == "SHUTDOWN"
    assert all(not np.any(c.forces) for c in cmds if c.mode.name in FAILSAFE_REQUESTS)

    # -- passive; every answer a state sent, matched once, never an implausible one ---------
    assert a["non_passive"] == 0 and a["non_passive_active"] == 0, a["violations"]
    assert a["unmatched_commands"] == 0 and a["duplicates"] == 0, a["violations"]
    named = [script.keys.get(key(r.state_seq, r.v_state)) for r in answers]
    assert None not in named, "an answer names a state the test did not send"
    assert not [i for i in named if script.states[i].bad], "an implausible state answered"

    # -- no ACTIVE answer within recover_cycles states of bad input -------------------------
    run = script.recovery()
    runs = [run[i] for r, i in zip(answers, named, strict=True) if r.mode == "ACTIVE"]
    early = [n for n in runs if n < RECOVER]
    print(f"ACTIVE answers: {len(runs)}, fewest states since bad input {min(runs, default=0)}")
    assert not early, f"{len(early)} ACTIVE within {RECOVER} states of bad input: {early[:10]}"

    # -- counts -------------------------------------------------------------------------------
    s = summary
    counted = sum(v for m, v in s["commands"].items() if m not in FAILSAFE_REQUESTS)
    assert counted + s["unanswered_states"] == s["states"]
    assert rec is not None and rec[1] == 0, f"the recorder dropped frames: {rec}"
    bus_answers = sum(1 for c in cmds if c.mode.name not in FAILSAFE_REQUESTS)
    assert bus_answers == counted - s["tx_errors"] and s["tx_blocked"] == 0
    faults = s["input_faults"]
    for kind in ("crc", "length", "wrong_source", "missing"):
        assert faults.get(kind, 0) == script.counts["input_faults", kind], (kind, faults)
    assert s["unknown_frames"] == script.counts["unknown_frames"]
    assert s["foreign_status_frames"] == script.counts["foreign_status"]
    assert s["own_id_frames"] == 0
    assert faults.get("inconsistent", 0) <= script.counts["maybe_inconsistent"]
    assert faults.get("timeout", 0) >= script.counts["dropped"]
    assert s["unanswered_states"] >= script.counts["out_of_range"]
    # the daemon and the audit assemble the same cycles (one receiver rule on the same kernel
    # timestamps)
    assert s["states"] == a["states"], (s["states"], a["states"])
    with machine_judged(canary.report, sent["wall0"], sent["wall1"] + 0.5):
        # every cycle assembled: none spread over more than max_spread by a stall
        assert s["states"] == n_sent, (s["states"], n_sent, faults)
        assert faults.get("out_of_range", 0) == script.counts["out_of_range"]
        assert faults.get("timeout", 0) == script.counts["dropped"]
