"""CAN tools on the project's DBC: ``dbc budget``, ``dbc table``, ``decode``, ``record``.

- ``truck-hil dbc budget [--json] [--outputs state|sensors]``: worst-case bus load per message
  and in total of the loop with the plant node's outputs (default ``state``: the TruckState
  frames; ``sensors``: the sensor frames), and the total of every configuration (``--json``:
  key ``bus_load_pct`` for the total, ``configurations`` per configuration). Exit 1 if any
  configuration is over the 40 % limit.
- ``truck-hil dbc table``: the Markdown frame table generated from the DBC (for the README).
- ``truck-hil decode FILE | --interface I --channel C [--json] [--message NAME ...]``: decode a
  log (candump -L, .asc, .blf, anything python-can reads) or a live bus, with the E2E status
  of every frame; ``--json`` prints one JSON object per frame, then one ``{"summary": ...}``.
- ``truck-hil record --interface I --channel C --output FILE [--duration S]``: log a live bus to
  any python-can format (by suffix).
Exit codes: 0 ok, 1 a check failed (budget over limit), 2 bad arguments or input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Iterable, Iterator

import can

from dbc import database as dbm
from dbc.budget import OUTPUTS, bus_budget, format_budget, measured_load
from dbc.bus import BusConfigError, open_bus
from dbc.codec import Codec
from dbc.decode import decode_frames, format_record, frame_table
from dbc.logs import LogFormatError, read_messages
from dbc.receiver import FrameReceiver


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("dbc", help="the CAN database: bus budget, frame table")
    dsub = p.add_subparsers(dest="dbc_command", metavar="WHAT")
    b = dsub.add_parser("budget", help="worst-case bus load per message and in total")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    b.add_argument("--bitrate", type=int, default=dbm.BITRATE, help="bit/s (default 500000)")
    b.add_argument("--dbc", default=None, help="DBC file (default: the packaged one)")
    b.add_argument("--outputs", choices=tuple(OUTPUTS), default="state",
                   help="the plant node's outputs whose frames the per-message table lists: "
                        "state (TruckState*, default) or sensors (the sensor frames); the "
                        "totals of both are always shown")
    b.add_argument("--log", default=None, metavar="FILE",
                   help="also measure the actual load (real stuff bits) of a recorded log")
    b.set_defaults(func=_budget)
    t = dsub.add_parser("table", help="Markdown frame table generated from the DBC")
    t.add_argument("--dbc", default=None, help="DBC file (default: the packaged one)")
    t.set_defaults(func=_table)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])

    d = sub.add_parser("decode", help="decode a CAN log or a live bus with E2E status per frame")
    d.add_argument("file", nargs="?", help="log file (candump -L .log, .asc, .blf, ...)")
    _bus_args(d, required=False)
    d.add_argument("--duration", type=float, default=None, help="live bus: stop after S s")
    d.add_argument("--count", type=int, default=None, help="stop after N frames")
    d.add_argument("--json", action="store_true", help="JSON lines: one object per frame")
    d.add_argument("--message", action="append", default=None, metavar="NAME",
                   help="only these DBC messages (repeatable; 'UNKNOWN' for unknown ids)")
    d.add_argument("--dbc", default=None, help="DBC file (default: the packaged one)")
    d.set_defaults(func=_decode)

    r = sub.add_parser("record", help="log a live CAN bus to a file (format by suffix)")
    _bus_args(r, required=True)
    r.add_argument("--output", "-o", required=True, help="output file (.log .asc .blf .csv ...)")
    r.add_argument("--duration", type=float, default=None, help="stop after S s (default: ^C)")
    r.set_defaults(func=_record)


def _bus_args(p: argparse.ArgumentParser, required: bool) -> None:
    p.add_argument("--interface", "-i", required=required,
                   help="python-can interface (socketcan, virtual, pcan, ...)")
    p.add_argument("--channel", "-c", default=None, help="channel (vcan0, can0, ...)")
    p.add_argument("--bitrate", "-b", type=int, default=dbm.BITRATE, help="bit/s")


# ------------------------------------------------------------------------------------ budget
def _budget(args: argparse.Namespace) -> int:
    b = bus_budget(dbm.load_database(args.dbc), bitrate=args.bitrate, outputs=args.outputs)
    if args.log is not None:
        try:
            b["measured"] = measured_load(read_messages(args.log), args.bitrate)
        except (FileNotFoundError, LogFormatError, ValueError) as exc:
            print(f"truck-hil dbc budget: {args.log}: {exc}", file=sys.stderr)
            return 2
    if args.json:
        print(json.dumps(b, indent=2))
    else:
        print(format_budget(b))
        if "measured" in b:
            m = b["measured"]
            print(f"measured in {args.log}: {m['frames']} frames over {m['span_s']:.3f} s, "
                  f"{m['bits_per_s']:.0f} bit/s = {m['bus_load_pct']:.2f} % (actual stuffing)")
    return 0 if b["all_within_limit"] else 1


def _table(args: argparse.Namespace) -> int:
    sys.stdout.write(frame_table(dbm.load_database(args.dbc)))
    return 0


# ------------------------------------------------------------------------------------ decode
def _live(bus: can.BusABC, duration: float | None) -> Iterator[can.Message]:
    end = None if duration is None else time.monotonic() + duration
    while end is None or time.monotonic() < end:
        msg = bus.recv(timeout=0.1 if end is None else max(0.0, min(0.1, end - time.monotonic())))
        if msg is not None:
            yield msg


def _decode(args: argparse.Namespace) -> int:
    if (args.file is None) == (args.interface is None):
        print("truck-hil decode: give either a log FILE or --interface/--channel", file=sys.stderr)
        return 2
    try:
        codec = Codec(args.dbc)
    except (OSError, ValueError) as exc:
        print(f"truck-hil decode: {exc}", file=sys.stderr)
        return 2
    known = set(codec.layouts) | {"UNKNOWN"}
    names = set(args.message) if args.message else None
    if names and names - known:
        print(f"truck-hil decode: unknown message(s) {sorted(names - known)}; known: "
              f"{sorted(known)}", file=sys.stderr)
        return 2
    bus = None
    rx = FrameReceiver(codec)
    n = 0
    try:
        if args.file is not None:
            source: Iterable[can.Message] = read_messages(args.file)
        else:
            bus = open_bus(args.interface, args.channel, bitrate=args.bitrate)
            source = _live(bus, args.duration)
        for rec in decode_frames(source, codec, names, rx):
            print(json.dumps(rec) if args.json else format_record(rec), flush=bus is not None)
            n += 1
            if args.count is not None and n >= args.count:
                break
    except (FileNotFoundError, LogFormatError, BusConfigError) as exc:
        print(f"truck-hil decode: {exc}", file=sys.stderr)
        return 2
    except (KeyboardInterrupt, BrokenPipeError):
        pass
    finally:
        if bus is not None:
            bus.shutdown()
    stats = rx.stats()
    if args.json:
        print(json.dumps({"summary": {"frames": n, "status": stats}}))
    else:
        print(f"# {n} frames; status per message: {json.dumps(stats)}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------ record
def _record(args: argparse.Namespace) -> int:
    try:
        bus = open_bus(args.interface, args.channel, bitrate=args.bitrate)
    except BusConfigError as exc:
        print(f"truck-hil record: {exc}", file=sys.stderr)
        return 2
    n = 0
    try:
        try:
            logger = can.Logger(args.output)
        except ValueError as exc:
            print(f"truck-hil record: {args.output}: {exc}", file=sys.stderr)
            return 2
        with logger:
            try:
                for msg in _live(bus, args.duration):
                    logger.on_message_received(msg)
                    n += 1
            except KeyboardInterrupt:
                pass
    finally:
        bus.shutdown()
    dur = "" if args.duration is None or not math.isfinite(args.duration) else \
        f" in {args.duration:g} s"
    print(f"recorded {n} frames{dur} to {args.output}", file=sys.stderr)
    return 0
