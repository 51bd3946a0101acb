"""Sensor model: from the plant's state to what a truck's sensors deliver (issue 20).

Channels (CHANNELS order), each with its group's SensorSpec (plant/sensors/params.py):

    height_fl..rr       suspension deflection at the damper, m (plant/state.py convention)
    axle_acc_fl..rr     specific force along z on the axle at each damper, m/s^2:
                        f_z = J_z q'' + g - phi_axle a_y                                 (S.0)
    chassis_acc_fl..rr  specific force along chassis z above each damper, m/s^2:
                        f_z = J_z q'' + g + theta_t a_x - phi a_y                      (S.1)
                        (J_z the chassis point's vertical Jacobian; the last two terms are the
                        tilted axis seeing the vehicle's horizontal accelerations, small angles)
    cab_acc_x/y/z       specific force at the cab b-pillar, cab axes, m/s^2:
                        f = a_cab + g (-theta_c, phi_c, 1)                              (S.2)
                        (a_cab = Trajectory.cab_acc, gravity removed; R^T (0, 0, g) to first
                        order in the cab angles, the plant's own small-angle rotation)
    speed               wheel-based vehicle speed, m/s

Reading of one channel at frame k (t_k = k * frame_period):

    s(t)  = first-order low-pass of the true signal x(t), corner f_c = bandwidth        (S.3)
            s' = (x - s) / tau, tau = 1 / (2 pi f_c); discretised exactly for x linear
            between samples (first-order hold): s_{j+1} = a s_j + b0 x_j + b1 x_{j+1},
            a = exp(-h / tau), b1 = 1 - tau (1 - a) / h, b0 = tau (1 - a) / h - a
    r_k   = clip(q * round((s(t_k) + b + n_k) / q), range_min, range_max)             (S.4)
            b: bias, uniform in [-bias_max, bias_max], drawn once per run from the seed;
            n_k ~ N(0, sigma^2), sigma = noise_density sqrt(pi/2 f_c) (noise-equivalent
            bandwidth of the low-pass), independent between frames; q = resolution
    held  = r at the channel's last own sample: a channel with sample period P frames reports
            r_{P floor(k / P)}                                                           (S.5)

Random numbers: one numpy Generator per run, default_rng(seed): first the biases (uniform,
CHANNELS order), then the standard normals of frame 0, 1, 2, ... (one row of all channels per
frame, drawn also for held frames), so a whole-run call and a frame-by-frame stream give the
same readings.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.signal

from plant.sensors.params import SensorParams, SensorSpec
from plant.truck import ND, NQ, ROW_ACCEL, ROW_SPEED, TruckPlant
from plant.truck_model import I_

CHANNELS: tuple[str, ...] = (
    "height_fl", "height_fr", "height_rl", "height_rr",
    "axle_acc_fl", "axle_acc_fr", "axle_acc_rl", "axle_acc_rr",
    "chassis_acc_fl", "chassis_acc_fr", "chassis_acc_rl", "chassis_acc_rr",
    "cab_acc_x", "cab_acc_y", "cab_acc_z", "speed",
)
CHANNEL_UNITS: tuple[str, ...] = ("m",) * 4 + ("m/s^2",) * 11 + ("m/s",)
N_CHANNELS = len(CHANNELS)  # 16
HEIGHT = slice(0, 4)
AXLE_ACC = slice(4, 8)
CHASSIS_ACC = slice(8, 12)
CAB_ACC = slice(12, 15)
CAB_X, CAB_Y, CAB_Z = 12, 13, 14
SPEED = 15
_GROUP_OF = ("height",) * 4 + ("axle_accelerometer",) * 4 + ("chassis_accelerometer",) * 4 \
    + ("cab_accelerometer",) * 3 + ("speed",)


@dataclass(frozen=True)
class SensorModel:
    """Per-channel arrays (N_CHANNELS,) of the sensor set, SI units; frame_period in s."""

    frame_period: float
    range_min: np.ndarray
    range_max: np.ndarray
    resolution: np.ndarray
    noise_rms: np.ndarray
    bias_max: np.ndarray
    time_constant: np.ndarray  # s
    hold: np.ndarray  # int, frames per own sample (S.5)

    @classmethod
    def from_params(cls, sp: SensorParams) -> SensorModel:
        """Per-channel arrays from the sensor groups of ``sp`` (hold: frames per own sample)."""
        specs: list[SensorSpec] = [getattr(sp, g) for g in _GROUP_OF]

        def arr(attr: str) -> np.ndarray:
            """(N_CHANNELS,) SensorSpec attribute attr of every channel."""
            return np.array([getattr(s, attr) for s in specs], dtype=float)

        hold = np.array([int(round(1.0 / (s.sample_rate * sp.frame_period))) for s in specs])
        return cls(frame_period=sp.frame_period, range_min=arr("range_min"),
                   range_max=arr("range_max"), resolution=arr("resolution"),
                   noise_rms=arr("noise_rms"), bias_max=arr("bias_max"),
                   time_constant=arr("time_constant"), hold=hold)

    def variance(self) -> np.ndarray:
        """(N_CHANNELS,) reading variance about the filtered signal: sigma^2 + q^2 / 12."""
        return self.noise_rms**2 + self.resolution**2 / 12.0


# -- true signals ------------------------------------------------------------------------------
@dataclass(frozen=True)
class SignalRows:
    """State-independent rows of Eq. S.1 for one plant."""

    chassis_z: np.ndarray  # (4, ND) vertical Jacobian of the chassis point above each damper
    axle_z: np.ndarray  # (4, ND) vertical Jacobian of the axle point at each damper
    axle_phi: np.ndarray  # (4,) coordinate index of the axle roll at each damper
    theta_t: int  # coordinate index of chassis pitch
    phi: np.ndarray  # (4,) coordinate index of the chassis roll at each damper (front/rear)
    cab_roll: int
    cab_pitch: int
    gravity: float

    @classmethod
    def build(cls, plant: TruckPlant) -> SignalRows:
        """The rows of ``plant``'s geometry at its damper points FL, FR, RL, RR."""
        p, bodies = plant.params, {b.name: b for b in plant.geo.bodies}
        rows, phi, arows, aphi = [], [], [], []
        for body, axle, ax, x_ax, roll, aroll in (
                ("chassis_front", "front_axle", p.front_axle, 0.0, "phi_tf", "phi12"),
                ("chassis_rear", "rear_axle", p.rear_axle, p.geometry.wheelbase, "phi_tr",
                 "phi34")):
            for y in (ax.damper_spacing / 2, -ax.damper_spacing / 2):
                rows.append(bodies[body].point(x_ax, y, p.chassis.cog_height)[2])
                phi.append(I_[roll])
                arows.append(bodies[axle].point(x_ax, y, ax.wheel_radius)[2])
                aphi.append(I_[aroll])
        return cls(chassis_z=np.array(rows), axle_z=np.array(arows), axle_phi=np.array(aphi),
                   theta_t=I_["theta_t"], phi=np.array(phi),
                   cab_roll=I_["phi_c"], cab_pitch=I_["theta_c"], gravity=p.gravity)


