"""End to end on the virtual bus: the plant node (lockstep) sends the sensor frames of a
production sensor set, the daemon estimates the state from them (estimation.estimator kalman)
and controls; the plant's audit judges every command at the true damper velocity. Every
sensor fault the injector makes (hil/faults.py: stuck, dropout, out of range, offset, a frame
dropped) is detected: the daemon falls back to passive with the sensor named in its metrics,
its log and its mode record."""

from __future__ import annotations

import io
import json
import threading
import uuid

import can
import numpy as np
import pytest

from controller.daemon import main as daemon_main
from controller.daemon.config import load_config
from controller.daemon.logs import JsonLog
from controller.daemon.loop import ControlLoop
from controller.daemon.metrics import StatsCollector
from controller.daemon.worker import make_worker
from dbc.bus import open_bus
from hil.faults import fault_from_dict
from hil.offline import PLANT_DT
from hil.plant_node import NodeConfig, PlantNode
from plant.params import load_params
from plant.scenarios import build_scenario

P = load_params()


def run(faults=(), duration: float = 2.0, controller: str = "sh-add", wait: float = 5.0):
    """One lockstep run; ``wait``: wall s the plant waits per instant for its command (an
    unanswered state costs that much)."""
    ch = f"sensors-lockstep-{uuid.uuid4().hex}"
    cfg = load_config(None, {
        "bus": {"interface": "virtual", "channel": ch},
        "controller": {"name": controller, "executor": "thread"},
        "observability": {"metrics_port": 0, "systemd_notify": False},
        "realtime": {"gc_freeze": False},
        "watchdog": {"late_after": 0.5, "state_timeout": 2.0},
        "timing": {"max_state_age": 1.0},
        "estimation": {"estimator": "kalman"},
        "testing": {"lockstep_plant": True}})
    stream = io.StringIO()
    log = JsonLog("info", stream=stream)
    wire = daemon_main.make_wire(cfg, P)
    bus = open_bus("virtual", ch)
    worker = make_worker(cfg, daemon_main.worker_spec(cfg))
    worker.start(wait=60)
    loop = ControlLoop(cfg, bus, wire, worker, P, log)
    loop.test_v = {}  # type: ignore[attr-defined]
    loop.on_command = lambda msg, d: loop.test_v.__setitem__(  # type: ignore[attr-defined]
        d["seq64"], np.asarray(d["v"]).copy())
    summary: dict = {}
    th = threading.Thread(target=lambda: summary.update(loop.run()), daemon=True)
    th.start()
    exc = build_scenario("random-road", P, PLANT_DT, duration=duration, t_start=0.2)
    plant_bus = can.Bus(interface="virtual", channel=ch)
    try:
        node = PlantNode(P, exc, plant_bus,
                         NodeConfig(clock="lockstep", lockstep_wait=wait, outputs="sensors",
                                    sensor_seed=4),
                         sensor_faults=[fault_from_dict(f) for f in faults])
        res = node.run()
        res.node_answers = node._answers  # state n -> the plant's audit record of its answer
    finally:
        loop.request_stop("test")
        th.join(30)
        plant_bus.shutdown()
        bus.shutdown()
        log.close()
    assert not th.is_alive()
    recs = [json.loads(line) for line in stream.getvalue().splitlines()]
    return res, loop, wire, summary, recs


@pytest.fixture(scope="module")
def clean():
    return run()


def test_the_daemon_controls_on_the_estimate_and_every_command_is_passive(clean):
    res, loop, wire, summary, recs = clean
    audit = res.summary
    assert res.summary["outputs"] == "sensors"
    assert summary["states"] == res.summary["states_sent"]
    # after start-up (recover_cycles of good input) every state answered by the controller
    active = summary["commands"].get("ACTIVE", 0)
    assert active >= summary["states"] - 40, summary["commands"]
    assert summary["sensor_faults"] == {} and summary["input_faults"] == {}
    assert summary["sensor_frames"]["cycles"] == summary["states"]
    # the plant judged every command against the true velocity: none active at the damper
    assert audit.get("non_passive_active", 0) == 0, audit
    assert "saturated_commands" in res.summary
    assert not [r for r in recs if r["event"] == "sensor_fault"]


