"""Daemon entry point shared by ``python -m controller`` and ``truck-hil controller``.

Exit codes:
  0  clean stop (SIGTERM/SIGINT or a testing limit); the last command sent was SHUTDOWN (passive)
  1  unexpected internal error (traceback in the log)
  2  invalid configuration or parameter file (the message names the file and key)
  3  the CAN bus could not be opened or used (interface, channel)
  4  the solver process could not be started (controller name, build error, start timeout)
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import traceback
from pathlib import Path

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_BUS, EXIT_WORKER = 0, 1, 2, 3, 4


def add_arguments(p: argparse.ArgumentParser) -> None:
    """Add the daemon's command-line options to ``p`` (most override one config key)."""
    p.add_argument("--config", help="daemon YAML (see controller/controller.example.yaml)")
    p.add_argument("--interface", help="override bus.interface (socketcan, virtual, ...)")
    p.add_argument("--channel", help="override bus.channel (vcan0, can0, ...)")
    p.add_argument("--bitrate", type=int, help="override bus.bitrate (bit/s)")
    p.add_argument("--bus-backend", choices=("raw", "python-can"),
                   help="override bus.backend (socketcan: raw AF_CAN socket or python-can)")
    p.add_argument("--controller", help="override controller.name (mpc, mpc-osqp, passive, ...)")
    p.add_argument("--design-params", help="override controller.design_params (YAML)")
    p.add_argument("--metrics-port", type=int, help="override observability.metrics_port")
    p.add_argument("--log-level", help="override observability.log_level")
    p.add_argument("--sched-fifo", action="store_true", default=None,
                   help="override realtime.sched_fifo = true")
    p.add_argument("--duration", type=float, help="stop after this many seconds "
                   "(testing.max_seconds)")
    p.add_argument("--summary-json", help="write the exit summary as JSON to this file")
    p.add_argument("--estimator", choices=("none", "kalman"),
                   help="override estimation.estimator (kalman: read the sensor frames and "
                        "estimate the state; the plant must run with --outputs sensors)")
    p.add_argument("--sensors", help="override estimation.sensors (sensor set YAML)")


# command-line option (argparse dest) -> the config section and key it overrides
CLI_OVERRIDES: tuple[tuple[str, str, str], ...] = (
    ("interface", "bus", "interface"), ("channel", "bus", "channel"),
    ("bitrate", "bus", "bitrate"), ("bus_backend", "bus", "backend"),
    ("controller", "controller", "name"), ("design_params", "controller", "design_params"),
    ("metrics_port", "observability", "metrics_port"),
    ("log_level", "observability", "log_level"),
    ("summary_json", "observability", "summary_json"),
    ("sched_fifo", "realtime", "sched_fifo"), ("duration", "testing", "max_seconds"),
    ("estimator", "estimation", "estimator"), ("sensors", "estimation", "sensors"),
)


def _overrides(args: argparse.Namespace) -> dict[str, dict]:
    """{section: {key: value}} of the options given (not None), by CLI_OVERRIDES."""
    o: dict[str, dict] = {}
    for dest, sec, key in CLI_OVERRIDES:
        val = getattr(args, dest, None)
        if val is not None:
            o.setdefault(sec, {})[key] = val
    return o


def _err(msg: str) -> None:
    print(f"truck-hil controller: {msg}", file=sys.stderr, flush=True)


