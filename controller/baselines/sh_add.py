"""Mixed skyhook-ADD (Savaresi & Spelta 2007, "Mixed Sky-Hook and ADD: Approaching the Filtering
Limits of a Semi-Active Suspension", ASME J. Dyn. Syst. Meas. Control 129(4):382-392,
doi:10.1115/1.2745846; benchmarked in Poussot-Vassal et al. 2012, Annu. Rev. Control 36:148).

Skyhook (SH) is near-optimal around the body resonance, acceleration-driven damping (ADD:
maximum damping when the sprung acceleration and the damper velocity have the same sign, so the
damper force opposes the acceleration) beyond it. The mixed law chooses, per corner and sample,
by a frequency selector that needs no filter: for a harmonic of angular frequency w,
|a_s| = w |v_s|, so a_s^2 - alpha^2 v_s^2 <= 0 means "below the crossover alpha (rad/s)":

    c_i = c_high  if (a_s^2 - alpha^2 v_s^2 <= 0  and  v_s v_rel > 0)     (SH region)
               or (a_s^2 - alpha^2 v_s^2 >  0  and  a_s v_rel > 0)        (ADD region)
    c_i = c_low   otherwise
    u_i = -c_i v_rel,i

(two-state law as published; c_high defaults to the region's c_max, c_low to its c_min, so the
demand is the region's upper / lower limit after saturation). v_s: chassis-corner absolute
velocity, a_s: its acceleration predicted by the design model (common.CornerKinematics; or a
backward difference, ``acc_source="difference"``; or ``"model-lag"``: the model prediction with
the force the damper applies now estimated from the first-order lag of our own commands,
saturated at the measured velocity, instead of the last command), v_rel the measured damper
velocity.
"""

from __future__ import annotations

import numpy as np

from controller.baselines.common import BaselineBase, design_truck, options_from
from dbc.timing import ACTUATION_DELAY, CYCLE
from plant.params import TruckParams
from plant.state import DEFL_RATE, Measurement

# Tuned (hil/tuning.py, docs/baselines.md): crossover alpha (rad/s) and c_high (N*s/m).
SH_ADD_ALPHA = 2 * np.pi * 2.0
SH_ADD_C_HIGH: float | None = None  # None: the damper region's c_max
SH_ADD_ACC_SOURCE = "model-lag"
ACC_SOURCES = ("model", "model-lag", "difference")


def sh_add_high(v_s: np.ndarray, a_s: np.ndarray, v_rel: np.ndarray,
                alpha: float) -> np.ndarray:
    """Where the mixed SH-ADD law selects the high damping (module docstring).

    Args:
        v_s: (4,) chassis-corner velocity, m/s; a_s: (4,) its acceleration, m/s^2.
        v_rel: (4,) damper velocity, m/s.
        alpha: crossover, rad/s.

    Returns:
        (4,) bool.
    """
    low_freq = a_s**2 - alpha**2 * v_s**2 <= 0
    return np.where(low_freq, v_s * v_rel > 0, a_s * v_rel > 0)


