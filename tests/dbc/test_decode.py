"""dbc.decode: the records of a real log against cantools' own decoding of the same frames."""

from __future__ import annotations

from pathlib import Path

import pytest

from dbc import database as dbm
from dbc.decode import decode_frames, format_record
from dbc.logs import read_messages

FIXTURE = Path(__file__).parents[1] / "fixtures" / "traffic_1s.log"


def test_every_signal_equals_cantools_decoding():
    db = dbm.load_database()
    msgs = list(read_messages(FIXTURE))
    recs = list(decode_frames(msgs))
    assert len(recs) == len(msgs)
    for msg, rec in zip(msgs, recs, strict=True):
        ref = db.get_message_by_frame_id(msg.arbitration_id).decode(msg.data,
                                                                    decode_choices=True)
        assert rec["status"] == "OK", rec
        header = {k: ref.pop(k) for k in ("e2e_crc", "e2e_counter") if k in ref}
        assert rec["counter"] == header.get("e2e_counter"), rec
        assert set(rec["signals"]) == set(ref)
        for name, value in rec["signals"].items():
            want = ref[name]
            if isinstance(value, str) or not isinstance(want, (int, float)):
                assert str(value) == str(want), (name, value, want)
            else:
                assert value == pytest.approx(float(want), abs=1e-9), (name, value, want)


def test_a_repeated_frame_is_marked_and_the_filter_keeps_only_named_messages():
    msgs = list(read_messages(FIXTURE))
    first = msgs[0]
    name = dbm.load_database().get_message_by_frame_id(first.arbitration_id).name
    recs = list(decode_frames([first, first, *msgs[1:20]], names={name}))
    assert {r["name"] for r in recs} == {name}
    assert recs[1]["status"] == "REPEATED"
    line = format_record(recs[0])
    assert name in line and "ctr=" in line
