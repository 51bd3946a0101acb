"""Baseline controllers: passivity, sign laws, kinematics, LQ stability, closed-loop effect."""

import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.base import SEMI_ACTIVE, Controller
from controller.baselines import BASELINES, actuator, make
from controller.baselines.clipped_lq import ClippedLqController
from controller.baselines.common import CornerKinematics
from controller.baselines.groundhook import GroundhookController
from controller.baselines.hybrid import HybridController
from controller.baselines.sh_add import ShAddController, sh_add_high
from controller.baselines.skyhook import SkyhookController
from controller.design_model import N_DOF, build_design_model
from controller.registry import make_controller
from plant.damper_region import PassivityRegion
from plant.params import load_params
from plant.state import DEFL_RATE, N_STATES, Measurement

PARAMS = load_params()
REGION = PassivityRegion.from_params(PARAMS.dampers)
MODEL = build_design_model(PARAMS)
KIN = CornerKinematics.from_model(MODEL)
CTRLS = {n: make(n, PARAMS) for n in BASELINES}
# active-lq is the active reference (tests/controller/test_active_lq.py): no passivity region
SEMI_ACTIVE_BASELINES = [n for n in BASELINES if actuator(n) == SEMI_ACTIVE]
D_RS = np.array([PARAMS.suspension.rattle_compression_front] * 2
                + [PARAMS.suspension.rattle_compression_rear] * 2)
RNG = np.random.default_rng(7)

_vel = st.one_of(st.floats(-1.5, 1.5), st.floats(-1e-4, 1e-4), st.just(0.0))
_defl = st.one_of(st.floats(-0.12, 0.12), st.sampled_from([-1.0, -0.95, 1.0]))


@st.composite
def states(draw):
    x = np.array(draw(st.lists(st.floats(-1, 1), min_size=22, max_size=22)))
    x[:11] *= 0.02
    x[11:] *= 0.5
    x[:4] = [draw(_defl) for _ in range(4)]
    x[:4] = np.where(np.abs(x[:4]) >= 0.95, x[:4] * D_RS, x[:4])  # at the rattle-space limits
    x[11:15] = [draw(_vel) for _ in range(4)]
    return x


def meas(x):
    return Measurement(t=0.0, x=np.asarray(x, dtype=float), speed=19.4)


@pytest.mark.parametrize("name", SEMI_ACTIVE_BASELINES)
@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=states(), x_prev=states())
def test_every_force_lies_in_the_passivity_region_at_the_measured_velocity(name, x, x_prev):
    c = CTRLS[name]
    c.reset()
    c.command(meas(x_prev))  # leaves an arbitrary u_prev (clipped LQ, SH-ADD use it)
    u = c.command(meas(x))
    assert u.shape == (4,) and np.all(np.isfinite(u))
    assert np.all(REGION.contains(x[DEFL_RATE], u, tol=1e-6)), (u, x[DEFL_RATE])


@pytest.mark.parametrize("name", list(BASELINES))
def test_registry_names_and_non_finite_state(name):
    c = make_controller(name, PARAMS)
    assert isinstance(c, Controller) and c.name == name
    x = np.zeros(N_STATES)
    x[DEFL_RATE] = [0.2, -0.1, np.nan, 0.05]
    u = c.command(meas(x))
    assert np.all(np.isfinite(u))
    v = np.where(np.isfinite(x[DEFL_RATE]), x[DEFL_RATE], 0.0)
    assert np.all(REGION.contains(v, u, tol=1e-6))
    with pytest.raises(ValueError, match="shape"):
        c.command(meas(np.zeros(5)))


