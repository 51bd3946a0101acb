"""Per-cycle time of the generated C controller beside the Python MPC, in the same run.

One closed-loop random-road run (ISO 8608 class B, 70 km/h) with both controllers in lockstep:
every cycle the Python ``MpcController.command`` and the C ``tsc_solve`` (through ctypes) get the
same measurement, each timed with perf_counter around its own call (the order alternates each
cycle); the plant gets the Python command. The states of that run are then replayed through a
native harness (controller/codegen/bench_main.c, same -O2 build, clock_gettime around each call)
for the C time without the ctypes/numpy call overhead: ``tsc_solve`` and the whole ``tsc_step``
(frames in, frame out). Ratios are Python / C. On a shared machine read p99/max with the load.
"""

from __future__ import annotations

import argparse
import os
import platform
import subprocess
import tempfile
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from controller.codegen.build import (
    CFLAGS,
    build,
    compiler,
    daqp_object,
    daqp_sources,
    memory_report,
)
from controller.codegen.ctypes_controller import CController
from controller.codegen.emitter import DAQP_DIR, emit
from controller.codegen.export import export_controller
from controller.mpc.controller import MpcController
from hil.stats import unit_stats
from plant.params import load_params
from plant.state import Measurement

HARNESS = Path(__file__).resolve().parents[2] / "controller" / "codegen" / "bench_main.c"
STACK_HARNESS = HARNESS.with_name("stack_main.c")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=10.0,
                        help="random-road seconds after the start (default 10: ~3000 cycles)")
    parser.add_argument("--seed", type=int, default=0, help="road seed")
    parser.add_argument("--solver", default="daqp", choices=("daqp", "ipm"),
                        help="the MPC's solver path on both sides: daqp (mpc-daqp against "
                             "mpc-daqp-c, the default) or ipm (mpc against mpc-c)")
    parser.add_argument("--t-start", type=float, default=5.0,
                        help="flat-road settling before the road starts, s (default 5)")


def _summary(times) -> dict[str, Any]:
    """The percentile schema (hil.stats.unit_stats, ms) of per-cycle times in s, with the mean
    and the cycle count."""
    ms = np.asarray(times, dtype=float) * 1e3
    return {**unit_stats(times, "ms", 1e3), "mean_ms": float(ms.mean()), "cycles": int(ms.size)}


def _timed_in_turn(first: Callable[[Measurement], np.ndarray],
                   second: Callable[[Measurement], np.ndarray],
                   meas: Measurement) -> tuple[np.ndarray, np.ndarray, float, float]:
    """``first(meas)`` then ``second(meas)``, each timed with perf_counter.

    Returns:
        (first's command, second's command, first's time s, second's time s).
    """
    t0 = time.perf_counter()
    a = first(meas)
    t1 = time.perf_counter()
    b = second(meas)
    t2 = time.perf_counter()
    return a, b, t1 - t0, t2 - t1


class _Pair:
    """Python and C controller on the same measurement, each call timed."""

    name = "pair"

    def __init__(self, py: MpcController, c: CController) -> None:
        self.py, self.c = py, c
        self.t_py: list[float] = []
        self.t_c: list[float] = []
        self.states: list[np.ndarray] = []
        self.max_rel = 0.0

    def reset(self) -> None:
        self.py.reset()
        self.c.reset()

    def command(self, meas: Measurement) -> np.ndarray:
        self.states.append(np.array(meas.x, dtype=float))
        if len(self.states) % 2:
            u, uc, dt_py, dt_c = _timed_in_turn(self.py.command, self.c.command, meas)
        else:
            uc, u, dt_c, dt_py = _timed_in_turn(self.c.command, self.py.command, meas)
        self.t_py.append(dt_py)
        self.t_c.append(dt_c)
        self.max_rel = max(self.max_rel, float(np.max(np.abs(uc - u) / np.maximum(np.abs(u),
                                                                                     1.0))))
        return u


def run_harness(out: Path, harness: Path, stem: str, inputs: dict[str, np.ndarray],
                n: int) -> np.ndarray:
    """Build a native bench harness against out/<stem>.o and out/<stem>_data.o and run it.

    Args:
        out: the folder of the emitted, built C code; the harness's files go there too.
        harness: the harness's C source.
        stem: the objects' stem ("tsc", "tsc_est"); the executable is <stem>_bench.
        inputs: file name -> array, written raw in order and passed in that order.
        n: cycles, the argument after the inputs.

    Returns:
        The little-endian float64 contents of the times.bin the harness writes.
    """
    exe = out / f"{stem}_bench"
    daqp = [str(out / "tsc_daqp.o"), *(str(out / daqp_object(s)) for s in daqp_sources(out))] \
        if stem == "tsc" and daqp_sources(out) else []
    inc = ["-I", str(out / DAQP_DIR / "include")] if daqp else []
    cmd = [compiler(), *CFLAGS, "-I", str(out), *inc, str(harness), str(out / f"{stem}.o"),
           str(out / f"{stem}_data.o"), *daqp, "-o", str(exe), "-lm"]
    subprocess.run(cmd, check=True, capture_output=True, cwd=out)
    paths = [out / name for name in inputs]
    for path, values in zip(paths, inputs.values(), strict=True):
        values.tofile(path)
    subprocess.run([str(exe), *map(str, paths), str(n), str(out / "times.bin")], check=True,
                   capture_output=True)
    return np.fromfile(out / "times.bin", dtype="<f8")


def state_frames(states: np.ndarray) -> np.ndarray:
    """(n, 40) bytes: the five TruckState frames of each state (n, 22), clipped into the DBC
    range, seq = row number, 19.4 m/s."""
    from dbc.codec import Codec, TruckStateFrame

    codec = Codec()
    lo, hi, _, _ = codec.state_limits()
    return np.array([[b for m in codec.encode_state(TruckStateFrame(
        seq=k, x=np.clip(x, lo, hi), speed=19.4)) for b in m.data]
        for k, x in enumerate(states)], dtype=np.uint8)


