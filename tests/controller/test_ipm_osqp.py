"""Interior-point (Algorithm 2) and OSQP paths on the same QPs, and a dense reference solve."""

import numpy as np
import pytest
import scipy.optimize

from controller.design_model import build_design_model
from controller.mpc.formulation import MpcFormulation
from controller.mpc.ipm import InteriorPointSolver
from controller.mpc.osqp_solver import OsqpSolver
from controller.mpc.settings import MpcSettings
from plant.damper_region import PassivityRegion
from plant.params import load_params

PARAMS = load_params()
REGION = PassivityRegion.from_params(PARAMS.dampers)


def _states(n, seed):
    rng = np.random.default_rng(seed)
    xs = rng.normal(size=(n, 22)) * np.r_[[0.01] * 11, [0.15] * 11]
    xs[0, :4] = -0.07  # compressing towards the bump stops: rattle rows
    xs[0, 11:15] = -0.5
    return xs


@pytest.fixture(scope="module")
def small():
    return MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings(nu=2, ny=40))


@pytest.fixture(scope="module")
def full():
    return MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings())


def _exact_ipm():
    return InteriorPointSolver(mu=1.0, n_max=80, switching=False, mu_decrease=0.7)


def _reference(qp):
    """Dense SLSQP solve of the same QP (objective scaled for SLSQP's tolerances)."""
    A, b = qp.all_rows()
    c = 1.0 / (1.0 + abs(qp.objective(qp.U0)))
    ref = scipy.optimize.minimize(
        lambda U: c * qp.objective(U), qp.U0, jac=lambda U: c * (2 * qp.H @ U + 2 * qp.g),
        method="SLSQP",
        constraints=[{"type": "ineq", "fun": lambda U: A @ U - b, "jac": lambda U: A}],
        options={"ftol": 1e-10, "maxiter": 1000})
    ref.fun = qp.objective(ref.x)
    assert np.all(A @ ref.x - b >= -1e-8)
    return ref


def test_ipm_osqp_and_dense_reference_agree_on_fixed_patterns(small):
    for x in _states(4, 1):
        qp = small.qp(x, np.zeros(4), x[11:15])
        ref = _reference(qp)
        assert ref.success
        ipm = _exact_ipm().solve(qp)
        osq = OsqpSolver(small, eps=1e-7, max_iter=20000, resolve_switch=False).solve(qp)
        scale = 1 + abs(ref.fun)
        assert ipm.objective == pytest.approx(ref.fun, abs=1e-5 * scale)
        assert osq.objective == pytest.approx(ref.fun, abs=1e-5 * scale)
        np.testing.assert_allclose(ipm.U, ref.x, atol=2e-3)
        np.testing.assert_allclose(osq.U, ref.x, atol=2e-3)


def test_ipm_and_osqp_agree_on_the_full_size_problem(full):
    solver = OsqpSolver(full, eps=1e-7, max_iter=20000, resolve_switch=False)
    for x in _states(3, 2):
        qp = full.qp(x, np.zeros(4), x[11:15])
        ipm = _exact_ipm().solve(qp)
        osq = solver.solve(qp)  # one OSQP instance, updated per problem (incl. rattle slots)
        assert ipm.objective == pytest.approx(osq.objective, rel=1e-5, abs=1e-4)
        np.testing.assert_allclose(ipm.U[:4], osq.U[:4], atol=1e-3)


def test_every_iterate_is_strictly_feasible_and_anytime(full):
    """Algorithm 2 with 0..8 iterations and with a zero time budget: all strictly feasible,
    and the final answer satisfies the constraints of the final switching pattern."""
    switched = 0
    for x in _states(6, 3):
        qp = full.qp(x, np.zeros(4), x[11:15])
        V_prev = None
        for n in range(9):
            res = InteriorPointSolver(n_max=n).solve(qp)
            assert res.iterations == n and res.status == "ok"
            A, b = qp.all_rows(res.p)
            assert np.all(A @ res.U - b > 0)
            switched += res.switches
            V_prev = res.objective if V_prev is None else V_prev
        assert res.objective < qp.objective(qp.U0)  # descends from the passive emulation
        budget = InteriorPointSolver().solve(qp, time_budget_s=0.0)
        assert budget.status == "budget" and budget.iterations == 0
        np.testing.assert_array_equal(budget.U, qp.U0)
    assert switched > 0  # the switching of Eq. 3.18-3.21 is exercised


def test_switching_reaches_lower_cost_than_the_fixed_initial_pattern(full):
    """Letting the passivity side switch (Eq. 3.21) never ends worse than the fixed pattern at
    the same mu once the barrier path has converged (40 iterations), and is strictly better on
    some states, also within the n_max = 8 of Appendix B. (After 8 iterations alone it can be
    worse: with f_max = 15.5 kN one of these 12 states is at -8059 switched vs -8696 fixed after
    8 iterations and at -11152 vs -10216 after 20: the switched path takes shorter steps first.)"""
    better = better_8 = 0
    for x in _states(12, 4):
        qp = full.qp(x, np.zeros(4), x[11:15])
        sw = InteriorPointSolver(n_max=40).solve(qp)
        fixed = InteriorPointSolver(n_max=40, switching=False).solve(qp)
        assert sw.objective <= fixed.objective + 1e-6 * (1 + abs(fixed.objective))
        better += sw.objective < fixed.objective - 1e-6 * (1 + abs(fixed.objective))
        sw8 = InteriorPointSolver(n_max=8).solve(qp)
        fixed8 = InteriorPointSolver(n_max=8, switching=False).solve(qp)
        better_8 += sw8.objective < fixed8.objective - 1e-6 * (1 + abs(fixed8.objective))
    assert better >= 3 and better_8 >= 3


