"""DAQP path (controller/mpc/daqp_solver.py): exact fixed-pattern optimum (KKT, a converged
interior point and SLSQP), warm start, sign switching, budget and fallback, closed loop."""

import numpy as np
import pytest
import scipy.optimize

from controller.design_model import build_design_model
from controller.mpc.daqp_solver import DaqpSolver, WorkingSet
from controller.mpc.formulation import MpcFormulation
from controller.mpc.ipm import InteriorPointSolver
from controller.mpc.settings import MpcSettings
from controller.registry import make_controller
from plant.damper_region import PassivityRegion
from plant.params import load_params
from plant.state import Measurement
from tests.controller.test_ipm_osqp import _far_and_road_qps

PARAMS = load_params()
REGION = PassivityRegion.from_params(PARAMS.dampers)


@pytest.fixture(scope="module")
def small():
    return MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings(nu=3, ny=40))


@pytest.fixture(scope="module")
def loop():
    """(formulation, QPs) of a closed-loop random-road run of mpc-daqp (after the settling)."""
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.scenarios import build_scenario

    ctrl = make_controller("mpc-daqp", PARAMS)
    qps, build = [], ctrl.formulation.qp

    def record(*a, **k):
        qps.append(build(*a, **k))
        return qps[-1]

    ctrl.formulation.qp = record
    run_closed_loop(PARAMS, build_scenario("random-road", PARAMS, PLANT_DT, duration=1.0), ctrl)
    del ctrl.formulation.qp
    return ctrl.formulation, qps[1000:]


def _kkt_residual(qp, res):
    """Feasibility and stationarity of res for its own pattern: (worst violation, relative
    residual of 2HU + 2g = A_act^T lam with lam >= 0 on the rows within 1e-7 of binding)."""
    A, b = qp.all_rows(res.p)
    s = A @ res.U - b
    act = s < 1e-7
    grad = 2 * qp.H @ res.U + 2 * qp.g
    lam, _ = scipy.optimize.nnls(A[act].T, grad) if act.any() else (np.zeros(0), 0.0)
    resid = np.linalg.norm(A[act].T @ lam - grad) / (1 + np.linalg.norm(grad))
    return float(-s.min()), float(resid)


def _slsqp(qp, p):
    A, b = qp.all_rows(p)
    c = 1.0 / (1.0 + abs(qp.objective(qp.U0)))
    ref = scipy.optimize.minimize(
        lambda U: c * qp.objective(U), qp.U0, jac=lambda U: c * (2 * qp.H @ U + 2 * qp.g),
        method="SLSQP", constraints=[{"type": "ineq", "fun": lambda U: A @ U - b,
                                      "jac": lambda U: A}],
        options={"ftol": 1e-12, "maxiter": 2000})
    assert ref.success
    return qp.objective(ref.x)


def test_fixed_pattern_answer_satisfies_kkt_and_matches_independent_solvers(small):
    """With the pattern fixed, DAQP's answer is feasible, stationary with nonnegative
    multipliers on its binding rows (checked directly), and no worse than a converged interior
    point (mu -> 0) or SLSQP, both of which it matches to a small tolerance."""
    solver = DaqpSolver(small, max_resolves=0)
    n_rs = 0
    for qp in _far_and_road_qps(small, 12, 1):
        res = solver.solve(qp)
        assert res.status == "ok" and solver.fallbacks == 0
        np.testing.assert_array_equal(res.p, qp.p)
        viol, resid = _kkt_residual(qp, res)
        assert viol < 1e-5 and resid < 1e-6
        ipm = InteriorPointSolver(mu=1.0, n_max=120, switching=False, mu_decrease=0.7).solve(qp)
        ref = _slsqp(qp, qp.p)
        scale = 1 + abs(res.objective)
        assert res.objective <= ipm.objective + 1e-7 * scale
        assert res.objective == pytest.approx(ipm.objective, abs=1e-5 * scale)
        assert res.objective == pytest.approx(ref, abs=1e-6 * scale)
        n_rs += qp.A_rs.shape[0] > 0
    assert n_rs >= 3  # the workspace with the rattle-space slots is exercised


