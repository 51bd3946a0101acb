"""Offline closed loop: the truck plant with a Python controller sampled every dt_ctrl.

Timing (thesis Eq. 3.1 and Fig. 3.1): the controller sees the measured state x_i at t_i (every
dt_ctrl), and the command it returns acts from t_i + tau_c, held (zero-order) until the next
command takes over. Before the first command acts, and whenever a command is not valid
(non-finite entries), the semi-active damper uses its fail-safe law (plant/damper.py). The
damper's lag and its passivity saturation are inside the plant, so offline and HIL runs see the
same actuator. dt_ctrl and tau_c must be whole multiples of the RK4 step, two excitation
samples (the default grid PLANT_DT = 1/800 s: 2.5 ms), or else of one sample: then the plant
integrates with one sample per RK4 step (``TruckPlant.simulate(sub=1)``).

``state_source`` (optional, default None = the controller sees the plant's true 22 states):
an object with the hooks of ``StateSource``, e.g. controller.estimation.source.
EstimatedStateSource (sensors and a Kalman filter; docs/estimation.md).
"""

from __future__ import annotations

import time
from collections import deque
from typing import Any, Protocol

import numpy as np

from controller.base import Controller, actuator_of
from dbc.timing import ACTUATION_DELAY, CYCLE
from plant.excitation import Excitation
from plant.params import TruckParams
from plant.preview import PreviewParams, PreviewSensor, sensor_for
from plant.state import Measurement
from plant.trajectory import Trajectory
from plant.truck import DT, STEP_MAX, TruckPlant

PLANT_DT = DT  # s, the grid the load cases should be built on (800 Hz; RK4 step 2 * DT)


class StateSource(Protocol):
    """What the controller sees instead of the true state (hooks called by run_closed_loop)."""

    def start(self, plant: TruckPlant, excitation: Excitation, h: float, n_ctrl: int,
              n_delay: int) -> None: ...

    def sample(self, k: int, s: np.ndarray) -> None: ...

    def measure(self, k: int, meas: Measurement) -> Measurement: ...

    def commanded(self, k: int, cmd: np.ndarray | None) -> None: ...

    def extra(self) -> dict[str, Any]: ...


def _steps(value: float, dt: float, what: str) -> int:
    n = int(round(value / dt))
    if value < 0 or abs(n * dt - value) > 1e-9 * max(1.0, value):
        raise ValueError(f"{what} = {value:g} s is not a whole multiple of the plant step "
                         f"{dt:g} s")
    return n


def run_closed_loop(params: TruckParams, excitation: Excitation, controller: Controller | None,
                    *, dampers: str | None = None, dt_ctrl: float = CYCLE,
                    tau_c: float = ACTUATION_DELAY, seed: int | None = None,
                    state_source: StateSource | None = None,
                    preview: PreviewSensor | PreviewParams | None = None) -> Trajectory:
    """Simulate one load case with ``controller`` in the loop and return the Trajectory.

    dampers='passive' is the passive reference truck (controller ignored, may be None);
    None (default) picks the damper the controller declares (controller.base.actuator_of):
    'active' (the ideal force actuator, offline only) or 'semi-active'; an explicit
    'semi-active' or 'active' overrides it.
    seed: forwarded to controllers that define ``seed(int)`` (stochastic ones); the plant is
    deterministic. Controller wall time per call is in extra['controller_time_s'].
    state_source: the controller gets ``state_source.measure(k, true_measurement)``; its
    ``extra()`` is added to the Trajectory's extra (semi-active runs only).
    preview: a road preview sensor (plant/preview.py; settings are put on this excitation):
    every Measurement gets ``preview.latest(t)``, the newest profile delivered by its time t.
    """
    if dampers is None:
        if controller is None:
            raise ValueError("run_closed_loop needs a controller (or dampers='passive')")
        dampers = actuator_of(controller)
    plant = TruckPlant(params, dampers)
    dt = excitation.dt
    sub = 2 if 2 * dt <= STEP_MAX * (1 + 1e-9) else 1
    if dampers == "passive":  # no controller timing to honour
        raw = plant.simulate(excitation, sub=sub)
        return plant.trajectory(excitation, raw, controller="passive",
                                extra={"controller_time_s": np.zeros(0),
                                       "controller_t": np.zeros(0)})
    if controller is None:
        raise ValueError(f"dampers={dampers!r} needs a controller (or use dampers='passive')")
    sub, n_ctrl, n_delay = control_grid(dt, dt_ctrl, tau_c)
    controller.reset()
    seeder = getattr(controller, "seed", None)
    if seed is not None and callable(seeder):
        seeder(seed)
    if state_source is not None:
        state_source.start(plant, excitation, sub * dt, n_ctrl, n_delay)
    if preview is None:  # the preview sensor the controller expects (None: none)
        preview = getattr(controller, "preview_sensor", None)
    hook = _ControlHook(plant, excitation, controller, n_ctrl, n_delay, state_source,
                        sensor_for(preview, excitation))
    raw = plant.simulate(excitation, hook=hook, sub=sub)
    extra: dict[str, Any] = {"controller_time_s": np.asarray(hook.times),
                             "controller_t": np.asarray(hook.t_cmd)}
    if seed is not None:
        extra["seed"] = np.asarray(seed)
    if state_source is not None:
        extra.update(state_source.extra())
    return plant.trajectory(excitation, raw, controller=getattr(controller, "name", "none"),
                            extra=extra)


