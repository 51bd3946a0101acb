"""The lift-off rows of the MPC (MpcSettings.liftoff, MpcFormulation.liftoff_rows): the
predicted tyre force against step-by-step simulation, which rows a cycle gets, their bounds,
the solvers keeping them, and what refuses them."""

from dataclasses import replace

import numpy as np
import pytest

from controller.design_model import Y_TIRE, build_design_model
from controller.mpc.formulation import LIFTOFF_INDEX0, MpcFormulation
from controller.mpc.settings import PRESETS, TUNED_SETTINGS, MpcSettings
from plant.damper_region import PassivityRegion
from plant.params import load_params

PARAMS = load_params()
REGION = PassivityRegion.from_params(PARAMS.dampers)
LIFT = (0.9, 0.0, 0.0, 0.95)  # FL and RR only: the rows' tyre order is checked too


@pytest.fixture(scope="module")
def small():
    s = MpcSettings(nu=3, ny=60, liftoff=LIFT, liftoff_steps=25, liftoff_rows_max=2)
    return MpcFormulation(build_design_model(PARAMS), REGION, s)


def _static_tyre_load() -> np.ndarray:
    """(4,) N: each tyre's share of its axle's static load (an independent reading)."""
    s = PARAMS.static_loads
    return np.array([s.front_axle, s.front_axle, s.rear_axle, s.rear_axle]) / 2 * PARAMS.gravity


def _simulated_tyres(f: MpcFormulation, x0: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Direct Eq. 3.2 simulation: the normalised tyre outputs of FL and RR at steps 1..25."""
    st, x, out = f.settings, x0.copy(), []
    for k in range(26):
        if k < st.nu:
            u = U[4 * k:4 * k + 4]
            y = f.C0 @ x + f.D0 @ u
            x = f.A0 @ x + f.B0 @ u
        else:
            y = f.Cp @ x
            x = f.Ap @ x
        if k >= 1:
            out.append(y[Y_TIRE][[0, 3]])
    return np.concatenate(out)


def _lifting_states(f: MpcFormulation, n: int, seed: int = 5):
    """The QPs of ``n`` random states with one velocity (states 11-21) at 0.5-2.5 m/s: many
    of them make the passive emulation predict a tyre force near lift-off."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        x = rng.normal(size=22) * np.r_[[0.01] * 11, [0.2] * 11]
        x[11 + rng.integers(0, 11)] += rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 2.5)
        qp = f.qp(x, np.zeros(4), x[11:15])
        yield qp


def test_the_lift_off_rows_predict_the_simulated_tyre_force(small):
    assert small.liftoff_tyres == [0, 3]
    np.testing.assert_allclose(small.liftoff_L * small.maxima.tire,
                               np.tile(np.array(LIFT)[[0, 3]] * _static_tyre_load()[[0, 3]], 25),
                               rtol=1e-3)  # static_loads as stated vs computed: 0.1 %
    rng = np.random.default_rng(7)
    for _ in range(3):
        x0 = rng.normal(size=small.nx) * np.r_[[0.02] * 11, [0.2] * 11, [0.5] * 4][:small.nx]
        U = rng.normal(size=small.n_u)
        np.testing.assert_allclose(small.predicted_tyre_force(x0, U),
                                   _simulated_tyres(small, x0, U), rtol=1e-9, atol=1e-12)


def test_a_cycle_gets_the_deepest_rows_per_tyre_each_met_by_the_passive_emulation(small):
    st, L = small.settings, small.liftoff_L
    seen = 0
    for qp in _lifting_states(small, 150):
        A, b = qp.all_rows()
        assert np.all(A @ qp.U0 - b > 0)  # U^0 stays strictly feasible (Eq. 3.25)
        lift = qp.rs_index >= LIFTOFF_INDEX0
        rows = qp.rs_index[lift] - LIFTOFF_INDEX0
        depth = -small.predicted_tyre_force(qp.x0, qp.U0) / L
        want: list[int] = []
        for j in range(2):  # the deepest liftoff_rows_max of each tyre beyond kappa
            mine = np.flatnonzero((depth >= st.kappa) & (np.arange(depth.size) % 2 == j))
            want += mine[np.argsort(-depth[mine], kind="stable")][:st.liftoff_rows_max].tolist()
        room = st.rs_rows_max - int((~lift).sum())  # what the rattle rows leave of the slots
        want = sorted(sorted(want, key=lambda i: -depth[i])[:max(room, 0)])
        assert want == rows.tolist()
        assert qp.A_rs.shape[0] <= st.rs_rows_max
        if rows.size:
            seen += 1
            np.testing.assert_array_equal(qp.A_rs[lift], small.MtU[rows])
            hard = -L[rows] - small.Mtx[rows] @ qp.x0  # the bound where U^0 meets it
            met = small.MtU[rows] @ qp.U0 - hard > 1e-9
            np.testing.assert_allclose(qp.b_rs[lift][met], hard[met], rtol=0, atol=1e-15)
            assert np.all(qp.b_rs[lift][~met] < hard[~met])  # loosened below U^0's value
    assert seen >= 10