def worker_spec(cfg):
    """The solver's WorkerSpec from the daemon's DaemonConfig ``cfg``.

    Under realtime.sched_fifo the solver's SCHED_FIFO priority is one below the loop's
    (controller.realtime.solver_priority), else None. With testing.inject_after_active the
    slow and blocking states are the loop's run-time picks (controller/daemon/injection.py,
    sent with each request), not the listed numbers.
    """
    from controller.daemon.worker import Injection, WorkerSpec
    from controller.realtime import solver_priority

    t = cfg.testing
    planned = bool(t.inject_after_active)
    inj = Injection(slow_seqs=() if planned else t.slow_seqs, slow_s=t.slow_s,
                    block_seqs=() if planned else t.block_seqs, block_s=t.block_s,
                    hold_gil=t.hold_gil, nan_seqs=t.nan_seqs, active_seqs=t.active_seqs)
    return WorkerSpec(controller=cfg.controller.name, params_path=cfg.controller.params,
                      design_params_path=cfg.controller.design_params, factory=t.factory,
                      injection=inj, cpu_affinity=cfg.realtime.worker_cpu_affinity or None,
                      sched_priority=(solver_priority(cfg.realtime.priority)
                                      if cfg.realtime.sched_fifo else None),
                      busy_poll=cfg.realtime.busy_poll, period=cfg.timing.period,
                      actuation_delay=cfg.timing.actuation_delay,
                      start_method=cfg.controller.worker_start)


def timing_mismatch(cfg, info: dict) -> str:
    """'' if the controller's design timing agrees with the daemon's, else why not.

    Time-triggered actuation (docs/daemon.md): the plant applies command n at
    t_n + timing.actuation_delay; a model-based controller must predict over that same delay
    (thesis Eq. 3.1, tau_c) and sample at timing.period (Ts).

    Args:
        cfg: the daemon's DaemonConfig.
        info: the controller's design timing (Worker.controller_info: ts, tau_c in s).
    """
    t = cfg.timing
    for key, name, value in (("tau_c", "timing.actuation_delay", t.actuation_delay),
                             ("ts", "timing.period", t.period)):
        if key in info and abs(info[key] - value) > 1e-9:
            return (f"{name} = {value:g} s but controller {cfg.controller.name!r} was designed "
                    f"with {key} = {info[key]:g} s; make them equal (the plant applies command n "
                    f"at t_n + actuation_delay, the controller predicts over tau_c)")
    return ""


def run(args: argparse.Namespace) -> int:
    """Run the daemon with the parsed options ``args`` (:func:`add_arguments`) until it stops.

    Returns:
        The exit code (module docstring).
    """
    from controller.daemon.config import ConfigError, load_config

    try:
        cfg = load_config(args.config, _overrides(args))
    except ConfigError as exc:
        _err(f"config error: {exc}")
        return EXIT_CONFIG
    from plant.params import ParamsError, load_params

    try:
        params = load_params(cfg.controller.params)
        if cfg.controller.design_params:
            load_params(cfg.controller.design_params)
    except ParamsError as exc:
        _err(f"config error: controller.params / design_params: {exc}")
        return EXIT_CONFIG
    try:
        wire = make_wire(cfg, params)
    except (OSError, ValueError) as exc:
        _err(f"config error: {exc}")
        return EXIT_CONFIG
    from controller.daemon.logs import JsonLog

    log = JsonLog(cfg.observability.log_level)
    wire.preview_log = log.emit  # ignored road preview frames: warnings in the JSON log
    try:
        return _run(cfg, params, wire, log)
    finally:
        log.close()


def make_wire(cfg, params):
    """The daemon's Wire: TruckState frames, or sensor frames through the estimator.

    estimation.estimator none: the TruckState frames; kalman: the sensor frames through the
    estimator (SensorWire).

    Args:
        cfg: the daemon's DaemonConfig.
        params: the truck (controller.params) the estimator's design model is built on.

    Raises:
        ValueError, OSError: naming the config key.
    """
    from controller.daemon.wire import DbcWire

    if cfg.estimation.estimator == "none":
        try:
            return DbcWire(cfg.bus.dbc)
        except (OSError, ValueError) as exc:
            raise type(exc)(f"bus.dbc: {exc}") from None
    from controller.daemon.sensor_wire import SensorWire
    from plant.sensors.params import load_sensors

    sensors = load_sensors(cfg.estimation.sensors)  # checked by the config already
    try:
        return SensorWire(params, sensors, period=cfg.timing.period,
                          actuation_delay=cfg.timing.actuation_delay, dbc_path=cfg.bus.dbc,
                          clocked=not cfg.testing.lockstep_plant)
    except (OSError, ValueError) as exc:
        raise type(exc)(f"estimation / bus.dbc: {exc}") from None


