"""The damper ECU's apply rule, as a pure function: at actuation instant A_n (= t_n + tau_c,
thesis Eq. 3.1) what the damper drives, and why (:data:`HOW`).

- the controller asked for the fail-safe law (a command of a mode with
  ``CommandMode.requests_failsafe``: FAILSAFE_NO_INPUT, FAILSAFE_INVALID_INPUT or SHUTDOWN,
  zero forces, "use your own law") and no answer came after it -> fail-safe law ("requested");
- command n received (valid E2E, matched to state n)      -> apply it ("on_time");
- no command yet at all                                    -> fail-safe law ("startup");
- no command n, newest received answers m < n:
    missed = n - m >= ``command_timeout_cycles``           -> fail-safe law ("failsafe");
    command m arrived after A_m (late) and not yet applied -> apply it now ("late");
    otherwise                                              -> hold the last one ("hold").

So with the default timeout of 2 cycles the dampers are on the fail-safe law no later than
2 Ts after the first actuation instant without a fresh command, like a real damper ECU's
command timeout. Frames that fail E2E or range checks never reach the damper; they decide only
which fail-safe mode the damper reports (FAILSAFE_BAD_COMMAND while the frames since the last
valid one are bad, FAILSAFE_TIMEOUT otherwise).

A command applied is recorded with how much the damper had to saturate it (Algorithm 1,
``PassivityRegion.saturate``) at the damper velocity of the true state at A_n.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dbc.codec import DamperMode
from hil.plant_records import CommandRecord
from plant.damper_region import PassivityRegion

HOW = ("on_time", "late", "hold", "failsafe", "startup", "requested")


@dataclass(frozen=True, slots=True)
class EcuInputs:
    """What the damper ECU knows at actuation instant A_n."""

    n: int  # the state whose command is due now
    due: CommandRecord | None  # the answer matched to state n (None: not received)
    newest: int  # state of the newest answer received (-1: none yet)
    newest_rec: CommandRecord | None  # that answer (None: taken back, hil/plant_matching.py)
    failsafe_requested: bool  # a requests_failsafe command came after the newest answer
    bad_since_valid: bool  # a frame failed E2E / range checks since the last valid one
    timeout_cycles: int  # NodeConfig.command_timeout_cycles: missed instants before the law
    mode: DamperMode  # the damper's mode before this instant (kept on "hold")
    timed_out: bool  # the fail-safe law engaged by the timeout (kept on "hold")


@dataclass(frozen=True, slots=True)
class Actuation:
    """What the damper drives from A_n on, and why."""

    how: str  # one of HOW
    record: CommandRecord | None  # the answer applied now ("on_time", "late"), else None
    mode: DamperMode  # the damper's mode from now on (DamperStatus.damper_mode)
    timed_out: bool  # on the fail-safe law because of the timeout
    deviation: np.ndarray | None = None  # (4,) N, |saturate(v, u) - u| of the command applied
    saturated: np.ndarray | None = None  # (4,) bool, deviation > the tolerance

    @property
    def failsafe_law(self) -> bool:
        """The damper drives its own fail-safe law (no command)."""
        return self.record is None and self.how != "hold"


def choose(inp: EcuInputs) -> tuple[str, CommandRecord | None]:
    """The apply rule's decision (module docstring): (how, the answer to apply or None)."""
    if inp.failsafe_requested:
        return "requested", None
    if inp.due is not None:
        return "on_time", inp.due
    if inp.newest < 0:
        return "startup", None
    if inp.n - inp.newest >= inp.timeout_cycles:
        return "failsafe", None
    late = inp.newest_rec
    if late is not None and not late.applied:
        return "late", late
    return "hold", None


def apply_rule(inp: EcuInputs, v: np.ndarray, region: PassivityRegion,
               tolerance: float) -> Actuation:
    """What the damper drives at A_n: :func:`choose`, the damper's mode after it, and for a
    command applied its saturation at the damper velocity ``v`` (4,) m/s (Algorithm 1;
    ``tolerance`` N: a deviation above it counts as saturated)."""
    how, rec = choose(inp)
    if rec is not None:
        forces = rec.forces
        assert forces is not None  # a matched answer always carries its forces
        dev = np.abs(region.saturate(v, forces) - forces)
        return Actuation(how, rec, DamperMode.COMMANDED, False, dev, dev > tolerance)
    if how == "hold":
        return Actuation(how, None, inp.mode, inp.timed_out)
    if how == "startup":
        mode = DamperMode.STARTUP
    elif how == "requested":
        mode = DamperMode.COMMANDED  # obeying the controller's request
    else:
        mode = (DamperMode.FAILSAFE_BAD_COMMAND if inp.bad_since_valid
                else DamperMode.FAILSAFE_TIMEOUT)
    return Actuation(how, None, mode, how == "failsafe")
