"""Skyhook damping (Karnopp, Crosby & Harwood 1974), continuous ("modulated") semi-active form.

Ideal skyhook: a damper c_sky between the sprung mass and an inertial "sky", force on the sprung
mass -c_sky * v_s. A semi-active damper can only produce it when it dissipates, i.e. when the
force has the passive sign (u v_rel <= 0, thesis Eq. 1.2) -- here u = -c_sky v_s is passive iff
v_s * v_rel > 0. Otherwise the damper goes to its minimum (the lower limit F_lo of the region):

    u_i = -c_sky,i * v_s,i - c_p,i * v_rel,i   if v_s,i * v_rel,i > 0
    u_i =                  - c_p,i * v_rel,i   otherwise (c_p = 0: the region's lower limit)

v_s,i: absolute vertical velocity of the chassis point above damper i (common.CornerKinematics),
v_rel,i = d/dt y_i the measured damper velocity (positive = extension), u positive = expanding.
c_p is an optional passive damper in parallel with the skyhook one (Karnopp et al. 1974 analyse
skyhook together with a passive suspension damper); it keeps some wheel-hop damping when the
skyhook term is off. Both terms have the passive sign where they are non-zero. The final
PassivityRegion.saturate clips the demand into the damper's region (Algorithm 1).
"""

from __future__ import annotations

import numpy as np

from controller.baselines.common import ParallelPassiveBase, make_with_options
from controller.baselines.common import parallel_passive as parallel_passive
from plant.params import TruckParams

# Tuned (hil/tuning.py, docs/baselines.md): c_sky = SKYHOOK_RATIO * passive damping per damper,
# c_p = SKYHOOK_CP_RATIO * passive damping.
SKYHOOK_RATIO = 8.0
SKYHOOK_CP_RATIO = 0.0


def skyhook_demand(v_s: np.ndarray, v_rel: np.ndarray, c_sky: np.ndarray) -> np.ndarray:
    """Clipped skyhook force demand, (4,) N: -c_sky v_s where v_s v_rel > 0, else 0.

    Args:
        v_s: (4,) absolute vertical chassis-point velocity, m/s.
        v_rel: (4,) damper velocity, m/s.
        c_sky: (4,) skyhook coefficient, N*s/m.
    """
    v_s, v_rel = np.asarray(v_s, dtype=float), np.asarray(v_rel, dtype=float)
    return np.where(v_s * v_rel > 0, -np.asarray(c_sky) * v_s, 0.0)


class SkyhookController(ParallelPassiveBase):
    """Continuous skyhook on the four chassis corners."""

    name = "skyhook"

    def __init__(self, params: TruckParams, design: TruckParams | None = None, *,
                 c_sky: float | np.ndarray | None = None,
                 c_p: float | np.ndarray | None = None) -> None:
        super().__init__(params, design)
        self.c_sky = self.tuned_gain(c_sky, SKYHOOK_RATIO, "c_sky")
        self.c_p = self.tuned_gain(c_p, SKYHOOK_CP_RATIO, "c_p")

    def law(self, v_s: np.ndarray, v_u: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
        """Skyhook demand, (4,) N (arguments as ``ParallelPassiveBase.law``)."""
        return skyhook_demand(v_s, v_rel, self.c_sky)


def make_skyhook(params: TruckParams, design: object = None) -> SkyhookController:
    """Registry factory of skyhook.

    Args:
        design: the registry's design_params: a TruckParams to design from, or options
            {'c_sky', 'c_p'} in N*s/m (missing: the tuned defaults).
    """
    return make_with_options(SkyhookController, params, design, "c_sky", "c_p")