def test_the_daemons_damper_velocity_estimate_is_within_its_documented_error(clean):
    """Every command's velocity (the estimate the safety layer judged it at) against the true
    damper velocity of the state it answered (the plant's audit record): the error stays
    inside estimation.velocity_uncertainty, so no command is active at the damper."""
    res, loop, wire, summary, recs = clean
    v_est = loop.test_v  # seq64 -> estimated damper velocities of the answered state
    pairs = [(v_est[n], r.v_state) for n, r in res.node_answers.items() if n in v_est]
    assert len(pairs) >= summary["states"] - 2
    err = np.array([np.asarray(vt) - ve for ve, vt in pairs])[20:]  # after the start-up
    rms = np.sqrt((err ** 2).mean(axis=0))
    assert (rms < 0.006).all(), rms  # docs/estimation.md: about 2-3 mm/s on this road
    assert np.abs(err).max() < loop.cfg.estimation.velocity_uncertainty


@pytest.mark.parametrize("fault,sensor,kind", [
    ({"kind": "sensor_stuck", "channel": "height_fl", "start": 1.0, "stop": 1.3},
     "height_fl", "stuck"),
    ({"kind": "sensor_dropout", "channel": "chassis_acc_rr", "start": 1.0, "stop": 1.1},
     "chassis_acc_rr", "dropout"),
    ({"kind": "sensor_out_of_range", "channel": "axle_acc_rl", "start": 1.0, "stop": 1.1},
     "axle_acc_rl", "range"),
    ({"kind": "sensor_offset", "channel": "height_rr", "offset": 0.025, "start": 1.0,
      "stop": 1.1}, "height_rr", "implausible"),
])
def test_every_sensor_fault_is_detected_named_and_left_behind(fault, sensor, kind):
    res, loop, wire, summary, recs = run([fault], duration=1.8, wait=0.25)
    key = f"{sensor}/{kind}"
    n = summary["sensor_faults"].get(key, 0)
    assert n > 0, summary["sensor_faults"]
    assert summary["input_faults"].get(f"sensor_{kind}", 0) == n
    # a state with a faulty sensor is bad input: not answered (the ECU's command timeout
    # engages its own passive law), like a state with bad content
    assert summary["unanswered_states"] >= n
    logged = [r for r in recs if r["event"] == "sensor_fault"]
    assert logged and key in logged[0]["sensors"]
    t_fault = logged[0]["seq64"]
    modes = [r for r in recs if r["event"] == "mode"]
    down = [r for r in modes if r["new"] == "DEGRADED" and r.get("seq64") == t_fault]
    assert down and down[0]["reason"] == f"sensor {sensor} {kind}", modes
    # the sensor recovers after the window: logged, and the daemon is ACTIVE again
    assert [r for r in recs if r["event"] == "sensor_ok"]
    assert modes[-1]["new"] == "ACTIVE", modes
    samples = {(s.name, s.labels.get("sensor"), s.labels.get("kind")): s.value
               for fam in StatsCollector(loop.stats).collect() for s in fam.samples}
    assert samples[("truckhil_sensor_faults_total", sensor, kind)] == n
    assert res.summary.get("non_passive_active", 0) == 0


def test_a_dropped_sensor_frame_is_a_timeout_fault():
    fault = {"kind": "sensor_frame_drop", "frames": ["SensorChassisAccel"], "start": 1.0,
             "stop": 1.05}
    res, loop, wire, summary, recs = run([fault], duration=1.6, wait=0.25)
    assert summary["input_faults"].get("timeout", 0) > 0, summary["input_faults"]
    assert summary["sensor_frames"]["missing"].get("SensorChassisAccel", 0) >= 10
    assert [r for r in recs if r["event"] == "mode"][-1]["new"] == "ACTIVE"


def test_a_lost_sensor_cycle_is_bridged_and_no_answer_after_it_is_active():
    """One sensor cycle lost every 0.2 s (its SensorHeights frame dropped: the cycle never
    completes). The daemon steps its estimator through each on interpolated readings, so the
    passive answers of the recovery after it are taken at an estimate still inside
    estimation.velocity_uncertainty (a skipped step is ~0.1 m/s off: active at the damper)."""
    drops = [{"kind": "sensor_frame_drop", "frames": ["SensorHeights"], "start": t - 0.002,
              "stop": t + 0.002} for t in np.arange(0.6, 2.0, 0.2)]  # one 5 ms frame each
    res, loop, wire, summary, recs = run(drops, duration=2.0, wait=0.25)
    st = summary["sensor_frames"]
    assert st["incomplete_cycles"] == len(drops) == st["bridged_cycles"], st
    assert st["unbridged_gaps"] == 0
    assert res.summary.get("non_passive_active", 0) == 0, res.summary
    v_est = loop.test_v
    err = np.array([np.asarray(r.v_state) - v_est[n] for n, r in res.node_answers.items()
                    if n in v_est and n > 20])
    assert len(err) > 300
    assert np.abs(err).max() < loop.cfg.estimation.velocity_uncertainty
