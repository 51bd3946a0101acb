"""Running a soak: ``run_soak`` starts the rig (daemon, plant, recorder, optional fault
injector and solver killer) as OS processes or in this process, then audits and judges."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

# The python-can recorder of the rig (any interface, any log format): one class for the soak
# and the demo (hil/candump.py; stdlib-only at import).
from hil.candump import BusRecorder as PythonRecorder
from hil.candump import parse_summary as parse_recorder_summary
from hil.soak.config import (
    ESTIMATORS,
    EXIT_OK,
    EXIT_PROCESS,
    EXIT_VIOLATION,
    FAULTS_RT_PRIORITY,
    SoakConfig,
    SoakError,
)
from hil.soak.log_audit import ActiveAfter, audit_soak_log
from hil.soak.plant import run_plant
from hil.soak.probes import MemorySampler, SolverKiller, memory_report
from hil.soak.verdict import (
    alias_check,
    cpu_budget,
    sensor_fault_report,
    solver_ready,
    unanswered_causes,
    unanswered_stalls,
    verdict,
)

# The daemon's config in a socketcan soak (unless --config is given): kernel acceptance filters
# (not woken for DamperStatus), and states are answered up to 45 ms (9 cycles) after arrival
# (older than the 4 ms deadline: at once, with the passive deadline-miss fallback) instead of
# being skipped from 4 ms on: on a machine that stalls the rig for a few cycles (User-Mode
# Linux on a shared host) every state is still answered, and 9 cycles + the deadline stay
# below the ALIAS_CYCLES match window of the plant and the audit (dbc/sequence.py), beyond
# which the 4-bit sequence aliases.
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


def wait_for_frame(interface: str, channel: str, frame_id: int, timeout: float,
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
        code, rep = _run_inprocess(cfg, ctrl_channel, schedule, sensor_faults, log_path,
                                   interval, say)
    else:
        code, rep = _run_processes(cfg, ctrl_channel, schedule, sensor_faults, log_path,
                                   interval, say, workdir)
    if code not in (EXIT_OK, EXIT_VIOLATION):
        return code, rep
    say("auditing the bus log ...")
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
    return (EXIT_OK if rep["verdict"]["ok"] else EXIT_VIOLATION), rep


def _run_processes(cfg: SoakConfig, ctrl_channel: str, schedule, sensor_faults: list,
                   log_path: Path, interval: float, say,
                   workdir: Path) -> tuple[int, dict[str, Any]]:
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
        if cfg.estimator != "none":
            dargv += ["--estimator", cfg.estimator]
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
        if not wait_for_frame(cfg.interface, cfg.channel, dbm.ID_CONTROLLER_STATUS, 180.0,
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
        if cfg.estimator == "kalman":
            pargv += ["--outputs", "sensors"]
            if sensor_faults:
                pargv += ["--sensor-faults", str(cfg.faults)]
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


def _run_inprocess(cfg: SoakConfig, ctrl_channel: str, schedule, sensor_faults: list,
                   log_path: Path, interval: float, say) -> tuple[int, dict[str, Any]]:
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
    if cfg.estimator != "none":
        overrides["estimation"] = {"estimator": cfg.estimator}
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
                                     else "state", sensor_faults=sensor_faults)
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
