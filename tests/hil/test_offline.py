"""Offline loop: timing of sampling and delay, fail-safe before the first command, passive truck."""

import numpy as np
import pytest

from controller.registry import CONTROLLERS, make_controller
from controller.simple import ConstantForceController, PassiveController
from hil.offline import PLANT_DT, run_closed_loop
from plant.excitation import Excitation
from plant.params import load_params
from plant.state import N_STATES

P = load_params()


def bump(duration=2.0, dt=PLANT_DT, height=0.04, t0=0.5, speed=15.0):
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    road = np.zeros((n, 10))
    length = 1.0
    delays = np.array([0, 0, 1, 1, 2, 2, 3, 3, 4, 4]) * 0.0
    x = speed * (t[:, None] - t0 - delays)
    prof = np.where((x > 0) & (x < length), 0.5 * height * (1 - np.cos(2 * np.pi * x / length)), 0)
    road[:, :2] = prof[:, :2]
    rate = np.gradient(road, dt, axis=0)
    return Excitation("bump", dt, t, road, rate, np.full(n, speed), np.zeros(n), np.zeros(n),
                      t_start=0.0)


class Recorder:
    name = "recorder"

    def __init__(self, value=1000.0):
        self.seen: list = []
        self.value = value

    def reset(self):
        self.seen.clear()

    def command(self, meas):
        assert meas.x.shape == (N_STATES,)
        self.seen.append(meas.t)
        return np.full(4, -self.value) * np.sign(meas.damper_velocity)


def test_sampling_and_delay():
    exc = bump(duration=0.1)
    ctrl = Recorder()
    tr = run_closed_loop(P, exc, ctrl, dt_ctrl=0.005, tau_c=0.005)
    np.testing.assert_allclose(ctrl.seen, np.arange(0.0, 0.1 + 1e-9, 0.005), atol=1e-12)
    cmd = tr.extra["command"]
    # No valid command for t < tau_c (fail-safe), the first one acts from t = 5 ms on.
    assert np.all(np.isnan(cmd[exc.t < 0.005 - 1e-9]))
    assert np.all(np.isfinite(cmd[exc.t >= 0.005 - 1e-9]))
    assert tr.extra["controller_time_s"].shape == (len(ctrl.seen),)
    with pytest.raises(ValueError, match="dt_ctrl"):
        run_closed_loop(P, exc, ctrl, dt_ctrl=0.004)


def test_passive_truck_and_passive_controller_agree_roughly():
    exc = bump()
    ref = run_closed_loop(P, exc, None, dampers="passive")
    emu = run_closed_loop(P, exc, PassiveController.from_params(P))
    soft = run_closed_loop(P, exc, ConstantForceController(0.0))
    def rms(x):
        return float(np.sqrt(np.mean(x ** 2)))
    a_ref, a_emu = rms(ref.cab_acc[:, 2]), rms(emu.cab_acc[:, 2])
    # The emulation is the passive damper clipped into the region and delayed: close to it.
    assert a_emu == pytest.approx(a_ref, rel=0.25)
    # The softest damper lets the suspension travel further than the passive one.
    assert np.abs(soft.susp_defl).max() > np.abs(ref.susp_defl).max()
    for tr in (ref, emu, soft):
        n = len(tr.t)
        for key in ("cab_acc", "tire_force_dyn", "susp_defl", "susp_vel", "damper_force",
                    "damper_demand"):
            arr = getattr(tr, key)
            assert arr.shape[0] == n and np.all(np.isfinite(arr)), key
        assert tr.yaw_rate.shape == tr.yaw_rate_ideal.shape == tr.speed.shape == (n,)
    assert ref.controller == "passive"


def test_registry():
    assert {"passive", "constant"} <= set(CONTROLLERS)
    c = make_controller("constant", P, {"force": 500.0})
    assert np.allclose(c.command(None), 500.0)
    assert make_controller("passive", P).name == "passive"
    with pytest.raises(ValueError, match="unknown controller 'nope'"):
        make_controller("nope", P)


def test_a_one_millisecond_grid_works_and_agrees():
    """dt_ctrl = 5 ms is 5 samples of a 1 ms grid: one sample per RK4 step (sub=1); tau_c a
    whole number of ms there (2.5 ms is not, and says so)."""
    ctrl = PassiveController.from_params(P)
    with pytest.raises(ValueError, match="tau_c = 0.0025 s is not a whole multiple"):
        run_closed_loop(P, bump(dt=0.001), ctrl, tau_c=0.0025)
    a = run_closed_loop(P, bump(dt=0.001), ctrl)
    b = run_closed_loop(P, bump(), ctrl)
    def rms(x):
        return float(np.sqrt(np.mean(x ** 2)))
    assert rms(a.cab_acc[:, 2]) == pytest.approx(rms(b.cab_acc[:, 2]), rel=0.02)
    assert rms(a.tire_force_dyn[:, 0]) == pytest.approx(rms(b.tire_force_dyn[:, 0]), rel=0.02)
    ref = run_closed_loop(P, bump(dt=0.002), None, dampers="passive")  # 2 ms grid: sub=1
    assert ref.t.shape == (1001,)


def test_constant_force_controller_shapes_and_errors():
    assert np.allclose(ConstantForceController([1.0, 2.0, 3.0, 4.0]).command(None), [1, 2, 3, 4])
    with pytest.raises(ValueError, match="finite"):
        ConstantForceController(np.nan)
    with pytest.raises(ValueError, match="needs a controller"):
        run_closed_loop(P, bump(duration=0.05), None)
