"""The plant node sends the preview sensor's profiles as RoadPreview1..4; the daemon's wire
dates them in the plant's own time and attaches them to the states (python-can virtual bus)."""

import dataclasses
import uuid

import can
import numpy as np
import pytest

from controller.daemon.wire import DbcWire, StateEvent
from dbc import database as dbm
from hil.offline import PLANT_DT
from hil.plant_node import NodeConfig, NodeConfigError, PlantNode
from plant.params import load_params
from plant.preview import ORACLE_PREVIEW, PreviewSensor, load_preview
from plant.scenarios import build_scenario

P = load_params()


def run(prm, duration=1.0):
    ch = f"preview-{uuid.uuid4().hex}"
    exc = build_scenario("bump-double", P, PLANT_DT, duration=duration, t_start=0.2)
    plant_bus = can.Bus(interface="virtual", channel=ch)
    listener = can.Bus(interface="virtual", channel=ch)
    sensor = PreviewSensor(prm, exc)
    cfg = NodeConfig(clock="lockstep", lockstep_wait=0.0005, lockstep_failsafe_wait=0.0005)
    try:
        node = PlantNode(P, exc, plant_bus, cfg, preview=sensor)
        node.run()
        frames = []
        while (m := listener.recv(0.0)) is not None:
            frames.append(m)
    finally:
        plant_bus.shutdown()
        listener.shutdown()
    return node, sensor, frames


def test_profiles_reach_the_states_dated_in_the_plant_time():
    # seed 0: profile 2 drops out
    prm = dataclasses.replace(load_preview(), dropout_probability=0.2, seed=0)
    node, sensor, frames = run(prm)
    wire = DbcWire()
    events = [e for m in frames for e in wire.feed(m, 0.0) if isinstance(e, StateEvent)]
    assert len(events) == node.summary()["states_sent"] == 241
    n_prof = int((1.2 - prm.latency) * prm.update_rate + 1e-9) + 1
    assert node.previews_sent == n_prof == wire.preview_stats()["profiles"] == 6
    ids = [m.arbitration_id for m in frames if m.arbitration_id in dbm.PREVIEW_IDS]
    assert len(ids) == 4 * n_prof
    with_preview = [e for e in events if e.meas.preview is not None]
    first = 1 + int(round(prm.latency / 0.005))  # delivered at state 10, dated from state 11
    assert [e.seq for e in events[:first + 1]][-1] == first % 15
    assert all(e.meas.preview is None for e in events[:first])
    assert len(with_preview) == len(events) - first
    for k, e in enumerate(events[first:], start=first):
        p = e.meas.preview
        i = sensor.index_at(k * 0.005 - 0.005)  # the newest profile sent before state k
        want = sensor.profile(i)
        # the date in the plant's clock: state k is at t = k * 5 ms (meas.t is an epoch bus
        # timestamp: float64 resolves 2.4e-7 s there)
        assert e.meas.t - p.t == pytest.approx(k * 0.005 - want.t, abs=1e-6)
        assert p.valid == want.valid and p.ds == want.ds
        assert np.abs(p.heights - want.heights).max() <= 0.0005 + 1e-12
    assert {e.meas.preview.valid for e in with_preview} == {True, False}


def test_settings_that_do_not_fit_the_wire_are_refused():
    exc = build_scenario("bump-double", P, PLANT_DT, duration=0.1, t_start=0.1)
    bus = can.Bus(interface="virtual", channel=f"preview-{uuid.uuid4().hex}")
    try:
        for prm, match in (
                (load_preview(ORACLE_PREVIEW), "oracle preview is offline only"),
                (dataclasses.replace(load_preview(), update_rate=10.0), "above the DBC's 5"),
                (dataclasses.replace(load_preview(), spacing=0.5), "gives 21 points per track"),
                (dataclasses.replace(load_preview(), range=3.0, spacing=0.33), "not a multiple"),
                (dataclasses.replace(load_preview(), latency=0.3), "must stay within 0.255 s")):
            with pytest.raises(NodeConfigError, match=match):
                PlantNode(P, exc, bus, NodeConfig(clock="lockstep"), preview=prm)
    finally:
        bus.shutdown()
