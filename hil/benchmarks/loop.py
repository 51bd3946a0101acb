"""Daemon loop timing: state-to-command latency and command period, per controller, +/- SCHED_FIFO.

Runs the real control loop (ControlLoop, solver process, DBC codec, safety, watchdog) on
python-can's in-process virtual bus (or ``--interface socketcan --channel vcan0``) against a
state source that sends pre-encoded TruckState frames every 5 ms on an absolute schedule
(smooth damper motion, 0.03 m at 1.3-3.1 Hz, so the MPC sees moving states). Latency = command
on the bus minus the arrival of the state's first frame; period = between consecutive commands.
Latency is split into receive (first frame to the complete state picked up by the loop) and
cycle (from there to the command on the bus). Also reported: solver time in the worker,
request-to-answer round trip and its IPC overhead
(round trip minus solve), deadline misses and fallbacks. The passive controller is the baseline
of the same run (ratios), and so is the machine's floor (``--floor``, default on): the same
source and bus answered by a bare echo, without and with a solver-process round trip
(hil/benchmarks/wakeup_floor.py), which says how much of each case's latency is the machine's
wake-ups and syscalls and how much the daemon's own work. The source runs in the daemon's
process (virtual bus; ``--source process``: its own), at SCHED_FIFO priority + 1 in the FIFO
runs.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing as mp
import os
import select
import socket
import struct
import threading
import time

import can
import numpy as np

from controller.daemon.metrics import percentiles
from hil.benchmarks.loop_states import STATE_KINDS, state_frames, synthetic_states
from hil.sched import try_sched_fifo

_channels = itertools.count()


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seconds", type=float, default=10.0, help="run length per case (s)")
    p.add_argument("--controllers", default="mpc,passive",
                   help="comma-separated registry names (default mpc,passive)")
    p.add_argument("--fifo", choices=("both", "on", "off"), default="both",
                   help="SCHED_FIFO cases to run (default both)")
    p.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority of the loop")
    p.add_argument("--speculative", choices=("on", "off", "both"), default="on",
                   help="timing.speculative_request cases (default on)")
    p.add_argument("--executor", choices=("auto", "process", "thread", "inline", "both", "all"),
                   default="process",
                   help="controller.executor cases (both: process and thread; all: also "
                        "inline for the controllers that may run inline; default process, the "
                        "daemon's default)")
    p.add_argument("--source", choices=("thread", "process", "both"), default="thread",
                   help="state source: a thread of the daemon's process on --interface, or "
                        "its own process over a socket pair (default thread)")
    p.add_argument("--busy-poll", default="0",
                   help="comma-separated realtime.busy_poll values in s (default 0 = off)")
    p.add_argument("--interface", default="virtual", help="python-can interface")
    p.add_argument("--backend", choices=("raw", "python-can", "both"), default="both",
                   help="socketcan back end of the daemon's and the source's bus (dbc.bus."
                        "open_bus backend; both: side by side; other interfaces: python-can)")
    p.add_argument("--channel", default=None, help="channel (default: a fresh virtual one)")
    p.add_argument("--floor", choices=("on", "off"), default="on",
                   help="on: also the machine's floor on the same source and bus, a bare echo "
                        "without and with a solver-process round trip (hil/benchmarks/"
                        "wakeup_floor.py), and each case's latency against it (default on)")
    p.add_argument("--preview", choices=("off", "on", "both"), default="off",
                   help="on: the source also sends a road preview profile (RoadPreview1..4, "
                        "11 points per track) after every 40th state, 5 Hz as the plant node "
                        "does (default off)")
    p.add_argument("--states", choices=STATE_KINDS, default="synthetic",
                   help="the state stream (hil/benchmarks/loop_states.py): synthetic (30 mm "
                        "sinusoids, the solver busy every cycle) or road (the loaded truck on "
                        "the class-B random road, the states a daemon meets there) "
                        "(default synthetic)")
    p.add_argument("--timing", type=_timing_arg, default="default",
                   help="the loop's timing: default (dbc.timing.DEFAULT_TIMING), fast "
                        "(FAST_TIMING: tau_c 2.5 ms, deadline 2 ms, solver budget 1 ms), "
                        "both side by side, or TAU_C:DEADLINE[:BUDGET] in ms (e.g. 3.75:3:2; "
                        "budget default: the deadline less 1 ms) (default: default)")
    p.add_argument("--pin", choices=("off", "on", "both"), default="off",
                   help="on: the loop and its solver on the last CPU (realtime.cpu_affinity, "
                        "worker_cpu_affinity), the state source on the first (default off)")


FAST_TIME_BUDGET = 0.001  # s, the solver budget under FAST_TIMING (its send time is 1.5 ms)


def custom_timing(text: str) -> tuple[float, float, float]:
    """(tau_c, deadline, solver budget) in s of a ``TAU_C:DEADLINE[:BUDGET]`` timing in ms
    (budget default: the deadline less 1 ms); ValueError naming the value unless 0 < budget
    < deadline < tau_c <= the cycle (dbc/timing.py)."""
    from dbc.timing import CYCLE

    try:
        ms = [float(v) for v in text.split(":")]
    except ValueError:
        ms = []
    if len(ms) == 2:
        ms.append(ms[1] - 1.0)
    if len(ms) != 3 or not 0 < ms[2] < ms[1] < ms[0] <= CYCLE * 1e3:
        raise ValueError(f"bench loop: timing must be 'default', 'fast', 'both' or TAU_C:"
                         f"DEADLINE[:BUDGET] in ms with 0 < budget < deadline < tau_c <= "
                         f"{CYCLE * 1e3:g}, got {text!r}")
    return ms[0] * 1e-3, ms[1] * 1e-3, ms[2] * 1e-3


def _timing_arg(text: str) -> str:
    """argparse type of --timing: the text, once it names a timing."""
    if text not in ("default", "fast", "both"):
        try:
            custom_timing(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def timing_overrides(timing: str) -> dict[str, dict]:
    """The daemon config sections of ``timing`` ('default', 'fast' (dbc/timing.py) or
    TAU_C:DEADLINE[:BUDGET] in ms, :func:`custom_timing`)."""
    from dbc.timing import FAST_TIMING

    if timing == "default":
        return {}
    if timing == "fast":
        return {"timing": FAST_TIMING.section(),
                "controller": {"time_budget": FAST_TIME_BUDGET}}
    tau_c, deadline, budget = custom_timing(timing)
    return {"timing": {"actuation_delay": tau_c, "deadline": deadline},
            "controller": {"time_budget": budget}}


_FRAME = struct.Struct("<dIB?8s")  # send time (time.time), id, dlc, extended, data


class SocketPairBus(can.BusABC):
    """One end of an AF_UNIX SOCK_SEQPACKET socket pair as a python-can bus: one datagram per
    frame (a syscall each way, like SocketCAN), the timestamp the sender's time.time() (like
    the virtual bus and CLOCK_REALTIME kernel stamps). Lets the bench run its state source in
    another *process*, so it shares neither the GIL nor the loop's interpreter with the daemon
    (the host has no vcan; inside UML SocketCAN itself is used)."""

    def __init__(self, sock: socket.socket, **kwargs) -> None:
        super().__init__(channel="socketpair", **kwargs)
        self._sock = sock
        self._sock.setblocking(False)
        self.channel_info = "socketpair"

    def _recv_internal(self, timeout: float | None):
        try:
            data = self._sock.recv(64)
        except BlockingIOError:
            if timeout == 0.0:
                return None, False
            r, _, _ = select.select([self._sock], [], [], timeout)
            if not r:
                return None, False
            try:
                data = self._sock.recv(64)
            except OSError:
                return None, False
        except OSError:  # the source process has finished and closed its end
            return None, False
        if len(data) != _FRAME.size:  # the peer closed its end: nothing more will come
            if timeout:
                time.sleep(min(timeout, 0.01))  # (readable at EOF: do not spin on it)
            return None, False
        ts, ident, dlc, ext, payload = _FRAME.unpack(data)
        return can.Message(timestamp=ts, arbitration_id=ident, is_extended_id=ext, dlc=dlc,
                           data=payload[:dlc]), False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            self._sock.send(_FRAME.pack(time.time(), msg.arbitration_id, msg.dlc,
                                        msg.is_extended_id, bytes(msg.data)))
        except (BlockingIOError, OSError) as exc:
            raise can.CanOperationError(f"socketpair send failed: {exc}") from exc

    def fileno(self) -> int:
        return self._sock.fileno()

    def shutdown(self) -> None:
        super().shutdown()
        self._sock.close()


def pin_cpus() -> tuple[int, int] | None:
    """(source CPU, daemon CPU) for ``--pin``: the first and the last CPU this process may
    use, or None with fewer than two."""
    cpus = sorted(os.sched_getaffinity(0))
    return (cpus[0], cpus[-1]) if len(cpus) >= 2 else None


def _source_process(sock: socket.socket, n: int, fifo_priority: int | None, times,
                    ready, go, cpu: int | None = None,
                    preview: bool = False,
                    states: str = "synthetic") -> None:  # pragma: no cover - child
    """The state source in its own process: n states at 5 ms (absolute schedule from when
    ``go`` is set); times[3k..3k+2] = scheduled, first frame sent, last frame sent
    (CLOCK_MONOTONIC, the same in every process). ``cpu``: pin it there."""
    from dbc.codec import Codec

    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    if fifo_priority:
        try_sched_fifo(fifo_priority)
    frames = state_frames(states, n, Codec(), preview)
    bus = SocketPairBus(sock)
    ready.set()
    go.wait(60)
    t0 = time.monotonic() + 0.01
    for k, msgs in enumerate(frames):
        t_k = t0 + k * 0.005
        d = t_k - time.monotonic()
        if d > 0:
            time.sleep(d)
        times[3 * k], times[3 * k + 1] = t_k, time.monotonic()
        for m in msgs:
            bus.send(m)
        times[3 * k + 2] = time.monotonic()
        while bus.recv(0.0) is not None:  # the daemon's commands: read and dropped
            pass
    time.sleep(0.05)
    while bus.recv(0.0) is not None:
        pass
    bus.shutdown()


class _Source:
    """The state source of one case and the bus its answerer reads: ``thread`` sends from the
    calling thread (``drive``) on ``interface``; ``process`` from a process of its own over a
    socket pair (``_source_process``). ``sched``, ``first``, ``last``: per state, when it was
    due, its first and its last frame sent (CLOCK_MONOTONIC)."""

    def __init__(self, source: str, n: int, fifo: bool, priority: int,
                 cpus: tuple[int, int] | None, interface: str, channel: str,
                 backend: str, preview: bool = False, states: str = "synthetic") -> None:
        from dbc.bus import open_bus
        from dbc.codec import Codec

        self.n, self.fifo, self.priority, self.cpus = n, fifo, priority, cpus
        self.proc = None
        self.frames: list[list[can.Message]] = []
        self.last_id = synthetic_states(1, Codec())[0][-1].arbitration_id
        if source == "process":
            ctx = mp.get_context("spawn")
            a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
            self.bus: can.BusABC = SocketPairBus(a)
            self._times = ctx.Array("d", 3 * n, lock=False)
            ready, self._go = ctx.Event(), ctx.Event()
            self.proc = ctx.Process(target=_source_process, daemon=True, args=(
                b, n, min(priority + 1, 99) if fifo else None, self._times, ready, self._go,
                None if cpus is None else cpus[0], preview, states))
            self.proc.start()
            b.close()
            ready.wait(60)
        else:
            self.frames = state_frames(states, n, Codec(), preview)
            self.bus = open_bus(interface, channel, backend=backend)
            self._src = open_bus(interface, channel, backend=backend)
        self.sched = np.full(n, np.nan)
        self.first = np.full(n, np.nan)
        self.last = np.full(n, np.nan)

    def drive(self, seconds: float) -> None:
        """Send the n states at 5 ms (absolute schedule) after a 0.2 s settle, and return
        when they are out; a thread source runs in the calling thread, at the loop's
        SCHED_FIFO priority + 1 in the FIFO cases and on the first CPU when pinned."""
        src_fifo = False
        own_cpus = os.sched_getaffinity(0)
        if self.cpus is not None and self.proc is None:
            os.sched_setaffinity(0, {self.cpus[0]})  # this thread is the source
        if self.fifo and self.proc is None:
            src_fifo = try_sched_fifo(min(self.priority + 1, 99))
        try:
            time.sleep(0.2)
            if self.proc is not None:
                self._go.set()
                self.proc.join(seconds + 30)
                tt = np.frombuffer(self._times, dtype=float).reshape(self.n, 3)
                self.sched[:], self.first[:], self.last[:] = tt[:, 0], tt[:, 1], tt[:, 2]
            t0 = time.monotonic() + 0.01
            for k, msgs in enumerate(self.frames):
                t_k = t0 + k * 0.005
                d = t_k - time.monotonic()
                if d > 0:
                    time.sleep(d)
                self.sched[k], self.first[k] = t_k, time.monotonic()
                for m in msgs:
                    self._src.send(m)
                self.last[k] = time.monotonic()
                while self._src.recv(0.0) is not None:
                    pass
            time.sleep(0.05)
        finally:
            if src_fifo:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            if self.cpus is not None and self.proc is None:
                os.sched_setaffinity(0, own_cpus)

    def close(self) -> None:
        if self.proc is None:
            self._src.shutdown()
        elif self.proc.is_alive():
            self.proc.kill()
        self.bus.shutdown()


def _transport(source: str, interface: str, backend: str, cpus) -> dict:
    """A case's bus back end and pinning, as the report names them."""
    return {"backend": ("socketpair" if source == "process" else
                        backend if interface == "socketcan" else "python-can"),
            "pinned": None if cpus is None else {"source_cpu": cpus[0], "daemon_cpu": cpus[1]}}


