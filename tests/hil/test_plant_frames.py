"""hil/plant_frames.py alone (no bus, no run): the messages the plant node sends. The
frames of whole runs: tests/hil/test_plant_node*.py."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dbc import database as dbm
from dbc.codec import Codec, DamperMode
from hil.faults import fault_from_dict
from hil.offline import PLANT_DT
from hil.plant_config import NodeConfig, NodeConfigError
from hil.plant_frames import (
    PreviewFrames,
    SensorFrames,
    StateFrames,
    check_state_outputs,
    status_message,
)
from plant.params import load_params
from plant.preview import PreviewSensor, load_preview
from plant.scenarios import build_scenario
from plant.sensors.params import load_sensors
from plant.state import DEFL_RATE
from plant.truck import TruckPlant

P = load_params()
CODEC = Codec()
EXC = build_scenario("bump-double", P, PLANT_DT, duration=0.5, t_start=0.1)
PLANT = TruckPlant(P, "semi-active")


def test_a_state_goes_out_as_its_five_frames_with_the_velocity_as_sent():
    out = StateFrames(PLANT, CODEC)
    s = PLANT.initial_state()
    msgs, v = out.frames(7, EXC, 0, s)
    assert [m.arbitration_id for m in msgs] == [
        CODEC.layouts[name].frame_id for name in dbm.STATE_MESSAGES]
    back = CODEC.decode_state(msgs)
    assert back.seq == 7 % 15 and out.clipped == 0
    np.testing.assert_allclose(v, back.x[DEFL_RATE], atol=0, rtol=0)


def test_a_value_beyond_the_dbc_range_is_clipped_and_counted():
    out = StateFrames(PLANT, CODEC)
    s = PLANT.initial_state().copy()
    s[:] += 1e3  # far outside every state signal's range
    msgs, _ = out.frames(0, EXC, 0, s)
    assert out.clipped == 1
    x = CODEC.decode_state(msgs).x
    assert np.all(np.isfinite(x))
    at_limit = np.isclose(x, out._x_hi, rtol=1e-3) | np.isclose(x, out._x_lo, rtol=1e-3)
    assert at_limit.any() and np.all((x >= out._x_lo - 1e-6) & (x <= out._x_hi + 1e-6))


def test_each_preview_profile_goes_out_once():
    sensor = PreviewSensor(dataclasses.replace(load_preview(), dropout_probability=0.0), EXC)
    out = PreviewFrames(sensor, CODEC, 0.005)
    t = next(t for t in EXC.t if sensor.index_at(float(t)) >= 0)
    first = out.frames(float(t))
    assert len(first) == 4 and {m.arbitration_id for m in first} == {
        CODEC.layouts[n].frame_id for n in dbm.PREVIEW_MESSAGES}
    assert out.frames(float(t)) == [] and out.sent == 1 and out.out_of_range == 0


def test_a_preview_the_wire_cannot_carry_is_refused_by_name():
    bad = dataclasses.replace(load_preview(), update_rate=1000.0)
    with pytest.raises(NodeConfigError, match="update_rate"):
        PreviewFrames(PreviewSensor(bad, EXC), CODEC, 0.005)
    PreviewFrames(None, CODEC, 0.005)  # no sensor: nothing to check


@pytest.mark.parametrize("mode", [DamperMode.COMMANDED, DamperMode.FAILSAFE_TIMEOUT])
def test_status_carries_the_mode_and_the_saturation_flags(mode):
    sat = np.array([True, False, False, True])
    st = CODEC.decode_damper_status(status_message(PLANT, CODEC, PLANT.initial_state(), sat,
                                                   mode))
    assert DamperMode(st.mode) is mode and np.asarray(st.saturated).tolist() == sat.tolist()


def test_sensor_inputs_need_the_sensor_outputs():
    check_state_outputs(None, [])
    with pytest.raises(NodeConfigError, match="outputs 'sensors'"):
        check_state_outputs(load_sensors(), [])
    stuck = fault_from_dict({"kind": "sensor_stuck", "channel": "height_fl", "start": 0.1,
                             "stop": 0.2})
    with pytest.raises(NodeConfigError, match="outputs 'sensors'"):
        check_state_outputs(None, [stuck])


def test_a_sensor_set_at_another_period_is_refused_by_name():
    cfg = NodeConfig(outputs="sensors", period=0.01)
    with pytest.raises(NodeConfigError, match="frame_period"):
        SensorFrames(cfg, PLANT, EXC, CODEC, load_sensors(), [])


def test_one_frame_of_readings_per_cycle_and_a_dropped_frame_is_counted():
    cfg = NodeConfig(outputs="sensors", sensor_seed=1)
    drop = fault_from_dict({"kind": "sensor_frame_drop", "frames": [dbm.SENSOR_MESSAGES[0]],
                            "start": 0.0, "stop": 1.0})
    out = SensorFrames(cfg, PLANT, EXC, CODEC, None, [drop])
    s = PLANT.initial_state()
    for k in range(0, 3):
        out.push(2 * k, s)
    msgs = out.frames(0, 0.0)
    # cycle 0: the speed frame (its first sample) and the sensor messages but the dropped one
    assert len(msgs) == 1 + len(dbm.SENSOR_MESSAGES) - 1
    assert out.frames_dropped == 1 and out.speed_frames_sent == 1 and len(out.readings) == 1
