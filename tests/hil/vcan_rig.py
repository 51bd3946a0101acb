"""The vcan rig of the SocketCAN tests: daemon, plant, recorder and fault proxy as OS processes.

``Rig`` starts each process at a deployment's real-time priority, writes the daemon's config
(``daemon_config``: the rig's base under the test's sections) and kills everything at the end.
Inside User-Mode Linux (``UML``) it runs the loop at the thesis's timing (``RIG_TIMING``,
dbc.timing.THESIS_TIMING) whatever the default: there every syscall costs ~21 us and the
daemon's own answer to a skyhook state can take longer than a faster timing's 1.5 ms send time
(docs/soak.md, "The rig's timing inside UML"). On a native vcan it runs the defaults.

Used by tests/hil/test_hil_vcan.py, tests/hil/test_soak_sensors.py and the daemon's vcan
fuzz tests.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import yaml

from controller.realtime import FAULTS_PRIORITY, PLANT_PRIORITY
from dbc import database as dbm
from dbc.timing import THESIS_TIMING
from hil.soak import rig_env, wait_for_frame

BIN = Path(sys.executable).parent
CLI = [str(BIN / "truck-hil")] if (BIN / "truck-hil").exists() else [sys.executable, "-m", "hil"]
UML = os.environ.get("TRUCK_HIL_VCAN_RUNNER") == "uml"
RIG_TIMING: dict | None = THESIS_TIMING.section() if UML else None  # None: the defaults

SLIP_AFTER = 0.005  # s: the plant re-bases its clock when stalled longer (no state burst)
MAX_STATE_AGE = 0.045  # s: the daemon answers states up to this old (9 cycles < 15: no alias)
PLANT_CAP_S = 60.0  # s: longest run of a plant the test stops itself (Rig.until_stopped)
# lockstep: the plant sends no new state before the answer, so no answer can alias: states are
# answered however late the daemon picks them up (UML), and the daemon waits for its solver
# (testing.lockstep_plant: no wall-clock deadline, no budget), as hil.commands.demo does. The
# wall-clock limits that remain are liveness bounds, set far above any stall of the machine: an
# arrival gap is late after 5 s, the plant waits 10 s for an answer (LOCKSTEP_WAIT_S), a state
# is stale after 1 s in the daemon's queue (the config's upper limit)
LOCKSTEP_CFG = {"watchdog": {"late_after": 5.0, "state_timeout": 10.0},
                "timing": {"max_state_age": 1.0}, "testing": {"lockstep_plant": True}}
LOCKSTEP_WAIT_S = 10.0


class Rig:
    """Daemon + recorder (+ injector) processes for one test; everything killed at the end.

    The processes run at the real-time ladder of a deployment (controller/realtime.py): a
    real-time plant at PLANT_PRIORITY, the fault proxy at FAULTS_PRIORITY, the daemon with
    ``--sched-fifo`` (loop LOOP_PRIORITY, solver one below), the recorder and the test at
    normal priority below them (it reads kernel timestamps: its own lateness does not matter).
    """

    def __init__(self, tmp: Path, plant_channel: str = "vcan0") -> None:
        self.tmp, self.ch = tmp, plant_channel
        self.timing: dict | None = RIG_TIMING  # daemon timing + plant tau_c; None: defaults
        self.procs: list[subprocess.Popen] = []
        self.log = tmp / "bus.log"
        self.daemon: subprocess.Popen | None = None
        self.daemon_json = tmp / "daemon.json"

    def _spawn(self, argv, name, **kw) -> subprocess.Popen:
        err = open(self.tmp / f"{name}.err", "ab")
        p = subprocess.Popen(argv, stderr=err, env=rig_env(), **kw)
        err.close()
        self.procs.append(p)
        return p

    def start_daemon(self, controller="passive", channel=None, config=None, name="daemon",
                     filters=True):
        cfg_file = self.tmp / f"{name}.yaml"
        if self.timing is not None:
            config = dict(config or {})
            config["timing"] = {**self.timing, **config.get("timing", {})}
        cfg_file.write_text(yaml.safe_dump(daemon_config(config, filters)))
        ch = channel or self.ch
        p = self._spawn(CLI + ["controller", "--interface", "socketcan", "--channel", ch,
                               "--controller", controller, "--metrics-port", "0",
                               "--log-level", "warning", "--config", str(cfg_file),
                               "--summary-json", str(self.tmp / f"{name}.json"),
                               "--sched-fifo"],
                        name, stdout=subprocess.DEVNULL)
        assert wait_for_frame("socketcan", ch, dbm.ID_CONTROLLER_STATUS, 120.0, p), \
            f"daemon did not come up: {(self.tmp / f'{name}.err').read_text()[-3000:]}"
        self.daemon = p
        return p

    def start_recorder(self) -> None:
        """hil.candump (candump -L format, kernel timestamps, batched reads: cheap on UML's
        one CPU)."""
        p = self._spawn([sys.executable, "-m", "hil.candump", self.ch, str(self.log)],
                        "recorder", stdout=subprocess.DEVNULL)
        t_end = time.monotonic() + 60.0
        while not self.log.exists():
            assert p.poll() is None and time.monotonic() < t_end, \
                (self.tmp / "recorder.err").read_text()[-2000:]
            time.sleep(0.05)

    def start_faults(self, schedule: dict, controller_channel="vcan1"):
        sched = self.tmp / "faults.yaml"
        sched.write_text(yaml.safe_dump(schedule))
        p = self._spawn(CLI + ["faults", "--interface", "socketcan", "--plant-side", self.ch,
                               "--controller-side", controller_channel, "--schedule",
                               str(sched), "--stats-json", str(self.tmp / "faults.json"),
                               "--rt-priority", str(FAULTS_PRIORITY)],
                        "faults", stdout=subprocess.DEVNULL)
        assert wait_for_frame("socketcan", self.ch, dbm.ID_CONTROLLER_STATUS, 120.0, p), \
            f"proxy not forwarding: {(self.tmp / 'faults.err').read_text()[-3000:]}"
        return p

    def plant(self, duration: float, settle: float = 0.5, clock="realtime", wait=True,
              extra=()):
        """The plant node; ``wait=False`` returns the process (it ends at ``duration`` or,
        for ``until_stopped``, at :meth:`stop_plant`)."""
        slip = (["--slip-after-ms", str(1e3 * SLIP_AFTER), "--rt-priority", str(PLANT_PRIORITY)]
                if clock == "realtime" else ["--lockstep-wait", str(LOCKSTEP_WAIT_S)])
        tau = ["--tau-c", str(self.timing["actuation_delay"])] if self.timing is not None else []
        argv = CLI + ["plant", "--interface", "socketcan", "--channel", self.ch, "--clock",
                      clock, "--duration", str(duration), "--settle", str(settle), "--json",
                      *slip, *tau, *extra]
        out = open(self.tmp / "plant.json", "wb")
        p = self._spawn(argv, "plant", stdout=out)
        out.close()
        if wait:
            return self.finish_plant(p, duration + settle)
        return p

    def wait_first_state(self, p) -> None:
        """The plant process takes seconds to start in UML: time from its first state."""
        assert wait_for_frame("socketcan", self.ch, dbm.ID_STATE_AXLE, 120.0, p), \
            f"plant sent no state: {(self.tmp / 'plant.err').read_text()[-3000:]}"

    def until_stopped(self):
        """A real-time plant that runs until :meth:`stop_plant` (at most PLANT_CAP_S): the
        test's windows are timed from the events it saw, not from the plant's start."""
        return self.plant(duration=PLANT_CAP_S, settle=0.5, wait=False,
                          extra=("--end-on-signal",))

    def stop_plant(self, p) -> dict:
        """End an :meth:`until_stopped` plant now (SIGTERM: it ends at its next instant and
        prints its results)."""
        assert p.poll() is None, "the plant ended before the test stopped it (PLANT_CAP_S)"
        p.send_signal(signal.SIGTERM)
        return self.finish_plant(p, 1.0)

    def finish_plant(self, p, sim_s: float) -> dict:
        p.wait(timeout=max(120.0, 20 * sim_s))
        assert p.returncode in (0, 1), (self.tmp / "plant.err").read_text()[-3000:]
        return json.loads((self.tmp / "plant.json").read_text())

    def stop_daemon(self) -> dict:
        if self.daemon is not None and self.daemon.poll() is None:
            self.daemon.send_signal(signal.SIGTERM)
            self.daemon.wait(30)
        return json.loads(self.daemon_json.read_text()) if self.daemon_json.exists() else {}

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                if p.args and "hil.candump" in p.args:
                    time.sleep(0.1)
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(10)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)


def soak_rig_args() -> list[str]:
    """``truck-hil soak`` options of the rig: ``--rt`` (the plant, the daemon and its solver at
    the real-time ladder of ``Rig``, where permitted) and RIG_TIMING's (none on a native vcan).

    A soak at normal priority leaves the plant to the fair scheduler, which on UML's one
    nearly full CPU makes it late by more than a period and its clock slip while no canary at
    SCHED_FIFO sees the machine stop (docs/soak.md, the table of fresh-machine failures)."""
    args = ["--rt"]
    if RIG_TIMING is not None:
        args += ["--actuation-delay", str(RIG_TIMING["actuation_delay"]),
                 "--deadline", str(RIG_TIMING["deadline"])]
    return args


def daemon_config(config: dict | None, filters: bool = True) -> dict:
    """The test's daemon config over the rig's base (as the soak's, hil/soak/runner.py): states are
    answered up to 45 ms old (with the passive deadline-miss fallback when late) instead of
    skipped from the deadline on, so the UML scheduler's stalls do not leave cycles
    unanswered; kernel receive filters unless the test counts foreign frames."""
    base: dict = {"timing": {"max_state_age": MAX_STATE_AGE}}
    if filters:
        base["bus"] = {"filter_pgns": True}
    for sec, vals in (config or {}).items():
        base.setdefault(sec, {}).update(vals)
    return base
