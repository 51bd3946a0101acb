"""The solver's side, the same in the three executors: build and warm up the controller, set
up the solver's real-time scheduling (controller/realtime.py) and call the controller once per
request with the test injections.

If the controller exposes a ``time_budget_s`` (or ``time_budget``) attribute (anytime solvers:
the interior-point MPC stops at the budget with a feasible iterate), it is set for each request
to the request's budget: min(controller.time_budget, time left before send_at minus
timing.deadline_margin), computed by the loop.
"""

from __future__ import annotations

import ctypes
import importlib
import time
from typing import Any

import numpy as np

from controller import realtime
from plant.state import N_STATES, Measurement

from .pipe import ERROR, OK
from .spec import NO_STALL, Injection, WorkerSpec

BUDGET_ATTRS = ("time_budget_s", "time_budget")  # an anytime controller's budget (s), first found
WARMUP_SPEED = 20.0  # m/s of the warm-up calls (a zero state: any speed the controller takes)
WARMUP_PERIOD = 0.005  # s between the warm-up calls' dates


def _stall(seconds: float, hold_gil: bool) -> None:
    if hold_gil:
        # PyDLL does not release the GIL: this is a C call that blocks the whole interpreter.
        ctypes.PyDLL(None).usleep(int(seconds * 1e6))
    else:
        time.sleep(seconds)


def build_controller(spec: WorkerSpec):
    """The controller of ``spec``, built in whichever process calls it.

    Built by ``spec.factory`` if set, else by controller.registry.make_controller, for the
    truck of ``spec.params_path`` (None: the loaded truck) and the design truck of
    ``spec.design_params_path`` (None: the same truck); an MPC predicts over the daemon's
    actuation delay (``spec.actuation_delay``).

    Returns:
        The controller: ``command(Measurement)`` gives its (4,) N forces, FL FR RL RR.

    Raises:
        ValueError: the controller is offline only (controller.base.offline_only).
    """
    from plant.params import load_params

    params = load_params(spec.params_path)
    design = load_params(spec.design_params_path) if spec.design_params_path else params
    if spec.factory:
        mod_name, _, fn_name = spec.factory.partition(":")
        fn = getattr(importlib.import_module(mod_name), fn_name)
        ctrl = fn(spec.controller, params, design)
    else:
        from controller.registry import make_controller  # the controller engineer's registry

        ctrl = make_controller(spec.controller, params, design, tau_c=spec.actuation_delay)
    from controller.base import offline_only

    reason = offline_only(ctrl, spec.controller)  # config load refuses the name; this
    if reason:  # catches a factory's
        raise ValueError(f"controller {reason}")
    return ctrl


def find_budget_attr(ctrl: Any) -> str | None:
    """The name of ``ctrl``'s time-budget attribute (BUDGET_ATTRS), None if it has none."""
    return next((a for a in BUDGET_ATTRS if hasattr(ctrl, a)), None)


def build_warm_controller(spec: WorkerSpec):
    """The controller of ``spec``, warmed up and reset.

    Warm-up: ``spec.warmup_cycles`` calls on a zero state, so first-call costs such as imports,
    caches and BLAS set-up fall before the first real cycle.

    Returns:
        (controller, the name of its time-budget attribute; None if it has none).
    """
    ctrl = build_controller(spec)
    ctrl.reset()
    x = np.zeros(N_STATES)
    for k in range(spec.warmup_cycles):
        ctrl.command(Measurement(t=k * WARMUP_PERIOD, x=x, speed=WARMUP_SPEED, seq=k % 256))
    ctrl.reset()
    return ctrl, find_budget_attr(ctrl)


def controller_timing(ctrl) -> dict:
    """The sampling time and computational delay a controller was designed for, if it says.

    Returns:
        {"ts": s, "tau_c": s} from the MPC's ``settings.ts`` / ``settings.tau_c`` (thesis
        Eq. 3.1), or a baseline's own ``ts`` / ``tau_c`` (sh-add, clipped-lq: their delay
        models), each only where it is a number; {} otherwise.
    """
    st = getattr(ctrl, "settings", None)
    if st is None:
        st = ctrl
    out = {}
    for key in ("ts", "tau_c"):
        v = getattr(st, key, None)
        if isinstance(v, (int, float)):
            out[key] = float(v)
    return out


