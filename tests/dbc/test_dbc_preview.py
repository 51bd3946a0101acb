"""Road preview frames (dbc/preview.py): layout, round trip, E2E faults, partial profiles."""

import can
import numpy as np
import pytest

from dbc import database as dbm
from dbc.codec import Codec, SignalRangeError
from dbc.preview import MAX_POINTS, PreviewAssembler, PreviewCodec
from dbc.receiver import FrameReceiver
from plant.preview import RoadPreview

CODEC = Codec()
PC = PreviewCodec(CODEC)


def profile(n=11, ds=1.0, seed=0, valid=True):
    h = np.random.default_rng(seed).uniform(-0.12, 0.12, (2, n))
    return RoadPreview(t=0.0, ds=ds, heights=h if valid else np.zeros((2, n)), valid=valid)


def feed_all(msgs, asm=None, rx=None):
    rx = rx or FrameReceiver(CODEC)
    asm = asm or PreviewAssembler(PC)
    out = [p for m in msgs if (p := asm.feed(rx.check(m))) is not None]
    return out, asm


def test_round_trip_quantises_heights_to_1_mm():
    for n, ds, seq in ((11, 1.0, 7), (4, 0.25, 29), (1, 3.15, 0)):
        p = profile(n, ds, seed=n)
        msgs = PC.encode(p, seq, age=0.055, timestamp=2.0)
        assert [m.arbitration_id for m in msgs] == list(dbm.PREVIEW_IDS)
        assert {m.data[1] & 0x0F for m in msgs} == {seq % 15}  # one counter per profile
        w = PC.decode(msgs)
        assert (w.seq, w.valid, w.ds, w.age, w.timestamp) == (seq % 15, True, ds, 0.055, 2.0)
        assert w.heights.shape == (2, n)
        assert np.abs(w.heights - p.heights).max() <= 0.0005 + 1e-12
        np.testing.assert_allclose(w.heights, np.round(p.heights * 1000) / 1000, atol=1e-15)
        r = w.dated(1.5)
        assert r.t == 1.5 and r.ds == ds and r.valid


def test_frames_agree_with_cantools():
    p = profile()
    msgs = PC.encode(p, 3, age=0.1)
    db = dbm.load_database()
    got = {}
    for m in msgs:
        got.update(db.decode_message(m.arbitration_id | 0x80000000, m.data))
    assert got["preview_points"] == 11 and got["preview_valid"] == 1
    assert got["preview_spacing"] == pytest.approx(1.0) and got["preview_age"] == pytest.approx(0.1)
    for j in range(MAX_POINTS):
        assert got[f"height_l{j}"] == pytest.approx(round(p.heights[0, j] * 1000) / 1000)
        assert got[f"height_r{j}"] == pytest.approx(round(p.heights[1, j] * 1000) / 1000)


def test_invalid_profile_goes_out_as_zeros():
    w = PC.decode(PC.encode(profile(valid=False), 1, age=0.0))
    assert not w.valid and not w.heights.any() and w.heights.shape == (2, 11)


@pytest.mark.parametrize("prof, age, err, match", [
    (profile(12), 0.0, ValueError, "12 points per track does not fit"),
    (profile(5, ds=0.33), 0.0, ValueError, "spacing 0.33 m is not a multiple"),
    (profile(5, ds=4.0), 0.0, SignalRangeError, "preview_spacing = 4.0"),
    (profile(), 0.3, SignalRangeError, "preview_age = 0.3"),
    (profile(), -0.01, SignalRangeError, "preview_age"),
    (RoadPreview(0.0, 1.0, np.full((2, 3), 0.2)), 0.0, SignalRangeError, "height_l0 = 0.2"),
])
def test_encode_refuses_what_does_not_fit(prof, age, err, match):
    with pytest.raises(err, match=match):
        PC.encode(prof, 0, age)


def test_frames_in_any_order_complete_one_profile():
    msgs = PC.encode(profile(), 4, 0.05)
    out, asm = feed_all([msgs[2], msgs[0], msgs[3], msgs[1]])
    assert len(out) == 1 and asm.counts["profiles"] == 1 and out[0].seq == 4


def test_every_bit_flip_is_a_bad_frame_and_no_profile():
    good = PC.encode(profile(), 5, 0.05)
    for f in range(4):
        for bit in range(0, 64, 7):
            msgs = [can.Message(arbitration_id=m.arbitration_id, is_extended_id=True,
                                data=bytearray(m.data)) for m in good]
            msgs[f].data[bit // 8] ^= 1 << (bit % 8)
            out, asm = feed_all(msgs)
            assert out == [] and asm.counts["bad_frame"] == 1, (f, bit)


def test_partial_profiles_are_dropped_and_the_next_one_is_taken():
    rx, asm = FrameReceiver(CODEC), PreviewAssembler(PC)
    p5 = PC.encode(profile(seed=5), 5, 0.05)
    p6 = PC.encode(profile(seed=6), 6, 0.05)
    out, _ = feed_all(p5[:2] + p5[3:] + p6, asm, rx)  # RoadPreview3 of profile 5 lost
    assert [w.seq for w in out] == [6] and asm.counts["partial"] == 1
    assert "profile 5 incomplete" in asm.last_error


def test_wrong_source_length_and_spread():
    good = PC.encode(profile(), 2, 0.05)
    other = can.Message(arbitration_id=(good[0].arbitration_id & ~0xFF) | 0x47,
                        is_extended_id=True, data=good[0].data)
    short = can.Message(arbitration_id=good[1].arbitration_id, is_extended_id=True,
                        data=good[1].data[:7])
    rx = FrameReceiver(CODEC)
    out, asm = feed_all([other, short], rx=rx)
    assert out == [] and asm.counts["bad_frame"] == 2
    assert {s.name for s in rx.counts["RoadPreview1"]} == {"WRONG_SOURCE"}
    assert {s.name for s in rx.counts["RoadPreview2"]} == {"WRONG_LENGTH"}
    spread = PC.encode(profile(), 3, 0.05)
    for i, m in enumerate(spread):
        m.timestamp = 10.0 + 0.05 * i  # 150 ms from first to last frame
    out, asm = feed_all(spread)
    assert out == [] and asm.counts["partial"] == 1 and "spread" in asm.last_error


def test_inconsistent_header_is_counted():
    vals = PC.values(profile(11), 0.05)
    vals[PC._slot.index("preview_points")] = 5.0  # heights beyond j = 4 are not zero
    datas = PC.group.pack(vals, [1] * 4)
    msgs = [can.Message(arbitration_id=i, is_extended_id=True, data=d)
            for i, d in zip(PC.ids, datas, strict=True)]
    out, asm = feed_all(msgs)
    assert out == [] and asm.counts["bad_header"] == 1
    assert "beyond preview_points = 5" in asm.last_error
