"""The MAP road estimate of the preview (controller/mpc/road_estimate.py, Eq. R.1-R.4)."""

import math

import numpy as np
import pytest
from scipy.integrate import quad

from controller.mpc.controller import MpcController, attach_preview, make_mpc
from controller.mpc.road_estimate import (
    SmoothedPreview,
    SmootherSettings,
    intensity_of,
    random_walk_intensity,
    smooth_heights,
    squared_differences,
)
from controller.mpc.road_map import LookAheadPreview
from controller.mpc.settings import PREVIEW_SENSOR_SETTINGS
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.preview import ORACLE_PREVIEW, PreviewSensor, RoadPreview, load_preview
from plant.road import N0, iso8608_psd, iso8608_road, road_class_gd
from plant.scenarios import build_scenario
from plant.state import Measurement

PARAMS = load_params()


@pytest.mark.parametrize("lag", [0.25, 1.0, 3.0])
def test_random_walk_intensity_is_the_iso_psds_structure_function(lag):
    """q D (Eq. R.2) against int_0^inf 2 Gd(n) (1 - cos 2 pi n D) dn of the ISO 8608 PSD,
    integrated numerically (quad's oscillatory weight on the cosine part)."""
    def g(n: float) -> float:
        return float(iso8608_psd(n, "B"))

    # 2 Gd(n0) n0^2 int (1 - cos a n) / n^2 dn, split where the integrand is smooth
    lo, _ = quad(lambda n: 2 * g(n) * (1 - math.cos(2 * math.pi * n * lag)), 0, 1.0 / lag,
                 limit=200)
    tail, _ = quad(lambda n: 2 * g(n), 1.0 / lag, np.inf)
    osc, _ = quad(lambda n: 2 * g(n), 1.0 / lag, np.inf, weight="cos",
                  wvar=2 * math.pi * lag)
    structure = lo + tail - osc
    q = random_walk_intensity(road_class_gd("B"), N0)
    assert q == pytest.approx(1.263e-5, rel=1e-3)  # class B: 64e-6 m^3 at 0.1 c/m
    assert q * lag == pytest.approx(structure, rel=1e-4)


def test_the_synthesised_road_has_the_random_walks_increments():
    """The plant's class-B road (plant/road.py, band 0.011-2.83 c/m) against q D at D = 1 m:
    the band leaves out about 6 % of the structure function (its two ends), the sample of 4 km
    scatters by a few % more."""
    road = iso8608_road(4000.0, road_class="B", seed=4)
    x = np.arange(0.0, 3990.0, 0.5)
    for side in (0, 1):
        h = road.height(x, side)
        d = h[2:] - h[:-2]  # increments over 1 m
        ratio = np.mean(d**2) / random_walk_intensity(road_class_gd("B"))
        assert 0.85 < ratio < 1.02, ratio


def profile_intensity(heights, ds, sigma, q_floor):
    """Eq. R.5 over the profiles ``heights`` as SmoothedPreview evaluates it."""
    return intensity_of([squared_differences(h) for h in heights], ds, sigma, q_floor)


@pytest.mark.parametrize("road_class", ["A", "B", "C"])
def test_profile_intensity_recovers_the_road_class_through_the_noise(road_class):
    """Eq. R.5 on profiles of the plant's class road (1 m spacing, 11 points, two tracks, 3 mm
    white noise, 8 profiles as kept): the median within 25 % of the class's q (class A's
    3.2e-6 m^2/m under the noise's 2 sigma^2 = 1.8e-5 m^2 per difference); a flat road gives
    the floor in most sets and less than 1.5 x class A's q in 90 %."""
    rng = np.random.default_rng(3)
    road = iso8608_road(2000.0, road_class=road_class, seed=5)
    q_true = random_walk_intensity(road_class_gd(road_class))
    ests = []
    for start in range(100, 1700, 40):  # 40 sets of 8 profiles, 4 m apart
        profs = []
        for k in range(8):
            x = start + 4.0 * k + np.arange(11.0)
            h = np.stack([road.height(x, side) for side in (0, 1)])
            profs.append(h + rng.normal(0.0, 0.003, h.shape))
        ests.append(profile_intensity(profs, 1.0, 0.003, 1e-8))
    assert np.median(ests) == pytest.approx(q_true, rel=0.25), (np.median(ests), q_true)
    flat = [profile_intensity([rng.normal(0.0, 0.003, (2, 11)) for _ in range(8)], 1.0,
                              0.003, 1e-8) for _ in range(40)]
    assert np.median(flat) == 1e-8  # most sets: the floor
    assert np.percentile(flat, 90) < 1.5 * random_walk_intensity(road_class_gd("A"))
    assert profile_intensity([np.zeros((2, 11))], 1.0, 0.003, 2e-8) == 2e-8
    # the mean of the squared differences, by hand, on one small profile
    h = np.array([[0.0, 0.004, 0.001], [0.002, 0.002, -0.001]])
    want = (np.mean(np.array([0.004, -0.003, 0.0, -0.003]) ** 2) - 2 * 0.001**2) / 0.5
    assert profile_intensity([h], 0.5, 0.001, 1e-12) == pytest.approx(want, rel=1e-12)


