"""active-lq: the clipped LQ's design for an ideal force actuator, unclipped, declared active;
the daemon refuses it at config load and at build, its safety layer keeps the passivity region."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from controller.base import ACTIVE, SEMI_ACTIVE, actuator_of
from controller.daemon import safety as S
from controller.daemon.config import ConfigError, config_from_dict, load_config
from controller.daemon.worker import WorkerSpec, build_controller
from controller.registry import CONTROLLERS, make_controller, registered_actuator
from hil.metrics import change_pct, compute_metrics
from hil.offline import PLANT_DT, run_closed_loop
from plant.damper_region import PassivityRegion
from plant.params import load_params
from plant.scenarios import build_scenario
from plant.state import DEFL_RATE, N_STATES, Measurement

P = load_params()
REGION = PassivityRegion.from_params(P.dampers)


def states(n: int = 40, seed: int = 4) -> list[Measurement]:
    """Random 22-states of road-like size (m, m/s)."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 0.01, (n, N_STATES))
    x[:, 11:] *= 20.0  # rates
    return [Measurement(t=0.005 * i, x=x[i], speed=19.4, seq=i) for i in range(n)]


def test_active_lq_declares_the_active_actuator_and_only_it():
    ctrl = make_controller("active-lq", P)
    assert ctrl.name == "active-lq" and actuator_of(ctrl) == ACTIVE
    assert registered_actuator("active-lq") == ACTIVE
    for name in CONTROLLERS:  # by name, nothing built
        if name != "active-lq":
            assert registered_actuator(name) == SEMI_ACTIVE, name
    for name in ("passive", "constant", "skyhook", "clipped-lq", "sh-add"):
        assert actuator_of(make_controller(name, P)) == SEMI_ACTIVE, name
    with pytest.raises(ValueError, match="actuator must be one of"):
        actuator_of(SimpleNamespace(name="odd", actuator="hydraulic"))


@pytest.mark.parametrize("options", [None, {"rho": 2.0, "cab_z_acc": 10.0},
                                     {"damper_lag": False}])
def test_active_lq_has_the_clipped_lq_design(options):
    a, c = make_controller("active-lq", P, options), make_controller("clipped-lq", P, options)
    np.testing.assert_array_equal(a.K, c.K)
    assert (a.rho, a.lag_tau, a.weights) == (c.rho, c.lag_tau, c.weights)
    if options:  # the options do reach the design (else this test could not fail)
        default = make_controller("active-lq", P).K
        assert a.K.shape != default.shape or not np.allclose(a.K, default)


def test_active_lq_sends_the_unclipped_demand():
    """Step by step from the same state: clipped-lq's command is active-lq's demand saturated
    onto the passivity region; active-lq's is not (forces of either sign against v)."""
    a, c = make_controller("active-lq", P), make_controller("clipped-lq", P)
    active_power = clipped = 0
    for meas in states():
        a.reset()
        c.reset()  # from rest: both predict with u_prev = 0, w = 0
        u_a, u_c = a.command(meas), c.command(meas)
        v = meas.x[DEFL_RATE]
        np.testing.assert_allclose(u_c, REGION.saturate(v, u_a), rtol=1e-12, atol=1e-9)
        active_power += int(np.sum(u_a * v > 0))
        clipped += int(np.sum(np.abs(u_a - u_c) > 1.0))
    assert active_power > 20 and clipped > 20  # of 160 forces
    a.reset()
    for meas in states(5):  # and later on it predicts with what it sent, unclipped
        u = a.command(meas)
        np.testing.assert_array_equal(a._u_prev, u)


def test_active_lq_falls_back_to_passive_emulation_on_a_bad_state():
    ctrl = make_controller("active-lq", P)
    x = states(1)[0].x.copy()
    x[3] = np.nan
    u = ctrl.command(Measurement(t=0.0, x=x, speed=19.4, seq=0))
    v = np.where(np.isfinite(x[DEFL_RATE]), x[DEFL_RATE], 0.0)
    assert np.all(np.isfinite(u)) and np.all(u * v <= 0)
    assert np.all(REGION.contains(v, u, tol=1e-6))


def test_active_lq_beats_passive_by_far_on_a_short_random_road():
    """10 s of road class B at 70 km/h (seed 0), the active actuator picked by itself:
    az_w measured -45.7 %, ax_w -80.3 % (clipped-lq on the semi-active damper: az_w -13.0 %)."""
    exc = build_scenario("random-road", P, PLANT_DT, seed=0, duration=10.0)
    ref = compute_metrics(run_closed_loop(P, exc, None, dampers="passive"))
    tr = run_closed_loop(P, exc, make_controller("active-lq", P))
    ch = change_pct(compute_metrics(tr), ref)
    assert ch["az_w_rms"] < -35.0
    assert ch["ax_w_rms"] < -60.0
    assert max(ch["tire_force_rms"][:2]) < 2.0  # front tyres no worse
    u, v = tr.damper_force, tr.susp_vel
    assert np.mean(u * v > 1.0) > 0.1  # it ran on the active actuator (dampers=None)
    # the same law forced onto the semi-active damper: measured -29.1 %, the passivity costs
    semi = run_closed_loop(P, exc, make_controller("active-lq", P), dampers="semi-active")
    assert change_pct(compute_metrics(semi), ref)["az_w_rms"] > ch["az_w_rms"] + 10.0


def test_daemon_refuses_an_active_only_controller_at_config_load(tmp_path):
    with pytest.raises(ConfigError, match=r"controller\.name: 'active-lq' is an active-only"):
        config_from_dict({"controller": {"name": "active-lq"}}, "cfg.yaml")
    path = tmp_path / "controller.yaml"
    path.write_text("controller:\n  name: clipped-lq\n")
    assert load_config(path).controller.name == "clipped-lq"
    with pytest.raises(ConfigError, match="active-lq"):
        load_config(path, {"controller": {"name": "active-lq"}})


def active_factory(name, params, design):
    """testing.factory building active-lq whatever the name (the worker must still refuse)."""
    return make_controller("active-lq", params)


def test_daemon_worker_refuses_an_active_controller_from_a_factory():
    spec = WorkerSpec(controller="clipped-lq",
                      factory="tests.controller.test_active_lq:active_factory")
    with pytest.raises(ValueError, match="'clipped-lq' is an active-only"):
        build_controller(spec)
    assert build_controller(WorkerSpec(controller="skyhook")).name == "skyhook"


def test_daemon_safety_layer_keeps_the_passivity_region_for_active_forces():
    limits = S.SafetyLimits(force_max=P.dampers.f_max, force_rate_max=1e12,
                            passive_coefficient=P.dampers.failsafe_coefficient,
                            region_tolerance=0.25)
    model = S.SafetyModel(REGION, limits, quantize=S.uniform_quantizer(0.5))
    ctrl = make_controller("active-lq", P)
    rejected = 0
    for meas in states():
        u = ctrl.command(meas)
        v = meas.x[DEFL_RATE]
        verdict = model.check(u, v, meas.t, active_allowed=True)
        assert np.all(verdict.forces * v <= 0)
        assert np.all(REGION.contains(v, verdict.forces, tol=0.25))
        if np.any(u * v > 0):
            assert not verdict.accepted
            rejected += 1
    assert rejected > 5
