"""Ideal active actuator (dampers="active"): the lagged demand clipped to +-f_max, no passivity
limit, the semi-active damper's fail-safe demand; cross-checked against scipy.signal.lsim and
the analytic first-order step response."""

import numpy as np
import pytest
import scipy.signal

from hil.offline import run_closed_loop
from plant.damper import DAMPER_MODES, active_force
from plant.excitation import Excitation
from plant.params import load_params
from plant.truck import DT, TruckPlant
from tests.plant.test_damper import RandomDemand, rough

P = load_params()
TAU = P.dampers.time_constant
F_MAX = P.dampers.f_max


def lagged(demand: np.ndarray, t: np.ndarray, interp: bool) -> np.ndarray:
    """The first-order lag 1 / (tau s + 1) of each column of demand (N), from w = 0."""
    sys = scipy.signal.lti([1.0], [TAU, 1.0])
    return np.column_stack([scipy.signal.lsim(sys, demand[:, i], t, interp=interp)[1]
                            for i in range(demand.shape[1])])


def flat(duration: float) -> Excitation:
    n = int(round(duration / DT)) + 1
    t = np.arange(n) * DT
    z = np.zeros((n, 10))
    return Excitation("flat", DT, t, z, z.copy(), np.full(n, 20.0), np.zeros(n), np.zeros(n),
                      t_start=0.0)


def test_active_is_a_damper_mode_and_unknown_modes_are_refused():
    assert "active" in DAMPER_MODES
    with pytest.raises(ValueError, match="dampers must be one of"):
        TruckPlant(P, "fully-active")


def test_active_force_clips_only_at_the_force_limit():
    w = np.array([-3 * F_MAX, -F_MAX, -100.0, 0.0, 250.0, F_MAX, 2 * F_MAX])
    np.testing.assert_array_equal(active_force(w, F_MAX),
                                  [-F_MAX, -F_MAX, -100.0, 0.0, 250.0, F_MAX, F_MAX])


def test_active_force_is_the_lagged_clipped_demand():
    """Random demands of either sign, beyond f_max, held 5 ms: the applied force equals the
    ZOH response of the lag (lsim, computed independently of the plant's RK4) clipped to
    +-f_max, and it delivers power where the semi-active damper never can."""
    tr = run_closed_loop(P, rough(duration=2.0), RandomDemand(seed=3), dampers="active")
    demand = tr.damper_demand  # held command, the fail-safe demand before the first one acts
    assert np.all(np.isfinite(demand))
    w = lagged(demand, tr.t, interp=False)
    expected = np.clip(w, -F_MAX, F_MAX)
    np.testing.assert_allclose(tr.damper_force, expected, rtol=0, atol=2e-3 * F_MAX)
    u, v = tr.damper_force, tr.susp_vel
    assert np.mean(u * v > 1.0) > 0.2  # active power, outside every passivity region
    assert np.isclose(np.abs(u).max(), F_MAX)  # the force limit is reached and holds
    assert np.abs(w).max() > 1.2 * F_MAX  # ... because the lagged demand went beyond it


def test_active_step_response_is_the_analytic_first_order_lag():
    """A step at 0.1 s to +8 kN (FL, RR), -8 kN (RL) and 2.5 f_max (FR): w = F (1 - e^(-t/tau)),
    the force w clipped to f_max, whatever the damper velocity (flat road, rest before)."""
    exc = flat(0.25)
    plant = TruckPlant(P, "active")
    k0 = int(round(0.1 / DT))
    step = np.array([8000.0, 2.5 * F_MAX, -8000.0, 8000.0])

    def hook(k, s):
        plant.set_command(step if k >= k0 else np.zeros(4))

    tr = plant.trajectory(exc, plant.simulate(exc, hook=hook))
    t = exc.t
    assert np.allclose(tr.damper_force[:k0 + 1], 0.0, atol=1e-6)
    after = t >= t[k0]
    analytic = np.clip(step * (1 - np.exp(-(t[after, None] - t[k0]) / TAU)), -F_MAX, F_MAX)
    np.testing.assert_allclose(tr.damper_force[after], analytic, rtol=0, atol=2e-4 * F_MAX)
    assert tr.damper_force[-1, 1] == F_MAX  # clipped, not the 2.5 f_max demand
    # The dampers pushed the truck: a semi-active damper cannot give +8 kN on a truck at rest.
    assert np.abs(tr.susp_vel[after]).max() > 1e-3


def test_active_fail_safe_without_a_valid_command():
    """Non-finite commands select the semi-active damper's fail-safe demand -c_fs v, lagged
    and clipped like any demand; the finite entries are used as they are."""

    class Broken:
        name = "broken"

        def reset(self):
            pass

        def command(self, meas):
            return np.array([np.nan, 2000.0, np.inf, -2000.0])

    tr = run_closed_loop(P, rough(), Broken(), dampers="active")
    v, demand = tr.susp_vel, tr.damper_demand
    np.testing.assert_allclose(demand[:, [0, 2]], -P.dampers.failsafe_coefficient * v[:, [0, 2]])
    assert np.all(demand[tr.t >= 0.005, 1] == 2000.0)
    assert np.all(demand[tr.t >= 0.005, 3] == -2000.0)
    # fail-safe columns: a continuous demand (linear between samples); the others: held steps
    expected = np.clip(np.column_stack([lagged(demand[:, [0, 2]], tr.t, interp=True),
                                        lagged(demand[:, [1, 3]], tr.t, interp=False)]),
                       -F_MAX, F_MAX)[:, [0, 2, 1, 3]]
    np.testing.assert_allclose(tr.damper_force, expected, rtol=0, atol=2e-3 * F_MAX)
    late = tr.t >= 0.2  # the constant demands are passed through, not cut to a region
    held = tr.damper_force[late][:, [1, 3]]
    np.testing.assert_allclose(held, np.broadcast_to([2000.0, -2000.0], held.shape), atol=1e-3)
    # ... while the fail-safe columns stay a lagged passive emulation, near passive (u v <= 0)
    assert np.mean(tr.damper_force[late][:, [0, 2]] * v[late][:, [0, 2]] <= 0) > 0.7
