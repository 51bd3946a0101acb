"""Where the preview's road forces come from (controller/mpc/road_map.py)."""

import dataclasses

import numpy as np
import pytest

from controller.mpc.controller import MpcController, attach_preview
from controller.mpc.road_map import RoadMap, _hold_fill
from controller.mpc.settings import PREVIEW_SETTINGS
from controller.registry import make_controller
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.preview import ORACLE_PREVIEW, PreviewSensor, RoadPreview, load_preview
from plant.scenarios import build_scenario
from plant.state import Measurement

PARAMS = load_params()


def test_map_writes_interpolates_and_forgets_overwritten_cells():
    m = RoadMap(cell=0.1, length=2.0)
    m.write(0.0, 0.5, np.array([[0.0, 0.01, 0.02], [0.0, -0.01, -0.02]]))
    np.testing.assert_allclose(m.heights(np.array([0.25, 0.8]), np.array([0, 1])),
                               [0.005, -0.016], atol=1e-12)
    assert np.isnan(m.heights(np.array([1.05]), np.array([0])))[0]  # never written
    m.write(2.0, 0.5, np.array([[0.03, 0.03], [0.0, 0.0]]))  # the ring wraps onto cell 0
    assert np.isnan(m.heights(np.array([0.0]), np.array([0])))[0]
    assert m.heights(np.array([2.2]), np.array([0]))[0] == pytest.approx(0.03)


def test_fused_cells_average_repeated_measurements_of_the_same_road():
    m = RoadMap(cell=0.1, length=4.0)
    rng = np.random.default_rng(2)
    truth = np.array([[0.01, 0.02, 0.03], [0.0, 0.0, 0.0]])
    noisy = [truth + rng.normal(0, 0.003, truth.shape) for _ in range(5)]
    for h in noisy:
        m.write(1.0, 0.5, h, fuse=True)
    np.testing.assert_allclose(m.heights(np.array([1.0, 1.5, 2.0]), np.zeros(3, int)),
                               np.mean(noisy, axis=0)[0], atol=1e-12)
    m.write(1.0, 0.5, truth)  # not fused: replaces
    assert m.heights(np.array([1.5]), np.array([0]))[0] == pytest.approx(0.02)


def test_odometer_integrates_speed_and_looks_back():
    m = RoadMap()
    for i in range(11):
        m.advance(0.01 * i, 10.0 + 10.0 * i)  # speed ramps 10 -> 110 m/s over 0.1 s
    assert m.s == pytest.approx(6.0)  # mean 60 m/s over 0.1 s
    assert m.s_at(0.05) == pytest.approx(10 * 0.05 + 0.5 * 1000 * 0.05**2)
    assert m.s_at(-0.5) == pytest.approx(-0.5 * 110.0)  # before the first state: extrapolated
    assert m.s_at(-5.0) is None


def test_a_profile_is_written_once_however_often_it_is_redated():
    ctrl = MpcController(PARAMS, settings=PREVIEW_SETTINGS)
    attach_preview(ctrl, "sensor")
    h = np.linspace(0, 0.01, 22).reshape(2, 11)
    for i in range(10):
        meas = Measurement(t=0.005 * i, x=np.zeros(22), speed=20.0)
        heights = h if i < 6 else h + 0.001  # a second profile from state 6 on
        meas.preview = RoadPreview(t=0.005 * i - 0.05 + 1e-12 * i, ds=1.0, heights=heights)
        ctrl.preview.road_forces(meas, ctrl.formulation)
    assert ctrl.preview.profiles == 2 and ctrl.preview.too_old == 0
    meas.preview = RoadPreview(t=0.25, ds=1.0, heights=h + 0.001)  # measured again later
    ctrl.preview.road_forces(meas, ctrl.formulation)
    assert ctrl.preview.profiles == 3


def test_hold_fill():
    r = np.array([[np.nan, 1.0, np.nan], [2.0, np.nan, np.nan], [np.nan, 3.0, np.nan]])
    np.testing.assert_array_equal(_hold_fill(r), [[2.0, 1.0, 0.0], [2.0, 1.0, 0.0],
                                                  [2.0, 3.0, 0.0]])


def _hold_fill_loop(r: np.ndarray) -> np.ndarray:
    """The rule of _hold_fill element by element (an independent reference)."""
    out = r.copy()
    for j in range(r.shape[1]):
        known = [i for i in range(r.shape[0]) if not np.isnan(r[i, j])]
        for i in range(r.shape[0]):
            if not known:
                out[i, j] = 0.0
            elif np.isnan(r[i, j]):
                earlier = [k for k in known if k < i]
                out[i, j] = r[earlier[-1] if earlier else known[0], j]
    return out


