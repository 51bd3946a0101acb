"""The plant node with ``outputs="sensors"`` on python-can's virtual bus: exactly the sensor
frames per cycle, readings equal to the offline sensor model's for the same seed, the sensor
faults of hil/faults.py applied before encoding, and the saturated-command count."""

from __future__ import annotations

import math
import uuid

import can
import numpy as np
import pytest

from dbc import database as dbm
from dbc.codec import CommandMode
from dbc.e2e import E2EStatus
from dbc.sensors import SensorAssembler
from hil.faults import FaultConfigError, fault_from_dict, load_schedule
from hil.offline import PLANT_DT
from hil.plant_node import NodeConfig, NodeConfigError, PlantNode
from plant.params import load_params
from plant.scenarios import build_scenario
from plant.sensors.model import CHANNELS, SPEED, SensorModel, readings, true_signals
from plant.sensors.params import load_sensors
from tests.hil.test_plant_node import Responder

P = load_params()
MODEL = SensorModel.from_params(load_sensors())
SENSOR_IDS = {*dbm.SENSOR_IDS, dbm.ID_CCVS1}


class RecordingNode(PlantNode):
    """Keeps the plant state of every integration point (for the offline comparison)."""

    def __init__(self, *args, **kw):
        self.samples = []
        super().__init__(*args, **kw)

    def on_sample(self, k, s):
        if self.sensor_out.pushed != k:
            self.samples.append((k, s.copy()))
        super().on_sample(k, s)


def run(duration=0.4, faults=(), seed=3, respond=False, scenario="bump-double"):
    ch = f"sensors-{uuid.uuid4().hex}"
    exc = build_scenario(scenario, P, PLANT_DT, duration=duration, t_start=0.1)
    plant_bus = can.Bus(interface="virtual", channel=ch)
    listener = can.Bus(interface="virtual", channel=ch)
    resp = None
    if respond:
        resp = Responder(ch, mode=lambda n: CommandMode.ACTIVE)
        resp.rx = SensorAssembler()  # answers sensor cycles (SensorCycle.seq) instead of states
    wait = 1.0 if respond else 0.0005
    cfg = NodeConfig(clock="lockstep", lockstep_wait=wait, lockstep_failsafe_wait=0.0005,
                     outputs="sensors", sensor_seed=seed)
    try:
        node = RecordingNode(P, exc, plant_bus, cfg,
                             sensor_faults=[fault_from_dict(f) for f in faults])
        res = node.run()
        frames = []
        while (m := listener.recv(0.0)) is not None:
            frames.append(m)
    finally:
        if resp is not None:
            resp.close()
        plant_bus.shutdown()
        listener.shutdown()
    return node, res, exc, frames


def decode(frames):
    asm = SensorAssembler()
    cycles = [c for m in frames if (c := asm.feed(m)) is not None]
    return asm, cycles


@pytest.fixture(scope="module")
def clean():
    return run()


def test_sends_exactly_the_sensor_frames_each_cycle(clean):
    node, res, exc, frames = clean
    n = res.summary["states_sent"]
    assert n == int(round(exc.duration / 0.005)) + 1
    ids = [m.arbitration_id for m in frames]
    assert not set(ids) & set(dbm.STATE_IDS)
    assert set(ids) == SENSOR_IDS | {dbm.ID_DAMPER_STATUS}
    sensor = [m for m in frames if m.arbitration_id in SENSOR_IDS]
    # cycle k: CCVS1 first every 20th cycle (a new speed sample), then the four 5 ms frames
    want = []
    for k in range(n):
        want += ([dbm.ID_CCVS1] if k % 20 == 0 else []) + list(dbm.SENSOR_IDS)
    assert [m.arbitration_id for m in sensor] == want
    group = [m for m in sensor if m.arbitration_id != dbm.ID_CCVS1]
    assert [m.data[1] & 0x0F for m in group] == [k % 15 for k in range(n) for _ in range(4)]
    assert [m.data[1] & 0x0F for m in sensor if m.arbitration_id == dbm.ID_CCVS1] == [
        k % 15 for k in range(len(range(0, n, 20)))]
    s = res.summary
    assert s["outputs"] == "sensors" and s["sensor_frames_sent"] == 4 * n
    assert s["speed_frames_sent"] == len(range(0, n, 20)) and s["sensor_frames_dropped"] == 0
    assert s["sensor_pushes_at_instant"] == 0 and s["sensor_readings_clipped"] == 0


