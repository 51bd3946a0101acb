"""The daemon's wire decodes the road preview into Measurement.preview (controller/daemon/wire.py):
dated at the next state, stale after the timeout, bad and partial profiles counted, logged and
ignored, never a watchdog fault."""

from __future__ import annotations

import can
import numpy as np

from controller.daemon.wire import DbcWire, FrameEvent, StateEvent
from dbc import database as dbm
from dbc.codec import Codec, TruckStateFrame
from dbc.preview import PreviewCodec
from plant.preview import RoadPreview

CODEC = Codec()
PC = PreviewCodec(CODEC)
X = np.zeros(22)


def state_msgs(seq, ts):
    msgs = CODEC.encode_state(TruckStateFrame(seq=seq, x=X, speed=19.4))
    for m in msgs:
        m.timestamp = ts
    return msgs


def preview_msgs(seq, age, heights=None, ts=0.0):
    h = np.full((2, 11), 0.01) if heights is None else heights
    msgs = PC.encode(RoadPreview(t=0.0, ds=1.0, heights=h), seq, age)
    for m in msgs:
        m.timestamp = ts
    return msgs


class Run:
    """A wire fed state cycle by state cycle, with the preview frames between them."""

    def __init__(self) -> None:
        self.wire = DbcWire()
        self.logged: list[dict] = []
        self.wire.preview_log = lambda level, event, **f: self.logged.append(
            {"level": level, "event": event, **f})
        self.n = 0

    def feed(self, msgs) -> list:
        out = []
        for m in msgs:
            out += self.wire.feed(m, 100.0)
        return out

    def state(self) -> StateEvent:
        t = 1000.0 + 0.005 * self.n
        evs = self.feed(state_msgs(self.n, t))
        self.n += 1
        st = [e for e in evs if isinstance(e, StateEvent)]
        assert len(st) == 1 and not [e for e in evs if isinstance(e, FrameEvent)]
        return st[0]


def test_no_preview_until_one_arrives_then_dated_at_the_next_state():
    r = Run()
    assert r.state().meas.preview is None
    assert r.feed(preview_msgs(0, age=0.055)) == []  # no event of any kind
    ev = r.state()
    p = ev.meas.preview
    assert p is not None and p.valid and p.ds == 1.0 and p.heights.shape == (2, 11)
    assert p.t == ev.meas.t - 0.055
    np.testing.assert_allclose(p.heights, 0.01)
    later = [r.state().meas for _ in range(3)]
    # the age grows one cycle per state, so the date stays the same in the sender's clock
    for k, m in enumerate(later, start=1):
        assert m.preview.t == m.t - (0.055 + 0.005 * k)


def test_stale_preview_becomes_none_and_a_new_one_takes_over():
    r = Run()
    r.state()
    r.feed(preview_msgs(0, age=0.1))
    timeout = r.wire.preview_timeout
    assert timeout == 3 * 0.2
    n_fresh = int(round((timeout - 0.1) / 0.005)) + 1  # elapsed 0.1 .. 0.6 s
    seen = [r.state().meas.preview for _ in range(n_fresh + 2)]
    assert all(p is not None for p in seen[:n_fresh]) and seen[n_fresh:] == [None, None]
    assert r.wire.preview_stats()["stale"] == 1
    r.feed(preview_msgs(1, age=0.05, heights=np.full((2, 11), -0.02)))
    p = r.state().meas.preview
    assert p is not None and p.heights.max() == -0.02


def test_bad_and_partial_profiles_are_counted_logged_and_ignored():
    r = Run()
    r.state()
    r.feed(preview_msgs(0, age=0.05))
    good = r.state().meas.preview
    bad = preview_msgs(1, age=0.05, heights=np.full((2, 11), 0.05))
    bad[2].data[5] ^= 0x10  # CRC error in RoadPreview3
    assert r.feed(bad) == []
    p = r.state().meas.preview
    assert p is not None and np.array_equal(p.heights, good.heights)  # the old one holds
    r.feed(preview_msgs(2, age=0.05)[:3])  # RoadPreview4 of profile 2 never comes
    r.feed(preview_msgs(3, age=0.05, heights=np.full((2, 11), 0.03)))
    assert r.state().meas.preview.heights.max() == 0.03
    c = r.wire.preview_stats()
    assert c["bad_frame"] == 1 and c["partial"] == 2 and c["profiles"] == 2
    kinds = [e["kind"] for e in r.logged]
    assert kinds == ["bad_frame", "partial", "partial"]
    assert all(e["event"] == "preview_ignored" and e["level"] == "warning" for e in r.logged)
    assert "WRONG_CRC" in r.logged[0]["detail"]


def test_logging_is_rate_limited_but_counting_is_not():
    r = Run()
    r.wire.preview_log_every = 50
    frame = preview_msgs(0, age=0.05)[0]
    for _ in range(120):
        m = can.Message(arbitration_id=frame.arbitration_id, is_extended_id=True,
                        data=bytearray(frame.data[:7]))
        r.feed([m])
    assert r.wire.preview_stats()["bad_frame"] == 120
    assert [e["count"] for e in r.logged] == [*range(1, 11), 50, 100]


def test_invalid_profile_reaches_the_controller_as_invalid():
    r = Run()
    r.state()
    msgs = PC.encode(RoadPreview(t=0.0, ds=0.5, heights=np.zeros((2, 6)), valid=False), 0, 0.0)
    r.feed(msgs)
    p = r.state().meas.preview
    assert p is not None and not p.valid and p.n == 6 and p.t == 1000.005
    assert r.wire.preview_stats()["invalid"] == 1


def test_receive_filters_admit_the_preview_pgns():
    wire = DbcWire()
    pgns = {f["can_id"] >> 8 for f in wire.receive_filters()}
    assert {CODEC.layouts[n].pgn for n in dbm.PREVIEW_MESSAGES} <= pgns
