"""Hybrid skyhook-groundhook (Ahmadian, Song & Reichert 2004), the de-facto standard
(thesis Section 1.1.6):

    sigma_sky = v_s  if v_s v_rel > 0 else 0
    sigma_gnd = v_u  if v_u v_rel < 0 else 0
    u_i = G_i * ( -alpha * sigma_sky + (1 - alpha) * sigma_gnd ) - c_p,i * v_rel,i

alpha in [0, 1] blends pure skyhook (alpha = 1, c_sky = G) and pure groundhook (alpha = 0,
c_gnd = G). Both terms have the passive sign where they are non-zero, so the sum does too; the
final saturation clips it into the damper region (lower limit where all terms vanish). c_p is
the optional parallel passive damping of skyhook.py.
"""

from __future__ import annotations

import numpy as np

from controller.baselines.common import BaselineBase, options_from, per_damper
from controller.baselines.groundhook import groundhook_demand
from controller.baselines.skyhook import parallel_passive, skyhook_demand
from plant.params import TruckParams
from plant.state import DEFL_RATE, Measurement

# Tuned (hil/tuning.py, docs/baselines.md): G = HYBRID_RATIO * passive damping, blend alpha.
HYBRID_RATIO = 6.0
HYBRID_ALPHA = 0.9
HYBRID_CP_RATIO = 0.0


def hybrid_demand(v_s: np.ndarray, v_u: np.ndarray, v_rel: np.ndarray, gain: np.ndarray,
                  alpha: float) -> np.ndarray:
    """Hybrid force demand: alpha * skyhook(G) + (1 - alpha) * groundhook(G).

    Args:
        v_s, v_u: (4,) absolute vertical chassis- and axle-point velocities, m/s.
        v_rel: (4,) damper velocity, m/s.
        gain: (4,) G, N*s/m.
        alpha: blend in [0, 1] (1: pure skyhook).

    Returns:
        (4,) N.
    """
    return alpha * skyhook_demand(v_s, v_rel, gain) + (1.0 - alpha) * groundhook_demand(
        v_u, v_rel, gain)


class HybridController(BaselineBase):
    """Hybrid skyhook-groundhook on the four corners."""

    name = "hybrid"

    def __init__(self, params: TruckParams, design: TruckParams | None = None, *,
                 gain: float | np.ndarray | None = None, alpha: float | None = None,
                 c_p: float | np.ndarray | None = None) -> None:
        super().__init__(params, design)
        self.c_p = per_damper(HYBRID_CP_RATIO * self.b_pass if c_p is None else c_p, "c_p")
        self.gain = per_damper(HYBRID_RATIO * self.b_pass if gain is None else gain, "gain")
        self.alpha = HYBRID_ALPHA if alpha is None else float(alpha)
        if not 0.0 <= self.alpha <= 1.0:
            raise ValueError(f"hybrid: alpha must be in [0, 1], got {self.alpha}")

    def demand(self, meas: Measurement, x: np.ndarray) -> np.ndarray:
        """Hybrid plus parallel passive demand: (4,) N before saturation
        (arguments as ``BaselineBase.demand``)."""
        v_s, v_u = self.kin.velocities(x)
        v_rel = x[DEFL_RATE]
        return hybrid_demand(v_s, v_u, v_rel, self.gain, self.alpha) + parallel_passive(
            v_rel, self.c_p)


def make_hybrid(params: TruckParams, design: object = None) -> HybridController:
    """Registry factory of the hybrid.

    Args:
        design: the registry's design_params: a TruckParams to design from, or options
            {'gain', 'c_p'} in N*s/m and 'alpha' (missing: the tuned defaults).
    """
    opts = options_from(design)
    return HybridController(params, design if isinstance(design, TruckParams) else None,
                            gain=opts.get("gain"), alpha=opts.get("alpha"), c_p=opts.get("c_p"))
