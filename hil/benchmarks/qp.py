"""QP solvers side by side on the same captured closed-loop QPs (ipm, osqp, daqp cold/warm).

The MPC (``mpc``, the interior point) runs the random road once (hil.offline.run_closed_loop,
ISO 8608 class B at 70 km/h); every QP it builds after the 5 s settling is kept. Then each QP is
handed to every solver in turn (the order rotating from QP to QP, so all see the same machine
load), each solver keeping its own state from QP to QP as in the loop (OSQP's and DAQP's warm
starts follow the captured sequence). Times are perf_counter (wall) and thread CPU around
``solve`` only; ratios are against the IP in the same run.

Optimality gap: the IP stops after n_max iterations. Against the exact optimum of its own final
pattern (DAQP with that pattern fixed, untimed) its objective falls short by
(V_ip - V*) / (V(U^0) - V*) of the achievable decrease, and its u_0 differs by |u_0 - u_0*|
(N, largest of the four dampers). The same two numbers are given for the DAQP path's answer
(switched pattern) against the IP's: objective below the IP's, and the u_0 difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time
from datetime import UTC, datetime

import numpy as np

SOLVERS = ("ipm", "osqp", "daqp-cold", "daqp")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--duration", type=float, default=10.0,
                        help="random-road seconds after the 5 s settling (default 10: 2000 QPs)")
    parser.add_argument("--seed", type=int, default=0, help="road seed")


def capture(duration: float, seed: int) -> tuple[object, list]:
    """(MpcController, QPs it built after the settling) of one closed-loop random-road run."""
    from controller.mpc.controller import MpcController
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.params import load_params
    from plant.scenarios import T_START, build_scenario

    params = load_params()
    ctrl = MpcController(params)
    exc = build_scenario("random-road", params, PLANT_DT, duration=duration, seed=seed)
    qps: list = []
    build = ctrl.formulation.qp

    def record(*a, **k):
        qps.append(build(*a, **k))
        return qps[-1]

    ctrl.formulation.qp = record  # type: ignore[method-assign]
    try:
        run_closed_loop(params, exc, ctrl)
    finally:
        del ctrl.formulation.qp
    skip = int(round(T_START / ctrl.settings.ts))
    return ctrl, qps[skip:]


def _solvers(formulation) -> dict:
    from controller.mpc.daqp_solver import DaqpSolver
    from controller.mpc.ipm import InteriorPointSolver
    from controller.mpc.osqp_solver import OsqpSolver

    st = formulation.settings
    return {"ipm": InteriorPointSolver(mu=st.mu, eta=st.eta, n_max=st.n_max),
            "osqp": OsqpSolver(formulation),
            "daqp-cold": DaqpSolver(formulation, warm_start=False),
            "daqp": DaqpSolver(formulation)}


def _side_by_side(qps: list, solvers: dict) -> dict[str, dict[str, list]]:
    """Every QP to every solver, the order rotating per QP: wall/CPU times and results."""
    names = list(solvers)
    out: dict[str, dict[str, list]] = {n: {"wall": [], "cpu": [], "res": []} for n in names}
    for i, qp in enumerate(qps):
        k = i % len(names)
        for name in names[k:] + names[:k]:
            c0, t0 = time.thread_time(), time.perf_counter()
            res = solvers[name].solve(qp)
            t1 = time.perf_counter()
            rec = out[name]
            rec["cpu"].append(time.thread_time() - c0)
            rec["wall"].append(t1 - t0)
            rec["res"].append(res)
    return out


def _pct(x, q) -> float:
    return float(np.percentile(np.asarray(x, dtype=float), q))


def _gap(formulation, qps: list, ipm: list, daqp: list) -> dict[str, float]:
    """The IP's shortfall against its own final pattern's optimum, and DAQP's answer against
    the IP's (module docstring)."""
    from controller.mpc.daqp_solver import DaqpSolver

    exact = DaqpSolver(formulation, max_resolves=0, warm_start=False)
    um = formulation.u_max
    short, du_own, dv, du = [], [], [], []
    for qp, ri, rd in zip(qps, ipm, daqp, strict=True):
        opt = exact.solve(dataclasses.replace(qp, p=ri.p))
        decrease = qp.objective(qp.U0) - opt.objective
        if opt.status == "ok" and decrease > 1e-6 * (1 + abs(opt.objective)):
            short.append((ri.objective - opt.objective) / decrease)
            du_own.append(float(np.max(np.abs(ri.U[:4] - opt.U[:4]))) * um)
        dv.append(ri.objective - rd.objective)
        du.append(float(np.max(np.abs(ri.U[:4] - rd.U[:4]))) * um)
    return {"ipm_shortfall_p50": _pct(short, 50), "ipm_shortfall_p99": _pct(short, 99),
            "ipm_shortfall_min": float(np.min(short)),
            "ipm_u0_diff_own_pattern_p50_n": _pct(du_own, 50),
            "ipm_u0_diff_own_pattern_p99_n": _pct(du_own, 99),
            "daqp_below_ipm_p50": _pct(dv, 50), "daqp_below_ipm_min": float(np.min(dv)),
            "daqp_below_ipm_share": float(np.mean(np.asarray(dv) > 1e-9)),
            "daqp_above_ipm_qps": int(np.sum(np.asarray(dv) < -1e-9)),
            "u0_diff_daqp_ipm_p50_n": _pct(du, 50), "u0_diff_daqp_ipm_p99_n": _pct(du, 99),
            "qps_compared": len(short)}


