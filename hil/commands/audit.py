"""``truck-hil audit LOG``: passivity and timing audit of every damper command in a bus log.

    truck-hil audit LOG [--json] [--plots DIR] [--commands CSV] [--stream] [--params FILE]
                        [--dbc FILE] [--clock {realtime,lockstep}] [--lockstep-wait S]

Reads a recorded log (candump -L .log, Vector .asc / .blf, any python-can format, by suffix)
with the DBC, independently of the processes that produced it, and joins every DamperCommand to
the state it answers (hil/audit/). Prints a summary table (``--json``: the audit object with
states, commands, unmatched_commands, unanswered_states, non_passive, fallbacks, e2e_errors,
latency_ms, period_ms, ...), writes the per-command table (state, latency, margin, mode,
reason) with ``--commands FILE.csv`` (row by row, as the audit goes), and the PNG plots with
``--plots DIR``. The log is read as it goes; ``--stream`` also bounds the memory of the audit
itself (hil.audit.StreamAudit: for a soak log of hours), with percentiles to 10 us.
``--clock lockstep`` audits the log of a lockstep run with the window that clock allows
(hil.audit.clock_window: answers up to 2 x ``--lockstep-wait`` old, a state's frames spread
by a machine stop); the default is the real-time window.

Exit codes: 0 no violation; 1 a violation (non-passive, unmatched or duplicated command, or an
unanswered state); 2 bad input (file missing or unreadable, bad parameter or DBC file).
"""

from __future__ import annotations

import argparse
import csv
import json
import sys

from hil.plant_config import CLOCKS, NodeConfig

CSV_HEADER = ["t", "state", "state_seq", "latency_ms", "margin_N", "mode", "reason",
              "duplicate", "e2e", "force_fl", "force_fr", "force_rl", "force_rr",
              "v_fl", "v_fr", "v_rl", "v_rr"]
MAX_LISTED = 20  # non-passive commands listed in the text output


def _csv_row(r) -> list:
    from hil.audit import command_row

    row = command_row(r)
    f = row["forces_N"] or [None] * 4
    v = row["v_state_mps"] or [None] * 4
    return [f"{row['t']:.6f}", row["state"], row["state_seq"], row["latency_ms"],
            row["margin_N"], row["mode"], row["reason"], int(row["duplicate"]), row["e2e"], *f,
            *v]


def _audit(args: argparse.Namespace) -> int:
    from dbc.codec import Codec
    from dbc.logs import LogFormatError
    from hil.audit import (
        StreamAudit,
        clock_window,
        force_tolerance,
        format_summary,
        save_audit_plots,
        stream_log,
    )
    from plant.damper_region import PassivityRegion
    from plant.params import ParamsError, load_params

    def fail(msg: str) -> int:
        print(f"truck-hil audit: error: {msg}", file=sys.stderr)
        return 2

    if args.stream and args.plots:
        return fail("--plots needs every record in memory: not with --stream")
    if not args.lockstep_wait > 0:
        return fail(f"--lockstep-wait must be > 0 s, got {args.lockstep_wait:g}")
    window = clock_window(args.clock, lockstep_wait=args.lockstep_wait)._asdict()
    try:
        params = load_params(args.params)
        codec = Codec(args.dbc)
    except (ParamsError, OSError, ValueError) as exc:
        return fail(str(exc))
    region = PassivityRegion.from_params(params.dampers)
    tol = force_tolerance(codec)
    bad: list = []  # the first MAX_LISTED non-passive commands
    out = None
    try:
        if args.commands:
            out = open(args.commands, "w", newline="")  # noqa: SIM115 (closed below)
    except OSError as exc:
        return fail(f"cannot write {args.commands}: {exc}")
    writer = csv.writer(out) if out is not None else None
    if writer is not None:
        writer.writerow(CSV_HEADER)

    def on_record(r) -> None:
        if writer is not None:
            writer.writerow(_csv_row(r))
        if r.margin is not None and r.margin < -tol and len(bad) < MAX_LISTED:
            bad.append(r)

    # --stream: answer order fixed 2 s back, states forgotten, latency/period in 10 us bins
    audit = (StreamAudit(region, codec, on_record=on_record, **window) if args.stream else
             StreamAudit(region, codec, lag=None, keep_records=bool(args.plots), exact=True,
                         on_record=on_record, **window))
    try:
        result = stream_log(args.log, audit)
    except (OSError, LogFormatError, ValueError) as exc:
        return fail(f"cannot read {args.log}: {exc}")
    finally:
        if out is not None:
            out.close()
    s = result.summary
    if args.plots:
        try:
            files = save_audit_plots(result.records, region, args.plots)
        except OSError as exc:
            return fail(f"cannot write plots into {args.plots}: {exc}")
        print(f"wrote {len(files)} plots into {args.plots}", file=sys.stderr)
    if args.json:
        from hil.report import to_json

        sys.stdout.write(to_json(s) + "\n")
    else:
        sys.stdout.write(format_summary(s) + "\n")
        for c in bad:
            forces = [round(float(x), 1) for x in (c.forces if c.forces is not None else [])]
            vel = [round(float(x), 4) for x in (c.v_state if c.v_state is not None else [])]
            sys.stdout.write(f"  NON-PASSIVE t={c.t_bus:.6f} state={c.state_n} mode={c.mode} "
                             f"forces={json.dumps(forces)} v={json.dumps(vel)} "
                             f"margin={c.margin:.1f} N\n")
    sys.stdout.flush()
    return 0 if s["ok"] else 1


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("audit", help="audit every damper command of a bus log (passivity, "
                       "matching, latency)", description=__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("log", help="bus log (.log candump -L, .asc, .blf, ...)")
    p.add_argument("--json", action="store_true", help="print the audit object as JSON")
    p.add_argument("--plots", metavar="DIR", help="write the PNG plots into DIR")
    p.add_argument("--commands", metavar="CSV", help="write the per-command table to CSV")
    p.add_argument("--stream", action="store_true",
                   help="bounded memory for logs of hours: the answer order is resolved 2 s "
                   "back, latency and period percentiles to 10 us bins (no --plots)")
    p.add_argument("--params", metavar="FILE",
                   help="truck parameter YAML: the damper passivity region (default: loaded)")
    p.add_argument("--dbc", metavar="FILE", help="DBC file (default: the project's)")
    p.add_argument("--clock", choices=CLOCKS, default="realtime",
                   help="the plant clock the log was recorded with: the matching window "
                   "(default: realtime)")
    p.add_argument("--lockstep-wait", type=float, default=NodeConfig.lockstep_wait,
                   metavar="S", help="with --clock lockstep: the plant's wall-clock wait for "
                   f"an answer (default: {NodeConfig.lockstep_wait:g} s, truck-hil plant's)")
    p.set_defaults(func=_audit)