def test_the_lift_off_rows_only_append_to_the_qp(small):
    """The same states without lift-off rows: the same objective, passivity and rattle rows;
    the lift-off rows come after the rattle rows."""
    f0 = MpcFormulation(build_design_model(PARAMS), REGION,
                        replace(small.settings, liftoff=(0.0, 0.0, 0.0, 0.0)))
    assert f0.liftoff_L.size == 0
    seen = 0
    for q0, q1 in zip(_lifting_states(f0, 40), _lifting_states(small, 40), strict=True):
        lift = q1.rs_index >= LIFTOFF_INDEX0
        seen += int(lift.any())
        assert not np.any(q0.rs_index >= LIFTOFF_INDEX0)
        np.testing.assert_array_equal(q0.H, q1.H)
        np.testing.assert_array_equal(q0.g, q1.g)
        np.testing.assert_array_equal(q0.b_const, q1.b_const)
        np.testing.assert_array_equal(q0.U0, q1.U0)
        np.testing.assert_array_equal(q0.rs_index, q1.rs_index[~lift])
        np.testing.assert_array_equal(q0.b_rs, q1.b_rs[~lift])
        assert not lift.any() or lift[-int(lift.sum()):].all()  # appended
    assert seen > 0


@pytest.mark.parametrize("solver", ["daqp", "ipm"])
def test_the_solvers_keep_the_lift_off_rows(small, solver):
    """Each path's answer meets every lift-off row it was given (DAQP: to its feasibility
    tolerance; the interior point: strictly, it stays inside)."""
    from controller.mpc.daqp_solver import DaqpSolver
    from controller.mpc.ipm import InteriorPointSolver

    st = small.settings
    s = DaqpSolver(small) if solver == "daqp" else InteriorPointSolver(st.mu, st.eta, st.n_max)
    bound = 0
    for qp in _lifting_states(small, 60, seed=9):
        lift = qp.rs_index >= LIFTOFF_INDEX0
        if not lift.any():
            continue
        U = s.solve(qp).U
        r = qp.A_rs[lift] @ U - qp.b_rs[lift]
        assert r.min() >= (-1e-5 if solver == "daqp" else 0.0), r
        bound += int(np.sum(r < 1e-6))
    if solver == "daqp":
        assert bound > 0  # some rows bind at the optimum: the rows do constrain the answer


def test_settings_refuse_a_bad_lift_off():
    for bad in ({"liftoff": (-0.1, 0.0, 0.0, 0.0)}, {"liftoff": (0.0, 0.0, 3.0, 0.0)},
                {"liftoff": (0.5, 0.5)}, {"liftoff_steps": 0}, {"liftoff_rows_max": 0}):
        with pytest.raises(ValueError, match="liftoff"):
            MpcSettings(**bad)  # type: ignore[arg-type]


def test_the_preset_puts_rows_on_the_rear_tyres_and_codegen_refuses_them():
    from controller.codegen.export import export_controller
    from controller.mpc import make_mpc

    assert PRESETS["preview-sensor-liftoff"].liftoff == (0.0, 0.0, 0.95, 0.95)
    assert replace(PRESETS["preview-sensor-liftoff"], liftoff=(0.0,) * 4) == \
        PRESETS["preview-sensor"]
    ctrl = make_mpc(PARAMS, {"settings": replace(TUNED_SETTINGS, liftoff=(0, 0, 0.95, 0.95))},
                    "daqp")
    with pytest.raises(ValueError, match="lift-off rows"):
        export_controller(ctrl)
