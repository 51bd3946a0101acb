"""The records on the pipe between the control loop and the solver process, and reading it.

One fixed-size binary record each way per cycle: a request (kind, request id, unwrapped state
sequence number, state date, speed, time budget, test stall, state vector; with a road preview
its profile follows) and an answer (kind, request id, sequence number, four forces, solve wall
and CPU time, status). The solver process also sends one READY record (its controller's design
timing as JSON) or one FAIL record (why the build failed) before any answer. The functions here
pack and unpack them; they do no I/O except :func:`readable`.
"""

from __future__ import annotations

import json
import select
import struct
from dataclasses import dataclass
from typing import Any

import numpy as np

from plant.preview import RoadPreview
from plant.state import N_STATES, Measurement

from .spec import NO_STALL

_REQ = struct.Struct(f"<BqqdddB{N_STATES}d")  # kind, req_id, seq64, t, speed, budget, stall, x
_ANS = struct.Struct("<Bqqdddd" + "ddB")  # kind, req_id, seq64, u0..u3, solve_s, cpu_s, status
REQUEST_BYTES, ANSWER_BYTES = _REQ.size, _ANS.size  # one record each way per cycle
K_REQ, K_STOP, K_ANS, K_READY, K_FAIL, K_REQ_PREVIEW = 1, 2, 3, 4, 5, 6
# A request with Measurement.preview (plant/preview.py RoadPreview): the _REQ record (kind
# K_REQ_PREVIEW), then the profile's header and its heights, left track then right, padded
# with 0 to PREVIEW_POINTS per track (dbc.preview.MAX_POINTS: the most the wire carries).
PREVIEW_POINTS = 11
_PV_HEAD = struct.Struct("<ddBB")  # t, ds, n, valid
_PV_HEIGHTS = struct.Struct(f"<{2 * PREVIEW_POINTS}d")
_PV_AT = _REQ.size + _PV_HEAD.size  # offset of the heights
REQUEST_PREVIEW_BYTES = _PV_AT + _PV_HEIGHTS.size
OK, ERROR, SKIPPED = 0, 1, 2
STATUS_NAMES = {OK: "ok", ERROR: "error", SKIPPED: "skipped"}
STOP_RECORD = bytes([K_STOP]) + bytes(_REQ.size - 1)  # the loop's last record: the worker exits
FAIL_BYTES = 4000  # the most of a build error's text a FAIL record carries

# (rid, seq64, (u0, u1, u2, u3), solve_s, cpu_s, status): one answer, as the executors queue it
RawAnswer = tuple[int, int, tuple[float, ...], float, float, int]


@dataclass
class Answer:
    """The solver's answer to one request, as the loop gets it; ``forces``: (4,) N, FL FR RL RR."""

    req_id: int
    seq64: int
    forces: np.ndarray
    solve_s: float  # wall s of the controller call in the solver
    status: int
    received: float  # monotonic time the main process read it
    cpu_s: float = float("nan")  # thread CPU s of the controller call


class RequestEncoder:
    """Packs one state (and its road preview, if any) into a buffer allocated once.

    The wire hands every state the same heights array until a newer profile (controller/
    daemon/wire.py), so the heights are packed only when that array changes (5 Hz); each
    state re-packs the 24-byte header (the profile's date follows the state). A profile with
    more than PREVIEW_POINTS points per track (none from the wire) goes without its preview,
    counted in ``too_long``."""

    def __init__(self) -> None:
        self.buf = bytearray(REQUEST_PREVIEW_BYTES)
        self._heights: Any = None  # the heights array packed into buf
        self._pad = np.zeros((2, PREVIEW_POINTS))
        self.too_long = 0

    def encode(self, rid: int, seq64: int, meas: Measurement, budget: float,
               stall: int = NO_STALL) -> int:
        """Pack one request into ``buf``.

        Args:
            rid: the request id.
            seq64: the state's unwrapped sequence number.
            meas: the state; its preview goes along unless it has more than PREVIEW_POINTS
                points per track.
            budget: s of solver time.
            stall: the test stall asked for (NO_STALL, STALL_SLOW, STALL_BLOCK: spec.py).

        Returns:
            The record's length in ``buf``, bytes: REQUEST_PREVIEW_BYTES with a preview, else
            REQUEST_BYTES.
        """
        pv = meas.preview
        if pv is not None and pv.heights.shape[1] > PREVIEW_POINTS:
            self.too_long += 1
            pv = None
        buf = self.buf
        _REQ.pack_into(buf, 0, K_REQ if pv is None else K_REQ_PREVIEW, rid, seq64, meas.t,
                       meas.speed, budget, stall, *np.asarray(meas.x, dtype=float))
        if pv is None:
            return _REQ.size
        h = pv.heights
        n = h.shape[1]
        if h is not self._heights:
            pad = self._pad
            pad[:, n:] = 0.0
            pad[:, :n] = h
            _PV_HEIGHTS.pack_into(buf, _PV_AT, *pad.ravel())
            self._heights = h
        _PV_HEAD.pack_into(buf, _REQ.size, pv.t, pv.ds, n, bool(pv.valid))
        return REQUEST_PREVIEW_BYTES