def test_readings_equal_the_offline_sensor_model(clean):
    node, res, exc, frames = clean
    asm, cycles = decode(frames)
    assert asm.incomplete_cycles == 0 and asm.total(E2EStatus.OK) == len(frames)
    got = np.array([c.readings for c in cycles])
    assert [c.seq for c in cycles] == [k % 15 for k in range(len(cycles))]
    # offline: the whole-run pipeline (plant/sensors readings) on the node's own states
    ks = np.array([k for k, _ in node.samples])
    assert (np.diff(ks) == 2).all() and ks[0] == 0
    S = np.array([s for _, s in node.samples])
    true = true_signals(node.plant, S, node.plant.excitation_rows(exc)[ks])
    _, want = readings(MODEL, exc.t[ks], true, seed=3)
    want = want[:len(got)]
    assert len(got) == len(want) == res.summary["states_sent"]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)
    np.testing.assert_allclose(res.trajectory.extra["sensor_readings"], want, rtol=0, atol=1e-9)
    # and another seed gives other readings
    assert not np.allclose(readings(MODEL, exc.t[ks], true, seed=4)[1][:len(got)], got)


def _window(res, t0, t1):
    """Cycles with t0 <= t_n < t1 (the windows' ends lie between two cycles)."""
    t = np.arange(res.summary["states_sent"]) * 0.005
    return (t >= t0) & (t < t1)


def test_sensor_faults_act_on_the_named_channel_in_the_window(clean):
    _, ref, _, _ = clean
    base = ref.trajectory.extra["sensor_readings"]
    faults = [
        {"kind": "sensor_stuck", "channel": "height_fl", "start": 0.0975, "stop": 0.1975},
        {"kind": "sensor_dropout", "channel": "axle_acc_rr", "start": 0.0475, "stop": 0.0975},
        {"kind": "sensor_out_of_range", "channel": "chassis_acc_fl", "start": 0.1975},
        {"kind": "sensor_offset", "channel": "cab_acc_z", "offset": 2.0, "start": 0.2975,
         "stop": 0.3475},
        {"kind": "sensor_frame_drop", "frames": ["SensorAxleAccel"], "start": 0.2475,
         "stop": 0.2675},
    ]
    node, res, _, frames = run(faults=faults)
    got = res.trajectory.extra["sensor_readings"]
    idx = {c: i for i, c in enumerate(CHANNELS)}
    changed = ~np.isclose(got, base, rtol=0, atol=0) & ~(np.isnan(got) & np.isnan(base))
    w = _window(res, 0.0975, 0.1975)
    i0 = int(np.flatnonzero(w)[0])
    assert (got[w, idx["height_fl"]] == base[i0 - 1, idx["height_fl"]]).all()  # stuck
    assert np.isnan(got[_window(res, 0.0475, 0.0975), idx["axle_acc_rr"]]).all()  # dropout
    oor = got[_window(res, 0.1975, 9.0), idx["chassis_acc_fl"]]
    wire_max = 40.0  # SensorChassisAccel's DBC max: the default out-of-range value
    assert (oor == wire_max).all() and wire_max > MODEL.range_max[idx["chassis_acc_fl"]]
    w = _window(res, 0.2975, 0.3475)
    np.testing.assert_allclose(got[w, idx["cab_acc_z"]], base[w, idx["cab_acc_z"]] + 2.0)
    # nothing else changed (the plant runs the fail-safe law in both runs: same states)
    expect = np.zeros_like(changed)
    expect[_window(res, 0.0975, 0.1975), idx["height_fl"]] = True
    expect[_window(res, 0.0475, 0.0975), idx["axle_acc_rr"]] = True
    expect[_window(res, 0.1975, 9.0), idx["chassis_acc_fl"]] = True
    expect[_window(res, 0.2975, 0.3475), idx["cab_acc_z"]] = True
    assert not (changed & ~expect).any()
    # on the wire: the dropout is 'not available' (NaN), the dropped frames are missing
    asm, cycles = decode(frames)
    n_drop = int(_window(res, 0.2475, 0.2675).sum())
    assert res.summary["sensor_frames_dropped"] == n_drop == 4
    # the frame after the gap: counter +5, beyond P11's max_delta_counter 3: wrong sequence, so
    # its cycle is incomplete too (the receiver resyncs on it)
    assert asm.counts["SensorAxleAccel"][E2EStatus.WRONG_SEQUENCE] == 1
    assert asm.incomplete_cycles == n_drop + 1
    assert asm.missing == {"SensorAxleAccel": n_drop + 1}
    assert asm.invalid["axle_acc_rr"] == int(_window(res, 0.0475, 0.0975).sum())
    assert len(cycles) == res.summary["states_sent"] - n_drop - 1
    assert [f["applied"] for f in res.summary["sensor_faults"]] == [
        20, 10, int(_window(res, 0.1975, 9.0).sum()), 10, 4]