def _corner_by_hand(xt_rate):
    """Chassis and axle point velocities at the dampers from the absolute rates (Eq. 2.2 order)."""
    g = MODEL.geometry
    z12, p12, z34, p34, zt, ptf, ptr, tt = xt_rate[:8]
    vs = np.array([zt + g.ws12 * ptf - g.lt1 * tt, zt - g.ws12 * ptf - g.lt1 * tt,
                   zt + g.ws34 * ptr + g.lt2 * tt, zt - g.ws34 * ptr + g.lt2 * tt])
    vu = np.array([z12 + g.ws12 * p12, z12 - g.ws12 * p12, z34 + g.ws34 * p34,
                   z34 - g.ws34 * p34])
    return vs, vu


def test_corner_velocities_match_the_rigid_body_kinematics():
    T = MODEL.transformation()
    for _ in range(20):
        xt = RNG.normal(size=2 * N_DOF)
        x = T @ xt
        vs, vu = KIN.velocities(x)
        vs_ref, vu_ref = _corner_by_hand(xt[N_DOF:])
        np.testing.assert_allclose(vs, vs_ref, atol=1e-10)
        np.testing.assert_allclose(vu, vu_ref, atol=1e-10)
        np.testing.assert_allclose(vs - vu, x[DEFL_RATE], atol=1e-10)


def test_predicted_sprung_acceleration_matches_a_finite_difference_of_the_model():
    sys = MODEL.relative(cb=0.0)
    x = RNG.normal(size=N_STATES) * np.r_[np.full(11, 0.01), np.full(11, 0.1)]
    u = np.array([1500.0, -800.0, 300.0, -2000.0])
    h = 1e-5
    Ad, Bd = sys.discretise(h)
    x_next = Ad @ x + Bd @ u
    fd = (KIN.velocities(x_next)[0] - KIN.velocities(x)[0]) / h
    np.testing.assert_allclose(KIN.sprung_acceleration(x, u), fd, rtol=1e-3, atol=1e-3)


def _state_with(vs, vu):
    """A state whose corner velocities are (vs, vu): solve the 4 corner rows (least norm)."""
    M = np.vstack([KIN.sprung, KIN.unsprung])
    x, *_ = np.linalg.lstsq(M, np.r_[vs, vu], rcond=None)
    return x


def test_skyhook_sign_law():
    c = SkyhookController(PARAMS, c_sky=30e3, c_p=0.0)
    vs = np.array([0.2, -0.2, 0.2, -0.2])
    vu = np.array([0.05, -0.05, 0.5, -0.5])  # v_rel = vs - vu: + - (same sign as vs) ; - +
    x = _state_with(vs, vu)
    v = x[DEFL_RATE]
    np.testing.assert_allclose(v, vs - vu, atol=1e-9)
    u = c.command(meas(x))
    on = vs * v > 0
    np.testing.assert_allclose(u[on], REGION.saturate(v[on], -30e3 * vs[on]))
    lo, _ = REGION.magnitude_bounds(v[~on])
    np.testing.assert_allclose(np.abs(u[~on]), lo)  # minimum damping where skyhook is active
    assert np.all(u * v <= 0)


def test_groundhook_sign_law_and_hybrid_limits():
    vs = np.array([0.05, -0.05, 0.3, -0.3])
    vu = np.array([-0.2, 0.2, 0.2, -0.2])  # v_rel: + -, then + - with v_u v_rel > 0 at 3,4
    x = _state_with(vs, vu)
    v = x[DEFL_RATE]
    g = GroundhookController(PARAMS, c_gnd=20e3, c_p=0.0).command(meas(x))
    on = vu * v < 0
    assert on.tolist() == [True, True, False, False]
    np.testing.assert_allclose(g[on], REGION.saturate(v[on], 20e3 * vu[on]))
    np.testing.assert_allclose(np.abs(g[~on]), REGION.magnitude_bounds(v[~on])[0])
    s = SkyhookController(PARAMS, c_sky=20e3, c_p=0.0).command(meas(x))
    h1 = HybridController(PARAMS, gain=20e3, alpha=1.0, c_p=0.0).command(meas(x))
    h0 = HybridController(PARAMS, gain=20e3, alpha=0.0, c_p=0.0).command(meas(x))
    np.testing.assert_allclose(h1, s)
    np.testing.assert_allclose(h0, g)