def _pct(x) -> dict:
    """The daemon's percentile schema (ms) of times in s; {"n": 0} when empty."""
    return percentiles(x)


def run_case(controller: str, fifo: bool, seconds: float, priority: int, interface: str,
             channel: str | None, speculative: bool = True, executor: str = "process",
             source: str = "thread", busy_poll: float = 0.0, backend: str = "raw",
             pin: bool = False, preview: bool = False, timing: str = "default",
             states: str = "synthetic") -> dict:
    """One case. ``source`` thread: the state source is a thread of this process on
    ``interface`` (virtual: shares the daemon's GIL); process: its own process, connected
    to the daemon by a socket pair (SocketPairBus). ``backend``: socketcan back end of both
    buses (raw: dbc.rawcan.RawCanBus, python-can: SocketcanBus). ``pin``: source and daemon
    on CPUs of their own (``pin_cpus``; ignored with one CPU). ``timing``: timing_overrides.
    ``states``: the state stream (loop_states.state_frames)."""
    from controller.daemon.config import load_config
    from controller.daemon.logs import JsonLog
    from controller.daemon.loop import ControlLoop
    from controller.daemon.main import worker_spec
    from controller.daemon.wire import DbcWire
    from controller.daemon.worker import make_worker
    from plant.params import load_params

    ch = channel or f"bench-loop-{os.getpid()}-{next(_channels)}"
    cpus = pin_cpus() if pin else None
    rt: dict = {"sched_fifo": fifo, "priority": priority, "busy_poll": busy_poll}
    if cpus is not None:
        rt.update(cpu_affinity=[cpus[1]], worker_cpu_affinity=[cpus[1]])
    tm = timing_overrides(timing)
    cfg = load_config(None, {
        "bus": {"interface": interface, "channel": ch, "backend": backend},
        "controller": {"name": controller, "executor": executor, **tm.get("controller", {})},
        "realtime": rt,
        "timing": {"speculative_request": speculative, **tm.get("timing", {})},
        "observability": {"metrics_port": 0, "systemd_notify": False},
    })
    n = int(round(seconds / 0.005))
    log = JsonLog("error")
    src = _Source(source, n, fifo, priority, cpus, interface, ch, backend, preview, states)
    worker = make_worker(cfg, worker_spec(cfg))
    worker.start(wait=cfg.timing.worker_start_timeout)
    loop = ControlLoop(cfg, src.bus, DbcWire(), worker, load_params(), log)
    recs: list[tuple] = []
    loop.on_command = lambda msg, r: recs.append(
        (r["t_arrival"], r["t_sent"], r["solve"], r.get("roundtrip", np.nan), r["deadline"],
         r["t_start"], r["solve_cpu"], r["seq64"], r.get("t_drained", np.nan),
         r.get("t_request", np.nan), r.get("t_answer", np.nan), r["reason"]))
    summary: dict = {}
    th = threading.Thread(target=lambda: summary.update(loop.run()), daemon=True)
    th.start()
    try:
        src.drive(seconds)
    finally:
        loop.request_stop("bench")
        th.join(10)
        src.close()
        log.close()
    sched, first, last = src.sched, src.first, src.last
    arr = np.array([r[:11] for r in recs], dtype=float) if recs else np.zeros((0, 11))
    ks = arr[:, 7].astype(int)
    ok = (ks >= 0) & (ks < n)
    ks, sub = ks[ok], arr[ok]
    source_late = first - sched
    lat = arr[:, 1] - arr[:, 0]
    period = np.diff(arr[:, 1])
    reasons: dict[str, int] = {}
    for r in recs:
        if r[-1]:
            reasons[r[-1]] = reasons.get(r[-1], 0) + 1
    # deadline fallbacks: how far before (<0) or after (>0) the deadline they were on the bus
    fb = np.array([r[1] - r[4] for r in recs if r[-1] == "deadline"])
    return {
        "controller": controller, "sched_fifo_requested": fifo, "speculative": speculative,
        "timing": timing, "actuation_delay_ms": cfg.timing.actuation_delay * 1e3,
        "states": states,
        "executor": summary.get("executor", executor), "source": source, "preview": preview,
        "preview_counts": summary.get("preview", {}),
        **_transport(source, interface, backend, cpus), "busy_poll_ms": busy_poll * 1e3,
        "affinity": summary.get("affinity"),
        "sched_fifo": bool(summary.get("sched_fifo")), "cycles": len(recs), "states_sent": n,
        "latency": _pct(lat), "period": _pct(period), "solve": _pct(arr[:, 2]),
        # the floor's definition (source's first frame sent -> command on the bus), to compare
        "latency_from_source": _pct(sub[:, 1] - first[ks]),
        # cycles that asked the solver and got its answer in time (degraded cycles answer
        # passive without asking and are faster: a loaded run would look better than it is)
        "latency_solved": _pct(lat[np.isfinite(arr[:, 2])]),
        # latency = receive (first frame -> state complete and picked up) + cycle (-> sent)
        "receive": _pct(arr[:, 5] - arr[:, 0]), "cycle": _pct(arr[:, 1] - arr[:, 5]),
        "roundtrip": _pct(arr[:, 3]), "ipc_overhead": _pct(arr[:, 3] - arr[:, 2]),
        "solve_cpu": _pct(arr[:, 6]),
        # receive = source burst (first -> last of the 5 frames sent by the bench's own thread)
        # + pickup (last frame sent -> the loop starts the cycle)
        "source_burst": _pct(last[ks] - first[ks]), "pickup": _pct(sub[:, 5] - last[ks]),
        # pickup = read (last frame sent -> the loop has read the bus queue: wake-up + recv)
        # + decode (-> the complete state handed to the cycle: codec receiver, E2E checks)
        "pickup_read": _pct(sub[:, 8] - last[ks]), "decode": _pct(sub[:, 5] - sub[:, 8]),
        # cycle = pre (-> request to the solver) + roundtrip (-> answer) + post (-> on the bus)
        "cycle_pre": _pct(arr[:, 9] - arr[:, 5]), "cycle_post": _pct(arr[:, 1] - arr[:, 10]),
        "source_late": _pct(source_late),
        "source_late_over_2_5ms": int(np.sum(source_late > 0.0025)),
        "stale_skipped": int(summary.get("stale_skipped", -1)),
        "deadline_misses": int(summary.get("deadline_misses", -1)),
        "over_deadline": int(np.sum(lat > cfg.timing.deadline)),
        "fallbacks": reasons, "deadline_ms": cfg.timing.deadline * 1e3,
        "deadline_fallback_vs_deadline_ms": (
            {"n": int(fb.size), "p50": float(np.median(fb) * 1e3),
             "max": float(fb.max() * 1e3)} if fb.size else {"n": 0}),
    }