def test_speed_faults_and_ccvs1_drop():
    faults = [{"kind": "sensor_offset", "channel": "speed", "offset": -5.0, "start": 0.0975,
               "stop": 0.1025},
              {"kind": "sensor_frame_drop", "frames": "CCVS1", "start": 0.1975, "stop": 0.2025}]
    node, res, _, frames = run(duration=0.25, faults=faults)
    asm, cycles = decode(frames)
    speed = np.array([c.readings[SPEED] for c in cycles])
    sent = res.trajectory.extra["sensor_readings"][:, SPEED]
    assert speed[20] == pytest.approx(sent[20], abs=1e-9) and sent[20] < 19.5 - 4.0
    # CCVS1 of cycle 40 dropped: the receiver holds the one of cycle 20 (its age grows)
    assert speed[40] == speed[20] and speed[41] == speed[20]
    assert cycles[41].speed_age_s > cycles[40].speed_age_s > cycles[21].speed_age_s
    n = res.summary["states_sent"]
    assert res.summary["speed_frames_sent"] == len(range(0, n, 20)) - 1
    assert res.summary["sensor_frames_dropped"] == 1


def test_saturated_commands_are_counted_with_a_responder():
    node, res, _, frames = run(duration=0.3, respond=True)
    s = res.summary
    assert s["actuation"].get("on_time", 0) > 50
    assert s["saturated_commands"] == s["commands_saturated_at_application"] > 0
    assert s["saturated_commands"] == sum(1 for r in res.commands if r.saturated)
    # the audit judges them at the true velocity: every answer matched to its sensor cycle
    assert all(r.state_n is not None for r in res.commands if r.e2e == "OK")


def test_bad_sensor_settings_are_refused():
    exc = build_scenario("bump-double", P, PLANT_DT, duration=0.1, t_start=0.1)
    bus = can.Bus(interface="virtual", channel=f"sensors-{uuid.uuid4().hex}")
    try:
        with pytest.raises(NodeConfigError, match="outputs must be one of state, sensors"):
            NodeConfig(outputs="both")
        with pytest.raises(NodeConfigError, match="need outputs 'sensors'"):
            PlantNode(P, exc, bus, NodeConfig(clock="lockstep"), sensor_faults=[
                fault_from_dict({"kind": "sensor_dropout", "channel": "speed"})])
        oor = fault_from_dict({"kind": "sensor_out_of_range", "channel": "height_fl",
                               "value": 0.1})
        with pytest.raises(NodeConfigError, match=r"value = 0.1 must lie outside the "
                                                  r"sensor's range \[-0.15, 0.15\]"):
            PlantNode(P, exc, bus, NodeConfig(clock="lockstep", outputs="sensors"),
                      sensor_faults=[oor])
    finally:
        bus.shutdown()


