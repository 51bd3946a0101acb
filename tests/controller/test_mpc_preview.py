"""Road preview (Eq. P.1) and lagged-force passivity rows against step-by-step simulation."""

import numpy as np
import pytest

from controller.design_model import build_design_model
from controller.mpc.formulation import MpcFormulation
from controller.mpc.settings import MpcSettings
from plant.damper_region import PassivityRegion
from plant.params import load_params

PARAMS = load_params()
REGION = PassivityRegion.from_params(PARAMS.dampers)


@pytest.fixture(scope="module")
def prev():
    s = MpcSettings(nu=3, ny=60, preview_s=0.1, iso_filters=True, tail="lq")
    return MpcFormulation(build_design_model(PARAMS), REGION, s)


def _simulate(f: MpcFormulation, x0: np.ndarray, R: np.ndarray, U: np.ndarray):
    """Eq. 3.2 with the road force of Eq. P.1 as an input, from the continuous model's own
    discretisation of [B, E] (not the formulation's condensed matrices): cost, velocities."""
    st = f.settings
    w2 = np.concatenate([st.weights.outputs(), st.weights.iso_outputs()]) ** 2
    npv = f.n_preview
    x = x0.copy()
    J, vel = 0.0, []
    for k in range(st.ny):
        w = R[4 * (1 + min(k, npv - 1)):][:4]
        if k < st.nu:
            u = U[4 * k:4 * k + 4]
            y = f.C0 @ x + f.D0 @ u + f.Dr0 @ w
            J += float(y @ (w2 * y) + st.weights.u**2 * u @ u)
            vel.append(x[11:15].copy())
            x = f.A0 @ x + f.B0 @ u + f.E0 @ w
        else:
            y = f.Cp @ x + f.Drp @ w
            J += float(y @ (w2 * y))
            x = f.Ap @ x + f.Ep @ w
    return J, np.concatenate(vel)


def test_preview_blocks_follow_the_horizon(prev):
    assert prev.n_preview == 20 and prev.n_road_in == 4 * 21
    assert prev.F.shape == (prev.nx + prev.n_road_in, prev.n_u)


def test_condensed_preview_cost_and_velocities_match_simulation(prev):
    rng = np.random.default_rng(5)
    nx = prev.nx
    for _ in range(3):
        x0 = rng.normal(size=nx) * 0.01
        R = rng.normal(size=prev.n_road_in) * 0.2
        U = rng.normal(size=prev.n_u)
        J, vel = _simulate(prev, x0, R, U)
        J0, _ = _simulate(prev, x0, R, np.zeros(prev.n_u))
        xe = np.concatenate([x0, R])
        assert J - J0 == pytest.approx(U @ prev.H @ U + 2 * (prev.F.T @ xe) @ U, rel=1e-9)
        np.testing.assert_allclose(prev.predicted_velocity(xe, U), vel, rtol=1e-9, atol=1e-12)


def test_road_input_matches_a_tyre_force_step():
    """E (per normalised newton at each tyre) against the design model's own road-height input:
    a road height r under tyre l is the force k_t,l r (rates zero)."""
    model = build_design_model(PARAMS)
    f = MpcFormulation(model, REGION, MpcSettings(preview_s=0.05, iso_filters=False,
                                                  damper_lag=False))
    sys = model.relative(0.0)
    _, Br, _ = model.absolute(0.0)
    Br_rel = model.transformation() @ Br  # relative-state derivative per metre of road
    k_t = model.k_pars[:4]
    E_si = f.E0[:22] / f.u_max  # per newton, discretised
    from controller.mpc.preview import discretise_input
    ref = discretise_input(sys.A, Br_rel / k_t[None, :], f.settings.ts)
    np.testing.assert_allclose(E_si, ref, rtol=1e-9, atol=1e-15)


def test_qp_with_and_without_road_and_the_u0_box_velocity(prev):
    x = np.zeros(22)
    qp0 = prev.qp(x, np.zeros(4), x[11:15], None, None)
    R = np.zeros(prev.n_road_in)
    R[0::4] = 0.3  # a road force under FL over the whole preview
    qp1 = prev.qp(x, np.zeros(4), x[11:15], None, R)
    assert np.allclose(qp0.x0[:prev.nx], 0) and np.array_equal(qp1.x0[prev.nx:], R)
    assert not np.allclose(qp0.g, qp1.g)
    A, b = qp1.all_rows()
    assert np.all(A @ qp1.U0 - b > 0)


@pytest.mark.parametrize("mode", ["demand", "force"])
def test_passivity_groups_constrain_what_the_setting_names(mode):
    s = MpcSettings(nu=4, ny=60, passivity_on=mode)
    f = MpcFormulation(build_design_model(PARAMS), REGION, s)
    rng = np.random.default_rng(7)
    lag = slice(22, 26)
    x0 = rng.normal(size=f.nx) * 0.01
    U = rng.normal(size=f.n_u) * 0.1
    # states at steps 1..Nu by direct simulation
    xs, x = [], x0.copy()
    for k in range(s.nu):
        x = f.A0 @ x + f.B0 @ U[4 * k:4 * k + 4]
        xs.append(x.copy())
    if mode == "force":
        v = np.concatenate([xk[11:15] for xk in xs])
        force = np.concatenate([xk[lag] for xk in xs])
    else:
        v = np.concatenate([xk[11:15] for xk in xs[:-1]])
        force = U[4:]
    np.testing.assert_allclose(f.group_velocity(x0, U), v, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(f.Mfx @ x0 + f.MfU @ U, force, rtol=1e-9, atol=1e-12)
    assert f.n_groups == (4 * s.nu if mode == "force" else 4 * (s.nu - 1))


def test_force_rows_initial_point_is_strictly_feasible():
    f = MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings(passivity_on="force"))
    rng = np.random.default_rng(11)
    for _ in range(40):
        x = rng.normal(size=22) * np.r_[[0.02] * 11, [0.3] * 11]
        z = np.zeros(f.n_internal)
        z[:4] = rng.normal(size=4) * 0.2  # a lagged force already under way
        qp = f.qp(x, rng.normal(size=4) * 0.1, x[11:15], z)
        A, b = qp.all_rows()
        assert np.all(A @ qp.U0 - b > 0)
        assert qp.p.shape == (f.n_groups,)


def test_force_rows_need_the_damper_lag():
    with pytest.raises(ValueError, match="passivity_on"):
        MpcSettings(passivity_on="force", damper_lag=False)
    with pytest.raises(ValueError, match="passivity_on"):
        MpcSettings(passivity_on="velocity")
