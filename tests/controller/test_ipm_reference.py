"""The optimised MPC cycle (MpcFormulation.qp + InteriorPointSolver) against the straightforward
reference implementation (controller/mpc/reference.py): the same answers.

Tolerance: 1e-9 relative on U and the forces (the production code is written to repeat every
floating-point operation of the reference, so on one machine the results are in fact bit for bit
equal; 1e-9 leaves room for a BLAS that orders sums differently between memory layouts -- after
a switch the Newton matrix can have a condition number ~1e9, so a merely reordered sum can move U
by ~1e-8 there, and such a difference would be reported by this test).
"""

import numpy as np
import pytest

from controller.mpc import MpcController
from controller.mpc.ipm import InteriorPointSolver
from controller.mpc.osqp_solver import OsqpSolver
from controller.mpc.reference import (
    ReferenceInteriorPointSolver,
    reference_controller,
    reference_qp,
)
from controller.mpc.settings import THESIS_SETTINGS, TUNED_SETTINGS
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.scenarios import build_scenario
from plant.state import Measurement

PARAMS = load_params()
RTOL = 1e-9


class _Recorder:
    """Runs a controller in closed loop and records every (x, u_prev_n, v, z) it builds a QP
    from."""

    name = "recorder"

    def __init__(self, ctrl: MpcController) -> None:
        self.ctrl = ctrl
        self.inputs: list[tuple] = []

    def reset(self) -> None:
        self.ctrl.reset()
        self.inputs.clear()

    def command(self, meas: Measurement) -> np.ndarray:
        c = self.ctrl
        x = np.asarray(meas.x, dtype=float)
        self.inputs.append((x.copy(), c._u_prev / c.formulation.u_max, x[11:15].copy(),
                            c._z.copy()))
        return c.command(meas)


def _closed_loop_inputs(settings, scenario: str, duration: float, seed: int = 0) -> list:
    rec = _Recorder(MpcController(PARAMS, settings=settings))
    ex = build_scenario(scenario, PARAMS, PLANT_DT, duration=duration, t_start=0.2, seed=seed)
    run_closed_loop(PARAMS, ex, rec)
    return rec.inputs