def test_full_size_closed_loop_qps_satisfy_kkt(loop):
    f, qps = loop
    solver = DaqpSolver(f, max_resolves=0)
    for qp in qps[::40]:
        res = solver.solve(qp)
        viol, resid = _kkt_residual(qp, res)
        assert res.status == "ok" and viol < 1e-5 and resid < 1e-6
        assert np.all(res.U[:4] >= qp.box_lo) and np.all(res.U[:4] <= qp.box_hi)


def test_warm_start_reaches_the_cold_optimum_in_fewer_iterations(loop):
    """The last cycle's working set (kept, the default, or shifted with the horizon) changes
    where DAQP starts, not where it ends: the cold answer on every closed-loop QP; the kept set
    in well under the cold iterations (measured on 2000 QPs: 0.30 of them, shifted 0.62)."""
    f, qps = loop
    for resolves in (0, 3):
        cold = DaqpSolver(f, max_resolves=resolves, warm_start=False)
        kept = DaqpSolver(f, max_resolves=resolves)
        shifted = DaqpSolver(f, max_resolves=resolves, shift_horizon=True)
        its = np.zeros(3)
        for qp in qps:
            c, k, s = cold.solve(qp), kept.solve(qp), shifted.solve(qp)
            for w in (k, s):
                np.testing.assert_array_equal(w.p, c.p)
                assert w.objective == pytest.approx(c.objective, rel=1e-9, abs=1e-9)
                np.testing.assert_allclose(w.U, c.U, atol=1e-6)
            its += (c.iterations, k.iterations, s.iterations)
        assert its[1] < 0.6 * its[0] and its[2] < its[0]


def test_shifted_start_moves_every_group_one_step(loop):
    """shift_horizon: row j of group g + 4 of the last answer is row j of group g now, the
    last step's groups start inactive; without it the last working set is used as it was."""
    f, qps = loop
    solver = DaqpSolver(f, shift_horizon=True, max_resolves=0)
    solver.solve(qps[50])
    last, qp = solver._last, qps[51]
    start = solver._start(qp)
    rows = 4 * qp.rows_per_group
    np.testing.assert_array_equal(start.codes[4:-rows], last.codes[4 + rows:])
    assert not start.codes[-rows:].any() and last.codes[4:].any()
    solver.shift_horizon = False
    assert solver._start(qp) is last


def test_sign_switching_never_worse_and_often_better(loop):
    """Re-reading p from the answer's predicted velocities: never above the fixed pattern's
    optimum nor the OSQP path's single re-solve, strictly below on some cycles, and below the
    interior point's 8 iterations on every one; the returned pattern is the one the answer
    satisfies."""
    f, qps = loop
    full, one, fixed = (DaqpSolver(f, max_resolves=k) for k in (3, 1, 0))
    ipm = InteriorPointSolver(mu=f.settings.mu, eta=f.settings.eta, n_max=f.settings.n_max)
    better = switched = 0
    for qp in qps:
        r, r1, r0, ri = full.solve(qp), one.solve(qp), fixed.solve(qp), ipm.solve(qp)
        tol = 1e-9 * (1 + abs(r0.objective))
        assert r.objective <= r1.objective + tol <= r0.objective + 2 * tol
        assert r.objective <= ri.objective + tol
        better += r.objective < r0.objective - 1e-6
        switched += r.switches > 0
        A, b = qp.all_rows(r.p)
        assert np.min(A @ r.U - b) > -1e-5
    assert better >= 10 and switched >= 10


