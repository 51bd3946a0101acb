"""The estimator (controller/estimation): model, observability, steady-state Kalman gain and
its error statistics, each against an independent computation."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from controller.design_model import Y_DEFL, build_design_model
from controller.estimation.kalman import SteadyStateKalman, design_kalman
from controller.estimation.model import (
    AUG_STATE_NAMES,
    I_R,
    I_W,
    I_X,
    EstimatorSettings,
    augmented_model,
    discretise,
    road_intensity,
    sensor_rows,
    typical_scales,
)
from controller.estimation.observability import observability
from plant.params import load_params
from plant.road import road_class_gd
from plant.sensors.model import (
    AXLE_ACC,
    CAB_X,
    CAB_Y,
    CAB_Z,
    CHASSIS_ACC,
    HEIGHT,
    SPEED,
    SensorModel,
)
from plant.sensors.params import load_sensors

P = load_params()
DM = build_design_model(P)
SM = SensorModel.from_params(load_sensors())
KD = design_kalman(DM, SM)


def test_sensor_rows_read_the_design_model():
    rows = sensor_rows(DM)
    C, D, off = rows.C, rows.D, rows.offset
    assert np.allclose(C[HEIGHT], np.eye(22)[0:4]) and not D[HEIGHT].any()  # y_1..4
    assert np.allclose(off[[*range(4, 12), CAB_Z]], P.gravity)
    assert not off[[0, CAB_X, CAB_Y, SPEED]].any()
    rel = DM.relative(cb=0.0)
    # cab z: the design model's own b-pillar output y20 (Eq. 2.9 extension)
    assert np.allclose(C[CAB_Z], rel.C[19]) and np.allclose(D[CAB_Z], rel.D[19])
    # only the axle channels see the road directly: tyre stiffness and damping over the axle
    # mass (front left: heave and roll rows of Eq. 2.6 G_r)
    assert not rows.Cr[CHASSIS_ACC].any() and not rows.Crd[CAB_X:].any()
    fa, g = P.front_axle, DM.geometry
    k_t = P.tires.front_stiffness
    expect = k_t / fa.mass + g.ws12 * k_t * g.w12 / fa.roll_inertia
    assert rows.Cr[AXLE_ACC.start, 0] == pytest.approx(expect, rel=1e-12)
    # a static tilt of the whole truck (road ramp, no deflection): accelerometers see gravity
    T = DM.transformation()
    theta = 0.01
    g = DM.geometry
    xa = np.zeros(22)
    xa[[0, 2]] = -g.lt1 * theta, g.lt2 * theta  # axles on the ramp
    xa[[7, 10]] = theta  # chassis and cab pitch with it
    xa[8] = -g.lc * theta  # the cab CoG, ahead of the chassis reference point, goes down
    x = T @ xa
    assert np.allclose(x[Y_DEFL], 0, atol=1e-12)
    assert C[CAB_X] @ x == pytest.approx(-P.gravity * theta, rel=1e-9)  # x axis nose down


def test_road_intensity_is_iso_8608():
    # white road rate: one-sided PSD (2 pi f)^2 G_d(n0) (n/n0)^-2 / v, n = f / v, at any f
    v, f = 19.4, 3.0
    n = f / v
    one_sided = (2 * math.pi * f) ** 2 * road_class_gd("B") * (n / 0.1) ** -2 / v
    assert 2 * road_intensity("B", v) == pytest.approx(one_sided, rel=1e-12)


def test_observability_names_the_common_heave_of_a_random_walk_road():
    am = augmented_model(DM, SM, EstimatorSettings(n_low=None))
    xs, ys = typical_scales(am)
    rep = observability(am.A, am.C, AUG_STATE_NAMES, xs, ys)
    assert len(rep.unobservable) == 1 and rep.rank == rep.n - 1
    mode = rep.unobservable[0]
    assert abs(mode.eigenvalue) < 1e-9
    assert set(mode.states) == {"road_fl", "road_fr", "road_rl", "road_rr", "front_axle_z",
                                "rear_axle_z"}
    # the null vector is that motion: all roads and both axles up by the same amount
    v = np.zeros(am.A.shape[0])
    v[I_R] = 1.0
    v[[AUG_STATE_NAMES.index("front_axle_z"), AUG_STATE_NAMES.index("rear_axle_z")]] = 1.0
    assert np.allclose(am.A @ v, 0, atol=1e-9) and np.allclose(am.C @ v, 0, atol=1e-9)
    # with the road's low-frequency corner (default) every mode is observable
    am2 = augmented_model(DM, SM)
    assert not observability(am2.A, am2.C, AUG_STATE_NAMES, *typical_scales(am2)).unobservable


def test_van_loan_noise_equals_the_integral():
    am = augmented_model(DM, SM)
    dt = 0.005
    _, _, Qd = discretise(am, dt)
    W = am.G @ am.Qc @ am.G.T
    s = np.linspace(0, dt, 201)
    vals = np.array([scipy.linalg.expm(am.A * si) @ W @ scipy.linalg.expm(am.A.T * si)
                     for si in s])
    Qi = scipy.integrate.simpson(vals, x=s, axis=0)
    assert np.max(np.abs(Qd - Qi)) < 1e-6 * np.max(np.abs(Qd))


def test_steady_state_gain_equals_the_iterated_riccati_recursion():
    Ad, C, Q, R = KD.Ad, KD.C, KD.Qd, KD.R
    Pk = Q.copy()
    for _ in range(20000):
        S = C @ Pk @ C.T + R
        Pn = Ad @ (Pk - Pk @ C.T @ np.linalg.solve(S, C @ Pk)) @ Ad.T + Q
        if np.max(np.abs(Pn - Pk)) < 1e-14 * np.max(np.abs(Pn)):
            break
        Pk = 0.5 * (Pn + Pn.T)
    K_it = Pk @ C.T @ np.linalg.inv(C @ Pk @ C.T + R)
    assert np.max(np.abs(K_it - KD.K)) < 1e-6 * np.max(np.abs(KD.K))
    assert KD.spectral_radius < 1.0


def test_one_cycle_is_predict_then_correct():
    kf = SteadyStateKalman(KD)
    rng = np.random.default_rng(2)
    z = rng.standard_normal(KD.Ad.shape[0]) * 1e-3
    kf.reset(z)
    y, u = rng.standard_normal(len(KD.offset)) + KD.offset, rng.standard_normal(4) * 1e3
    prior = KD.Ad @ z + KD.Bd @ u
    post = prior + KD.K @ (y - KD.offset - KD.C @ prior)
    assert np.allclose(kf.update(y, u), post, rtol=1e-10, atol=1e-12)


def test_estimation_error_is_within_the_predicted_covariance():
    """Seeded run of the filter's own model: the error covariance is P+ (NEES ~ n)."""
    rng = np.random.default_rng(11)
    n, p = KD.Ad.shape[0], len(KD.offset)

    def root(Q):
        w, V = np.linalg.eigh(Q)
        return V * np.sqrt(np.clip(w, 0, None))

    Lq, Lr = root(KD.Qd), root(KD.R)
    kf = SteadyStateKalman(KD)
    z = np.zeros(n)
    N, skip = 6000, 1000
    err = np.empty((N, n))
    for k in range(N):
        u = rng.standard_normal(4) * 1e3
        z = KD.Ad @ z + KD.Bd @ u + Lq @ rng.standard_normal(n)
        y = KD.C @ z + KD.offset + Lr @ rng.standard_normal(p)
        err[k] = kf.update(y, u) - z
    e = err[skip:, I_X]
    Pi = np.linalg.inv(KD.P_post[I_X, I_X])
    nees = np.einsum("ij,jk,ik->i", e, Pi, e)
    # errors are correlated over a few hundred cycles (slowest error mode ~0.74 s): a wide
    # but still sharp band around n = 22
    assert 0.85 * 22 < nees.mean() < 1.15 * 22
    ratio = e.var(axis=0) / np.diag(KD.P_post)[I_X]
    assert np.all((ratio > 0.6) & (ratio < 1.6)), np.round(ratio, 2)
    # the lag states are known exactly (no noise on them)
    assert np.max(np.abs(err[skip:, I_W])) < 1e-6


