"""Seeded fuzz of the controller daemon in its own process on a real SocketCAN vcan0 (issue 22).

``truck-hil controller`` (skyhook, the rig's lockstep timing: docs/soak.md "HIL suite rules")
runs as a separate OS process, as in tests/hil/test_hil_vcan.py; this test is its only peer on
vcan0. From a seeded ``numpy.random.Generator`` it sends a script of steps: valid TruckState
cycles interleaved with every single-bit flip of every input frame (5 state + 4 preview
messages x 64 bits), every wrong DLC (0..7), ids near the daemon's filters (other source
addresses, neighbouring and random unknown PGNs, other priorities, 11-bit ids, the DamperStatus
and ControllerStatus PGNs from other source addresses), E2E counter
jumps, repeats and the invalid counter 15, replayed old and duplicated cycles (stale and
duplicate sequence numbers), out-of-range raw values, implausible states, bursts of cycles and
RoadPreview1..4 profiles (valid, partial, corrupted, duplicated). The DBC's signals are fixed
point: no raw value decodes to a non-finite number, so "non-finite" input is the out-of-range
raw values and implausible states here (NaN solver output is injected through
testing.nan_seqs, active solver output through testing.active_seqs).

The expected effect of every frame comes from a reference model written from the specification
(dbc/e2e.py module docstring: the P11 counter rule; dbc/receiver.py: a cycle is five usable
frames of one counter; controller/daemon/watchdog.py: sequence gaps, recover_cycles), run on the
script before it is sent. Lockstep (the test waits for the answer to each state it expects
answered; the daemon waits for its solver): no assertion depends on timing except the generous
liveness waits. Asserted:

- the daemon never dies, answers SIGTERM with exit 0 and a SHUTDOWN frame last, no traceback;
- every command is passive at the velocity of the state it answers (hil.audit's tally), every
  fail-safe frame is zero force, no command is ACTIVE before recover_cycles clean states
  followed the last bad input, each answerable state is answered exactly once, nothing else;
- the daemon's counters equal the model's: input faults by kind, unknown frames, foreign
  status frames (counted, no input fault), states, unanswered states, preview bad frames
  (exact); profiles / partial bounded (a profile can be given up when the vcan delivers its
  frames more than 0.1 s apart), stale states only from the bursts (superseded, answered);
- after the fuzz, the first recover_cycles clean states bring ACTIVE answers back.

The seed is in the test id (``...::test_daemon_process_survives_seeded_fuzz[seed7-unfiltered]``
under ``truck-hil vcan-run -- .venv/bin/python -m pytest -m vcan``) reproduces a failure; two
runs: one without the daemon's kernel receive filters (it sees and counts every foreign
frame), one with them (bus.filter_pgns, as on the rig: frames outside them never reach it).
"""

from __future__ import annotations

import collections
import json
import time
from dataclasses import dataclass, field

import can
import numpy as np
import pytest

from dbc import database as dbm
from dbc.bus import open_bus
from dbc.codec import SEQ_MODULUS, TruckStateFrame
from dbc.e2e import COUNTER_MODULUS, E2EStatus, p11_crc
from dbc.preview import PreviewCodec
from hil.audit import Record, RecordTally, force_tolerance
from plant.damper_region import PassivityRegion
from plant.preview import RoadPreview
from plant.state import DEFL_RATE
from tests.controller.daemon_bus import FAILSAFE_REQUESTS, PARAMS, smooth_state
from tests.controller.fuzz_frames import (
    CODEC,
    FRAME_FAULT,
    INPUT_IDS,
    INPUT_NAMES,
    PREVIEW_NAMES,
    STATE_NAMES,
    STATUS_NAMES,
    foreign_status,
    other_source,
    unknown_id,
)
from tests.controller.fuzz_frames import msg as _msg
from tests.controller.fuzz_frames import with_id as _with_id
from tests.hil.vcan_rig import LOCKSTEP_CFG, Rig

pytestmark = pytest.mark.vcan

