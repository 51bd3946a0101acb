"""The MPC's own objective evaluated along a plant run, including the ISO-filtered terms.

``hil.tuning.mpc_stage_cost`` scores the 21 design-model outputs (Eq. 3.7-3.9) but not the
ISO 2631 Wk / Wd-filtered b-pillar accelerations that the tuned preset weights most heavily
(``Weights.bpillar_z_wk``, ``bpillar_x_wd``; MpcSettings.iso_filters). :func:`iso_terms` adds
them: the b-pillar accelerations of the design model (normalised, y = C x + D u from the
measured states and the applied forces, rows 19-20) through the same filter fits the prediction
uses (formulation.WK_FIT / WD_FIT), discretised with a zero-order hold at the controller period,
squared and weighted. ``hil.tuning.mpc_objective_on_plant(..., iso=True)`` adds them to the
closed-loop score (the run and the judging belong to ``hil``; ``python -m
hil.objective_table`` prints the table of docs/control.md, "The MPC's own objective evaluated
on the plant").
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from controller.design_model import build_design_model
from controller.mpc.augment import WD_FIT, WK_FIT, Y_BP_X, Y_BP_Z, tf2ss
from controller.mpc.settings import Weights
from plant.params import TruckParams, load_params


def iso_terms(states: np.ndarray, forces: np.ndarray, ts: float, weights: Weights,
              design: TruckParams | None = None) -> np.ndarray:
    """Per-sample ISO terms of the MPC objective along a plant run.

    (W_k a_z,wk)^2 + (W_d a_x,wd)^2 of the normalised b-pillar accelerations filtered by the
    Wk / Wd fits (filter states start at zero at the first sample).

    Args:
        states: (n, 22) relative states, SI (plant/state.py order).
        forces: (n, 4) N, FL FR RL RR, the damper forces applied.
        ts: sample time of the run, s (the zero-order hold of the filters).
        weights: Weights.bpillar_z_wk, bpillar_x_wd (a 0 weight skips its filter).
        design: the design model's truck (default: the loaded one).

    Returns:
        (n,) the weighted, squared filtered terms.
    """
    model = build_design_model(design if design is not None else load_params())
    sys = model.relative(cb=0.0)
    y = (states @ sys.C.T + forces @ sys.D.T) / model.maxima.outputs()
    out = np.zeros(len(states))
    for row, fit, w in ((Y_BP_Z, WK_FIT, weights.bpillar_z_wk),
                        (Y_BP_X, WD_FIT, weights.bpillar_x_wd)):
        if w == 0:
            continue
        A, B, C, D = tf2ss(*fit)
        n = A.shape[0]
        aug = np.zeros((n + 1, n + 1))
        aug[:n, :n], aug[:n, n] = A, B
        E = scipy.linalg.expm(aug * ts)
        Ad, Bd = E[:n, :n], E[:n, n]
        xf = np.zeros(n)
        f = np.empty(len(states))
        for k, yk in enumerate(y[:, row]):
            f[k] = C @ xf + D * yk
            xf = Ad @ xf + Bd * yk
        out += (w * f) ** 2
    return out