def test_the_filter_input_is_the_time_weighted_mean_of_the_commands_acting_in_the_cycle():
    """EstimatedStateSource: with the actuation instant inside the period (tau_c = Ts / 2) the
    force over [t_k0, t_k0 + Ts) is half the command acting before t_k0 + tau_c and half the
    one from there; before any command, and for a fail-safe answer (None), the fail-safe law
    -c_fs v at the estimated velocity stands in."""
    from collections import deque

    from controller.estimation.source import EstimatedStateSource
    from plant.state import DEFL_RATE

    src = EstimatedStateSource(P, seed=0)
    src.n_ctrl, src._delay, src._acting, src._u = 4, 2, deque(), None
    src.estimator.x[DEFL_RATE] = [0.1, -0.2, 0.3, 0.0]
    law = -P.dampers.failsafe_coefficient * src.estimator.x[DEFL_RATE]
    a, b = np.array([100.0, 200.0, -300.0, 0.0]), np.array([-50.0, 0.0, 50.0, 400.0])
    src.commanded(0, a)  # acts from sample 2
    src.commanded(4, b)  # from 6
    src.commanded(8, None)  # fail-safe from 10
    np.testing.assert_allclose(src._acting_over(0), 0.5 * law + 0.5 * a)
    np.testing.assert_allclose(src._acting_over(4), 0.5 * a + 0.5 * b)
    np.testing.assert_allclose(src._acting_over(8), 0.5 * b + 0.5 * law)
    np.testing.assert_allclose(src._acting_over(12), law)
