"""Reading frames with the project's DBC: one record per frame (its E2E status, physical signal
values, units) for logs and live buses, and the Markdown frame table generated from the DBC.
The ``truck-hil decode`` and ``truck-hil dbc table`` commands (hil/commands/dbc_tools.py) print
them."""

from __future__ import annotations

from collections.abc import Iterable, Iterator

import can

from dbc import database as dbm
from dbc.codec import Codec
from dbc.receiver import FrameReceiver


def _num(x: float) -> str:
    return f"{x:g}"


def frame_table(db=None) -> str:
    """Markdown tables (messages, then signals per message) generated from the DBC."""
    db = db or dbm.load_database()
    sa_names = {n.dbc.attributes["NmStationAddress"].value: n.name for n in db.nodes
                if n.dbc and "NmStationAddress" in n.dbc.attributes}
    lines = ["| message | id (29 bit) | PGN | priority | source | cycle | DLC | E2E Data ID |",
             "|---|---|---|---|---|---|---|---|"]
    for m in db.messages:
        prio, pgn, sa = dbm.j1939_fields(m.frame_id)
        did = m.dbc.attributes["E2EDataID"].value
        lines.append(f"| {m.name} | 0x{m.frame_id:08X} | 0x{pgn:04X} | {prio} | "
                     f"{sa_names.get(sa, '?')} (0x{sa:02X}) | {_num(m.cycle_time)} ms | "
                     f"{m.length} | 0x{did:04X} |")
    for m in db.messages:
        lines += ["", f"**{m.name}** (0x{m.frame_id:08X}, {_num(m.cycle_time)} ms): "
                  f"{(m.comment or '').strip()}", "",
                  "| signal | bits | type | scale | offset | min | max | unit | comment |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for s in m.signals:
            kind = f"{'int' if s.is_signed else 'uint'}{s.length}"
            comment = (s.comment or "").replace("|", "/")
            if s.choices:
                comment += " Values: " + ", ".join(f"{k} {v}" for k, v in s.choices.items())
            lines.append(f"| {s.name} | {s.start}..{s.start + s.length - 1} | {kind} | "
                         f"{_num(s.scale)} | {_num(s.offset)} | {_num(s.minimum)} | "
                         f"{_num(s.maximum)} | {s.unit or ''} | {comment} |")
    return "\n".join(lines) + "\n"



def decode_frames(messages: Iterable[can.Message], codec: Codec | None = None,
                  names: set[str] | None = None,
                  receiver: FrameReceiver | None = None) -> Iterator[dict]:
    """One dict per frame: t, id, name, status, counter, signals (physical, choices by name),
    units, detail. Counter history is kept per message, so REPEATED / OK_SOME_LOST show."""
    codec = codec or Codec()
    rx = receiver or FrameReceiver(codec)
    for msg in messages:
        res = rx.check(msg)
        if names is not None and res.name not in names:
            continue
        rec: dict = {"t": res.timestamp, "id": f"0x{res.frame_id:08X}", "name": res.name,
                     "status": res.status.value, "counter": res.counter}
        lay = res.layout
        if lay is not None and msg.data is not None and len(msg.data) == lay.dlc:
            vals = codec.values(lay, msg.data)
            sig: dict[str, object] = {}
            for i, (name, v) in enumerate(zip(lay.signals, vals, strict=True)):
                ch = lay.choices.get(name)
                integer = lay.scales[i] == 1.0 and lay.offsets[i] == 0.0
                if ch:
                    sig[name] = ch.get(int(round(v)), int(round(v)))
                else:
                    sig[name] = int(round(v)) if integer else round(v, 9)
            rec["signals"] = sig
            rec["units"] = {n: u for n, u in zip(lay.signals, lay.units, strict=True) if u}
        else:
            rec["data"] = bytes(msg.data or b"").hex()
        if res.detail:
            rec["detail"] = res.detail
        yield rec


def format_record(rec: dict) -> str:
    """One line of text for a :func:`decode_frames` record (``truck-hil decode``)."""
    head = f"{rec['t']:.6f} {rec['id'][2:]:>8} {rec['name']:<20} {rec['status']:<14}"
    if rec["counter"] is not None:
        head += f" ctr={rec['counter']:>2}"
    if "signals" in rec:
        units = rec.get("units", {})
        parts = []
        for k, v in rec["signals"].items():
            u = units.get(k, "")
            parts.append(f"{k}={v}{' ' + u if u else ''}" if isinstance(v, str)
                         else f"{k}={v:g}{' ' + u if u else ''}")
        head += "  " + ", ".join(parts)
    else:
        head += f"  data={rec.get('data', '')}"
    if "detail" in rec:
        head += f"  [{rec['detail']}]"
    return head