class RequestDecoder:
    """The solver process's side of :class:`RequestEncoder`: the RoadPreview of a request
    (None without one), bit for bit what was packed. The heights array is rebuilt only when
    the packed heights change; it is shared, read-only, by the profiles until then."""

    def __init__(self) -> None:
        self._packed = b""
        self._heights: np.ndarray | None = None

    def preview(self, data: bytes) -> RoadPreview | None:
        """The road preview carried by request record ``data``.

        Returns:
            The RoadPreview (heights (2, n) m, read-only); None for a plain K_REQ record.
        """
        if data[0] != K_REQ_PREVIEW:
            return None
        t, ds, n, valid = _PV_HEAD.unpack_from(data, _REQ.size)
        packed = memoryview(data)[_PV_AT:REQUEST_PREVIEW_BYTES]
        h = self._heights
        if h is None or h.shape[1] != n or packed != self._packed:
            full = np.array(_PV_HEIGHTS.unpack_from(data, _PV_AT)).reshape(2, PREVIEW_POINTS)
            h = self._heights = full[:, :n].copy()
            h.setflags(write=False)
            self._packed = bytes(packed)
        return RoadPreview(t=t, ds=ds, heights=h, valid=bool(valid))


def request_fields(data: bytes) -> tuple[int, int, float, float, float, int, list[float]]:
    """The fields of a request record.

    Returns:
        (request id, seq64, t s, speed m/s, budget s, stall, state: N_STATES floats,
        STATE_NAMES order).
    """
    _, rid, s64, t, speed, budget, stall, *xs = _REQ.unpack_from(data)
    return rid, s64, t, speed, budget, stall, xs


def request_ids(data: bytes) -> tuple[int, int]:
    """(request id, seq64) of request record ``data``."""
    return _REQ.unpack_from(data)[1:3]


def answer_record(rid: int, s64: int, u: tuple[float, ...], solve_s: float, cpu_s: float,
                  status: int) -> bytes:
    """The answer record to request ``rid``.

    Args:
        rid: the request id.
        s64: the state's unwrapped sequence number.
        u: (4,) forces, N, FL FR RL RR.
        solve_s: wall s of the controller call.
        cpu_s: thread CPU s of the controller call.
        status: OK, ERROR or SKIPPED.

    Returns:
        ANSWER_BYTES bytes.
    """
    return _ANS.pack(K_ANS, rid, s64, *u, solve_s, cpu_s, status)


def skipped_record(rid: int, s64: int) -> bytes:
    """The SKIPPED answer (zero forces, times) to request ``rid`` of state ``s64``, not solved.

    A newer request was queued.
    """
    return answer_record(rid, s64, (0.0, 0.0, 0.0, 0.0), 0.0, 0.0, SKIPPED)


def answer_fields(data: bytes) -> RawAnswer | None:
    """The fields of an answer record.

    Returns:
        (rid, seq64, (4,) forces N FL FR RL RR, solve wall s, CPU s, status); None for any other
        record (READY, FAIL, malformed).
    """
    if not data or data[0] != K_ANS or len(data) != _ANS.size:
        return None
    _, rid, s64, u0, u1, u2, u3, dt, cpu, status = _ANS.unpack(data)
    return rid, s64, (u0, u1, u2, u3), dt, cpu, status


def ready_record(info: dict) -> bytes:
    """READY with the controller's design timing as JSON.

    Args:
        info: controller_timing's dict (ts, tau_c in s).
    """
    return bytes([K_READY]) + json.dumps(info).encode()


def ready_info(data: bytes) -> dict:
    """The design timing (ts, tau_c in s) of READY record ``data`` ({} if none or unreadable)."""
    if len(data) <= 1:
        return {}
    try:
        return json.loads(data[1:].decode())
    except ValueError:
        return {}


def fail_record(exc: BaseException) -> bytes:
    """FAIL with why the build failed: ``exc``'s type and text, at most FAIL_BYTES."""
    return bytes([K_FAIL]) + f"{type(exc).__name__}: {exc}".encode()[:FAIL_BYTES]


def fail_text(data: bytes) -> str:
    """The error text of FAIL record ``data``."""
    return data[1:].decode(errors="replace")


def readable(fd: int, timeout: float) -> bool:
    """Whether data waits on the pipe's ``fd`` within ``timeout`` s (0: no wait).

    One ``select`` syscall, no clock read (``Connection.poll`` builds a selector and reads the
    monotonic clock on each call, ~8-20 us per read inside UML). A Connection does not buffer,
    so the fd tells the truth. An interrupted ``select`` counts as no data.
    """
    try:
        return bool(select.select([fd], [], [], timeout)[0])
    except InterruptedError:
        return False