def control_grid(dt: float, dt_ctrl: float, tau_c: float) -> tuple[int, int, int]:
    """(samples per RK4 step, samples per control period, samples of command delay) for an
    excitation of step ``dt`` s: two samples per RK4 step when the timing allows it (the
    period and delay whole numbers of RK4 steps, plant/truck.py), else one."""
    try:
        if 2 * dt > STEP_MAX * (1 + 1e-9):
            raise ValueError("two samples per RK4 step would exceed STEP_MAX")
        sub = 2
        n_ctrl = 2 * _steps(dt_ctrl, 2 * dt, "dt_ctrl")
        n_delay = 2 * _steps(tau_c, 2 * dt, "tau_c")
    except ValueError:
        sub = 1
        n_ctrl = _steps(dt_ctrl, dt, "dt_ctrl")
        n_delay = _steps(tau_c, dt, "tau_c")
    if n_ctrl < 1:
        raise ValueError(f"dt_ctrl = {dt_ctrl:g} s must be at least the plant step {dt:g} s")
    return sub, n_ctrl, n_delay


class _ControlHook:
    """The plant's hook of a closed-loop run: every ``n_ctrl`` samples the controller gets the
    measurement (through the state source and with the preview, when given) and its command
    acts ``n_delay`` samples later; the controller's wall time per call is kept (s)."""

    def __init__(self, plant: TruckPlant, excitation: Excitation, controller: Controller,
                 n_ctrl: int, n_delay: int, state_source: StateSource | None,
                 sensor: Any) -> None:
        self.plant, self.controller = plant, controller
        self.t, self.speed = excitation.t, excitation.speed
        self.n_ctrl, self.n_delay = n_ctrl, n_delay
        self.state_source, self.sensor = state_source, sensor
        self.pending: deque[tuple[int, np.ndarray | None]] = deque()
        self.seq = 0
        self.times: list[float] = []
        self.t_cmd: list[float] = []

    def __call__(self, k: int, s: np.ndarray) -> None:
        src = self.state_source
        if src is not None:
            src.sample(k, s)
        if k % self.n_ctrl == 0:
            self._command(k, s)
        pending = self.pending
        while pending and pending[0][0] <= k:
            self.plant.set_command(pending.popleft()[1])

    def _command(self, k: int, s: np.ndarray) -> None:
        tk = float(self.t[k])
        meas = self.plant.measure(s, t=tk, speed=float(self.speed[k]), seq=self.seq)
        src = self.state_source
        if src is not None:
            meas = src.measure(k, meas)
        if self.sensor is not None:
            meas.preview = self.sensor.latest(tk)
        self.seq += 1
        t0 = time.perf_counter()
        cmd = self.controller.command(meas)
        self.times.append(time.perf_counter() - t0)
        self.t_cmd.append(tk)
        self.pending.append((k + self.n_delay, None if cmd is None else np.asarray(cmd, float)))
        if src is not None:
            src.commanded(k, None if cmd is None else self.pending[-1][1])
