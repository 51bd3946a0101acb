"""The wire's timing contract between the controller and the damper ECU (thesis Eq. 3.1).

The sensor node sends state n at t_n = n CYCLE; the damper ECU applies the command answering
state n at its actuation instant A_n = t_n + ACTUATION_DELAY, time-triggered, and holds it until
the next one. Every room that needs these takes them from here: the MPC's design delay tau_c
(controller/mpc/settings.py), the baselines' delay models, the daemon's ``timing`` defaults,
the plant node (hil/plant_config.py) and the offline loop's runs (hil/campaign/runner.py).

The default is the thesis's: tau_c = Ts (Appendix B, a whole period for the answer) with the
command on the bus 4 ms after the state. The Python daemon needs it: on the 2-vCPU reference
machine (`truck-hil bench loop --timing both`, SCHED_FIFO, solver process) FAST_TIMING's
1.5 ms send time made 2-8 % of the cycles of mpc-daqp and mpc-preview deadline fallbacks on a
quiet machine and 70-95 % on a loaded one, against at most 8 in 4000 at the default
(docs/daemon.md, "Timing defaults"). FAST_TIMING (tau_c = Ts/2) is for loops that answer
within its 1.5 ms at p99 (there, the generated C); docs/control.md, "The actuation delay",
has what it buys in comfort.
"""

from __future__ import annotations

from dataclasses import dataclass

CYCLE = 0.005  # s, the 200 Hz loop: state period Ts
ACTUATION_DELAY = 0.005  # s, tau_c: command n acts from t_n + ACTUATION_DELAY
DEADLINE = 0.004  # s after state n's arrival by which its command is on the bus


@dataclass(frozen=True)
class LoopTiming:
    """Where in the cycle a loop's command acts: the daemon's ``timing`` keys (s)."""

    actuation_delay: float  # s, tau_c (Eq. 3.1), also the plant's --tau-c
    deadline: float  # s after the state's arrival, < actuation_delay

    def section(self) -> dict[str, float]:
        """The daemon config's ``timing`` entries for this timing."""
        return {"actuation_delay": self.actuation_delay, "deadline": self.deadline}


DEFAULT_TIMING = LoopTiming(ACTUATION_DELAY, DEADLINE)
# The thesis's timing, which loops whose processes share one CPU or one GIL need whatever the
# default (the in-process rig and the demo, hil/rig.py; the vcan rig inside User-Mode Linux,
# docs/soak.md "The rig's timing inside UML"): the daemon's own answer there can take longer
# than a faster timing's send time.
THESIS_TIMING = LoopTiming(CYCLE, 0.004)
# Half a period: the command acts 2.5 ms after the state (deadline 2 ms, send time 1.5 ms).
FAST_TIMING = LoopTiming(CYCLE / 2, 0.002)
