"""Offline loop with a preview sensor: each Measurement carries the newest delivered profile."""

import dataclasses

import numpy as np
import pytest

from controller.simple import PassiveController
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.preview import ORACLE_PREVIEW, PreviewSensor, load_preview
from plant.scenarios import build_scenario

P = load_params()


class Seen:
    """The passive law, keeping every Measurement it was given."""

    name = "seen"

    def __init__(self) -> None:
        self.law = PassiveController.from_params(P)
        self.seen: list = []

    def reset(self) -> None:
        self.seen.clear()

    def command(self, meas):
        self.seen.append(meas)
        return self.law.command(meas)


def exc():
    return build_scenario("bump-double", P, PLANT_DT, duration=1.5, t_start=0.5)


def test_each_measurement_gets_the_newest_delivered_profile():
    e = exc()
    prm = dataclasses.replace(load_preview(), latency=0.05, update_rate=5.0,
                              dropout_probability=0.3)
    sensor = PreviewSensor(prm, e)
    ctrl = Seen()
    run_closed_loop(P, e, ctrl, preview=sensor)
    ts = np.array([m.t for m in ctrl.seen])
    assert all(m.preview is None for m in ctrl.seen if m.t < 0.05 - 1e-9)
    later = [m for m in ctrl.seen if m.t >= 0.05 - 1e-9]
    assert later and all(m.preview is not None for m in later)
    for m in later:
        p = m.preview
        assert p.t <= m.t - prm.latency + 1e-9 < p.t + 1.0 / prm.update_rate
        np.testing.assert_array_equal(
            p.heights, sensor.profile(int(round(p.t * prm.update_rate))).heights)
    times = sorted({m.preview.t for m in later})
    np.testing.assert_allclose(np.diff(times), 0.2, atol=1e-12)
    assert len(times) == int((ts[-1] - 0.05) * 5.0 + 1e-9) + 1
    assert {m.preview.valid for m in later} == {True, False}  # dropouts reach the controller


def test_settings_are_put_on_the_run_excitation_and_none_means_none():
    e = exc()
    ctrl = Seen()
    run_closed_loop(P, e, ctrl, preview=load_preview(ORACLE_PREVIEW))
    oracle = PreviewSensor(load_preview(ORACLE_PREVIEW), e)
    for m in ctrl.seen[::37]:
        assert m.preview.t == m.t and m.preview.valid
        np.testing.assert_array_equal(m.preview.heights, oracle.latest(m.t).heights)
    assert max(m.preview.heights.max() for m in ctrl.seen) > 0.07  # the 80 mm bump seen
    run_closed_loop(P, e, ctrl)
    assert all(m.preview is None for m in ctrl.seen)
    with pytest.raises(TypeError, match="preview must be"):
        run_closed_loop(P, e, ctrl, preview="plant/params/preview.yaml")


def test_preview_does_not_change_a_controller_that_ignores_it():
    e = exc()
    a = run_closed_loop(P, e, PassiveController.from_params(P))
    b = run_closed_loop(P, e, PassiveController.from_params(P), preview=load_preview())
    for key in ("cab_acc", "susp_vel", "damper_force", "tire_force_dyn"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))