def true_signals(plant: TruckPlant, s: np.ndarray, rows: np.ndarray,
                 signal_rows: SignalRows | None = None) -> np.ndarray:
    """True sensor quantities (Eq. S.0-S.2) at plant states and excitation rows.

    The damper force is the lag state saturated at the current velocity, so no command is needed.

    Args:
        plant: the plant the states belong to.
        s: (n, 46) plant states.
        rows: (n, N_ROW) excitation rows (TruckPlant.excitation_rows).
        signal_rows: SignalRows.build(plant), if already built.

    Returns:
        (n, N_CHANNELS) in CHANNELS order and CHANNEL_UNITS.
    """
    s = np.atleast_2d(np.asarray(s, dtype=float))
    rows = np.atleast_2d(np.asarray(rows, dtype=float))
    if s.shape[0] != rows.shape[0]:
        raise ValueError(f"true_signals: {s.shape[0]} states but {rows.shape[0]} rows")
    sr = signal_rows or SignalRows.build(plant)
    out = plant.outputs(s, rows, np.zeros((s.shape[0], 4)))
    qdd = plant.forces(s, rows, np.zeros((s.shape[0], 4)))["ds"][:, ND:NQ]
    q = s[:, :ND]
    g = sr.gravity
    y = np.empty((s.shape[0], N_CHANNELS))
    y[:, HEIGHT] = out["y"]
    y[:, AXLE_ACC] = qdd @ sr.axle_z.T + g - q[:, sr.axle_phi] * out["a_lat"][:, None]
    y[:, CHASSIS_ACC] = (qdd @ sr.chassis_z.T + g + q[:, [sr.theta_t]] * rows[:, [ROW_ACCEL]]
                         - q[:, sr.phi] * out["a_lat"][:, None])
    cab = out["cab_acc"]
    y[:, CAB_X] = cab[:, 0] - g * q[:, sr.cab_pitch]
    y[:, CAB_Y] = cab[:, 1] + g * q[:, sr.cab_roll]
    y[:, CAB_Z] = cab[:, 2] + g
    y[:, SPEED] = rows[:, ROW_SPEED]
    return y


