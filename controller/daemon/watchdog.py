"""Input watchdogs and the daemon's mode machine: pure, injected clock, no I/O.

Modes (the ``mode`` of every command frame, see docs/daemon.md):

- ``INIT``: started, no valid state yet. After ``state_timeout`` without one -> ``FAILSAFE``.
- ``ACTIVE``: the controller's commands may be sent (panda's ``controls_allowed``).
- ``DEGRADED``: a state frame was late, missing, repeated, corrupted, out of range or
  inconsistent; every valid state is answered with the passive command. Back to ``ACTIVE`` after
  ``recover_cycles`` consecutive good states. A start (or a return from FAILSAFE) goes through
  DEGRADED too, so the controller is only enabled after a clean run of states.
- ``FAILSAFE``: no valid state for ``state_timeout``; the daemon sends a fail-safe command
  (zero forces, mode FAILSAFE: "apply your own fail-safe law") every ``failsafe_period``.
  A valid state moves it to DEGRADED. :meth:`InputWatchdog.failsafe_cause` says why there is
  no valid state: ``no_input`` (nothing on the state ids for ``state_timeout``) or
  ``invalid_input`` (state frames or states did arrive within it, but none was valid input:
  E2E, length, source or range errors, implausible or inconsistent values, repetitions).
- ``FAULT``: latched (only a restart clears it): our own command id was seen from another sender.
  The daemon answers states with passive commands only.

Input faults come from two places: the codec's per-frame receiver statuses (mapped by
controller/daemon/wire.py onto the names below) and the checks here on complete states
(sequence, arrival interval, :func:`plausibility_faults`).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

from plant.state import DEFL, DEFL_RATE, Measurement


class Mode(IntEnum):
    """The daemon's mode (module docstring; the truckhil_mode gauge)."""

    INIT = 0
    ACTIVE = 1
    DEGRADED = 2
    FAILSAFE = 3
    FAULT = 4


# Input fault kinds (metric label values).
LATE = "late"  # arrival interval > late_after
MISSING = "missing"  # sequence gap, or frames lost (E2E OKSOMELOST / WRONGSEQUENCE)
REPEATED = "repeated"  # same sequence again or a stale E2E counter (E2E REPEATED)
CRC = "crc"  # E2E WRONGCRC
LENGTH = "length"  # wrong DLC
TIMEOUT = "timeout"  # a state frame of the cycle never came (receiver timeout)
OUT_OF_RANGE = "out_of_range"  # outside the DBC range or the plausibility bounds, non-finite
INCONSISTENT = "inconsistent"  # deflection change disagrees with the damper velocities
WRONG_SOURCE = "wrong_source"  # a state frame from an unexpected source address
STALE = "stale"  # older than timing.max_state_age when the loop picked it up (daemon lagged)
# a sensor of an estimated state (controller/estimation/monitor.py kinds, sensor_ prefixed)
SENSOR_DROPOUT = "sensor_dropout"
SENSOR_RANGE = "sensor_range"
SENSOR_STUCK = "sensor_stuck"
SENSOR_IMPLAUSIBLE = "sensor_implausible"
# the estimate is still settling after a sensor fault (controller/daemon/sensor_wire.py)
SENSOR_SETTLING = "sensor_settling"
INPUT_FAULTS: tuple[str, ...] = (LATE, MISSING, REPEATED, CRC, LENGTH, TIMEOUT, OUT_OF_RANGE,
                                 INCONSISTENT, WRONG_SOURCE, STALE, SENSOR_DROPOUT,
                                 SENSOR_RANGE, SENSOR_STUCK, SENSOR_IMPLAUSIBLE,
                                 SENSOR_SETTLING)

# Why the watchdog is in FAILSAFE (InputWatchdog.failsafe_cause).
NO_INPUT = "no_input"  # nothing arrived on the state ids for state_timeout
INVALID_INPUT = "invalid_input"  # state input arrived within state_timeout, none of it valid


