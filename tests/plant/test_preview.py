"""Preview sensor (plant/preview.py): the true road ahead, the sensor model, parameter checks."""

import dataclasses

import numpy as np
import pytest
import yaml

from plant.excitation import Excitation
from plant.params import ParamsError, load_params
from plant.preview import (
    DEFAULT_PREVIEW,
    ORACLE_PREVIEW,
    PreviewSensor,
    RoadAhead,
    RoadPreview,
    load_preview,
    preview_from_dict,
)
from plant.road import BUMP_HEIGHT, BUMP_LENGTH, bump_profile
from plant.scenarios import BUMP_DELAY, build_scenario

P = load_params()
DT = 1.0 / 800


def raw_default():
    return yaml.safe_load(DEFAULT_PREVIEW.read_text())


def params(**over):
    return dataclasses.replace(load_preview(), **over)


# -- RoadPreview -------------------------------------------------------------------------------
def test_road_preview_fields_and_checks():
    p = RoadPreview(t=1.0, ds=0.5, heights=np.zeros((2, 5)), valid=True)
    assert p.n == 5 and p.range == 2.0
    np.testing.assert_array_equal(p.distances, [0.0, 0.5, 1.0, 1.5, 2.0])
    with pytest.raises(ValueError):
        p.heights[0, 0] = 1.0  # read-only: a profile handed around is never changed
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.t = 2.0  # type: ignore[misc]
    for bad in (dict(heights=np.zeros(5)), dict(heights=np.zeros((3, 5))),
                dict(heights=np.zeros((2, 0))), dict(ds=0.0), dict(ds=float("nan")),
                dict(t=float("inf")), dict(heights=np.full((2, 3), np.nan))):
        kw = dict(t=0.0, ds=1.0, heights=np.zeros((2, 3)))
        kw.update(bad)
        with pytest.raises(ValueError, match="RoadPreview"):
            RoadPreview(**kw)


# -- parameters --------------------------------------------------------------------------------
def test_default_and_oracle_files_load():
    p = load_preview()
    assert not p.oracle and p.n_points == 11 and p.update_rate == 5.0
    o = load_preview(ORACLE_PREVIEW)
    assert o.oracle and o.height_noise == 0.0 and o.n_points == 161


@pytest.mark.parametrize("edit, match", [
    (lambda r: r.pop("latency"), "missing key.*latency"),
    (lambda r: r.update(colour="red"), "unknown key.*colour"),
    (lambda r: r["range"].update(unit="cm"), "range: unit must be 'm'"),
    (lambda r: r["height_noise"].update(value=-0.001), "height_noise: must not be negative"),
    (lambda r: r["dropout_probability"].update(value=1.5), "dropout_probability: 1.5"),
    (lambda r: r["update_rate"].update(value=0), "update_rate: must be positive"),
    (lambda r: r["spacing"].update(value=8.0) or r["range"].update(value=5.0),
     "spacing = 8 m must not exceed range = 5 m"),
    (lambda r: r.update(oracle="yes"), "oracle: must be true or false, got 'yes'"),
    (lambda r: r.update(seed=True), "seed: must be an integer >= 0, got True"),
    (lambda r: r.update(seed=-1), "seed: must be an integer >= 0, got -1"),
    (lambda r: r["latency"].update(source=""), "latency: empty source"),
])
def test_bad_parameters_name_file_key_value(edit, match):
    raw = raw_default()
    edit(raw)
    with pytest.raises(ParamsError, match=match) as err:
        preview_from_dict(raw, "my/preview.yaml")
    assert str(err.value).startswith("my/preview.yaml: ")


