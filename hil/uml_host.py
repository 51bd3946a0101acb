"""Where the User-Mode Linux guest runs on its host: one host CPU, at a host real-time priority.

A UML guest is a set of host processes: the UML kernel and one host process per guest address
space, which the kernel drives with ptrace. Every guest system call is a ptrace stop of the
guest's host process and a wake-up of the kernel's, and back. Left to the host scheduler, the
two sit on different host CPUs, so each hand-over is a cross-CPU wake-up (an IPI, and in a VM a
vCPU woken from idle). Pinned to one host CPU, the hand-over is a plain context switch, several
times cheaper (measurements: docs/soak.md, "The guest's place on the host").

At SCHED_OTHER the guest also waits behind every ordinary host process on that CPU, and its
real-time tasks (plant, daemon, canary at guest SCHED_FIFO) lose real time with it. At a low host
SCHED_FIFO priority (:data:`HOST_RT_PRIORITY`, below the host's own kernel threads at 50 and up)
it preempts ordinary host load instead. The duty is bounded: the guest is pinned to ONE host CPU,
so every other CPU stays for the host, and where the host has a single CPU the kernel's real-time
throttling (``kernel.sched_rt_runtime_us`` < period) must be on, else no FIFO is set.

The placement is applied in the UML kernel process before exec (``preexec_fn``); every guest
process it forks inherits CPU and policy.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from controller.realtime import UML_HOST_PRIORITY
from hil.sched import fifo_permitted, try_sched_fifo

HOST_RT_PRIORITY = UML_HOST_PRIORITY  # host SCHED_FIFO of the UML processes (0 = SCHED_OTHER)
RT_RUNTIME = Path("/proc/sys/kernel/sched_rt_runtime_us")
RT_PERIOD = Path("/proc/sys/kernel/sched_rt_period_us")


@dataclass(frozen=True)
class HostPlacement:
    """The host CPU (None: not pinned) and host SCHED_FIFO priority (0: none) of the guest,
    with the reasons for anything asked for and not done."""

    cpu: int | None
    priority: int
    notes: tuple[str, ...] = field(default_factory=tuple)

    def describe(self) -> str:
        cpu = f"host CPU {self.cpu}" if self.cpu is not None else "any host CPU"
        pol = f"host SCHED_FIFO {self.priority}" if self.priority else "host SCHED_OTHER"
        return f"{cpu}, {pol}" + "".join(f"; {n}" for n in self.notes)


def rt_throttled(runtime_path: Path = RT_RUNTIME, period_path: Path = RT_PERIOD) -> bool:
    """True if the host kernel caps real-time tasks below 100 % of each period."""
    try:
        runtime = int(runtime_path.read_text())
        period = int(period_path.read_text())
    except (OSError, ValueError):
        return False
    return 0 <= runtime < period


def plan(cpu: int | str | None = "auto", priority: int = HOST_RT_PRIORITY,
         cpus: set[int] | None = None, throttled: bool | None = None,
         permitted: bool | None = None) -> HostPlacement:
    """Decide the guest's host placement.

    ``cpu``: "auto" (the highest CPU this process may use, when it may use more than one),
    an int, or None (not pinned). ``priority``: host SCHED_FIFO 1-99, 0 = none. ``cpus``,
    ``throttled``, ``permitted``: this host's allowed CPUs, real-time throttling and FIFO right
    (default: read from the host). FIFO needs the guest pinned on a multi-CPU host, or the
    kernel's throttling on; a request that cannot be met leaves a note, never an error.
    """
    if not 0 <= priority <= 99:
        raise ValueError(f"host real-time priority must be 0-99, got {priority}")
    cpus = set(os.sched_getaffinity(0)) if cpus is None else set(cpus)
    notes: list[str] = []
    chosen: int | None
    if cpu == "auto":
        chosen = max(cpus) if len(cpus) > 1 else None
    elif cpu is None:
        chosen = None
    else:
        chosen = int(cpu)
        if chosen not in cpus:
            raise ValueError(f"host CPU {chosen} is not one this process may use "
                             f"({sorted(cpus)})")
    if priority:
        permitted = fifo_permitted() if permitted is None else permitted
        throttled = rt_throttled() if throttled is None else throttled
        bounded = (chosen is not None and len(cpus) > 1) or throttled
        if not permitted:
            notes.append(f"host SCHED_FIFO {priority} not permitted (needs root or "
                         "CAP_SYS_NICE): the guest runs at SCHED_OTHER and ordinary host load "
                         "delays it")
            priority = 0
        elif not bounded:
            notes.append(f"host SCHED_FIFO {priority} not set: the guest is not pinned to one "
                         "of several CPUs and kernel.sched_rt_runtime_us is -1 (no real-time "
                         "throttling), so nothing would bound its duty")
            priority = 0
    return HostPlacement(chosen, priority, tuple(notes))


def apply(placement: HostPlacement) -> None:
    """Put the calling process on the placement's CPU and policy (in the child, before exec:
    every guest process UML forks inherits both). Errors are ignored: :func:`plan` checked."""
    if placement.cpu is not None:
        try:
            os.sched_setaffinity(0, {placement.cpu})
        except OSError:
            pass
    if placement.priority:
        try_sched_fifo(placement.priority)
