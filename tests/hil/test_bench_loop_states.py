"""The state streams of ``truck-hil bench loop --states`` (hil/benchmarks/loop_states.py)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from dbc import database as dbm
from dbc.codec import Codec
from hil.benchmarks import loop as bench
from hil.benchmarks.loop_states import ROAD_SKIP_S, road_states, state_frames
from plant.state import DEFL, DEFL_RATE

N = 400  # 2 s


@pytest.fixture(scope="module")
def road():
    return road_states(N, Codec(), preview=True)


def _is_preview(m) -> bool:
    return m.arbitration_id not in dbm.STATE_IDS


def test_the_road_stream_is_the_offline_loop_s_passive_truck_state_by_state(road):
    """Each cycle's state frames decode to the offline loop's Measurement of that cycle, from
    ROAD_SKIP_S on (a run of its own with passive damping), within the wire's resolution."""
    from controller.registry import make_controller
    from hil.benchmarks.loop_states import _Recorder
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.params import load_params
    from plant.scenarios import build_scenario

    params = load_params()
    exc = build_scenario("random-road", params, PLANT_DT, seed=0,
                         duration=ROAD_SKIP_S + N * 0.005 + 0.1, t_start=0.0)
    rec = _Recorder(make_controller("passive", params))
    run_closed_loop(params, exc, rec)
    codec = Codec()
    k0 = int(round(ROAD_SKIP_S / 0.005))
    for k in (0, 137, N - 1):
        st = codec.decode_state([m for m in road[k] if not _is_preview(m)])
        m = rec.meas[k0 + k]
        assert st.seq == k % 15 and m.t == pytest.approx(ROAD_SKIP_S + k * 0.005)
        np.testing.assert_allclose(st.x[DEFL], m.x[DEFL], atol=1e-4)  # m, 0.1 mm signals
        np.testing.assert_allclose(st.x[DEFL_RATE], m.x[DEFL_RATE], atol=1e-3)
    states = [codec.decode_state([m for m in f if not _is_preview(m)]) for f in road]
    assert np.allclose([s.speed for s in states], 70 / 3.6, atol=0.1)
    rates = np.array([s.x[DEFL_RATE] for s in states])
    assert 0.02 < float(np.sqrt(np.mean(rates ** 2))) < 0.5  # m/s: a road, not a rest


def test_the_road_stream_carries_the_sensor_s_profiles_at_5_hz(road):
    from dbc.preview import PreviewCodec

    pc = PreviewCodec(Codec())
    after = [k for k, f in enumerate(road) if any(_is_preview(m) for m in f)]
    assert len(after) == pytest.approx(N * 0.005 * 5, abs=1)  # 5 profiles/s
    assert np.all(np.diff(after[1:]) == 40)  # the first: the newest delivered at 1 s
    prof = pc.decode([m for m in road[after[2]] if _is_preview(m)])
    assert prof.valid and np.abs(prof.heights).max() > 1e-3  # m: the road ahead, not zeros


def test_an_unknown_stream_is_refused_and_the_bench_reports_the_stream():
    with pytest.raises(ValueError, match="states must be one of synthetic, road, got 'x'"):
        state_frames("x", 1, Codec())
    args = argparse.Namespace(seconds=0.3, controllers="passive", fifo="off", priority=50,
                              floor="off", interface="virtual", channel=None,
                              speculative="on", states="road", preview="on")
    report = bench.run(args)
    (case,) = report["cases"]
    assert case["states"] == "road" and case["preview"]
    assert 0 < case["cycles"] <= case["states_sent"]
    assert ", road states" in bench.format_report(report)
