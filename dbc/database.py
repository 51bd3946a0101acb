"""The DBC (dbc/truck_suspension.dbc) and the constants other rooms need without parsing it.

The DBC is the contract; the constants below are a convenience for the daemon's TX whitelist and
the fault injectors, and tests/dbc/test_database.py checks every one of them against the DBC.
J1939 29-bit identifier (SAE J1939-21): priority (3 bits) | EDP | DP | PF (8) | PS (8) | SA (8);
our own PGNs are Proprietary B (PF = 0xFF, PDU2 broadcast, PS = group extension); the sensor
readings use the standard J1939-71 PGNs ACCS (0xF02D) and CCVS1 (0xFEF1) where they exist.
"""

from __future__ import annotations

import functools
from pathlib import Path

import cantools

from dbc.timing import ACTUATION_DELAY, CYCLE  # noqa: F401 - the wire's timing, re-exported

DEFAULT_DBC = Path(__file__).with_name("truck_suspension.dbc")

BITRATE = 500_000  # bit/s, classic CAN (J1939-14 rate)
DLC = 8  # every frame of this DBC is 8 bytes

# J1939 source addresses (preferred addresses of SAE J1939 Table B2 / the public SA tables).
SA_CONTROLLER = 0x2F  # 47 "Suspension - System Controller #1": the MPC daemon
SA_SENSORS = 0x47  # 71 "Chassis Controller #1": truck state sensor node (plant emulator)
SA_DAMPER_ECU = 0x40  # 64 "Suspension - System Controller #2": damper valve driver (plant)
SA_PREVIEW = 0xE8  # 232 "Forward Road Image Processor": road preview sensor (plant emulator)

# Frame ids (29-bit, without the DBC's 0x80000000 extended flag).
ID_STATE_DEFL = 0x0CFF1047  # TruckStateDefl, PGN 0xFF10, priority 3
ID_STATE_DEFL_RATE = 0x0CFF1147  # TruckStateDeflRate, PGN 0xFF11
ID_STATE_BODY = 0x0CFF1247  # TruckStateBody, PGN 0xFF12
ID_STATE_BODY_RATE = 0x0CFF1347  # TruckStateBodyRate, PGN 0xFF13
ID_STATE_AXLE = 0x0CFF1447  # TruckStateAxle, PGN 0xFF14
ID_COMMAND = 0x08FF202F  # DamperCommand, PGN 0xFF20, priority 2 (wins arbitration)
ID_CONTROLLER_STATUS = 0x18FF212F  # ControllerStatus, PGN 0xFF21, priority 6, 10 Hz
ID_DAMPER_STATUS = 0x14FF3040  # DamperStatus, PGN 0xFF30, priority 5, 20 Hz
ID_PREVIEW_1 = 0x18FF40E8  # RoadPreview1 (header + points 0-1), PGN 0xFF40, priority 6, 5 Hz
ID_PREVIEW_2 = 0x18FF41E8  # RoadPreview2 (points 2-4), PGN 0xFF41
ID_PREVIEW_3 = 0x18FF42E8  # RoadPreview3 (points 5-7), PGN 0xFF42
ID_PREVIEW_4 = 0x18FF43E8  # RoadPreview4 (points 8-10), PGN 0xFF43
# Sensor readings (plant --outputs sensors; plant/sensors CHANNELS), in place of TruckState*.
ID_SENSOR_HEIGHTS = 0x0CFF5047  # SensorHeights, PGN 0xFF50, priority 3, 5 ms
ID_SENSOR_AXLE_ACCEL = 0x0CFF5147  # SensorAxleAccel, PGN 0xFF51
ID_SENSOR_CHASSIS_ACCEL = 0x0CFF5247  # SensorChassisAccel, PGN 0xFF52
ID_ACCS = 0x0CF02D47  # ACCS (J1939 Acceleration Sensor, PGN 61485 = 0xF02D), cab, 5 ms
ID_CCVS1 = 0x18FEF147  # CCVS1 (J1939 PGN 65265 = 0xFEF1), wheel-based speed, priority 6, 100 ms

COMMAND_ID = ID_COMMAND
COMMAND_DLC = DLC

STATE_MESSAGES: tuple[str, ...] = (
    "TruckStateDefl", "TruckStateDeflRate", "TruckStateBody", "TruckStateBodyRate",
    "TruckStateAxle",
)
STATE_IDS: tuple[int, ...] = (
    ID_STATE_DEFL, ID_STATE_DEFL_RATE, ID_STATE_BODY, ID_STATE_BODY_RATE, ID_STATE_AXLE,
)
PREVIEW_MESSAGES: tuple[str, ...] = ("RoadPreview1", "RoadPreview2", "RoadPreview3",
                                     "RoadPreview4")
PREVIEW_IDS: tuple[int, ...] = (ID_PREVIEW_1, ID_PREVIEW_2, ID_PREVIEW_3, ID_PREVIEW_4)
# One 5 ms sensor cycle (same E2E counter = the cycle's sequence number, as STATE_MESSAGES).
SENSOR_MESSAGES: tuple[str, ...] = ("SensorHeights", "SensorAxleAccel", "SensorChassisAccel",
                                    "ACCS")
SENSOR_IDS: tuple[int, ...] = (ID_SENSOR_HEIGHTS, ID_SENSOR_AXLE_ACCEL, ID_SENSOR_CHASSIS_ACCEL,
                               ID_ACCS)
SPEED_MESSAGE = "CCVS1"  # own alive counter, 100 ms; receivers hold it between frames
SPEED_ID = ID_CCVS1
COMMAND_MESSAGE = "DamperCommand"
CONTROLLER_STATUS_MESSAGE = "ControllerStatus"
DAMPER_STATUS_MESSAGE = "DamperStatus"
E2E_SIGNALS = ("e2e_crc", "e2e_counter")


@functools.lru_cache(maxsize=8)
def _load(path: str) -> cantools.database.can.Database:
    try:
        db = cantools.database.load_file(path, strict=True)
    except cantools.database.errors.Error as exc:
        raise ValueError(f"DBC file {path}: {exc}") from exc
    if not isinstance(db, cantools.database.can.Database):
        raise ValueError(f"{path}: not a CAN database")
    return db


def load_database(path: str | Path | None = None) -> cantools.database.can.Database:
    """Load (once per path, cached) the cantools database; default: the packaged DBC."""
    p = Path(path) if path is not None else DEFAULT_DBC
    if not p.is_file():
        raise FileNotFoundError(f"DBC file not found: {p}")
    return _load(str(p.resolve()))


def j1939_fields(frame_id: int) -> tuple[int, int, int]:
    """(priority, PGN, source address) of a 29-bit J1939 identifier (PDU1: PS is not in PGN)."""
    priority = (frame_id >> 26) & 0x7
    edp_dp = (frame_id >> 24) & 0x3
    pf = (frame_id >> 16) & 0xFF
    ps = (frame_id >> 8) & 0xFF
    pgn = (edp_dp << 16) | (pf << 8) | (ps if pf >= 240 else 0)
    return priority, pgn, frame_id & 0xFF
