"""The daemon's wire on sensor frames (controller/daemon/sensor_wire.py): the estimate equals
the estimator run on the decoded readings with the acting commands; sensor faults are input
faults naming the sensor; bad frames are watchdog frame faults; configuration errors name the
key."""

from __future__ import annotations

import numpy as np
import pytest

from controller.daemon.config import ConfigError, load_config
from controller.daemon.main import make_wire
from controller.daemon.sensor_wire import SensorWire
from controller.daemon.wire import FrameEvent, StateEvent
from controller.estimation.online import make_estimator
from dbc.sensors import SensorCodec
from plant.params import load_params
from plant.sensors.model import CHANNELS, SensorModel, SensorStream
from plant.sensors.params import load_sensors
from plant.state import DEFL_RATE

P = load_params()
T = 0.005


def readings(n: int, seed: int = 0) -> np.ndarray:
    """n frames of a truck at rest with sensor noise and biases (plant/sensors)."""
    sm = SensorModel.from_params(load_sensors())
    rest = np.zeros(len(CHANNELS))
    rest[4:12] = 9.81
    rest[14] = 9.81
    rest[15] = 20.0
    st = SensorStream(sm, T / 2, seed)
    out = []
    for _ in range(n):
        st.push(rest)
        st.push(rest)
        out.append(st.read())
    return np.array(out)


def wire(actuation_delay: float = T) -> SensorWire:
    return SensorWire(P, load_sensors(), period=T, actuation_delay=actuation_delay)


