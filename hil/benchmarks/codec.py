"""Codec speed: per-cycle encode/decode of state and command vs raw cantools (same run).

Measures, per operation, p50/p99/max over ``--n`` repetitions (after a warm-up) of:
- ``encode_state`` (5 frames incl. range check and 5 CRCs) vs cantools ``Message.encode`` of the
  same five frames (strict, scaled; no E2E, so the baseline does less work);
- ``StateReceiver.feed`` of the five frames (checks + assembly) vs cantools ``decode`` x5;
- ``encode_command`` / ``quantize_command`` / ``decode_command`` vs cantools encode/decode.
Ratios are cantools p50 / ours p50 (> 1 = we are faster).
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from dbc import database as dbm
from dbc.codec import Codec, CommandMode, DamperCommand
from dbc.receiver import StateReceiver
from dbc.traffic import simulated_state
from hil.stats import unit_stats


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--n", type=int, default=5000, help="repetitions per operation")


def _time(fn, n: int) -> dict:
    for _ in range(min(200, n)):
        fn()
    t = np.empty(n)
    clock = time.perf_counter_ns
    for i in range(n):
        t0 = clock()
        fn()
        t[i] = clock() - t0
    us = t / 1e3
    return unit_stats(us, "us")


def run(args: argparse.Namespace) -> dict:
    n = int(getattr(args, "n", 5000))
    codec = Codec()
    db = codec.db
    st = simulated_state(7)
    msgs = codec.encode_state(st)
    ct_msgs = [db.get_message_by_frame_id(m.arbitration_id) for m in msgs]
    datas = [bytes(m.data) for m in msgs]
    phys = [m.decode(d, decode_choices=False) for m, d in zip(ct_msgs, datas, strict=True)]
    cmd = DamperCommand(seq=7, forces=np.array([1234.0, -2345.0, 3456.0, -4567.0]),
                        mode=CommandMode.ACTIVE)
    cmsg = codec.encode_command(cmd)
    ct_cmd = db.get_message_by_frame_id(dbm.ID_COMMAND)
    cphys = ct_cmd.decode(bytes(cmsg.data), decode_choices=False)
    cdata = bytes(cmsg.data)
    rx = StateReceiver(codec)
    seq = [0]

    # Keep CRCs valid for feed_cycle: precompute the 15 counter variants.
    variants = [codec.encode_state(type(st)(seq=k, x=st.x, speed=st.speed)) for k in range(15)]

    def feed_variant():
        seq[0] += 1
        for m in variants[seq[0] % 15]:
            rx.feed(m)

    ops = {
        "encode_state": (lambda: codec.encode_state(st),
                         lambda: [m.encode(p) for m, p in zip(ct_msgs, phys, strict=True)]),
        "decode_state (StateReceiver.feed x5)": (
            feed_variant, lambda: [m.decode(d) for m, d in zip(ct_msgs, datas, strict=True)]),
        "encode_command": (lambda: codec.encode_command(cmd), lambda: ct_cmd.encode(cphys)),
        "quantize_command": (lambda: codec.quantize_command(cmd),
                             lambda: ct_cmd.decode(ct_cmd.encode(cphys))),
        "decode_command": (lambda: codec.decode_command(cmsg), lambda: ct_cmd.decode(cdata)),
    }
    report: dict = {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
              "python": platform.python_version(), "date": time.strftime("%Y-%m-%d"),
              "ops": {}}
    for name, (ours, base) in ops.items():
        a, b = _time(ours, n), _time(base, n)
        report["ops"][name] = {"codec": a, "cantools": b,
                               "speedup_p50": b["p50_us"] / a["p50_us"]}
    # Sanity: the receiver accepted the frames it was fed (the benchmark measured real work).
    report["receiver_states_completed"] = rx.completed
    return report


def format_report(r: dict) -> str:
    lines = [f"codec benchmark ({r['date']}, {r['machine']}, Python {r['python']}); "
             "times in microseconds",
             f"{'operation':38} {'p50':>7} {'p99':>7} {'max':>8} | {'cantools p50':>12} "
             f"{'p99':>7} | {'speed-up':>8}"]
    for name, o in r["ops"].items():
        a, b = o["codec"], o["cantools"]
        lines.append(f"{name:38} {a['p50_us']:7.1f} {a['p99_us']:7.1f} {a['max_us']:8.1f} | "
                     f"{b['p50_us']:12.1f} {b['p99_us']:7.1f} | {o['speedup_p50']:7.2f}x")
    return "\n".join(lines)