def test_a_worse_reread_pattern_is_not_taken(loop, monkeypatch):
    """The answer sent is the best of the patterns solved: a re-read pattern whose optimum is
    worse but feasible (here: the first damper's group of the last step forced to the other
    side, on the first captured QP where that pattern is feasible) is solved and dropped."""
    f, qps = loop
    calls = []
    ws_type = type(DaqpSolver(f)._workspace(qps[0]))
    run = ws_type.run

    def counted(self, *a):
        out = run(self, *a)
        calls.append((out[2], out[3]))  # DAQP's exit flag and objective
        return out

    monkeypatch.setattr(ws_type, "run", counted)
    for qp in qps[:300]:
        first = DaqpSolver(f, max_resolves=0).solve(qp)
        solver = DaqpSolver(f, max_resolves=1, warm_start=False)
        flipped = qp.p.copy()
        flipped[-4] = -flipped[-4]
        solver.group_velocity = lambda q, U, fl=flipped: fl.copy()  # type: ignore[method-assign]
        calls.clear()
        res = solver.solve(qp)
        # both optimal (feasible), the re-read pattern's optimum worse
        if [c[0] for c in calls] == [1, 1] and calls[1][1] > calls[0][1] + 1e-6:
            break
    else:
        pytest.fail("no captured QP with a feasible, worse flipped pattern")
    np.testing.assert_array_equal(res.p, qp.p)
    assert res.objective == pytest.approx(first.objective, rel=1e-12)


def test_iteration_cap_answers_with_the_interior_point(loop):
    """A cycle cap too small for DAQP: the interior point's answer (anytime, strictly
    feasible), status 'budget', counted; a zero time budget: the passive emulation."""
    f, qps = loop
    qp = max(qps, key=lambda q: DaqpSolver(f, warm_start=False).solve(q).iterations)
    solver = DaqpSolver(f, max_iter_cycle=2, warm_start=False)
    res = solver.solve(qp)
    ipm = InteriorPointSolver(mu=f.settings.mu, eta=f.settings.eta,
                              n_max=f.settings.n_max).solve(qp)
    assert res.status == "budget" and solver.fallbacks == 1
    np.testing.assert_array_equal(res.U, ipm.U)
    A, b = qp.all_rows(res.p)
    assert np.all(A @ res.U - b > 0)
    zero = DaqpSolver(f).solve(qp, time_budget_s=0.0)
    assert zero.status == "budget"
    np.testing.assert_array_equal(zero.U, qp.U0)


def test_cycle_budget_is_shared_and_a_short_rest_skips_the_resolve(loop):
    f, qps = loop
    for cap in (300, 40, 15):
        solver = DaqpSolver(f, max_iter_cycle=cap)
        for qp in qps[::5]:
            res = solver.solve(qp)
            assert res.iterations <= cap + (0 if res.status == "ok" else 8)
            assert np.all(res.U[:4] >= qp.box_lo) and np.all(res.U[:4] <= qp.box_hi)
    solver = DaqpSolver(f, max_iter_cycle=60, min_resolve_iter=61)
    for qp in qps[::5]:
        res = solver.solve(qp)
        if res.status == "ok":
            np.testing.assert_array_equal(res.p, qp.p)  # no re-solve: the initial pattern


def test_a_bad_warm_start_is_repaired_or_retried_cold(loop):
    """Every group's force cap and every upper u_0 bound marked active: DAQP repairs it (in
    more iterations than a cold start) and reaches the cold optimum; with a per-solve cap that
    the bad start runs into but a cold start does not, the cycle is retried cold."""
    f, qps = loop
    qp = qps[100]
    r = qp.rows_per_group
    codes = np.zeros(4 + qp.A_plus.shape[0], dtype=np.intc)
    codes[:4] = 1
    codes[4 + r - 1::r] = 2 + qp.p  # the cap row (the last of each group)
    bad = WorkingSet(codes=codes, rs=np.zeros(0, dtype=int), U=qp.U0.copy())
    cold = DaqpSolver(f, max_resolves=0, warm_start=False).solve(qp)
    solver = DaqpSolver(f, max_resolves=0)
    solver._last = bad
    repaired = solver.solve(qp)
    assert repaired.status == "ok" and repaired.iterations > cold.iterations
    assert repaired.objective == pytest.approx(cold.objective, rel=1e-9, abs=1e-9)
    capped = DaqpSolver(f, max_resolves=0, max_iter=cold.iterations + 1)
    capped._last = bad
    res = capped.solve(qp)
    assert res.status == "ok" and capped.fallbacks == 0
    assert res.iterations == 2 * cold.iterations + 1  # the capped warm try, then cold
    assert res.objective == pytest.approx(cold.objective, rel=1e-9, abs=1e-9)


