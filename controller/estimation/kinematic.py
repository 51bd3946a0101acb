"""Kinematic front end: the velocities the accelerometers give without the design model.

The 11-DoF model predicts an accelerometer only to about 1 m/s^2 (what it misses of the 19-DoF
plant), so the Kalman filter of kalman.py must weigh the accelerometers down by that much and
its damper and axle velocities come out with errors of 0.4-1.0 of their signal
(docs/estimation.md). Production CDC systems do not use a vehicle model for these: they
integrate the accelerometers. So does this front end; the Kalman filter keeps the states only
the model knows (cab, positions of the deflections).

Per corner i (FL, FR, RL, RR), all four at once, frame period dt:

    a_i  = chassis_acc_i - axle_acc_i         relative acceleration, both low-passed by the
                                              sensors (corner f_a, tau_a = 1 / (2 pi f_a))
    [D, V, b]_k = A [D, V, b]_{k-1} + G (a_{k-1} + a_k) / 2      (predict, trapezoid)   (F.1)
    A = [[1, dt, -dt^2/2], [0, 1, -dt], [0, 0, 1]], G = [dt^2/2, dt, 0]
    height_i = D + (tau_a - tau_h) V + noise                      (correct, gain L)    (F.2)

D, V are the deflection and its rate as seen through the accelerometers' low-pass (integration
commutes with it), b the difference of the two sensors' biases (and the chassis tilt's
quasi-static a_x theta_t). L is the steady-state Kalman gain of F.1-F.2 (white acceleration
noise of density q_v on V, bias random walk q_b, height noise r_h). Since the low-pass is
first order, x = s + tau s' undoes it:

    damper velocity v_i = V + tau_a (a_k - b)                                           (F.3)

Chassis corner absolute vertical velocity: band-limited integration of chassis_acc_i,

    c_i = s / (s + w)^2 chassis_acc_i,   w = 2 pi f_hp                                  (F.4)

(integration above f_hp, no response to a constant: gravity and the sensor bias drop out;
discretised by zero-order hold on the trapezoid mean of the input), integrated per axle as
the pair's mean and half difference (the same by linearity); the sensors' low-pass is undone
as in F.3 with the integrator's own derivative, c + tau_a c' (c' = s^2 / (s + w)^2 of the
input: the band-limited acceleration, no constant). The axle corner velocity is c_i - v_i;
from the corners:

    z12' = (c_fl - v_fl + c_fr - v_fr) / 2,  phi12' = (c_fl - v_fl - c_fr + v_fr) / (2 ws12)
    z34' = (c_rl - v_rl + c_rr - v_rr) / 2
    frame twist rate = (c_fl - c_fr) / (2 ws12) - (c_rl - c_rr) / (2 ws34)               (F.5)

Option ``heave_axle`` = h > 0: the axle heave rates blend in F.4 applied to the axle
accelerometers' pair means, z12' = h s/(s+w)^2 (axle_fl + axle_fr) / 2 + (1 - h) (F.5), and
likewise z34' (F.4b). An axle does not pitch, so its accelerometer has no theta_t a_x term
(S.0) and a small phi_axle a_y one, where the chassis pair mean carries theta_t a_x - phi a_y
(S.1): on braking and steering the chassis path sees a quasi-static offset; but the axle
accelerometer's +-10 g range clips on the bumps (docs/estimation.md). Default 0 (the F.4b
states are then left out).

and their positions by leaky integration p_k = lam p_{k-1} + dt p'_k + (1 - lam) p_s,k,
lam = e^{-2 pi f_p dt} (F.6), with p_s the quasi-static position (``static_axle``, F.6b): the
axle's heave under a slowly changing load is its tyre's compression by the spring force,
z12_s = (k_s / k_t) (height_fl + height_fr) / 2 (per side: spring and tyre stiffness; the
same for z34), zero for the twist and the axle rolls; the leaky integral gives the rest
(a complementary filter: low-passed p_s, the integrated rate above f_p). Braking loads the
front axle for seconds; without F.6b its estimated position leaks back to zero within 1 / f_p.
These replace the Kalman filter's entries in the 22-state estimate (``REPLACED``).

Every step is linear in (front-end state, readings): ``KinematicFrontEnd`` holds the matrices
(built from the reference step ``reference_step`` by linearity), one frame is two
matrix-vector products into preallocated buffers. At a reset the state starts at the steady
state of the first frame held for ever (no velocity, biases and gravity absorbed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from controller.design_model import DesignModel
from plant.sensors.model import AXLE_ACC, CHASSIS_ACC, HEIGHT, N_CHANNELS, SensorModel

# entries of the 22-state vector the front end sets (plant/state.py order)
DAMPER_RATES = (11, 12, 13, 14)
TWIST, Z12, PHI12, Z34 = 7, 8, 9, 10
TWIST_RATE, Z12_RATE, PHI12_RATE, Z34_RATE = 18, 19, 20, 21
REPLACED: tuple[int, ...] = (TWIST, Z12, PHI12, Z34) + DAMPER_RATES + (TWIST_RATE, Z12_RATE,
                                                                        PHI12_RATE, Z34_RATE)
# front-end state layout
_C = slice(0, 12)  # corners: D (0:4), V (4:8), b (8:12)
_D, _V, _B = slice(0, 4), slice(4, 8), slice(8, 12)
_AP = slice(12, 16)  # previous relative acceleration
_HP = slice(16, 24)  # F.4 states: 4 x (p, v): front mean, front half difference, rear ...
_CP = slice(24, 28)  # previous chassis pair means and half differences
_POS = slice(28, 32)  # F.6: twist, z12, phi12, z34
_HA = slice(32, 36)  # F.4b states: 2 x (p, v), front and rear axle pair means
_XP = slice(36, 38)  # previous axle pair means
N_FRONT = 38  # with F.4b; without it (heave_axle = 0) the first 32
N_OUT = len(REPLACED)


@dataclass(frozen=True)
class FrontEndSettings:
    """q_v: m/s^2/sqrt(Hz), white relative acceleration error on V (sensor noise, the
    sampled trapezoid, kinematic mismatch); q_b: m/s^2/sqrt(s), random walk of the bias
    difference; r_h: m, height reading noise (std, per frame); f_hp: Hz, corner of F.4; f_p:
    Hz, leak of F.6; undo_lowpass: undo the sensors' low-pass in F.4 (c + tau_a c');
    heave_axle: weight of the axle accelerometers in the axle heave rates (F.4b);
    static_axle: the axles' quasi-static heave from the heights in F.6 (F.6b)."""

    q_v: float = 0.01
    q_b: float = 1e-3
    r_h: float = 3e-4
    f_hp: float = 0.05
    f_p: float = 0.1
    undo_lowpass: bool = True
    heave_axle: float = 0.0
    static_axle: bool = True


