"""Yaw-plane model: single-track tractor plus articulated semitrailer; tyre side forces per wheel.

States w = (v1, r1, r2, gamma): tractor lateral velocity at its CoG (m/s, tractor frame, left
positive), tractor and trailer yaw rates (rad/s), articulation gamma = psi_2 - psi_1 (rad).
The hitch (kingpin) is a pin: the trailer's lateral velocity follows from the constraint

    v2 = v1 - c r1 - d r2 - u gamma     (c: tractor CoG -> hitch, d: hitch -> trailer CoG, m)

Kane's equations with the generalised speeds (v1, r1, r2) (the hitch force does no work):

    Mw d/dt[v1, r1, r2] = By F + hp * p + hr * (u r1),   p = u r1 - (du/dt) gamma

    Mw = [[m1 + m2, -c m2, -d m2], [-c m2, I1 + c^2 m2, c d m2], [-d m2, c d m2, I2 + d^2 m2]]
    By = [[1, 1, 1, 1, 1], [a, -b, -c, -c, -c], [0, 0, -(d + e_k) ...]]
    hp = [-m2, c m2, d m2],  hr = [-m1, 0, 0]

with F the lateral axle forces (front, drive, trailer 1..3; each the sum of its two wheels').
Lateral accelerations at the unit CoGs: a1 = dv1/dt + u r1 and
a2 = dv1/dt - c dr1/dt - d dr2/dt + p. Slip angles (rad):

    alpha_f = delta - (v1 + a r1)/u,  alpha_r = -(v1 - b r1)/u,
    alpha_k = gamma - (v1 - c r1 - (d + e_k) r2)/u

Lateral tyre forces per wheel (left and right of each axle, 10 in all; both wheels of an axle
share its slip angle): F_i = mu Fz_i tanh(C(Fz_i) alpha / (mu Fz_i)), linear with cornering
stiffness C(Fz_i) at small slip and saturating at the friction limit of the wheel's own
instantaneous vertical load Fz_i; the axle force is the sum of its two wheels'. The cornering
stiffness is degressive in the vertical load, the Magic Formula's load dependence
(Bakker, Pacejka & Lidner 1989, SAE 890087: BCD = a3 sin(2 arctan(Fz / a4)); Pacejka, Tire and
Vehicle Dynamics, 3rd ed. 2012, Ch. 4: K_y = p_Ky1 Fz0 sin(2 arctan(Fz / (p_Ky2 Fz0))), camber 0):

    C(Fz) = C_s sin(2 arctan(Fz / F_pk)) / sin(2 arctan(Fz_s / F_pk)),   F_pk = p_Ky2 Fz_s
          = k Fz / (1 + (Fz / F_pk)^2),   k = C_s (1 + (Fz_s / F_pk)^2) / Fz_s

normalised so that at the wheel's static load Fz_s it is C_s = half the axle's cornering
stiffness in the parameter file (so at static loads the axle has exactly the parameter value).
F_pk, the load at which C peaks, is p_Ky2 (tires.cornering_peak_load_ratio) times the nominal
load, read as the static load of the wheel position (source in the parameter file). Because C is
concave in Fz, lateral load transfer +-dF on an axle lowers its cornering stiffness,
C(Fz_s + dF) + C(Fz_s - dF) ~ 2 C_s + C''(Fz_s) dF^2 < 2 C_s: the path by which the roll and
load-transfer dynamics (and so the dampers) act on the yaw motion.
Below ``U_MIN`` the slip angles use U_MIN (a stopped truck has no meaningful slip).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.params import TruckParams
from plant.truck_model import TruckGeometry

U_MIN = 1.0  # m/s
# p_Ky2 of the Magic Formula (load at which the cornering stiffness peaks / nominal load) is the
# parameter tires.cornering_peak_load_ratio (2.4559 for a Goodyear G275 MSA 335/65R22.5 truck
# tyre, source in the YAML). Its local load exponent at the nominal load,
# d ln C / d ln Fz = (1 - x^2) / (1 + x^2) with x = 1/p_Ky2, is 0.72 there: the cornering
# coefficient C/Fz falls as the load rises.
FROM_PARAMS = "params"  # peak_load_ratio default: tires.cornering_peak_load_ratio
N_AXLES = 5
N_WHEELS = 10
WHEEL_AXLE = np.repeat(np.arange(N_AXLES), 2)  # wheel i (FL FR RL RR, trailer L R ...) -> axle


@dataclass(frozen=True)
class YawModel:
    """State-independent matrices of the yaw-plane model (see module docstring)."""

    a: float
    b: float
    c: float
    d: float
    e: np.ndarray  # (3,) trailer axles behind the trailer CoG, m
    m1: float
    m2: float
    I1: float
    I2: float
    cornering: np.ndarray  # (5,) N/rad per axle at the static loads (parameter file)
    mu: float
    fz_static: np.ndarray  # (10,) static vertical load per wheel, N
    c_gain: np.ndarray  # (10,) k of C(Fz) = k Fz / (1 + (Fz / F_pk)^2), N/rad per N
    inv_fz_peak: np.ndarray  # (10,) 1 / F_pk, 1/N (0: C linear in Fz)
    c_const: np.ndarray | None  # (10,) N/rad: load-independent C per wheel, or None (degressive)
    wheel_to_axle: np.ndarray  # (10, 5) sums wheel forces per axle
    mass: np.ndarray  # (3, 3) Mw
    slip_v: np.ndarray  # (5, 3) slip angle rows over (v1, r1, r2), multiplied by 1/u
    slip_gamma: np.ndarray  # (5,)
    slip_delta: np.ndarray  # (5,)
    Y1: np.ndarray  # (3, 7) d/dt (v1, r1, r2) over z = [F (5), p, u r1]
    Y2: np.ndarray  # (4, 7) (a1, dr1/dt, a2, dr2/dt) over z

    @classmethod
    def build(cls, p: TruckParams, geo: TruckGeometry,
              peak_load_ratio: float | str | None = FROM_PARAMS) -> YawModel:
        """The yaw-plane matrices of truck p.

        Args:
            geo: p's TruckGeometry (unit masses and CoG positions, static tyre loads).
            peak_load_ratio: p_Ky2 of the degressive cornering stiffness; "params": the
                parameter file's tires.cornering_peak_load_ratio; None: load-independent
                cornering stiffness per wheel, C = half the axle's parameter value, for
                comparison.
        """
        if peak_load_ratio == FROM_PARAMS:
            peak_load_ratio = p.tires.cornering_peak_load_ratio
        if isinstance(peak_load_ratio, str):
            raise ValueError(f"peak_load_ratio must be a number, None or {FROM_PARAMS!r}, "
                             f"got {peak_load_ratio!r}")
        if peak_load_ratio is not None and not peak_load_ratio > 0.0:
            raise ValueError(f"peak_load_ratio must be positive or None, got {peak_load_ratio!r}")
        x1, x2 = geo.x_tractor_cog, geo.x_trailer_cog
        L, x5 = p.geometry.wheelbase, p.geometry.fifth_wheel_x
        a, b, c, d = x1, L - x1, x5 - x1, x2 - x5
        tr = p.trailer
        x_axles = x5 + tr.kingpin_to_axles + tr.axle_spacing * np.array([-1.0, 0.0, 1.0])
        e = x_axles - x2
        m1, m2 = geo.m_tractor, geo.m_trailer
        I1 = p.chassis.yaw_inertia
        I2 = tr.yaw_inertia + tr.sprung_mass * (x5 + tr.kingpin_to_cog - x2) ** 2
        I2 += tr.axle_mass * float(np.sum(e ** 2))
        Mw = np.array([[m1 + m2, -c * m2, -d * m2],
                       [-c * m2, I1 + c * c * m2, c * d * m2],
                       [-d * m2, c * d * m2, I2 + d * d * m2]])
        By = np.array([[1.0, 1.0, 1.0, 1.0, 1.0],
                       [a, -b, -c, -c, -c],
                       [0.0, 0.0, *(-(d + e))]])
        rhs = np.column_stack([By, [-m2, c * m2, d * m2], [-m1, 0.0, 0.0]])
        Y1 = np.linalg.solve(Mw, rhs)
        T = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, -c, -d], [0.0, 0.0, 1.0]])
        S = np.zeros((4, 7))
        S[0, 6] = 1.0
        S[2, 5] = 1.0
        Y2 = T @ Y1 + S
        slip_v = np.array([[-1.0, -a, 0.0], [-1.0, b, 0.0],
                           *[[-1.0, c, d + ek] for ek in e]])
        t = p.tires
        cornering = np.array([t.front_cornering_stiffness, t.rear_cornering_stiffness,
                              *[t.trailer_cornering_stiffness] * 3])
        fz_s = np.array(geo.tire_f0, dtype=float)
        if np.any(fz_s <= 0.0):
            raise ValueError(f"{p.source_file}: a static tyre load is not positive: {fz_s}")
        c_s = 0.5 * cornering[WHEEL_AXLE]
        if peak_load_ratio is None:
            inv_pk = np.zeros(N_WHEELS)
            c_const: np.ndarray | None = c_s
        else:
            inv_pk = 1.0 / (peak_load_ratio * fz_s)
            c_const = None
        c_gain = c_s * (1.0 + (fz_s * inv_pk) ** 2) / fz_s
        w2a = np.zeros((N_WHEELS, N_AXLES))
        w2a[np.arange(N_WHEELS), WHEEL_AXLE] = 1.0
        return cls(a=a, b=b, c=c, d=d, e=e, m1=m1, m2=m2, I1=I1, I2=I2, cornering=cornering,
                   mu=t.friction_coefficient, fz_static=fz_s, c_gain=c_gain,
                   inv_fz_peak=inv_pk, c_const=c_const, wheel_to_axle=w2a, mass=Mw, slip_v=slip_v,
                   slip_gamma=np.array([0.0, 0.0, 1.0, 1.0, 1.0]),
                   slip_delta=np.array([1.0, 0.0, 0.0, 0.0, 0.0]), Y1=Y1, Y2=Y2)

    def slip_angles(self, w: np.ndarray, u: np.ndarray | float,
                    delta: np.ndarray | float) -> np.ndarray:
        """Slip angles of the five axles.

        Args:
            w: (..., 4) states (v1 m/s, r1 rad/s, r2 rad/s, gamma rad).
            u: speed, m/s (U_MIN used below U_MIN).
            delta: front-wheel steer angle, rad.

        Returns:
            (..., 5) rad: front, drive, trailer 1..3.
        """
        speed = np.maximum(np.asarray(u, dtype=float), U_MIN)
        w = np.asarray(w, dtype=float)
        lateral = np.ascontiguousarray(w[..., :3]) @ self.slip_v.T
        return (lateral / speed[..., None] + w[..., 3:4] * self.slip_gamma
                + np.asarray(delta, dtype=float)[..., None] * self.slip_delta)

    def wheel_cornering(self, fz: np.ndarray) -> np.ndarray:
        """Cornering stiffness per wheel (the degressive law of the module docstring).

        Args:
            fz: (..., 10) vertical wheel loads, N.

        Returns:
            (..., 10) N/rad (degressive law: zero for a lifted wheel).
        """
        fz = np.asarray(fz, dtype=float)
        if self.c_const is not None:
            return np.broadcast_to(self.c_const, fz.shape).copy()
        x = fz * self.inv_fz_peak
        return self.c_gain * fz / (1.0 + x * x)

    def wheel_forces(self, alpha: np.ndarray, fz: np.ndarray) -> np.ndarray:
        """Lateral wheel forces: C(Fz) alpha at small slip, saturating at mu Fz.

        Args:
            alpha: (..., 5) axle slip angles, rad.
            fz: (..., 10) vertical wheel loads, N.

        Returns:
            (..., 10) N, left then right wheel of each axle.
        """
        alpha_w = np.asarray(alpha, dtype=float)[..., WHEEL_AXLE]
        cap = np.maximum(self.mu * np.asarray(fz, dtype=float), 1.0)
        return cap * np.tanh(self.wheel_cornering(fz) * alpha_w / cap)

    def axle_forces(self, alpha: np.ndarray, fz: np.ndarray) -> np.ndarray:
        """(..., 5) lateral axle forces, N: each axle's two wheel_forces(alpha, fz) summed."""
        return self.wheel_forces(alpha, fz) @ self.wheel_to_axle

    def steady_state(self, u: float, delta: float) -> np.ndarray:
        """Linear steady state for constant speed and steer: small slip, no load transfer.

        Every axle is at its static-load cornering stiffness.

        Args:
            u: speed, m/s; delta: front-wheel steer angle, rad.

        Returns:
            (4,) state (v1 m/s, r1 rad/s, r2 = r1, gamma rad).
        """
        # Unknowns (v1, r1, gamma) with r2 = r1: accelerations zero, p = u r1.
        def residual(x: np.ndarray) -> np.ndarray:
            """(3,) d/dt (v1, r1, r2) at unknowns x = (v1, r1, gamma), r2 = r1."""
            w = np.array([x[0], x[1], x[1], x[2]])
            F = self.cornering * self.slip_angles(w, u, delta)
            z = np.concatenate([F, [u * x[1], u * x[1]]])
            return self.Y1 @ z
        x0 = np.zeros(3)
        J = np.column_stack([residual(np.eye(3)[i]) - residual(x0) for i in range(3)])
        x = np.linalg.solve(J, -residual(x0))
        return np.array([x[0], x[1], x[1], x[2]])
