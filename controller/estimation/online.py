"""The estimator as the daemon runs it: one reading frame in, the 22 design states out.

``OnlineEstimator`` runs K.3 (controller/estimation/kalman.py) split into its predict and
correct halves so that the innovation is at hand for the sensor monitor
(controller/estimation/monitor.py):

    z-  = Ad z + Bd u_prev                       predict with the command acting since the
                                                 last frame (N)
    e   = y - offset - C z-                      innovation, (15,) in the KF channels
    z   = z- + K e                               correct                               (K.3)

equal to K.3's z = F z + H u + K (y - offset) (F = (I - K C) Ad, H = (I - K C) Bd). A channel
whose reading is missing (NaN: the wire's "not available" code, a dropped frame) gets e = 0
(the prediction stands in for it) and is reported by the monitor. Innovation standard
deviations come from the steady-state prior covariance: S = C P- C^T + R.

With a kinematic front end (controller/estimation/kinematic.py, the default of
``make_estimator``) the damper velocities, the axles' heave and roll, the frame twist and
their rates come from the front end (integrated accelerometers and the height sensors, F.1-F.6)
and the Kalman filter gives the rest; the innovation stays the Kalman filter's. A missing
reading holds its last valid value in the front end. Every array is preallocated: one cycle is
eight matrix-vector products.
"""

from __future__ import annotations

import numpy as np

from controller.design_model import build_design_model
from controller.estimation.kalman import KalmanDesign, design_kalman
from controller.estimation.kinematic import REPLACED, KinematicFrontEnd
from controller.estimation.model import I_X, KF_CHANNELS, EstimatorSettings, sensor_rows
from plant.params import TruckParams
from plant.sensors.model import CHANNELS, SPEED, SensorModel
from plant.sensors.params import SensorParams, load_sensors