@pytest.mark.parametrize("raw, match", [
    ({"kind": "sensor_stuck", "channel": "height_fx"}, "channel must be one of height_fl"),
    ({"kind": "sensor_stuck"}, "channel must be one of"),
    ({"kind": "sensor_dropout", "channel": "speed", "frames": ["ACCS"]},
     "acts on a channel, not on frames"),
    ({"kind": "sensor_frame_drop", "frames": ["DamperCommand"]}, "frames must name sensor"),
    ({"kind": "sensor_frame_drop", "channel": "speed"}, "give frames, not channel"),
    ({"kind": "sensor_offset", "channel": "cab_acc_x"}, "offset must be a non-zero number"),
    ({"kind": "sensor_offset", "channel": "cab_acc_x", "offset": math.inf},
     "offset must be a non-zero number"),
    ({"kind": "sensor_out_of_range", "channel": "speed", "value": "high"},
     "value must be a number"),
])
def test_sensor_fault_validation_names_the_key(raw, match):
    with pytest.raises(FaultConfigError, match=match):
        fault_from_dict(raw, "s.yaml: faults[0]")


def test_sensor_faults_load_from_a_schedule_and_the_proxy_ignores_them():
    sched = load_schedule(text="faults:\n  - {kind: sensor_stuck, channel: height_rr, "
                               "start: 1.0, stop: 2.0}\n")
    (f,) = sched.faults
    assert f.kind == "sensor_stuck" and f.channel == "height_rr" and f.active(1.5)
    from hil.faults import FaultInjector

    class Null:
        def send(self, *a, **k):
            pass

        def recv(self, timeout=None):
            return None

    inj = FaultInjector(Null(), Null(), sched.faults)
    msg = can.Message(arbitration_id=dbm.ID_SENSOR_HEIGHTS, data=bytes(8), is_extended_id=True)
    assert len(inj.process(msg, "a_to_b")) == 1 and inj.fstats[0].selected == 0


def test_truck_hil_plant_outputs_sensors(tmp_path, capsys):
    import json

    from hil.cli import main

    sched = tmp_path / "sensor-faults.yaml"
    sched.write_text("faults:\n  - {kind: sensor_dropout, channel: height_fl, start: 0.0475, "
                     "stop: 0.0975}\n")
    ch = f"cli-{uuid.uuid4().hex}"
    code = main(["plant", "--interface", "virtual", "--channel", ch, "--outputs", "sensors",
                 "--clock", "lockstep", "--duration", "0.1", "--settle", "0.1",
                 "--lockstep-wait", "0.001", "--sensor-seed", "5", "--sensor-faults",
                 str(sched), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code in (0, 1)  # nobody answers: the audit's verdict on no commands
    assert out["outputs"] == "sensors" and out["sensor_seed"] == 5
    assert out["sensor_frames_sent"] == 4 * out["states_sent"]
    assert out["sensor_faults"][0]["applied"] == 10 and out["saturated_commands"] == 0
    assert main(["plant", "--interface", "virtual", "--channel", ch, "--sensors",
                 "plant/params/sensors.yaml"]) == 2
    assert "need --outputs sensors" in capsys.readouterr().err
    sched.write_text("faults:\n  - {kind: drop, frames: [state]}\n")
    assert main(["plant", "--interface", "virtual", "--channel", ch, "--outputs", "sensors",
                 "--sensor-faults", str(sched)]) == 2
    assert "bus faults belong to truck-hil faults" in capsys.readouterr().err
