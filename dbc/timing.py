"""The wire's timing contract between the controller and the damper ECU (thesis Eq. 3.1).

The sensor node sends state n at t_n = n CYCLE; the damper ECU applies the command answering
state n at its actuation instant A_n = t_n + ACTUATION_DELAY, time-triggered, and holds it until
the next one. Every room that needs these takes them from here: the MPC's design delay tau_c
(controller/mpc/settings.py), the baselines' delay models, the daemon's ``timing`` defaults,
the plant node (hil/plant_config.py) and the offline loop's runs (hil/campaign/runner.py).

ACTUATION_DELAY is half a period: the controller's p99 answer time on the DAQP path is well
under a millisecond (docs/control.md, "Timing"), so the thesis's tau_c = Ts (Appendix B, a
whole period reserved for the solve) leaves 4 ms of dead time in a 15 ms loop (10 ms damper
lag). docs/control.md, "The actuation delay", has what the 2.5 ms buy.
"""

from __future__ import annotations

from dataclasses import dataclass

CYCLE = 0.005  # s, the 200 Hz loop: state period Ts
ACTUATION_DELAY = 0.0025  # s, tau_c: command n acts from t_n + ACTUATION_DELAY
DEADLINE = 0.002  # s after state n's arrival by which its command is on the bus


@dataclass(frozen=True)
class LoopTiming:
    """Where in the cycle a loop's command acts: the daemon's ``timing`` keys (s)."""

    actuation_delay: float  # s, tau_c (Eq. 3.1), also the plant's --tau-c
    deadline: float  # s after the state's arrival, < actuation_delay

    def section(self) -> dict[str, float]:
        """The daemon config's ``timing`` entries for this timing."""
        return {"actuation_delay": self.actuation_delay, "deadline": self.deadline}


DEFAULT_TIMING = LoopTiming(ACTUATION_DELAY, DEADLINE)
# The thesis's timing (tau_c = Ts, Appendix B; a 4 ms deadline), for loops whose processes
# share one CPU or one GIL so that the daemon's own answer can take longer than the default's
# 1.5 ms send time: the in-process rig and the demo (hil/rig.py, docs/hil.md) and the vcan rig
# inside User-Mode Linux (docs/soak.md, "The rig's timing inside UML").
THESIS_TIMING = LoopTiming(CYCLE, 0.004)