class OnlineEstimator:
    """Readings (16,) in plant.sensors.model.CHANNELS order, SI -> estimate ``x`` (22,)."""

    def __init__(self, design: KalmanDesign, front_end: KinematicFrontEnd | None = None,
                 rest: np.ndarray | None = None) -> None:
        """Preallocate one cycle's buffers.

        Args:
            design: the Kalman filter (K.1-K.3).
            front_end: the kinematic front end (None: the filter alone).
            rest: (16,) SI, the readings at rest, held for a channel missing from the start
                (default: zero heights, g on the vertical accelerometers, from design.offset).
        """
        self.design = design
        self.front_end = front_end
        self._Ad = np.ascontiguousarray(design.Ad)
        self._Bd = np.ascontiguousarray(design.Bd)
        self._C = np.ascontiguousarray(design.C)
        self._K = np.ascontiguousarray(design.K)
        self._off = design.offset.copy()
        self._ch = np.array(KF_CHANNELS)
        S = design.C @ design.P_prior @ design.C.T + design.R
        self.innovation_std = np.sqrt(np.diag(S))  # (15,) SI
        self.channels: tuple[str, ...] = tuple(CHANNELS[i] for i in KF_CHANNELS)
        n, p = design.F.shape[0], design.K.shape[1]
        self.z = np.zeros(n)
        self.innovation = np.zeros(p)
        self._zp = np.empty(n)
        self._b = np.empty(n)
        self._y = np.empty(p)
        self._x = np.zeros(len(design.state_names) - 8)
        self._rep = np.array(REPLACED)
        if rest is None:
            rest = np.zeros(len(CHANNELS))
            rest[self._ch] = design.offset
        self._rest = np.asarray(rest, dtype=float).copy()
        self._held = self._rest.copy()
        self._bad = np.zeros(len(CHANNELS), dtype=bool)
        self._started = False

    @property
    def x(self) -> np.ndarray:
        """(22,) view of the estimate in plant.state.STATE_NAMES order, SI."""
        return self._x

    def reset(self, z0: np.ndarray | None = None) -> None:
        """Start again from z0 (30,) SI (default: static equilibrium).

        The first frame after a reset is taken as a correction of the equilibrium, without a
        predict step (and starts the front end at its steady state).
        """
        self.z[:] = 0.0 if z0 is None else z0
        self._x[:] = self.z[I_X]
        self.innovation[:] = 0.0
        self._held[:] = self._rest
        if self.front_end is not None:
            self.front_end.reset()
        self._started = False

    def update(self, readings: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One cycle: predict, innovation, correct (K.3), then any front end (F.1-F.6).

        Args:
            readings: (16,) CHANNELS order, SI (NaN: missing).
            u_prev: (4,) N, FL FR RL RR, the command acting since the previous frame.

        Returns:
            (22,) state estimate, STATE_NAMES order, SI (a view: copy to keep).
        """
        np.take(readings, self._ch, out=self._y)
        self._y -= self._off
        if self._started:
            np.dot(self._Ad, self.z, out=self._zp)
            np.dot(self._Bd, u_prev, out=self._b)
            self._zp += self._b
        else:
            self._zp[:] = self.z
            self._started = True
        np.dot(self._C, self._zp, out=self.innovation)
        np.subtract(self._y, self.innovation, out=self.innovation)
        np.nan_to_num(self.innovation, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
        np.dot(self._K, self.innovation, out=self._b)
        np.add(self._zp, self._b, out=self.z)
        self._x[:] = self.z[I_X]
        if self.front_end is not None:
            np.isnan(readings, out=self._bad)
            np.logical_not(self._bad, out=self._bad)
            np.copyto(self._held, readings, where=self._bad)
            self._x[self._rep] = self.front_end.update(self._held)
        return self._x

    def tables(self) -> dict[str, np.ndarray]:
        """What one ``update`` runs, as data, for the generated C
        (controller/codegen/export.py ``export_estimator``).

        Returns:
            Copies by name: ``channels`` (15,) and ``offset`` (15,) the KF channel selection
            and gravity offset; ``Ad``, ``Bd``, ``C``, ``K`` the Kalman maps; ``rest`` (16,)
            the readings held at a reset; ``innovation_std`` (15,); with the front end its
            maps ``M0`` (first frame), ``Af``, ``Bf``, ``Cf``, ``Df`` and ``replaced`` (12,),
            the 22-state entries it sets. x is z's first 22 entries (I_X).
        """
        t = {"channels": self._ch.copy(), "offset": self._off.copy(), "Ad": self._Ad.copy(),
             "Bd": self._Bd.copy(), "C": self._C.copy(), "K": self._K.copy(),
             "rest": self._rest.copy(), "innovation_std": self.innovation_std.copy()}
        if self.front_end is not None:
            fe = self.front_end
            t.update(M0=fe.M0.copy(), Af=fe.Af.copy(), Bf=fe.Bf.copy(), Cf=fe.Cf.copy(),
                     Df=fe.Df.copy(), replaced=self._rep.copy())
        return t

    @staticmethod
    def speed(readings: np.ndarray) -> float:
        """The speed channel of ``readings`` (16,), m/s (passed through, not filtered)."""
        return float(readings[SPEED])


def make_estimator(params: TruckParams, sensors: SensorParams | None = None,
                   settings: EstimatorSettings | None = None) -> tuple[OnlineEstimator,
                                                                       SensorModel]:
    """The daemon's estimator for the design model of ``params`` and a sensor set.

    Args:
        sensors: default plant/params/sensors.yaml.
        settings: default ``EstimatorSettings`` at the sensors' frame period (with the
            kinematic front end, ``EstimatorSettings.front_end``).

    Returns:
        (the estimator, the SensorModel of the sensor set).
    """
    sp = sensors or load_sensors()
    sm = SensorModel.from_params(sp)
    s = settings or EstimatorSettings(dt=sm.frame_period)
    model = build_design_model(params)
    fe = None if s.front_end is None else KinematicFrontEnd(model, sm, s.front_end)
    rest = sensor_rows(model).offset
    return OnlineEstimator(design_kalman(model, sm, s), fe, rest), sm
