"""The closed-loop rig: plant node + controller daemon (+ recorder) on one CAN channel.

``DaemonThread`` runs the daemon's ControlLoop in a thread of this process (its solver in its
own process as always); ``run_rig`` runs the plant node against it with a recorder on the same
channel and audits the recorded frames (``RigRun``); ``timing_from`` and ``demo_ok`` read a
run's timing and verdict. Used by ``truck-hil demo`` (hil/commands/demo.py), the soak and the
fault tests.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from dataclasses import dataclass, field, replace
from typing import Any

import can

from controller.realtime import PLANT_PRIORITY, RECORDER_PRIORITY
from dbc.timing import THESIS_TIMING
from hil.sched import sched_fifo_while


class _SeveredBus:
    """Stands in for the daemon's bus after a simulated kill: nothing reaches the wire."""

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        raise can.CanError("daemon killed")

    def recv(self, timeout: float | None = None) -> None:
        time.sleep(min(timeout or 0.0, 0.01))
        return None

    def shutdown(self) -> None:
        pass


class DaemonThread:
    """The controller daemon's ControlLoop on its own bus object, in a thread of this process.

    ``overrides``: daemon config sections (controller/daemon/config.py) on top of the defaults;
    bus, observability (no metrics port, no systemd) and log level are set here.
    """

    def __init__(self, interface: str, channel: str, controller: str = "passive",
                 params_path: str | None = None, overrides: dict[str, dict] | None = None,
                 log_level: str = "error") -> None:
        from controller.daemon.config import load_config
        from controller.daemon.logs import JsonLog
        from controller.daemon.main import make_wire, worker_spec
        from controller.daemon.worker import SolverWorker
        from plant.params import load_params

        o: dict[str, dict] = {k: dict(v) for k, v in (overrides or {}).items()}
        o.setdefault("bus", {}).update({"interface": interface, "channel": channel})
        o.setdefault("controller", {}).setdefault("name", controller)
        if params_path:
            o["controller"].setdefault("params", params_path)
        obs = o.setdefault("observability", {})
        obs.setdefault("metrics_port", 0)
        obs.setdefault("systemd_notify", False)
        obs.setdefault("log_level", log_level)
        self.cfg = cfg = load_config(None, o)
        self.params = load_params(cfg.controller.params)
        self.log = JsonLog(cfg.observability.log_level)
        self.wire = make_wire(cfg, self.params)  # states, or sensors + estimator
        self.worker = SolverWorker(worker_spec(cfg))
        self.bus: can.BusABC | None = None
        self.loop: Any = None
        self.thread: threading.Thread | None = None
        self.summary: dict[str, Any] = {}
        self.error: BaseException | None = None
        self.records: list[dict] = []  # one per command the loop sent (on_command)
        self.skips: list[dict] = []  # one per state the loop skipped as stale (on_skip)

    def start(self, wait: float = 120.0) -> None:
        """Start the solver process (blocks until it is warmed up), then the loop thread."""
        from controller.daemon.loop import ControlLoop
        from dbc.bus import open_bus

        self.worker.start(wait=wait)
        cfg = self.cfg
        self.bus = open_bus(cfg.bus.interface, cfg.bus.channel)
        self.loop = ControlLoop(cfg, self.bus, self.wire, self.worker, self.params, self.log)
        self.loop.on_command = lambda msg, rec: self.records.append(rec)
        self.loop.on_skip = self.skips.append

        def run() -> None:
            try:
                self.summary = self.loop.run()
            except BaseException as exc:  # noqa: BLE001 - reported by stop()
                self.error = exc

        self.thread = threading.Thread(target=run, name="controller-daemon", daemon=True)
        self.thread.start()
        time.sleep(0.05)

    def kill(self) -> None:
        """Simulated SIGKILL: from now on the daemon puts nothing on the bus (no SHUTDOWN
        frame either) and its loop ends; the real SIGKILL test is in the HIL suite."""
        if self.loop is None:
            return
        self.loop.bus = _SeveredBus()
        self.loop.request_stop("killed")

    def stop(self, timeout: float = 10.0) -> dict[str, Any]:
        if self.loop is not None:
            self.loop.request_stop("demo finished")
        if self.thread is not None:
            self.thread.join(timeout)
        if self.bus is not None:
            self.bus.shutdown()
            self.bus = None
        self.worker.stop()
        self.log.close()
        if self.error is not None:
            raise RuntimeError(f"controller daemon crashed: {self.error!r}") from self.error
        return self.summary


