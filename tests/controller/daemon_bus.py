"""Harness for the daemon tests on python-can's in-process virtual bus.

``run_daemon`` starts a ControlLoop (solver worker process + loop thread) on a fresh virtual
channel, drives it with a ``StateSender`` (5 ms, smooth motion so every plausibility check
passes unless a test mutates frames) and returns what the sender saw on the bus.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import numpy as np

from controller.daemon.config import DaemonConfig, load_config
from controller.daemon.logs import JsonLog
from controller.daemon.loop import ControlLoop
from controller.daemon.main import worker_spec
from controller.daemon.wire import DbcWire
from controller.daemon.worker import Worker, make_worker
from dbc.bus import open_bus
from dbc.codec import Codec, TruckStateFrame
from dbc.database import ID_COMMAND, ID_CONTROLLER_STATUS
from plant.params import load_params
from plant.state import DEFL, DEFL_RATE

_channels = itertools.count()
PARAMS = load_params()
TS = 0.005
# command modes that answer no state (zero forces: "apply your own fail-safe law")
FAILSAFE_REQUESTS = ("FAILSAFE_NO_INPUT", "FAILSAFE_INVALID_INPUT", "SHUTDOWN")


def smooth_state(k: int) -> np.ndarray:
    """22-state with damper motion y = A sin(w t + phase), v = dy/dt (consistent)."""
    t = k * TS
    w = 2 * np.pi * np.array([1.3, 1.7, 2.9, 3.1])
    ph = np.array([0.0, 1.0, 2.0, 3.0])
    x = np.zeros(22)
    x[DEFL] = 0.03 * np.sin(w * t + ph)
    x[DEFL_RATE] = 0.03 * w * np.cos(w * t + ph)
    return x


@dataclass
class Seen:
    states: list[tuple[int, float, np.ndarray]] = field(default_factory=list)  # k, t, v (quant)
    commands: list[tuple[float, object]] = field(default_factory=list)  # t, DamperCommand
    status: list[tuple[float, object]] = field(default_factory=list)
    records: list[dict] = field(default_factory=list)  # loop's per-command hook
    skipped: list[dict] = field(default_factory=list)  # loop's stale-state hook
    max_state_age: float = 0.004  # s, the loop's effective timing.max_state_age
    sent_done: dict[int, float] = field(default_factory=dict)  # k -> after its last frame
    # s from send() returning to the frame being readable by the loop: 0 on the in-process
    # virtual bus; on SocketCAN vcan delivers from a softirq, which User-Mode Linux may run
    # later (a frame "sent" is not yet in the receiver's queue)
    delivery_margin: float = 0.0


class StateSender:
    """Sends n states at 5 ms (absolute schedule) and records every frame it receives.

    ``mutate(k, frames) -> frames | None`` may change, drop (None) or extend the five frames of
    state k; ``skip(k)`` True sends nothing for k (stream stopped)."""

    def __init__(self, channel: str, n: int, mutate: Callable | None = None,
                 skip: Callable[[int], bool] | None = None, interface: str = "virtual") -> None:
        self.bus = can.Bus(interface=interface, channel=channel)
        sock = getattr(self.bus, "socket", None)
        if sock is not None:  # SocketCAN: room for a second of traffic if this thread stalls
            import socket

            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.codec = Codec()
        self.n, self.mutate, self.skip = n, mutate, skip
        self.seen = Seen()

    def run(self) -> Seen:
        t0 = time.monotonic() + 0.02
        for k in range(self.n):
            t_k = t0 + k * TS
            self._recv_until(t_k)
            if self.skip is not None and self.skip(k):
                continue
            frame = TruckStateFrame(seq=k, x=smooth_state(k), speed=20.0)
            msgs = self.codec.encode_state(frame)
            q = self.codec.quantize_state(frame)
            if self.mutate is not None:
                msgs = self.mutate(k, msgs)
            t_send = time.monotonic()
            for m in msgs or []:
                self.bus.send(m)
            self.seen.sent_done[k] = time.monotonic()
            self.seen.states.append((k, t_send, q.x[DEFL_RATE].copy()))
        self._recv_until(time.monotonic() + 0.03)
        return self.seen

    def finish(self) -> Seen:
        """Read what the daemon sent while stopping (the SHUTDOWN frame), close the bus."""
        self._recv_until(time.monotonic() + 0.02)
        self.bus.shutdown()
        return self.seen

    def _recv_until(self, t_end: float) -> None:
        while True:
            remaining = t_end - time.monotonic()
            if remaining <= 0:
                return
            msg = self.bus.recv(remaining)
            if msg is None:
                continue
            now = time.monotonic()
            if msg.arbitration_id == ID_COMMAND:
                self.seen.commands.append((now, self.codec.decode_command(msg)))
            elif msg.arbitration_id == ID_CONTROLLER_STATUS:
                self.seen.status.append((now, self.codec.decode_controller_status(msg)))


def make_config(channel: str, timing: dict | None = None, interface: str = "virtual",
                notify: bool = False, **testing):
    overrides = {
        "timing": dict(timing or {}),
        "bus": {"interface": interface, "channel": channel},
        "controller": {"name": testing.pop("controller", "hard"),
                       "executor": testing.pop("executor", "auto")},
        "observability": {"metrics_port": 0, "systemd_notify": notify},
        "realtime": {"gc_freeze": False},
        # Relaxed lateness by default: the tests share a loaded 2-core machine, and a state
        # sent late by the test's own sender thread is not what most tests are about.
        "watchdog": {"recover_cycles": testing.pop("recover_cycles", 10),
                     "late_after": testing.pop("late_after", 0.1),
                     "state_timeout": testing.pop("state_timeout", 0.3)},
        "testing": {"factory": testing.pop("factory",
                                           "tests.controller.daemon_helpers:make"), **testing},
    }
    return load_config(None, overrides)


def run_daemon(n: int, mutate=None, skip=None, inject_extra: Callable | None = None,
               timing: dict | None = None, interface: str = "virtual",
               channel: str | None = None, notify: bool = False,
               **testing) -> tuple[Seen, dict, ControlLoop]:
    """``interface``/``channel``: the virtual bus on a fresh channel by default; the vcan tests
    pass ``socketcan``/``vcan0`` (daemon and sender on separate kernel sockets)."""
    channel = channel or f"daemon-test-{next(_channels)}"
    cfg = make_config(channel, timing, interface, notify, **testing)
    wire = DbcWire()
    log = JsonLog("error")
    bus = open_bus(interface, channel)  # the daemon's own factory: RawCanBus on socketcan
    worker = make_worker(cfg, worker_spec(cfg))
    worker.start(wait=60)
    loop = ControlLoop(cfg, bus, wire, worker, PARAMS, log)
    records: list[dict] = []
    loop.on_command = lambda msg, rec: records.append(rec)
    skipped: list[dict] = []
    loop.on_skip = skipped.append
    result: dict = {}
    th = threading.Thread(target=lambda: result.update(loop.run()), daemon=True)
    th.start()
    time.sleep(0.05)
    sender = StateSender(channel, n, mutate, skip, interface)
    if inject_extra is not None:
        inject_extra(sender)
    seen = sender.run()
    # let a lagging daemon (loaded machine, User-Mode Linux) work off its queue before stopping
    last, t_quiet = -1, time.monotonic()
    t_give_up = t_quiet + 20.0
    while time.monotonic() - t_quiet < 0.3 and time.monotonic() < t_give_up:
        n_now = loop.stats.states + loop.stats.input_faults.total()
        if n_now != last:
            last, t_quiet = n_now, time.monotonic()
        sender._recv_until(time.monotonic() + 0.05)
    loop.request_stop("test")
    th.join(10)
    assert not th.is_alive(), "daemon loop did not stop"
    seen = sender.finish()
    bus.shutdown()
    log.close()
    seen.records = records
    seen.skipped = skipped
    seen.max_state_age = loop.max_state_age
    # SocketCAN delivers to the receiving socket from a softirq; inside User-Mode Linux that
    # softirq can run well after send() returned (CI, 2026-12-12: states 129-130 not yet
    # readable 5-10 ms after they were sent). Three periods stay far below the 15 periods at
    # which an answer to an older state could alias onto a newer one via the 4-bit state_seq.
    seen.delivery_margin = 0.0 if interface == "virtual" else 0.015
    return seen, result, loop


def match_commands(seen: Seen) -> dict[int, tuple[float, object]]:
    """Join each state-answering command on the bus to the state it answers.

    The k-th command frame on the bus is the k-th the loop reported (same order on the virtual
    bus). The state it answers is identified by the decoded damper velocities the loop used
    (unique per state of ``smooth_state``), independently of the daemon's sequence counting;
    the command's ``state_seq`` must be that state's number mod 15, the state must have been
    sent before the command, the forces must be those reported, no state answered twice."""
    cmds = [(t, c) for t, c in seen.commands
            if c.mode.name not in FAILSAFE_REQUESTS]
    # a frame the kernel refused (full device queue: the loop counts a tx error and a missed
    # deadline) is not on the bus; every one it put there must have reached the listener
    sent = [r for r in seen.records if r.get("sent", True)]
    assert len(cmds) == len(sent), (f"{len(cmds)} command frames seen, {len(sent)} sent by the "
                                    f"loop ({len(seen.records) - len(sent)} refused by the bus)")
    by_v = {v.tobytes(): (k, ts) for k, ts, v in seen.states}
    out: dict[int, tuple[float, object]] = {}
    for (t, cmd), rec in zip(cmds, sent, strict=True):
        key = np.asarray(rec["v"], dtype=float).tobytes()
        assert key in by_v, f"command answers a state that was never sent: v={rec['v']}"
        k, ts = by_v[key]
        assert cmd.seq == k % 15, (cmd.seq, k)
        assert ts <= t, f"command for state {k} before the state"
        assert np.array_equal(cmd.forces, rec["forces"]), (cmd.forces, rec["forces"])
        assert k not in out, f"state {k} answered twice"
        out[k] = (t, cmd)
        rec["k"] = k
    for rec in seen.records:  # refused by the bus: its state, for the per-cycle checks
        if "k" not in rec:
            rec["k"] = by_v[np.asarray(rec["v"], dtype=float).tobytes()][0]
    for rec in seen.skipped:  # stale states the loop skipped: identified the same way
        k, _ = by_v[np.asarray(rec["v"], dtype=float).tobytes()]
        rec["k"] = k
        if not rec["answered"]:
            assert k not in out, f"state {k} reported skipped unanswered but answered"
            continue
        # answered at once with the passive fallback (timing.answer_skipped), never solved
        assert k in out, f"state {k} reported answered as skipped but no command on the bus"
        late = [r for r in seen.records if r.get("k") == k]
        assert len(late) == 1 and late[0]["reason"] in LATE_REASONS, late
        assert out[k][1].mode.name in ("FALLBACK_DEADLINE_MISS", "FAULT_LATCHED"), out[k]
        assert rec["newer"] < 13, rec  # fewer than 13 newer states read with it
    return out


# fallback reasons of a skipped state answered at once with the passive command
LATE_REASONS = ("superseded", "late_pickup")


def stale_skipped(seen: Seen) -> set[int]:
    """States the loop skipped as stale and left unanswered (call after match_commands)."""
    return {r["k"] for r in seen.skipped if not r["answered"]}


def late_answered(seen: Seen) -> set[int]:
    """States the loop skipped as stale and answered at once with a passive fallback."""
    return {r["k"] for r in seen.skipped if r["answered"]}


def feed_stepped(loop: ControlLoop, wire: DbcWire, listener: can.BusABC, n: int,
                 clock: list[float], period: float) -> list:
    """States 0..n-1 (hil.benchmarks.loop's) fed to ``loop`` one at a time, the simulated clock
    ``clock[0]`` one ``period`` on before each; the frames carry no bus timestamp, so only that
    clock dates them. Returns the DamperCommands ``listener`` then finds on the bus, decoded."""
    from hil.benchmarks.loop_states import synthetic_states

    for frames in synthetic_states(n, Codec()):
        clock[0] += period
        for m in frames:
            m.timestamp = 0.0
        loop.on_frames(list(frames), clock[0])
    cmds = []
    while (m := listener.recv(0.2)) is not None:
        if m.arbitration_id == wire.command_id:
            cmds.append(wire.codec.decode_command(m))
    return cmds


@dataclass
class SteppedLoop:
    """A ControlLoop on an in-process virtual channel and a simulated clock (see
    :func:`stepped_loop`); the caller shuts the buses and the worker down."""

    loop: ControlLoop
    cfg: DaemonConfig
    wire: DbcWire
    bus: can.BusABC
    listener: can.BusABC
    worker: Worker
    clock: list[float]


def stepped_loop(ch: str, controller: str, lockstep: bool = False,
                 extra: dict | None = None) -> SteppedLoop:
    """The inline ``controller`` in a ControlLoop on virtual channel ``ch`` whose clock is
    ``clock[0]`` (monotonic s, moved by the test), recovering after 3 clean states;
    ``lockstep``: a lockstep plant's settings; ``extra``: more config sections."""
    over: dict = {"bus": {"interface": "virtual", "channel": ch},
                  "controller": {"name": controller, "executor": "inline"},
                  "observability": {"metrics_port": 0, "systemd_notify": False},
                  "watchdog": {"recover_cycles": 3, "late_after": 0.5, "state_timeout": 1.0}}
    if lockstep:
        over["testing"] = {"lockstep_plant": True}
        over["timing"] = {"max_state_age": 1.0}
    over.update(extra or {})
    cfg = load_config(None, over)
    bus = can.Bus(interface="virtual", channel=ch)
    listener = can.Bus(interface="virtual", channel=ch)
    wire = DbcWire()
    worker = make_worker(cfg, worker_spec(cfg))
    worker.start()
    clock = [1000.0]
    loop = ControlLoop(cfg, bus, wire, worker, PARAMS, JsonLog("error"), clock=lambda: clock[0])
    return SteppedLoop(loop, cfg, wire, bus, listener, worker, clock)