def _random_problem(seed: int, n_nodes: int = 12, n_pts: int = 30):
    rng = np.random.default_rng(seed)
    D = 0.25
    pos = rng.uniform(1.0, 1.0 + (n_nodes - 1) * D, n_pts)
    y = rng.normal(0.0, 0.01, (n_pts, 2))
    return pos, y, 1.0, n_nodes, D, 1.3e-5, 0.003


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_smoother_is_the_least_squares_solution(seed):
    """Eq. R.4 against a dense weighted least-squares solve of the stacked residuals."""
    pos, y, s_lo, n, D, q, sigma = _random_problem(seed)
    if seed == 2:  # per-point noise: the own road's points among the sensor's
        sigma = np.where(np.arange(pos.size) % 3 == 0, 0.0006, sigma)
    got = smooth_heights(pos, y, s_lo, n, D, q, sigma)
    A = np.zeros((pos.size, n))
    x = (pos - s_lo) / D
    for j, xj in enumerate(x):
        k = min(int(xj), n - 2)
        A[j, k], A[j, k + 1] = k + 1 - xj, xj - k
    L = np.diff(np.eye(n), axis=0)
    sig = np.broadcast_to(sigma, pos.shape)
    M = np.vstack([L / math.sqrt(q * D), A / sig[:, None]])
    for c in range(2):
        rhs = np.concatenate([np.zeros(n - 1), y[:, c] / sig])
        ref = np.linalg.lstsq(M, rhs, rcond=None)[0]
        np.testing.assert_allclose(got[:, c], ref, rtol=0, atol=1e-12)


def test_smoother_is_the_rts_smoothers_mean():
    """Points on the nodes: a scalar Kalman filter along the nodes (Eq. R.1 as the process,
    diffuse start) and the Rauch-Tung-Striebel backward pass give the same heights."""
    rng = np.random.default_rng(5)
    n, D, q, sigma = 40, 0.25, 1.3e-5, 0.003
    truth = np.cumsum(rng.normal(0, math.sqrt(q * D), n))
    looks = [np.sort(rng.choice(n, 25, replace=False)) for _ in range(3)]
    idx = np.concatenate(looks)
    y = truth[idx] + rng.normal(0, sigma, idx.size)
    got = smooth_heights(idx * D + 0.0, y[:, None], 0.0, n, D, q, sigma)[:, 0]
    m_f, p_f, m_p, p_p = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    m, p = 0.0, 1e10  # diffuse prior on the first node
    for k in range(n):
        if k:
            m, p = m, p + q * D
        m_p[k], p_p[k] = m, p
        for yk in y[idx == k]:
            gain = p / (p + sigma**2)
            m, p = m + gain * (yk - m), p * sigma**2 / (p + sigma**2)  # (1 - gain) p
        m_f[k], p_f[k] = m, p
    ms = m_f.copy()
    for k in range(n - 2, -1, -1):
        c = p_f[k] / p_p[k + 1]
        ms[k] = m_f[k] + c * (ms[k + 1] - m_p[k + 1])
    np.testing.assert_allclose(got, ms, rtol=0, atol=1e-9)


def _open_loop_errors(ctrl: MpcController, seed: int, duration: float) -> np.ndarray:
    """RMS (N) over time of ctrl.preview's R minus the oracle's R, per block and tyre."""
    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=seed, duration=duration)
    orc = attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS), "oracle")
    so = PreviewSensor(load_preview(ORACLE_PREVIEW), exc)
    ss = PreviewSensor(ctrl.preview_sensor, exc)
    f = ctrl.formulation
    err = []
    for k in range(0, exc.t.size, 4):
        t = float(exc.t[k])
        mo = Measurement(t=t, x=np.zeros(22), speed=float(exc.speed[k]), preview=so.latest(t))
        ms = Measurement(t=t, x=np.zeros(22), speed=float(exc.speed[k]), preview=ss.latest(t))
        r_o = orc.preview.road_forces(mo, orc.formulation)
        r_s = ctrl.preview.road_forces(ms, f)
        if t > 6.0:  # the rear axle on mapped road
            err.append((r_s - r_o).reshape(-1, 4) * f.u_max)
    return np.sqrt(np.mean(np.square(err), axis=0))


def test_smoothed_road_is_closer_to_the_true_road_than_the_fused_cells():
    """On a noisy class-B road the MAP road's forces are nearer the oracle's on every tyre
    and over the whole preview (measured: about 10 % lower RMS)."""
    errs = {}
    for est in ("fused", "smoothed"):
        ctrl = attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS),
                              "sensor", est)
        if est == "smoothed":  # the sensor alone (no truck state here)
            ctrl.preview = SmoothedPreview(ctrl, ctrl.preview_sensor.height_noise,
                                           SmootherSettings(own_road=False))
        errs[est] = _open_loop_errors(ctrl, seed=2, duration=3.0)
    ratio = errs["smoothed"].mean(axis=0) / errs["fused"].mean(axis=0)
    assert (ratio < 0.95).all(), ratio


