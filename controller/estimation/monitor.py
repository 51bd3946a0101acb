"""Sensor monitor: which sensor of the production set (plant/params/sensors.yaml) is faulty.

Every reading frame (one per control cycle) is judged per channel, with the sensor set's own
figures (plant/sensors/model.py SensorModel) and the estimator's innovation
(controller/estimation/online.py):

    dropout       the reading is missing: NaN (the wire's "not available"/"error" code)
    range         beyond the sensor's range (more than half a resolution step outside), or
                  held at a range rail for ``rail_frames`` frames (a saturated sensor); a
                  rail that is a physical rest value (speed 0 m/s) is not a fault
    stuck         the same value for ``stuck_samples`` of the channel's own samples, where
                  the sensor's noise must move a healthy quantised reading (noise rms >=
                  ``stuck_noise_ratio`` resolution) and the reading is not at a rail
    implausible   a step between two frames larger than the signal can make (heights:
                  height_rate_max frame_period plus 8 noise rms and one step, M.1); an
                  innovation beyond its group's limit in std (M.2a); the
                  normalised innovation squared, low-passed over ``nis_tau`` (M.2), above
                  its group's limit; or a vertical accelerometer (axle, chassis, cab z) whose
                  reading, low-passed twice over ``gravity_tau``, is not g within
                  ``gravity_tolerance`` (M.3: a vehicle on the road does not accelerate
                  vertically on average, so every vertical specific force averages g; this
                  catches an offset, a gain or a sign error that the model cannot judge)

    |r_k - r_{k-1}| > v_max T + 8 sqrt(2) sigma + q                                     (M.1)
    |e_k| / s > innovation_limit                                                      (M.2a)
    m_k = m_{k-1} + (T / nis_tau) ((e_k / s)^2 - m_{k-1}),  fault if m_k > limit          (M.2)
    b_k = b_{k-1} + (T / tau_g) (r_k - b_{k-1}),  a_k = a_{k-1} + (T / tau_g) (b_k - a_{k-1}),
    fault if |a_k - g| > gravity_tolerance                                             (M.3)

(e_k the innovation of the channel, s its steady-state std, g = 9.81 m/s^2.) The innovation
limits differ by group: the heights' model is good (healthy runs of every load case stay below
6 std and a low-passed NIS of 8: a height step of 2 cm is caught at once), the accelerometers'
is not (the 11-DoF model misses the plant's braking pitch and frame
modes: healthy runs reach about 110), so their innovation test only catches gross faults and
M.3 does the fine work. M.3 is two first-order stages because the low-passed specific force
minus g is the low-passed derivative of the sensor's vertical velocity v: one stage lets it
reach 2 max|v| / tau_g, two stages 2 max|v| / (e tau_g). Healthy runs of every load case
stay below 0.6 m/s^2 (the worst: the rear axle on the double bump); the tolerance is 1.5.
A fault stands while its condition does; the daemon falls back to passive on any
(controller/daemon/wire.py). The check is a few vector operations on arrays of 16.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from controller.estimation.model import KF_CHANNELS
from plant.sensors.model import (
    AXLE_ACC,
    CAB_Z,
    CHANNELS,
    CHASSIS_ACC,
    HEIGHT,
    N_CHANNELS,
    SPEED,
    SensorModel,
)

G = 9.81  # m/s^2, the specific force of a vertical accelerometer at rest

DROPOUT, RANGE, STUCK, IMPLAUSIBLE = "dropout", "range", "stuck", "implausible"
SENSOR_FAULT_KINDS: tuple[str, ...] = (DROPOUT, RANGE, STUCK, IMPLAUSIBLE)


@dataclass(frozen=True)
class MonitorSettings:
    """Thresholds of the sensor monitor (counts in frames or own samples, SI otherwise)."""

    rail_frames: int = 20  # frames at a range rail before it is a fault (0.1 s at 5 ms)
    stuck_samples: int = 20  # own samples without change (0.1 s for a 200 Hz sensor)
    stuck_noise_ratio: float = 0.5  # stuck test only where noise rms >= this x resolution
    height_rate_max: float = 6.0  # m/s (M.1; the double bump at 70 km/h reaches 4.7)
    nis_tau: float = 0.1  # s, low-pass of the normalised innovation squared (M.2)
    innovation_limit_height: float = 12.0  # std, one frame (M.2a; healthy: below 6)
    innovation_limit_accel: float = 40.0  # std (healthy: below 16)
    nis_limit_height: float = 25.0  # 5 std sustained over nis_tau
    nis_limit_accel: float = 400.0  # 20 std: gross faults only (see the module docstring)
    gravity_tau: float = 2.0  # s, each of the two low-pass stages of M.3
    gravity_tolerance: float = 1.5  # m/s^2 (healthy runs of every load case: below 0.6)

    def __post_init__(self) -> None:
        for name in ("rail_frames", "stuck_samples"):
            if getattr(self, name) < 2:
                raise ValueError(f"MonitorSettings.{name} must be >= 2")
        for name in ("stuck_noise_ratio", "height_rate_max", "innovation_limit_height",
                     "innovation_limit_accel", "nis_tau", "nis_limit_height",
                     "nis_limit_accel", "gravity_tau", "gravity_tolerance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"MonitorSettings.{name} must be > 0, got {v!r}")


class SensorMonitor:
    """``check(readings, innovation, innovation_std)`` -> the (channel, kind) faults now."""

    def __init__(self, sensors: SensorModel, settings: MonitorSettings | None = None) -> None:
        s = settings or MonitorSettings()
        self.settings = s
        T = sensors.frame_period
        q = sensors.resolution
        self._lo = sensors.range_min - 0.5 * q
        self._hi = sensors.range_max + 0.5 * q
        self._rail_lo = sensors.range_min + 0.5 * q
        self._rail_hi = sensors.range_max - 0.5 * q
        self._rail_lo_ok = np.zeros(N_CHANNELS, dtype=bool)
        self._rail_lo_ok[SPEED] = sensors.range_min[SPEED] <= 0.0  # standing still
        self._stuck_applies = sensors.noise_rms >= s.stuck_noise_ratio * q
        self._stuck_frames = s.stuck_samples * np.asarray(sensors.hold, dtype=int)
        jump = np.full(N_CHANNELS, np.inf)
        jump[HEIGHT] = (s.height_rate_max * T + 8.0 * np.sqrt(2.0) * sensors.noise_rms[HEIGHT]
                        + q[HEIGHT])
        self._jump = jump
        self._kf = np.array(KF_CHANNELS)
        self._alpha = min(1.0, T / s.nis_tau)
        self.nis = np.zeros(len(KF_CHANNELS))
        limit = np.full(N_CHANNELS, s.nis_limit_accel)
        limit[HEIGHT] = s.nis_limit_height
        self._nis_limit = limit[self._kf]
        zl = np.full(N_CHANNELS, s.innovation_limit_accel)
        zl[HEIGHT] = s.innovation_limit_height
        self._z_limit = zl[self._kf]
        vertical = np.zeros(N_CHANNELS, dtype=bool)
        vertical[AXLE_ACC] = vertical[CHASSIS_ACC] = vertical[CAB_Z] = True
        self._vertical = vertical
        self._beta = min(1.0, T / s.gravity_tau)
        self.gravity = np.where(vertical, G, 0.0)  # M.3 output a_k per channel, m/s^2
        self._g1 = self.gravity.copy()  # M.3 first stage b_k
        self._prev = np.full(N_CHANNELS, np.nan)
        self._same = np.zeros(N_CHANNELS, dtype=int)
        self._rail = np.zeros(N_CHANNELS, dtype=int)
        self._w = np.empty(N_CHANNELS)
        self._m = np.zeros(N_CHANNELS, dtype=bool)
        self.counts: dict[tuple[str, str], int] = {}

    def reset(self) -> None:
        """Forget the frames seen: NIS 0, M.3 back at g, no stuck or rail run (counts kept)."""
        self.nis[:] = 0.0
        self.gravity[:] = np.where(self._vertical, G, 0.0)
        self._g1[:] = self.gravity
        self._prev[:] = np.nan
        self._same[:] = 0
        self._rail[:] = 0

    def usable(self, readings: np.ndarray, out: np.ndarray) -> np.ndarray:
        """The readings the estimator may use: NaN where a reading is beyond its sensor's range
        or on a rail that is a fault (a clipped accelerometer integrates to a wrong velocity;
        a NaN reading stands on the prediction).

        Args:
            readings: (16,) CHANNELS order, SI.
            out: (16,) buffer for the result.

        Returns:
            ``out``.
        """
        with np.errstate(invalid="ignore"):
            bad = (readings < self._rail_lo) & ~self._rail_lo_ok
            bad |= readings > self._rail_hi
        np.copyto(out, readings)
        out[bad] = np.nan
        return out

    def check(self, readings: np.ndarray, innovation: np.ndarray,
              innovation_std: np.ndarray) -> list[tuple[str, str]]:
        """Judge one frame by the rules of the module docstring (M.1-M.3) and count its faults.

        Args:
            readings: (16,) CHANNELS order, SI (NaN: missing).
            innovation, innovation_std: (15,) SI, the estimator's innovation and its
                steady-state std in the KF channels (controller/estimation/model.py).

        Returns:
            The faults standing now as (channel name, kind), in CHANNELS order.
        """
        r = readings
        missing = ~np.isfinite(r)
        with np.errstate(invalid="ignore"):
            beyond = (r < self._lo) | (r > self._hi)
            low, high = r <= self._rail_lo, r >= self._rail_hi
            at_rail = (low & ~self._rail_lo_ok) | high  # a rail that is a fault
            same = (r == self._prev) & ~low & ~high
            np.subtract(r, self._prev, out=self._w)
            np.abs(self._w, out=self._w)
            jumped = self._w > self._jump
        self._rail = np.where(at_rail, self._rail + 1, 0)
        self._same = np.where(same, self._same + 1, 0)
        self._prev[:] = r
        z = innovation / innovation_std
        self.nis += self._alpha * (z * z - self.nis)
        self._m[:] = False
        self._m[self._kf] = (self.nis > self._nis_limit) | (np.abs(z) > self._z_limit)
        good = self._vertical & ~missing & ~beyond & ~at_rail  # M.3 on usable readings only
        self._g1[good] += self._beta * (r[good] - self._g1[good])
        self.gravity[good] += self._beta * (self._g1[good] - self.gravity[good])
        self._m |= self._vertical & (np.abs(self.gravity - G) > self.settings.gravity_tolerance)
        stuck = self._stuck_applies & (self._same >= self._stuck_frames - 1)
        out: list[tuple[str, str]] = []
        if not (missing.any() or beyond.any() or self._m.any() or jumped.any()
                or stuck.any() or (self._rail >= self.settings.rail_frames).any()):
            return out
        rail = self._rail >= self.settings.rail_frames
        for i in range(N_CHANNELS):
            kind = (DROPOUT if missing[i] else RANGE if beyond[i] or rail[i]
                    else STUCK if stuck[i] else IMPLAUSIBLE if jumped[i] or self._m[i]
                    else "")
            if kind:
                key = (CHANNELS[i], kind)
                self.counts[key] = self.counts.get(key, 0) + 1
                out.append(key)
        return out