def unanswered_skips(skips: list[dict]) -> int:
    """States the daemon skipped (stale or superseded) and left without any command."""
    return sum(1 for s in skips if not s.get("answered"))


def demo_ok(audit: dict[str, Any], daemon_skipped: int,
            plant_audit: dict[str, Any] | None = None) -> bool:
    """The run's verdict: the log audit is clean, except for states the daemon itself counted
    as skipped and left unanswered (``daemon_skipped``: picked up too late to answer within
    the alias window; the damper ECU's command timeout covers the gap) - any other unanswered
    state fails. ``plant_audit``: the plant node's audit at the true damper velocity, for a
    plant that sends sensor frames (the log then holds no velocity): no command may be active
    at the damper; commands outside the true region are the damper's to saturate (counted)."""
    if plant_audit is not None and plant_audit.get("non_passive_active", 0):
        return False
    if audit["ok"]:
        return True
    rest = [v for v in audit["violations"] if not v.endswith("state(s) without an answer")]
    return not rest and audit["unanswered_states"] <= daemon_skipped


@dataclass
class RigRun:
    """Everything one closed-loop bus run produced."""

    node: Any  # hil.plant_node.NodeResult
    messages: list[can.Message]
    daemon: dict[str, Any]
    audit: Any  # hil.audit.AuditResult
    wall_s: float
    extra: dict[str, Any] = field(default_factory=dict)


ANSWER_WAIT_S = 0.003  # s the demo's plant node waits for a state's answer (NodeConfig)
# realtime (controller.realtime's ladder): the demo's recorder thread below the daemon; the
# plant node's thread above the daemon loop and its solver, as in `truck-hil soak --rt`: the
# emulated truck keeps real time first
RECORDER_RT_PRIORITY = RECORDER_PRIORITY
PLANT_RT_PRIORITY = PLANT_PRIORITY
# The real-time in-process rig's loop timing: the thesis's (dbc.timing.THESIS_TIMING) whatever
# the default. Plant node, daemon loop and recorder share one process and its GIL, so the
# daemon's own latency is that of three threads, which exceeded a faster timing's 1.5 ms send
# time (measured: docs/hil.md). The daemon designs its MPC for this delay.
SHARED_PROCESS_TIMING = THESIS_TIMING.section()


def _rig_overrides(clock: str, daemon_overrides: dict[str, dict] | None,
                   fifo: bool) -> dict[str, dict]:
    """The demo daemon's config overrides for the plant's ``clock`` over the caller's
    ``daemon_overrides`` (which win); ``fifo``: SCHED_FIFO asked for."""
    overrides = {k: dict(v) for k, v in (daemon_overrides or {}).items()}
    if clock == "realtime":
        # Plant node, daemon loop and recorder share one process and its GIL here, so the loop
        # can pick a state up several ms late on a loaded machine. Answer states up to 45 ms
        # old (as the soak does; + the deadline stays below ALIAS_CYCLES periods, where
        # the 4-bit state_seq would alias): the damper ECU applies a late answer at its next
        # instant or holds, instead of the daemon leaving the cycle unanswered
        # (timing.max_state_age).
        timing = overrides.setdefault("timing", {})
        timing.setdefault("max_state_age", 0.045)
        for key, value in SHARED_PROCESS_TIMING.items():
            timing.setdefault(key, value)
    if clock == "lockstep":
        # Simulated time runs faster than the wall clock: the daemon's arrival-interval checks
        # see states closer together than Ts, which they accept; its lateness check is relaxed
        # so a slow machine does not make it degrade (the plant waits for every answer).
        overrides.setdefault("watchdog", {}).setdefault("late_after", 0.5)
        overrides["watchdog"].setdefault("state_timeout", 2.0)
        # No newer state comes before this one is answered, so an answer cannot alias onto a
        # newer state's 4-bit sequence number: the daemon may answer however late it picks
        # the state up (a loaded machine), as the offline run does.
        overrides.setdefault("testing", {}).setdefault("lockstep_plant", True)
        overrides.setdefault("timing", {}).setdefault("max_state_age", 1.0)
        # With lockstep_plant the daemon also waits for its solver (testing.lockstep_solve_wait)
        # instead of the wall-clock deadline: its answers then depend on the states only.
    if fifo:
        overrides.setdefault("realtime", {}).setdefault("sched_fifo", True)
    return overrides