RUNS = ((7, False), (22, True))  # (seed, kernel receive filters)
RECOVER = 20  # watchdog.recover_cycles (the daemon's default, set explicitly below)
TAIL = RECOVER + 10  # clean states after the fuzz
ANSWER_WAIT_S = 60.0  # liveness only: UML on a loaded host can stall for seconds
SPEED = 15.0
PCODEC = PreviewCodec(CODEC)
# bus.filter_pgns: the kernel admits these PGNs (EDP, DP, PF, PS) from any priority and
# source, extended frames only (docs/daemon.md)
FILTER_PGNS = {CODEC.layouts[n].pgn for n in (*INPUT_NAMES, dbm.COMMAND_MESSAGE)}


# ------------------------------------------------------------------------- reference model
@dataclass
class Model:
    """What the daemon must make of each frame, from the specification (module docstring).
    ``filters``: the daemon's kernel receive filters are on (bus.filter_pgns)."""

    filters: bool = False
    last: dict[str, int] = field(default_factory=dict)  # P11: last accepted counter per message
    pending: dict[str, tuple] = field(default_factory=dict)  # cycle: (counter, state number)
    ppending: dict[str, int] = field(default_factory=dict)  # preview profile being assembled
    last_seq: int | None = None
    good_hi: int = 0  # clean states since the last bad input (upper bound: bursts)
    counts: collections.Counter = field(default_factory=collections.Counter)
    states: int = 0
    unanswered: int = 0

    def degrade(self, kind: str, counted: bool = True) -> None:
        """Bad input: a frame fault or a state's (``counted``: in input_faults too)."""
        if counted:
            self.counts["input_faults", kind] += 1
        self.counts["watchdog", kind] += 1
        self.good_hi = 0

    def p11(self, name: str, counter: int) -> E2EStatus:
        if counter >= COUNTER_MODULUS:  # invalid counter: rejected before the history
            self.last.pop(name, None)
            return E2EStatus.WRONG_SEQUENCE
        prev = self.last.get(name)
        self.last[name] = counter  # also resyncs after WRONG_SEQUENCE
        if prev is None:
            return E2EStatus.OK
        d = (counter - prev) % COUNTER_MODULUS
        return (E2EStatus.REPEATED if d == 0 else E2EStatus.OK if d <= 3
                else E2EStatus.WRONG_SEQUENCE)

    def frame(self, m: can.Message, src: int | None = None, oor: bool = False,
              implausible: bool = False):
        """One frame (``src``: the state number of the cycle it was made from); returns the
        complete state (state number, answerable, ACTIVE allowed) it makes, if any."""
        if self.filters and not (m.is_extended_id and (m.arbitration_id >> 8) & 0x3FFFF
                                 in FILTER_PGNS):
            self.counts["filtered"] += 1  # never reaches the daemon
            return None
        lay, status, _ = CODEC.classify(m)
        name = lay.name if lay is not None else "UNKNOWN"
        if status is E2EStatus.WRONG_SEQUENCE:  # counter 15: rejected, history dropped
            self.last.pop(name, None)
        if status is None:
            assert lay is not None and name in INPUT_NAMES, name
            status = self.p11(name, m.data[1] & 0x0F)
            if status in (E2EStatus.OK,) and oor:
                status = E2EStatus.OUT_OF_RANGE
        if status == E2EStatus.UNKNOWN_ID:
            self.counts["unknown_frames"] += 1
            return None
        if status == E2EStatus.WRONG_SOURCE and name in STATUS_NAMES:
            self.counts["foreign_status"] += 1  # counted, not an input fault
            return None
        assert name in INPUT_NAMES, (name, hex(m.arbitration_id))
        usable = status == E2EStatus.OK
        counter = m.data[1] & 0x0F if usable else None
        if name in PREVIEW_NAMES:
            if not usable:
                self.counts["preview", "bad_frame"] += 1
                return None
            if self.ppending and (next(iter(self.ppending.values())) != counter
                                  or name in self.ppending):
                self.counts["preview", "partial"] += 1
                self.ppending.clear()
            self.ppending[name] = counter
            if len(self.ppending) == len(PREVIEW_NAMES):
                self.ppending.clear()
                self.counts["preview", "profiles"] += 1
            return None
        if not usable:
            self.degrade(FRAME_FAULT[status])
            return None
        assert counter is not None
        if self.pending and next(iter(self.pending.values()))[0] != counter:
            self.degrade("timeout")  # the cycle given up: reported as a receiver timeout
            self.pending.clear()
        self.pending[name] = (counter, src)
        if len(self.pending) < len(STATE_NAMES):
            return None
        srcs = {c[1] for c in self.pending.values()}
        self.pending.clear()
        assert len(srcs) == 1 and None not in srcs, f"the script mixed cycles {srcs}"
        k = srcs.pop()
        self.states += 1
        kinds = ["out_of_range"] if implausible else []
        if self.last_seq is not None:
            d = (counter - self.last_seq) % SEQ_MODULUS
            assert d != 0, "the script made a repeated state: its answer would depend on timing"
            if d != 1:
                kinds.append("missing")
        self.last_seq = counter
        for kind in kinds:  # the watchdog's, on the state: in its counts only (missing)
            self.degrade(kind, counted=kind == "out_of_range")
        if implausible:
            self.unanswered += 1
            return k, False, False
        self.good_hi += not kinds
        return k, True, self.good_hi >= RECOVER