@dataclass(frozen=True)
class Constants:
    """The scalars (SI) and small matrices of F.1-F.6, built by :func:`constants`."""

    dt: float
    tau_a: float
    tau_h: float
    ws12: float
    ws34: float
    A: np.ndarray  # (3, 3) F.1
    G: np.ndarray  # (3,)
    L: np.ndarray  # (3,) F.2 gain
    Hc: np.ndarray  # (3,) F.2 row
    Ahp: np.ndarray  # (2, 2) F.4, ZOH
    Bhp: np.ndarray  # (2,)
    w: float  # rad/s, F.4's corner
    lam: float  # F.6
    undo: float  # tau_a if the low-pass is undone in F.4, else 0
    heave_axle: float  # F.4b weight
    static: np.ndarray  # (4, 4) F.6b: heights -> quasi-static twist, z12, phi12, z34 (m, rad)


def corner_gain(dt: float, tau_a: float, tau_h: float, s: FrontEndSettings
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The per-corner matrices of F.1-F.2, L the steady-state Kalman gain (DARE).

    Args:
        dt: s, frame period.
        tau_a, tau_h: s, the accelerometers' and the height sensors' low-pass time constants.
        s: the noise densities q_v, q_b and the height noise r_h.

    Returns:
        (A (3, 3), G (3,), L (3,), Hc (3,)) on the corner state [D, V, b].
    """
    A = np.array([[1.0, dt, -dt * dt / 2.0], [0.0, 1.0, -dt], [0.0, 0.0, 1.0]])
    G = np.array([dt * dt / 2.0, dt, 0.0])
    q = s.q_v**2
    Q = np.array([[q * dt**3 / 3.0, q * dt**2 / 2.0, 0.0], [q * dt**2 / 2.0, q * dt, 0.0],
                  [0.0, 0.0, s.q_b**2 * dt]])
    Hc = np.array([1.0, tau_a - tau_h, 0.0])
    P = scipy.linalg.solve_discrete_are(A.T, Hc[:, None], Q, np.array([[s.r_h**2]]))
    L = P @ Hc / (Hc @ P @ Hc + s.r_h**2)
    return A, G, L, Hc


def constants(model: DesignModel, sensors: SensorModel, settings: FrontEndSettings
              ) -> Constants:
    """The scalars and small matrices of F.1-F.6 for this design model and sensor set.

    Returns:
        The Constants at the sensors' frame period (track widths from the model's geometry).

    Raises:
        ValueError: the chassis and axle accelerometers' low-pass corners differ.
    """
    dt = sensors.frame_period
    tau_a = float(np.mean(sensors.time_constant[CHASSIS_ACC]))
    tau_a_axle = float(np.mean(sensors.time_constant[AXLE_ACC]))
    if abs(tau_a - tau_a_axle) > 1e-3 * tau_a:
        raise ValueError("kinematic front end: chassis and axle accelerometers need the same "
                         "low-pass corner")
    tau_h = float(np.mean(sensors.time_constant[HEIGHT]))
    A, G, L, Hc = corner_gain(dt, tau_a, tau_h, settings)
    w = 2.0 * math.pi * settings.f_hp
    Ac = np.array([[0.0, 1.0], [-w * w, -2.0 * w]])
    aug = np.zeros((3, 3))
    aug[:2, :2], aug[1, 2] = Ac, 1.0
    e = scipy.linalg.expm(aug * dt)
    return Constants(dt=dt, tau_a=tau_a, tau_h=tau_h, ws12=model.geometry.ws12,
                     ws34=model.geometry.ws34, A=A, G=G, L=L, Hc=Hc, Ahp=e[:2, :2],
                     Bhp=e[:2, 2], w=w, lam=math.exp(-2.0 * math.pi * settings.f_p * dt),
                     undo=tau_a if settings.undo_lowpass else 0.0,
                     heave_axle=float(settings.heave_axle),
                     static=_static_rows(model) if settings.static_axle else np.zeros((4, 4)))


def _static_rows(model: DesignModel) -> np.ndarray:
    """F.6b: the axles' quasi-static heave from the heights, spring over tyre stiffness."""
    p = model.params
    rf = 0.5 * p.suspension.front_stiffness / p.tires.front_stiffness
    rr = 0.5 * p.suspension.rear_stiffness / p.tires.rear_stiffness
    m = np.zeros((4, 4))
    m[1, 0:2] = 0.5 * rf
    m[3, 2:4] = 0.5 * rr
    return m


