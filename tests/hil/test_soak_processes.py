"""hil/soak/processes.py: the command lines the soak gives its processes, and how it reports a
process that failed (host-only: no process is started here)."""

from __future__ import annotations

import sys

import yaml

from controller.realtime import FAULTS_PRIORITY
from hil.soak import DAEMON_SOCKETCAN, SoakConfig
from hil.soak.processes import ProcessRig


def _rig(tmp_path, **kw) -> ProcessRig:
    cfg = SoakConfig(duration=12.0, **kw)
    return ProcessRig(cfg, "vcan1" if cfg.faults else cfg.channel, tmp_path / "soak.log",
                      tmp_path, lambda text: None)


def _option(argv: list[str], name: str) -> str:
    return argv[argv.index(name) + 1]


def test_the_daemon_gets_the_socketcan_config_unless_one_is_given(tmp_path):
    argv = _rig(tmp_path, rt=True, estimator="kalman").daemon_argv()
    assert argv[argv.index("controller") + 1:][:4] == ["--interface", "socketcan",
                                                       "--channel", "vcan0"]
    assert yaml.safe_load((tmp_path / "daemon.yaml").read_text()) == DAEMON_SOCKETCAN
    assert _option(argv, "--config") == str(tmp_path / "daemon.yaml")
    assert "--sched-fifo" in argv and _option(argv, "--estimator") == "kalman"
    assert _option(argv, "--summary-json") == str(tmp_path / "daemon.json")
    (tmp_path / "x").mkdir()
    given = _rig(tmp_path / "x", daemon_config="my.yaml")
    argv = given.daemon_argv()
    assert _option(argv, "--config") == "my.yaml" and "--sched-fifo" not in argv
    assert "--estimator" not in argv and not (tmp_path / "x" / "daemon.yaml").exists()


def test_the_plant_gets_its_priority_and_sensor_faults_only_when_asked(tmp_path):
    rig = _rig(tmp_path, rt=True, plant_rt_priority=45, estimator="kalman", faults="f.yaml",
               slip_after=None, plant_answer_wait=None)
    argv = rig.plant_argv(True, tmp_path / "ready")
    assert argv[:4] == [sys.executable, "-m", "hil.soak", "plant"]
    assert _option(argv, "--rt-priority") == "45" and _option(argv, "--outputs") == "sensors"
    assert _option(argv, "--sensor-faults") == "f.yaml"
    assert _option(argv, "--duration") == "12.0" and argv[-2:] == ["--ready-file",
                                                                   str(tmp_path / "ready")]
    assert "--slip-after" not in argv and "--answer-wait" not in argv
    plain = _rig(tmp_path).plant_argv(False, tmp_path / "ready")
    for absent in ("--rt-priority", "--outputs", "--sensor-faults", "--params"):
        assert absent not in plain
    assert _option(plain, "--slip-after") == "0.005" and _option(plain, "--answer-wait") == "0.003"


def test_the_fault_proxy_runs_at_the_ladders_priority_with_rt(tmp_path, monkeypatch):
    started: list[list[str]] = []
    monkeypatch.setattr(ProcessRig, "spawn", lambda self, name, argv: started.append(argv))
    (tmp_path / "f.yaml").write_text("faults: []\n")
    for rt in (True, False):
        _rig(tmp_path, rt=rt, faults=str(tmp_path / "f.yaml")).start_faults()
    with_rt, without = started
    assert _option(with_rt, "--rt-priority") == str(FAULTS_PRIORITY)
    assert "--rt-priority" not in without
    assert _option(with_rt, "--plant-side") == "vcan0"
    assert _option(with_rt, "--controller-side") == "vcan1"
    assert (tmp_path / "faults.yaml").read_text() == "faults: []\n"


def test_a_failed_plant_and_daemon_are_process_errors_quoting_their_stderr(tmp_path):
    rig = _rig(tmp_path)
    plant = rig.spawn("plant", [sys.executable, "-c",
                                "import sys; sys.stderr.write('plant broke'); sys.exit(3)"])
    daemon = rig.spawn("daemon", [sys.executable, "-c",
                                  "import sys; sys.stderr.write('daemon broke'); sys.exit(2)"])
    try:
        plant.wait(30)
        daemon.wait(30)
        rig.stop(plant, daemon)
    finally:
        rig.close()
    errors = rig.rep["process_errors"]
    assert errors == ["the plant node exited with 3: plant broke",
                      "the daemon exited with 2: daemon broke"]


def test_close_kills_what_still_runs(tmp_path):
    rig = _rig(tmp_path)
    p = rig.spawn("daemon", [sys.executable, "-c", "import time; time.sleep(60)"])
    rig.close()
    assert p.poll() is not None and p.returncode != 0
    assert all(f.closed for f in rig.err_files.values())


def test_the_soak_timing_reaches_the_plant_and_the_daemon(tmp_path):
    """--actuation-delay / --deadline: the plant's tau_c and the daemon's timing keys, in the
    YAML the daemon loads (under the socketcan config's timing section, or alone); the daemon's
    config then loads with them; none of it by default."""
    from controller.daemon.config import load_config

    rig = _rig(tmp_path, actuation_delay=0.005, deadline=0.004)
    assert _option(rig.plant_argv(False, tmp_path / "ready"), "--tau-c") == "0.005"
    argv = rig.daemon_argv()
    cfg = load_config(_option(argv, "--config"))
    assert cfg.timing.actuation_delay == 0.005 and cfg.timing.deadline == 0.004
    assert cfg.timing.max_state_age == 0.045 and cfg.bus.filter_pgns
    assert yaml.safe_load((tmp_path / "daemon.yaml").read_text()) == {
        "bus": {"filter_pgns": True},
        "timing": {"max_state_age": 0.045, "actuation_delay": 0.005, "deadline": 0.004}}
    assert DAEMON_SOCKETCAN["timing"] == {"max_state_age": 0.045}  # merged into a copy
    (tmp_path / "v").mkdir()
    virtual = _rig(tmp_path / "v", interface="virtual", actuation_delay=0.005, deadline=0.004)
    text = (tmp_path / "v" / "daemon.yaml")
    virtual.daemon_argv()
    assert yaml.safe_load(text.read_text()) == {"timing": {"actuation_delay": 0.005,
                                                           "deadline": 0.004}}
    (tmp_path / "d").mkdir()
    plain = _rig(tmp_path / "d")
    assert "--tau-c" not in plain.plant_argv(False, tmp_path / "ready")
    plain.daemon_argv()
    assert yaml.safe_load((tmp_path / "d" / "daemon.yaml").read_text()) == DAEMON_SOCKETCAN