def frames_of(codec: SensorCodec, y: np.ndarray, k: int, t: float, drop: str | None = None):
    msgs = codec.encode(y, k, timestamp=t)
    if k % 20 == 0:  # CCVS1 every 100 ms, ahead of the cycle it is held for
        msgs.insert(0, codec.encode_speed(y[15], (k // 20) % 15, timestamp=t))
    return [m for m in msgs if drop is None or m.arbitration_id != drop]


@pytest.mark.parametrize("tau_c", [T, T / 2])
def test_estimate_is_the_estimator_on_the_decoded_readings_and_acting_commands(tau_c):
    w, codec = wire(tau_c), SensorCodec()
    ref, _ = make_estimator(P)
    ys = readings(120)
    rng = np.random.default_rng(1)
    u_sent: dict[int, np.ndarray] = {}
    c_fs = P.dampers.failsafe_coefficient
    events: list[StateEvent] = []
    for k, y in enumerate(ys):
        for m in frames_of(codec, y, k, 10.0 + k * T):
            events += [e for e in w.feed(m, 100.0 + k * T) if isinstance(e, StateEvent)]
        ev = events[-1]
        assert ev.seq == k % 15 and ev.meas.seq == k % 15
        # the reference: the decoded readings and the force over [t_{k-1}, t_k): tau_c = Ts
        # the command answering cycle k - 2; tau_c = Ts / 2 the one answering k - 1 over the
        # second half and k - 2 over the first (the speed reading is passed through)
        def acting(j):
            u = u_sent.get(j)
            return -c_fs * ref.x[DEFL_RATE] if u is None else u
        u = acting(k - 2) if tau_c == T else 0.5 * acting(k - 1) + 0.5 * acting(k - 2)
        ref.update(codec.quantize(y), u)
        assert not ev.faults
        assert np.array_equal(ev.meas.x, ref.x), k
        if k % 7 != 3:  # some cycles unanswered: the fail-safe law stands in for them
            u_sent[k] = rng.normal(0.0, 1500.0, 4)
            w.commanded(ev.seq, u_sent[k], "ACTIVE")
    assert len(events) == len(ys)
    assert events[-1].meas.speed == pytest.approx(20.0, abs=0.5)


def test_failsafe_law_modes_are_not_taken_as_forces():
    w = wire()
    w._seq_cycle[3] = 0
    w.commanded(3, np.full(4, 999.0), "FAILSAFE_NO_INPUT")
    assert w._sent_at[3] == -1
    w.commanded(3, np.full(4, 999.0), "FALLBACK_DEADLINE_MISS")
    assert w._sent_at[3] == 0 and np.all(w._sent[3] == 999.0)


def test_a_dropped_out_sensor_is_an_input_fault_naming_it():
    w, codec = wire(), SensorCodec()
    ys = readings(60)
    ys[50:, CHANNELS.index("height_rl")] = np.nan  # "not available" from frame 50
    evs = []
    for k, y in enumerate(ys):
        for m in frames_of(codec, y, k, k * T):
            evs += [e for e in w.feed(m, k * T) if isinstance(e, StateEvent)]
    assert all(not e.faults for e in evs[:50])
    for e in evs[50:]:
        assert e.faults == ["sensor_dropout"]
        assert e.sensors == (("height_rl", "dropout"),)
        assert np.isfinite(e.meas.x).all()
    assert w.sensor_stats()["faults"] == {"height_rl/dropout": 10}


def test_a_corrupted_sensor_frame_is_a_crc_fault_and_the_cycle_incomplete():
    w, codec = wire(), SensorCodec()
    ys = readings(10)
    out = []
    for k, y in enumerate(ys):
        msgs = frames_of(codec, y, k, k * T)
        if k == 5:
            msgs[1].data[3] ^= 0x01
        for m in msgs:
            out += w.feed(m, k * T)
    kinds = [e.kind for e in out if isinstance(e, FrameEvent)]
    assert kinds == ["crc", "timeout"]
    states = [e for e in out if isinstance(e, StateEvent)]
    assert [e.seq for e in states] == [0, 1, 2, 3, 4, 6, 7, 8, 9]


def test_state_frames_are_not_this_wires_input():
    from dbc.codec import Codec, TruckStateFrame

    w = wire()
    msgs = Codec().encode_state(TruckStateFrame(seq=1, x=np.zeros(22), speed=10.0))
    for m in msgs:
        assert w.feed(m, 0.0) == []
    assert w.state_frames_ignored == len(msgs)


def test_receive_filters_admit_the_sensor_pgns():
    from dbc import database as dbm

    pgns = {f["can_id"] >> 8 for f in wire().receive_filters()}
    for name in (*dbm.SENSOR_MESSAGES, dbm.SPEED_MESSAGE, dbm.COMMAND_MESSAGE):
        assert SensorCodec().codec.layouts[name].pgn in pgns


def test_config_selects_the_wire_and_names_bad_keys(tmp_path):
    cfg = load_config(None, {"estimation": {"estimator": "kalman"}})
    assert isinstance(make_wire(cfg, P), SensorWire)
    assert not isinstance(make_wire(load_config(None), P), SensorWire)
    bad = tmp_path / "s.yaml"
    bad.write_text("name: x\n")
    with pytest.raises(ConfigError, match=r"estimation\.sensors: .*s\.yaml.*missing key"):
        load_config(None, {"estimation": {"estimator": "kalman", "sensors": str(bad)}})
    with pytest.raises(ConfigError, match=r"estimation\.estimator: must be one of none, kalman"):
        load_config(None, {"estimation": {"estimator": "ekf"}})
    with pytest.raises(ConfigError, match=r"frame_period 0\.005 s must equal timing\.period"):
        load_config(None, {"estimation": {"estimator": "kalman"},
                           "timing": {"period": 0.01, "deadline": 0.002}})


def test_watchdog_has_a_fault_kind_for_every_monitor_kind():
    from controller.daemon import watchdog as W
    from controller.estimation.monitor import SENSOR_FAULT_KINDS

    assert {f"sensor_{k}" for k in SENSOR_FAULT_KINDS} <= set(W.INPUT_FAULTS)


def test_after_a_sensor_fault_the_estimate_settles_before_it_is_used_again():
    w, codec = SensorWire(P, load_sensors(), period=T, actuation_delay=T, settle_cycles=7), \
        SensorCodec()
    ys = readings(60)
    ys[30:33, CHANNELS.index("height_fl")] = np.nan  # three frames not available
    evs = []
    for k, y in enumerate(ys):
        for m in frames_of(codec, y, k, k * T):
            evs += [e for e in w.feed(m, k * T) if isinstance(e, StateEvent)]
    kinds = [tuple(e.faults) for e in evs]
    assert kinds[:30] == [()] * 30
    assert kinds[30:33] == [("sensor_dropout",)] * 3
    assert kinds[33:40] == [("sensor_settling",)] * 7  # no sensor named: none is faulty now
    assert all(e.sensors == () for e in evs[33:])
    assert kinds[40:] == [()] * 20
    with pytest.raises(ValueError, match="settle_cycles"):
        SensorWire(P, load_sensors(), period=T, actuation_delay=T, settle_cycles=-1)


@pytest.mark.parametrize("last,last_t,seq,t,period,gap", [
    (None, 0.0, 7, 1.0, T, 0),  # the first cycle
    (3, 1.0, 4, 1.0 + T, T, 0),  # the next one
    (3, 1.0, 5, 1.0 + 2 * T, T, 1),  # one lost: bridged
    (14, 1.0, 1, 1.0 + 2 * T, T, 1),  # one lost across the counter's wrap (0..14)
    (3, 1.0, 6, 1.0 + 3 * T, T, None),  # two lost: more than MAX_BRIDGED
    (3, 1.0, 4, 1.0 + 15 * T, T, 0),  # a silence the counter still tells (< a whole turn)
    (3, 1.0, 4, 1.0 + 15.1 * T, T, None),  # long enough for 16 cycles: may have wrapped
    (3, 1.0, 4, 1.0 + 99.0, None, 0),  # lockstep: the counter alone counts
])
def test_bridge_gap_counts_lost_cycles_and_refuses_what_it_cannot_tell(last, last_t, seq, t,
                                                                       period, gap):
    from controller.daemon.sensor_wire import MAX_BRIDGED, bridge_gap

    assert MAX_BRIDGED == 1
    assert bridge_gap(last, last_t, seq, t, period, 15) == gap


def _feed_all(w: SensorWire, codec: SensorCodec, ys: np.ndarray, lost=(), t_of=None):
    evs = []
    for k, y in enumerate(ys):
        if k in lost:
            continue
        t = k * T if t_of is None else t_of(k)
        for m in frames_of(codec, y, k, t):
            evs += [e for e in w.feed(m, t) if isinstance(e, StateEvent)]
    return evs


def test_a_lost_cycle_is_stepped_through_on_readings_interpolated_across_it():
    """Cycle 40 never arrives: the estimator steps through it on the mean of cycles 39 and 41
    (the reference, written out here), so the estimate after it is the uninterrupted one's."""
    w, codec = wire(), SensorCodec()
    ref, _ = make_estimator(P)
    ys = readings(60, seed=3)
    c_fs = P.dampers.failsafe_coefficient
    evs = _feed_all(w, codec, ys, lost={40})
    assert [e.seq for e in evs] == [k % 15 for k in range(60) if k != 40]
    assert all(not e.faults for e in evs)
    q = [codec.quantize(y) for y in ys]
    q[40] = 0.5 * q[39] + 0.5 * q[41]
    for k in range(60):
        ref.update(q[k], -c_fs * ref.x[DEFL_RATE])  # no command sent: the fail-safe law acts
        if k != 40:
            e = evs[k if k < 40 else k - 1]
            np.testing.assert_allclose(e.meas.x, ref.x, rtol=0, atol=1e-12, err_msg=str(k))
    st = w.sensor_stats()
    assert st["bridged_cycles"] == 1 and st["unbridged_gaps"] == 0


def test_two_lost_cycles_or_a_silence_the_counter_cannot_tell_settle_the_estimate():
    settle = 5
    codec = SensorCodec()
    ys = readings(50, seed=4)
    for lost, t_of in (({20, 21}, None),  # two in a row: more than MAX_BRIDGED
                       ((), lambda k: k * T + (0.1 if k >= 20 else 0.0))):  # 100 ms silence
        w = SensorWire(P, load_sensors(), period=T, actuation_delay=T, settle_cycles=settle)
        evs = _feed_all(w, codec, ys, lost=lost, t_of=t_of)
        kinds = [tuple(e.faults) for e in evs]
        first = 20  # index in evs of the first cycle after the gap
        assert kinds[:first] == [()] * first
        # the cycle after the gap and settle - 1 more: not trusted, no sensor named
        assert kinds[first:first + settle + 1] == [("sensor_settling",)] * (settle + 1), kinds
        assert kinds[first + settle + 1:] == [()] * (len(evs) - first - settle - 1)
        assert w.sensor_stats()["unbridged_gaps"] == 1
