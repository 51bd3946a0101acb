"""What the solver executor builds and how it misbehaves in tests: :class:`WorkerSpec` (picklable:
it crosses to the solver process) and :class:`Injection`."""

from __future__ import annotations

from dataclasses import dataclass, field

# A request's stall (the pipe's request record carries it): picked by the control loop at run
# time (testing.inject_after_active, controller/daemon/injection.py), or none.
NO_STALL, STALL_SLOW, STALL_BLOCK = 0, 1, 2
STALL_NAMES = {STALL_SLOW: "slow", STALL_BLOCK: "block"}


@dataclass(frozen=True)
class Injection:
    """Test-only misbehaviour of the solver, keyed by the unwrapped state sequence number.

    ``slow_s``, ``block_s``: s a slow / blocking state stalls the solver before its controller
    call: a state of ``block_seqs`` / ``slow_seqs``, or one whose request asks for that stall.
    """

    slow_seqs: tuple[int, ...] = ()
    slow_s: float = 0.006
    block_seqs: tuple[int, ...] = ()
    block_s: float = 0.050
    hold_gil: bool = False  # stall inside C code holding the GIL (ctypes.PyDLL usleep)
    nan_seqs: tuple[int, ...] = ()
    active_seqs: tuple[int, ...] = ()  # return an active (energy-adding) force

    @property
    def any(self) -> bool:
        """Whether any state is slowed, blocked or answered NaN or active (hold_gil aside)."""
        return bool(self.slow_seqs or self.block_seqs or self.nan_seqs or self.active_seqs)

    def stall_s(self, s64: int, stall: int = NO_STALL) -> float:
        """s the solver stalls before the controller call of state ``s64`` whose request asked
        for ``stall`` (NO_STALL, STALL_SLOW, STALL_BLOCK); 0.0: none. A block wins."""
        if stall == STALL_BLOCK or s64 in self.block_seqs:
            return self.block_s
        if stall == STALL_SLOW or s64 in self.slow_seqs:
            return self.slow_s
        return 0.0


@dataclass(frozen=True)
class WorkerSpec:
    """Everything the worker process needs to build its controller (picklable)."""

    controller: str = "mpc"
    params_path: str | None = None
    design_params_path: str | None = None
    factory: str | None = None  # "module:function(name, params, design_params)", tests only
    injection: Injection = field(default_factory=Injection)
    cpu_affinity: tuple[int, ...] | None = None
    sched_priority: int | None = None  # SCHED_FIFO priority of the solver process (None: off)
    warmup_cycles: int = 50
    busy_poll: float = 0.0  # s: spin this long either side of the next expected request
    period: float = 0.005  # s between requests (the state period)
    # s, timing.actuation_delay: the MPC family is designed for it (registry tau_c); None:
    # the presets' (dbc/timing.py)
    actuation_delay: float | None = None
    start_method: str = "forkserver"  # multiprocessing start method of the solver process


# Imported once by the forkserver (``start_method`` forkserver), so that a solver process forked
# from it, the first one and every restart, only builds its controller: the modules of every
# registered controller (a missing optional one is skipped by multiprocessing). The package
# controller.daemon.worker imports all its modules.
FORKSERVER_PRELOAD = ("numpy", "scipy.linalg", "scipy.sparse", "osqp", "plant.params",
                      "controller.daemon.worker", "controller.registry",
                      "controller.baselines", "controller.mpc",
                      "controller.codegen.ctypes_controller")
