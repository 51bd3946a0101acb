"""Clipped LQ (thesis Section 1.1.6, ref. [9]; Giorgetti et al. 2006: horizon-1 MPC of a
semi-active suspension is clipped LQ): design an LQ regulator on the design model as if the
damper were an ideal force actuator, then saturate its demand onto the passivity region.

Design (all in the normalised system of Eq. 2.12, states SI, u/u_max, y/y_max):

* plant: the semi-active relative system (c_b = 0, the dampers' force is the input), discretised
  with zero-order hold at Ts (Appendix B: 5 ms), x_{k+1} = Ad x_k + Bd u_k;
* cost: the MPC's own stage cost (Eq. 3.7-3.9 with Table B.1's weights, squared),
  sum_k y_k^T Q_y^2 y_k + rho^2 u_k^T Q_u^2 u_k with y_k = C x_k + D u_k, i.e.
  Q = C^T W C, N = C^T W D, R = D^T W D + rho^2 Q_u^2 (W = Q_y^2, the cross term N comes from the
  acceleration outputs' direct feedthrough);
* gain: the discrete algebraic Riccati equation with cross term, K = (R + Bd^T P Bd)^-1
  (Bd^T P Ad + N^T), u = -K x;
* delay: like the MPC (Eq. 3.1), the state is predicted tau_c ahead with the previous command,
  x0 = A^(tau_c) x + B^(tau_c) u_prev, and u = -K x0 (so horizon 1 of the MPC is this law).

Damper lag (option ``damper_lag``, as the MPC's own option): the plant's damper lags the demand
by a first-order lag tau (dampers.time_constant, Eq. in plant/damper.py) before saturating it.
With ``damper_lag=True`` the design system is augmented with the lagged demand w (normalised),
w' = (u - w) / tau, the outputs and the chassis see w instead of u (y = C x + D w), and the
controller keeps w from its own commands (it knows what it sent and when it acts):
w(t_i) = a(Ts - tau_c) w_act + (1 - a(Ts - tau_c)) u_{i-1}, a(h) = exp(-h / tau), where w_act
is w when u_{i-1} started to act; the prediction to t_i + tau_c is then the augmented ZOH step
with u_{i-1}, and its w part is the next w_act. Needs tau_c <= Ts.

The tuning knobs are rho (the input-weight scale; rho = 1 is the thesis's Q_u) and the vertical
cab acceleration weight Q_zc_ddot (the MPC's own Table 3.1 knob); the other weights are Table B.1's.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import scipy.linalg

from controller.baselines.common import BaselineBase, design_truck, options_from
from controller.design_model import DesignModel
from controller.mpc.settings import Weights
from dbc.timing import ACTUATION_DELAY, CYCLE
from plant.params import TruckParams
from plant.state import Measurement

# Tuned (hil/tuning.py, docs/baselines.md): input-weight scale rho and Q_zc_ddot (Table B.1: 18).
CLIPPED_LQ_RHO = 0.85
CLIPPED_LQ_Q_ZACC = 4.0
CLIPPED_LQ_DAMPER_LAG = True
TS = CYCLE  # s, Appendix B
TAU_C = ACTUATION_DELAY  # s, the wire's (dbc/timing.py)


def design_system(model: DesignModel, lag_tau: float | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Continuous (A, B, C, D) the LQ designs on: the normalised semi-active system (Eq. 2.12).

    Args:
        model: the design model (c_b = 0 is used).
        lag_tau: damper lag time constant, s: the system is augmented with the lagged demand
            w (22 + 4 states; then y = C x + D w and D_aug = 0); None: no lag state.

    Returns:
        (A, B, C, D): states SI (w normalised), inputs u/u_max, outputs y/y_max.
    """
    sys = model.normalised(cb=0.0)
    if lag_tau is None:
        return sys.A, sys.B, sys.C, sys.D
    if not (np.isfinite(lag_tau) and lag_tau > 0):
        raise ValueError(f"clipped-lq: damper lag time constant must be > 0 s, got {lag_tau!r}")
    n, m = sys.B.shape
    A = np.block([[sys.A, sys.B], [np.zeros((m, n)), -np.eye(m) / lag_tau]])
    B = np.vstack([np.zeros((n, m)), np.eye(m) / lag_tau])
    C = np.hstack([sys.C, sys.D])
    return A, B, C, np.zeros_like(sys.D)