def run(args: argparse.Namespace) -> dict:
    duration, seed = getattr(args, "duration", 10.0), getattr(args, "seed", 0)
    load0 = os.getloadavg()
    ctrl, qps = capture(duration, seed)
    f = ctrl.formulation  # type: ignore[attr-defined]
    solvers = _solvers(f)
    rec = _side_by_side(qps, solvers)
    report: dict = {}
    for name, r in rec.items():
        us, cpu = np.asarray(r["wall"]) * 1e6, np.asarray(r["cpu"]) * 1e6
        its = [x.iterations for x in r["res"]]
        statuses = [x.status for x in r["res"]]
        report[name] = {"qps": len(us), "p50_us": _pct(us, 50), "p99_us": _pct(us, 99),
                        "max_us": float(us.max()), "cpu_p50_us": _pct(cpu, 50),
                        "cpu_p99_us": _pct(cpu, 99), "iter_p50": _pct(its, 50),
                        "iter_max": int(max(its)),
                        "status": {s: statuses.count(s) for s in sorted(set(statuses))}}
        if hasattr(solvers[name], "fallbacks"):
            report[name]["ipm_fallbacks"] = int(solvers[name].fallbacks)
    base = report["ipm"]
    for e in report.values():
        for key in ("p50_us", "p99_us", "max_us", "cpu_p50_us", "cpu_p99_us"):
            e[key.removesuffix("_us") + "_over_ipm"] = e[key] / base[key]
    report["_gap"] = _gap(f, qps, rec["ipm"]["res"], rec["daqp"]["res"])
    report["_meta"] = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "machine": f"{platform.machine()} {os.cpu_count()} CPU, {platform.python_version()}",
        "loadavg_start": list(load0), "loadavg_end": list(os.getloadavg()),
        "duration_s": duration, "seed": seed, "n": int(qps[0].n_u) if qps else 0,
        "m_passivity": int(qps[0].A_plus.shape[0]) if qps else 0,
        "qps_with_rattle_rows": int(sum(q.A_rs.shape[0] > 0 for q in qps)),
    }
    return report


def format_report(report: dict) -> str:
    meta = report.get("_meta", {})
    lines = [f"QP solve time on {meta.get('duration_s', 0):g} s of captured closed-loop QPs "
             f"(random road, seed {meta.get('seed', 0)}, n = {meta.get('n', 0)}, "
             f"{meta.get('m_passivity', 0)} passivity rows, "
             f"{meta.get('qps_with_rattle_rows', 0)} QPs with rattle rows), "
             f"{meta.get('date', '')}, {meta.get('machine', '')}, load "
             f"{meta.get('loadavg_start', [0])[0]:.2f}->{meta.get('loadavg_end', [0])[0]:.2f}",
             f"{'solver':<10} {'QPs':>5} {'p50 us':>8} {'p99 us':>8} {'max us':>8} "
             f"{'p50/ipm':>8} {'p99/ipm':>8} {'cpu p50':>8} {'cpu p99':>8} {'it p50':>7} "
             f"{'it max':>7}  status"]
    for name, e in report.items():
        if name.startswith("_"):
            continue
        st = ", ".join(f"{k} {v}" for k, v in e["status"].items())
        if e.get("ipm_fallbacks"):
            st += f" (IP fallback {e['ipm_fallbacks']})"
        lines.append(f"{name:<10} {e['qps']:>5} {e['p50_us']:>8.1f} {e['p99_us']:>8.1f} "
                     f"{e['max_us']:>8.1f} {e['p50_over_ipm']:>8.2f} {e['p99_over_ipm']:>8.2f} "
                     f"{e['cpu_p50_us']:>8.1f} {e['cpu_p99_us']:>8.1f} {e['iter_p50']:>7.0f} "
                     f"{e['iter_max']:>7}  {st}")
    g = report.get("_gap")
    if g:
        lines.append(f"IP vs the optimum of its own final pattern ({g['qps_compared']} QPs): "
                     f"objective short by p50 {100 * g['ipm_shortfall_p50']:.1f} % / p99 "
                     f"{100 * g['ipm_shortfall_p99']:.1f} % of the achievable decrease, u_0 "
                     f"differs by p50 {g['ipm_u0_diff_own_pattern_p50_n']:.0f} / p99 "
                     f"{g['ipm_u0_diff_own_pattern_p99_n']:.0f} N")
        lines.append(f"daqp (switched) vs IP: objective lower on "
                     f"{100 * g['daqp_below_ipm_share']:.2f} % of the QPs (by p50 "
                     f"{g['daqp_below_ipm_p50']:.3g}), higher on {g['daqp_above_ipm_qps']} (by "
                     f"at most {-min(g['daqp_below_ipm_min'], 0.0):.3g}), "
                     f"u_0 differs by p50 {g['u0_diff_daqp_ipm_p50_n']:.0f} / p99 "
                     f"{g['u0_diff_daqp_ipm_p99_n']:.0f} N")
    lines.append("(wall time around solve() only; cpu = thread CPU time; every solver on every "
                 "QP, the order rotating)")
    return "\n".join(lines)
