"""The condensed MPC problem (thesis Section 3.1) against step-by-step simulation."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.design_model import build_design_model
from controller.mpc.formulation import InnerRegion, MpcFormulation
from controller.mpc.settings import MpcSettings
from plant.damper_region import PassivityRegion
from plant.params import load_params

PARAMS = load_params()
REGION = PassivityRegion.from_params(PARAMS.dampers)


@pytest.fixture(scope="module")
def small():
    s = MpcSettings(nu=3, ny=60)
    return MpcFormulation(build_design_model(PARAMS), REGION, s)


def _simulate(f: MpcFormulation, x0: np.ndarray, U: np.ndarray):
    """Direct Eq. 3.2 simulation: cost, velocities (input horizon) and deflections."""
    st = f.settings
    w2 = np.concatenate([st.weights.outputs(), st.weights.iso_outputs()]) ** 2
    x = x0.copy()
    J, vel, defl = 0.0, [], []
    for k in range(st.ny):
        if k < st.nu:
            u = U[4 * k:4 * k + 4]
            y = f.C0 @ x + f.D0 @ u
            J += float(y @ (w2 * y) + st.weights.u**2 * u @ u)
            vel.append(x[11:15].copy())
            defl.append(x[:4].copy())
            x = f.A0 @ x + f.B0 @ u
        else:
            y = f.Cp @ x
            J += float(y @ (w2 * y))
            defl.append(x[:4].copy())
            x = f.Ap @ x
    return J, np.concatenate(vel), np.concatenate(defl)


def test_condensed_cost_and_predictions_match_simulation(small):
    rng = np.random.default_rng(3)
    for _ in range(3):
        x0 = rng.normal(size=small.nx) * np.r_[[0.02] * 11, [0.2] * 11, [0.5] * 4][:small.nx]
        U = rng.normal(size=small.n_u)
        J, vel, defl = _simulate(small, x0, U)
        J0, _, _ = _simulate(small, x0, np.zeros(small.n_u))
        qp_like = U @ small.H @ U + 2 * (small.F.T @ x0) @ U
        assert J - J0 == pytest.approx(qp_like, rel=1e-9, abs=1e-9)
        np.testing.assert_allclose(small.predicted_velocity(x0, U), vel, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(small.Mdx @ x0 + small.MdU @ U, defl, rtol=1e-9,
                                   atol=1e-12)
    assert np.all(np.linalg.eigvalsh(small.H) > 0)


@pytest.mark.parametrize("tau_c", [0.0025, 0.005])
@pytest.mark.parametrize("lag", [False, True])
def test_eq_3_1_and_3_2_discretisation_match_the_continuous_model(lag, tau_c):
    """x^0 = A(tau_c) x + B(tau_c) u_prev and the Ts steps equal a fine integration of the
    c_b = 0 / c_b = 1 design model, with the damper lag w' = (u - w)/tau when modelled."""
    f = MpcFormulation(build_design_model(PARAMS), REGION,
                       MpcSettings(nu=2, ny=10, damper_lag=lag, tau_c=tau_c))
    tau = PARAMS.dampers.time_constant
    x = np.zeros(22)
    x[11] = 0.3
    x[4] = 0.01
    w0 = np.array([0.2, -0.1, 0.0, 0.3])
    u = np.array([0.5, 0.0, -0.2, 0.0])

    def integrate(cb, T, u_in):
        sys = f.model.normalised(cb)
        n = 4000
        dt = T / n
        xs, ws = x.copy(), w0.copy() if lag else None

        def deriv(xv, wv):
            force = wv if lag else u_in
            dx = sys.A @ xv + sys.B @ force
            return dx, ((u_in - wv) / tau if lag else None)

        for _ in range(n):  # Heun
            k1x, k1w = deriv(xs, ws)
            xp, wp = xs + dt * k1x, (ws + dt * k1w if lag else None)
            k2x, k2w = deriv(xp, wp)
            xs = xs + dt / 2 * (k1x + k2x)
            if lag:
                ws = ws + dt / 2 * (k1w + k2w)
        return np.concatenate([xs, ws]) if lag else xs

    xa = np.concatenate([x, w0]) if lag else x
    ref = integrate(0.0, f.settings.tau_c, u)
    np.testing.assert_allclose(f.predict_x0(x, u, w0 if lag else None), ref, rtol=1e-5,
                               atol=1e-7)
    np.testing.assert_allclose(f.A0 @ xa + f.B0 @ u, integrate(0.0, f.settings.ts, u),
                               rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(f.Ap @ xa, integrate(1.0, f.settings.ts, np.zeros(4)),
                               rtol=1e-5, atol=1e-7)
    if lag:  # the controller's lag-state bookkeeping: w at t_{i+1} = w(t_i + tau_c) lagged
        # towards the command sent now over the rest of the period (exact first-order lag)
        u_sent = np.array([0.1, 0.2, -0.3, 0.0])
        e = np.exp(-(f.settings.ts - tau_c) / tau)
        np.testing.assert_allclose(f.next_internal(f.predict_x0(x, u, w0), u_sent),
                                   e * ref[22:] + (1 - e) * u_sent, rtol=1e-6, atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.0, 3.0))