def run_rig(params, excitation, *, interface: str = "virtual", channel: str | None = None,
            controller: str = "passive", clock: str = "realtime",
            daemon_overrides: dict[str, dict] | None = None, node_config=None,
            kill_at: float | None = None, params_path: str | None = None,
            realtime: bool = False) -> RigRun:
    """Run plant node + daemon (+ recorder) on one channel. ``kill_at``: wall s after the plant
    starts at which the daemon is killed (simulated SIGKILL). ``realtime``: SCHED_FIFO where
    permitted, as the daemon has it (its loop and its solver process: controller.realtime's
    LOOP_PRIORITY, SOLVER_PRIORITY), the plant node's thread above them
    (:data:`PLANT_RT_PRIORITY`; restored after the run) and the recorder's thread below
    (:data:`RECORDER_RT_PRIORITY`: it shares the GIL with both).
    ``RigRun.extra["realtime"]`` says what was granted.

    In lockstep the daemon's arrival-interval checks are relaxed and its solver is waited for
    (see below): its answers depend on the states only and the bus run reproduces the offline
    run within the wire quantisation."""
    import os

    from dbc.bus import open_bus
    from hil.candump import BusRecorder
    from hil.plant_node import NodeConfig, PlantNode

    if channel is None:
        channel = f"truck-hil-demo-{os.getpid()}-{time.monotonic_ns()}"
    cfg = node_config or NodeConfig(clock=clock)
    rt: dict[str, Any] = {"asked": bool(realtime and clock == "realtime")}
    overrides = _rig_overrides(clock, daemon_overrides, rt["asked"])
    if "actuation_delay" in overrides.get("timing", {}):  # the plant applies at the same delay
        cfg = replace(cfg, tau_c=overrides["timing"]["actuation_delay"])
    daemon = DaemonThread(interface, channel, controller, params_path, overrides)
    # the soak's recorder, frames kept in memory; real time: FIFO below the daemon (it shares
    # the GIL with plant and daemon, so ordinary load must not preempt it while it holds it)
    recorder = BusRecorder(interface, channel,
                           rt_priority=RECORDER_RT_PRIORITY if rt["asked"] else 0)
    plant_bus = open_bus(interface, channel)
    old_switch = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)  # three threads share the GIL: hand it over quickly
    timer: threading.Timer | None = None
    try:
        daemon.start()
        node = PlantNode(params, excitation, plant_bus, cfg)
        if kill_at is not None:
            timer = threading.Timer(cfg.start_delay + kill_at, daemon.kill)
            timer.start()
        with sched_fifo_while(PLANT_RT_PRIORITY) if rt["asked"] else \
                contextlib.nullcontext(False) as plant_fifo:
            rt["plant_sched_fifo"] = plant_fifo
            t0 = time.monotonic()
            result = node.run()
            wall = time.monotonic() - t0
    finally:
        if timer is not None:
            timer.cancel()
        sys.setswitchinterval(old_switch)
        try:
            summary = daemon.stop()
        finally:
            recorder.stop()
            messages = recorder.messages
            plant_bus.shutdown()
    audit = _audit_run(messages, params, clock, cfg)
    rt["daemon_sched_fifo"] = bool((summary or {}).get("sched_fifo"))
    return RigRun(node=result, messages=messages, daemon=summary, audit=audit, wall_s=wall,
                  extra={"daemon_records": daemon.records, "daemon_skips": daemon.skips,
                         "channel": channel, "realtime": rt})


def _audit_run(messages: list[can.Message], params, clock: str, cfg):
    """The log audit of a run's frames, matched within the window its ``clock`` allows
    (hil.audit.clock_window)."""
    from hil.audit import audit_messages, clock_window
    from plant.damper_region import PassivityRegion

    window = clock_window(clock, cfg.period, cfg.lockstep_wait)
    return audit_messages(messages, PassivityRegion.from_params(params.dampers),
                          **window._asdict())


def timing_from(run: RigRun) -> dict[str, Any]:
    """Timing statistics: from the bus timestamps (audit) and as the daemon measured them."""
    d = run.daemon or {}
    return {
        "latency_ms": run.audit.summary["latency_ms"],
        "period_ms": run.audit.summary["period_ms"],
        "source": "bus timestamps of the recorded frames (state completed -> command)",
        "daemon": {k: d.get(k) for k in ("latency", "period", "solve", "roundtrip")},
        "deadline_ms": d.get("deadline_ms"),
        "deadline_misses": d.get("deadline_misses"),
        "plant_overruns": run.node.summary.get("overruns"),
        "plant_state_send_lateness_ms": run.node.summary.get("state_send_lateness_ms"),
        "plant_max_lateness_ms": run.node.summary.get("max_lateness_ms"),
        "wall_s": run.wall_s,
    }
