"""Bus-log audit: the whole-log audit against the streaming one (hil.audit), same logs.

Two healthy candump logs of the loop (dbc.traffic, ``--seconds`` short and long) are audited
by ``truck-hil audit`` (every record and every latency kept, the answer order over the whole
log) and by ``truck-hil audit --stream`` (StreamAudit: the answer order fixed 2 s back,
latency and period in 10 us histograms). Each audit runs in a fresh process so that its peak
RSS (VmHWM, reset after the imports) is its own; the figure that matters is the growth from
the short to the long log, per hour of log (a 60-min soak's log has 4.4 M frames: the
whole-log audit of it fills UML's 3 GB). Speed: frames per second, p50 over
``--rounds`` alternating rounds. Ratio: stream / whole frames per second (> 1: the streaming
audit is faster).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MODES = ("whole", "stream")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--seconds", default="30,120",
                        help="log lengths, short,long, in s of loop (default 30,120)")
    parser.add_argument("--rounds", type=int, default=2, help="alternating rounds")


def _status_kb(key: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"no {key} in /proc/self/status")


def _one(mode: str, log: str) -> dict:
    """Audit ``log`` in this process: wall time, RSS before (kB) and peak RSS during it (the
    kernel's high-water mark VmHWM, reset before the audit by writing 5 to
    /proc/self/clear_refs: the imports' own transient peak does not count)."""
    from hil.audit import StreamAudit, stream_log

    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")
    base = _status_kb("VmRSS")
    audit = (StreamAudit() if mode == "stream" else
             StreamAudit(lag=None, keep_records=True, exact=True))
    t0 = time.perf_counter()
    res = stream_log(log, audit)
    wall = time.perf_counter() - t0
    frames = sum(sum(c.values()) for c in res.stats.values())
    return {"wall_s": wall, "frames": frames, "states": res.summary["states"],
            "ok": res.summary["ok"], "rss_base_kb": base,
            "rss_peak_kb": _status_kb("VmHWM")}


def _measure(mode: str, log: Path) -> dict:
    out = subprocess.run([sys.executable, "-m", "hil.benchmarks.audit", mode, str(log)],
                         capture_output=True, text=True, timeout=3600, check=True)
    return json.loads(out.stdout)


def run(args: argparse.Namespace) -> dict:
    from dbc.logs import write_messages
    from dbc.traffic import simulated_traffic

    try:
        lengths = [float(x) for x in str(getattr(args, "seconds", "30,120")).split(",")]
    except ValueError:
        raise SystemExit("truck-hil bench audit: --seconds wants two numbers, "
                         "e.g. 30,120") from None
    rounds = int(getattr(args, "rounds", 2))
    if len(lengths) != 2 or not 0 < lengths[0] < lengths[1] or rounds < 1:
        raise SystemExit("truck-hil bench audit: --seconds short,long with 0 < short < long "
                         "and --rounds >= 1")
    with tempfile.TemporaryDirectory(prefix="truck-hil-bench-audit-") as tmp:
        logs = {}
        for s in lengths:
            logs[s] = Path(tmp) / f"loop-{s:g}s.log"
            write_messages(logs[s], simulated_traffic(s))
        raw: dict[tuple[str, float], list[dict]] = {(m, s): [] for m in MODES for s in lengths}
        for _ in range(rounds):
            for s in lengths:
                for m in MODES:
                    raw[(m, s)].append(_measure(m, logs[s]))
        sizes = {s: logs[s].stat().st_size for s in lengths}
    cases: dict[str, dict] = {}
    for m in MODES:
        c: dict = {}
        for s in lengths:
            rs = raw[(m, s)]
            fps = [r["frames"] / r["wall_s"] for r in rs]
            c[f"{s:g}s"] = {"frames": rs[0]["frames"], "states": rs[0]["states"],
                            "ok": all(r["ok"] for r in rs), "log_bytes": sizes[s],
                            "frames_per_s_p50": float(np.percentile(fps, 50)),
                            "wall_s_p50": float(np.percentile([r["wall_s"] for r in rs], 50)),
                            "rss_peak_mb": max(r["rss_peak_kb"] for r in rs) / 1024,
                            "rss_over_imports_mb": max(r["rss_peak_kb"] - r["rss_base_kb"]
                                                       for r in rs) / 1024}
        short, long_ = c[f"{lengths[0]:g}s"], c[f"{lengths[1]:g}s"]
        growth = long_["rss_peak_mb"] - short["rss_peak_mb"]
        c["rss_growth_mb_per_hour_of_log"] = growth / (lengths[1] - lengths[0]) * 3600.0
        cases[m] = c
    w, st = cases["whole"], cases["stream"]
    key = f"{lengths[1]:g}s"
    return {"machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d %H:%M %Z"),
            "cpus": os.cpu_count(), "seconds": lengths, "rounds": rounds, "cases": cases,
            "ratio_speed_stream_over_whole": (st[key]["frames_per_s_p50"]
                                              / w[key]["frames_per_s_p50"]),
            "rss_growth_mb_per_hour_of_log": {m: cases[m]["rss_growth_mb_per_hour_of_log"]
                                              for m in MODES}}


def format_report(r: dict) -> str:
    lines = [f"bus-log audit, whole vs stream ({r['date']}, {r['machine']}, Python "
             f"{r['python']}, {r['rounds']} rounds; p50 over rounds, peak RSS max)",
             f"{'mode':7} {'log':>6} {'frames':>8} {'frames/s':>9} {'peak RSS MB':>11} "
             f"{'over imports':>12}"]
    for m, c in r["cases"].items():
        for s in r["seconds"]:
            x = c[f"{s:g}s"]
            lines.append(f"{m:7} {s:5g}s {x['frames']:8d} {x['frames_per_s_p50']:9.0f} "
                         f"{x['rss_peak_mb']:11.1f} {x['rss_over_imports_mb']:12.1f}")
        lines.append(f"{'':7} RSS growth {c['rss_growth_mb_per_hour_of_log']:.0f} MB per hour "
                     "of log")
    g = r["rss_growth_mb_per_hour_of_log"]
    lines.append(f"stream / whole speed {r['ratio_speed_stream_over_whole']:.2f}x (long log); "
                 f"RSS growth per hour of log: whole {g['whole']:.0f} MB, stream "
                 f"{g['stream']:.0f} MB")
    return "\n".join(lines)


if __name__ == "__main__":  # one measurement in a fresh process (see _measure)
    print(json.dumps(_one(sys.argv[1], sys.argv[2])))
