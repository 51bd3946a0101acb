"""What the plant node records: one :class:`CommandRecord` per DamperCommand frame the damper
ECU received (the matching, the actuation and the audit fill it in), and the run's
:class:`NodeResult` (hil/plant_node.py)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from plant.trajectory import Trajectory


@dataclass
class CommandRecord:
    """One DamperCommand frame as the damper ECU saw it."""

    t_bus: float  # s, bus timestamp of the frame (time.time() domain)
    e2e: str  # E2EStatus value of the frame
    mode: str = ""  # CommandMode name ("" if the frame was not usable)
    reason: str = ""
    state_seq: int | None = None  # wire sequence (0..14) it claims to answer
    state_n: int | None = None  # matched state number (None = unmatched / not an answer)
    latency: float | None = None  # s, t_bus - send time of the matched state
    margin: float | None = None  # N, min over dampers of the region margin at the state's v
    forces: np.ndarray | None = None  # (4,) N as decoded
    v_state: np.ndarray | None = None  # (4,) m/s, damper velocity of the state as sent
    duplicate: bool = False  # a second answer to the same state (ignored)
    ambiguous: bool = False  # two states of its sequence fit (a burst): not applied; or an
    # alias shown by the order of the answers after it (``realiased``)
    realiased: bool = False  # re-attributed after the fact: first matched to ``matched_n``,
    # which the next in-order answers showed to be too new (module docstring)
    matched_n: int | None = None  # the state it was first matched to (realiased only)
    out_of_order: bool = False  # answers an older state than the last answer did: not applied
    applied: str = ""  # "", "on_time", "late" (how it reached the damper)
    t_applied: float | None = None  # s simulated, actuation instant it was applied at
    saturated: bool | None = None  # the damper had to saturate it at application time
    saturation: float = 0.0  # N, max |saturate(v_true, u) - u| at application


@dataclass
class NodeResult:
    """What :meth:`hil.plant_node.PlantNode.run` returns."""

    trajectory: Trajectory
    commands: list[CommandRecord]
    states_sent: int
    state_send_times: np.ndarray  # (n,) s, time.time() after the 5th frame of each state
    applied_how: list[str]  # per actuation instant n: one of hil.plant_apply.HOW
    damper_modes: list[str]  # per actuation instant: DamperMode name
    summary: dict[str, Any] = field(default_factory=dict)


def state_of(rec: CommandRecord) -> int:
    """The matched state of an answer in the in-order chain (always set there)."""
    assert rec.state_n is not None
    return rec.state_n
