"""Estimated states for the offline closed loop: plant -> sensors -> Kalman filter -> controller.

``EstimatedStateSource`` implements the state-source hooks of hil.offline.run_closed_loop
(``state_source=``): at every plant integration point it feeds the true sensor quantities
(plant/sensors) into the sensors' low-pass, at every control instant it takes one frame of
readings (noise, bias, quantisation, hold, from its seed), runs one cycle of the daemon's estimator
(controller/estimation/online.py: OnlineEstimator, the Kalman filter K.3 and the kinematic
front end) with the command that acted since the last instant, and hands the controller a
Measurement whose x is the estimate (its speed the speed reading). Before the first command
acts the damper follows its fail-safe law, -failsafe_coefficient * v, which the filter takes at
its estimated v.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

from controller.design_model import DesignModel, build_design_model
from controller.estimation.kalman import KalmanDesign
from controller.estimation.model import EstimatorSettings
from controller.estimation.online import OnlineEstimator, make_estimator
from plant.excitation import Excitation
from plant.params import TruckParams
from plant.sensors.model import SPEED, SensorStream, SignalRows, true_signals
from plant.sensors.params import SensorParams, load_sensors
from plant.state import DEFL_RATE, Measurement
from plant.truck import TruckPlant


class EstimatedStateSource:
    """The controller sees the Kalman estimate instead of the plant's 22 true states.

    Args:
        design: the design model's TruckParams (default: the plant's, ``params``).
        sensors: SensorParams (default plant/params/sensors.yaml).
        seed: of the sensor noise and biases.
        settings: the estimator's (default: ``make_estimator``'s).
    """

    def __init__(self, params: TruckParams, *, design: TruckParams | None = None,
                 sensors: SensorParams | None = None, seed: int = 0,
                 settings: EstimatorSettings | None = None) -> None:
        self.sensor_params = sensors or load_sensors()
        self.model: DesignModel = build_design_model(design or params)
        self.estimator: OnlineEstimator
        self.estimator, self.sensors = make_estimator(design or params, self.sensor_params,
                                                      settings)
        self.kalman_design: KalmanDesign = self.estimator.design
        self.seed = int(seed)
        self._c_fs = (design or params).dampers.failsafe_coefficient

    # -- hooks of hil.offline.run_closed_loop --------------------------------------------------
    def start(self, plant: TruckPlant, excitation: Excitation, h: float, n_ctrl: int,
              n_delay: int) -> None:
        """A new run (``StateSource.start``): reset the estimator and the logs.

        Args:
            h: s, plant step between ``sample`` calls.
            n_ctrl, n_delay: control period and actuation delay in excitation samples.

        Raises:
            ValueError: the control period is not the filter's dt.
        """
        dt_ctrl = n_ctrl * excitation.dt
        if abs(dt_ctrl - self.kalman_design.dt) > 1e-9:
            raise ValueError(f"estimated states need dt_ctrl = {self.kalman_design.dt:g} s (got "
                             f"{dt_ctrl:g})")
        self.plant = plant
        self.rows = plant.excitation_rows(excitation)
        self.signal_rows = SignalRows.build(plant)
        self.stream = SensorStream(self.sensors, h, self.seed)
        self.estimator.reset()
        self.n_ctrl = n_ctrl
        # commands by the instant they start to act; None = fail-safe
        self._acting: deque[tuple[int, np.ndarray | None]] = deque()
        self._u: np.ndarray | None = None
        self._delay = n_delay
        self.log_t: list[float] = []
        self.log_true: list[np.ndarray] = []
        self.log_est: list[np.ndarray] = []
        self.log_read: list[np.ndarray] = []

    def sample(self, k: int, s: np.ndarray) -> None:
        """Feed the true sensor quantities of plant state ``s`` at sample k (every integration
        point) into the sensors' low-pass."""
        self.stream.push(true_signals(self.plant, s[None], self.rows[k][None],
                                      self.signal_rows)[0])

    def measure(self, k: int, meas: Measurement) -> Measurement:
        """One frame of readings through the estimator at control instant (sample) k.

        Args:
            meas: the true Measurement (its t and seq are kept).

        Returns:
            The Measurement the controller gets: x the (22,) estimate, speed the reading, m/s.
        """
        y = self.stream.read()
        u = self._acting_over(k - self.n_ctrl)
        x_hat = self.estimator.update(y, u).copy()
        self.log_t.append(meas.t)
        self.log_true.append(meas.x.copy())
        self.log_est.append(x_hat)
        self.log_read.append(y)
        return Measurement(t=meas.t, x=x_hat, speed=float(y[SPEED]), seq=meas.seq)

    def commanded(self, k: int, cmd: np.ndarray | None) -> None:
        """The controller answered at instant k with ``cmd`` (4,) N (None or non-finite: the
        fail-safe law); the command acts from sample k + n_delay."""
        ok = cmd is not None and bool(np.all(np.isfinite(cmd)))
        self._acting.append((k + self._delay, np.array(cmd, float) if ok else None))

    def extra(self) -> dict[str, Any]:
        """Arrays for Trajectory.extra at the m control instants.

        Returns:
            ``estimate_t`` (m,) s, ``estimate_x`` and ``estimate_true_x`` (m, 22),
            ``sensor_readings`` (m, 16) SI, ``estimate_seed`` (0-d).
        """
        return {"estimate_t": np.asarray(self.log_t), "estimate_x": np.asarray(self.log_est),
                "estimate_true_x": np.asarray(self.log_true),
                "sensor_readings": np.asarray(self.log_read),
                "estimate_seed": np.asarray(self.seed)}

    # -- internals -----------------------------------------------------------------------------
    def _acting_over(self, k0: int) -> np.ndarray:
        """Mean force (N) over [t_k0, t_k0 + Ts): the commands acting in it weighted by how
        long each acts (a delay inside the period splits the cycle between two; the filter's
        input is held over the cycle, so the mean is its first-order exact value)."""
        end = k0 + self.n_ctrl
        u = self._acting_command(k0)
        if not self._acting or self._acting[0][0] >= end:
            return u
        acc, t = np.zeros(4), k0
        while self._acting and self._acting[0][0] < end:
            t1 = self._acting[0][0]
            acc += (t1 - t) * u
            u, t = self._acting_command(t1), t1
        return (acc + (end - t) * u) / self.n_ctrl

    def _acting_command(self, k: int) -> np.ndarray:
        """Command acting over [t_k, t_k + Ts) (N); fail-safe law at the estimated velocity."""
        while self._acting and self._acting[0][0] <= k:
            self._u = self._acting.popleft()[1]
        if self._u is None:
            return -self._c_fs * self.estimator.x[DEFL_RATE]
        return self._u
