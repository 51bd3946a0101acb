"""The four tractor dampers: semi-active (passivity region, lag, fail-safe), passive, or an
ideal active force actuator (offline reference only).

Semi-active damper (thesis Section 2.1.2, Fig. 1.4a, Alg. 1), per damper i:

    dw_i/dt = (d_i - w_i) / tau        first-order lag of the demand (dampers.time_constant)
    u_i     = saturate(v_i, w_i)        Algorithm 1 at the *current* damper velocity v_i

where d_i is the valid controller demand, or, when no valid command is present (NaN/inf, or
before the first command arrives), the fail-safe demand ``-dampers.failsafe_coefficient * v_i``.
Lagging the demand and saturating afterwards models the MR fluid's field build-up while
guaranteeing passivity at every instant (u_i * v_i <= 0): the damper can only dissipate, however
the lagged demand and the velocity evolve. ``saturate_fast`` is the same projection as
``PassivityRegion.saturate`` written with fewer numpy calls for the integrator's inner loop
(tests cross-check the two).

Passive damper (the passive reference truck), digressive with an ideal blow-off valve, no lag:

    u_i = -clip(c_pass,i * v_i, -F_b, F_b)
        = -c_pass,i v_i                      for |v_i| <= v_k = F_b / c_pass,i
        = -sign(v_i) F_b                     beyond the knee v_k

with c_pass = suspension front_damping (FL, FR) / rear_damping (RL, RR) and F_b =
suspension.damper_blowoff_force. Why this curve: real passive dampers are digressive, a
blow-off (relief) valve limits the force at high piston speed (Dixon, The Shock Absorber
Handbook); a linear, unlimited 15 kN*s/m damper would give 41 kN at the 2.7 m/s of the
double bump. Two slopes rather than a smooth F_b tanh(c v / F_b): the curve is *exactly* the
linear damper below the knee, so the small-amplitude dynamics, their linearisation at v = 0
(c_pass) and the closed-form affine RK4 steps of the passive plant (plant/truck.py) are
unchanged wherever |v| < v_k (all of the random road); the flat part (slope 0) is the limit
of the public degressive truck curves (slope 1-3 kN*s/m at 1 m/s, falling) and lets the
loader check that the semi-active upper limit covers the curve at *every* velocity
(plant/params/loader.py). Parameters and sources: tractor_semitrailer.yaml.

Ideal active actuator (``dampers="active"``, the physical upper bound of issue 17; offline
only: the HIL plant node has no such damper and the controller daemon refuses active-only
controllers), per damper i:

    dw_i/dt = (d_i - w_i) / tau        the same lag and the same fail-safe demand d_i as above
    u_i     = clip(w_i, -f_max, f_max)  a force source: no passivity limit, only the force limit

Fail-safe law vs the passive curve: the fail-safe demand -failsafe_coefficient * v, saturated
onto the passivity region, equals the passive curve below the knee (same coefficient, covered
region) and exceeds it by at most f_max - F_b above the knee (the upper limit caps it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from plant.damper_region import PassivityRegion
from plant.params import TruckParams

DAMPER_MODES = ("semi-active", "passive", "active")


def passive_coefficients(params: TruckParams) -> np.ndarray:
    """Passive damping coefficients c_pass of the four tractor dampers.

    Returns:
        (4,) N*s/m, FL FR RL RR: suspension.front_damping (FL, FR), rear_damping (RL, RR).
    """
    s = params.suspension
    return np.array([s.front_damping, s.front_damping, s.rear_damping, s.rear_damping])


def passive_blowoff_forces(params: TruckParams) -> np.ndarray:
    """Blow-off force F_b of the four passive dampers.

    Returns:
        (4,) N, FL FR RL RR: suspension.damper_blowoff_force for each.
    """
    return np.full(4, params.suspension.damper_blowoff_force)


def passive_force(v: np.ndarray, c_pass: np.ndarray, f_blowoff: np.ndarray) -> np.ndarray:
    """Passive damper force u = -clip(c_pass v, -F_b, F_b) (digressive, ideal blow-off valve).

    Args:
        v: (..., 4) damper velocity, m/s (positive = extension).
        c_pass: (4,) damping coefficients, N*s/m (passive_coefficients).
        f_blowoff: (4,) blow-off forces F_b, N (passive_blowoff_forces).

    Returns:
        (..., 4) force, N (positive = expanding).
    """
    return -np.clip(c_pass * np.asarray(v, dtype=float), -f_blowoff, f_blowoff)


def active_force(w: np.ndarray, f_max: float) -> np.ndarray:
    """Ideal active actuator: the lagged demand clipped to +-f_max (no passivity limit).

    Args:
        w: (..., 4) lagged demand, N.
        f_max: force limit, N.

    Returns:
        (..., 4) force, N.
    """
    return np.clip(np.asarray(w, dtype=float), -f_max, f_max)


@dataclass(frozen=True)
class SemiActiveDamper:
    """Vectorised model of the four semi-active dampers (all arrays broadcast over (..., 4))."""

    region: PassivityRegion
    time_constant: float  # s
    failsafe_coefficient: float  # N*s/m

    @classmethod
    def from_params(cls, params: TruckParams) -> SemiActiveDamper:
        """The dampers of ``params.dampers``: region, lag time constant, fail-safe coefficient."""
        d = params.dampers
        return cls(PassivityRegion.from_params(d), d.time_constant, d.failsafe_coefficient)

    def saturate_fast(self, v: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Algorithm 1: the admissible force nearest to the (lagged) demand at velocity v.

        Args:
            v: (..., 4) damper velocity, m/s.
            w: (..., 4) lagged demand, N.

        Returns:
            (..., 4) force, N, inside the passivity region (u v <= 0).
        """
        r = self.region
        av = np.abs(v)
        hi = r.f_max * np.tanh(av * (r.c_max / r.f_max))
        lo = np.minimum(r.c_min * av, hi)
        sg = np.sign(v)
        return -sg * np.minimum(np.maximum(-sg * w, lo), hi)

    def saturator(self, n: int = 4):
        """A faster saturate_fast for (n,) arrays (constants as arrays, fewer temporaries).

        Args:
            n: length of the v and w arrays the returned function takes.

        Returns:
            sat(v, w): the saturate_fast force, N, for (n,) v in m/s and (n,) w in N.
        """
        r = self.region
        f_max, k = np.full(n, r.f_max), np.full(n, r.c_max / r.f_max)
        c_min = np.full(n, r.c_min)
        absolute, tanh, sign = np.abs, np.tanh, np.sign
        minimum, maximum, negative = np.minimum, np.maximum, np.negative

        def sat(v: np.ndarray, w: np.ndarray) -> np.ndarray:
            """saturate_fast(v, w) for (n,) v (m/s) and w (N): the admissible force, N."""
            av = absolute(v)
            hi = f_max * tanh(av * k)
            lo = minimum(c_min * av, hi)
            nsg = sign(negative(v))
            return nsg * minimum(maximum(nsg * w, lo), hi)

        return sat

    def failsafe_demand(self, v: np.ndarray) -> np.ndarray:
        """Demand used when no valid command is present: passive emulation -c_fs v.

        Args:
            v: (..., 4) damper velocity, m/s.

        Returns:
            (..., 4) demand, N (c_fs = dampers.failsafe_coefficient).
        """
        return -self.failsafe_coefficient * np.asarray(v, dtype=float)

    def target(self, command: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The demand the lag tracks: the command where finite, else the fail-safe demand.

        Args:
            command: (..., 4) N; NaN or inf entries select the fail-safe demand.
            v: (..., 4) damper velocity, m/s.

        Returns:
            (..., 4) demand, N.
        """
        command = np.asarray(command, dtype=float)
        return np.where(np.isfinite(command), command, self.failsafe_demand(v))

    def lag_rate(self, w: np.ndarray, target: np.ndarray) -> np.ndarray:
        """dw/dt = (target - w) / tau of the first-order demand lag.

        Args:
            w: (..., 4) lagged demand, N.
            target: (..., 4) demand the lag tracks, N (target()).

        Returns:
            (..., 4) dw/dt, N/s.
        """
        return (target - w) * (1.0 / self.time_constant)
