"""The estimator's model: the design model with damper lag, road disturbance and the sensors.

Augmented continuous state (SI, N_AUG = 30), relative state of plant/state.py first:

    z = [x (22), w (4), r (4)]
    x' = A x + B w + B_r r + B_rd r'                (design model, c_b = 0: Eq. 2.11)
    w' = (u - w) / tau_d                            (damper lag, dampers.time_constant)
    r' = -r / tau_r + xi,   E[xi xi^T] = q_r I delta (road: first-order Gauss-Markov)  (E.1)

u is the command acting at the damper (known: the loop sent it), w the force it becomes. The
road's intensity is ISO 8608's: a road of displacement PSD G_d(n) = G_d(n0) (n / n0)^-2 driven
at speed v has a white road rate of one-sided PSD 4 pi^2 G_d(n0) n0^2 v, so the two-sided
intensity is q_r = 2 pi^2 G_d(n0) n0^2 v (E.2). tau_r = 1 / (2 pi n_low v) puts the spectrum's
corner at n_low cycles/m (ISO 8608's band starts at 0.011); with tau_r = inf the road is the
pure random walk of E.2 and the common heave of road and truck is unobservable (observability.py).
Model mismatch: white acceleration noise of density a_n on each of the 11 DoFs (absolute
coordinates, mapped by T of Eq. 2.10).

Outputs (plant/sensors/model.py, Eq. S.0-S.2, read in the design model's coordinates):

    height_i        y_i
    axle_acc_i      z_axle'' +- w_s phi_axle'' + g   (includes the tyre force of the road:
                    road heights are states, the road rate's white part is reading noise E.4)
    chassis_acc_i   z_t'' +- w_s phi_t(f|r)'' - l_t1 theta_t'' (front) / + l_t2 theta_t'' (rear) + g
    cab_acc_x       (h_m - h_t) theta_t'' + (h_b - h_m) theta_c'' - g theta_c
    cab_acc_y       -(h_m - h_t) phi_tf'' - (h_b - h_m) phi_c'' + g phi_c
    cab_acc_z       z_c'' + d_y phi_c'' - d_x theta_c'' + g                           (E.3)

An axle row reads C_r r + C_rd r' through the tyre (stiffness, damping); r' = -r / tau_r + xi
puts -C_rd r / tau_r into the output matrix and C_rd xi, white, into the reading noise: through
the sensor's first-order low-pass of corner f_c its variance is C_rd C_rd^T q_r pi f_c     (E.4)
(its correlation with the process noise is left out).

h_t chassis CoG height, h_m cab mount height, h_b b-pillar height (the plant's kinematics of
the same points, plant/truck_model.py). Accelerations are rows of the model (A x + B w). The
sensors' low-pass and their biases are not in the model (their corner, 62.5-100 Hz, is above
the modes the controllers act on; biases: docs/estimation.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from controller.design_model import N_DOF, DesignModel
from controller.estimation.kinematic import FrontEndSettings
from plant.road import N_MIN, road_class_gd
from plant.sensors.model import (
    AXLE_ACC,
    CAB_X,
    CAB_Y,
    CAB_Z,
    CHANNELS,
    CHASSIS_ACC,
    HEIGHT,
    N_CHANNELS,
    SPEED,
    SensorModel,
)
from plant.state import DAMPER_NAMES, N_STATES, STATE_NAMES, STATE_UNITS

N_AUG = N_STATES + 8
AUG_STATE_NAMES: tuple[str, ...] = STATE_NAMES + tuple(f"force_{d}" for d in DAMPER_NAMES) \
    + tuple(f"road_{d}" for d in DAMPER_NAMES)
I_X = slice(0, N_STATES)
I_W = slice(N_STATES, N_STATES + 4)
I_R = slice(N_STATES + 4, N_AUG)
KF_CHANNELS: tuple[int, ...] = tuple(i for i in range(N_CHANNELS) if i != SPEED)
N0 = 0.1  # cycles/m, ISO 8608 reference spatial frequency
_Z12, _P12, _Z34, _P34, _ZT, _PTF, _PTR, _TT, _ZC, _PC, _TC = range(N_DOF)


@dataclass(frozen=True)
class EstimatorSettings:
    """Disturbance and mismatch model (E.1-E.2). speed_kmh: design speed of the road model;
    n_low: cycles/m, corner of the road spectrum (None: random walk, tau_r = inf);
    accel_noise: m/s^2/sqrt(Hz) (rad/s^2/sqrt(Hz) on rotations) on every DoF; dt: s, the
    filter's period; *_error: model error added to the reading noise (std, SI); front_end:
    the kinematic front end's settings (None: none)."""

    road_class: str = "B"
    speed_kmh: float = 70.0
    n_low: float | None = N_MIN
    accel_noise: float = 1.0
    dt: float = 0.005
    # model error added to the reading noise (std): heights m, chassis and cab accelerations
    # m/s^2 (what the linear 11-DoF model misses of the plant, docs/estimation.md)
    height_error: float = 1e-3
    axle_acc_error: float = 1.0
    chassis_acc_error: float = 1.0
    cab_acc_error: float = 0.5
    cab_lateral_error: float | None = None  # cab_acc_y only (None: cab_acc_error)
    # the kinematic front end (kinematic.py) for the damper and axle velocities; None: the
    # Kalman filter's own estimate of every state
    front_end: FrontEndSettings | None = FrontEndSettings()