def test_inner_region_lies_inside_the_damper_region(v):
    inner = InnerRegion.from_region(REGION, MpcSettings().chord_fractions)
    lo, hi = inner.box(v)
    if lo <= hi:
        for u in np.linspace(lo, hi, 7):
            assert REGION.contains(v, u, tol=1e-6)


def test_feasible_points_of_the_passivity_rows_are_realisable():
    """With no overlap, any U satisfying the switched rows of side p gives (v_k, u_k) inside
    the damper's region at the predicted velocity (inner approximation, Eq. 3.6)."""
    f = MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings(nu=3, ny=40,
                                                                         overlap=0.0))
    rng = np.random.default_rng(5)
    hits = 0
    for _ in range(1500):
        x = rng.normal(size=22) * np.r_[[0.01] * 11, [0.2] * 11]
        qp = f.qp(x, np.zeros(4))
        U = qp.U0 + rng.normal(size=f.n_u) * 0.3
        A, b = qp.passivity_rows()
        if np.all(A @ U - b >= 0):
            hits += 1
            v = f.predicted_velocity(qp.x0, U)[4:]
            assert np.all(REGION.contains(v, U[4:] * f.u_max, tol=1e-6))
    assert hits > 10


def test_initial_point_is_strictly_feasible_and_loosened_rattle_rows():
    f = MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings())
    rng = np.random.default_rng(11)
    seen_rs = 0
    for i in range(60):
        x = rng.normal(size=22) * np.r_[[0.02] * 11, [0.3] * 11]
        if i == 0:
            x[:] = 0.0  # at rest: all velocities zero
        if i % 3 == 1:
            x[:4] = -0.085  # near the bump stop, compressing
            x[11:15] = -0.4
        qp = f.qp(x, np.zeros(4), x[11:15])
        A, b = qp.all_rows()
        assert np.all(A @ qp.U0 - b > 0)
        seen_rs += qp.A_rs.shape[0] > 0
        assert qp.A_rs.shape[0] <= f.settings.rs_rows_max
    assert seen_rs >= 10


def test_settings_validation():
    with pytest.raises(ValueError, match="chord_fractions"):
        MpcSettings(chord_fractions=(0.9, 0.5))
    with pytest.raises(ValueError):
        MpcSettings(nu=10, ny=5)


def test_u0_region_validation():
    with pytest.raises(ValueError, match="u0_region must be one of inner, exact.*'outer'"):
        MpcSettings(u0_region="outer")
    with pytest.raises(ValueError, match="u0_margin"):
        MpcSettings(u0_region="exact", u0_margin=float("nan"))
    with pytest.raises(ValueError, match="u0_margin"):
        MpcSettings(u0_margin=-1.0)


