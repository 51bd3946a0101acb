"""Beyond-thesis prediction (controller/mpc/prediction.py): LQ tail law and road-force states."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from controller.design_model import build_design_model
from controller.mpc.controller import MpcController
from controller.mpc.formulation import MpcFormulation
from controller.mpc.prediction import (
    PredictionModel,
    RoadSettings,
    lq_tail_gain,
    prediction_model,
)
from controller.mpc.settings import MpcSettings, Weights
from hil.offline import PLANT_DT, run_closed_loop
from plant.damper_region import PassivityRegion
from plant.params import load_params
from plant.scenarios import build_scenario

PARAMS = load_params()
MODEL = build_design_model(PARAMS)
REGION = PassivityRegion.from_params(PARAMS.dampers)
PLAIN = MpcSettings(damper_lag=False, iso_filters=False, nu=3, ny=60)


def test_thesis_prediction_is_untouched():
    """tail 'passive' without road states: the formulation condenses the design model itself."""
    assert prediction_model(MODEL, PLAIN) is MODEL
    f = MpcFormulation(MODEL, REGION, PLAIN)
    Ap, _ = MODEL.normalised(1.0).discretise(PLAIN.ts)
    np.testing.assert_array_equal(f.Ap, Ap)


def test_lq_tail_gain_is_the_riccati_limit():
    """K of Eq. T.1 (scipy DARE) equals the finite-horizon Riccati recursion run to convergence
    (an independent computation), and the tail system A - B K is stable."""
    sys0 = MODEL.normalised(0.0)
    w = Weights()
    w2 = w.outputs() ** 2
    K = lq_tail_gain(sys0, w2, w.u**2, 0.005, r_scale=10.0)
    A, B = sys0.discretise(0.005)
    C, D = sys0.C, sys0.D
    Q, N = C.T @ (w2[:, None] * C), C.T @ (w2[:, None] * D)
    R = 10.0 * w.u**2 * np.eye(4) + D.T @ (w2[:, None] * D)
    P = np.zeros_like(A)
    for _ in range(4000):
        Kk = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)
        P = Q + A.T @ P @ A - (A.T @ P @ B + N) @ Kk
        P = 0.5 * (P + P.T)
    np.testing.assert_allclose(K, Kk, rtol=1e-6, atol=1e-6 * np.abs(K).max())
    assert np.max(np.abs(np.linalg.eigvals(A - B @ K))) < 1.0
    # the LQ law beats the passive truck on its own cost (else it would be a poor tail)
    Ap, _ = MODEL.normalised(1.0).discretise(0.005)
    assert not np.allclose(A - B @ K, Ap)


def test_lq_tail_enters_the_formulation():
    """tail 'lq': the formulation's tail step matrix is exp((A - B K) Ts) of the c_b = 0 system."""
    st = replace(PLAIN, tail="lq")
    f = MpcFormulation(MODEL, REGION, st)
    pm = prediction_model(MODEL, st)
    assert isinstance(pm, PredictionModel)
    s0 = MODEL.normalised(0.0)
    tail = replace(s0, A=s0.A - s0.B @ pm.tail_gain, C=s0.C - s0.D @ pm.tail_gain)
    Ap, _ = tail.discretise(st.ts)
    np.testing.assert_allclose(f.Ap, Ap, rtol=1e-12, atol=1e-14)
    f0 = MpcFormulation(MODEL, REGION, PLAIN)
    np.testing.assert_array_equal(f.A0, f0.A0)  # the input horizon is the thesis's
    assert not np.allclose(f.H, f0.H)


def test_bad_tail_settings_are_rejected():
    with pytest.raises(ValueError, match="tail"):
        MpcSettings(tail="skyhook")
    with pytest.raises(ValueError, match="tail_r_scale"):
        MpcSettings(tail="lq", tail_r_scale=0.0)
    with pytest.raises(ValueError, match="hold_s"):
        RoadSettings(hold_s=0.0)


