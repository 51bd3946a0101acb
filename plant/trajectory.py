"""Time histories a plant run produces; the input of every metric and plot in hil/."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class Trajectory:
    """Sampled outputs of one closed-loop run (N samples at the plant's output rate, >= 500 Hz).

    All arrays are SI. Four-wheel arrays are (N, 4) in FL, FR, RL, RR order (tractor wheels).
    """

    t: np.ndarray  # (N,) s
    cab_acc: np.ndarray  # (N, 3) m/s^2 at the cab b-pillar point, cab frame, x/y/z, gravity removed
    cab_roll: np.ndarray  # (N,) rad, absolute cab roll
    cab_pitch: np.ndarray  # (N,) rad, absolute cab pitch
    tire_force_dyn: np.ndarray  # (N, 4) N, dynamic tire force (vertical force minus static)
    susp_defl: np.ndarray  # (N, 4) m, suspension deflection at the dampers (positive extension)
    susp_vel: np.ndarray  # (N, 4) m/s, damper velocity
    damper_force: np.ndarray  # (N, 4) N, force the damper applied
    damper_demand: np.ndarray  # (N, 4) N, force the controller demanded
    yaw_rate: np.ndarray  # (N,) rad/s, tractor yaw rate
    yaw_rate_ideal: np.ndarray  # (N,) rad/s, thesis Eq. 1.1: v_x * tan(steer) / (l_t1 + l_t2)
    speed: np.ndarray  # (N,) m/s
    rattle_space: np.ndarray  # (4,) m, compression travel to the bump stop at each damper
    bumpstop_contacts: int  # number of distinct bump-stop contact events (any wheel)
    t_start: float = 5.0  # s, metrics use t >= t_start (thesis: 5 s settling)
    scenario: str = ""
    controller: str = ""
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def window(self) -> np.ndarray:
        """(N,) boolean mask of the samples used for metrics (t >= t_start)."""
        return self.t >= self.t_start