@dataclass
class Step:
    frames: list[can.Message]
    answers: list[tuple[int, int, bool, np.ndarray]]  # (seq64, wire seq, ACTIVE allowed, v)
    burst: int = 0
    parts: list[tuple] = field(default_factory=list)  # (frame, source state, model flags)


class Script:
    """The fuzz script of one seed, with the model's expectations filled in. Every part of a
    step is (frame, state number of the cycle it comes from or None, model flags)."""

    def __init__(self, seed: int, n_steps: int, filters: bool = False) -> None:
        self.rng = rng = np.random.default_rng(seed)
        self.model = Model(filters=filters)
        self.k = 0  # next state number (seq64)
        self.p = 0  # next preview profile number
        self.sent_cycles: dict[int, list[can.Message]] = {}
        self.steps: list[Step] = []
        flips = [(i, b) for i in range(len(INPUT_NAMES)) for b in range(64)]
        dlcs = [(i, n) for i in range(len(INPUT_NAMES)) for n in range(8)]
        self.flips = [flips[j] for j in rng.permutation(len(flips))]
        self.dlcs = [dlcs[j] for j in rng.permutation(len(dlcs))]
        self.bursts_extra = 0
        self.active_seqs: list[int] = []
        self.nan_seqs: list[int] = []
        kinds = ("valid", "flip", "dlc", "ids", "jump", "repeat", "replay", "oor",
                 "implausible", "burst", "preview", "preview_bad", "quiet")
        weights = np.array([3, 6, 3, 3, 2, 2, 2, 1, 1, 1, 2, 2, 1], dtype=float)
        for _ in range(n_steps):
            kind = kinds[rng.choice(len(kinds), p=weights / weights.sum())]
            getattr(self, f"_{kind}")()
        while self.flips or self.dlcs:  # every flip and every DLC at least once
            if self.flips:
                self._flip()
            else:
                self._dlc()
        for _ in range(TAIL):
            self._valid()

    # -- building blocks ----------------------------------------------------------------
    @staticmethod
    def encode(k: int, x: np.ndarray | None = None) -> list[can.Message]:
        return CODEC.encode_state(TruckStateFrame(seq=k, x=smooth_state(k) if x is None else x,
                                                  speed=SPEED))

    def new_cycle(self, x: np.ndarray | None = None) -> tuple[int, list[tuple]]:
        k = self.k
        self.k += 1
        frames = self.encode(k, x)
        self.sent_cycles[k] = frames
        return k, [(m, k, {}) for m in frames]

    def profile(self) -> list[tuple]:
        h = np.round(self.rng.uniform(-0.1, 0.1, (2, 11)), 3)
        frames = PCODEC.encode(RoadPreview(t=0.0, ds=0.5, heights=h, valid=True), self.p, 0.01)
        self.p += 1
        return [(m, None, {}) for m in frames]

    def step(self, parts: list[tuple], burst: int = 0) -> None:
        frames, answers = [], []
        for m, src, flags in parts:
            frames.append(m)
            res = self.model.frame(m, src, **flags)
            if res is not None and res[1]:
                k, _, allowed = res
                x = CODEC.quantize_state(TruckStateFrame(seq=k, x=smooth_state(k),
                                                         speed=SPEED)).x
                answers.append((k, k % SEQ_MODULUS, allowed, x[DEFL_RATE]))
        self.steps.append(Step(frames, answers, burst, parts))

    def _around(self, inject: list[can.Message], at: int | None = None) -> None:
        """A valid cycle with frames injected at position ``at`` of it (default: before one of
        its first four frames, so before the cycle completes)."""
        _, parts = self.new_cycle()
        j = int(self.rng.integers(0, 4)) if at is None else at
        self.step([*parts[:j], *((m, None, {}) for m in inject), *parts[j:]])

    def _input_frames(self) -> list[can.Message]:
        """The five state frames of the next cycle and the four of the next profile."""
        prof = PCODEC.encode(RoadPreview(t=0.0, ds=0.5, heights=np.zeros((2, 11)), valid=True),
                             self.p, 0.01)
        return self.encode(self.k) + prof

    # -- step kinds ---------------------------------------------------------------------
    def _valid(self) -> None:
        self.step(self.new_cycle()[1])

    def _quiet(self) -> None:
        for _ in range(int(self.rng.integers(RECOVER + 2, RECOVER + 8))):
            self._valid()
        # states answered ACTIVE by now: the solver is made to answer active or NaN forces
        self.active_seqs.append(self.k - 2)
        self.nan_seqs.append(self.k - 1)

    def _flip(self) -> None:
        frames = self._input_frames()
        inject = []
        for _ in range(min(int(self.rng.integers(1, 4)), len(self.flips))):
            i, b = self.flips.pop()
            data = bytearray(frames[i].data)
            data[b // 8] ^= 1 << (b % 8)
            inject.append(_msg(frames[i].arbitration_id, data))
        self._around(inject)

    def _dlc(self) -> None:
        frames = self._input_frames()
        inject = []
        for _ in range(min(int(self.rng.integers(1, 4)), len(self.dlcs))):
            i, n = self.dlcs.pop()
            inject.append(_msg(frames[i].arbitration_id, frames[i].data[:n]))
        self._around(inject)

    def _ids(self) -> None:
        rng = self.rng
        payloads = self._input_frames()
        inject = []
        for _ in range(int(rng.integers(1, 5))):
            m = payloads[int(rng.integers(0, len(payloads)))]
            what = int(rng.integers(0, 5))
            if what == 0:  # a state or preview PGN from another source address
                base = INPUT_IDS[int(rng.integers(0, len(INPUT_IDS)))]
                inject.append(_with_id(m, other_source(rng, base)))
            elif what == 1:
                inject.append(_msg(unknown_id(rng), rng.integers(0, 256, 8, dtype=np.uint8)))
            elif what == 2:  # an 11-bit id
                inject.append(_msg(int(rng.integers(0, 0x800)),
                                   rng.integers(0, 256, 8, dtype=np.uint8), extended=False))
            elif what == 3:  # an unknown extended id with an input frame's payload
                inject.append(_with_id(m, unknown_id(rng)))
            else:  # a status PGN (DamperStatus, ControllerStatus) from another source
                inject.append(foreign_status(rng))
        k, parts = self.new_cycle()
        # a genuine frame again under another priority (J1939: same PGN and source = the same
        # message): a repeat of its alive counter
        j = int(rng.integers(0, 5))
        m = parts[j][0]
        prio = (int(rng.integers(0, 8)) << 26) | (m.arbitration_id & 0x03FFFFFF)
        parts.insert(j + 1, (_with_id(m, prio), k, {}))
        self.step([*((x, None, {}) for x in inject), *parts])

    def _jump(self) -> None:
        """A frame of one state message with its E2E counter moved by 1..14 or set to 15,
        anywhere in a cycle (the cycle may then be lost: the model says)."""
        rng = self.rng
        i = int(rng.integers(0, 5))
        m = self.encode(self.k)[i]
        c = 15 if rng.random() < 0.2 else (self.k + int(rng.integers(1, 15))) % COUNTER_MODULUS
        data = bytearray(m.data)
        data[1] = (data[1] & 0xF0) | c
        data[0] = p11_crc(CODEC.layouts[STATE_NAMES[i]].data_id, data)
        k, parts = self.new_cycle()
        j = int(rng.integers(0, 6))
        # a usable jumped frame carries this cycle's values: part of cycle k for the model
        parts.insert(j, (_msg(m.arbitration_id, data), k, {}))
        self.step(parts)

    def _repeat(self) -> None:
        """Duplicates of genuine frames right after them, or the whole cycle again."""
        k, parts = self.new_cycle()
        if self.rng.random() < 0.5:
            j = int(self.rng.integers(0, 5))
            parts.insert(j + 1, parts[j])
            self.step(parts)
        else:
            self.step([*parts, *parts])

    def _replay(self) -> None:
        """An old cycle again (a stale sequence number, 4..14 steps back in the counter)."""
        k, parts = self.new_cycle()
        old = [j for j in self.sent_cycles if 1 <= k - j <= 11]
        if old:
            j = old[int(self.rng.integers(0, len(old)))]
            parts += [(m, j, {}) for m in self.sent_cycles[j]]
        self.step(parts)

    def _oor(self) -> None:
        """One frame of a cycle replaced by one with a raw value outside the DBC range."""
        k, parts = self.new_cycle()
        i = int(self.rng.integers(0, 5))
        lay = CODEC.layouts[STATE_NAMES[i]]
        g = CODEC.groups[lay.name]
        vals = g.unpack_one(parts[i][0].data)
        s = int(self.rng.integers(0, len(vals)))
        _, mask, sign, _, scale, off = g.py_unpack[s]
        raw = -sign if sign and self.rng.random() < 0.5 else (sign - 1 if sign else mask)
        vals[s] = raw * scale + off
        assert g.out_of_range_one(vals), (lay.name, s)
        bad = _msg(parts[i][0].arbitration_id, g.pack_one(vals, k % COUNTER_MODULUS))
        parts[i] = (bad, k, {"oor": True})
        self.step(parts)

    def _implausible(self) -> None:
        """A state inside the DBC ranges but faster than plausibility.velocity_max."""
        x = smooth_state(self.k)
        x[DEFL_RATE.start + int(self.rng.integers(0, 4))] = 3.1 * self.rng.choice([-1.0, 1.0])
        _, parts = self.new_cycle(x)
        self.step([(m, k, {"implausible": True}) for m, k, _ in parts])

    def _burst(self) -> None:
        n = int(self.rng.integers(2, 9))
        parts: list[tuple] = []
        for _ in range(n):
            parts += self.new_cycle()[1]
        self.bursts_extra += n - 1
        self.step(parts, burst=n)

    def _preview(self) -> None:
        _, parts = self.new_cycle()
        prof = self.profile()
        parts += prof
        if self.rng.random() < 0.3:
            parts.append(prof[int(self.rng.integers(0, 4))])  # a repeat: a bad frame
        self.step(parts)

    def _preview_bad(self) -> None:
        rng = self.rng
        prof = [m for m, _, _ in self.profile()]
        what = int(rng.integers(0, 3))
        if what == 0:  # a partial profile (given up when the next one begins)
            inject = prof[:int(rng.integers(1, 4))]
        elif what == 1:  # from another source address
            sa = int(rng.integers(0, 256))
            sa ^= int(sa == dbm.SA_PREVIEW)
            inject = [_with_id(m, (m.arbitration_id & ~0xFF) | sa) for m in prof]
        else:  # counter 15 in one frame, then the profile
            j = int(rng.integers(0, 4))
            data = bytearray(prof[j].data)
            data[1] |= 0x0F
            data[0] = p11_crc(CODEC.layouts[PREVIEW_NAMES[j]].data_id, data)
            inject = [_msg(prof[j].arbitration_id, data), *prof]
        self._around(inject)


# ------------------------------------------------------------------------------ the run
def _cfg(script: Script) -> dict:
    cfg = json.loads(json.dumps(LOCKSTEP_CFG))
    cfg["watchdog"]["recover_cycles"] = RECOVER
    # the daemon waits up to 10 s for its solver per state (lockstep): no deadline fallback
    cfg["testing"]["lockstep_solve_wait"] = 10.0
    cfg["testing"]["active_seqs"] = script.active_seqs
    cfg["testing"]["nan_seqs"] = script.nan_seqs
    return cfg


def _is_cmd(m: can.Message) -> bool:
    return m.arbitration_id == dbm.ID_COMMAND and m.is_extended_id


class Peer:
    """The test's end of vcan0: sends the script, collects every command."""

    def __init__(self, channel: str) -> None:
        self.bus = open_bus("socketcan", channel)
        self.commands: list = []  # (t, DamperCommand)
        self.answers: dict[int, list] = collections.defaultdict(list)  # seq64 -> commands
        self.unmatched: list = []

    def read(self, timeout: float) -> can.Message | None:
        m = self.bus.recv(timeout)
        if m is not None and _is_cmd(m):
            self.commands.append((float(m.timestamp), CODEC.decode_command(m)))
        return m

    def run_step(self, step: Step, daemon) -> None:
        """Send one step; wait for the answer to its last answerable state (if any) while
        the daemon process lives."""
        for m in step.frames:
            self.bus.send(m, timeout=1.0)
        if not step.answers:
            return
        want = {seq: k for k, seq, _, _ in step.answers}
        last = step.answers[-1][0]
        t_end = time.monotonic() + ANSWER_WAIT_S
        while last not in self.answers:
            assert daemon.poll() is None, f"the daemon died (exit {daemon.returncode})"
            assert time.monotonic() < t_end, f"state {last} not answered in {ANSWER_WAIT_S} s"
            n = len(self.commands)
            if self.read(0.5) is None or len(self.commands) == n:
                continue
            cmd = self.commands[-1][1]
            if cmd.mode.name in FAILSAFE_REQUESTS:
                continue
            if cmd.seq in want:
                self.answers[want[cmd.seq]].append(cmd)
            else:
                self.unmatched.append((step.answers, cmd))


@pytest.mark.parametrize("seed,filters", RUNS,
                         ids=[f"seed{s}-{'filtered' if f else 'unfiltered'}" for s, f in RUNS])
def test_daemon_process_survives_seeded_fuzz(vcan0, tmp_path, seed, filters):
    """One seed; ``filters``: the daemon with its kernel receive filters (bus.filter_pgns,
    as on the rig) or without (it then sees and counts every foreign frame)."""
    script = Script(seed, n_steps=220, filters=filters)
    model = script.model
    rig = Rig(tmp_path, vcan0)
    peer = Peer(vcan0)
    try:
        d = rig.start_daemon("skyhook", config=_cfg(script), filters=filters)
        t0 = time.monotonic()
        for step in script.steps:
            try:
                peer.run_step(step, d)
            except AssertionError as exc:
                err = (rig.tmp / "daemon.err").read_text(errors="replace")[-3000:]
                raise AssertionError(f"{exc}; daemon stderr: {err}") from exc
            assert d.poll() is None, (rig.tmp / "daemon.err").read_text()[-3000:]
        t_fuzz = time.monotonic() - t0
        summary = rig.stop_daemon()
        code = d.returncode
        while peer.read(0.5) is not None:  # the SHUTDOWN frame and anything before it
            pass
    finally:
        peer.bus.shutdown()
        rig.close()
    err = (rig.tmp / "daemon.err").read_text(errors="replace")
    n_frames = sum(len(s.frames) for s in script.steps)
    print(f"seed {seed}: {len(script.steps)} steps, {n_frames} frames "
          f"({model.counts['filtered']} outside the filters), {model.states} states, "
          f"{len(peer.commands)} commands in {t_fuzz:.1f} s")

    # -- alive, clean exit ------------------------------------------------------------------
    assert code == 0, err[-3000:]
    assert "Traceback" not in err and '"crash"' not in err, err[-3000:]
    assert peer.commands and peer.commands[-1][1].mode.name == "SHUTDOWN"

    # -- every command passive; fail-safe frames zero; no early ACTIVE ----------------------
    region = PassivityRegion.from_params(PARAMS.dampers)
    tally = RecordTally(force_tolerance())
    allowed = {k: (ok, v) for s in script.steps for k, _, ok, v in s.answers}
    early = []
    for _, cmd in peer.commands:
        if cmd.mode.name in FAILSAFE_REQUESTS:
            assert not np.any(cmd.forces), (cmd.mode.name, cmd.forces)
            continue
    for k, cmds in peer.answers.items():
        ok, v = allowed[k]
        for cmd in cmds:
            margin = float(np.min(region.margin(v, cmd.forces)))
            tally.add(Record(t_bus=0.0, mode=cmd.mode.name, state_seq=cmd.seq, state_n=k,
                             margin=margin, forces=cmd.forces, v_state=v))
            if cmd.mode.name == "ACTIVE" and not ok:
                early.append(k)
    s = tally.summary(len(allowed))
    assert s["non_passive"] == 0, s["violations"]
    assert not early, f"ACTIVE within {RECOVER} states of bad input: {early[:10]}"
    # -- one answer per answerable state, nothing else ------------------------------------
    assert not peer.unmatched, peer.unmatched[:5]
    assert {k for k, c in peer.answers.items() if len(c) != 1} == set()
    assert set(peer.answers) == set(allowed)

    # -- the daemon's counters against the model -------------------------------------------
    exp_faults = {key[1]: n for key, n in model.counts.items()
                  if isinstance(key, tuple) and key[0] == "input_faults"}
    got_faults = dict(summary["input_faults"])
    stale = got_faults.pop("stale", 0)
    assert got_faults == exp_faults
    exp_wd = {key[1]: n for key, n in model.counts.items()
              if isinstance(key, tuple) and key[0] == "watchdog"}
    got_wd = dict(summary["watchdog_faults"])
    assert got_wd.pop("stale", 0) == stale
    assert got_wd.pop("timeout", 0) >= exp_wd.pop("timeout", 0)  # + FAILSAFE episodes
    assert got_wd == exp_wd
    # stale: only burst states superseded by a newer one of the same read (or, after a
    # machine stall of over a second, older than max_state_age); every one answered
    assert stale == summary["stale_skipped"] == summary["stale_answered"]
    assert summary["stale_superseded"] <= script.bursts_extra
    assert summary["unknown_frames"] == model.counts["unknown_frames"]
    assert summary["own_id_frames"] == 0 and summary["tx_blocked"] == 0
    assert summary["foreign_status_frames"] == model.counts["foreign_status"]
    assert summary["states"] == model.states
    assert summary["unanswered_states"] == model.unanswered
    n_answers = sum(v for m, v in summary["commands"].items() if m not in FAILSAFE_REQUESTS)
    assert n_answers == len(allowed)
    assert summary["safety_rejections"], "the injected active/NaN demands were never checked"
    pv = summary["preview"]
    assert pv.get("bad_frame", 0) == model.counts["preview", "bad_frame"]
    assert pv.get("internal_error", 0) == 0 and pv.get("bad_header", 0) == 0
    lost = model.counts["preview", "profiles"] - pv.get("profiles", 0)
    extra_partial = pv.get("partial", 0) - model.counts["preview", "partial"]
    assert 0 <= lost and 0 <= extra_partial and lost <= extra_partial + 1, (pv, model.counts)

    # -- recovery: after the fuzz, ACTIVE again once recover_cycles clean states are in -----
    tail = [k for k, _, _, _ in (a for st in script.steps[-TAIL:] for a in st.answers)]
    modes = [peer.answers[k][0].mode.name for k in tail]
    assert all(m == "ACTIVE" for m in modes[RECOVER:]), modes
    assert summary["mode"] == "ACTIVE"

