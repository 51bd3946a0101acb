"""Real-time set-up: the one home of SCHED_FIFO, CPU affinity and the priorities they use.

After openpilot's ``common/realtime.py``: the daemon (its control loop and solver, in
``controller/daemon``) and the rig's own processes (``hil/``: plant node, fault proxy, recorder,
benches, the UML host placement) set and restore their scheduling through these functions, and
the priorities below are the ladder they run at. ``controller/`` may not import ``hil/``, so the
home is here and ``hil.sched`` re-exports the rig's part of it.

Every set-up is "where allowed": without root, CAP_SYS_NICE or an RLIMIT_RTPRIO (or on an OS
without SCHED_FIFO) the call changes nothing and says why instead of raising, and the caller
decides whether to warn. All calls act on the calling thread (Linux: pid 0 = the caller);
threads started later inherit its policy.
"""

from __future__ import annotations

import contextlib
import os
import sys
from collections.abc import Iterable, Iterator


def solver_priority(loop_priority: int) -> int:
    """The solver's SCHED_FIFO priority under a control loop at ``loop_priority``.

    One below it, so the loop preempts its own solver, and at least 1.

    Args:
        loop_priority: the loop's SCHED_FIFO priority, 1-99 (config realtime.priority).
    """
    return max(loop_priority - 1, 1)


# The SCHED_FIFO ladder (1-99, a higher priority preempts a lower one). The order is what
# matters: whatever delivers or watches the frames runs above whatever reacts to them, so that
# a late command is the daemon's own lateness and not the rig's.
STALL_CANARY_PRIORITY = 80  # hil/stall_canary: above everything it watches for stalls
SOFTIRQ_PRIORITY = 70  # the UML guest's ksoftirqd, which delivers the vcan frames
PLANT_PRIORITY = 60  # the plant node (demo, soak): its samples go out on time
FAULTS_PRIORITY = 55  # the fault proxy: it is the wire, above the daemon, below the plant
LOOP_PRIORITY = 50  # the daemon's control loop (config realtime.priority, its default)
# hil/stall_canary's contention canary: just above the daemon's loop, so it is late whenever
# anything above the daemon (the rig's plant and proxy, the softirq, a stopped machine) holds
# the CPU, and never because of the daemon or its solver
CONTENTION_CANARY_PRIORITY = LOOP_PRIORITY + 1
SOLVER_PRIORITY = solver_priority(LOOP_PRIORITY)  # the solver process, one below the loop
RECORDER_PRIORITY = 40  # the demo's recorder thread, below the daemon (it shares the GIL)
UML_HOST_PRIORITY = 10  # host SCHED_FIFO of the UML guest, below the host's kernel threads

# The interpreter's switch interval (sys.setswitchinterval) while a real-time thread shares the
# GIL with others: a thread that wants the GIL gets it within about this (the default 5 ms
# would eat the whole deadline).
GIL_SWITCH_INTERVAL = 0.0002  # s

# A process forked from a thread with this flag starts at SCHED_OTHER (0 where unknown).
RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0)


def set_affinity(cpus: Iterable[int]) -> str | None:
    """Pin the calling thread to ``cpus`` (CPU numbers).

    Returns:
        None when done, else why not (the error's text).
    """
    try:
        os.sched_setaffinity(0, set(cpus))
    except (OSError, ValueError) as exc:
        return str(exc)
    return None


def affinity() -> tuple[int, ...]:
    """The CPUs the calling thread may run on, sorted (empty where the OS does not say)."""
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except OSError:
        return ()


def set_fifo(priority: int, reset_on_fork: bool = False, tid: int = 0) -> str | None:
    """Put the calling thread (or thread ``tid``) under SCHED_FIFO at ``priority``.

    Args:
        priority: 1-99.
        reset_on_fork: a process started from this thread begins at SCHED_OTHER instead of
            inheriting the priority.
        tid: the thread's native id; 0: the calling thread.

    Returns:
        None when granted, else why not (the error's text).
    """
    try:
        flags = RESET_ON_FORK if reset_on_fork else 0
        os.sched_setscheduler(tid, os.SCHED_FIFO | flags, os.sched_param(priority))
    except (OSError, AttributeError) as exc:
        return str(exc)
    return None


def normal_priority(tid: int = 0) -> None:
    """Back to SCHED_OTHER if the calling thread (or thread ``tid``) runs at a real-time policy.

    Always permitted; nothing to do otherwise.

    Args:
        tid: the thread's native id; 0: the calling thread.
    """
    try:
        policy = os.sched_getscheduler(tid) & ~RESET_ON_FORK
        if policy in (os.SCHED_FIFO, os.SCHED_RR):
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError):
        pass


def try_sched_fifo(priority: int, who: str | None = None) -> bool:
    """:func:`set_fifo` for the calling process (its threads started later inherit it).

    Args:
        priority: 1-99.
        who: names the caller in the warning on stderr when not permitted; None: no warning.

    Returns:
        True if granted.
    """
    why = set_fifo(priority)
    if why is None:
        return True
    if who is not None:
        print(f"{who}: SCHED_FIFO {priority} not permitted ({why}); running at normal "
              "priority", file=sys.stderr)
    return False


@contextlib.contextmanager
def sched_fifo_while(priority: int, who: str | None = None) -> Iterator[bool]:
    """The calling thread at SCHED_FIFO ``priority`` for a ``with`` block, then its old policy.

    A process that goes on after the block (a test run, an interactive session) keeps no
    real-time thread. Not granted: warns as :func:`try_sched_fifo` with ``who``.

    Yields:
        Whether SCHED_FIFO was granted.
    """
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
    except (OSError, AttributeError):
        yield False
        return
    granted = try_sched_fifo(priority, who)
    try:
        yield granted
    finally:
        if granted:
            try:
                os.sched_setscheduler(0, old_policy, old_param)
            except OSError:
                pass


def fifo_permitted() -> bool:
    """True if this process may set SCHED_FIFO (root, CAP_SYS_NICE or an RLIMIT_RTPRIO)."""
    if not hasattr(os, "sched_setscheduler"):
        return False
    if os.geteuid() == 0:
        return True
    try:
        import resource

        return resource.getrlimit(resource.RLIMIT_RTPRIO)[0] > 0
    except (ImportError, OSError, ValueError):
        return False
