"""What a load case feeds the plant: road heights under every wheel and the driver's inputs.

A scenario (plant/scenarios.py) builds an ``Excitation`` on the plant's own time grid; the plant
(plant/truck.py) reads it sample by sample. Keeping it as precomputed arrays keeps the plant's
step free of any scenario logic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Column order of Excitation.road / road_rate: tractor FL, FR, RL, RR, then trailer axles 1..3
# (front to rear), left and right.
WHEEL_NAMES: tuple[str, ...] = (
    "fl", "fr", "rl", "rr", "t1l", "t1r", "t2l", "t2r", "t3l", "t3r",
)
N_WHEELS = len(WHEEL_NAMES)


@dataclass
class Excitation:
    """Time histories on a uniform grid t[k] = k * dt (N samples).

    road: (N, 10) m road height under each wheel (WHEEL_NAMES order), 0 = flat.
    road_rate: (N, 10) m/s time derivative of road (for tire damping).
    speed: (N,) m/s vehicle speed (x forward). accel: (N,) m/s^2 longitudinal acceleration
    demand (negative = braking; consistent with d/dt speed). steer: (N,) rad front wheel steer
    angle (positive = to the left). t_start: s, metrics use t >= t_start (5 s settling).
    """

    name: str
    dt: float
    t: np.ndarray
    road: np.ndarray
    road_rate: np.ndarray
    speed: np.ndarray
    accel: np.ndarray
    steer: np.ndarray
    t_start: float = 5.0

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        shapes = {"road": (n, N_WHEELS), "road_rate": (n, N_WHEELS), "speed": (n,),
                  "accel": (n,), "steer": (n,)}
        for key, shape in shapes.items():
            got = getattr(self, key).shape
            if got != shape:
                raise ValueError(
                    f"Excitation {self.name!r}: {key} has shape {got}, expected {shape}")
        if n > 1 and not np.allclose(np.diff(self.t), self.dt, rtol=1e-9, atol=1e-12):
            raise ValueError(
                f"Excitation {self.name!r}: t is not a uniform grid with step {self.dt}")

    def head(self, n: int) -> Excitation:
        """The first ``n`` samples (a run that ended early), same name, step and t_start."""
        if not 1 <= n <= self.t.shape[0]:
            raise ValueError(f"Excitation {self.name!r}: head({n}) outside 1..{self.t.shape[0]}")
        return Excitation(self.name, self.dt, self.t[:n], self.road[:n], self.road_rate[:n],
                          self.speed[:n], self.accel[:n], self.steer[:n], self.t_start)

    @property
    def duration(self) -> float:
        """Time of the last sample, s (0 for an empty grid)."""
        return float(self.t[-1]) if self.t.size else 0.0