def run_floor_case(pipe: bool, fifo: bool, seconds: float, priority: int, interface: str,
                   channel: str | None, source: str = "thread", backend: str = "raw",
                   pin: bool = False) -> dict:
    """The machine's floor for the same source and bus (hil/benchmarks/wakeup_floor.py): a
    bare echo answers each state's last frame (``pipe``: after a round trip to a child
    process, as the daemon's to its solver). Same keys as a daemon case where they apply."""
    from controller.daemon.config import TimingConfig
    from hil.benchmarks.wakeup_floor import Echo

    ch = channel or f"bench-floor-{os.getpid()}-{next(_channels)}"
    cpus = pin_cpus() if pin else None
    n = int(round(seconds / 0.005))
    src = _Source(source, n, fifo, priority, cpus, interface, ch, backend)
    echo = Echo(src.bus, n, src.last_id, pipe, priority if fifo else None,
                None if cpus is None else cpus[1])
    echo.start()
    try:
        src.drive(seconds)
    finally:
        echo.stop()
        src.close()
    ok = np.isfinite(echo.sent)
    lat = echo.sent - src.first
    deadline = TimingConfig().deadline  # the daemon's default, as in its cases
    return {
        "controller": "floor+pipe" if pipe else "floor", "sched_fifo_requested": fifo,
        "speculative": True, "executor": "echo", "source": source,
        **_transport(source, interface, backend, cpus), "busy_poll_ms": 0.0,
        "sched_fifo": echo.sched_fifo, "cycles": int(ok.sum()), "states_sent": n,
        "latency": _pct(lat), "latency_from_source": _pct(lat),
        "period": _pct(np.diff(echo.sent[ok])),
        "pickup": _pct(echo.got - src.last), "roundtrip": _pct(echo.roundtrip),
        "source_burst": _pct(src.last - src.first), "source_late": _pct(src.first - src.sched),
        "over_deadline": int(np.sum(lat[ok] > deadline)), "fallbacks": {},
        "deadline_ms": deadline * 1e3,
    }


