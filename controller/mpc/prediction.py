"""Our extensions of the MPC's prediction model (beyond thesis Section 3.1), all precomputed.

:func:`prediction_model` hands :class:`~controller.mpc.formulation.MpcFormulation` a proxy of the
design model whose systems differ from the thesis's in two optional ways; the formulation's
condensing (Eq. 3.3-3.4, 3.8-3.9) is unchanged, so every state-independent matrix (H, F, the
velocity and deflection rows, the passive emulation) includes them at start-up and the per-cycle
work stays the same products.

**Tail law** (``MpcSettings.tail``). Eq. 3.2 predicts beyond the input horizon (k > Nu) with the
*passive* truck (c_b = 1, u = 0). That tail is most of the 2 s horizon, so it acts as the
terminal cost of the MPC, and it prices every state as if the passive truck took over, whereas
the real successor is the controller itself. ``tail="lq"`` uses instead the truck under the
unconstrained discrete LQ law of the MPC's own cost (dual-mode MPC, the terminal controller of
Mayne et al. 2000, Automatica 36:789, Sec. 3.3):

    u_k = -K x_k,   K = (R + B^T P B)^-1 (B^T P A + N^T),
    P = A^T P A - (A^T P B + N)(R + B^T P B)^-1 (B^T P A + N^T) + Q               (T.1)

on the normalised c_b = 0 system (A, B) = discretised at Ts, Q = C^T W^2 C, N = C^T W^2 D,
R = r_s W_u^2 I + D^T W^2 D with W the output weights of Table B.1 / ``Weights`` and two
deviations, both settings: the ISO-filtered b-pillar weights (whose filter states the 22-state
law cannot feed back) stand in as weights ``tail_bpillar_scale`` x (Wk, Wd) on the unfiltered
b-pillar accelerations, and the input weight is raised by ``tail_r_scale`` (the real damper
cannot apply the active part of -K x, so a cautious tail law is the better cost-to-go). The
tail system is A - B K, C - D K (lag states, if modelled, then decay with u = 0 on top).

**Road force** (``MpcSettings.road``, :class:`RoadSettings`). The thesis predicts with r = 0
(no preview). Four disturbance states, the road force at each tyre

    w_l = k_t,l r_l + c_t,l r_l'        (N; normalised w_n = w / u_max)

enter where the road does (Eq. 2.6 with unit stiffness: x' = A x + B u + B_w w,
B_w = T [0; M^-1 G_r(1)] in the relative state of Eq. 2.11); the dynamic tyre-force outputs
(y9-12 = k(r - z) + c(r' - z') = C x + w) and the chassis acceleration rows (the road
feedthrough of Eq. 2.9) get their w terms. Over the horizon (offset-free MPC)

    w' = s - w / T_w,      s' = -s / T_s                                      (D.1)

(T_w = inf holds the road at its current height, T_w -> 0 is the thesis's r = 0; s, the road
force rate, is extrapolated over about T_s; no s states when T_s = 0). :class:`RoadEstimator`
estimates w each cycle from the one-step prediction error of the measured state (Eq. D.2).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import scipy.linalg

from controller.design_model import N_DOF, DesignModel, StateSpace, gr_matrix
from plant.state import N_STATES

N_ROAD = 4  # road-force states (one per tyre, FL FR RL RR)
TAILS = ("passive", "lq")


@dataclass(frozen=True)
class RoadSettings:
    """Road-force disturbance model (D.1) and estimator (D.2) parameters, s."""

    hold_s: float = float("inf")  # T_w: decay of the held road force (inf: hold)
    rate_s: float = 0.0  # T_s: extrapolation of the road-force rate (0: no rate states)
    filter_s: float = 0.0  # T_f: first-order low-pass of the estimate (0: none)
    rate_filter_s: float = 0.01  # low-pass of the rate estimate (rate_s > 0 only)

    def __post_init__(self) -> None:
        if not (self.hold_s > 0 and self.rate_s >= 0 and self.filter_s >= 0
                and self.rate_filter_s >= 0):
            raise ValueError(f"RoadSettings: need hold_s > 0 and rate_s, filter_s, "
                             f"rate_filter_s >= 0; got {self}")

    @property
    def n_states(self) -> int:
        """Road-force states: 4 (w_n), or 8 (w_n, s_n) with rate_s > 0."""
        return 2 * N_ROAD if self.rate_s > 0 else N_ROAD


def lq_tail_gain(sys0: StateSpace, w2: np.ndarray, wu2: float, ts: float,
                 r_scale: float = 1.0) -> np.ndarray:
    """The gain K of Eq. T.1 (u_n = -K x) for the normalised system ``sys0``.

    Args:
        sys0: the normalised c_b = 0 system, n states, 4 inputs u / u_max.
        w2: (n_outputs,) squared output weights, one per output row of sys0.
        wu2: squared input weight (Weights.u ** 2), scaled by ``r_scale``.
        ts: sampling time of the discretisation, s.

    Returns:
        (4, n) K.
    """
    A, B = sys0.discretise(ts)
    C, D = sys0.C, sys0.D
    Q = C.T @ (w2[:, None] * C)
    N = C.T @ (w2[:, None] * D)
    R = r_scale * wu2 * np.eye(B.shape[1]) + D.T @ (w2[:, None] * D)
    Q = 0.5 * (Q + Q.T)
    P = scipy.linalg.solve_discrete_are(A, B, Q, R, s=N)
    return np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A + N.T)


class PredictionModel:
    """DesignModel proxy for MpcFormulation: ``normalised(1.0)``, the system the formulation
    uses only for the tail (Eq. 3.2, k > Nu), is the truck under the tail gain K (if any), and
    every system carries the road-force states (if any): [x (22), w_n (4), s_n (4)].
    Everything else (params, maxima, b_pass, ...) is the wrapped model's."""

    def __init__(self, model: DesignModel, tail_gain: np.ndarray | None = None,
                 road: RoadSettings | None = None) -> None:
        self._model = model
        self.tail_gain = tail_gain
        self.road = road

    def __getattr__(self, name: str) -> Any:
        return getattr(self._model, name)

    def road_input(self) -> np.ndarray:
        """(22, 4) B_w: relative-state derivative per N of road force at each tyre, FL FR RL RR."""
        m = self._model
        Bw = np.vstack([np.zeros((N_DOF, 4)),
                        np.linalg.solve(m.mass_matrix, gr_matrix(np.ones(4), m.geometry))])
        return m.transformation() @ Bw

    def road_outputs(self) -> np.ndarray:
        """(21, 4) direct output terms per N of road force (SI outputs), FL FR RL RR."""
        Dr, _ = self._model.road_feedthrough(0.0)
        return Dr / self._model.k_pars[:4][None, :]

    def normalised(self, cb: float = 0.0) -> StateSpace:
        """The design model's normalised system (Eq. 2.12) with the tail law and road states.

        Args:
            cb: passive-damper scale c_b; 1.0 with a tail gain gives the tail system
                A - B K, C - D K.

        Returns:
            The system with states [x (22), w_n (4), s_n (4)] (road states only with ``road``).
        """
        m = self._model
        if cb == 1.0 and self.tail_gain is not None:
            s0 = m.normalised(0.0)
            K = self.tail_gain
            sys = replace(s0, A=s0.A - s0.B @ K, C=s0.C - s0.D @ K)
        else:
            sys = m.normalised(cb)
        if self.road is None:
            return sys
        um, sy = m.maxima.u, m.maxima.outputs()
        n, nu_in = sys.B.shape
        nr = self.road.n_states
        A = np.zeros((n + nr, n + nr))
        A[:n, :n] = sys.A
        A[:n, n:n + N_ROAD] = self.road_input() * um
        A[n:n + N_ROAD, n:n + N_ROAD] = -np.eye(N_ROAD) / self.road.hold_s
        if nr > N_ROAD:
            A[n:n + N_ROAD, n + N_ROAD:] = np.eye(N_ROAD)
            A[n + N_ROAD:, n + N_ROAD:] = -np.eye(N_ROAD) / self.road.rate_s
        B = np.vstack([sys.B, np.zeros((nr, nu_in))])
        C = np.hstack([sys.C, np.zeros((sys.C.shape[0], nr))])
        C[:, n:n + N_ROAD] = self.road_outputs() * um / sy[:, None]
        names = sys.state_names + tuple(f"road_w{i}" for i in range(N_ROAD)) \
            + tuple(f"road_s{i}" for i in range(nr - N_ROAD))
        return replace(sys, A=A, B=B, C=C, state_names=names)