def test_own_road_behind_the_front_axle_beats_the_sensor_alone():
    """Closed loop on a class-B road: the mapped road the rear axle meets (a wheelbase behind
    the front axle up to it) against the true road, with and without the own points."""
    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=1, duration=1.6, t_start=0.2)
    ra = PreviewSensor(load_preview(), exc).road
    err = {}
    for own in (False, True):
        ctrl = make_mpc(PARAMS, {"preset": "preview-sensor", "preview": "sensor",
                                 "road_estimate": "smoothed"})
        ctrl.preview = SmoothedPreview(ctrl, ctrl.preview_sensor.height_noise,
                                       SmootherSettings(own_road=own))
        run_closed_loop(PARAMS, exc, ctrl)
        m = ctrl.preview.map
        behind = np.linspace(-3.8, -0.2, 37)
        got = np.stack([m.heights(m.s + behind, np.full(37, j)) for j in (0, 1)])
        err[own] = np.sqrt(np.mean((got - ra.heights(float(exc.t[-1]), behind)) ** 2))
    assert err[True] < 1e-3 and err[True] < 0.6 * err[False], err


def test_kept_profiles_reach_the_rear_axle_and_redated_copies_replace():
    ctrl = attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS), "sensor",
                          "smoothed")
    src = ctrl.preview
    rng = np.random.default_rng(0)
    for i in range(12):  # 20 m/s, a profile every 0.2 s: 4 m apart
        t = 0.2 * i
        meas = Measurement(t=t, x=np.zeros(22), speed=20.0,
                           preview=RoadPreview(t=t, ds=1.0, heights=rng.normal(0, 0.003,
                                                                                 (2, 11))))
        src.road_forces(meas, ctrl.formulation)
    # a far end s0 + 10 m behind s - wheelbase - 0.25 - 1 m = 38.95 m is dropped
    assert [p[0] for p in src._kept] == pytest.approx([32.0, 36.0, 40.0, 44.0])
    src.add_profile(45.0, 1.0, src._kept[-1][2])  # the last one re-dated
    assert [p[0] for p in src._kept] == pytest.approx([32.0, 36.0, 40.0, 45.0])


def _flat_road_map_rms(ctrl: MpcController) -> float:
    """RMS height (m) of the map the preview writes from 12 noisy profiles of a flat road
    (3 mm, 20 m/s, 5 Hz), over the stretch from the rear axle to the profiles' end."""
    rng = np.random.default_rng(11)
    for i in range(12):
        t = 0.2 * i
        meas = Measurement(t=t, x=np.zeros(22), speed=20.0,
                           preview=RoadPreview(t=t, ds=1.0,
                                               heights=rng.normal(0, 0.003, (2, 11))))
        ctrl.preview.road_forces(meas, ctrl.formulation)
    m = ctrl.preview.map
    ahead = np.linspace(-3.8, 9.5, 60)
    got = np.stack([m.heights(m.s + ahead, np.full(60, j)) for j in (0, 1)])
    return float(np.sqrt(np.mean(got ** 2)))


def test_adaptive_prior_keeps_the_noise_of_a_flat_road_out_of_the_map():
    """road_estimate 'adaptive' (Eq. R.5): on a flat road the map is much flatter than with
    the class-B prior; on a class-B road its forces are nearly as near the oracle's (the
    plant's band-limited road has a little less roughness than class B's q)."""
    def make(est):
        return attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS),
                              "sensor", est)

    flat = {est: _flat_road_map_rms(make(est)) for est in ("smoothed", "adaptive")}
    assert flat["adaptive"] < 0.3 * flat["smoothed"], flat
    assert make("adaptive").preview.smoother.adaptive_prior
    assert not make("smoothed").preview.smoother.adaptive_prior
    errs = {est: _open_loop_errors(make(est), seed=2, duration=8.0).mean()
            for est in ("smoothed", "adaptive")}  # measured: 2.65 against 2.45 kN
    assert errs["adaptive"] < 1.15 * errs["smoothed"], errs


def test_road_estimate_options_and_errors():
    assert type(attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS),
                               "sensor", "fused").preview) is LookAheadPreview
    ctrl = make_mpc(PARAMS, {"preset": "preview-sensor", "preview": "sensor",
                             "road_estimate": "smoothed"})
    assert isinstance(ctrl.preview, SmoothedPreview)
    assert ctrl.preview.sigma == load_preview().height_noise
    with pytest.raises(ValueError, match="road_estimate must be one of"):
        attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS), "oracle",
                       "smoothed")
    with pytest.raises(ValueError, match="road_estimate must be one of"):
        attach_preview(MpcController(PARAMS, settings=PREVIEW_SENSOR_SETTINGS), "sensor",
                       "kalman")
    with pytest.raises(ValueError, match="height_noise must be > 0"):
        SmoothedPreview(ctrl, 0.0)
    with pytest.raises(ValueError, match="node_spacing"):
        SmootherSettings(node_spacing=0.0)
    with pytest.raises(ValueError, match="q_floor > 0, q_profiles >= 1"):
        SmootherSettings(q_floor=0.0)
    with pytest.raises(ValueError, match="q_profiles"):
        SmootherSettings(q_profiles=0)