def run(args: argparse.Namespace) -> dict:
    from controller.daemon.config import INLINE_CONTROLLERS

    names = [c.strip() for c in args.controllers.split(",") if c.strip()]
    fifos = {"both": (False, True), "on": (True,), "off": (False,)}[args.fifo]
    specs = {"both": (True, False), "on": (True,), "off": (False,)}[
        getattr(args, "speculative", "on")]
    ex_arg = getattr(args, "executor", "process")
    execs = {"both": ("process", "thread"), "all": ("process", "thread", "inline")}.get(
        ex_arg, (ex_arg,))
    src_arg = getattr(args, "source", "thread")
    sources = ("thread", "process") if src_arg == "both" else (src_arg,)
    polls = [float(v) for v in str(getattr(args, "busy_poll", "0")).split(",") if v.strip()]
    pins = {"both": (False, True), "on": (True,), "off": (False,)}[getattr(args, "pin", "off")]
    be_arg = getattr(args, "backend", "both")
    backends = (("raw", "python-can") if be_arg == "both" else (be_arg,)) \
        if args.interface == "socketcan" else ("python-can",)
    floor = getattr(args, "floor", "on") == "on"
    previews = {"both": (False, True), "on": (True,), "off": (False,)}[
        getattr(args, "preview", "off")]
    t_arg = getattr(args, "timing", "default")
    timings = ("default", "fast") if t_arg == "both" else (t_arg,)
    states = getattr(args, "states", "synthetic")
    cases = []
    for fifo in fifos:
        if floor:  # the machine's floor first, for every source / pinning / back end of the block
            for srck in sources:
                for pn in pins:
                    for be in (backends if srck == "thread" else backends[:1]):
                        for pipe in (False, True):
                            cases.append(run_floor_case(pipe, fifo, args.seconds,
                                                        args.priority, args.interface,
                                                        args.channel, srck, be, pn))
        for spec in specs:
            for name in names:
                for ex in execs:
                    if ex == "inline" and name not in INLINE_CONTROLLERS:
                        continue
                    for srck in sources:
                        for bp, pn in itertools.product(polls, pins):
                            for be, pv, tm in itertools.product(
                                    backends if srck == "thread" else backends[:1], previews,
                                    timings):
                                cases.append(run_case(name, fifo, args.seconds, args.priority,
                                                      args.interface, args.channel, spec, ex,
                                                      srck, bp, be, pn, pv, tm,
                                                      states))
    report = {"seconds": args.seconds, "interface": args.interface, "cases": cases,
              "machine": f"{os.cpu_count()} CPUs, {os.uname().sysname} {os.uname().release}",
              "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}
    def key(c):
        return (c["sched_fifo_requested"], c["speculative"], c["source"], c["busy_poll_ms"],
                c["backend"], bool(c.get("pinned")), c.get("preview", False),
                c.get("timing", "default"))

    def floor_key(c, pipe):
        return (c["sched_fifo_requested"], c["source"], c["backend"], bool(c.get("pinned")),
                pipe)

    base = {key(c): c for c in cases if c["controller"] == "passive"}
    floors = {floor_key(c, c["controller"] == "floor+pipe"): c for c in cases
              if c["executor"] == "echo"}
    for c in cases:
        if c["executor"] == "echo":
            continue
        b = base.get(key(c))
        if b and c is not b and b["latency"].get("p99_ms") and c["latency"].get("p99_ms"):
            c["latency_p99_vs_passive"] = c["latency"]["p99_ms"] / b["latency"]["p99_ms"]
        # against the floor of the same transport: with a solver process, the one with a pipe
        f = floors.get(floor_key(c, c["executor"] == "process"))
        mine = c.get("latency_from_source", {})
        if f and mine.get("n") and f["latency"].get("n"):
            c["floor"] = f["controller"]
            for q in ("p50", "p99"):
                c[f"latency_{q}_vs_floor"] = mine[f"{q}_ms"] / f["latency"][f"{q}_ms"]
            c["latency_p99_over_floor_ms"] = mine["p99_ms"] - f["latency"]["p99_ms"]
    return report


def format_report(r: dict) -> str:
    lines = [f"daemon loop timing, {r['seconds']:g} s per case on {r['interface']} "
             f"({r['machine']}, {r['date']}); fifo: SCHED_FIFO (den. = denied), +s: "
             "speculative request",
             f"{'controller':<10} {'fifo':<5} {'what':<19} {'p50':>8} {'p99':>8} {'p99.9':>8} "
             f"{'max':>8}  ms"]
    for c in r["cases"]:
        fifo = "yes" if c["sched_fifo"] else ("den." if c["sched_fifo_requested"] else "no")
        fifo += "+s" if c.get("speculative", True) else ""
        lines.append(f"{c['controller']:<10} {fifo:<5} executor {c.get('executor', '?')}, "
                     f"source {c.get('source', 'thread')}, busy poll "
                     f"{c.get('busy_poll_ms', 0):g} ms, bus back end {c.get('backend', '?')}"
                     + (f", pinned: source CPU {c['pinned']['source_cpu']}, daemon CPU "
                        f"{c['pinned']['daemon_cpu']}" if c.get("pinned") else "")
                     + (f", road preview 5 Hz ({c['preview_counts'].get('profiles', 0)} "
                        "profiles)" if c.get("preview") else "")
                     + (f", timing {c['timing']} (tau_c {c['actuation_delay_ms']:g} ms)"
                        if c.get("timing", "default") != "default" else "")
                     + (f", {c['states']} states" if c.get("states", "synthetic") != "synthetic"
                        else ""))
        for what in ("latency", "latency_from_source", "latency_solved", "receive",
                     "source_burst", "pickup",
                     "pickup_read", "decode", "cycle", "cycle_pre", "roundtrip", "cycle_post",
                     "period", "solve", "solve_cpu", "ipc_overhead", "source_late"):
            if what not in c:
                continue
            d = c[what]
            if not d.get("n"):
                continue
            lines.append(f"{c['controller']:<10} {fifo:<5} {what:<19} {d['p50_ms']:8.3f} "
                         f"{d['p99_ms']:8.3f} {d['p999_ms']:8.3f} {d['max_ms']:8.3f}")
        fb = ", ".join(f"{k}={v}" for k, v in sorted(c["fallbacks"].items())) or "none"
        extra = (f", p99 latency x{c['latency_p99_vs_passive']:.2f} vs passive"
                 if "latency_p99_vs_passive" in c else "")
        if "latency_p99_vs_floor" in c:
            extra += (f", latency from source x{c['latency_p50_vs_floor']:.2f} (p50) / "
                      f"x{c['latency_p99_vs_floor']:.2f} (p99) vs {c['floor']}, p99 "
                      f"{c['latency_p99_over_floor_ms']:+.3f} ms over it")
        lines.append(f"{'':<10} {'':<5} cycles {c['cycles']}/{c['states_sent']}, over the "
                     f"{c['deadline_ms']:g} ms deadline {c['over_deadline']}, fallbacks: {fb}"
                     f"{extra}")
        if "stale_skipped" in c:
            lines.append(f"{'':<10} {'':<5} stale states skipped {c['stale_skipped']}, source "
                         f"late > 2.5 ms (watchdog 'late' if the next is on time) "
                         f"{c['source_late_over_2_5ms']}")
        d = c.get("deadline_fallback_vs_deadline_ms", {})
        if d.get("n"):
            lines.append(f"{'':<10} {'':<5} deadline fallbacks on the bus vs the deadline: "
                         f"median {d['p50']:+.3f} ms, latest {d['max']:+.3f} ms (n={d['n']})")
    if len({c.get("backend") for c in r["cases"]}) > 1:
        lines.append("side by side: latency p50 / p99 / p99.9 / max ms (over the deadline), per "
                     "bus back end")
        rows: dict[tuple, dict[str, str]] = {}
        for c in r["cases"]:
            d = c["latency"]
            key = (c["controller"], "fifo" if c["sched_fifo"] else "no fifo", c.get("executor"),
                   c.get("source"), c.get("busy_poll_ms"))
            rows.setdefault(key, {})[c.get("backend", "?")] = (
                f"{d['p50_ms']:.2f} / {d['p99_ms']:.2f} / {d['p999_ms']:.2f} / "
                f"{d['max_ms']:.2f} ({c['over_deadline']})" if d.get("n") else "-")
        names = sorted({c.get("backend", "?") for c in r["cases"]})
        lines.append(f"{'case':<40} " + " ".join(f"{n:<34}" for n in names))
        for key, vals in rows.items():
            label = f"{key[0]} {key[1]} {key[2]} src {key[3]} bp {key[4]:g}"
            lines.append(f"{label:<40} " + " ".join(f"{vals.get(n, '-'):<34}" for n in names))
    return "\n".join(lines)