def test_osqp_result_u0_inside_its_box_and_resolve_updates_pattern(full):
    solver = OsqpSolver(full)
    for x in _states(5, 6):
        qp = full.qp(x, np.zeros(4), x[11:15])
        res = solver.solve(qp)
        assert res.status in ("ok", "budget")
        assert np.all(res.U[:4] >= qp.box_lo - 1e-12) and np.all(res.U[:4] <= qp.box_hi + 1e-12)
        v = full.predicted_velocity(qp.x0, res.U)[4:]
        assert res.p.shape == v.shape


def _far_and_road_qps(f, n=40, seed=7):
    """QPs from random states, a third of them compressing towards the bump stops (rattle
    rows), all from u_prev = 0."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        x = rng.normal(size=22) * np.r_[[0.01] * 11, [0.15] * 11]
        if k % 3 == 0:
            x[:4] = -0.07 * rng.uniform(0.8, 1.2, 4)
            x[11:15] = -rng.uniform(0.2, 0.8, 4)
        out.append(f.qp(x, np.zeros(4), x[11:15]))
    return out


def test_osqp_cycle_budget_is_shared_by_both_solves_and_u0_stays_realisable(full):
    """The first solve and the re-solve together never exceed max_iter_cycle; a cycle that
    stops on the budget still sends a u_0 inside its box; a budget too small for a re-solve
    keeps the first solve's pattern (the passive emulation's)."""
    qps = _far_and_road_qps(full)
    assert sum(q.A_rs.shape[0] > 0 for q in qps) >= 5  # the slotted problem is exercised
    for budget in (120, 30, 12):
        solver = OsqpSolver(full, max_iter=budget)
        statuses = set()
        for qp in qps:
            res = solver.solve(qp)
            statuses.add(res.status)
            assert res.iterations <= budget
            assert res.status in ("ok", "budget")
            assert np.all(res.U[:4] >= qp.box_lo) and np.all(res.U[:4] <= qp.box_hi)
        if budget == 12:
            assert "budget" in statuses
    # min_resolve_iter above what the first solve leaves: never a re-solve, pattern = initial
    solver = OsqpSolver(full, max_iter=20, min_resolve_iter=21)
    for qp in qps[:10]:
        res = solver.solve(qp)
        np.testing.assert_array_equal(res.p, qp.p)
        assert res.iterations <= 20


def test_osqp_split_problem_has_the_optimum_of_the_single_problem(full):
    """The problem without rattle-space slots (cycles without rattle rows) and the one with
    them reach the optimum of the single slotted problem of before."""
    kw = dict(eps=1e-7, max_iter=20000, resolve_switch=False)
    split, single = OsqpSolver(full, **kw), OsqpSolver(full, split_rattle=False, **kw)
    assert split._plain is not split._slotted and single._plain is single._slotted
    assert split._plain.m == single._plain.m - full.settings.rs_rows_max
    n_rs = 0
    for qp in _far_and_road_qps(full, n=12, seed=8):
        a, b = split.solve(qp), single.solve(qp)
        assert a.status == b.status == "ok"
        np.testing.assert_allclose(a.U, b.U, atol=1e-4)
        assert a.objective == pytest.approx(b.objective, rel=1e-6, abs=1e-4)
        n_rs += qp.A_rs.shape[0] > 0
    assert 0 < n_rs < 12  # both problems used


def test_osqp_rejects_a_zero_budget(full):
    with pytest.raises(ValueError, match="max_iter"):
        OsqpSolver(full, max_iter=0)


def test_osqp_direct_extension_calls_equal_the_wrapper(full):
    """The per-cycle calls straight to osqp's extension object (bounds clamped to OSQP_INFTY
    as the wrapper does; settings through its update_settings) give the wrapper's answers bit
    for bit over a warm-started sequence, with and without a (non-binding) time budget."""
    fast, wrapped = OsqpSolver(full), OsqpSolver(full)
    assert fast._plain._ext is not None and fast._slotted._ext is not None
    wrapped._plain._ext = wrapped._slotted._ext = None
    for k, qp in enumerate(_far_and_road_qps(full, n=20, seed=9)):
        budget = 10.0 if k % 3 == 1 else None  # s: sets OSQP's time_limit, never reached
        a, b = fast.solve(qp, budget), wrapped.solve(qp, budget)
        assert (a.status, a.iterations) == (b.status, b.iterations)
        np.testing.assert_array_equal(a.U, b.U)
        np.testing.assert_array_equal(a.p, b.p)


def test_osqp_time_budget_stops_the_solve_and_u0_stays_realisable(full):
    """A binding time budget (OSQP's time_limit, set through the extension) stops ADMM early:
    fewer iterations than without it, u_0 inside its box; an unlimited solve afterwards lifts
    the time_limit again."""
    qps = _far_and_road_qps(full, n=8, seed=10)
    free = [OsqpSolver(full, warm_start=False).solve(qp) for qp in qps]
    timed = OsqpSolver(full, warm_start=False)
    stopped = 0
    for qp, ref in zip(qps, free, strict=True):
        res = timed.solve(qp, 2e-5)
        assert res.status in ("budget", "ok", "failed")
        if res.status != "failed":
            assert np.all(res.U[:4] >= qp.box_lo) and np.all(res.U[:4] <= qp.box_hi)
        stopped += res.iterations < ref.iterations
        timed.solve(qp)
        used = timed._last
        assert used.prob.settings.time_limit >= 1e9 and not used.timed  # the limit was lifted
    assert stopped >= 4
