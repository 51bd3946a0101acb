"""Running a soak: ``run_soak`` starts the rig (daemon, plant, recorder, optional fault
injector and solver killer) as OS processes (hil/soak/processes.py) or in this process, then
audits the bus log and judges."""

from __future__ import annotations

import os
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from hil.candump import BusRecorder as PythonRecorder
from hil.soak.config import (
    ESTIMATORS,
    EXIT_OK,
    EXIT_VIOLATION,
    SoakConfig,
    SoakError,
)
from hil.soak.log_audit import ActiveAfter, audit_soak_log
from hil.soak.plant import run_plant
from hil.soak.probes import MemorySampler, memory_report
from hil.soak.processes import run_processes
from hil.soak.verdict import (
    alias_check,
    cpu_budget,
    sensor_fault_report,
    solver_ready,
    unanswered_causes,
    unanswered_stalls,
    verdict,
)


def split_schedule(cfg: SoakConfig) -> tuple[Any, list]:
    """The fault schedule's bus faults (a hil.faults.Schedule for the proxy; None without a
    schedule, or when it holds sensor faults only: no proxy then) and its sensor faults
    (applied by the plant to the readings; they need ``estimator`` kalman)."""
    if not cfg.faults:
        return None, []
    from hil.faults import SENSOR_FAULTS, Schedule, load_schedule

    sched = load_schedule(cfg.faults)
    sensor = [f for f in sched.faults if f.kind in SENSOR_FAULTS]
    if sensor and cfg.estimator != "kalman":
        raise SoakError(f"{cfg.faults}: sensor faults ({', '.join(f.kind for f in sensor)}) "
                        "act on the sensor frames: they need --estimator kalman")
    bus = tuple(f for f in sched.faults if f.kind not in SENSOR_FAULTS)
    return (Schedule(bus, sched.seed) if bus or not sensor else None), sensor


def controller_channel(cfg: SoakConfig, schedule) -> str:
    """The daemon's channel: the plant's, or with a fault proxy (``schedule``) the one behind
    it (``--controller-channel``, default vcan1 on socketcan, else CHANNEL-controller)."""
    if schedule is None:
        return cfg.channel
    return cfg.controller_channel or ("vcan1" if cfg.interface == "socketcan"
                                      else f"{cfg.channel}-controller")


def environment() -> dict[str, Any]:
    """The report's ``environment``: this machine, the vcan runner and Python."""
    return {"machine": os.uname().machine, "kernel": os.uname().release,
            "nodename": os.uname().nodename, "cpus": os.cpu_count(),
            "runner": os.environ.get("TRUCK_HIL_VCAN_RUNNER", "") or "host",
            "python": sys.version.split()[0]}


def run_soak(cfg: SoakConfig, progress=None) -> tuple[int, dict[str, Any]]:
    """Run the soak; returns (exit code, report)."""

    say = progress or (lambda text: None)
    if cfg.interface == "udp_multicast":
        raise SoakError("--interface udp_multicast is refused (it leaves the host)")
    workdir = Path(tempfile.mkdtemp(prefix="truck-hil-soak-"))
    log_path = Path(cfg.log) if cfg.log else workdir / "soak.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    if cfg.estimator not in ESTIMATORS:
        raise SoakError(f"--estimator must be one of {', '.join(ESTIMATORS)}, got "
                        f"{cfg.estimator!r}")
    schedule, sensor_faults = split_schedule(cfg)
    ctrl_channel = controller_channel(cfg, schedule)
    interval = cfg.memory_interval or max(1.0, min(10.0, cfg.duration / 30.0))
    t_start = time.time()
    env = environment()
    if cfg.interface == "virtual":
        code, rep = _run_inprocess(cfg, ctrl_channel, schedule, sensor_faults, log_path,
                                   interval, say)
    else:
        code, rep = run_processes(cfg, ctrl_channel, schedule, sensor_faults, log_path,
                                  interval, say, workdir)
    if code not in (EXIT_OK, EXIT_VIOLATION):
        return code, rep
    say("auditing the bus log ...")
    aud, resumed = _audit(cfg, rep, log_path, t_start, env)
    _judge(cfg, rep, aud, resumed, sensor_faults)
    return (EXIT_OK if rep["verdict"]["ok"] else EXIT_VIOLATION), rep


