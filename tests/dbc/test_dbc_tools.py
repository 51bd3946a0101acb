"""CLI tools on the committed 1 s fixture: truck-hil decode, cantools decode, budget, table,
record; the fixture is reproducible from the project's own generator."""

import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from dbc import database as dbm
from dbc.bus import open_bus
from dbc.codec import Codec, DamperCommand
from dbc.decode import frame_table
from dbc.logs import read_messages, write_messages
from dbc.traffic import simulated_traffic
from hil.cli import main

ROOT = Path(__file__).parents[2]
FIXTURE = ROOT / "tests" / "fixtures" / "traffic_1s.log"


def test_fixture_is_reproducible(tmp_path):
    out = tmp_path / "again.log"
    write_messages(out, simulated_traffic(1.0))
    assert out.read_text() == FIXTURE.read_text()
    lines = FIXTURE.read_text().splitlines()
    assert len(lines) == 200 * 6 + 20 + 10  # 5 state frames + 1 command per cycle, statuses
    ts = [float(line.split(")")[0][1:]) for line in lines]
    assert 0.99 <= ts[-1] - ts[0] <= 1.0


def test_truck_hil_decode_json(capsys):
    assert main(["decode", str(FIXTURE), "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    frames, summary = lines[:-1], lines[-1]["summary"]
    assert len(frames) == 1230 and summary["frames"] == 1230
    assert all(f["status"] == "OK" for f in frames)
    names = {f["name"] for f in frames}
    # the fixture was recorded without a preview sensor, with the plant's state outputs: every
    # other message is in it
    assert names == {m.name for m in dbm.load_database().messages} - set(
        dbm.PREVIEW_MESSAGES) - set(dbm.SENSOR_MESSAGES) - {dbm.SPEED_MESSAGE}
    cmd = next(f for f in frames if f["name"] == "DamperCommand")
    assert cmd["signals"]["mode"] == "PASSIVE" and cmd["units"]["force_fl"] == "N"
    assert summary["status"]["TruckStateDefl"] == {"OK": 200}


def test_truck_hil_decode_text_filter_and_bad_frames(tmp_path, capsys):
    msgs = list(read_messages(FIXTURE))[:40]
    msgs[6].data = bytearray(msgs[6].data)
    msgs[6].data[3] ^= 1  # corrupt one frame of cycle 1
    path = tmp_path / "bad.asc"  # another python-can format
    write_messages(path, msgs)
    assert main(["decode", str(path), "--message", "TruckStateDefl"]) == 0
    out = capsys.readouterr().out.splitlines()
    assert len(out) == 7 and all("TruckStateDefl" in line for line in out)
    assert "WRONG_CRC" in out[1] and "defl_fl=" in out[0]
    assert main(["decode", str(path), "--message", "Nope"]) == 2
    assert main(["decode", str(tmp_path / "missing.log")]) == 2


def test_cantools_decodes_the_same_log():
    proc = subprocess.run([sys.executable, "-m", "cantools", "decode", "--single-line",
                           str(dbm.DEFAULT_DBC)], input=FIXTURE.read_text(), text=True,
                          capture_output=True, timeout=120, check=True)
    lines = proc.stdout.splitlines()
    assert len(lines) == 1230
    assert not [x for x in lines if "Unknown frame id" in x or "::" not in x]
    assert sum("DamperCommand(" in x for x in lines) == 200
    assert sum("TruckStateAxle(" in x for x in lines) == 200
    first = next(x for x in lines if "TruckStateDefl(" in x)
    assert "defl_fl: -0.0264 m" in first and "speed: 19.4" in first


def test_budget_command(capsys):
    assert main(["dbc", "budget", "--json"]) == 0
    b = json.loads(capsys.readouterr().out)
    assert b["bus_load_pct"] <= 40.0
    assert main(["dbc", "budget"]) == 0
    assert "40.00 %" in capsys.readouterr().out


def test_docs_frame_table_is_the_generated_one(capsys):
    assert main(["dbc", "table"]) == 0
    table = capsys.readouterr().out
    assert table == frame_table()
    assert "| DamperCommand | 0x08FF202F | 0xFF20 | 2 |" in table
    assert table in (ROOT / "docs" / "dbc.md").read_text(), \
        "docs/dbc.md is stale: paste the output of `truck-hil dbc table`"


def test_record_then_decode_live_virtual_bus(tmp_path):
    out = tmp_path / "rec.log"
    done = {}

    def run():
        done["rc"] = main(["record", "--interface", "virtual", "--channel", "dbc-rec",
                           "--output", str(out), "--duration", "1.5"])

    th = threading.Thread(target=run)
    th.start()
    bus = open_bus("virtual", "dbc-rec")
    codec = Codec()
    sent = 0
    try:  # keep sending until the recorder stops (it may open its bus late on a busy machine)
        while th.is_alive() and sent < 1000:
            bus.send(codec.encode_command(DamperCommand(seq=sent, forces=np.zeros(4))))
            sent += 1
            time.sleep(0.005)
    finally:
        bus.shutdown()
    th.join(timeout=5)
    assert done.get("rc") == 0
    got = list(read_messages(out))
    assert 0 < len(got) <= sent and all(m.arbitration_id == dbm.ID_COMMAND for m in got)
    counters = [m.data[1] & 0x0F for m in got]  # consecutive: nothing lost once recording
    assert all((b - a) % 15 == 1 for a, b in zip(counters, counters[1:], strict=False))


def test_decode_live_virtual_bus(capsys):
    done = {}

    def run():
        done["rc"] = main(["decode", "--interface", "virtual", "--channel", "dbc-live",
                           "--json", "--count", "5", "--duration", "10"])

    th = threading.Thread(target=run)
    th.start()
    bus = open_bus("virtual", "dbc-live")
    codec = Codec()
    try:  # one state cycle every 50 ms until the decoder has its 5 frames
        k = 0
        while th.is_alive() and k < 200:
            st = simulated_traffic_state()
            st.seq = k
            for m in codec.encode_state(st):
                bus.send(m)
            k += 1
            time.sleep(0.05)
    finally:
        bus.shutdown()
    th.join(timeout=5)
    assert done.get("rc") == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert len(lines) == 6 and lines[-1]["summary"]["frames"] == 5
    assert {x["name"] for x in lines[:5]} <= set(dbm.STATE_MESSAGES)
    assert all(x["status"] == "OK" for x in lines[:5])


def simulated_traffic_state():
    from dbc.traffic import simulated_state
    return simulated_state(3)


def test_decode_needs_a_source():
    assert main(["decode"]) == 2


@pytest.mark.parametrize("suffix", [".blf", ".asc", ".csv", ".trc"])
def test_decode_reads_other_python_can_formats(tmp_path, capsys, suffix):
    path = tmp_path / f"traffic{suffix}"
    write_messages(path, list(read_messages(FIXTURE))[:120])
    assert main(["decode", str(path), "--json"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert lines[-1]["summary"]["frames"] == 120
    assert all(x["status"] == "OK" for x in lines[:-1])
