"""The road preview on the wire: RoadPreview1..4 of the DBC (docs/preview.md).

One profile = the four frames RoadPreview1..4 (PGN 0xFF40..0xFF43, source 0xE8), each with its
own Data ID and the same E2E alive counter: the profile sequence number mod 15, as the five
TruckState frames of one cycle share theirs. RoadPreview1 carries the header (valid, points per
track n <= 11, spacing ds in 0.05 m steps, age in ms) and points j = 0, 1; RoadPreview2..4
points 2-4, 5-7, 8-10; each point the left and right track height, 8 bits at 1 mm
(+-0.127 m). Heights of j >= n are sent as 0.

Timing: the sender sends a profile right after a TruckState cycle and puts into ``age`` the
time from measuring the profile to the *next* state cycle; the receiver dates the profile
t = t(next state) - age (controller/daemon/wire.py), so no clock crosses the wire.

``encode_preview`` checks everything before sending (``SignalRangeError`` / ``ValueError``
naming what and why); ``PreviewAssembler`` takes the receiver's per-frame verdicts and returns
a profile only when all four frames of one counter arrived usable within ``max_spread`` and
the header is consistent; everything else is counted by kind and dropped.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import Codec, SignalRangeError, _Group, _message
from dbc.e2e import COUNTER_MODULUS
from dbc.receiver import FrameResult, join_cycle
from plant.preview import PreviewParams, RoadPreview

POINTS: tuple[tuple[int, ...], ...] = ((0, 1), (2, 3, 4), (5, 6, 7), (8, 9, 10))
MAX_POINTS = 11  # per track
HEADER = ("preview_valid", "preview_points", "preview_spacing", "preview_age")


@dataclass(frozen=True, eq=False)
class WireProfile:
    """A profile as decoded from the wire. age: s from measuring to the next state cycle;
    timestamp: bus time of the frame that completed it; heights (2, n) m (0 if not valid)."""

    seq: int
    valid: bool
    ds: float
    heights: np.ndarray
    age: float
    timestamp: float = 0.0

    def dated(self, t: float) -> RoadPreview:
        """The RoadPreview measured at ``t`` (s, the receiver's clock)."""
        return RoadPreview(t=t, ds=self.ds, heights=self.heights, valid=self.valid)


class PreviewCodec:
    """Packs and unpacks RoadPreview1..4 (layouts read from the DBC of ``codec``)."""

    def __init__(self, codec: Codec) -> None:
        self.codec = codec
        self.layouts = [codec.layouts[n] for n in dbm.PREVIEW_MESSAGES]
        self.group = _Group(self.layouts)
        self.ids = [lay.frame_id for lay in self.layouts]
        self.names = dbm.PREVIEW_MESSAGES
        # group signal order -> (row, j) of heights, or a header field
        self._slot: list[tuple[int, int] | str] = []
        for lay, js in zip(self.layouts, POINTS, strict=True):
            want = [f"height_{s}{j}" for j in js for s in "lr"]
            heights = [s for s in lay.signals if s.startswith("height_")]
            if heights != want:
                raise ValueError(f"DBC {lay.name}: height signals {heights}, expected {want}")
            for s in lay.signals:
                self._slot.append(s if not s.startswith("height_") else
                                  (0 if s[7] == "l" else 1, int(s[8:])))
        if [s for s in self._slot if isinstance(s, str)] != list(HEADER):
            raise ValueError(f"DBC RoadPreview1: header signals must be {HEADER}")
        g = self.group
        self.ds_step = float(g.scales[self._slot.index("preview_spacing")])
        self.age_max = float(g.hi[self._slot.index("preview_age")])
        self.height_max = float(g.hi[next(i for i, s in enumerate(self._slot)
                                          if not isinstance(s, str))])

    def values(self, profile: RoadPreview, age: float) -> np.ndarray:
        """Range-checked physical values (group order) of one profile."""
        n = profile.n
        if n > MAX_POINTS:
            raise ValueError(f"RoadPreview with {n} points per track does not fit the DBC "
                             f"(RoadPreview1..4 carry at most {MAX_POINTS})")
        q = profile.ds / self.ds_step
        if abs(q - round(q)) > 1e-6 * max(q, 1.0):
            raise ValueError(f"RoadPreview spacing {profile.ds:g} m is not a multiple of the "
                             f"DBC step {self.ds_step:g} m")
        if not (math.isfinite(age) and age >= 0.0):
            raise SignalRangeError("RoadPreview1", "preview_age", age, 0.0, self.age_max, "s")
        heights = np.zeros((2, MAX_POINTS))
        if profile.valid:
            heights[:, :n] = profile.heights
        vals = np.empty(len(self._slot))
        head = {"preview_valid": float(profile.valid), "preview_points": float(n),
                "preview_spacing": float(profile.ds), "preview_age": float(age)}
        for i, slot in enumerate(self._slot):
            vals[i] = head[slot] if isinstance(slot, str) else heights[slot]
        self.group.check_range(vals)
        return vals

    def encode(self, profile: RoadPreview, seq: int, age: float,
               timestamp: float = 0.0) -> list[can.Message]:
        """The four frames of one profile; counter = seq % 15 in each. age: s (0..0.255)."""
        vals = self.values(profile, age)
        datas = self.group.pack(vals, [int(seq) % COUNTER_MODULUS] * len(self.ids))
        return [_message(fid, d, timestamp) for fid, d in zip(self.ids, datas, strict=True)]

    def decode_values(self, vals: np.ndarray, seq: int, timestamp: float) -> WireProfile:
        """WireProfile of range-checked group values; ValueError on an inconsistent header."""
        head = {s: float(v) for s, v in zip(self._slot, vals, strict=True)
                if isinstance(s, str)}
        n = int(round(head["preview_points"]))
        heights = np.zeros((2, MAX_POINTS))
        for s, v in zip(self._slot, vals, strict=True):
            if not isinstance(s, str):
                heights[s] = v
        valid = head["preview_valid"] > 0.5
        if heights[:, n:].any():
            raise ValueError(f"RoadPreview {seq}: heights beyond preview_points = {n}")
        if not valid and heights.any():
            raise ValueError(f"RoadPreview {seq}: heights in an invalid profile")
        # ds and age are decimal steps (0.05 m, 1 ms): drop the float residue of raw * scale
        return WireProfile(seq=seq, valid=valid, ds=round(head["preview_spacing"], 9),
                           heights=heights[:, :n].copy(), age=round(head["preview_age"], 9),
                           timestamp=timestamp)

    def decode(self, messages: list[can.Message]) -> WireProfile:
        """Decode one complete profile (four frames, any order; checks E2E, counter
        consistency, range, header). Raises FrameError / ValueError. Receivers use
        PreviewAssembler."""
        vals, counter, ts = self.codec.decode_cycle(messages, self.ids, self.group, "preview")
        return self.decode_values(vals, counter, ts)


class PreviewAssembler:
    """Profiles from the per-frame verdicts of a dbc.receiver FrameReceiver (never raises).

    ``feed(res)`` with the FrameResult of a RoadPreview frame returns the WireProfile it
    completes, else None. ``counts``: 'profiles' (complete), 'invalid' (complete, valid = 0),
    'partial' (a profile given up with frames missing: another counter arrived, or its frames
    spread over more than max_spread s), 'bad_frame' (a frame the receiver rejected: CRC,
    counter, length, source, range), 'bad_header' (complete but inconsistent).
    max_spread default: one profile period (200 ms) minus a margin, below the 15 profiles
    (3 s) after which the counter repeats.
    """

    def __init__(self, pcodec: PreviewCodec, max_spread: float = 0.1) -> None:
        self.pc = pcodec
        self.max_spread = float(max_spread)
        self._slot = {n: i for i, n in enumerate(pcodec.names)}
        self._pending: dict[int, tuple[int, list[float], float]] = {}
        self.counts: collections.Counter[str] = collections.Counter()
        self.last_error = ""

    def is_preview(self, name: str) -> bool:
        return name in self._slot

    def _give_up(self, why: str) -> None:
        if self._pending:
            self.counts["partial"] += 1
            self.last_error = why
            self._pending.clear()

    def feed(self, res: FrameResult) -> WireProfile | None:
        try:
            slot = self._slot.get(res.name)
            if slot is None:
                return None
            if res.values is None:
                self.counts["bad_frame"] += 1
                self.last_error = f"{res.status.value}: {res.detail}"
                return None
            counter = res.counter
            assert counter is not None
            if self._pending:
                first = next(iter(self._pending.values()))
                ts = res.timestamp
                if first[0] != counter:
                    self._give_up(f"profile {first[0]} incomplete when profile {counter} began")
                elif ts and first[2] and abs(ts - first[2]) > self.max_spread:
                    self._give_up(f"profile {counter} spread over more than "
                                  f"{self.max_spread:g} s")
                elif slot in self._pending:
                    self._give_up(f"profile {counter}: {res.name} twice")
            self._pending[slot] = (counter, res.values, res.timestamp)
            if len(self._pending) < len(self._slot):
                return None
            vals, ts = join_cycle(self._pending)
            try:
                prof = self.pc.decode_values(vals, counter, ts)
            except ValueError as exc:
                self.counts["bad_header"] += 1
                self.last_error = str(exc)
                return None
            self.counts["profiles"] += 1
            if not prof.valid:
                self.counts["invalid"] += 1
            return prof
        except Exception as exc:  # noqa: BLE001 - a bad frame must never stop the loop
            self.counts["internal_error"] += 1
            self.last_error = repr(exc)
            self._pending.clear()
            return None


def wire_problem(params: PreviewParams, codec: Codec, period: float = dbm.CYCLE) -> str | None:
    """Why a preview sensor cannot go on the wire (None: it can). period: s, state cycle."""
    pc_lay = codec.layouts[dbm.PREVIEW_MESSAGES[0]]
    rate = 1.0 / pc_lay.cycle_time
    if params.oracle:
        return (f"{params.source_file or 'preview'}: the oracle preview is offline only (the "
                f"wire carries at most {rate:g} profiles/s)")
    where = params.source_file or "preview"
    if params.update_rate > rate * (1 + 1e-9):
        return (f"{where}: update_rate = {params.update_rate:g} Hz is above the DBC's "
                f"{rate:g} profiles/s (RoadPreview1..4 every {1e3 * pc_lay.cycle_time:g} ms, "
                "the rest of the 40 % bus budget)")
    if params.n_points > MAX_POINTS:
        return (f"{where}: range / spacing gives {params.n_points} points per track; the DBC "
                f"carries at most {MAX_POINTS}")
    step = float(pc_lay.scales[pc_lay.index("preview_spacing")])
    q = params.spacing / step
    if abs(q - round(q)) > 1e-6 * max(q, 1.0) or params.spacing > float(
            pc_lay.hi[pc_lay.index("preview_spacing")]):
        return f"{where}: spacing = {params.spacing:g} m is not a multiple of {step:g} m " \
               f"up to {float(pc_lay.hi[pc_lay.index('preview_spacing')]):g} m"
    age_max = float(pc_lay.hi[pc_lay.index("preview_age")])
    if params.latency + 2 * period > age_max + 1e-9:
        return (f"{where}: latency = {params.latency:g} s: the age on the wire (latency plus "
                f"up to two state cycles) must stay within {age_max:g} s")
    return None