def _run(cfg, params, wire, log) -> int:
    from dbc.bus import BusConfigError, open_bus
    from dbc.database import BITRATE

    try:
        extra = {"can_filters": wire.receive_filters()} if cfg.bus.filter_pgns else {}
        bus = open_bus(cfg.bus.interface, cfg.bus.channel,
                       bitrate=cfg.bus.bitrate or BITRATE, fd=cfg.bus.fd,
                       backend=cfg.bus.backend, **extra)
    except BusConfigError as exc:
        _err(f"bus error: bus.interface={cfg.bus.interface!r} bus.channel={cfg.bus.channel!r}: "
             f"{exc}")
        return EXIT_BUS
    try:
        return _run_with_bus(cfg, params, wire, log, bus)
    finally:
        bus.shutdown()


def start_metrics(cfg, loop):
    """Serve /metrics of ``loop`` on observability.metrics_host:metrics_port (OSError if the
    port is taken); the server's thread runs at the loop's priority while the loop does
    (``helper_tids``: a scrape holding the GIL is never preempted by the solver). Returns the
    server."""
    from controller.daemon.metrics import start_http

    server, thread = start_http(loop.stats, cfg.observability.metrics_host,
                                cfg.observability.metrics_port)
    if thread.native_id is not None:
        loop.helper_tids.append(thread.native_id)
    return server


def _run_with_bus(cfg, params, wire, log, bus) -> int:
    import can

    from controller.daemon.loop import ControlLoop
    from controller.daemon.metrics import format_summary
    from controller.daemon.worker import WorkerError, make_worker

    try:  # the bus must be readable; drop whatever queued up before we were ready
        for _ in range(100_000):
            if bus.recv(0.0) is None:
                break
    except (can.CanError, OSError) as exc:
        _err(f"bus error: cannot read from {cfg.bus.interface}:{cfg.bus.channel}: {exc}")
        return EXIT_BUS
    worker = make_worker(cfg, worker_spec(cfg))
    try:
        worker.start(wait=cfg.timing.worker_start_timeout)
    except WorkerError as exc:
        _err(f"solver error: controller.name={cfg.controller.name!r}: {exc}")
        return EXIT_WORKER
    mismatch = timing_mismatch(cfg, worker.controller_info)
    if mismatch:
        worker.stop()
        _err(f"config error: {mismatch}")
        return EXIT_CONFIG
    loop = ControlLoop(cfg, bus, wire, worker, params, log)
    if cfg.observability.metrics_port:
        try:
            start_metrics(cfg, loop)
        except OSError as exc:
            worker.stop()
            _err(f"config error: observability.metrics_port={cfg.observability.metrics_port}: "
                 f"{exc}")
            return EXIT_CONFIG
    old = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        old[sig] = signal.signal(sig, lambda signum, frame: loop.request_stop(
            signal.Signals(signum).name))
    try:
        for _ in range(100_000):  # frames that queued while the solver started
            if bus.recv(0.0) is None:
                break
        summary = loop.run()
    except Exception:  # noqa: BLE001
        log.emit("error", "crash", traceback=traceback.format_exc())
        worker.kill()
        return EXIT_ERROR
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
    summary["exit_code"] = EXIT_OK
    print(format_summary(summary), flush=True)
    log.emit("info", "summary", **{k: v for k, v in summary.items()
                                   if k in ("states", "commands", "fallbacks", "deadline_misses",
                                            "mode", "stop_reason")})
    if cfg.observability.summary_json:
        Path(cfg.observability.summary_json).write_text(json.dumps(summary, indent=2,
                                                                   default=str))
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (None: sys.argv[1:]) and run the daemon; returns the exit code."""
    p = argparse.ArgumentParser(prog="python -m controller",
                                description="Semi-active suspension controller daemon (CAN).")
    add_arguments(p)
    return run(p.parse_args(argv))