def reference_step(c: Constants, f: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One frame of F.1-F.6 written out (slow; the matrices are built from it).

    Args:
        f: (N_FRONT,) front-end state.
        y: (N_CHANNELS,) = (16,) readings, CHANNELS order, SI.

    Returns:
        (new state (N_FRONT,), the REPLACED entries (N_OUT,) = (12,) SI).
    """
    f = np.asarray(f, dtype=float)
    out = f.copy()
    a = y[CHASSIS_ACC] - y[AXLE_ACC]
    corners = f[_C].reshape(3, 4)
    corners = c.A @ corners + np.outer(c.G, 0.5 * (f[_AP] + a))
    corners = corners + np.outer(c.L, y[HEIGHT] - c.Hc @ corners)
    out[_C] = corners.ravel()
    out[_AP] = a
    v = corners[1] + c.tau_a * (a - corners[2])  # F.3
    pairs = np.array([[0.5, 0.5, 0.0, 0.0], [0.5, -0.5, 0.0, 0.0], [0.0, 0.0, 0.5, 0.5],
                      [0.0, 0.0, 0.5, -0.5]])  # corners -> pair mean, half difference

    def integrate(states: slice, prev: slice, x: np.ndarray) -> np.ndarray:
        """F.4 on the channels x, their states and previous inputs in f; returns c + undo c'."""
        hp = f[states].reshape(-1, 2) @ c.Ahp.T + np.outer(0.5 * (f[prev] + x), c.Bhp)
        out[states], out[prev] = hp.ravel(), x
        return hp[:, 1] + c.undo * (x - c.w**2 * hp[:, 0] - 2.0 * c.w * hp[:, 1])

    vc = integrate(_HP, _CP, pairs @ y[CHASSIS_ACC])  # F.4: chassis pair means, half diffs
    vp = pairs @ v
    xa = integrate(_HA, _XP, pairs[[0, 2]] @ y[AXLE_ACC])  # F.4b: axle pair means
    h = c.heave_axle
    rates = np.array([vc[1] / c.ws12 - vc[3] / c.ws34,
                      h * xa[0] + (1.0 - h) * (vc[0] - vp[0]), (vc[1] - vp[1]) / c.ws12,
                      h * xa[1] + (1.0 - h) * (vc[2] - vp[2])])  # F.5
    pos = c.lam * f[_POS] + c.dt * rates + (1.0 - c.lam) * (c.static @ y[HEIGHT])  # F.6
    out[_POS] = pos
    return out, np.concatenate([pos, v, rates])


class KinematicFrontEnd:
    """F.1-F.6 as out = Cf f + Df y, then f <- Af f + Bf y (readings y (16,), NaN-free)."""

    def __init__(self, model: DesignModel, sensors: SensorModel,
                 settings: FrontEndSettings | None = None) -> None:
        self.settings = settings or FrontEndSettings()
        self.constants = c = constants(model, sensors, self.settings)
        m = N_CHANNELS
        # the states kept: without F.4b (heave_axle = 0) its states act on nothing
        self.states = np.arange(N_FRONT if c.heave_axle else _HA.start)
        n = self.states.size
        y0 = np.zeros(m)
        Af, Bf = np.zeros((n, n)), np.zeros((n, m))
        Cf, Df = np.zeros((N_OUT, n)), np.zeros((N_OUT, m))
        for j in range(n):
            e = np.zeros(N_FRONT)
            e[self.states[j]] = 1.0
            fj, Cf[:, j] = reference_step(c, e, y0)
            Af[:, j] = fj[self.states]
        for j in range(m):
            e = np.zeros(m)
            e[j] = 1.0
            fj, Df[:, j] = reference_step(c, np.zeros(N_FRONT), e)
            Bf[:, j] = fj[self.states]
        self.Af, self.Bf = np.ascontiguousarray(Af), np.ascontiguousarray(Bf)
        self.Cf, self.Df = np.ascontiguousarray(Cf), np.ascontiguousarray(Df)
        # steady state of a constant reading: f = Af f + Bf y -> f = (I - Af)^-1 Bf y
        self.M0 = np.ascontiguousarray(np.linalg.solve(np.eye(n) - Af, Bf))
        self.f = np.zeros(n)
        self.out = np.zeros(N_OUT)
        self._a = np.empty(n)
        self._b = np.empty(n)
        self._o = np.empty(N_OUT)
        self._started = False

    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of Af (< 1: every state forgets its start)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.Af))))

    def reset(self) -> None:
        """The next frame starts the front end at its steady state."""
        self.f[:] = 0.0
        self.out[:] = 0.0
        self._started = False

    def update(self, y: np.ndarray) -> np.ndarray:
        """One frame of F.1-F.6 (as ``reference_step``, by the matrices).

        Args:
            y: (16,) readings, CHANNELS order, SI, no NaN.

        Returns:
            (12,) the REPLACED entries: twist, z12, phi12, z34 (m, rad), the four damper
            velocities (m/s), then the rates of twist, z12, phi12, z34 (a view: copy to keep).
        """
        if not self._started:  # the state before the first frame: that frame held for ever
            np.dot(self.M0, y, out=self.f)
            self._started = True
        np.dot(self.Cf, self.f, out=self.out)
        np.dot(self.Df, y, out=self._o)
        self.out += self._o
        np.dot(self.Af, self.f, out=self._a)
        np.dot(self.Bf, y, out=self._b)
        np.add(self._a, self._b, out=self.f)
        return self.out