def test_mpc_daqp_closed_loop_sends_passive_forces():
    """mpc-daqp on a short random road: every command inside the damper's passivity region at
    the measured velocity, no fallback, and the solver's exact answers used (no IP fallback)."""
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.scenarios import build_scenario

    ctrl = make_controller("mpc-daqp", PARAMS)
    assert ctrl.name == "mpc-daqp"
    seen: list[tuple[np.ndarray, np.ndarray]] = []
    command = ctrl.command

    def record(meas: Measurement) -> np.ndarray:
        u = command(meas)
        seen.append((np.asarray(meas.x)[11:15].copy(), u.copy()))
        return u

    ctrl.command = record
    run_closed_loop(PARAMS, build_scenario("random-road", PARAMS, PLANT_DT, duration=1.0), ctrl)
    assert len(seen) > 1000 and ctrl.stats.fallbacks == 0 and ctrl.solver.fallbacks == 0
    assert all(np.all(REGION.contains(v, u, tol=1e-6)) for v, u in seen)
    assert ctrl.stats.clipped <= 0.02 * len(seen)
    ctrl.reset()
    assert ctrl.solver._last is None


def test_rejects_bad_budgets(small):
    with pytest.raises(ValueError):
        DaqpSolver(small, max_iter_cycle=0)
    with pytest.raises(ValueError):
        DaqpSolver(small, max_resolves=-1)


def test_violation_measures_the_worst_bound_of_every_row(loop):
    """The acceptance check of an answer: <= 0 at the passive emulation (strictly feasible),
    the amount by which a u_0 bound or a passivity row is missed otherwise."""
    f, qps = loop
    qp = qps[10]
    solver = DaqpSolver(f)
    ws = solver._workspace(qp)
    ws.bounds(qp, np.repeat(qp.p, qp.rows_per_group))
    assert ws.violation(qp.U0) < 0
    U = qp.U0.copy()
    U[2] = qp.box_hi[2] + 0.25
    assert ws.violation(U) >= 0.25 - 1e-12  # the box row (rows through U[2] may add)
    A, b = qp.all_rows()
    far = qp.U0 + 5.0 * np.linalg.lstsq(A[:4 * qp.rows_per_group], -np.ones(4 * qp.rows_per_group),
                                        rcond=None)[0]
    assert ws.violation(far) == pytest.approx(float(np.max(b - A @ far)), rel=1e-9)


def test_bench_qp_reports_every_solver_and_the_gap():
    """`truck-hil bench qp` on a short run: every solver on every captured QP, the ratios
    against the IP of the same run, the IP's shortfall against its own pattern's optimum
    (never negative: the IP's iterate is feasible for that pattern)."""
    import argparse

    from hil.benchmarks import qp as bench

    report = bench.run(argparse.Namespace(duration=0.2, seed=1))
    for name in bench.SOLVERS:
        e = report[name]
        assert e["qps"] == 41 and 0 < e["p50_us"] <= e["p99_us"] <= e["max_us"]
        assert sum(e["status"].values()) == 41
    assert report["ipm"]["p50_over_ipm"] == 1.0 and report["ipm"]["iter_max"] == 8
    g = report["_gap"]
    assert -1e-9 <= g["ipm_shortfall_min"] <= g["ipm_shortfall_p50"] <= g["ipm_shortfall_p99"]
    assert g["daqp_below_ipm_p50"] >= 0
    text = bench.format_report(report)
    assert "daqp-cold" in text and "own final pattern" in text