@dataclass(frozen=True)
class AugmentedModel:
    """Continuous (A, B, G, Qc) of E.1 and the sensor outputs (C, offset, R) of E.3."""

    A: np.ndarray  # (30, 30)
    B: np.ndarray  # (30, 4) acting command u
    G: np.ndarray  # (30, 15) noise inputs: 4 road rates, 11 DoF accelerations
    Qc: np.ndarray  # (15, 15) their intensities
    C: np.ndarray  # (15, 30) the KF channels (all but speed)
    offset: np.ndarray  # (15,) gravity in the readings at rest
    R: np.ndarray  # (15, 15) reading covariance: sensor noise, quantisation, model error
    channels: tuple[str, ...]
    tau_r: float


@dataclass(frozen=True)
class SensorRows:
    """E.3 over the design model: reading = C x + D w + Cr r + Crd r' + offset (every channel
    of plant/sensors; the speed row is zero, it is passed through)."""

    C: np.ndarray  # (16, 22) relative state
    D: np.ndarray  # (16, 4) damper forces
    Cr: np.ndarray  # (16, 4) road heights (axle channels only)
    Crd: np.ndarray  # (16, 4) road rates (axle channels only: tyre damping)
    offset: np.ndarray  # (16,) gravity at rest


def sensor_rows(model: DesignModel) -> SensorRows:
    """The rows of E.3 for the design model (SI).

    Returns:
        SensorRows over all 16 channels: C on the 22-state relative state (Eq. 2.10), D on
        the damper forces, Cr, Crd on the road heights and rates, the gravity offset.
    """
    sys, Br, Brd = model.absolute(cb=0.0)
    A, Bu = sys.A, sys.B
    g, p = model.geometry, model.params
    grav = p.gravity
    nx = 2 * N_DOF

    def comb(terms: list[tuple[float, int]]) -> tuple[np.ndarray, ...]:
        """Rows (x, u, r, r') of the sum of k * acceleration of DoF d over ``terms``."""
        rows = [(k * A[N_DOF + d], k * Bu[N_DOF + d], k * Br[N_DOF + d], k * Brd[N_DOF + d])
                for k, d in terms]
        return tuple(sum((r[i] for r in rows), np.zeros_like(rows[0][i])) for i in range(4))

    C, D = np.zeros((N_CHANNELS, nx)), np.zeros((N_CHANNELS, 4))
    Cr, Crd = np.zeros((N_CHANNELS, 4)), np.zeros((N_CHANNELS, 4))
    off = np.zeros(N_CHANNELS)
    T = model.transformation()
    C[HEIGHT] = T[0:4]
    axles = [(_Z12, _P12, g.ws12), (_Z12, _P12, -g.ws12), (_Z34, _P34, g.ws34),
             (_Z34, _P34, -g.ws34)]
    for i, (z, roll, w) in enumerate(axles):
        j = AXLE_ACC.start + i
        C[j], D[j], Cr[j], Crd[j] = comb([(1.0, z), (w, roll)])
        off[j] = grav
    corners = [(g.ws12, _PTF, -g.lt1), (-g.ws12, _PTF, -g.lt1), (g.ws34, _PTR, g.lt2),
               (-g.ws34, _PTR, g.lt2)]
    for i, (w, roll, lx) in enumerate(corners):
        j = CHASSIS_ACC.start + i
        C[j], D[j], Cr[j], Crd[j] = comb([(1.0, _ZT), (w, roll), (lx, _TT)])
        off[j] = grav
    cab = p.cab
    h_t, h_m = p.chassis.cog_height, cab.mount_height
    h_b = cab.cog_height + cab.bpillar_dz
    C[CAB_X], D[CAB_X], Cr[CAB_X], Crd[CAB_X] = comb([(h_m - h_t, _TT), (h_b - h_m, _TC)])
    C[CAB_X, _TC] -= grav
    C[CAB_Y], D[CAB_Y], Cr[CAB_Y], Crd[CAB_Y] = comb([(-(h_m - h_t), _PTF),
                                                      (-(h_b - h_m), _PC)])
    C[CAB_Y, _PC] += grav
    C[CAB_Z], D[CAB_Z], Cr[CAB_Z], Crd[CAB_Z] = comb([(1.0, _ZC), (cab.bpillar_dy, _PC),
                                                      (-cab.bpillar_dx, _TC)])
    off[CAB_Z] = grav
    return SensorRows(C=C @ np.linalg.inv(T), D=D, Cr=Cr, Crd=Crd, offset=off)


