"""The semi-active damper's force-velocity passivity region (thesis Fig. 1.4a, Eq. 2.1, Alg. 1).

Thesis Eq. 2.1 is a heuristic quartic inequality whose text is garbled in the PDF. We use a
documented equivalent with the properties the thesis names (Section 1.1.5, Fig. 1.4a):
quadrants 2 and 4 only (u * v <= 0), a linear lower limit and a saturating upper limit:

    F_lo(v) = c_min * |v|                                  (linear lower limit)
    F_hi(v) = f_max * tanh(c_max * |v| / f_max)             (saturating high-damping limit)
    admissible u:  u = -sign(v) * F,  F_lo(v) <= F <= F_hi(v)
    (u = 0 at v = 0: zero throat, p_t = 0)

Algorithm 1 (saturation of a demanded force onto the region) is then the projection along u at
fixed v: clip the magnitude into [F_lo, F_hi] with the passive sign; a demand of the active sign
maps to the nearest admissible force, F_lo(v). All functions are vectorised over numpy arrays.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PassivityRegion:
    """Force-velocity region of one semi-active damper. c in N*s/m, f_max in N."""

    c_min: float
    c_max: float
    f_max: float

    @classmethod
    def from_params(cls, dampers) -> PassivityRegion:  # dampers: plant.params.DamperParams
        """The region of ``dampers``: c_min, c_max (N*s/m) and f_max (N)."""
        return cls(c_min=dampers.c_min, c_max=dampers.c_max, f_max=dampers.f_max)

    def magnitude_bounds(self, v: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Admissible force magnitudes F_lo <= F <= F_hi at damper velocity v.

        Args:
            v: damper velocity, m/s (any shape).

        Returns:
            (F_lo, F_hi), N, >= 0, each of v's shape.
        """
        speed = np.abs(np.asarray(v, dtype=float))
        lo = self.c_min * speed
        hi = self.f_max * np.tanh(self.c_max * speed / self.f_max)
        return np.minimum(lo, hi), hi

    def bounds(self, v: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        """Signed bounds of the admissible force at velocity v (passive sign; 0 at v = 0).

        Args:
            v: damper velocity, m/s (any shape).

        Returns:
            (u_min, u_max), N, each of v's shape.
        """
        lo, hi = self.magnitude_bounds(v)
        s = -np.sign(np.asarray(v, dtype=float))  # passive sign; 0 at v = 0
        a, b = s * lo, s * hi
        return np.minimum(a, b), np.maximum(a, b)

    def saturate(self, v: np.ndarray | float, u_des: np.ndarray | float) -> np.ndarray:
        """Algorithm 1: the admissible force nearest to the demand u_des at velocity v.

        Args:
            v: damper velocity, m/s.
            u_des: demanded force, N (broadcast with v).

        Returns:
            Force, N: u_des clipped into bounds(v).
        """
        u_min, u_max = self.bounds(v)
        return np.clip(np.asarray(u_des, dtype=float), u_min, u_max)

    def margin(self, v: np.ndarray | float, u: np.ndarray | float) -> np.ndarray:
        """Distance of u inside the region at v: >= 0 inside, < 0 outside (violation).

        Args:
            v: damper velocity, m/s.
            u: force, N (broadcast with v).

        Returns:
            min(u - u_min, u_max - u), N.
        """
        u_min, u_max = self.bounds(v)
        u = np.asarray(u, dtype=float)
        return np.minimum(u - u_min, u_max - u)

    def contains(self, v: np.ndarray | float, u: np.ndarray | float,
                 tol: float = 1e-9) -> np.ndarray:
        """True where force u (N) is admissible at velocity v (m/s) within tol (N)."""
        return self.margin(v, u) >= -tol
