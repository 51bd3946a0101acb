"""The "real" truck: nonlinear tractor-semitrailer plant, integrated with fixed-step RK4.

State s (46,) = [q (19), dq/dt (19), yaw (4), damper lag (4)]:
  q     generalised coordinates of plant/truck_model.py (heave/roll/pitch of 9 bodies, from
        static equilibrium; the trailer's heave follows from the fifth wheel);
  yaw   (v1, r1, r2, gamma) of the yaw-plane model in plant/truck_yaw.py;
  lag   lagged force demands w of the semi-active (or ideal active) dampers
        (plant/damper.py), N.

Nonlinear parts, evaluated each derivative call as a few vector operations:
  tyres       F = clip(F0 + k (road - z) + c (road_rate - dz/dt), 0, 3 (F0 + k (road - z))):
              no tension, zero while airborne (spring part <= 0), and the damping part never
              exceeds twice the spring part (no "sticky" tyre near lift-off; dissipative);
  bump stops  F = k_bs / (2 e) * penetration^2 beyond the rattle space at the damper points
              (compression) and beyond the rebound travel (progressive: stiffness k_bs at e);
  dampers     semi-active: lag then Algorithm-1 saturation at the current velocity;
              active (offline reference only): lag then a clip to +-f_max, no passivity limit;
              passive: u = -clip(c_pass v, -F_b, F_b) (digressive, ideal blow-off valve at
              F_b): the linear part -c_pass v is folded into the linear model, the blow-off
              correction c_pass v - clip(c_pass v, -F_b, F_b) is added beyond the knee only;
  yaw plane   lateral tyre forces per wheel (cornering stiffness degressive in the wheel's
              vertical load, saturating at mu Fz) -> tractor/trailer lateral accelerations ->
              d'Alembert forces at every CoG height (roll moments), axle forces at the ground;
  braking     vehicle acceleration a_x (Excitation.accel): d'Alembert forces -m a_x at every
              CoG height; tyre braking forces m_total a_x split by instantaneous tyre load.

Integration: classic RK4 with step 2 * DT = 2.5 ms (400 Hz, as the thesis's ODE4 at 1/400 s),
output on the excitation grid DT = 1/800 s (800 Hz >= 500 Hz for the ISO filters): the sample
between two RK4 points is the step's midpoint input and its state RK4's dense output.
A 5 ms controller period is two RK4 steps. The stiffest modes are axle and trailer-axle roll-hop
at 12-15 Hz (omega ~ 95 rad/s) and bump-stop contact (~15-20 Hz): omega * h ~ 0.25-0.3, far
inside RK4's stability limit (2.8) and accurate (per-step amplitude error ~ (omega h)^6 / 144).
docs/plant.md gives the halving-the-step check.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from plant.damper import (
    DAMPER_MODES,
    SemiActiveDamper,
    active_force,
    passive_blowoff_forces,
    passive_coefficients,
    passive_force,
)
from plant.excitation import N_WHEELS, Excitation
from plant.params import TruckParams
from plant.state import N_STATES, Measurement
from plant.trajectory import Trajectory
from plant.truck_model import ND, TruckGeometry, build_geometry
from plant.truck_yaw import FROM_PARAMS, U_MIN, WHEEL_AXLE, YawModel

DT = 1.0 / 800.0  # s, output sample time = excitation grid (the RK4 step is 2 * DT = 2.5 ms)
STEP_MAX = 0.0025  # s, largest RK4 step accepted (accuracy at the ~15-20 Hz stiffest modes)
NQ = 2 * ND
I_YAW = slice(NQ, NQ + 4)
I_LAG = slice(NQ + 4, NQ + 8)
N_PLANT_STATES = NQ + 8

# hook(k, s) at sample k with state s; a true return ends the run at sample k (RawRun of k + 1
# samples: the caller's stop, e.g. a plant node told to stop)
Hook = Callable[[int, np.ndarray], "bool | None"]
# Columns of an excitation row: F0 + k road (10), c road_rate (10), bump-stop offsets (4),
# zeros (4), speed, accel, steer.
ROW_SPEED, ROW_ACCEL, ROW_STEER = 28, 29, 30
N_ROW = 31


@dataclass
class RawRun:
    """Plant states and held commands on the excitation's grid (N samples)."""

    states: np.ndarray  # (N, 46)
    commands: np.ndarray  # (N, 4) N, held demand (NaN = none valid -> fail-safe)
    rows: np.ndarray  # (N, N_ROW) excitation rows as the derivative reads them



def _ended_at(k: int, s: np.ndarray, S: np.ndarray, CMD: np.ndarray, k_cmd: int,
              cmd: np.ndarray, rows: np.ndarray) -> RawRun:
    """The run cut at sample k (a hook asked to end): samples 0..k, commands held to k."""
    S[k] = s
    CMD[k_cmd:k + 1] = cmd
    return RawRun(states=S[:k + 1].copy(), commands=CMD[:k + 1].copy(), rows=rows[:k + 1])

