"""Frame builders shared by the daemon fuzzes (tests/controller/test_daemon_fuzz_vcan.py,
lockstep; tests/controller/test_daemon_fuzz_realtime_vcan.py, real time): raw frames, ids from
other source addresses, ids of no DBC message, status frames from a foreign source."""

from __future__ import annotations

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import Codec, ControllerStatus, DamperStatus
from dbc.e2e import E2EStatus

CODEC = Codec()
STATE_NAMES = dbm.STATE_MESSAGES
PREVIEW_NAMES = dbm.PREVIEW_MESSAGES
INPUT_NAMES = STATE_NAMES + PREVIEW_NAMES
INPUT_IDS = dbm.STATE_IDS + dbm.PREVIEW_IDS
STATUS_NAMES = (dbm.DAMPER_STATUS_MESSAGE, dbm.CONTROLLER_STATUS_MESSAGE)
# a rejected state frame's E2E verdict -> the daemon's input fault kind (controller/daemon/wire.py)
FRAME_FAULT = {E2EStatus.WRONG_CRC: "crc", E2EStatus.WRONG_LENGTH: "length",
               E2EStatus.WRONG_SOURCE: "wrong_source", E2EStatus.WRONG_SEQUENCE: "missing",
               E2EStatus.REPEATED: "repeated", E2EStatus.OUT_OF_RANGE: "out_of_range"}


def msg(fid: int, data, extended: bool = True) -> can.Message:
    data = bytes(data)
    return can.Message(arbitration_id=fid, is_extended_id=extended, data=data, dlc=len(data))


def with_id(m: can.Message, fid: int, extended: bool = True) -> can.Message:
    return msg(fid, m.data, extended)


def other_source(rng: np.random.Generator, fid: int) -> int:
    """``fid`` with a random source address other than its own (J1939: the low byte)."""
    sa = int(rng.integers(0, 256))
    if sa == (fid & 0xFF):
        sa ^= 1
    return (fid & ~0xFF) | sa


def unknown_id(rng: np.random.Generator) -> int:
    """A random 29-bit id whose PGN is no DBC message's: near an input id (neighbouring PGN,
    a flipped PF / EDP / DP bit) or anywhere."""
    while True:
        base = INPUT_IDS[int(rng.integers(0, len(INPUT_IDS)))]
        choice = int(rng.integers(0, 3))
        if choice == 0:  # neighbouring PGN (group extension), same source and priority
            fid = base + (int(rng.integers(-8, 9)) << 8)
        elif choice == 1:  # PF or EDP/DP changed
            fid = base ^ (1 << int(rng.integers(16, 26)))
        else:
            fid = int(rng.integers(0, 1 << 29))
        if dbm.j1939_fields(fid)[1] not in CODEC.by_pgn:
            return fid


def foreign_status(rng: np.random.Generator) -> can.Message:
    """A DamperStatus or ControllerStatus frame (valid E2E) from another source address: the
    daemon's ``foreign_status`` (counted, no input fault)."""
    if rng.random() < 0.5:
        m = CODEC.encode_damper_status(DamperStatus(rng.uniform(-2000.0, 2000.0, 4),
                                                    rng.random(4) < 0.5))
    else:
        m = CODEC.encode_controller_status(ControllerStatus())
    return with_id(m, other_source(rng, m.arbitration_id))
