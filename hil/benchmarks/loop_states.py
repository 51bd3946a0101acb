"""The state streams ``truck-hil bench loop`` sends (``--states``): frames per state cycle.

``synthetic`` (the default): sinusoidal deflections of 30 mm at 1.3-3.1 Hz and, with preview, a
profile of 20 mm waves after every PREVIEW_EVERY-th state, its heights new each time: a stream
that never settles, so the solver works on every cycle. ``road``: the loaded truck on the random
road (ISO 8608 class B, 70 km/h, seed 0) under passive damping, from the offline loop
(hil.offline), and with preview the look-ahead sensor's profiles (plant/params/preview.yaml) as
the plant node sends them (hil.plant_frames.PreviewFrames): the states a daemon meets on the
road, so its solver's cost is the closed loop's rather than the worst case's.
"""

from __future__ import annotations

import can
import numpy as np

STATE_KINDS = ("synthetic", "road")
PREVIEW_EVERY = 40  # states between road preview profiles (200 ms, the DBC's cycle)
ROAD_SKIP_S = 1.0  # s of the offline run left out at its start (the truck settling)


def state_frames(kind: str, n: int, codec, preview: bool = False) -> list[list[can.Message]]:
    """The n states' frames of stream ``kind`` (STATE_KINDS), each state's frames followed by a
    preview profile's four where one is sent after it (``preview``)."""
    if kind == "synthetic":
        return synthetic_states(n, codec, preview)
    if kind == "road":
        return road_states(n, codec, preview)
    raise ValueError(f"bench loop: states must be one of {', '.join(STATE_KINDS)}, got {kind!r}")


def synthetic_states(n: int, codec, preview: bool = False) -> list[list[can.Message]]:
    """The synthetic stream (module docstring); profile age 55 ms."""
    from dbc.codec import TruckStateFrame
    from dbc.preview import PreviewCodec
    from plant.preview import RoadPreview
    from plant.state import DEFL, DEFL_RATE

    pc = PreviewCodec(codec) if preview else None
    w = 2 * np.pi * np.array([1.3, 1.7, 2.9, 3.1])
    ph = np.array([0.0, 1.0, 2.0, 3.0])
    out = []
    for k in range(n):
        t = k * 0.005
        x = np.zeros(22)
        x[DEFL] = 0.03 * np.sin(w * t + ph)
        x[DEFL_RATE] = 0.03 * w * np.cos(w * t + ph)
        out.append(codec.encode_state(TruckStateFrame(seq=k, x=x, speed=20.0)))
        if pc is not None and k % PREVIEW_EVERY == 0:
            i = k // PREVIEW_EVERY
            h = 0.02 * np.sin(0.7 * np.arange(11)[None, :] + np.array([[0.0], [0.4]]) + i)
            out[-1] += pc.encode(RoadPreview(t=0.0, ds=1.0, heights=np.round(h, 3)), i, 0.055)
    return out


class _Recorder:
    """Passive damping that keeps every Measurement it is given (the offline loop's states)."""

    name = "recorder"

    def __init__(self, inner) -> None:
        self.inner = inner
        self.meas: list = []  # Measurement per call

    def reset(self) -> None:
        self.inner.reset()
        self.meas.clear()

    def command(self, meas) -> np.ndarray:
        self.meas.append(meas)
        return self.inner.command(meas)


def road_states(n: int, codec, preview: bool = False) -> list[list[can.Message]]:
    """The road stream (module docstring): n states from ROAD_SKIP_S on."""
    from controller.registry import make_controller
    from dbc.codec import TruckStateFrame
    from dbc.timing import CYCLE
    from hil.offline import PLANT_DT, run_closed_loop
    from hil.plant_frames import PreviewFrames
    from plant.params import load_params
    from plant.preview import load_preview, sensor_for
    from plant.scenarios import build_scenario

    params = load_params()
    exc = build_scenario("random-road", params, PLANT_DT, seed=0,
                         duration=n * CYCLE + ROAD_SKIP_S + 0.1, t_start=0.0)
    rec = _Recorder(make_controller("passive", params))
    run_closed_loop(params, exc, rec)
    k0 = int(round(ROAD_SKIP_S / CYCLE))
    meas = rec.meas[k0:k0 + n]
    if len(meas) < n:
        raise ValueError(f"bench loop: the road run gave {len(meas)} of {n} states")
    pf = PreviewFrames(sensor_for(load_preview(), exc), codec, CYCLE) if preview else None
    out = []
    for k, m in enumerate(meas):
        msgs = codec.encode_state(TruckStateFrame(seq=k, x=np.asarray(m.x), speed=m.speed))
        if pf is not None:
            msgs += pf.frames(float(m.t))
        out.append(msgs)
    return out