def stack_high_water(out: Path, states: np.ndarray, codec_frames: np.ndarray) -> dict[str, int]:
    """Measured stack (bytes) of tsc_init + tsc_solve and of tsc_init + tsc_step over these
    states (controller/codegen/stack_main.c: a painted thread stack, less what a thread that
    does nothing touches), beside the static worst case of our own code (memory_report).

    On the DAQP path the measured figure includes DAQP's calls, which the static one cannot.
    """
    n = states.shape[0]
    base, solve, step = run_harness(out, STACK_HARNESS, "tsc", {
        "states.bin": states.astype("<f8"), "frames.bin": codec_frames.astype(np.uint8)}, n)
    static = memory_report(out).worst_stack
    return {"tsc_solve": int(solve - base), "tsc_step": int(step - base),
            "tsc_solve_static": static.get("tsc_solve", 0),
            "tsc_step_static": static.get("tsc_step", 0)}


def _native(out: Path, states: np.ndarray, codec_frames: np.ndarray) -> tuple[np.ndarray, ...]:
    n = states.shape[0]
    t = run_harness(out, HARNESS, "tsc", {"states.bin": states.astype("<f8"),
                                          "frames.bin": codec_frames.astype(np.uint8)}, n)
    return t[:n], t[n:]


def run(args: argparse.Namespace) -> dict:
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.scenarios import build_scenario

    params = load_params()
    duration = getattr(args, "duration", 10.0)
    exc = build_scenario("random-road", params, PLANT_DT, duration=duration,
                         seed=getattr(args, "seed", 0), t_start=getattr(args, "t_start", 5.0))
    load0 = os.getloadavg()
    with tempfile.TemporaryDirectory(prefix="tsc_bench_") as tmp:
        out = Path(tmp)
        solver = getattr(args, "solver", "daqp")
        py = MpcController(params, solver=solver)
        emit(export_controller(py), out)
        c = CController(build(out))
        pair = _Pair(py, c)
        run_closed_loop(params, exc, pair)
        states = np.array(pair.states)
        frames = state_frames(states)
        t_solve, t_step = _native(out, states, frames)
        stack = stack_high_water(out, states, frames)
    rep: dict = {"python": _summary(pair.t_py), "c_ctypes": _summary(pair.t_c),
           "c_native_solve": _summary(t_solve), "c_native_step": _summary(t_step)}
    rep["_meta"] = finish(rep, load0, duration, max_rel_force_diff=pair.max_rel,
                          solver=getattr(args, "solver", "daqp"), stack_bytes=stack)
    return rep


def finish(rep: dict, load0, duration: float, **extra) -> dict:
    """Add the Python / C ratios to every entry but "python" and return the "_meta" entry
    (date, machine, load before and after, duration, extra, cflags)."""
    base = rep["python"]
    for k in rep:
        if k != "python":
            rep[k]["p50_ratio"] = base["p50_ms"] / rep[k]["p50_ms"]
            rep[k]["p99_ratio"] = base["p99_ms"] / rep[k]["p99_ms"]
    return {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.machine()} {os.cpu_count()} CPU, {platform.processor() or '?'}, "
                   f"Python {platform.python_version()}",
        "loadavg_start": list(load0), "loadavg_end": list(os.getloadavg()),
        "duration_s": duration, **extra, "cflags": " ".join(CFLAGS),
    }


def table(report: dict, title: str, what: str, labels: dict[str, str], width: int) -> list[str]:
    """Title line with date, machine and load, then one row per entry of labels."""
    meta = report.get("_meta", {})
    lines = [f"{title}, {meta.get('date', '')}, {meta.get('machine', '')}, load "
             f"{meta.get('loadavg_start', [0])[0]:.2f}->{meta.get('loadavg_end', [0])[0]:.2f}",
             f"{what:<{width}} {'cycles':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
             f"{'py/c p50':>9} {'py/c p99':>9}"]
    for key, label in labels.items():
        e = report[key]
        r50 = f"{e['p50_ratio']:.1f}" if "p50_ratio" in e else "1"
        r99 = f"{e['p99_ratio']:.1f}" if "p99_ratio" in e else "1"
        lines.append(f"{label:<{width}} {e['cycles']:>6} {e['p50_ms']:>8.4f} "
                     f"{e['p99_ms']:>8.4f} {e['max_ms']:>8.4f} {r50:>9} {r99:>9}")
    return lines


def format_report(report: dict) -> str:
    meta = report.get("_meta", {})
    py = {"daqp": "mpc-daqp", "ipm": "mpc"}.get(meta.get("solver", "ipm"), "mpc")
    labels = {"python": f"python ({py})", "c_ctypes": "C via ctypes", "c_native_solve":
              "C tsc_solve", "c_native_step": "C tsc_step"}
    lines = table(report, "C controller vs Python MPC per cycle, closed-loop random road, "
                  "same run", "controller", labels, 18)
    lines.append(f"(native = the same states replayed through a C harness, {meta.get('cflags')};"
                 f" largest relative force difference C vs Python in the run: "
                 f"{meta.get('max_rel_force_diff', float('nan')):.1e})")
    st = meta.get("stack_bytes")
    if st:
        lines.append(f"stack measured over the run's states (painted thread stack): tsc_solve "
                     f"{st['tsc_solve']} B, tsc_step {st['tsc_step']} B; static worst case of "
                     f"our own code {st['tsc_solve_static']} / {st['tsc_step_static']} B")
    return "\n".join(lines)
