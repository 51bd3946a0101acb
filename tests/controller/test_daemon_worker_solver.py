"""controller/daemon/worker/solver.py: the solver's side of every executor, one controller
call at a time (tables; the build through the registry is test_active_lq.py and
test_daemon_worker_preview.py)."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from controller.daemon.worker.pipe import ERROR, OK
from controller.daemon.worker.solver import (
    apply_realtime,
    controller_timing,
    find_budget_attr,
    injected,
    solve_one,
)
from controller.daemon.worker.spec import Injection, WorkerSpec
from plant.state import N_STATES


class Echo:
    """Returns its measurement's speed on every damper; remembers the last call."""

    def __init__(self, fail: BaseException | None = None) -> None:
        self.fail, self.last = fail, None

    def command(self, meas):
        self.last = meas
        if self.fail is not None:
            raise self.fail
        return np.full(4, meas.speed)


def x_with(v: tuple[float, float, float, float]) -> np.ndarray:
    x = np.zeros(N_STATES)
    x[11:15] = v  # the damper velocities
    return x


@pytest.mark.parametrize("inj,s64,want", [
    (Injection(), 5, [1.0, 2.0, 3.0, 4.0]),
    (Injection(nan_seqs=(5,)), 5, [math.nan, 0.0, 0.0, 0.0]),
    (Injection(nan_seqs=(6,)), 5, [1.0, 2.0, 3.0, 4.0]),
    (Injection(active_seqs=(5,)), 5, [5000.0, -5000.0, 0.0, 5000.0]),
    (Injection(nan_seqs=(5,), active_seqs=(5,)), 5, [5000.0, -5000.0, 0.0, 5000.0]),
])
def test_injected_forces(inj, s64, want):
    got = injected(np.array([1.0, 2.0, 3.0, 4.0]), inj, s64, x_with((0.2, -0.1, 0.0, 1e-9)))
    np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("attrs,want", [((), None), (("time_budget",), "time_budget"),
                                        (("time_budget_s",), "time_budget_s"),
                                        (("time_budget", "time_budget_s"), "time_budget_s")])
def test_the_budget_attribute_found(attrs, want):
    assert find_budget_attr(SimpleNamespace(**{a: 0.0 for a in attrs})) == want


@pytest.mark.parametrize("settings,want", [
    (None, {}), (SimpleNamespace(), {}), (SimpleNamespace(ts=0.005), {"ts": 0.005}),
    (SimpleNamespace(ts=0.005, tau_c=0.01), {"ts": 0.005, "tau_c": 0.01}),
    (SimpleNamespace(ts="0.005", tau_c=1), {"tau_c": 1.0})])
def test_controller_timing(settings, want):
    assert controller_timing(SimpleNamespace(settings=settings)) == want


@pytest.mark.parametrize("fail,inj,s64,want_u,want_status", [
    (None, Injection(), 300, (19.5,) * 4, OK),
    (ValueError("singular"), Injection(), 300, (0.0,) * 4, ERROR),
    (KeyboardInterrupt(), Injection(), 300, (0.0,) * 4, ERROR),
    (None, Injection(active_seqs=(300,)), 300, (-5000.0, 5000.0, 0.0, 0.0), OK),
])
def test_one_solve(fail, inj, s64, want_u, want_status):
    ctrl = Echo(fail)
    ctrl.time_budget_s = None
    x = x_with((-1.0, 1.0, 0.0, 0.0))
    u, dt, cpu, status = solve_one(ctrl, "time_budget_s", inj, s64, 1.25, 19.5, 0.003, list(x),
                                   preview=None)
    assert (u, status) == (want_u, want_status)
    assert dt >= 0.0 and cpu >= 0.0
    assert ctrl.time_budget_s == 0.003  # set before the call
    m = ctrl.last
    assert (m.t, m.speed, m.seq, m.preview) == (1.25, 19.5, s64 % 256, None)
    np.testing.assert_array_equal(m.x, x)


def test_a_solve_with_a_wrong_shape_is_an_error():
    ctrl = SimpleNamespace(command=lambda meas: np.zeros(3))
    assert solve_one(ctrl, None, Injection(), 0, 0.0, 0.0, 0.0, [0.0] * N_STATES)[3] == ERROR


def test_the_real_time_set_up_goes_through_controller_realtime(monkeypatch):
    from controller import realtime

    calls = []
    monkeypatch.setattr(realtime, "set_affinity", lambda cpus: calls.append(("cpu", cpus)))
    monkeypatch.setattr(realtime, "set_fifo", lambda p: calls.append(("fifo", p)))
    apply_realtime(WorkerSpec())
    assert calls == []
    apply_realtime(WorkerSpec(cpu_affinity=(1,), sched_priority=49))
    assert calls == [("cpu", (1,)), ("fifo", 49)]


@pytest.mark.parametrize("name", ["mpc-daqp", "mpc"])
def test_the_solver_process_designs_the_mpc_for_the_daemons_actuation_delay(name):
    """The MPC family predicts over timing.actuation_delay (WorkerSpec.actuation_delay), so its
    design timing agrees with the daemon's whatever the delay; a baseline ignores it; without
    one the preset's tau_c (dbc/timing.py)."""
    from controller.daemon.worker.solver import build_controller
    from dbc.timing import ACTUATION_DELAY

    for delay in (0.005, 0.0025):
        ctrl = build_controller(WorkerSpec(controller=name, actuation_delay=delay))
        assert controller_timing(ctrl) == {"ts": 0.005, "tau_c": delay}
    assert controller_timing(build_controller(WorkerSpec(controller=name))) == \
        {"ts": 0.005, "tau_c": ACTUATION_DELAY}
    sky = build_controller(WorkerSpec(controller="skyhook", actuation_delay=0.005))
    assert controller_timing(sky) == {}
