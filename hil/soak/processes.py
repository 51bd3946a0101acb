"""The soak's rig as OS processes (any ``--interface`` but python-can's in-process ``virtual``):
the daemon, the fault proxy, the recorder and the plant node are started one after the other,
watched while the plant runs (memory, CPU, the solver killer), stopped in order, and their
summaries read into the report (:func:`run_processes`, one :class:`ProcessRig` per soak)."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import IO, Any

# The python-can recorder of the rig (any interface, any log format): one class for the soak
# and the demo (hil/candump.py; stdlib-only at import).
from hil.candump import BusRecorder as PythonRecorder
from hil.candump import parse_summary as parse_recorder_summary
from hil.soak.config import EXIT_OK, EXIT_PROCESS, FAULTS_RT_PRIORITY, SoakConfig
from hil.soak.probes import MemorySampler, SolverKiller

# The daemon's config in a socketcan soak (unless --config is given): kernel acceptance filters
# (not woken for DamperStatus), and states are answered up to 45 ms (9 cycles) after arrival
# (older than the deadline: at once, with the passive deadline-miss fallback) instead of
# being skipped from the deadline on: on a machine that stalls the rig for a few cycles (User-Mode
# Linux on a shared host) every state is still answered, and 9 cycles + the deadline stay
# below the ALIAS_CYCLES match window of the plant and the audit (dbc/sequence.py), beyond
# which the 4-bit sequence aliases.
DAEMON_SOCKETCAN: dict[str, dict[str, Any]] = {"bus": {"filter_pgns": True},
                                               "timing": {"max_state_age": 0.045}}


def daemon_yaml(cfg: SoakConfig) -> str:
    """The daemon config YAML the soak writes ('' when the daemon runs its defaults):
    DAEMON_SOCKETCAN on socketcan, with the ``timing`` keys the soak sets (--actuation-delay,
    --deadline) merged into its ``timing`` section."""
    import yaml

    doc: dict[str, dict[str, Any]] = ({k: dict(v) for k, v in DAEMON_SOCKETCAN.items()}
                                      if cfg.interface == "socketcan" else {})
    keys = {k: v for k, v in (("actuation_delay", cfg.actuation_delay),
                              ("deadline", cfg.deadline)) if v is not None}
    if keys:
        doc.setdefault("timing", {}).update(keys)
    return yaml.safe_dump(doc, sort_keys=False) if doc else ""


# glibc malloc: no heap trimming and no mmap for mid-sized arrays, so a process does not hand
# pages back and fault them in again every cycle (a page fault is dear inside UML).
MALLOC_ENV = {"MALLOC_TRIM_THRESHOLD_": str(512 << 20), "MALLOC_MMAP_THRESHOLD_": str(64 << 20),
              "MALLOC_TOP_PAD_": str(16 << 20)}
ERR_TAIL = 2000  # characters of a process's stderr quoted in a process error
DAEMON_UP_S = 180.0  # s the daemon may take to send its first ControllerStatus
OVERTIME_S = 120.0  # s past the duration the plant node may take to finish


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
                               + (workdir / "recorder.err").read_text()[-ERR_TAIL:])
        time.sleep(0.05)
    return p


def wait_for_frame(interface: str, channel: str, frame_id: int, timeout: float,
                    proc: subprocess.Popen | None = None) -> bool:
    """True once a frame ``frame_id`` is seen on the bus within ``timeout`` s; False on
    timeout or when ``proc`` exits first."""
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


class ProcessRig:
    """One soak's OS processes, one method per step. Each process's stderr goes to
    ``workdir/NAME.err``; what the steps find goes into ``rep`` (``process_errors``: what went
    wrong, quoting the process's stderr). :meth:`close` kills whatever still runs."""

    def __init__(self, cfg: SoakConfig, ctrl_channel: str, log_path: Path, workdir: Path,
                 say) -> None:
        self.cfg, self.ctrl_channel, self.log_path = cfg, ctrl_channel, log_path
        self.workdir, self.say = workdir, say
        self.cli = _cli()
        self.rep: dict[str, Any] = {"process_errors": []}
        self.procs: dict[str, subprocess.Popen] = {}
        self.err_files: dict[str, IO[bytes]] = {}
        self.recorder: PythonRecorder | None = None  # the python-can recorder, in this process
        # the summaries the processes write on exit, read into the report under these keys
        self.summaries = {"plant": workdir / "plant.json", "daemon": workdir / "daemon.json",
                          "injector": workdir / "faults.json"}

    def _err_tail(self, name: str) -> str:
        return (self.workdir / f"{name}.err").read_text()[-ERR_TAIL:]

    def _problem(self, text: str) -> None:
        self.rep["process_errors"].append(text)

    def spawn(self, name: str, argv: list[str]) -> subprocess.Popen:
        """Start ``argv`` as the rig's process ``name`` (stdout discarded, stderr kept)."""
        self.err_files[name] = open(self.workdir / f"{name}.err", "wb")  # noqa: SIM115
        p = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=self.err_files[name],
                             env=rig_env())
        self.procs[name] = p
        return p

    def daemon_argv(self) -> list[str]:
        """``truck-hil controller ...`` for the soak (writes the socketcan YAML if used)."""
        cfg = self.cfg
        argv = self.cli + ["controller", "--interface", cfg.interface, "--channel",
                           self.ctrl_channel, "--controller", cfg.controller, "--metrics-port",
                           "0", "--log-level", "warning", "--summary-json",
                           str(self.summaries["daemon"])]
        if cfg.daemon_config:
            argv += ["--config", cfg.daemon_config]
        elif text := daemon_yaml(cfg):
            # kernel acceptance filters: the daemon is not woken for DamperStatus frames
            dcfg = self.workdir / "daemon.yaml"
            dcfg.write_text(text)
            argv += ["--config", str(dcfg)]
        if cfg.rt:
            argv += ["--sched-fifo"]
        if cfg.estimator != "none":
            argv += ["--estimator", cfg.estimator]
        return argv

    def start_daemon(self) -> subprocess.Popen:
        cfg = self.cfg
        self.say(f"starting the daemon ({cfg.controller}) on {cfg.interface}:"
                 f"{self.ctrl_channel} ...")
        return self.spawn("daemon", self.daemon_argv())

    def start_faults(self) -> None:
        """The fault proxy between the plant's channel and the daemon's (``truck-hil faults``),
        on a copy of the schedule in ``workdir``."""
        import yaml

        cfg = self.cfg
        sched_file = self.workdir / "faults.yaml"
        sched_file.write_text(Path(cfg.faults).read_text() if cfg.faults else
                              yaml.safe_dump({"faults": []}))
        self.spawn("faults", self.cli + ["faults", "--interface", cfg.interface, "--plant-side",
                                         cfg.channel, "--controller-side", self.ctrl_channel,
                                         "--schedule", str(sched_file), "--stats-json",
                                         str(self.summaries["injector"])]
                   + (["--rt-priority", str(FAULTS_RT_PRIORITY)] if cfg.rt else []))

    def daemon_ready(self, daemon: subprocess.Popen) -> bool:
        """True once the daemon's ControllerStatus is on the plant's channel; else a process
        error (it exited or did not come up in time)."""
        from dbc import database as dbm

        cfg = self.cfg
        if wait_for_frame(cfg.interface, cfg.channel, dbm.ID_CONTROLLER_STATUS, DAEMON_UP_S,
                          daemon):
            return True
        self._problem(f"the daemon did not come up (no ControllerStatus frame on {cfg.channel}): "
                      + self._err_tail("daemon"))
        return False

    def start_recorder(self) -> None:
        """The lean raw-socket recorder for a candump .log on socketcan, else python-can's."""
        cfg = self.cfg
        if self.log_path.suffix == ".log" and cfg.interface == "socketcan":
            self.procs["recorder"] = start_lean_recorder(cfg.channel, self.log_path,
                                                         self.err_files, self.workdir)
            self.rep["recorder"] = "hil.candump (raw AF_CAN socket, candump -L format)"
        else:
            self.recorder = PythonRecorder(cfg.interface, cfg.channel, self.log_path)
            self.rep["recorder"] = "python-can Logger"

    def plant_argv(self, sensor_faults: bool, ready_file: Path) -> list[str]:
        """``python -m hil.soak plant ...`` for the soak."""
        cfg = self.cfg
        argv = [sys.executable, "-m", "hil.soak", "plant", "--interface", cfg.interface,
                "--channel", cfg.channel, "--duration", str(cfg.duration), "--segment",
                str(cfg.segment), "--seed", str(cfg.seed), "--out", str(self.summaries["plant"]),
                "--command-timeout-cycles", str(cfg.command_timeout_cycles)]
        if cfg.slip_after is not None:
            argv += ["--slip-after", str(cfg.slip_after)]
        if cfg.actuation_delay is not None:
            argv += ["--tau-c", str(cfg.actuation_delay)]
        if cfg.plant_answer_wait:
            argv += ["--answer-wait", str(cfg.plant_answer_wait)]
        if cfg.params:
            argv += ["--params", cfg.params]
        if cfg.estimator == "kalman":
            argv += ["--outputs", "sensors"]
            if sensor_faults:
                argv += ["--sensor-faults", str(cfg.faults)]
        if cfg.rt:
            # The emulated truck keeps real time first: its work per instant is short (~1 ms
            # in UML) and ends in a sleep, so above the daemon it delays an answer by at most
            # that, while below it every long daemon cycle made the plant's clock slip.
            argv += ["--rt-priority", str(cfg.plant_rt_priority)]
        return argv + ["--ready-file", str(ready_file)]

    def start_plant(self, sensor_faults: bool) -> subprocess.Popen:
        """The plant node, returned once it has started its real-time clock (or exited)."""
        ready_file = self.workdir / "plant.ready"
        plant = self.spawn("plant", self.plant_argv(sensor_faults, ready_file))
        while not ready_file.exists() and plant.poll() is None:
            time.sleep(0.1)  # memory and time are measured from the plant's real-time start
        return plant

    def watch(self, plant: subprocess.Popen, daemon: subprocess.Popen, interval: float) -> None:
        """Until the plant ends (or its time is up, or the daemon exits): sample memory and
        CPU every ``interval`` s and, with ``kill_solver_every``, kill the daemon's solver."""
        cfg, rep = self.cfg, self.rep
        watched = {"plant": plant.pid, "daemon": daemon.pid}
        if "recorder" in self.procs:
            watched["recorder"] = self.procs["recorder"].pid
        mem = MemorySampler(watched, interval).start()
        killer = (SolverKiller(daemon.pid, cfg.kill_solver_every, cfg.warmup)
                  if cfg.kill_solver_every else None)
        t_end = time.monotonic() + cfg.duration + OVERTIME_S
        # every kill leaves a whole interval before the end for the restart and MPC's return
        t_last = time.monotonic() + cfg.duration - (cfg.kill_solver_every or 0.0)
        while plant.poll() is None and time.monotonic() < t_end:
            if daemon.poll() is not None:
                self._problem(f"the daemon exited early with {daemon.returncode}")
                break
            if killer is not None and time.monotonic() < t_last:
                killer.poll()
            time.sleep(0.5 if killer is None else 0.1)
        if killer is not None:
            rep["solver_kills"] = killer.report()
        rep["memory_samples"] = mem.stop()
        rep["cpu_s"] = dict(mem.cpu)
        rep["cpu_window"] = mem.cpu_window()

    def stop(self, plant: subprocess.Popen, daemon: subprocess.Popen) -> None:
        """Stop the plant (it has normally finished), the daemon, the proxy and last the
        recorder, so that the log holds every frame; their failures are process errors."""
        if plant.poll() is None:
            self._problem("the plant node did not finish in time")
            _terminate(plant)
        elif plant.returncode != 0:
            self._problem(f"the plant node exited with {plant.returncode}: "
                          + self._err_tail("plant"))
        time.sleep(0.1)
        drc = _terminate(daemon)
        if drc != 0:
            self._problem(f"the daemon exited with {drc}: " + self._err_tail("daemon"))
        if "faults" in self.procs:
            _terminate(self.procs["faults"])
        time.sleep(0.2)
        self._stop_recorder()

    def _stop_recorder(self) -> None:
        if self.recorder is not None:
            self.recorder.stop()
        elif "recorder" in self.procs:
            _terminate(self.procs["recorder"])
            counts = parse_recorder_summary((self.workdir / "recorder.err").read_text(
                errors="replace"))
            if counts is None:
                self._problem("the recorder printed no summary: " + self._err_tail("recorder"))
            else:
                self.rep["recorder_frames"], self.rep["recorder_dropped"] = counts

    def read_summaries(self) -> None:
        """The processes' exit summaries (plant, daemon, injector) into the report."""
        for name, path in self.summaries.items():
            if path.exists():
                self.rep[name] = json.loads(path.read_text())
        self.rep["workdir"] = str(self.workdir)

    def close(self) -> None:
        """Kill whatever still runs and close the stderr files."""
        for p in self.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(5.0)
        for f in self.err_files.values():
            f.close()


def run_processes(cfg: SoakConfig, ctrl_channel: str, schedule, sensor_faults: list,
                  log_path: Path, interval: float, say,
                  workdir: Path) -> tuple[int, dict[str, Any]]:
    """Run the soak's processes (``schedule``: the proxy's bus faults, None: no proxy;
    ``sensor_faults``: for the plant) and return (exit code, report so far)."""
    rig = ProcessRig(cfg, ctrl_channel, log_path, workdir, say)
    try:
        daemon = rig.start_daemon()
        if schedule is not None:
            rig.start_faults()
        if not rig.daemon_ready(daemon):
            return EXIT_PROCESS, rig.rep
        say("daemon ready; starting the recorder and the plant node ...")
        rig.start_recorder()
        time.sleep(0.2)
        plant = rig.start_plant(bool(sensor_faults))
        rig.watch(plant, daemon, interval)
        rig.stop(plant, daemon)
        rig.read_summaries()
        return EXIT_OK, rig.rep
    finally:
        rig.close()