# -- the reading pipeline (pure functions) -----------------------------------------------------
def lowpass_coefficients(tau: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Coefficients of the first-order-hold low-pass, Eq. S.3.

    Args:
        tau: (m,) time constants, s.
        h: sample step, s.

    Returns:
        (a, b0, b1), each (m,): s_{j+1} = a s_j + b0 x_j + b1 x_{j+1}.
    """
    tau = np.asarray(tau, dtype=float)
    a = np.exp(-h / tau)
    c = tau * (1.0 - a) / h
    return a, c - a, 1.0 - c


def lowpass(x: np.ndarray, tau: np.ndarray, h: float) -> np.ndarray:
    """Eq. S.3 along axis 0 of x, starting at rest on x[0] (s_0 = x_0).

    Args:
        x: (n, m) samples at step h, s.
        tau: (m,) time constants, s.

    Returns:
        (n, m) filtered signal, x's units.
    """
    x = np.asarray(x, dtype=float)
    a, b0, b1 = lowpass_coefficients(tau, h)
    y = np.empty_like(x)
    for j in range(x.shape[1]):
        zi = np.array([(a[j] + b0[j]) * x[0, j]])
        y[:, j], _ = scipy.signal.lfilter([b1[j], b0[j]], [1.0, -a[j]], x[:, j], zi=zi)
    return y


def quantise(x: np.ndarray, step: np.ndarray) -> np.ndarray:
    """Round x to the nearest multiple of step (Eq. S.4), in x's units."""
    return step * np.round(x / step)


def draw_bias(model: SensorModel, rng: np.random.Generator) -> np.ndarray:
    """Per-run biases, uniform in [-bias_max, bias_max] (Eq. S.4).

    Args:
        rng: the run's generator; the next N_CHANNELS uniforms are drawn.

    Returns:
        (N_CHANNELS,) biases, CHANNEL_UNITS.
    """
    return rng.uniform(-1.0, 1.0, N_CHANNELS) * model.bias_max


def finish(model: SensorModel, filtered: np.ndarray, bias: np.ndarray,
           normals: np.ndarray, k0: int = 0) -> np.ndarray:
    """Readings of frames k0 .. k0+n-1 (Eq. S.4; hold, Eq. S.5, within the block).

    Args:
        filtered: (n, N_CHANNELS) low-passed true signals at those frames.
        bias: (N_CHANNELS,) per-run biases (draw_bias).
        normals: (n, N_CHANNELS) standard normals of those frames.
        k0: first frame; a multiple of every hold.

    Returns:
        (n, N_CHANNELS) readings, CHANNEL_UNITS.
    """
    r = np.clip(quantise(filtered + bias + normals * model.noise_rms, model.resolution),
                model.range_min, model.range_max)
    k = k0 + np.arange(r.shape[0])[:, None]
    src = (k // model.hold) * model.hold - k0
    return np.take_along_axis(r, src, axis=0)


def readings(model: SensorModel, t: np.ndarray, true: np.ndarray,
             seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Whole-run readings at the frames t_k = k * frame_period inside t.

    Args:
        t: (N,) uniform plant grid from 0 whose step divides frame_period, s.
        true: (N, N_CHANNELS) true signals on t (true_signals).
        seed: of the run's default_rng (biases, then the frames' normals).

    Returns:
        (frame times (n,) in s, readings (n, N_CHANNELS) in CHANNEL_UNITS).
    """
    t = np.asarray(t, dtype=float)
    h = float(t[1] - t[0])
    per = int(round(model.frame_period / h))
    if abs(per * h - model.frame_period) > 1e-9 * model.frame_period or abs(t[0]) > 1e-12:
        raise ValueError(f"readings: frame_period {model.frame_period:g} s is not a whole "
                         f"multiple of the grid step {h:g} s from t = 0")
    filt = lowpass(true, model.time_constant, h)[::per]
    rng = np.random.default_rng(seed)
    bias = draw_bias(model, rng)
    normals = rng.standard_normal((filt.shape[0], N_CHANNELS))
    return t[::per], finish(model, filt, bias, normals)


class SensorStream:
    """The same readings, sample by sample (for a closed loop): ``push`` the true signals at
    every plant step h, ``read`` at every frame (a whole multiple of h after the start)."""

    def __init__(self, model: SensorModel, h: float, seed: int) -> None:
        self.model = model
        self.a, self.b0, self.b1 = lowpass_coefficients(model.time_constant, h)
        self.rng = np.random.default_rng(seed)
        self.bias = draw_bias(model, self.rng)
        self._s: np.ndarray | None = None
        self._x = np.zeros(N_CHANNELS)
        self._held = np.zeros(N_CHANNELS)
        self.frame = 0

    def push(self, x: np.ndarray) -> None:
        """Advance the low-pass (Eq. S.3) to a new true sample x (N_CHANNELS,), CHANNEL_UNITS."""
        x = np.asarray(x, dtype=float)
        if self._s is None:
            self._s = x.copy()
        else:
            self._s = self.a * self._s + self.b0 * self._x + self.b1 * x
        self._x = x.copy()

    def read(self) -> np.ndarray:
        """Readings (N_CHANNELS,) of the next frame (Eq. S.4, S.5), CHANNEL_UNITS."""
        if self._s is None:
            raise RuntimeError("SensorStream.read before the first push")
        m = self.model
        normals = self.rng.standard_normal(N_CHANNELS)
        r = np.clip(quantise(self._s + self.bias + normals * m.noise_rms, m.resolution),
                    m.range_min, m.range_max)
        new = self.frame % m.hold == 0
        self._held = np.where(new, r, self._held)
        self.frame += 1
        return self._held.copy()