def zoh(A: np.ndarray, B: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation (augmented matrix exponential).

    Args:
        A: (n, n); B: (n, m); dt: sample time, s.

    Returns:
        (Ad (n, n), Bd (n, m)).
    """
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n], aug[:n, n:] = A, B
    e = scipy.linalg.expm(aug * dt)
    return e[:n, :n], e[:n, n:]


def lq_gain(model: DesignModel, weights: Weights, ts: float = TS, rho: float = 1.0,
            lag_tau: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete LQ gain with cross term on the ZOH design system (module docstring).

    Args:
        weights: Table B.1 output and input weights (squared in the cost, Eq. 3.7).
        ts: sample time, s.
        rho: input-weight scale (1: the thesis's Q_u).
        lag_tau: damper lag time constant, s, or None (design_system).

    Returns:
        (K, Ad, Bd): K (4, n), normalised input per SI state (and per normalised lag state);
        Ad (n, n), Bd (n, 4); n = 22, or 26 with the lag.
    """
    if not (np.isfinite(rho) and rho > 0):
        raise ValueError(f"clipped-lq: rho must be positive, got {rho!r}")
    A, B, C, D = design_system(model, lag_tau)
    Ad, Bd = zoh(A, B, ts)
    W = np.diag(weights.outputs() ** 2)
    Q = C.T @ W @ C
    N = C.T @ W @ D
    R = D.T @ W @ D + (rho * weights.u) ** 2 * np.eye(D.shape[1])
    P = scipy.linalg.solve_discrete_are(Ad, Bd, Q, R, s=N)
    K = np.linalg.solve(R + Bd.T @ P @ Bd, Bd.T @ P @ Ad + N.T)
    return K, Ad, Bd


class ClippedLqController(BaselineBase):
    """LQ state feedback on the design model, clipped onto the passivity region."""

    name = "clipped-lq"

    def __init__(self, params: TruckParams, design: TruckParams | None = None, *,
                 rho: float | None = None, weights: Weights | None = None,
                 ts: float = TS, tau_c: float = TAU_C, damper_lag: bool | None = None) -> None:
        super().__init__(params, design)
        self.rho = CLIPPED_LQ_RHO if rho is None else float(rho)
        self.weights = weights or replace(Weights(), cab_z_acc=CLIPPED_LQ_Q_ZACC)
        self.u_max = self.model.maxima.u
        self.damper_lag = CLIPPED_LQ_DAMPER_LAG if damper_lag is None else bool(damper_lag)
        self.lag_tau = self.design_params.dampers.time_constant if self.damper_lag else None
        if self.damper_lag and not 0 <= tau_c <= ts:
            raise ValueError(f"clipped-lq: damper_lag needs 0 <= tau_c <= ts, got tau_c={tau_c}, "
                             f"ts={ts}")
        self.ts, self.tau_c = float(ts), float(tau_c)
        self.K, self.Ad, self.Bd = lq_gain(self.model, self.weights, ts, self.rho, self.lag_tau)
        A, B, _, _ = design_system(self.model, self.lag_tau)
        self.A_tau, self.B_tau = zoh(A, B, tau_c)
        self._w_act = np.zeros(4)  # normalised lagged demand when the previous command started

    def reset(self) -> None:
        """Forget the previous command and the lagged demand."""
        super().reset()
        self._w_act = np.zeros(4)

    def closed_loop(self) -> np.ndarray:
        """Ad - Bd K: the unclipped closed loop of the design model (for checks)."""
        return self.Ad - self.Bd @ self.K

    def demand(self, meas: Measurement, x: np.ndarray) -> np.ndarray:
        """LQ demand -K x0, x0 the state predicted tau_c ahead with the previous command: (4,) N
        before saturation (arguments as ``BaselineBase.demand``)."""
        u_prev = self._u_prev / self.u_max
        if self.lag_tau is None:
            z0 = self.A_tau @ x + self.B_tau @ u_prev
        else:
            a = np.exp(-(self.ts - self.tau_c) / self.lag_tau)
            w_now = a * self._w_act + (1 - a) * u_prev  # lagged demand at t_i
            z0 = self.A_tau @ np.concatenate([x, w_now]) + self.B_tau @ u_prev
            self._w_act = z0[x.size:]
        return -(self.K @ z0) * self.u_max


def lq_options(design: object = None) -> dict:
    """ClippedLqController keywords from a registry design_params.

    Args:
        design: options {'rho', 'cab_z_acc', 'damper_lag', 'tau_c' (s, the loop's actuation
            delay the state is predicted over), 'design_params'} (missing: the tuned defaults
            and dbc.timing.ACTUATION_DELAY), or a TruckParams / None (all defaults).

    Returns:
        Keywords rho, weights, damper_lag and tau_c.
    """
    opts = options_from(design)
    weights = replace(Weights(), cab_z_acc=float(opts.get("cab_z_acc", CLIPPED_LQ_Q_ZACC)))
    return {"rho": opts.get("rho"), "weights": weights, "damper_lag": opts.get("damper_lag"),
            "tau_c": float(opts.get("tau_c", TAU_C))}


def make_clipped_lq(params: TruckParams, design: object = None) -> ClippedLqController:
    """Registry factory of the clipped LQ.

    Args:
        design: the registry's design_params: a TruckParams to design from, or options
            {'rho', 'cab_z_acc', 'damper_lag', 'tau_c', 'design_params'} (lq_options).
    """
    return ClippedLqController(params, design_truck(design), **lq_options(design))
