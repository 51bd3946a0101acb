"""Steady-state Kalman filter on the augmented design model (controller/estimation/model.py).

Discrete model at the control period Ts (zero-order hold, Van Loan noise):

    z_{k+1} = Ad z_k + Bd u_k + v_k,   v_k ~ N(0, Qd)
    y_k     = C z_k + offset + e_k,     e_k ~ N(0, R)                                    (K.1)

u_k is the command acting over [t_k, t_k+1). The prior covariance P solves the DARE

    P = Ad (P - P C^T (C P C^T + R)^-1 C P) Ad^T + Qd                                  (K.2)

(scipy.linalg.solve_discrete_are), the gain is K = P C^T (C P C^T + R)^-1 and the posterior
covariance P+ = (I - K C) P. One cycle (predict, then correct with y_k):

    z_k = F z_{k-1} + H u_{k-1} + K (y_k - offset),  F = (I - K C) Ad, H = (I - K C) Bd  (K.3)

three matrix-vector products into preallocated buffers; everything else is built once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from controller.design_model import DesignModel
from controller.estimation.model import (
    AUG_STATE_NAMES,
    AugmentedModel,
    EstimatorSettings,
    augmented_model,
    discretise,
)
from plant.sensors.model import SensorModel


@dataclass(frozen=True)
class KalmanDesign:
    """Matrices of K.1-K.3 (SI). P_prior, P_post: (30, 30) steady-state covariances."""

    Ad: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    Qd: np.ndarray
    R: np.ndarray
    offset: np.ndarray
    K: np.ndarray
    P_prior: np.ndarray
    P_post: np.ndarray
    F: np.ndarray
    H: np.ndarray
    dt: float
    model: AugmentedModel
    state_names: tuple[str, ...] = AUG_STATE_NAMES

    @property
    def spectral_radius(self) -> float:
        """Largest |eigenvalue| of the error dynamics (I - K C) Ad (< 1: the filter is stable)."""
        return float(np.max(np.abs(np.linalg.eigvals(self.F))))


def kalman_gain(Ad: np.ndarray, C: np.ndarray, Qd: np.ndarray, R: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """The steady-state gain and prior covariance of K.2 by the DARE solver.

    Args:
        Ad: (n, n) discrete state matrix; C: (p, n) output matrix.
        Qd: (n, n) process noise covariance; R: (p, p) reading covariance (SI).

    Returns:
        (K, P): K (n, p) the gain P C^T (C P C^T + R)^-1, P (n, n) the prior covariance.
    """
    P = scipy.linalg.solve_discrete_are(Ad.T, C.T, Qd, R)
    P = 0.5 * (P + P.T)
    S = C @ P @ C.T + R
    K = np.linalg.solve(S, C @ P).T
    return K, P


def design_kalman(model: DesignModel, sensors: SensorModel,
                  settings: EstimatorSettings | None = None) -> KalmanDesign:
    """Discretise the augmented model (E.1-E.4) at ``settings.dt`` and solve K.2.

    Args:
        settings: the disturbance model and period (default ``EstimatorSettings()``, 5 ms).

    Returns:
        The 30-state filter: K.1's matrices, gain, covariances and K.3's F, H.
    """
    s = settings or EstimatorSettings()
    am = augmented_model(model, sensors, s)
    Ad, Bd, Qd = discretise(am, s.dt)
    K, P = kalman_gain(Ad, am.C, Qd, am.R)
    IKC = np.eye(Ad.shape[0]) - K @ am.C
    Pp = IKC @ P
    return KalmanDesign(Ad=Ad, Bd=Bd, C=am.C, Qd=Qd, R=am.R, offset=am.offset, K=K,
                        P_prior=P, P_post=0.5 * (Pp + Pp.T), F=np.ascontiguousarray(IKC @ Ad),
                        H=np.ascontiguousarray(IKC @ Bd), dt=s.dt, model=am)


class SteadyStateKalman:
    """K.3 cycle by cycle, without allocation: ``update(y, u_prev)`` returns the estimate."""

    def __init__(self, design: KalmanDesign) -> None:
        self.design = design
        self._F, self._H, self._K = design.F, design.H, np.ascontiguousarray(design.K)
        self._off = design.offset.copy()
        n, p = design.F.shape[0], design.K.shape[1]
        self.z = np.zeros(n)
        self._a = np.empty(n)
        self._b = np.empty(n)
        self._y = np.empty(p)

    def reset(self, z0: np.ndarray | None = None) -> None:
        """Start from z0 (30,) SI (default: static equilibrium, zero)."""
        self.z[:] = 0.0 if z0 is None else z0

    def update(self, y: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """One cycle of K.3.

        Args:
            y: (p,) readings of the KF channels, SI (gravity offset included).
            u_prev: (4,) N, FL FR RL RR, the command acting since the last call.

        Returns:
            (30,) estimate z, SI (a view: copy to keep).
        """
        np.subtract(y, self._off, out=self._y)
        np.dot(self._F, self.z, out=self._a)
        np.dot(self._H, u_prev, out=self._b)
        self._a += self._b
        np.dot(self._K, self._y, out=self._b)
        np.add(self._a, self._b, out=self.z)
        return self.z
