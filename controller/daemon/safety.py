"""Panda-style safety model for the damper commands: pure, injected clock, no I/O.

Every command the daemon transmits goes through :meth:`SafetyModel.check`. The check runs on the
forces *as they will be decoded by the receiver* (the injected ``quantize`` callable is the DBC
encode -> decode round trip), for the damper velocity of the state the command answers:

1. every force finite (non-finite solver output never reaches the bus);
2. ``|u_i| <= force_max``                                    (max_limit_check);
3. passive sign ``u_i * v_i <= 0``, exact, no tolerance     (thesis Eq. 1.2, energy never added);
4. inside the damper's passivity region at ``v_i`` within ``region_tolerance`` N
   (plant/damper_region.py, thesis Fig. 1.4a; the tolerance absorbs the quantisation step, which
   near v = 0 can be wider than the region itself);
5. ``|u_i - u_prev_i| <= force_rate_max * dt`` against the last *transmitted* command
   (rt_rate_limit_check; dt = time since that command, at least ``cycle_time``);
6. controller output is only allowed while ``active_allowed`` (controls_allowed): in any other
   mode only the passive command passes;
7. with an estimated velocity (``velocity_deadband`` > 0: the estimate's error bound, m/s) a
   damper with ``|v_i| <= velocity_deadband`` may move either way: the only force passive for
   both signs is 0 N, so its force must be exactly 0 (reason ``uncertain_sign``) and the
   region check (4) does not apply to it. Outside the band the sign of v_i is certain as long
   as the estimate's error stays below the band, and checks 3-4 hold at the true velocity.

A command that fails any check is replaced by the passive command (the "inactive value" that is
always allowed): passive emulation ``-c_pass * v`` saturated into the region (thesis Alg. 1,
Eq. 3.16; 0 N inside the velocity band of 7), clipped to ``force_max``, quantised and
re-checked (sign and region). If even that
fails (it cannot with a sane quantiser) each offending force is set to 0 N, which is passive
for any velocity. Rejections are counted per reason.

The TX whitelist (:meth:`SafetyModel.tx_allowed`) admits only the configured (id, DLC,
extended) pairs: the damper command and the controller status frame.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from plant.damper_region import PassivityRegion
from plant.state import N_DAMPERS

Quantizer = Callable[[np.ndarray], np.ndarray]

# Rejection reasons (also the label values of the metrics and the command frame's reason).
NON_FINITE = "non_finite"
FORCE_LIMIT = "force_limit"
ACTIVE_SIGN = "active_sign"
REGION = "region"
RATE = "rate"
NOT_ALLOWED = "not_allowed"
BAD_SHAPE = "bad_shape"
BAD_VELOCITY = "bad_velocity"
PASSIVE_RECHECK = "passive_recheck"
UNCERTAIN_SIGN = "uncertain_sign"
REASONS: tuple[str, ...] = (NON_FINITE, BAD_SHAPE, FORCE_LIMIT, ACTIVE_SIGN, REGION, RATE,
                            NOT_ALLOWED, BAD_VELOCITY, PASSIVE_RECHECK, UNCERTAIN_SIGN)


def identity_quantizer(u: np.ndarray) -> np.ndarray:
    """No quantisation (for offline use; the daemon always injects the DBC round trip)."""
    return np.asarray(u, dtype=float).copy()


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the safety model. Forces in N, rate in N/s, times in s."""

    force_max: float
    force_rate_max: float
    passive_coefficient: float
    region_tolerance: float
    cycle_time: float = 0.005
    velocity_deadband: float = 0.0  # m/s, check 7 (0: the velocity is measured exactly)

    def __post_init__(self) -> None:
        for name in ("force_max", "force_rate_max", "passive_coefficient", "cycle_time"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"SafetyLimits.{name} must be finite and > 0, got {value!r}")
        if not (math.isfinite(self.region_tolerance) and self.region_tolerance >= 0):
            raise ValueError(f"SafetyLimits.region_tolerance must be >= 0, got "
                             f"{self.region_tolerance!r}")
        if not (math.isfinite(self.velocity_deadband) and self.velocity_deadband >= 0):
            raise ValueError(f"SafetyLimits.velocity_deadband must be >= 0, got "
                             f"{self.velocity_deadband!r}")


@dataclass(frozen=True)
class TxRule:
    """One whitelisted transmit frame: arbitration id, exact DLC, extended id."""

    arbitration_id: int
    dlc: int
    is_extended_id: bool = True


@dataclass
class Verdict:
    """Result of one check: the forces to transmit and whether they are the controller's."""

    forces: np.ndarray  # (4,) N, already quantised: exactly what the receiver will decode
    accepted: bool  # True: the (quantised) controller command passed every check
    reasons: tuple[str, ...]  # why it was replaced (empty if accepted)
    passive_forced_zero: bool = False  # the passive re-check failed and zeros were used