def prediction_model(model: Any, settings: Any) -> Any:
    """The model MpcFormulation condenses, for MpcSettings ``settings``.

    Returns:
        ``model`` itself for the thesis's prediction (tail 'passive', no road states) or when it
        already is a PredictionModel, else a :class:`PredictionModel` with the LQ tail gain
        (Eq. T.1) and the road states ``settings`` asks for.
    """
    st = settings
    if isinstance(model, PredictionModel) or (st.tail == "passive" and st.road is None):
        return model
    K = None
    if st.tail == "lq":
        w = st.weights
        w2 = w.outputs().copy()
        w2[19] = np.hypot(w2[19], st.tail_bpillar_scale * w.bpillar_z_wk)
        w2[20] = np.hypot(w2[20], st.tail_bpillar_scale * w.bpillar_x_wd)
        K = lq_tail_gain(model.normalised(0.0), w2**2, w.u**2, st.ts, st.tail_r_scale)
    return PredictionModel(model, K, st.road)


class RoadEstimator:
    """Eq. D.2 for an MpcFormulation built with road states (indices 22 .. 22 + n_road).

    With the controller's augmented state at t_{i-1} (measured x, its own lag/filter states,
    road states zeroed) and the commands acting in [t_{i-1}, t_i] (u_{i-2} until
    t_{i-1} + tau_c, then u_{i-1}), the model predicts x^_i(w) = x^_i(0) + E w for a road force w
    held over the step; the interval's road force is the least-squares fit on the 11 velocity
    rows S (where a force acts first):

        w^ = P (x_i - x^_i(0)),   P = (S E)^+ S                                  (D.2)

    then w_f <- w_f + a (w^ - w_f), a = 1 - exp(-Ts / T_f), the rate s is the low-passed
    difference quotient of w_f, and the road state at t_i is w_f + (Ts / 2) s (the fit is the
    interval's average). Everything that looks like a force at the tyres (trailer dynamics,
    nonlinear springs) is lumped into w, which is the point of an offset-free prediction.
    """

    def __init__(self, formulation: Any, road: RoadSettings) -> None:
        f = formulation
        self.road = road
        self.ts = f.settings.ts
        self.nr = road.n_states
        i0 = N_STATES
        self.A1 = f._A_rest @ f.A_tau  # [x_{i-1}, z_{i-1}] -> x_i
        self.Bp = f._A_rest @ f.B_tau  # u_{i-2}, acting from t_{i-1}
        self.Bc = f._B_rest  # u_{i-1}, acting from t_{i-1} + tau_c
        E = self.A1[:i0, i0:i0 + N_ROAD]
        S = np.zeros((11, i0))
        S[:, 11:22] = np.eye(11)
        self.P = np.linalg.pinv(S @ E) @ S
        self.a = 1.0 - np.exp(-self.ts / road.filter_s) if road.filter_s > 0 else 1.0
        self.a_s = 1.0 - np.exp(-self.ts / road.rate_filter_s) if road.rate_filter_s > 0 else 1.0
        self.reset()

    def reset(self) -> None:
        """Forget the previous state and command; estimates back to zero."""
        self._xa_prev: np.ndarray | None = None
        self._u_pp = np.zeros(4)
        self.w = np.zeros(N_ROAD)  # filtered estimate (normalised road force)
        self.s = np.zeros(N_ROAD)  # its rate, 1/s
        self.w_raw = np.zeros(N_ROAD)  # last unfiltered fit (D.2)

    def update(self, x: np.ndarray, u_prev_n: np.ndarray) -> np.ndarray:
        """Eq. D.2: the road states at t_i from the measured state.

        Args:
            x: (22,) measured relative state x_i, SI.
            u_prev_n: (4,) u_{i-1} / u_max, the command acting from t_{i-1} + tau_c.

        Returns:
            (n_road,) normalised road states at t_i: w (4,), then s (4,) 1/s with rate states.
        """
        if self._xa_prev is not None:
            pred = self.A1 @ self._xa_prev + self.Bp @ self._u_pp + self.Bc @ u_prev_n
            self.w_raw = self.P @ (x - pred[:N_STATES])
            w_old = self.w
            self.w = w_old + self.a * (self.w_raw - w_old)
            if self.nr > N_ROAD:
                self.s = self.s + self.a_s * ((self.w - w_old) / self.ts - self.s)
        self._u_pp = np.array(u_prev_n, dtype=float)
        if self.nr == N_ROAD:
            return self.w.copy()
        return np.concatenate([self.w + 0.5 * self.ts * self.s, self.s])

    def remember(self, x: np.ndarray, z: np.ndarray) -> None:
        """Keep [x_i (22,), z_i (n_internal,)] (road part zeroed) for the next prediction."""
        xa = np.concatenate([x, z])
        xa[N_STATES:N_STATES + self.nr] = 0.0
        self._xa_prev = xa
