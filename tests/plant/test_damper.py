"""Semi-active damper: Algorithm-1 saturation, passivity with lag, fail-safe law, lag response."""

import numpy as np
import pytest

from hil.offline import run_closed_loop
from plant.damper import (
    SemiActiveDamper,
    passive_blowoff_forces,
    passive_coefficients,
    passive_force,
)
from plant.damper_region import PassivityRegion
from plant.excitation import Excitation
from plant.params import load_params
from plant.truck import DT, I_LAG, TruckPlant

P = load_params()
DAMPER = SemiActiveDamper.from_params(P)


def rough(duration=3.0, dt=DT, speed=20.0, seed=2):
    n = int(round(duration / dt)) + 1
    t = np.arange(n) * dt
    rng = np.random.default_rng(seed)
    road = np.zeros((n, 10))
    for j in range(10):
        f = rng.uniform(0.5, 12.0, 12)
        a = 0.004 / f
        ph = rng.uniform(0, 2 * np.pi, 12)
        road[:, j] = np.sum(a * np.sin(2 * np.pi * f * t[:, None] + ph), axis=1)
    road *= np.clip(t / 0.5, 0, 1)[:, None]
    rate = np.gradient(road, dt, axis=0)
    return Excitation("rough", dt, t, road, rate, np.full(n, speed), np.zeros(n), np.zeros(n),
                      t_start=0.0)


def test_fast_saturation_equals_algorithm_1():
    rng = np.random.default_rng(0)
    region = PassivityRegion.from_params(P.dampers)
    v = np.concatenate([rng.normal(0, 0.5, 5000), [0.0, 1e-12, -1e-12, 3.0, -3.0]])
    w = np.concatenate([rng.normal(0, 1.5e4, 5000), [5e3, -5e3, 5e3, 1e5, -1e5]])
    np.testing.assert_allclose(DAMPER.saturate_fast(v, w), region.saturate(v, w), rtol=1e-12,
                               atol=1e-9)
    np.testing.assert_allclose(DAMPER.saturator(len(v))(v, w), region.saturate(v, w),
                               rtol=1e-12, atol=1e-9)


class RandomDemand:
    """Random demands of either sign, up to well beyond f_max, new every sample."""

    name = "random"

    def __init__(self, seed=1):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        pass

    def command(self, meas):
        return self.rng.normal(0.0, 1.5 * P.dampers.f_max, 4)


def test_semi_active_damper_never_delivers_power():
    tr = run_closed_loop(P, rough(), RandomDemand())
    u, v = tr.damper_force, tr.susp_vel
    assert np.all(u * v <= 1e-12)
    region = PassivityRegion.from_params(P.dampers)
    assert np.all(region.contains(v, u, tol=1e-6))
    assert np.abs(u).max() > 0.3 * P.dampers.f_max  # the demands did reach the region's top
    # ... and with the lag the applied force is not just the saturated raw demand.
    sat_raw = region.saturate(v, tr.extra["command"])
    assert np.nanmean(np.abs(u - sat_raw)) > 50.0


def test_lag_is_first_order_with_the_time_constant():
    """Step of the demand at t = 0.1 s: the lagged demand follows 1 - exp(-t / tau)."""
    tau = P.dampers.time_constant
    exc = rough(duration=0.3)
    plant = TruckPlant(P, "semi-active")
    k0 = int(round(0.1 / DT))

    def hook(k, s):
        plant.set_command(np.full(4, 8000.0 if k >= k0 else 0.0))

    w = plant.simulate(exc, hook=hook).states[:, I_LAG]
    t = exc.t
    assert np.allclose(w[: k0 + 1], 0.0, atol=1e-6)
    after = slice(k0, k0 + int(round(3 * tau / DT)))
    expected = 1 - np.exp(-(t[after] - t[k0]) / tau)
    for i in range(4):
        np.testing.assert_allclose(w[after, i] / 8000.0, expected, atol=2e-4)


def test_fail_safe_law_without_a_valid_command():
    class Broken:
        name = "broken"

        def reset(self):
            pass

        def command(self, meas):
            return np.array([np.nan, 2000.0, np.inf, 2000.0])

    tr = run_closed_loop(P, rough(), Broken())
    v = tr.susp_vel
    demand = tr.damper_demand
    # Dampers 0 and 2: fail-safe passive emulation; 1 and 3: the valid constant demand.
    np.testing.assert_allclose(demand[:, [0, 2]], -P.dampers.failsafe_coefficient * v[:, [0, 2]])
    assert np.all(demand[tr.t >= 0.005, 1] == 2000.0)
    region = PassivityRegion.from_params(P.dampers)
    assert np.all(region.contains(v, tr.damper_force, tol=1e-6))


def test_passive_reference_truck_uses_the_passive_coefficients():
    tr = run_closed_loop(P, rough(), None, dampers="passive")
    np.testing.assert_allclose(tr.damper_force, -passive_coefficients(P) * tr.susp_vel)
    np.testing.assert_allclose(tr.damper_force, passive_force(tr.susp_vel, passive_coefficients(P),
                                                              passive_blowoff_forces(P)))
    with pytest.raises(ValueError, match="dampers must be one of"):
        TruckPlant(P, "fully-active")