def test_parallel_passive_damping_adds_to_the_hook_terms():
    vs = np.array([0.2, -0.2, 0.2, -0.2])
    vu = np.array([0.05, -0.05, 0.5, -0.5])
    x = _state_with(vs, vu)
    v = x[DEFL_RATE]
    on = vs * v > 0
    u = SkyhookController(PARAMS, c_sky=10e3, c_p=6e3).command(meas(x))
    expect = np.where(on, -10e3 * vs, 0.0) - 6e3 * v
    np.testing.assert_allclose(u, REGION.saturate(v, expect))
    h = HybridController(PARAMS, gain=10e3, alpha=1.0, c_p=6e3).command(meas(x))
    np.testing.assert_allclose(h, u)


def test_sh_add_frequency_selector_on_harmonics():
    alpha = 2 * np.pi * 2.0
    t = np.linspace(0, 3, 3001)
    for f_hz, region in ((0.8, "sh"), (6.0, "add")):
        w = 2 * np.pi * f_hz
        v_s, a_s = np.sin(w * t), w * np.cos(w * t)
        v_rel = np.sin(w * t + 0.7)
        high = sh_add_high(v_s, a_s, v_rel, alpha)
        low_freq = a_s**2 <= alpha**2 * v_s**2
        expect = v_s * v_rel > 0 if region == "sh" else a_s * v_rel > 0
        # Away from the zero crossings of v_s the selector stays in one region.
        frac = np.mean(low_freq) if region == "sh" else np.mean(~low_freq)
        assert frac > 0.6
        agree = np.mean(high == expect)
        assert agree > 0.6, (f_hz, agree)


def test_sh_add_two_state_forces():
    c = ShAddController(PARAMS, alpha=2 * np.pi * 2.0)
    x = _state_with(np.array([0.2, -0.2, 0.2, -0.2]), np.array([0.0, 0.0, 0.5, -0.5]))
    u = c.command(meas(x))  # u_prev = 0
    v = x[DEFL_RATE]
    lo, hi = REGION.magnitude_bounds(v)
    assert np.all(np.isclose(np.abs(u), lo) | np.isclose(np.abs(u), hi))
    assert np.all(u * v <= 0)


@pytest.mark.parametrize("lag", [False, True])
def test_clipped_lq_unclipped_gain_stabilises_the_design_model_and_is_optimal(lag):
    from controller.baselines.clipped_lq import design_system

    c = ClippedLqController(PARAMS, damper_lag=lag)
    rho_open = max(abs(np.linalg.eigvals(c.Ad)))
    rho_cl = max(abs(np.linalg.eigvals(c.closed_loop())))
    assert rho_cl < 1.0 and rho_cl <= rho_open + 1e-12
    # Optimality, checked independently of the Riccati solver: the infinite-horizon cost
    # trace(P_K) of the closed loop (discrete Lyapunov equation) grows when K is perturbed.
    _, _, C, D = design_system(MODEL, c.lag_tau)
    W = np.diag(c.weights.outputs() ** 2)
    Q, N = C.T @ W @ C, C.T @ W @ D
    R = D.T @ W @ D + (c.rho * c.weights.u) ** 2 * np.eye(4)

    def cost(K):
        Acl = c.Ad - c.Bd @ K
        if max(abs(np.linalg.eigvals(Acl))) >= 1:
            return np.inf
        Qk = Q - N @ K - K.T @ N.T + K.T @ R @ K
        return np.trace(scipy.linalg.solve_discrete_lyapunov(Acl.T, Qk))

    j0 = cost(c.K)
    for _ in range(5):
        dK = RNG.normal(size=c.K.shape) * 0.02 * np.abs(c.K).max()
        assert cost(c.K + dK) > j0


def test_clipped_lq_rejects_bad_rho():
    with pytest.raises(ValueError, match="rho"):
        ClippedLqController(PARAMS, rho=0.0)


