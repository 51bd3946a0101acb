"""The measured truck state shared by plant, wire format and controller.

The order is the relative state of the controller's design model, thesis Eq. 2.10:

    x_DoF = [y_1..y_4, z_t - l_c*theta_t - z_c, phi_c - phi_tf, theta_c - theta_t,
             phi_tf - phi_tr, z_12, phi_12, z_34]
    x     = [x_DoF, d/dt x_DoF]          (22 states)

Reading of the garbled Eq. 2.10: the PDF shows ``z_t - z_c + l_c theta_t``; Eq. 2.9 writes the
cab mount deflection as ``z_t - l_c theta_t - z_c`` (cab ahead of the chassis CoG, pitch positive
nose-down), so we use that sign, consistent with Eq. 2.9.

Conventions (SI, used by every room): x forward, y left, z up; roll phi positive = left side up
(right-hand about x); pitch theta positive = nose down (right-hand about y). Wheel/damper order
FL, FR, RL, RR. Suspension deflection y_i = chassis point - axle point at damper i (positive =
extension); damper force u_i positive = expanding; a passive force satisfies u_i * v_i <= 0
(thesis Eq. 1.2). Absolute z, phi are measured from static equilibrium.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from plant.preview import RoadPreview

DOF_NAMES: tuple[str, ...] = (
    "defl_fl",  # y1, m
    "defl_fr",  # y2, m
    "defl_rl",  # y3, m
    "defl_rr",  # y4, m
    "cab_defl",  # z_t - l_c*theta_t - z_c, m
    "cab_roll_rel",  # phi_c - phi_tf, rad
    "cab_pitch_rel",  # theta_c - theta_t, rad
    "frame_twist",  # phi_tf - phi_tr, rad
    "front_axle_z",  # z_12, m
    "front_axle_roll",  # phi_12, rad
    "rear_axle_z",  # z_34, m
)
STATE_NAMES: tuple[str, ...] = DOF_NAMES + tuple(n + "_rate" for n in DOF_NAMES)
STATE_UNITS: tuple[str, ...] = ("m",) * 5 + ("rad",) * 3 + ("m", "rad", "m")
STATE_UNITS = STATE_UNITS + tuple(u + "/s" for u in STATE_UNITS)
N_STATES = len(STATE_NAMES)  # 22
N_DAMPERS = 4
DAMPER_NAMES: tuple[str, ...] = ("fl", "fr", "rl", "rr")

# Slices into the 22-vector.
DEFL = slice(0, 4)  # suspension deflections y1..y4, m
DEFL_RATE = slice(11, 15)  # damper velocities y5..y8 = d/dt y1..y4, m/s


@dataclass
class Measurement:
    """One sample of the measured state, as the controller sees it.

    t: sample time, s. seq: sequence number of the state (the command answering it carries it).
    x: (22,) state in STATE_NAMES order, SI units. speed: vehicle speed, m/s.
    preview: the newest road profile ahead of the front axle the preview sensor delivered by
    t (plant/preview.py), None without a preview sensor or when its profile is stale.
    """

    t: float
    x: np.ndarray
    speed: float = 0.0
    seq: int = 0
    extra: dict[str, float] = field(default_factory=dict)
    preview: RoadPreview | None = None

    @property
    def damper_velocity(self) -> np.ndarray:
        """(4,) damper relative velocities v_i = d/dt y_i, m/s (positive = extension)."""
        return self.x[DEFL_RATE]

    @property
    def deflection(self) -> np.ndarray:
        """(4,) suspension deflections y_i, m (positive = extension)."""
        return self.x[DEFL]
