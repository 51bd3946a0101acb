"""Active LQ: the clipped LQ's design (controller/baselines/clipped_lq.py: damper-lag design
system, the tuned rho and Q_zc_ddot) driving an ideal force actuator, without clipping.

This is a physical reference, not a semi-active controller (issue 17, item 1): the demand is
sent as the LQ computes it, whatever its sign against the damper velocity, and the plant's
``dampers="active"`` actuator (plant/damper.py) lags it with the dampers' time constant and
clips it to +-f_max. ``actuator = "active"`` declares that (controller/base.py), so
hil.offline.run_closed_loop, ``truck-hil evaluate`` and the campaign engine fit the active
actuator, and the controller daemon refuses it (its safety layer only passes forces inside the
passivity region anyway). The controller's own lag model tracks the demand it sent, which is the
plant's lag state before the force limit. A non-finite state or demand falls back to the
passive emulation of the base class, as every baseline.
"""

from __future__ import annotations

import numpy as np

from controller.base import ACTIVE
from controller.baselines.clipped_lq import ClippedLqController, lq_options
from controller.baselines.common import design_truck
from plant.params import TruckParams

ACTUATOR = ACTIVE  # read by controller.baselines.actuator without building the controller


class ActiveLqController(ClippedLqController):
    """LQ state feedback on the design model for an ideal force actuator (no passivity clip)."""

    name = "active-lq"
    actuator = ACTUATOR

    def limit(self, v: np.ndarray, u_des: np.ndarray) -> np.ndarray:
        """The command for demand u_des: the demand as it is (no passivity region).

        Args:
            v: (4,) damper velocity, m/s (unused).
            u_des: (4,) demand, N.

        Returns:
            (4,) N, a copy of u_des.
        """
        return np.array(u_des, dtype=float)


def make_active_lq(params: TruckParams, design: object = None) -> ActiveLqController:
    """Registry factory of the active LQ.

    Args:
        design: the registry's design_params: a TruckParams to design from, or options
            {'rho', 'cab_z_acc', 'damper_lag', 'tau_c', 'design_params'} (clipped-lq's
            options and tuned defaults).
    """
    return ActiveLqController(params, design_truck(design), **lq_options(design))