@dataclass(frozen=True)
class WatchdogConfig:
    """Timing in s (monotonic clock), counts in cycles."""

    period: float = 0.005  # nominal state period Ts
    late_after: float = 0.0075  # a state arriving later than this after the previous is late
    state_timeout: float = 0.020  # no valid state for this long -> FAILSAFE
    recover_cycles: int = 20  # consecutive good states to leave DEGRADED
    seq_modulus: int = 256  # the state sequence number wraps at this value

    def __post_init__(self) -> None:
        for name in ("period", "late_after", "state_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"WatchdogConfig.{name} must be > 0, got {value!r}")
        if self.late_after < self.period:
            raise ValueError("WatchdogConfig.late_after must be >= period")
        if self.recover_cycles < 1 or self.seq_modulus < 2:
            raise ValueError("WatchdogConfig.recover_cycles >= 1 and seq_modulus >= 2 required")


@dataclass
class InputWatchdog:
    """The mode machine. Call :meth:`on_state` for each complete state, :meth:`on_frame_fault`
    for each bad frame, :meth:`on_own_id` for our id from elsewhere, :meth:`tick` regularly."""

    cfg: WatchdogConfig = field(default_factory=WatchdogConfig)
    t0: float = 0.0  # start time
    mode: Mode = Mode.INIT
    faults: Counter = field(default_factory=Counter)
    transitions: Counter = field(default_factory=Counter)
    good_run: int = 0
    last_seq: int | None = None
    last_state_t: float | None = None
    last_valid_t: float | None = None
    fault_reason: str = ""
    last_kinds: tuple[str, ...] = ()  # every fault found on the last state (content + sequence)
    last_invalid_t: float | None = None  # last state input that was not valid (frame or state)

    @property
    def active_allowed(self) -> bool:
        """Whether the controller's commands may be sent (mode ACTIVE)."""
        return self.mode == Mode.ACTIVE

    def _set(self, mode: Mode) -> None:
        if mode != self.mode:
            self.transitions[(self.mode.name, mode.name)] += 1
            self.mode = mode

    def _degrade(self, kinds: list[str]) -> None:
        for k in kinds:
            self.faults[k] += 1
        self.good_run = 0
        if self.mode in (Mode.ACTIVE, Mode.INIT):
            self._set(Mode.DEGRADED)

    def _invalid(self, t: float) -> None:
        """State input at t that is not valid input (for :meth:`failsafe_cause`)."""
        self.last_invalid_t = t if self.last_invalid_t is None else max(self.last_invalid_t, t)

    def on_frame_fault(self, t: float, kind: str) -> Mode:
        """A bad state frame at ``t``: degrade.

        Args:
            t: monotonic s.
            kind: the fault kind (CRC, length, source, range, stale counter, lost frames, an
                incomplete cycle: INPUT_FAULTS).

        Returns:
            The mode now.
        """
        self._degrade([kind])
        self._invalid(t)
        return self.mode

    def on_own_id(self, t: float, detail: str = "") -> Mode:
        """Our command id arrived from another sender: latch FAULT.

        Args:
            detail: why, kept in ``fault_reason`` (empty: a generic text).

        Returns:
            Mode.FAULT.
        """
        self.faults["own_id"] += 1
        self.fault_reason = detail or "own command id from another sender"
        self._set(Mode.FAULT)
        return self.mode

    def on_state(self, t: float, seq: int,
                 faults: list[str] | tuple[str, ...] = ()) -> tuple[Mode, bool]:
        """A complete state arrived.

        A state is answered when its content is valid and it is not a repetition: a repeated
        state is never answered (its command would duplicate one already sent) and does not
        count as fresh input.

        Args:
            t: its arrival, monotonic s.
            seq: its wire sequence number (wraps at ``cfg.seq_modulus``).
            faults: the receiver's and the plausibility checks' findings on its content
                (empty: valid content).

        Returns:
            (mode to answer it in, whether to answer it at all).
        """
        kinds = list(faults)
        content_ok = not kinds
        repeated = False
        if self.last_seq is not None:
            delta = (seq - self.last_seq) % self.cfg.seq_modulus
            if delta == 0:
                kinds.append(REPEATED)
                repeated = True
            elif delta != 1:
                kinds.append(MISSING)
        if self.last_state_t is not None and t - self.last_state_t > self.cfg.late_after:
            kinds.append(LATE)
        self.last_state_t = t
        self.last_kinds = tuple(kinds)
        if not repeated:
            self.last_seq = seq
        fresh = content_ok and not repeated
        if fresh:
            self.last_valid_t = t
            if self.mode in (Mode.INIT, Mode.FAILSAFE):
                self._set(Mode.DEGRADED)
        else:
            self._invalid(t)
        if kinds:
            self._degrade(kinds)
            return self.mode, fresh
        self.good_run += 1
        if self.mode == Mode.DEGRADED and self.good_run >= self.cfg.recover_cycles:
            self._set(Mode.ACTIVE)
        return self.mode, True

    def on_skipped(self, t: float, seq: int) -> Mode:
        """A clean state the loop skipped: picked up too late (stale) or superseded.

        Not solved; at most answered by the passive fallback. Counted as STALE; it keeps the
        sequence and arrival continuity (so the next state is not a gap) and it is valid input
        (its arrival refreshes ``last_valid_t``): a skip does not degrade the daemon, it is the
        daemon's lag, not bad input. FAILSAFE still follows when the newest state known,
        answered or skipped, arrived more than ``state_timeout`` ago (after a long stall of the
        loop).

        Args:
            t: its arrival, monotonic s.
            seq: its wire sequence number.

        Returns:
            The mode now.
        """
        self.faults[STALE] += 1
        kinds = []
        if self.last_seq is not None:
            delta = (seq - self.last_seq) % self.cfg.seq_modulus
            if delta == 0:
                kinds.append(REPEATED)
            elif delta != 1:
                kinds.append(MISSING)
        if self.last_state_t is not None and t - self.last_state_t > self.cfg.late_after:
            kinds.append(LATE)
        self.last_state_t = t
        if REPEATED not in kinds:
            self.last_seq = seq
            self.last_valid_t = t if self.last_valid_t is None else max(self.last_valid_t, t)
        self.last_kinds = tuple([STALE, *kinds])
        if kinds:
            self._degrade(kinds)
        return self.mode

    def failsafe_cause(self, t: float) -> str:
        """Why FAILSAFE at ``t``, monotonic s (no valid state for ``state_timeout``).

        Returns:
            INVALID_INPUT when state input that was not valid (a rejected state frame, a state
            with bad content, a repeated state) arrived within ``state_timeout`` before ``t``,
            else NO_INPUT.
        """
        bad = self.last_invalid_t
        if bad is None or t - bad > self.cfg.state_timeout:
            return NO_INPUT
        return INVALID_INPUT

    def tick(self, t: float) -> Mode:
        """Timeout check at ``t``, monotonic s: no valid state for ``state_timeout`` -> FAILSAFE.

        Never from FAULT.

        Returns:
            The mode now.
        """
        ref = self.last_valid_t if self.last_valid_t is not None else self.t0
        if self.mode != Mode.FAULT and t - ref > self.cfg.state_timeout:
            if self.mode != Mode.FAILSAFE:
                self.faults[TIMEOUT] += 1
            self.good_run = 0
            self._set(Mode.FAILSAFE)
        return self.mode


@dataclass(frozen=True)
class PlausibilityLimits:
    """Bounds on a decoded state beyond the DBC ranges. m, m/s; 0 disables the consistency."""

    deflection_min: float  # most negative deflection (compression), m
    deflection_max: float  # most positive deflection (extension), m
    velocity_max: float  # |damper velocity|, m/s
    speed_max: float  # vehicle speed, m/s
    consistency_tolerance: float  # |dy - mean(v) * dt| per cycle, m (0 = off)
    period: float = 0.005


def plausibility_faults(meas: Measurement, prev: Measurement | None,
                        lim: PlausibilityLimits) -> list[str]:
    """The range and consistency faults of a decoded state.

    Trapezoidal consistency check: y_n - y_{n-1} ~ (v_n + v_{n-1}) / 2 * Ts.

    Args:
        meas: the state; ``x`` (22,) SI, ``speed`` m/s.
        prev: the previous valid state, with seq - 1; None: no consistency check.
        lim: the bounds.

    Returns:
        [OUT_OF_RANGE], [INCONSISTENT] or [] (plausible).
    """
    x = np.asarray(meas.x, dtype=float)
    if x.shape != (22,) or not np.isfinite(x).all() or not math.isfinite(meas.speed):
        return [OUT_OF_RANGE]
    y, v = x[DEFL], x[DEFL_RATE]
    # (min()/max() of the 4-vectors: the same comparisons as any(y < lo) etc., fewer calls)
    if (y.min() < lim.deflection_min or y.max() > lim.deflection_max
            or np.abs(v).max() > lim.velocity_max or not 0 <= meas.speed <= lim.speed_max):
        return [OUT_OF_RANGE]
    if lim.consistency_tolerance > 0 and prev is not None:
        px = np.asarray(prev.x, dtype=float)
        dy = y - px[DEFL]
        expect = 0.5 * (v + px[DEFL_RATE]) * lim.period
        if np.abs(dy - expect).max() > lim.consistency_tolerance:
            return [INCONSISTENT]
    return []