def road_intensity(road_class: str, speed: float) -> float:
    """q_r of E.2: the two-sided intensity of the white road rate.

    Args:
        road_class: ISO 8608 class (plant/road.py ``road_class_gd``).
        speed: m/s.

    Returns:
        q_r, m^2/s.
    """
    return 2.0 * math.pi**2 * road_class_gd(road_class) * N0**2 * speed


def augmented_model(model: DesignModel, sensors: SensorModel,
                    settings: EstimatorSettings | None = None) -> AugmentedModel:
    """Build E.1-E.4 for the design model and sensor set.

    Args:
        sensors: the sensor set (noise variances, low-pass time constants).
        settings: default ``EstimatorSettings()``.

    Returns:
        The continuous 30-state model and its 15 KF-channel outputs (speed left out).
    """
    s = settings or EstimatorSettings()
    v = s.speed_kmh / 3.6
    tau_r = math.inf if s.n_low is None else 1.0 / (2.0 * math.pi * s.n_low * v)
    tau_d = model.params.dampers.time_constant
    rel = model.relative(cb=0.0)
    Br, Brd = model.relative_road(cb=0.0)
    T = model.transformation()
    n = N_AUG
    A = np.zeros((n, n))
    A[I_X, I_X] = rel.A
    A[I_X, I_W] = rel.B
    A[I_X, I_R] = Br - (0.0 if math.isinf(tau_r) else 1.0 / tau_r) * Brd
    A[I_W, I_W] = -np.eye(4) / tau_d
    if not math.isinf(tau_r):
        A[I_R, I_R] = -np.eye(4) / tau_r
    B = np.zeros((n, 4))
    B[I_W] = np.eye(4) / tau_d
    G = np.zeros((n, 4 + N_DOF))
    G[I_X, :4] = Brd
    G[I_R, :4] = np.eye(4)
    G[I_X, 4:] = T[:, N_DOF:]  # absolute DoF accelerations -> relative state derivative
    Qc = np.diag([road_intensity(s.road_class, v)] * 4 + [s.accel_noise**2] * N_DOF)
    rows = sensor_rows(model)
    ch = list(KF_CHANNELS)
    C = np.zeros((len(ch), n))
    C[:, I_X] = rows.C[ch]
    C[:, I_W] = rows.D[ch]
    C[:, I_R] = rows.Cr[ch] - (0.0 if math.isinf(tau_r) else 1.0 / tau_r) * rows.Crd[ch]
    off = rows.offset
    lat = s.cab_acc_error if s.cab_lateral_error is None else s.cab_lateral_error
    err = np.array([s.height_error] * 4 + [s.axle_acc_error] * 4 + [s.chassis_acc_error] * 4
                   + [s.cab_acc_error, lat, s.cab_acc_error, 0.0])
    # the white road rate seen directly through the tyre damping (E.4): filtered by the
    # sensor's low-pass, variance q_r pi f_c per unit row (two-sided white noise through a
    # first-order low-pass of corner f_c); its correlation with the process noise is left out
    sqrt_fc = np.sqrt(1.0 / (2.0 * np.pi * sensors.time_constant))
    Rw = (rows.Crd * sqrt_fc[:, None]) @ (rows.Crd * sqrt_fc[:, None]).T * road_intensity(
        s.road_class, v) * np.pi
    R = np.diag(sensors.variance() + err**2) + Rw
    R = R[np.ix_(ch, ch)]
    return AugmentedModel(A=A, B=B, G=G, Qc=Qc, C=C, offset=off[ch], R=R,
                          channels=tuple(CHANNELS[i] for i in ch), tau_r=tau_r)


def discretise(am: AugmentedModel, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discretise E.1 at step ``dt`` (s): zero-order hold for u, Van Loan (1978) for the noise,
    Qd = int_0^dt e^{A s} G Qc G^T e^{A^T s} ds.

    Returns:
        (Ad (30, 30), Bd (30, 4) on u in N, Qd (30, 30) symmetrised), K.1's matrices.
    """
    n, m = am.B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = am.A, am.B
    e = scipy.linalg.expm(aug * dt)
    Ad, Bd = e[:n, :n], e[:n, n:]
    W = am.G @ am.Qc @ am.G.T
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n], vl[:n, n:], vl[n:, n:] = -am.A, W, am.A.T
    ev = scipy.linalg.expm(vl * dt)
    Qd = ev[n:, n:].T @ ev[:n, n:]
    return Ad, Bd, 0.5 * (Qd + Qd.T)


def typical_scales(am: AugmentedModel) -> tuple[np.ndarray, np.ndarray]:
    """Typical magnitudes for the observability test (observability.py S and W).

    Returns:
        (state scale (30,): 10 mm, 10 mrad, 0.1 m/s (rad/s), 1 kN, 10 mm of road;
        output scale (15,): the readings' noise, sqrt diag R).
    """
    x = np.array([{"m": 0.01, "rad": 0.01}.get(u, 0.1) for u in STATE_UNITS])
    return np.concatenate([x, np.full(4, 1e3), np.full(4, 0.01)]), np.sqrt(np.diag(am.R))