def _far_states(n: int, seed: int) -> list:
    """States off the road's range: large deflections (rattle-space rows) and velocities."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        x = rng.normal(size=22) * np.r_[[0.01] * 11, [0.15] * 11]
        if k % 3 == 0:
            x[:4] = -0.07 * rng.uniform(0.5, 1.2, 4)  # compressing towards the bump stops
            x[11:15] = -rng.uniform(0.1, 0.8, 4)
        out.append((x, rng.uniform(-0.5, 0.5, 4), x[11:15].copy(), None))
    return out


def _assert_close(a: np.ndarray, b: np.ndarray, what: str) -> None:
    err = np.abs(a - b)
    bad = err > RTOL * np.maximum(np.abs(b), 1e-12)
    assert not bad.any(), f"{what}: max error {err.max():.3e} at {np.flatnonzero(bad)[:5]}"


@pytest.fixture(scope="module")
def road_inputs():
    return (_closed_loop_inputs(TUNED_SETTINGS, "random-road", 1.5)
            + _closed_loop_inputs(TUNED_SETTINGS, "bump-double", 1.2))


@pytest.mark.parametrize("preset", [TUNED_SETTINGS, THESIS_SETTINGS], ids=["tuned", "thesis"])
def test_qp_and_solution_equal_the_reference_on_closed_loop_and_far_states(preset, road_inputs):
    ctrl = MpcController(PARAMS, settings=preset)
    f = ctrl.formulation
    st = preset
    fast = InteriorPointSolver(mu=st.mu, eta=st.eta, n_max=st.n_max)  # one workspace reused
    ref = ReferenceInteriorPointSolver(mu=st.mu, eta=st.eta, n_max=st.n_max)
    inputs = road_inputs if preset is TUNED_SETTINGS else _closed_loop_inputs(
        preset, "random-road", 0.8)
    inputs = inputs + _far_states(120, 5)
    switches = rs_cycles = 0
    loops = []
    loop = f._passive_emulation_loop
    f._passive_emulation_loop = lambda *a: loops.append(1) or loop(*a)  # count the clamped case
    for x, u_prev, v, z in inputs:
        z = None if z is None or z.size != f.n_internal else z
        qa, qb = f.qp(x, u_prev, v, z), reference_qp(f, x, u_prev, v, z)
        for name in ("g", "b_var", "b_const", "U0", "x0", "box_lo", "box_hi", "A_rs", "b_rs"):
            np.testing.assert_array_equal(getattr(qa, name), getattr(qb, name), err_msg=name)
        np.testing.assert_array_equal(qa.p, qb.p)
        np.testing.assert_array_equal(qa.rs_index, qb.rs_index)
        ra, rb = fast.solve(qa), ref.solve(qb)
        assert (ra.status, ra.iterations, ra.switches) == (rb.status, rb.iterations, rb.switches)
        np.testing.assert_array_equal(ra.p, rb.p)
        _assert_close(ra.U, rb.U, "U")
        switches += ra.switches
        rs_cycles += qa.A_rs.shape[0] > 0
    assert len(inputs) >= 300
    # switching, rattle-space rows and the clamped passive emulation are exercised
    assert switches > 50 and rs_cycles > 10 and len(loops) > 10


@pytest.mark.parametrize("kwargs", [dict(n_max=3), dict(switching=False),
                                    dict(mu=1.0, n_max=40, switching=False, mu_decrease=0.7),
                                    dict(n_max=30, tol=1e-6), dict(eta=0.9995)],
                         ids=["n3", "fixed", "exact", "tol", "checked-path"])
def test_solver_options_equal_the_reference(kwargs, road_inputs):
    f = MpcController(PARAMS).formulation
    fast, ref = InteriorPointSolver(**kwargs), ReferenceInteriorPointSolver(**kwargs)
    for x, u_prev, v, z in road_inputs[::15] + _far_states(12, 6):
        qp = f.qp(x, u_prev, v, z)
        ra, rb = fast.solve(qp), ref.solve(qp)
        assert (ra.status, ra.iterations, ra.switches) == (rb.status, rb.iterations, rb.switches)
        _assert_close(ra.U, rb.U, f"U {kwargs}")


def test_non_finite_data_fail_like_the_reference():
    f = MpcController(PARAMS).formulation
    x, u_prev, v, z = _far_states(1, 8)[0]
    qp = f.qp(x, u_prev, v, z)
    qp.g = qp.g.copy()
    qp.g[5] = np.nan
    ra, rb = InteriorPointSolver().solve(qp), ReferenceInteriorPointSolver().solve(qp)
    assert ra.status == rb.status == "failed" and ra.iterations == rb.iterations


def test_zero_budget_returns_the_initial_point():
    f = MpcController(PARAMS).formulation
    x, u_prev, v, z = _far_states(1, 7)[0]
    qp = f.qp(x, u_prev, v, z)
    res = InteriorPointSolver().solve(qp, time_budget_s=0.0)
    assert res.status == "budget" and res.iterations == 0
    np.testing.assert_array_equal(res.U, qp.U0)


def test_closed_loop_forces_equal_the_reference_controller():
    """Both controllers see the same measurements (the plant driven by the optimised one), so
    their internal states (damper lag, ISO filters) evolve alike; forces agree on every cycle."""
    fast, ref = MpcController(PARAMS), reference_controller(PARAMS)
    rows = []

    class Lockstep:
        name = "lockstep"

        def reset(self) -> None:
            fast.reset()
            ref.reset()

        def command(self, meas: Measurement) -> np.ndarray:
            u = fast.command(meas)
            rows.append((u.copy(), ref.command(meas)))
            return u

    ex = build_scenario("random-road", PARAMS, PLANT_DT, duration=1.5, t_start=0.2, seed=3)
    run_closed_loop(PARAMS, ex, Lockstep())
    ua = np.array([r[0] for r in rows])
    ub = np.array([r[1] for r in rows])
    assert len(rows) > 300
    _assert_close(ua, ub, "forces")
    assert fast.stats.fallbacks == ref.stats.fallbacks


def test_osqp_bounds_equal_the_straightforward_form(road_inputs):
    """OsqpSolver._bounds (in place) against np.where/concatenate, for both side patterns and
    with rattle-space rows."""
    f = MpcController(PARAMS).formulation
    solver = OsqpSolver(f)
    n_rs_seen = 0
    for x, u_prev, v, z in road_inputs[::10] + _far_states(30, 9):
        qp = f.qp(x, u_prev, v, z)
        for p in (qp.p, -qp.p):
            pr = np.repeat(p, qp.rows_per_group)
            n_rs = qp.A_rs.shape[0]
            slots = solver.rs_slots
            lo = np.concatenate([np.where(pr > 0, qp.b_const + qp.b_var, -np.inf), qp.box_lo,
                                 qp.b_rs, np.full(slots - n_rs, -np.inf)])
            hi = np.concatenate([np.where(pr > 0, np.inf, qp.b_var - qp.b_const), qp.box_hi,
                                 np.full(slots, np.inf)])
            got_lo, got_hi = solver._bounds(qp, p)
            np.testing.assert_array_equal(got_lo, lo)
            np.testing.assert_array_equal(got_hi, hi)
        n_rs_seen += n_rs > 0
    assert n_rs_seen > 3