def test_unreadable_and_invalid_yaml(tmp_path):
    with pytest.raises(ParamsError, match="cannot read preview sensor file"):
        load_preview(tmp_path / "none.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("range: [1,\n")
    with pytest.raises(ParamsError, match="not valid YAML"):
        load_preview(bad)


# -- the true road ahead -----------------------------------------------------------------------
def test_road_ahead_of_a_bump_matches_the_profile():
    exc = build_scenario("bump-single", P, DT, duration=3.0)
    v = float(exc.speed[0])
    ahead = RoadAhead(exc)
    s = np.linspace(0.0, 30.0, 301)
    for t in (0.0, 5.2, 5.9, 6.0, 6.05):
        h = ahead.heights(t, s)
        x = v * (t - exc.t_start) + s  # front-axle road coordinate of each point
        z, _ = bump_profile(x, start=v * BUMP_DELAY, length=BUMP_LENGTH, height=BUMP_HEIGHT)
        # linear interpolation on the 800 Hz grid (v dt = 24 mm): curvature bound
        # h/2 (2 pi / L)^2 (v dt)^2 / 8 = 2.9e-5 m
        np.testing.assert_allclose(h[0], z, atol=3e-5)
        np.testing.assert_array_equal(h[1], 0.0)  # bump-single: left track only
    assert ahead.heights(5.0 + BUMP_DELAY - 0.5, [0.5 * v + 1.0])[0, 0] == pytest.approx(
        BUMP_HEIGHT, abs=3e-5)


def test_road_ahead_is_the_front_wheels_future_on_grid_points():
    exc = build_scenario("random-road", P, DT, duration=4.0, seed=3)
    v = float(exc.speed[0])
    ahead = RoadAhead(exc)
    k, steps = 4400, np.arange(0, 400, 37)
    h = ahead.heights(float(exc.t[k]), steps * v * DT)
    np.testing.assert_allclose(h, exc.road[k + steps, :2].T, atol=1e-12)
    assert np.abs(h).max() > 1e-3  # a real road, not zeros


def test_road_ahead_with_varying_speed_inverts_the_position():
    n = 4001
    t = np.arange(n) * DT
    speed = 5.0 + 4.0 * t  # accelerating: 5 -> 25 m/s over 5 s
    x = 5.0 * t + 2.0 * t**2
    road = np.zeros((n, 10))
    road[:, 0] = 0.02 * np.sin(2 * np.pi * x / 7.0)
    road[:, 1] = 0.01 * np.cos(2 * np.pi * x / 3.0)
    exc = Excitation("accel", DT, t, road, np.zeros_like(road), speed, np.full(n, 4.0),
                     np.zeros(n), t_start=0.0)
    ahead = RoadAhead(exc)
    s = np.linspace(0, 20, 41)
    h = ahead.heights(1.3, s)
    xs = 5.0 * 1.3 + 2.0 * 1.3**2 + s
    np.testing.assert_allclose(h[0], 0.02 * np.sin(2 * np.pi * xs / 7.0), atol=5e-5)
    np.testing.assert_allclose(h[1], 0.01 * np.cos(2 * np.pi * xs / 3.0), atol=5e-5)


# -- the sensor --------------------------------------------------------------------------------
def bump_sensor(**over):
    exc = build_scenario("bump-double", P, DT, duration=3.0)
    return PreviewSensor(params(**over), exc), exc


def test_timing_latency_and_update_rate():
    sensor, _ = bump_sensor(latency=0.05, update_rate=5.0, dropout_probability=0.0)
    assert sensor.latest(0.0) is None and sensor.latest(0.0499) is None
    first = sensor.latest(0.05)
    assert first is not None and first.t == 0.0
    assert sensor.latest(0.2499).t == 0.0
    assert sensor.latest(0.25).t == pytest.approx(0.2)
    assert sensor.latest(6.0).t == pytest.approx(5.8)
    assert sensor.latest(0.25).n == 11 and sensor.latest(0.25).ds == 1.0


def test_noise_is_gaussian_with_the_given_std_and_deterministic():
    sensor, _ = bump_sensor(height_noise=0.004, dropout_probability=0.0, seed=11)
    res = []
    for i in range(400):
        p = sensor.profile(i)
        res.append(p.heights - sensor.road.heights(p.t, sensor.s))
    res = np.concatenate([r.ravel() for r in res])  # 8800 draws: std error of the std 0.75 %
    assert res.std() == pytest.approx(0.004, rel=0.04)
    assert abs(res.mean()) < 4 * 0.004 / np.sqrt(res.size)
    again = PreviewSensor(sensor.params, bump_sensor()[1])
    np.testing.assert_array_equal(again.profile(123).heights, sensor.profile(123).heights)
    np.testing.assert_array_equal(again.profile(7).heights, sensor.profile(7).heights)
    other = PreviewSensor(dataclasses.replace(sensor.params, seed=12), bump_sensor()[1])
    assert not np.array_equal(other.profile(7).heights, sensor.profile(7).heights)


def test_dropout_rate_and_invalid_profiles():
    sensor, _ = bump_sensor(dropout_probability=0.2)
    valid = np.array([sensor.profile(i).valid for i in range(2000)])
    assert abs((~valid).mean() - 0.2) < 4 * np.sqrt(0.2 * 0.8 / 2000)
    bad = sensor.profile(int(np.flatnonzero(~valid)[0]))
    assert not bad.valid and not bad.heights.any()


def test_oracle_is_exact_immediate_and_every_call():
    exc = build_scenario("bump-double", P, DT, duration=3.0)
    sensor = PreviewSensor(load_preview(ORACLE_PREVIEW), exc)
    for t in (0.0, 5.9, 5.905, 6.0):
        p = sensor.latest(t)
        assert p is not None and p.valid and p.t == t
        np.testing.assert_array_equal(p.heights, sensor.road.heights(t, sensor.s))
    assert sensor.latest(5.95).heights.max() > 0.05  # the bump is in view