def _audit(cfg: SoakConfig, rep: dict[str, Any], log_path: Path, t_start: float,
           env: dict[str, Any]) -> tuple[Any, ActiveAfter]:
    """Audit the bus log into the report (run, config, log, frames, timing after warm-up);
    returns the audit and the first ACTIVE command after each sensor fault's window."""
    windows = (rep.get("plant") or {}).get("sensor_fault_windows") or []
    resumed = ActiveAfter([w["wall_last"] for w in windows])
    aud, warm_latency, warm_period = audit_soak_log(cfg, log_path, rep, resumed)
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
    return aud, resumed


def _judge(cfg: SoakConfig, rep: dict[str, Any], aud, resumed: ActiveAfter,
           sensor_faults: list) -> None:
    """The report's derived sections (hil/soak/verdict.py) and its verdict."""
    s = aud.summary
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
    if sensor_faults:
        rep["sensor_faults"] = sensor_fault_report(sensor_faults, rep.get("plant") or {}, d,
                                                   resumed.first)
    rep["cpu_budget"] = cpu_budget(rep.get("cpu_window") or {}, rep.get("plant") or {})
    rep["memory"] = memory_report(rep.pop("memory_samples", []), cfg.warmup,
                                  cfg.memory_limit_mb, solver_ready(rep))
    rep["verdict"] = verdict(rep)


def _daemon_overrides(cfg: SoakConfig) -> dict[str, dict]:
    """The in-process daemon's config sections: those of ``--config`` (timing, watchdog,
    plausibility, safety, controller), else the soak's timing (--actuation-delay, --deadline;
    by default the in-process rig's, hil.rig.SHARED_PROCESS_TIMING: plant, daemon loop and
    recorder share one GIL), and the estimator."""
    from hil.rig import SHARED_PROCESS_TIMING

    overrides: dict[str, dict] = {"timing": inprocess_timing(cfg, SHARED_PROCESS_TIMING)}
    if cfg.daemon_config:
        from controller.daemon.config import load_config

        loaded = load_config(cfg.daemon_config)
        overrides = {k: {f: getattr(getattr(loaded, k), f) for f in
                         getattr(loaded, k).__dataclass_fields__} for k in
                     ("timing", "watchdog", "plausibility", "safety", "controller")}
    if cfg.estimator != "none":
        overrides["estimation"] = {"estimator": cfg.estimator}
    return overrides


def inprocess_timing(cfg: SoakConfig, shared: dict[str, float]) -> dict[str, float]:
    """The in-process soak's loop timing: --actuation-delay / --deadline where given, the rest
    from ``shared`` (the in-process rig's)."""
    return {"actuation_delay": cfg.actuation_delay if cfg.actuation_delay is not None
            else shared["actuation_delay"],
            "deadline": cfg.deadline if cfg.deadline is not None else shared["deadline"]}


def _run_inprocess(cfg: SoakConfig, ctrl_channel: str, schedule, sensor_faults: list,
                   log_path: Path, interval: float, say) -> tuple[int, dict[str, Any]]:
    """The host-only quick soak: everything in this process on the in-process virtual bus."""
    from dbc.bus import open_bus
    from hil.faults import FaultInjector
    from hil.rig import DaemonThread

    rep: dict[str, Any] = {"process_errors": []}
    overrides = _daemon_overrides(cfg)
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
                                     ready=mem.start, slip_after=cfg.slip_after,
                                     outputs="sensors" if cfg.estimator == "kalman"
                                     else "state", sensor_faults=sensor_faults,
                                     tau_c=overrides["timing"]["actuation_delay"])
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