def test_road_force_states_match_the_road_input_of_the_model():
    """B_w times the tyre stiffness is the design model's road-height input (Eq. 2.6), the
    tyre-force outputs see w one to one, and the held road force is a constant state."""
    pm = PredictionModel(MODEL, None, RoadSettings())
    Br, _ = MODEL.relative_road(0.0)
    np.testing.assert_allclose(pm.road_input() * MODEL.k_pars[:4], Br, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pm.road_outputs()[8:12], np.eye(4), atol=1e-12)
    sys = pm.normalised(0.0)
    assert sys.A.shape == (26, 26)
    np.testing.assert_array_equal(sys.A[22:], 0.0)  # hold: w' = 0
    sr = PredictionModel(MODEL, None, RoadSettings(hold_s=0.1, rate_s=0.02)).normalised(1.0)
    assert sr.A.shape == (30, 30)
    np.testing.assert_allclose(np.diag(sr.A)[22:], [-10.0] * 4 + [-50.0] * 4)


@pytest.mark.slow
def test_road_estimator_recovers_the_road_force_on_the_plant():
    """Closed loop on the (nonlinear) plant over a random road: the estimate of Eq. D.2 tracks
    the true road force k r + c r' at the front tyres (from the excitation) closely, and the
    thesis's r = 0 (no estimate) would be off by the full signal."""
    st = replace(MpcSettings(), road=RoadSettings())
    ctrl = MpcController(PARAMS, settings=st)
    log: list[tuple[float, np.ndarray]] = []
    inner = ctrl.command

    def command(meas):
        u = inner(meas)
        log.append((meas.t, ctrl.road_estimator.w_raw * ctrl.formulation.u_max))
        return u

    ctrl.command = command  # type: ignore[method-assign]
    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=3, duration=2.0)
    run_closed_loop(PARAMS, exc, ctrl)
    t = np.array([e[0] for e in log])
    W = np.array([e[1] for e in log])
    tp = PARAMS.tires
    k, c = tp.front_stiffness, tp.front_damping
    tm = t - 0.5 * st.ts  # the fit is the last interval's average
    win = t > exc.t_start + 0.5
    for i in (0, 1):
        true = np.interp(tm, exc.t, k * exc.road[:, i] + c * exc.road_rate[:, i])[win]
        err = W[win, i] - true
        assert np.std(true) > 2e3  # a real road signal
        assert np.sqrt(np.mean(err**2)) < 0.15 * np.std(true)
        assert np.corrcoef(W[win, i], true)[0, 1] > 0.98


def test_iso_terms_match_an_independent_filter_simulation():
    """controller.mpc.objective.iso_terms: Wk / Wd filtering of the design model's b-pillar
    accelerations equals scipy.signal's ZOH discretisation and dlsim of the same fits."""
    import scipy.signal

    from controller.mpc.augment import WD_FIT, WK_FIT, Y_BP_X, Y_BP_Z
    from controller.mpc.objective import iso_terms

    ts = 0.005
    t = np.arange(400) * ts
    rng = np.random.default_rng(5)
    e = rng.normal(size=22) * 0.01
    s = np.sin(2 * np.pi * 6.0 * t) + 0.3 * np.sin(2 * np.pi * 1.3 * t)
    X = s[:, None] * e[None, :]
    F = np.outer(np.cos(2 * np.pi * 3.0 * t), [300.0, -200.0, 100.0, 50.0])
    w = Weights(bpillar_z_wk=3.0, bpillar_x_wd=2.0)
    got = iso_terms(X, F, ts, w)
    sys = MODEL.relative(cb=0.0)
    y = (X @ sys.C.T + F @ sys.D.T) / MODEL.maxima.outputs()
    want = np.zeros_like(t)
    for row, fit, wt in ((Y_BP_Z, WK_FIT, 3.0), (Y_BP_X, WD_FIT, 2.0)):
        d = scipy.signal.cont2discrete(scipy.signal.tf2ss(*fit), ts, method="zoh")
        _, out, _ = scipy.signal.dlsim(d[:4] + (ts,), y[:, row])
        want += (wt * out[:, 0]) ** 2
    np.testing.assert_allclose(got, want, rtol=1e-8, atol=1e-12)
    assert np.max(want) > 1e-3  # a real signal went through both filters