@dataclass
class SafetyModel:
    """Stateful (last transmitted command) but pure: time comes in as an argument."""

    region: PassivityRegion
    limits: SafetyLimits
    quantize: Quantizer = identity_quantizer
    tx_whitelist: tuple[TxRule, ...] = ()
    rejections: Counter = field(default_factory=Counter)
    checked: int = 0
    _last_u: np.ndarray | None = None
    _last_t: float | None = None
    _bounds_key: bytes = b""
    _bounds_val: tuple[np.ndarray, np.ndarray] | None = None

    def _bounds(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Region bounds at v, cached for the last v (check and passive share one state)."""
        key = v.tobytes()
        if self._bounds_val is None or key != self._bounds_key:
            self._bounds_key, self._bounds_val = key, self.region.bounds(v)
        return self._bounds_val

    def _margin(self, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """(4,) N: how far ``u`` lies inside the region at ``v`` (negative: outside)."""
        lo, hi = self._bounds(v)
        return np.minimum(u - lo, hi - u)

    def band(self, v: np.ndarray) -> np.ndarray:
        """(4,) bool: dampers whose velocity ``v`` (4,) m/s has a sign the estimate cannot
        tell (check 7)."""
        return np.abs(v) <= self.limits.velocity_deadband if self.limits.velocity_deadband \
            else np.zeros(np.shape(v), dtype=bool)

    # -- checks --------------------------------------------------------------------------------
    def violations(self, u_q: np.ndarray, v: np.ndarray, t: float) -> list[str]:
        """All reasons a quantised command fails checks 1-5 and 7 (6 is :meth:`check`'s).

        Args:
            u_q: (4,) N, FL FR RL RR, as the receiver decodes it.
            v: (4,) m/s, the damper velocities of the state it answers.
            t: monotonic s, its send time (check 5).

        Returns:
            The REASONS it fails, empty if none.
        """
        reasons: list[str] = []
        if u_q.shape != (N_DAMPERS,):
            return [BAD_SHAPE]
        # (array methods .all()/.any() and minimum/maximum instead of np.all/np.any/np.clip:
        # the same ufunc reductions without numpy's Python wrappers, ~3x cheaper on 4-vectors)
        if not np.isfinite(u_q).all():
            return [NON_FINITE]
        if (np.abs(u_q) > self.limits.force_max).any():
            reasons.append(FORCE_LIMIT)
        if (u_q * v > 0.0).any():
            reasons.append(ACTIVE_SIGN)
        band = self.band(v)
        if (band & (u_q != 0.0)).any():
            reasons.append(UNCERTAIN_SIGN)
        if ((self._margin(v, u_q) < -self.limits.region_tolerance) & ~band).any():
            reasons.append(REGION)
        if self._last_u is not None and self._last_t is not None:
            dt = max(t - self._last_t, self.limits.cycle_time)
            if (np.abs(u_q - self._last_u) > self.limits.force_rate_max * dt).any():
                reasons.append(RATE)
        return reasons

    def passive(self, v: np.ndarray) -> tuple[np.ndarray, bool]:
        """The passive command at damper velocity ``v`` (4,) m/s (Alg. 1; 0 N in check 7's band).

        Returns:
            ((4,) N quantised forces, True if the re-check failed and 0 N replaced some).
        """
        v = np.asarray(v, dtype=float)
        lo, hi = self._bounds(v)
        fmax = self.limits.force_max
        # np.clip(x, a, b) = minimum(maximum(x, a), b), written out (cheaper on 4-vectors)
        u = np.minimum(np.maximum(-self.limits.passive_coefficient * v, lo), hi)  # Alg. 1
        u = np.minimum(np.maximum(u, -fmax), fmax)
        band = self.band(v)
        u = np.where(band, 0.0, u)  # check 7
        u_q = np.asarray(self.quantize(u), dtype=float)
        bad = ~np.isfinite(u_q) | (u_q * v > 0.0) | (np.abs(u_q) > self.limits.force_max)
        bad |= band & (u_q != 0.0)
        bad |= (self._margin(v, np.where(np.isfinite(u_q), u_q, 0.0))
                < -self.limits.region_tolerance) & ~band
        if bad.any():
            # 0 N is passive at every velocity and is exactly representable by a signed,
            # zero-offset DBC signal, so quantising it again is not needed for the sign check.
            u_q = np.asarray(self.quantize(np.where(bad, 0.0, u_q)), dtype=float)
            u_q = np.where(np.isfinite(u_q) & (u_q * v <= 0.0), u_q, 0.0)
            return u_q, True
        return u_q, False

    def check(self, u: np.ndarray, v: np.ndarray, t: float, active_allowed: bool) -> Verdict:
        """Check the controller's demand and record the result as transmitted (check 5).

        Args:
            u: (4,) N, FL FR RL RR; may be anything (None, wrong shape, NaN): never raises.
            v: (4,) m/s, the damper velocities of the state the demand answers.
            t: monotonic s, the send time.
            active_allowed: controller output is allowed now (check 6).

        Returns:
            The Verdict: the quantised forces to put on the bus (the demand, or the passive
            replacement) and why it was replaced.
        """
        self.checked += 1
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape != (N_DAMPERS,) or not np.isfinite(v).all():
            self.rejections[BAD_VELOCITY] += 1
            zero = np.asarray(self.quantize(np.zeros(N_DAMPERS)), dtype=float)
            zero = np.where(np.isfinite(zero), zero, 0.0)
            return self._commit(Verdict(zero, False, (BAD_VELOCITY,), True), t)
        try:
            u_arr = np.asarray(u, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            u_arr = np.full(1, np.nan)
        reasons: list[str]
        if u_arr.shape != (N_DAMPERS,):
            reasons = [BAD_SHAPE]
        elif not np.isfinite(u_arr).all():
            reasons = [NON_FINITE]
        else:
            u_q = np.asarray(self.quantize(u_arr), dtype=float).reshape(-1)
            reasons = self.violations(u_q, v, t)
            if not active_allowed:
                reasons.append(NOT_ALLOWED)
            if not reasons:
                return self._commit(Verdict(u_q, True, ()), t)
        for r in reasons:
            self.rejections[r] += 1
        p, zeroed = self.passive(v)
        if zeroed:
            self.rejections[PASSIVE_RECHECK] += 1
        return self._commit(Verdict(p, False, tuple(reasons), zeroed), t)

    def passive_command(self, v: np.ndarray, t: float) -> Verdict:
        """The passive command for damper velocity ``v`` (4,) m/s at ``t`` (monotonic s), the
        fallback path: always allowed, recorded for check 5 (zeros if ``v`` is not valid)."""
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape != (N_DAMPERS,) or not np.all(np.isfinite(v)):
            self.rejections[BAD_VELOCITY] += 1
            return self._commit(Verdict(np.zeros(N_DAMPERS), False, (BAD_VELOCITY,), True), t)
        p, zeroed = self.passive(v)
        if zeroed:
            self.rejections[PASSIVE_RECHECK] += 1
        return self._commit(Verdict(p, False, (), zeroed), t)

    def failsafe_command(self, t: float) -> Verdict:
        """Zero forces at ``t`` (monotonic s): sent with mode FAILSAFE when no state is known
        ("use your own law")."""
        return self._commit(Verdict(np.zeros(N_DAMPERS), False, ()), t)

    def record(self, forces: np.ndarray, t: float) -> None:
        """Note ``forces`` (4,) N transmitted at ``t`` (monotonic s) without :meth:`check` (a
        pre-computed passive fallback)."""
        self._last_u = np.asarray(forces, dtype=float).copy()
        self._last_t = t

    def _commit(self, verdict: Verdict, t: float) -> Verdict:
        """Record the verdict's forces as transmitted at ``t`` (check 5) and return it."""
        self._last_u = verdict.forces.copy()
        self._last_t = t
        return verdict

    def rate_reference(self) -> tuple[np.ndarray | None, float | None]:
        """The last transmitted command, (4,) N, and its time, monotonic s (None, None: none),
        for :meth:`restore_rate_reference`."""
        return self._last_u, self._last_t

    def restore_rate_reference(self, ref: tuple[np.ndarray | None, float | None]) -> None:
        """Undo the record of a checked command that was then not transmitted (``ref``: what
        :meth:`rate_reference` returned before it)."""
        self._last_u, self._last_t = ref

    def reset(self) -> None:
        """Forget the last transmitted command (the next command has no rate reference)."""
        self._last_u = None
        self._last_t = None

    # -- transmit whitelist --------------------------------------------------------------------
    def tx_allowed(self, arbitration_id: int, dlc: int, is_extended_id: bool) -> bool:
        """True only for a whitelisted (id, exact DLC, extended) frame."""
        return any(r.arbitration_id == arbitration_id and r.dlc == dlc
                   and r.is_extended_id == is_extended_id for r in self.tx_whitelist)


def grid_floor(limit: float, step: float) -> float:
    """The largest multiple of ``step`` (N) not above ``limit`` (N): the default force limit.

    A force clipped to a limit on the DBC's force grid decodes as that limit, so it passes
    ``|u| <= force_max`` after quantisation; a limit between two grid points can decode one
    step above itself (``dampers.f_max`` = 15 500 N on the 16 N grid gives 15 488 N).

    Raises:
        ValueError: ``step`` is not > 0.
    """
    if not step > 0:
        raise ValueError(f"grid step must be > 0, got {step!r}")
    return math.floor(limit / step) * step


def uniform_quantizer(step: float) -> Quantizer:
    """Round to a grid of ``step`` N centred on 0 (what a signed, zero-offset DBC signal does).

    Returns:
        The Quantizer: forces (4,) N to (4,) N on the grid.

    Raises:
        ValueError: ``step`` is not > 0.
    """
    if not step > 0:
        raise ValueError(f"quantiser step must be > 0, got {step!r}")

    def q(u: np.ndarray) -> np.ndarray:
        """``u`` N rounded to the grid."""
        return np.round(np.asarray(u, dtype=float) / step) * step

    return q
