"""Two reference controllers that make the loop testable without an MPC.

PassiveController emulates the passive damper from the measured damper velocity
(u_i = -c_pass,i * v_i, c_pass = suspension.front_damping / rear_damping); through the
semi-active damper it becomes "the passive damper clipped into the passivity region".
ConstantForceController is an open-loop constant demand (N per damper), which the damper's
Algorithm-1 saturation maps onto the region (e.g. 0 N gives the region's lower limit).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from plant.damper import passive_coefficients
from plant.params import TruckParams
from plant.state import N_DAMPERS, Measurement


@dataclass
class PassiveController:
    """u = -c_pass * v from the measured damper velocities (FL, FR, RL, RR)."""

    coefficients: np.ndarray  # (4,) N*s/m
    name: str = "passive"

    @classmethod
    def from_params(cls, params: TruckParams) -> PassiveController:
        """The passive damper of truck ``params`` (suspension front/rear damping, N s/m)."""
        return cls(passive_coefficients(params))

    def reset(self) -> None:
        """Stateless."""

    def command(self, meas: Measurement) -> np.ndarray:
        """(4,) N, FL FR RL RR: -c_pass * v at the measured damper velocities (m/s) of ``meas``."""
        return -self.coefficients * meas.damper_velocity


@dataclass
class ConstantForceController:
    """Open-loop constant force demand, N (scalar for all four dampers, or four values)."""

    force: np.ndarray | float | list[float] = field(default_factory=lambda: np.zeros(N_DAMPERS))
    name: str = "constant"

    def __post_init__(self) -> None:
        f = np.broadcast_to(np.asarray(self.force, dtype=float), (N_DAMPERS,)).copy()
        if not np.all(np.isfinite(f)):
            raise ValueError(f"ConstantForceController: force must be finite, got {f}")
        self.force = f

    def reset(self) -> None:
        """Stateless."""

    def command(self, meas: Measurement) -> np.ndarray:
        """(4,) N, FL FR RL RR: a copy of the constant demand, whatever ``meas``."""
        return np.array(self.force, dtype=float)