def apply_realtime(spec: WorkerSpec) -> None:
    """Set the solver's CPU affinity and SCHED_FIFO priority on the calling process or thread.

    Linux: pid 0 = the caller. Each is skipped silently when not permitted: the main loop
    reports whether SCHED_FIFO was granted.

    The solver process builds its controller (seconds inside UML) at normal priority
    (:func:`controller.realtime.normal_priority` first) and takes its SCHED_FIFO priority
    (``spec.sched_priority``: :func:`controller.realtime.solver_priority` of the loop's) only
    when ready: a restart from the control loop's thread (SCHED_FIFO, reset-on-fork normally
    keeps it from inheriting it) must never run the build at the loop's own priority, where it
    would starve the loop.

    Args:
        spec: ``cpu_affinity`` (CPU numbers; empty or None: unchanged) and ``sched_priority``
            (1-99; None or 0: unchanged).
    """
    if spec.cpu_affinity:
        realtime.set_affinity(spec.cpu_affinity)
    if spec.sched_priority:
        realtime.set_fifo(spec.sched_priority)


def injected(u: np.ndarray, inj: Injection, s64: int, xs) -> np.ndarray:
    """The forces after the test injections of state ``s64``.

    Args:
        u: (4,) N, FL FR RL RR: the controller's command.
        inj: the injections.
        s64: the state's unwrapped sequence number.
        xs: (22,) state; x[11:15] are the damper velocities, m/s.

    Returns:
        (4,) N: [NaN, 0, 0, 0] (nan_seqs) or an active 5 kN force along the damper velocities
        (active_seqs); ``u`` itself otherwise.
    """
    if s64 in inj.nan_seqs:
        u = np.array([np.nan, 0.0, 0.0, 0.0])
    if s64 in inj.active_seqs:
        u = 5000.0 * np.sign(np.asarray(xs, dtype=float)[11:15])
    return u


def solve_one(ctrl, budget_attr: str | None, inj: Injection, s64: int, t: float, speed: float,
              budget: float, xs, preview=None, stall: int = NO_STALL
              ) -> tuple[tuple[float, ...], float, float, int]:
    """One controller call with the test injections.

    Any exception becomes status ERROR with zero forces (the loop then falls back).

    Args:
        ctrl: the controller (:func:`build_warm_controller`).
        budget_attr: its time-budget attribute, set to ``budget`` first; None: none.
        inj: the test injections.
        s64: the state's unwrapped sequence number (the Measurement's seq is s64 % 256).
        t: the state's date, s.
        speed: vehicle speed, m/s.
        budget: s of solver time.
        xs: (22,) state, STATE_NAMES order.
        preview: the state's Measurement.preview (None: none).
        stall: the stall the request asked for (spec.NO_STALL, STALL_SLOW, STALL_BLOCK).

    Returns:
        ((4,) forces N FL FR RL RR, wall s, thread CPU s, status OK or ERROR).
    """
    t0, c0 = time.perf_counter(), time.thread_time()
    status = OK
    try:
        if budget_attr is not None:
            setattr(ctrl, budget_attr, budget)
        pause = inj.stall_s(s64, stall)
        if pause:
            _stall(pause, inj.hold_gil)
        u = np.asarray(ctrl.command(Measurement(t=t, x=np.array(xs, dtype=float), speed=speed,
                                                seq=s64 % 256, preview=preview)),
                       dtype=float).reshape(4)
        u = injected(u, inj, s64, xs)
    except BaseException:  # noqa: BLE001 - any solver failure becomes a fallback
        u = np.zeros(4)
        status = ERROR
    dt, cpu = time.perf_counter() - t0, time.thread_time() - c0
    return tuple(float(f) for f in u), dt, cpu, status