@dataclass
class _HeldCommands:
    """The commands of a run, one row per sample, written as they change: rows before ``k``
    are final, ``cmd`` is held from sample ``k`` on."""

    commands: np.ndarray  # (n, 4) N
    k: int
    cmd: np.ndarray  # (4,) N


def _rk4_step(f, s: np.ndarray, r0: np.ndarray, rm: np.ndarray, r1: np.ndarray,
              h: float) -> tuple[np.ndarray, np.ndarray]:
    """One classical RK4 step of ``h`` s from state s with the inputs at its start, midpoint
    and end: (the third-order dense output at theta = 1/2 from the step's own stages, the
    state at the end)."""
    k1 = f(s, r0)
    k2 = f(s + 0.5 * h * k1, rm)
    k3 = f(s + 0.5 * h * k2, rm)
    k4 = f(s + h * k3, r1)
    k23 = k2 + k3
    return s + h / 24.0 * (5.0 * k1 + 4.0 * k23 - k4), s + h / 6.0 * (k1 + 2.0 * k23 + k4)


def _rk4_half_step(f, s: np.ndarray, r0: np.ndarray, r1: np.ndarray, h: float) -> np.ndarray:
    """The state after one RK4 step of h/2 from the sample with inputs r0 to the next (r1),
    the midpoint input averaged (a run's final half step on an odd grid)."""
    hh = 0.5 * h
    em = 0.5 * (r0 + r1)
    k1 = f(s, r0)
    k2 = f(s + 0.5 * hh * k1, em)
    k3 = f(s + 0.5 * hh * k2, em)
    k4 = f(s + hh * k3, r1)
    return s + hh / 6.0 * (k1 + 2.0 * (k2 + k3) + k4)


