"""Road preview in the MPC's prediction (beyond the thesis: its Section 5 future work).

The thesis predicts with r = 0 (Eq. 3.3, M_R R dropped). With preview the road force at each
tractor tyre, w_l = k_t,l r_l + c_t,l r_l' (N; normalised w / u_max), is a known input of the
prediction over the first Np steps and held at its last value beyond (Eq. P.1):

    x_{k+1} = A x_k + B u_k + E w_k,   w_k = R_{1+min(k, Np-1)},   k = 0..Ny-1        (P.1)

with E = ZOH of B_w (controller/mpc/prediction.py, PredictionModel.road_input) over the step and
the outputs' direct road terms D_r. R (4 (Np + 1),) holds block 0 for the interval
[t_i, t_i + tau_c] (Eq. 3.1) and block 1 + k for step k, each the road force at the middle of its
interval. MpcFormulation treats R as extra columns of x0 (x0e = [x0, R]), so H is unchanged and
the per-cycle products only grow by R's columns.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from controller.design_model import StateSpace
from controller.mpc.prediction import PredictionModel


def preview_steps(settings: Any) -> int:
    """Np: preview steps of MpcSettings ``settings`` (0 without preview), at most Ny."""
    if settings.preview_s <= 0:
        return 0
    return min(int(math.ceil(settings.preview_s / settings.ts - 1e-9)), settings.ny)


def discretise_input(A: np.ndarray, E: np.ndarray, dt: float) -> np.ndarray:
    """ZOH input matrix of (A, E) over ``dt`` (s): the integral of exp(A s) E over [0, dt].

    Args:
        A: (n, n) continuous system matrix.
        E: (n, m) continuous input matrix.

    Returns:
        (n, m) the discrete input matrix.
    """
    n, m = E.shape
    return StateSpace(A, E, np.zeros((0, n)), np.zeros((0, m)), ("x",) * n, ("w",) * m,
                      ()).discretise(dt)[1]


def road_columns(model: Any, sys: StateSpace, iso: bool,
                 with_iso: Callable[[StateSpace], StateSpace]) -> tuple[np.ndarray, np.ndarray]:
    """(E, D_r): the normalised road-force input columns of the formulation's system.

    Args:
        model: DesignModel or PredictionModel of the formulation.
        sys: the formulation's system before its ISO filters, n states
            [x (22), road states, lag states].
        iso: whether the formulation appends the ISO filters (MpcSettings.iso_filters).
        with_iso: the function that appends them (augment.with_iso_filters).

    Returns:
        E (n', 4) and D_r (23, 4) per normalised road force (w / u_max, FL FR RL RR), n' = n
        plus the ISO filter states when ``iso``, else n.
    """
    pm = model if isinstance(model, PredictionModel) else PredictionModel(model)
    um, sy = pm.maxima.u, pm.maxima.outputs()
    n = sys.A.shape[0]
    E = np.zeros((n, 4))
    E[:22] = pm.road_input() * um
    Dr = pm.road_outputs() * um / sy[:, None]
    if not iso:
        return E, np.vstack([Dr, np.zeros((2, 4))])
    aug = with_iso(StateSpace(sys.A, E, sys.C, Dr, sys.state_names, ("w",) * 4,
                              sys.output_names))
    return aug.B, aug.D