class ShAddController(BaselineBase):
    """Savaresi's mixed skyhook / acceleration-driven damping, per corner."""

    name = "sh-add"

    def __init__(self, params: TruckParams, design: TruckParams | None = None, *,
                 alpha: float | None = None, c_high: float | None = None,
                 c_low: float | None = None, acc_source: str | None = None,
                 dt_ctrl: float = CYCLE, tau_c: float = ACTUATION_DELAY) -> None:
        super().__init__(params, design)
        self.alpha = SH_ADD_ALPHA if alpha is None else float(alpha)
        c_high = SH_ADD_C_HIGH if c_high is None else c_high
        self.c_high = float(self.region.c_max if c_high is None else c_high)
        self.c_low = float(self.region.c_min if c_low is None else c_low)
        if not (self.alpha > 0 and self.c_high >= self.c_low >= 0):
            raise ValueError(f"sh-add: need alpha > 0 and c_high >= c_low >= 0, got alpha="
                             f"{self.alpha}, c_high={self.c_high}, c_low={self.c_low}")
        acc_source = SH_ADD_ACC_SOURCE if acc_source is None else acc_source
        if acc_source not in ACC_SOURCES:
            raise ValueError(f"sh-add: acc_source must be one of {', '.join(ACC_SOURCES)}, "
                             f"got {acc_source!r}")
        if not 0 <= tau_c <= dt_ctrl:
            raise ValueError(f"sh-add: need 0 <= tau_c <= dt_ctrl, got {tau_c}, {dt_ctrl}")
        self.acc_source = acc_source
        self.dt_ctrl, self.tau_c = float(dt_ctrl), float(tau_c)
        self.lag_tau = self.design_params.dampers.time_constant
        self._v_s_prev: np.ndarray | None = None
        self._w_act = np.zeros(4)  # N, lagged demand when the previous command started to act

    @property
    def ts(self) -> float:
        """s, the period it is designed for (with ``tau_c``: the daemon's design-timing check,
        controller.daemon.worker.controller_timing)."""
        return self.dt_ctrl

    def reset(self) -> None:
        """Forget the previous command, corner velocity and lagged demand."""
        super().reset()
        self._v_s_prev = None
        self._w_act = np.zeros(4)

    def applied_force(self, v_rel: np.ndarray) -> np.ndarray:
        """Estimate of the force the damper applies now; advances the lag by one period.

        The first-order lag of the commands as they act (tau_c after sampling), saturated at
        the measured velocity.

        Args:
            v_rel: (4,) damper velocity, m/s.

        Returns:
            (4,) N.
        """
        a = np.exp(-(self.dt_ctrl - self.tau_c) / self.lag_tau)
        w_now = a * self._w_act + (1 - a) * self._u_prev
        b = np.exp(-self.tau_c / self.lag_tau)
        self._w_act = b * w_now + (1 - b) * self._u_prev
        return self.region.saturate(v_rel, w_now)

    def sprung_acceleration(self, x: np.ndarray, v_s: np.ndarray) -> np.ndarray:
        """Chassis-corner acceleration estimate from acc_source (module docstring).

        Args:
            x: (22,) measured state, SI.
            v_s: (4,) chassis-corner velocity, m/s (for "difference").

        Returns:
            (4,) m/s^2, positive up.
        """
        if self.acc_source == "model":
            return self.kin.sprung_acceleration(x, self._u_prev)
        if self.acc_source == "model-lag":
            return self.kin.sprung_acceleration(x, self.applied_force(x[DEFL_RATE]))
        a = np.zeros(4) if self._v_s_prev is None else (v_s - self._v_s_prev) / self.dt_ctrl
        self._v_s_prev = v_s.copy()
        return a

    def demand(self, meas: Measurement, x: np.ndarray) -> np.ndarray:
        """Mixed SH-ADD demand -c_i v_rel (c_high or c_low per corner): (4,) N before saturation
        (arguments as ``BaselineBase.demand``)."""
        v_s, _ = self.kin.velocities(x)
        a_s = self.sprung_acceleration(x, v_s)
        v_rel = x[DEFL_RATE]
        high = sh_add_high(v_s, a_s, v_rel, self.alpha)
        return -np.where(high, self.c_high, self.c_low) * v_rel


def make_sh_add(params: TruckParams, design: object = None) -> ShAddController:
    """Registry factory of the mixed SH-ADD.

    Args:
        design: the registry's design_params: a TruckParams to design from, or options
            'alpha' (rad/s), 'c_high' (N*s/m), 'acc_source', 'design_params' (a TruckParams)
            and 'tau_c' (s, the loop's actuation delay its lag estimate runs on; missing: the
            tuned defaults and dbc.timing.ACTUATION_DELAY).
    """
    opts = options_from(design)
    return ShAddController(params, design_truck(design), alpha=opts.get("alpha"),
                           c_high=opts.get("c_high"), acc_source=opts.get("acc_source"),
                           tau_c=float(opts.get("tau_c", ACTUATION_DELAY)))