def test_hold_fill_matches_the_element_by_element_rule_on_random_gaps():
    rng = np.random.default_rng(5)
    for _ in range(50):
        r = rng.normal(size=(int(rng.integers(1, 30)), 12))
        r[rng.random(r.shape) < rng.uniform(0, 1)] = np.nan
        got = _hold_fill(r)
        np.testing.assert_array_equal(got, _hold_fill_loop(r))
        assert not np.shares_memory(got, r)


def test_oracle_preview_forces_are_the_true_road_forces():
    """After the rear axle has reached mapped road, R equals k_t r + c_t r' of the
    excitation's own per-wheel road (an independent interpolation of its time histories)."""
    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=3, duration=4.0)
    ctrl = MpcController(PARAMS, settings=PREVIEW_SETTINGS)
    attach_preview(ctrl, "oracle")
    sensor = PreviewSensor(load_preview(ORACLE_PREVIEW), exc)
    f = ctrl.formulation
    st = f.settings
    k_t, c_t = ctrl.model.k_pars[:4], ctrl.model.b_pars(0.0)[:4]
    for k in range(0, 5600, 4):  # 0 .. 7 s at the control rate (the road starts after 5 s)
        t = k * PLANT_DT
        meas = Measurement(t=t, x=np.zeros(22), speed=float(exc.speed[k]))
        meas.preview = sensor.latest(t)
        R = ctrl.preview.road_forces(meas, f)
    tau = np.concatenate([[0.5 * st.tau_c], st.tau_c + (np.arange(f.n_preview) + 0.5) * st.ts])
    tb = t + tau
    r = np.stack([np.interp(tb, exc.t, exc.road[:, j]) for j in range(4)], 1)
    rd = np.stack([np.interp(tb, exc.t, exc.road_rate[:, j]) for j in range(4)], 1)
    truth = (k_t * r + c_t * rd) / f.u_max
    got = R.reshape(-1, 4)
    # heights: the map's 0.05 m cells; forces: c_t r' from a 0.5 m difference quotient
    ctrl.preview.c_t = np.zeros(4)
    heights = ctrl.preview._forces(meas, f).reshape(-1, 4) * f.u_max / k_t
    err = heights - r  # the oracle's 0.25 m spacing, linear in between
    assert np.abs(err).max() < 1e-3 and np.sqrt((err**2).mean()) < 0.1 * np.sqrt((r**2).mean())
    assert np.abs(got - truth).max() < 0.1 * np.abs(truth).max()


def test_wheelbase_estimate_recovers_a_road_force_on_the_design_model():
    """The design model itself as the plant: a constant road force under the front tyres is
    found again from the state it produces (Eq. D.2 with E_cycle)."""
    ctrl = MpcController(PARAMS, settings=dataclasses.replace(PREVIEW_SETTINGS,
                                                                iso_filters=False))
    attach_preview(ctrl, "wheelbase")
    f = ctrl.formulation
    src = ctrl.preview
    w_true = np.array([1500.0, -700.0, 0.0, 0.0])  # N
    xa = np.zeros(f.nx)
    for i in range(6):
        meas = Measurement(t=i * f.settings.ts, x=xa[:22].copy(), speed=20.0)
        ctrl._z = xa[22:]
        src.road_forces(meas, f)
        xa = src.A1 @ xa + f.E_cycle @ (w_true / f.u_max)
    np.testing.assert_allclose(src.w_front, w_true[:2], rtol=1e-6)


def test_preview_controllers_run_closed_loop_and_stay_passive():
    exc = build_scenario("random-road", PARAMS, PLANT_DT, seed=1, duration=1.0)
    for name in ("mpc-oracle", "mpc-preview", "mpc-preview-wheelbase"):
        ctrl = make_controller(name, PARAMS)
        assert ctrl.name == name
        tr = run_closed_loop(PARAMS, exc, ctrl)
        assert np.isfinite(tr.damper_force).all() and ctrl.stats.fallbacks == 0
        if name != "mpc-preview-wheelbase":
            assert ctrl.preview.profiles > 0


def test_preview_option_errors():
    ctrl = MpcController(PARAMS)
    with pytest.raises(ValueError, match="preview_s"):
        attach_preview(ctrl, "oracle")
    with pytest.raises(ValueError, match="preview must be one of"):
        attach_preview(MpcController(PARAMS, settings=PREVIEW_SETTINGS), "lidar")