def test_exact_u0_box_is_the_region_less_the_margin_and_contains_the_inner_one():
    """u0_region='exact': |u_0| up to f_max tanh(c_max |v| / f_max) - margin (N, computed here
    from the region's parameters), from c_min |v|, on the passive side; it contains the inner
    box (chords and cap) and lies inside the damper's region at the same velocity."""
    inner = MpcFormulation(build_design_model(PARAMS), REGION, MpcSettings(nu=3, ny=60))
    exact = MpcFormulation(build_design_model(PARAMS), REGION,
                           MpcSettings(nu=3, ny=60, u0_region="exact", u0_margin=20.0))
    v = np.array([0.03, -0.1, 0.35, -1.2])  # m/s
    lo, hi = (b * exact.u_max for b in exact.u0_box(v, None))
    mag_hi = 15500.0 * np.tanh(50000.0 * np.abs(v) / 15500.0) - 20.0  # plant/params: f_max, c_max
    assert (REGION.f_max, REGION.c_max) == (15500.0, 50000.0)
    np.testing.assert_allclose(np.where(v > 0, -lo, hi), mag_hi, rtol=1e-12)
    np.testing.assert_allclose(np.where(v > 0, -hi, lo), REGION.c_min * np.abs(v), rtol=1e-12)
    ilo, ihi = (b * inner.u_max for b in inner.u0_box(v, None))
    assert np.all(lo <= ilo + 1e-9) and np.all(hi >= ihi - 1e-9)
    assert np.all(np.where(v > 0, -lo, hi) > np.where(v > 0, -ilo, ihi) + 20.0)  # strictly more
    far = np.where(v > 0, lo, hi)  # the edge of largest |u|: 20 N inside the region
    np.testing.assert_allclose(REGION.margin(v, far), 20.0, atol=1e-6)
    assert np.all(REGION.margin(v, np.where(v > 0, hi, lo)) >= -1e-6)
    # measured and predicted velocity of opposite sign: the measured one's box alone, as inner
    lo_m, hi_m = exact.u0_box(v, -v)
    lo_alone, hi_alone = exact.u0_box(-v, None)
    np.testing.assert_array_equal(lo_m, lo_alone)
    np.testing.assert_array_equal(hi_m, hi_alone)


def test_iso_filter_outputs_are_the_weighted_bpillar_accelerations():
    """With iso_filters the two appended outputs are W_k(s) and W_d(s) times the b-pillar z''
    and x'' outputs (checked at a few frequencies against the fits' polynomials), and the
    weighting peaks where ISO 2631 Wk does (4-8 Hz, ~1) and is ~0.5 at 1 Hz."""
    from controller.design_model import StateSpace
    from controller.mpc.augment import WD_FIT, WK_FIT

    f = MpcFormulation(build_design_model(PARAMS), REGION,
                       MpcSettings(nu=2, ny=10, damper_lag=False, iso_filters=True))
    # rebuild the continuous augmented system from the discrete one's source
    from controller.mpc.augment import with_iso_filters

    sys0 = f.model.normalised(0.0)
    aug = with_iso_filters(StateSpace(sys0.A, sys0.B, sys0.C, sys0.D, sys0.state_names,
                                       sys0.input_names, sys0.output_names))
    freqs = np.array([1.0, 4.0, 8.0])
    H = aug.frequency_response(freqs)
    for i, fr in enumerate(freqs):
        s = 2j * np.pi * fr
        wk = np.polyval(WK_FIT[0], s) / np.polyval(WK_FIT[1], s)
        wd = np.polyval(WD_FIT[0], s) / np.polyval(WD_FIT[1], s)
        np.testing.assert_allclose(H[i, -2], wk * H[i, 19], rtol=1e-8, atol=1e-12)
        np.testing.assert_allclose(H[i, -1], wd * H[i, 20], rtol=1e-8, atol=1e-12)
    wk1 = abs(np.polyval(WK_FIT[0], 2j * np.pi) / np.polyval(WK_FIT[1], 2j * np.pi))
    wk6 = abs(np.polyval(WK_FIT[0], 12j * np.pi) / np.polyval(WK_FIT[1], 12j * np.pi))
    assert wk1 == pytest.approx(0.48, abs=0.03) and wk6 == pytest.approx(1.0, abs=0.08)
    assert f.nx == 22 + 9 and f.n_internal == 9
