"""Groundhook damping (Valasek et al. 1997): a damper between the unsprung mass and the ground.

Ideal groundhook force on the axle -c_gnd * v_u; the damper pushes the axle with -u (u positive =
expanding pushes the chassis up and the axle down), so the demand is u = +c_gnd v_u. It is
passive (u v_rel <= 0) iff v_u * v_rel < 0; otherwise the damper goes to its minimum:

    u_i = +c_gnd,i * v_u,i - c_p,i * v_rel,i   if v_u,i * v_rel,i < 0
    u_i =                  - c_p,i * v_rel,i   otherwise (c_p = 0: the region's lower limit)

v_u,i: absolute vertical velocity of the axle point under damper i (common.CornerKinematics).
c_p: optional parallel passive damping (as in skyhook.py). Groundhook targets the tyre force
(wheel hop), not comfort.
"""

from __future__ import annotations

import numpy as np

from controller.baselines.common import ParallelPassiveBase, make_with_options
from plant.params import TruckParams

# Tuned (hil/tuning.py, docs/baselines.md): c_gnd = GROUNDHOOK_RATIO * passive damping.
GROUNDHOOK_RATIO = 12.0
GROUNDHOOK_CP_RATIO = 1.5


def groundhook_demand(v_u: np.ndarray, v_rel: np.ndarray, c_gnd: np.ndarray) -> np.ndarray:
    """Clipped groundhook force demand, (4,) N: +c_gnd v_u where v_u v_rel < 0, else 0.

    Args:
        v_u: (4,) absolute vertical axle-point velocity, m/s.
        v_rel: (4,) damper velocity, m/s.
        c_gnd: (4,) groundhook coefficient, N*s/m.
    """
    v_u, v_rel = np.asarray(v_u, dtype=float), np.asarray(v_rel, dtype=float)
    return np.where(v_u * v_rel < 0, np.asarray(c_gnd) * v_u, 0.0)


class GroundhookController(ParallelPassiveBase):
    """Continuous groundhook on the four axle corners."""

    name = "groundhook"

    def __init__(self, params: TruckParams, design: TruckParams | None = None, *,
                 c_gnd: float | np.ndarray | None = None,
                 c_p: float | np.ndarray | None = None) -> None:
        super().__init__(params, design)
        self.c_gnd = self.tuned_gain(c_gnd, GROUNDHOOK_RATIO, "c_gnd")
        self.c_p = self.tuned_gain(c_p, GROUNDHOOK_CP_RATIO, "c_p")

    def law(self, v_s: np.ndarray, v_u: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
        """Groundhook demand, (4,) N (arguments as ``ParallelPassiveBase.law``)."""
        return groundhook_demand(v_u, v_rel, self.c_gnd)


def make_groundhook(params: TruckParams, design: object = None) -> GroundhookController:
    """Registry factory of groundhook.

    Args:
        design: the registry's design_params: a TruckParams to design from, or options
            {'c_gnd', 'c_p'} in N*s/m (missing: the tuned defaults).
    """
    return make_with_options(GroundhookController, params, design, "c_gnd", "c_p")