def test_skyhook_reduces_the_sprung_mass_resonance_vs_passive():
    from hil.metrics import psd, sample_rate
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.scenarios import build_scenario

    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=3, duration=8.0, t_start=2.0)
    passive = run_closed_loop(PARAMS, exc, None, dampers="passive")
    sky = run_closed_loop(PARAMS, exc, SkyhookController(PARAMS))

    def band(tr):
        w = tr.window()
        f, p = psd(tr.cab_acc[w, 2], sample_rate(tr), resolution=0.25)
        sel = (f >= 0.8) & (f <= 2.5)  # body (chassis heave/pitch) resonance band
        return np.trapezoid(p[sel], f[sel])

    assert band(sky) < 0.8 * band(passive)


def test_design_params_and_option_dicts_reach_the_controllers():
    from plant.params import UNLOADED_PARAMS

    unloaded = load_params(UNLOADED_PARAMS)
    lq = make("clipped-lq", PARAMS, unloaded)
    assert lq.design_params is unloaded
    assert not np.allclose(lq.K, CTRLS["clipped-lq"].K)  # designed on another truck
    assert make("skyhook", PARAMS, {"c_sky": 1e4}).c_sky.tolist() == [1e4] * 4
    assert make("hybrid", PARAMS, {"alpha": 0.2}).alpha == 0.2
    assert make("sh-add", PARAMS, {"alpha": 3.0}).alpha == 3.0
    with pytest.raises(ValueError, match="alpha"):
        make("hybrid", PARAMS, {"alpha": 1.5})
    with pytest.raises(ValueError, match="c_sky"):
        make("skyhook", PARAMS, {"c_sky": -1.0})
    with pytest.raises(ValueError, match="unknown baseline"):
        make("nope", PARAMS)


def test_sh_add_difference_acceleration_is_a_backward_difference():
    c = ShAddController(PARAMS, acc_source="difference", dt_ctrl=0.005)
    x1 = _state_with(np.array([0.1, 0.1, 0.1, 0.1]), np.zeros(4))
    x2 = _state_with(np.array([0.2, 0.0, 0.1, -0.1]), np.zeros(4))
    v1, _ = KIN.velocities(x1)
    v2, _ = KIN.velocities(x2)
    np.testing.assert_allclose(c.sprung_acceleration(x1, v1), 0.0)  # no history yet
    np.testing.assert_allclose(c.sprung_acceleration(x2, v2), (v2 - v1) / 0.005)
    c.reset()
    u = c.command(meas(x2))
    assert np.all(REGION.contains(x2[DEFL_RATE], u, tol=1e-6))
    with pytest.raises(ValueError, match="acc_source"):
        ShAddController(PARAMS, acc_source="imu")


@pytest.mark.parametrize("tau_c", [0.0025, 0.005])
def test_clipped_lq_with_damper_lag_tracks_the_lagged_demand(tau_c):
    c = ClippedLqController(PARAMS, damper_lag=True, tau_c=tau_c)
    assert c.K.shape == (4, N_STATES + 4)
    assert max(abs(np.linalg.eigvals(c.closed_loop()))) < 1.0
    tau = PARAMS.dampers.time_constant
    a = np.exp(-c.ts / tau)  # each demand acts for one period
    c.reset()
    w_ref = np.zeros(4)
    u_prev = np.zeros(4)
    for _ in range(6):  # states with motion, so the commands vary
        x = RNG.normal(size=N_STATES) * np.r_[np.full(11, 0.005), np.full(11, 0.2)]
        u = c.command(meas(x))
        # the demand u_prev acts from the previous t + tau_c to t + tau_c: w where u starts
        w_ref = a * w_ref + (1 - a) * u_prev / c.u_max
        np.testing.assert_allclose(c._w_act, w_ref, atol=1e-12)
        u_prev = u
    with pytest.raises(ValueError, match="tau_c"):
        ClippedLqController(PARAMS, damper_lag=True, tau_c=0.01, ts=0.005)


