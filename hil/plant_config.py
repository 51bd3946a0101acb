"""The plant node's settings (:class:`NodeConfig`) and their checks: a bad value raises
:class:`NodeConfigError` naming the field and the value (hil/plant_node.py)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from dbc import database as dbm
from dbc.codec import SEQ_MODULUS
from dbc.sequence import ALIAS_CYCLES

CLOCKS = ("realtime", "lockstep")
OUTPUTS = ("state", "sensors")


class NodeConfigError(ValueError):
    """Bad plant-node configuration (names the field and the value)."""


@dataclass(frozen=True)
class NodeConfig:
    """Plant-node settings. Times in s; counts in control cycles."""

    clock: str = "realtime"  # "realtime" | "lockstep"
    period: float = dbm.CYCLE  # Ts, state period
    tau_c: float = dbm.ACTUATION_DELAY  # actuation delay: command n acts from t_n + tau_c
    command_timeout_cycles: int = 2  # missed actuation instants before the fail-safe law
    status_period: float | None = None  # DamperStatus cadence (None: the DBC's cycle, 50 ms)
    start_delay: float = 0.05  # realtime: wall time between start and t = 0
    lockstep_wait: float = 1.0  # lockstep: wall s to wait for the command due at an instant
    lockstep_failsafe_wait: float = 0.002  # lockstep: wall s per instant while timed out
    max_age_cycles: int = ALIAS_CYCLES  # a command answering an older state is unmatched
    # (realtime: periods of bus time; lockstep: states): the daemon's age guarantee (it skips
    # older; dbc/sequence.py)
    max_lag: float = 0.5  # s of sent states kept for the matching
    skip_state_after: float | None = None  # realtime: a state later than this (s) is not sent
    slip_after: float | None = None  # realtime: an instant later than this (s) re-bases the
    # clock (the plant's time slips by the lateness: no burst of stale states, none skipped)
    saturation_tolerance: float = 1e-6  # N, |saturate(v, u) - u| above this = saturated
    min_state_gap: float | None = None  # realtime: s at least between two states' sends
    answer_wait: float | None = None  # realtime: s to wait for a state's answer after sending
    # it before integrating on (yield to the controller; None: do not wait)
    outputs: str = "state"  # "state": TruckState frames; "sensors": the sensor frames
    sensor_seed: int = 0  # outputs "sensors": noise and biases of the sensor model
    end_on_stop: bool = False  # stop set: end the run at the next instant (False: send no
    # more states but run the damper ECU to the end of the load case)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise NodeConfigError(f"clock must be one of {', '.join(CLOCKS)}, got {self.clock!r}")
        for name in ("period", "status_period", "lockstep_wait", "lockstep_failsafe_wait"):
            v = getattr(self, name)
            if v is None and name == "status_period":
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise NodeConfigError(f"{name} must be a positive number of seconds, got {v!r}")
        for name in ("tau_c", "start_delay", "saturation_tolerance", "max_lag",
                     "skip_state_after", "slip_after", "min_state_gap", "answer_wait"):
            v = getattr(self, name)
            if v is None and name in ("skip_state_after", "slip_after", "min_state_gap",
                                      "answer_wait"):
                continue
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise NodeConfigError(f"{name} must be >= 0, got {v!r}")
        for name in ("command_timeout_cycles", "max_age_cycles"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise NodeConfigError(f"{name} must be an integer >= 1, got {v!r}")
        if self.outputs not in OUTPUTS:
            raise NodeConfigError(f"outputs must be one of {', '.join(OUTPUTS)}, got "
                                  f"{self.outputs!r}")
        if isinstance(self.sensor_seed, bool) or not isinstance(self.sensor_seed, int):
            raise NodeConfigError(f"sensor_seed must be an integer, got {self.sensor_seed!r}")
        if self.max_age_cycles >= SEQ_MODULUS:
            raise NodeConfigError(f"max_age_cycles must be < {SEQ_MODULUS} (the state sequence "
                                  f"number wraps at {SEQ_MODULUS}), got {self.max_age_cycles}")
