"""The soak's settings: exit codes, defaults, ``SoakConfig``, ``SoakError`` and
``parse_duration``."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from typing import Any

from controller.realtime import FAULTS_PRIORITY, PLANT_PRIORITY

EXIT_OK, EXIT_VIOLATION, EXIT_INPUT, EXIT_BUS, EXIT_PROCESS = 0, 1, 2, 3, 4
ESTIMATORS = ("none", "kalman")  # --estimator: the daemon's estimation.estimator
FAULTS_RT_PRIORITY = FAULTS_PRIORITY  # --rt: the fault proxy's SCHED_FIFO (controller.realtime)
SEGMENT_S = 30.0  # s of road per plant segment
FADE_OUT_S = 0.5  # s raised-cosine fade-out at the end of each segment
N_ROADS = 3  # distinct random-road segments, cycled
SLIP_AFTER_S = 0.005  # s: an instant later than one period re-bases the plant's clock
MIN_STATE_GAP_S = 0.0015  # s: the plant never sends two states closer than this
PLANT_ANSWER_WAIT_S = 0.003  # s: after a state the plant waits this long for its answer
MAX_SLIP_FRACTION = 0.02  # verdict: the plant's clock may slip by at most this share of the run
_DURATION_RE = re.compile(r"^\s*(?:(\d+(?:\.\d+)?)h)?\s*(?:(\d+(?:\.\d+)?)m)?\s*"
                          r"(?:(\d+(?:\.\d+)?)s?)?\s*$")


class SoakError(ValueError):
    """Bad soak input (names the option and the value)."""


def parse_duration(text: str | float | int) -> float:
    """Seconds from ``90s``, ``10m``, ``2h``, ``1h30m``, ``45`` (plain number = seconds)."""
    if isinstance(text, (int, float)) and not isinstance(text, bool):
        value = float(text)
    else:
        m = _DURATION_RE.match(str(text))
        if not m or not any(m.groups()) or not str(text).strip():
            raise SoakError(f"duration {text!r}: expected e.g. 90s, 10m, 2h or 1h30m")
        h, mi, s = (float(g) if g else 0.0 for g in m.groups())
        value = 3600.0 * h + 60.0 * mi + s
    if not math.isfinite(value) or value <= 0:
        raise SoakError(f"duration {text!r}: must be a positive time")
    return value


@dataclass
class SoakConfig:
    duration: float
    interface: str = "socketcan"
    channel: str = "vcan0"
    controller_channel: str | None = None  # with faults: the daemon's side (default vcan1)
    controller: str = "mpc"
    daemon_config: str | None = None
    params: str | None = None
    faults: str | None = None  # schedule YAML
    log: str | None = None
    warmup: float = 5.0
    memory_limit_mb: float = 50.0
    memory_interval: float | None = None
    segment: float = SEGMENT_S
    seed: int = 0
    rt: bool = False
    plant_rt_priority: int = PLANT_PRIORITY  # with rt: the plant above the daemon loop and solver
    plant_answer_wait: float | None = PLANT_ANSWER_WAIT_S  # s: the plant yields this long for
    # each state's answer before integrating on (None: it does not wait)
    command_timeout_cycles: int = 2
    # s: the loop's actuation delay (plant tau_c and the daemon's timing.actuation_delay, which
    # its MPC is designed for) and the daemon's deadline; None: the defaults (dbc/timing.py)
    actuation_delay: float | None = None
    deadline: float | None = None
    slip_after: float | None = SLIP_AFTER_S  # s (None: never re-base; catch up in a burst)
    max_slip_fraction: float = MAX_SLIP_FRACTION
    kill_solver_every: float | None = None  # s: SIGKILL the daemon's solver process this often
    # (after the warm-up; the daemon must restart it and answer every cycle meanwhile)
    estimator: str = "none"  # kalman: the plant sends the sensor frames (noise from ``seed``),
    # the daemon estimates the state (estimation.estimator kalman)
    extra: dict[str, Any] = field(default_factory=dict)