@pytest.mark.parametrize("name", ["skyhook", "clipped-lq", "sh-add"])
def test_comfort_baselines_lower_the_weighted_vertical_cab_acceleration(name):
    """The tuned comfort laws beat the passive truck on az_w on a road the tuning never saw."""
    from hil.metrics import compute_metrics
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.scenarios import build_scenario

    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=5, duration=8.0, t_start=2.0)
    passive = compute_metrics(run_closed_loop(PARAMS, exc, None, dampers="passive"))
    ctrl = compute_metrics(run_closed_loop(PARAMS, exc, make(name, PARAMS)))
    assert ctrl["az_w_rms"] < 0.97 * passive["az_w_rms"]
    assert ctrl["bumpstop_contacts"] == 0


@pytest.mark.parametrize("tau_c", [0.0025, 0.005])
def test_sh_add_lag_estimate_of_the_applied_force_follows_the_commands(tau_c):
    c = ShAddController(PARAMS, acc_source="model-lag", tau_c=tau_c)
    tau = PARAMS.dampers.time_constant
    b = np.exp(-c.dt_ctrl / tau)  # each command acts for one period
    c.reset()
    w_ref, u_prev = np.zeros(4), np.zeros(4)
    for _ in range(5):
        x = RNG.normal(size=N_STATES) * np.r_[np.full(11, 0.005), np.full(11, 0.3)]
        u = c.command(meas(x))
        w_ref = b * w_ref + (1 - b) * u_prev  # w where u_prev starts acting: one lag step
        np.testing.assert_allclose(c._w_act, w_ref, atol=1e-9)
        assert np.all(REGION.contains(x[DEFL_RATE], u, tol=1e-6))
        u_prev = u


@pytest.mark.parametrize("name", ["sh-add", "clipped-lq", "active-lq"])
def test_the_loop_s_actuation_delay_reaches_the_delay_models(name):
    """make_controller(tau_c=...) designs sh-add's lag estimate and the LQs' prediction for the
    loop's delay (the daemon passes timing.actuation_delay), also with a TruckParams design
    (wrapped by the registry as {'design_params': ..., 'tau_c': ...})."""
    from controller.baselines.clipped_lq import design_system, zoh
    from plant.params import UNLOADED_PARAMS

    unloaded = load_params(UNLOADED_PARAMS)
    for design in (None, unloaded):
        c = make_controller(name, PARAMS, design, tau_c=0.00375)
        assert c.tau_c == 0.00375 and c.ts == 0.005
        if design is not None:
            assert c.design_params is unloaded
        if name != "sh-add":  # x0 = A^(tau_c) x + B^(tau_c) u_prev (Eq. 3.1)
            A, B, _, _ = design_system(c.model, c.lag_tau)
            A_tau, B_tau = zoh(A, B, 0.00375)
            np.testing.assert_allclose(c.A_tau, A_tau, rtol=1e-12, atol=1e-15)
            assert not np.allclose(c.A_tau, zoh(A, B, 0.005)[0])
    # sh-add's lag estimate: one period after a command u began, the applied force is the lag's
    # (1 - a) u, a = exp(-(Ts - tau_c) / tau), saturated at the velocity: it depends on tau_c
    x = np.r_[np.full(11, 0.002), np.full(11, 0.2)]
    f = {}
    for tau_c in (0.0025, 0.005):
        c = make_controller("sh-add", PARAMS, {"acc_source": "model-lag"}, tau_c=tau_c)
        u = c.command(meas(x))
        f[tau_c] = c.applied_force(x[DEFL_RATE])
        a = np.exp(-(0.005 - tau_c) / PARAMS.dampers.time_constant)
        np.testing.assert_allclose(f[tau_c], REGION.saturate(x[DEFL_RATE], (1 - a) * u),
                                   rtol=1e-12)
    assert np.all(np.abs(f[0.0025] - f[0.005]) > 100.0)  # N