class TruckPlant:
    """Tractor-semitrailer plant with four semi-active (or passive, or ideal active) tractor
    dampers (``dampers``: one of plant.damper.DAMPER_MODES)."""

    def __init__(self, params: TruckParams, dampers: str = "semi-active", *,
                 peak_load_ratio: float | str | None = FROM_PARAMS) -> None:
        """peak_load_ratio: p_Ky2 of the tyres' degressive cornering stiffness
        (plant/truck_yaw.py; default the parameter file's tires.cornering_peak_load_ratio);
        None makes it load-independent per wheel (for comparison)."""
        if dampers not in DAMPER_MODES:
            raise ValueError(f"dampers must be one of {DAMPER_MODES}, got {dampers!r}")
        self.params = params
        self.mode = dampers
        self.geo: TruckGeometry = build_geometry(params)
        self.yaw = YawModel.build(params, self.geo, peak_load_ratio=peak_load_ratio)
        self.damper = SemiActiveDamper.from_params(params)
        self.c_pass = passive_coefficients(params)
        self.f_blowoff = passive_blowoff_forces(params)
        geo = self.geo
        Minv = np.linalg.inv(geo.mass)
        K, C = geo.stiffness, geo.damping
        if dampers == "passive":
            C = C - geo.damper_d.T @ (self.c_pass[:, None] * geo.damper_d)
        self.K_total, self.C_total = K, C
        # Rows of r = q_full @ ET: tyre spring part (10), tyre damping part (10), y (4), v (4).
        z = np.zeros_like(geo.tire_d)
        z4 = np.zeros_like(geo.damper_d)
        E = np.vstack([np.hstack([-geo.tire_k[:, None] * geo.tire_d, z]),
                       np.hstack([z, -geo.tire_c[:, None] * geo.tire_d]),
                       np.hstack([geo.damper_d, z4]), np.hstack([z4, geo.damper_d])])
        self._ET_plain = np.ascontiguousarray(E.T)
        # Fast path: deflection rows scaled so that |r_i| > 1 <=> a stop is engaged.
        self._mid = 0.5 * (geo.rattle_lo + geo.rattle_hi)
        self._half = 0.5 * (geo.rattle_hi - geo.rattle_lo)
        E_fast = E.copy()
        E_fast[20:24] /= self._half[:, None]
        self._ET = np.ascontiguousarray(E_fast.T)
        self._row_offsets = np.concatenate([-self._mid / self._half, np.zeros(4)])
        # qdd = [q, dq, ft, ud] @ BT + c0
        B = np.hstack([Minv @ K, Minv @ C, Minv @ geo.tire_d.T, Minv @ geo.damper_d.T])
        self._BT = np.ascontiguousarray(B.T)
        static = geo.gravity_force + sum(
            (el.d * f0 for el, f0 in zip(geo.elements, geo.element_f0, strict=True)),
            np.zeros(ND))
        self._c0 = Minv @ static  # ~0: gravity balanced by the static preloads
        self._tire_f0 = geo.tire_f0.copy()
        self._lo, self._hi = geo.rattle_lo, geo.rattle_hi
        self._BT_aug = np.vstack([self._BT, self._c0])  # [q, dq, ft, ud, 1] -> qdd
        self._one = np.ones(1)
        self._bump_gain = geo.bump_gain
        y = self.yaw
        Y3 = geo.inertial_lat @ y.Y2
        Y3[:, :5] += geo.tire_lat_d.T
        self._Y3T = np.ascontiguousarray((Minv @ Y3).T)
        self._Y1 = y.Y1
        self._slip_vT = np.ascontiguousarray(y.slip_v.T)
        pax = np.zeros((N_WHEELS, 5))
        for i in range(N_WHEELS):
            pax[i, i // 2] = 1.0
        self._pax = pax  # (10, 5): wheel forces -> axle forces
        self._w_axle = WHEEL_AXLE
        self._g_long = Minv @ geo.inertial_long
        self._FxT = np.ascontiguousarray((Minv @ geo.tire_long_d.T).T)
        self._cmd = np.full(4, np.nan)
        self._cmd_valid = False
        self._zeros4 = np.zeros(4)
        self.measure_rows = np.zeros((N_STATES, N_PLANT_STATES))
        self.measure_rows[:11, :ND] = geo.measure_q
        self.measure_rows[11:, ND:NQ] = geo.measure_q

    # -- commands and measurement ---------------------------------------------------------
    def set_command(self, command: np.ndarray | None) -> None:
        """Hold command, a (4,) force demand in N (FL FR RL RR); None or non-finite: fail-safe."""
        if command is None:
            cmd = np.full(4, np.nan)
        else:
            cmd = np.array(command, dtype=float).reshape(-1)
            if cmd.shape != (4,):
                raise ValueError(f"damper command must have shape (4,), got {cmd.shape}")
        finite = np.isfinite(cmd)
        valid = bool(finite.all())
        if not valid:
            cmd[~finite] = np.nan
        self._cmd = cmd
        self._cmd_valid = valid

    def measure(self, s: np.ndarray, t: float = 0.0, speed: float = 0.0,
                seq: int = 0) -> Measurement:
        """Measurement seq (plant/state.py 22-state) at plant state s (46,), t in s, speed m/s."""
        return Measurement(t=float(t), x=self.measure_rows @ s, speed=float(speed), seq=seq)

    def initial_state(self) -> np.ndarray:
        """(46,) static equilibrium: at rest, no lateral motion, dampers at zero demand."""
        return np.zeros(N_PLANT_STATES)

    # -- excitation -------------------------------------------------------------------------
    def excitation_rows(self, exc: Excitation) -> np.ndarray:
        """(N, N_ROW) rows the derivative reads, one per sample of exc (see ROW_* and N_ROW)."""
        g = self.geo
        n = exc.t.shape[0]
        return np.column_stack([self._tire_f0 + g.tire_k * exc.road, g.tire_c * exc.road_rate,
                                np.broadcast_to(self._row_offsets, (n, 8)),
                                exc.speed, exc.accel, exc.steer])

    # -- dynamics ---------------------------------------------------------------------------
    def forces(self, s: np.ndarray, e: np.ndarray, cmd: np.ndarray, lateral: bool = True,
               braking: bool = True) -> dict[str, np.ndarray]:
        """Every force of the model, and the state derivative.

        Args:
            s: (..., 46) states; e: (..., N_ROW) excitation rows; cmd: (..., 4) held demand, N.
            lateral, braking: evaluate the yaw plane / the braking forces (else zero).

        Returns:
            Dict, forces in N: tyre ft (..., 10), bump-stop fb and damper u (..., 4), lateral
            axle fy (..., 5) and wheel fy_wheel (..., 10); yaw-plane accelerations acc (..., 4:
            a1 m/s^2, dr1/dt rad/s^2, a2, dr2/dt); state derivative ds (..., 46); damper
            deflection y (..., 4) m and velocity v (..., 4) m/s.
        """
        q = np.ascontiguousarray(s[..., :NQ])
        r = q @ self._ET_plain
        fs = r[..., :10] + e[..., :10]
        ft = np.maximum(np.minimum(fs + r[..., 10:20] + e[..., 10:20], 3.0 * fs), 0.0)
        y, v = r[..., 20:24], r[..., 24:28]
        fb = self.bump_force(y)
        if self.mode != "passive":
            w = np.ascontiguousarray(s[..., I_LAG])
            u = (active_force(w, self.damper.region.f_max) if self.mode == "active"
                 else self.damper.saturate_fast(v, w))
            tgt = self.damper.target(cmd, v)
            wdot = self.damper.lag_rate(w, tgt)
        else:
            u = passive_force(v, self.c_pass, self.f_blowoff)
            wdot = np.zeros_like(v)
        # passive: -c_pass v is in the linear part; add only the blow-off correction
        ud = u if self.mode != "passive" else u + self.c_pass * v
        qdd = np.concatenate((q, ft, fb + ud), axis=-1) @ self._BT + self._c0
        spd, ax, delta = e[..., ROW_SPEED], e[..., ROW_ACCEL], e[..., ROW_STEER]
        ys = np.ascontiguousarray(s[..., I_YAW])
        if lateral:
            alpha = self.yaw.slip_angles(ys, spd, delta)
            fyw = self.yaw.wheel_forces(alpha, ft)
            fy = fyw @ self._pax
            ur1 = spd * ys[..., 1]
            pp = ur1 - ax * ys[..., 3]
            zz = np.concatenate((fy, pp[..., None], ur1[..., None]), axis=-1)
            yawd = zz @ self._Y1.T
            acc = zz @ self.yaw.Y2.T
            qdd = qdd + zz @ self._Y3T
            yaw_dot = np.concatenate((yawd, (ys[..., 2] - ys[..., 1])[..., None]), axis=-1)
        else:
            fyw = np.zeros(s.shape[:-1] + (N_WHEELS,))
            fy = np.zeros(s.shape[:-1] + (5,))
            acc = np.zeros(s.shape[:-1] + (4,))
            yaw_dot = np.zeros_like(ys)
        if braking:
            share = ft / np.maximum(ft.sum(axis=-1, keepdims=True), 1.0)
            fx = (ax * self.geo.m_total)[..., None] * share
            qdd = qdd + ax[..., None] * self._g_long + fx @ self._FxT
        ds = np.concatenate((s[..., ND:NQ], qdd, yaw_dot, wdot), axis=-1)
        return {"ft": ft, "fb": fb, "u": u, "fy": fy, "fy_wheel": fyw, "acc": acc, "ds": ds,
                "y": y, "v": v}

    def bump_force(self, y: np.ndarray) -> np.ndarray:
        """Bump-stop and rebound-stop force (..., 4), N (+ = apart), at deflection y (..., 4) m."""
        lo = np.maximum(self._lo - y, 0.0)
        hi = np.maximum(y - self._hi, 0.0)
        return self._bump_gain * (lo * lo - hi * hi)

    def _derivative_fn(self, lateral: bool, braking: bool) -> Callable[[np.ndarray, np.ndarray],
                                                                         np.ndarray]:
        """A fast single-state derivative f(s, e) specialised for this run (same model as
        forces(); tests compare the two)."""
        ET, BT, one = self._ET, self._BT_aug, self._one
        lo, hi, gain = self._lo, self._hi, self._bump_gain
        mid, half = self._mid, self._half
        semi = self.mode != "passive"  # a lagged demand: semi-active or active
        active = self.mode == "active"
        dmp = self.damper
        zeros4 = self._zeros4
        slip_vT, sg_, sd_ = self._slip_vT, self.yaw.slip_gamma, self.yaw.slip_delta
        Y1T, Y3T, pax = np.ascontiguousarray(self._Y1.T), self._Y3T, self._pax
        mu, w_axle = self.yaw.mu, self._w_axle
        c_gain, inv_pk, c_const = self.yaw.c_gain, self.yaw.inv_fz_peak, self.yaw.c_const
        g_long, FxT, m_total = self._g_long, self._FxT, self.geo.m_total
        maximum, minimum, concatenate = np.maximum, np.minimum, np.concatenate
        tanh = np.tanh
        inv_tau = np.full(4, 1.0 / dmp.time_constant)
        saturate = dmp.saturator(4)
        f_max = dmp.region.f_max
        plant = self
        c_pass, f_blow = self.c_pass, self.f_blowoff
        v_knee = f_blow / c_pass
        absolute, clip = np.abs, np.clip

        def f(s: np.ndarray, e: np.ndarray) -> np.ndarray:
            """ds/dt (46,) at state s (46,) and excitation row e (N_ROW,)."""
            q = s[:NQ]
            r = q @ ET
            r += e[:28]
            fs = r[:10]
            ft = maximum(minimum(fs + r[10:20], 3.0 * fs), 0.0)
            yn = r[20:24]  # (y - mid) / half
            if yn @ yn > 1.0:  # cheap necessary condition for |yn_i| > 1 (a stop engaged)
                y = yn * half + mid
                lo_p = maximum(lo - y, 0.0)
                hi_p = maximum(y - hi, 0.0)
                fb = gain * (lo_p * lo_p - hi_p * hi_p)
            else:
                fb = zeros4
            if semi:
                v = r[24:28]
                w = s[NQ + 4:]
                u = clip(w, -f_max, f_max) if active else saturate(v, w)
                tgt = plant._cmd if plant._cmd_valid else dmp.target(plant._cmd, v)
                wdot = (tgt - w) * inv_tau
                qdd = concatenate((q, ft, fb + u, one)) @ BT
            else:
                wdot = zeros4
                v = r[24:28]
                if (absolute(v) > v_knee).any():  # beyond the blow-off knee
                    cv = c_pass * v
                    fb = fb + (cv - clip(cv, -f_blow, f_blow))
                qdd = concatenate((q, ft, fb, one)) @ BT
            if lateral:
                ys = s[NQ:NQ + 4]
                spd = e[ROW_SPEED]
                alpha = (ys[:3] @ slip_vT) / max(spd, U_MIN) + ys[3] * sg_ + e[ROW_STEER] * sd_
                if c_const is None:  # degressive cornering stiffness per wheel
                    x = ft * inv_pk
                    cw = c_gain * ft / (1.0 + x * x)
                else:
                    cw = c_const
                cap = maximum(mu * ft, 1.0)
                fy = (cap * tanh(cw * alpha[w_axle] / cap)) @ pax
                ur1 = spd * ys[1]
                zz = concatenate((fy, (ur1 - e[ROW_ACCEL] * ys[3], ur1)))
                qdd = qdd + zz @ Y3T
                yaw_dot = concatenate((zz @ Y1T, (ys[2] - ys[1],)))
            else:
                yaw_dot = zeros4
            if braking:
                ax = e[ROW_ACCEL]
                if ax != 0.0:
                    fx = (ax * m_total / max(ft.sum(), 1.0)) * ft
                    qdd = qdd + ax * g_long + fx @ FxT
            return concatenate((s[ND:NQ], qdd, yaw_dot, wdot))

        return f

    def _affine_rk4(self, h: float, rows: np.ndarray) -> tuple[np.ndarray, tuple]:
        """Closed-form RK4 step of the passive, straight-running model in its affine regime.

        f(s, e) = A s + g(e) there (tyres in contact and uncapped, stops free), so RK4's end
        state and its dense midpoint are P s + sum_i Q_i g(e_i). Returns PT (46, 46+46+84)
        and (W0, Wm, W1, c): X = s @ PT + e0 @ W0 + em @ Wm + e1 @ W1 + c holds the end state,
        the midpoint state and the regime margins (start, midpoint, end; all must be > 0).
        """
        n_s = N_PLANT_STATES
        BTq, BTt = self._BT[:NQ], self._BT[NQ:NQ + 10]
        ETt = self._ET[:, :10] + self._ET[:, 10:20]  # tyre force rows (spring + damping)
        A = np.zeros((n_s, n_s))
        A[:ND, ND:NQ] = np.eye(ND)
        A[ND:NQ, :NQ] = (BTq + ETt @ BTt).T
        I, Z = np.eye(n_s), np.zeros((n_s, n_s))

        def lin(*terms):  # combination of (coefficient, tuple) pairs
            return tuple(sum(c * t[i] for c, t in terms) for i in range(4))

        def deriv(x, g):  # A x + g_slot
            return tuple([A @ x[0], A @ x[1], A @ x[2], A @ x[3]][i] + g[i] for i in range(4))

        s0 = (I, Z, Z, Z)
        g0, gm, g1 = (Z, I, Z, Z), (Z, Z, I, Z), (Z, Z, Z, I)
        k1 = deriv(s0, g0)
        k2 = deriv(lin((1.0, s0), (h / 2, k1)), gm)
        k3 = deriv(lin((1.0, s0), (h / 2, k2)), gm)
        k4 = deriv(lin((1.0, s0), (h, k3)), g1)
        new = lin((1.0, s0), (h / 6, k1), (h / 3, k2), (h / 3, k3), (h / 6, k4))
        mid = lin((1.0, s0), (5 * h / 24, k1), (h / 6, k2), (h / 6, k3), (-h / 24, k4))
        # Margins, linear in q and the excitation row: tyre force, cap, stops (both sides),
        # passive dampers within 99 % of the blow-off knee (both signs).
        ET = self._ET
        kv = ET[:, 24:28] * (self.c_pass / self.f_blowoff)  # c v / F_b (|.| < 1: linear)
        chk_q = np.hstack([ETt, 2.0 * ET[:, :10] - ET[:, 10:20], -ET[:, 20:24], ET[:, 20:24],
                           -kv, kv])
        f0 = self._tire_f0
        n_chk = chk_q.shape[1]  # 36

        # Everything the step adds is linear in its three excitation rows (e0, em, e1):
        # Uc = e0 @ W0 + em @ Wm + e1 @ W1 + u_const, built in cache-sized chunks below.
        n_row = rows.shape[1]
        Tg = np.zeros((n_row, n_s))  # g(e) = e @ Tg + gc
        Tg[:10, ND:NQ] = BTt
        Tg[10:20, ND:NQ] = BTt
        gc = np.zeros(n_s)
        gc[ND:NQ] = self._c0
        Tc = np.zeros((n_row, n_chk))  # margins' excitation part = e @ Tc + cc
        Tc[:10, :10] = Tc[10:20, :10] = np.eye(10)
        Tc[:10, 10:20] = 2.0 * np.eye(10)
        Tc[10:20, 10:20] = -np.eye(10)
        Tc[20:24, 20:24] = -np.eye(4)
        Tc[20:24, 24:28] = np.eye(4)
        g_kv = np.diag(self.c_pass / self.f_blowoff)  # row columns 24:28 hold v offsets (0)
        Tc[24:28, 28:32] = -g_kv
        Tc[24:28, 32:36] = g_kv
        cc = np.concatenate([-0.01 * f0, -0.01 * f0, np.full(16, 0.99)])
        Zc = np.zeros((n_row, n_chk))

        def block(nX: np.ndarray, mX: np.ndarray, own: np.ndarray, ends: tuple) -> np.ndarray:
            a, b = Tg @ nX.T, Tg @ mX.T
            return np.hstack([a, b, own, b[:, :NQ] @ chk_q + ends[0], a[:, :NQ] @ chk_q
                              + ends[1]])

        W0 = block(new[1], mid[1], Tc, (Zc, Zc))
        Wm = block(new[2], mid[2], Zc, (Tc, Zc))
        W1 = block(new[3], mid[3], Zc, (Zc, Tc))
        cn, cm = gc @ (new[1] + new[2] + new[3]).T, gc @ (mid[1] + mid[2] + mid[3]).T
        u_const = np.concatenate([cn, cm, cc, cm[:NQ] @ chk_q + cc, cn[:NQ] @ chk_q + cc])
        PT = np.hstack([new[0].T, mid[0].T, (chk_q.T @ s0[0][:NQ]).T,
                        (chk_q.T @ mid[0][:NQ]).T, (chk_q.T @ new[0][:NQ]).T])
        return np.ascontiguousarray(PT), (W0, Wm, W1, u_const)

    # -- integration --------------------------------------------------------------------------
    def simulate(self, exc: Excitation, hook: Hook | None = None,
                 state0: np.ndarray | None = None, affine: bool = True,
                 sub: int = 2) -> RawRun:
        """Integrate over the excitation's grid with RK4 at step sub * exc.dt.

        The excitation sample between two integration points is RK4's midpoint input; the
        state at those in-between samples is RK4's third-order dense output from the step's
        own stages (so a command change at t_k does not leak into [t_k-2, t_k)).

        Args:
            hook: hook(k, s) runs at every integration point k = 0, 2, 4, ... with the state s
                (46,) at t_k; a command it sets (set_command) is held over [t_k, t_k+2); a
                true return ends the run at sample k.
            state0: (46,) initial state (default initial_state()).
            affine: with passive dampers, no hook, no steering and no braking, a step whose
                start, midpoint and end states keep every tyre in contact (force above 1 % of
                static, damping part uncapped), every stop more than 1 % from engaging and
                every damper below 99 % of its blow-off knee is the RK4 step of the affine
                model in closed form (one matrix product: the same numbers to rounding); any
                other step is a full nonlinear one. False forces the stage-by-stage path.
            sub: samples per RK4 step: 2, or 1 (step exc.dt, midpoint input averaged from the
                two samples, hook at every sample: for an odd control period in samples).

        Returns:
            The run on exc's grid; if the hook ended it at k, samples 0..k only
            (``Excitation.head(k + 1)`` is then its grid).
        """
        if sub not in (1, 2):
            raise ValueError(f"sub must be 1 or 2 samples per RK4 step, got {sub!r}")
        h = sub * float(exc.dt)
        if not 0.0 < h <= STEP_MAX * (1 + 1e-9):
            raise ValueError(f"Excitation {exc.name!r}: dt = {exc.dt:g} s gives an RK4 step "
                             f"{sub}*dt outside (0, {STEP_MAX}] s (accuracy at the stiffest "
                             "mode)")
        if sub == 1:
            return self._simulate_every_sample(exc, hook, state0)
        rows = self.excitation_rows(exc)
        n = rows.shape[0]
        s, f, lateral, braking = self._start(exc, state0)
        S = np.empty((n, N_PLANT_STATES))
        # commands held per sample, written as they change (one slice per change, in the
        # step's own time): built from a list of changes at the end they would cost ~3 ms per
        # 30 s of 5 ms commands, a burst at every segment switch of a real-time plant node
        held = _HeldCommands(np.empty((n, 4)), 0, self._cmd.copy())
        last = n - 1
        k = 0
        if (affine and self.mode == "passive" and hook is None and not lateral
                and not braking and last >= 2):
            k, s = self._affine_steps(rows, h, f, s, S)
        while k + 2 <= last:
            if hook is not None and self._run_hook(hook, k, s, held):
                return _ended_at(k, s, S, held.commands, held.k, held.cmd, rows)
            S[k] = s
            S[k + 1], s = _rk4_step(f, s, rows[k], rows[k + 1], rows[k + 2], h)
            k += 2
        if hook is not None and self._run_hook(hook, k, s, held):
            return _ended_at(k, s, S, held.commands, held.k, held.cmd, rows)
        S[k] = s
        if k < last:  # odd number of intervals: one final half step, midpoint input averaged
            S[k + 1] = _rk4_half_step(f, s, rows[k], rows[k + 1], h)
        held.commands[held.k:] = held.cmd
        return RawRun(states=S, commands=held.commands, rows=rows)

    def _run_hook(self, hook: Hook, k: int, s: np.ndarray, held: _HeldCommands) -> bool:
        """Call the hook at integration point k; a command it set is held from sample k on
        (the one held before is written out up to k). True: the run ends at k."""
        before = self._cmd
        end = hook(k, s)
        if self._cmd is not before:
            held.commands[held.k:k] = held.cmd
            held.k, held.cmd = k, self._cmd.copy()
        return bool(end)

    def _affine_steps(self, rows: np.ndarray, h: float, f, s: np.ndarray,
                      S: np.ndarray) -> tuple[int, np.ndarray]:
        """The affine path of :meth:`simulate` (passive dampers, no hook): each 2-sample step in
        closed form while every tyre is in contact and no stop near (one matrix product), else
        a full RK4 step. Fills S up to the returned k; returns (k, state at k)."""
        last = rows.shape[0] - 1
        k = 0
        PT, (W0, Wm, W1, u_const) = self._affine_rk4(h, rows)
        n_s = N_PLANT_STATES
        chk = slice(2 * n_s, PT.shape[1])
        chunk = 128
        j = chunk
        # Preallocated buffers: fresh large temporaries cost page faults on this VM.
        buf = np.empty((chunk, PT.shape[1]))
        tmp = np.empty_like(buf)
        r_buf = np.empty((chunk, rows.shape[1]))
        while k + 2 <= last:
            if j == chunk:  # constants of the next `chunk` steps (cache-sized)
                m = min(chunk, (last - k) // 2)
                Uc, T, R = buf[:m], tmp[:m], r_buf[:m]
                R[...] = rows[k:k + 2 * m:2]
                np.matmul(R, W0, out=Uc)
                R[...] = rows[k + 1:k + 2 * m:2]
                Uc += np.matmul(R, Wm, out=T)
                R[...] = rows[k + 2:k + 2 * m + 1:2]
                Uc += np.matmul(R, W1, out=T)
                Uc += u_const
                j = 0
            S[k] = s
            X = s @ PT
            X += Uc[j]
            if X[chk].min() > 0.0:
                S[k + 1] = X[n_s:2 * n_s]
                s = X[:n_s]
            else:
                S[k + 1], s = _rk4_step(f, s, rows[k], rows[k + 1], rows[k + 2], h)
            k += 2
            j += 1
        return k, s

    def _start(self, exc: Excitation, state0: np.ndarray | None):
        """Initial state (checked), the derivative for this excitation and its (lateral,
        braking) flags: the common start of both run paths."""
        s = self.initial_state() if state0 is None else np.array(state0, dtype=float)
        if s.shape != (N_PLANT_STATES,):
            raise ValueError(f"state0 must have shape ({N_PLANT_STATES},), got {s.shape}")
        lateral = bool(np.any(exc.steer != 0.0) or np.any(s[I_YAW] != 0.0))
        braking = bool(np.any(exc.accel != 0.0))
        return s, self._derivative_fn(lateral, braking), lateral, braking

    def _simulate_every_sample(self, exc: Excitation, hook: Hook | None,
                               state0: np.ndarray | None) -> RawRun:
        """RK4 with step exc.dt, midpoint input = mean of the two samples (see simulate)."""
        h = float(exc.dt)
        rows = self.excitation_rows(exc)
        mids = 0.5 * (rows[:-1] + rows[1:])
        n = rows.shape[0]
        s, f, lateral, braking = self._start(exc, state0)
        S = np.empty((n, N_PLANT_STATES))
        CMD = np.empty((n, 4))
        h2, h6 = 0.5 * h, h / 6.0
        for k in range(n):
            end = hook(k, s) if hook is not None else None
            S[k] = s
            CMD[k] = self._cmd
            if end:
                return RawRun(states=S[:k + 1].copy(), commands=CMD[:k + 1].copy(),
                              rows=rows[:k + 1])
            if k == n - 1:
                break
            em = mids[k]
            k1 = f(s, rows[k])
            k2 = f(s + h2 * k1, em)
            k3 = f(s + h2 * k2, em)
            k4 = f(s + h * k3, rows[k + 1])
            s = s + h6 * (k1 + 2.0 * (k2 + k3) + k4)
        return RawRun(states=S, commands=CMD, rows=rows)

    # -- outputs ------------------------------------------------------------------------------
    def energy(self, s: np.ndarray) -> np.ndarray:
        """Mechanical energy (kinetic + springs + tyres + bump stops + gravity), flat road.

        Returns:
            (...) J at states s (..., 46); zero at static equilibrium, yaw plane not included.
        """
        g = self.geo
        q, dq = s[..., :ND], s[..., ND:NQ]
        ke = 0.5 * np.einsum("...i,ij,...j->...", dq, g.mass, dq)
        v_grav = -(q @ g.gravity_force)
        D = np.array([el.d for el in g.elements])
        k = np.array([el.k for el in g.elements])
        e = q @ D.T
        v_el = np.sum(-g.element_f0 * e + 0.5 * k * e * e, axis=-1)
        fs = g.tire_f0 - q @ g.tire_d.T * g.tire_k
        v_tire = np.sum(0.5 * np.maximum(fs, 0.0) ** 2 / g.tire_k - 0.5 * g.tire_f0 ** 2 / g.tire_k,
                        axis=-1)
        y = q @ g.damper_d.T
        pen = np.maximum(g.rattle_lo - y, 0.0) ** 3 + np.maximum(y - g.rattle_hi, 0.0) ** 3
        v_bump = g.bump_gain / 3.0 * np.sum(pen, axis=-1)
        return ke + v_grav + v_el + v_tire + v_bump

    def outputs(self, S: np.ndarray, rows: np.ndarray, commands: np.ndarray) -> dict:
        """Output signals for states S (n, 46), excitation rows (n, N_ROW), commands (n, 4) N.

        Returns:
            Dict: cab_acc (n, 3) m/s^2, b-pillar acceleration, cab frame x y z, gravity removed
            (relative accelerations from the Jacobian, vehicle a_x, the tractor's lateral
            acceleration at the point, centripetal terms of cab roll/pitch rate and tractor yaw
            rate; rotated by the cab's roll and pitch); ft (n, 10), fb, u, demand (n, 4) N;
            y (n, 4) m; v (n, 4) m/s; a_lat (n,) m/s^2 (tractor CoG); fy_wheel (n, 10) N.
        """
        g = self.geo
        out = self.forces(S, rows, commands)
        q, dq = S[:, :ND], S[:, ND:NQ]
        qdd = np.ascontiguousarray(out["ds"][:, ND:NQ])
        a = qdd @ g.bpillar.T
        acc = out["acc"]
        r1 = S[:, NQ + 1]
        omega = np.column_stack([dq[:, 9], dq[:, 10], r1])
        off = np.broadcast_to(g.bpillar_offset, omega.shape)
        a += np.cross(omega, np.cross(omega, off))
        a[:, 0] += rows[:, ROW_ACCEL]
        a[:, 1] += acc[:, 0] + acc[:, 1] * (g.x_tractor_cog - g.bpillar_xb)
        theta = np.column_stack([q[:, 9], q[:, 10], np.zeros(len(q))])
        cab_acc = a - np.cross(theta, a)
        if self.mode != "passive":
            demand = self.damper.target(commands, out["v"])
        else:
            demand = out["u"]
        return {"cab_acc": cab_acc, "ft": out["ft"], "fb": out["fb"], "y": out["y"],
                "v": out["v"], "u": out["u"], "demand": demand, "a_lat": acc[:, 0],
                "fy_wheel": out["fy_wheel"]}

    def trajectory(self, exc: Excitation, raw: RawRun, *, controller: str = "",
                   extra: dict[str, np.ndarray] | None = None, chunk: int = 512) -> Trajectory:
        """Every Trajectory field from run raw on exc (vectorised, in chunks that stay in cache)."""
        g, p = self.geo, self.params
        S, rows = raw.states, raw.rows
        n = S.shape[0]
        parts: dict[str, list[np.ndarray]] = {}
        for i in range(0, n, chunk):
            o = self.outputs(S[i:i + chunk], rows[i:i + chunk], raw.commands[i:i + chunk])
            for key, val in o.items():
                parts.setdefault(key, []).append(val)
        out = {key: np.concatenate(val) for key, val in parts.items()}
        q = S[:, :ND]
        y = out["y"]
        contact = (y < g.rattle_lo) | (y > g.rattle_hi)
        t = exc.t
        win = t >= exc.t_start
        starts = np.vstack([contact[:1], contact[1:] & ~contact[:-1]])
        per_wheel = np.sum(starts & win[:, None], axis=0)
        L = p.geometry.wheelbase
        steer = rows[:, ROW_STEER]
        ft = out["ft"]
        ex = {"tire_force": ft[:, :4], "trailer_tire_force_dyn": ft[:, 4:] - g.tire_f0[4:],
              "bumpstop_force": out["fb"], "bumpstop_contacts_per_wheel": per_wheel,
              "lateral_accel": out["a_lat"], "lateral_tire_force": out["fy_wheel"],
              "lateral_velocity": S[:, NQ].copy(), "trailer_yaw_rate": S[:, NQ + 2].copy(),
              "articulation": S[:, NQ + 3].copy(), "chassis_pitch": q[:, 5].copy(),
              "chassis_heave": q[:, 4].copy(), "cab_heave": q[:, 8].copy(), "steer": steer,
              "accel": rows[:, ROW_ACCEL].copy(), "command": raw.commands}
        if extra:
            ex.update(extra)
        return Trajectory(
            t=t.copy(), cab_acc=out["cab_acc"], cab_roll=q[:, 9].copy(),
            cab_pitch=q[:, 10].copy(), tire_force_dyn=ft[:, :4] - g.tire_f0[:4],
            susp_defl=y, susp_vel=out["v"], damper_force=out["u"],
            damper_demand=out["demand"], yaw_rate=S[:, NQ + 1].copy(),
            yaw_rate_ideal=rows[:, ROW_SPEED] * np.tan(steer) / L,
            speed=rows[:, ROW_SPEED].copy(),
            rattle_space=-g.rattle_lo.copy(), bumpstop_contacts=int(per_wheel.sum()),
            t_start=exc.t_start, scenario=exc.name, controller=controller, extra=ex)

    def run(self, exc: Excitation, controller: str = "") -> Trajectory:
        """Open-loop run of exc named controller (passive, or the fail-safe law / held command)."""
        return self.trajectory(exc, self.simulate(exc), controller=controller)
