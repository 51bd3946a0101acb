"""Judging a soak: the report's derived sections (unanswered cycles by cause, stalls, the
alias check, the CPU budget) and ``verdict`` (report dict -> ok and problems)."""

from __future__ import annotations

from typing import Any

from dbc.sequence import ALIAS_CYCLES
from hil.soak.config import MAX_SLIP_FRACTION


def solver_ready(rep: dict[str, Any]) -> dict[str, float]:
    """Memory series of the solver processes the soak's kills started (``daemon.solver.2``
    for the first kill's restart, ...) -> t_s when MPC answered again (the kill's t_s +
    ``resumed_after_s``): a fresh solver builds its controller for seconds (in UML 1.6-1.9 s
    forked from the forkserver, 3.9-21.9 s spawned), which is start-up, not growth. Only when
    every restart was a kill's."""
    kills = [k for k in (rep.get("solver_kills") or {}).get("at", []) if k["pid"] is not None]
    if not kills or int((rep.get("daemon") or {}).get("worker_restarts") or 0) != len(kills):
        return {}
    return {f"daemon.solver.{i + 2}": k["t_s"] + k["resumed_after_s"]
            for i, k in enumerate(kills) if k.get("resumed_after_s") is not None}


def cpu_budget(window: dict[str, dict[str, float]], plant: dict[str, Any],
               period: float = 0.005) -> dict[str, Any]:
    """CPU each rig process used per control cycle (ms) over the run, and the sum as a fraction
    of one CPU (inside User-Mode Linux the whole rig shares its single CPU)."""
    per = {name: {"ms_per_cycle": round(w["cpu_fraction"] * period * 1e3, 4),
                  "cpu_fraction": w["cpu_fraction"], "cpu_s": w["cpu_s"]}
           for name, w in sorted(window.items())}
    total = sum(w["cpu_fraction"] for w in window.values())
    return {"processes": per, "total_fraction": round(total, 4),
            "total_ms_per_cycle": round(total * period * 1e3, 4),
            "plant_cpu_s_own": plant.get("cpu_s"),
            "note": "utime+stime from /proc/PID/stat between the first and the last memory "
                    "sample (plant real-time start to end), one CPU = 1.0"}


def unanswered_causes(audit: dict[str, Any], daemon: dict[str, Any]) -> dict[str, Any]:
    """The log audit's cycles without a command, split by what the daemon says of them (its
    exit summary): skipped as stale and left unanswered (``daemon_skipped_stale``: picked up
    older than timing.max_state_age, or a newer state already read, and too old to answer
    within the alias window; ``daemon_skipped_answered`` counts the skipped states that did
    get a passive fallback, and ``daemon_skipped_superseded`` / ``_too_old`` split all skipped
    states), not answered for bad input, and the rest (the daemon never saw the state, or
    its answer was lost, unmatched or ambiguous on the bus). Each of them is a cycle without
    a command; this says why, it forgives none."""
    total = int(audit["unanswered_states"])
    if not daemon or daemon.get("unanswered_states") is None:
        return {"total": total}
    skipped = int(daemon.get("stale_skipped") or 0)
    superseded = int(daemon.get("stale_superseded") or 0)
    answered = int(daemon.get("stale_answered") or 0)
    unans = int(daemon["unanswered_states"])
    return {"total": total, "daemon_skipped_stale": skipped - answered,
            "daemon_skipped_answered": answered,
            "daemon_skipped_superseded": superseded,
            "daemon_skipped_too_old": skipped - superseded,
            "daemon_stale_age_max_ms": daemon.get("stale_age_max_ms"),
            "daemon_not_answered_other": unans - (skipped - answered),
            "not_accounted_by_daemon": total - unans,
            "daemon_states": daemon.get("states")}


def unanswered_stalls(audit: dict[str, Any], daemon: dict[str, Any],
                      first_wall: float | None, window: float = 0.5) -> list[dict[str, Any]]:
    """Each listed run of unanswered states (the log audit's ``unanswered_at``) with what
    stopped: ``machine`` when the plant's own state stream was silent for at least half of
    the command silence around it (the whole guest or host stopped), else ``controller``
    (the daemon was silent while the plant ran). Beside it the daemon's own worst pick-up
    delay and command gap (its summary's ``worst``, wall clock) within ``window`` s of the
    run: a long pick-up delay says the daemon's loop did not get to the state (not
    scheduled, or blocked before reading); none says it was not among the daemon's 10
    worst. The bus times are wall clock (kernel receive stamps), as the daemon's."""
    worst = (daemon or {}).get("worst") or {}

    def near(kind: str, t: float) -> float | None:
        ms = [e["ms"] for e in worst.get(kind, []) if abs(e["wall"] - t) <= window]
        return max(ms) if ms else None

    out = []
    for u in audit.get("unanswered_at") or []:
        t = (first_wall or 0.0) + u["t_s"]
        machine = u["max_state_gap_ms"] >= 0.5 * u["max_command_gap_ms"]
        out.append({**u, "stopped": "machine" if machine else "controller",
                    "daemon_worst_pickup_ms": near("pickup", t),
                    "daemon_worst_period_ms": near("period", t)})
    return out


def alias_check(daemon: dict[str, Any], period: float = 0.005) -> dict[str, Any]:
    """The log audit attributes an answer to the newest state of its 4-bit sequence, relying on
    the daemon never sending one :data:`ALIAS_CYCLES` periods or more after its state arrived
    (dbc/sequence.py). The daemon enforces that with an age check right before each send (no
    answer ``ANSWER_CYCLES`` periods old or more is sent): ``answer_age_max_ms`` in its summary,
    the oldest answer at that check, is the basis. ``daemon_latency_max_ms`` (arrival to the
    return of the send, its own clock) is reported beside it: a stall inside or after the send
    call inflates it without the frame being late on the bus (the bus latency is the audit's).
    An answer that did alias would also show in the audit as ambiguous, out of order or
    duplicated (the verdict checks those). Daemons without the key: the latency maximum is the
    basis."""
    d = daemon or {}
    mx = (d.get("latency") or {}).get("max_ms")
    age = d.get("answer_age_max_ms")
    basis = "answer_age_max_ms" if age is not None else "daemon_latency_max_ms"
    value = age if age is not None else mx
    limit = ALIAS_CYCLES * period * 1e3
    return {"daemon_latency_max_ms": mx, "answer_age_max_ms": age, "basis": basis,
            "limit_ms": limit, "ok": None if value is None else bool(value < limit)}


def allowed_unanswered(inj: dict[str, Any] | None) -> int:
    """Cycles the injector broke on purpose: frames it dropped, delayed, reordered or flipped
    (each breaks at most one state or one answer)."""
    if not inj:
        return 0
    return int(sum(f["applied"] for f in inj.get("faults", [])
                   if f["kind"] in ("drop", "delay", "reorder", "bitflip")))


def sensor_fault_report(faults: list, plant: dict[str, Any], daemon: dict[str, Any],
                        first_active: list[float | None]) -> list[dict[str, Any]]:
    """Per sensor fault of the schedule (hil.faults.Fault, in schedule order): the frames the
    plant applied it to (``applied``) and their wall window (``wall_first`` .. ``wall_last``,
    the plant's ``sensor_fault_windows``), what the daemon detected (``detected``: its
    summary's ``sensor_faults`` on that channel, each an estimated state not answered; for a
    dropped frame its assembler's ``missing`` count of that frame) and ``resumed_after_s``:
    bus s from the last faulty frame to the first ACTIVE command after it (``first_active``,
    from the log; None: the daemon did not come back)."""
    windows = plant.get("sensor_fault_windows") or []
    applied = plant.get("sensor_faults") or []
    found = (daemon or {}).get("sensor_faults") or {}
    missing = ((daemon or {}).get("sensor_frames") or {}).get("missing") or {}
    out = []
    for i, f in enumerate(faults):
        w = windows[i] if i < len(windows) else {}
        if f.kind == "sensor_frame_drop":
            detected = {f"{m}/missing": int(missing[m]) for m in f.frames if missing.get(m)}
        else:
            detected = {k: int(n) for k, n in found.items() if k.split("/")[0] == f.channel}
        t, last = (first_active[i] if i < len(first_active) else None), w.get("wall_last")
        out.append({"kind": f.kind, "channel": f.channel, "frames": list(f.frames),
                    "start": f.start, "stop": f.stop,
                    "applied": int(applied[i]["applied"]) if i < len(applied) else 0,
                    "wall_first": w.get("wall_first"), "wall_last": last,
                    "detected": detected,
                    "resumed_after_s": (None if t is None or last is None
                                        else round(t - last, 3))})
    return out


def sensor_fault_unanswered(faults: list[dict[str, Any]] | None) -> int:
    """Cycles the schedule's sensor faults broke on purpose: every estimated state the daemon
    found faulty on an injected channel is bad input, not answered (a dropped frame leaves
    an incomplete cycle, which is no state in the log)."""
    return sum(n for f in faults or [] if f["kind"] != "sensor_frame_drop"
               for n in f["detected"].values())


def sensor_problems(plant: dict[str, Any], faults: list[dict[str, Any]]) -> list[str]:
    """The verdict's rules for a plant that sends the sensor frames (``plant``: its report).
    No velocity is on the wire: the plant judges each answer at the true damper velocity of
    its state (none may be active; outside the true region but not active the damper
    saturates it, counted); it must have fed its sensor model at every integration point;
    each sensor fault of the schedule (:func:`sensor_fault_report`) must have been applied,
    detected by the daemon and left behind (ACTIVE again)."""
    active = int((plant.get("audit") or {}).get("non_passive_active") or 0)
    pushes = int(plant.get("sensor_pushes_at_instant") or 0)
    out = [text for n, text in (
        (active, f"{active} command(s) active at the true damper velocity (the plant's audit)"),
        (pushes, f"the plant fed its sensor model at {pushes} instant(s) only, not at every "
                 "integration point")) if n]
    for f in faults:
        what = f"{f['kind']} on {f['channel'] or ', '.join(f['frames'])}"
        if not f["applied"]:
            out.append(f"sensor fault {what} ({f['start']:g}-{f['stop']} s) never applied "
                       "(its window is not in the run)")
        elif not f["detected"]:
            out.append(f"the daemon did not detect the sensor fault {what}")
        elif f["resumed_after_s"] is None:
            out.append(f"the daemon did not return to ACTIVE after the sensor fault {what}")
    return out


def verdict(rep: dict[str, Any]) -> dict[str, Any]:
    """The soak's verdict from its report: ok when no rule finds a problem (passivity, cycles
    without a command beyond what the faults broke on purpose, real time, the 4-bit sequence,
    the recorder, the solver kills, memory growth, the processes); ``unanswered_allowed``:
    the cycles the faults broke on purpose."""
    a = rep["audit"]
    pl = rep.get("plant") or {}
    allow = _allowed(rep)
    problems = _passivity_problems(rep, a, pl)
    problems += _unanswered_problems(rep, a, allow)
    problems += _realtime_problems(rep, pl)
    problems += _sequence_problems(rep, a)
    if rep.get("recorder_dropped"):
        problems.append(f"the recorder lost {rep['recorder_dropped']} frame(s) (its receive "
                        "queue was full: it was not scheduled for seconds): the log and its "
                        "audit are incomplete")
    problems += _solver_kill_problems(rep)
    problems += rep["memory"]["over_limit"]
    problems += rep.get("process_errors", [])
    return {"ok": not problems, "problems": problems, "unanswered_allowed": allow}


def _allowed(rep: dict[str, Any]) -> int:
    """Cycles without a command the faults caused on purpose: the injector's, the sensor
    faults' and the states after those while the estimate settles (not answered)."""
    sensor_faults = rep.get("sensor_faults") or []
    allow = allowed_unanswered(rep.get("injector")) + sensor_fault_unanswered(sensor_faults)
    if sensor_faults:
        allow += int(((rep.get("daemon") or {}).get("input_faults") or {}).get(
            "sensor_settling", 0))
    return allow


def _passivity_problems(rep: dict[str, Any], a: dict[str, Any],
                        pl: dict[str, Any]) -> list[str]:
    """Non-passive commands on the bus (the log audit ``a``) or at the damper (the plant's
    report ``pl``; with sensor frames :func:`sensor_problems`)."""
    plant = pl.get("audit") or {}
    problems = []
    if a["non_passive"]:
        problems.append(f"{a['non_passive']} non-passive command(s) on the bus")
    if pl.get("outputs") == "sensors":
        problems += sensor_problems(pl, rep.get("sensor_faults") or [])
    elif plant.get("non_passive_applied"):
        problems.append(f"{plant['non_passive_applied']} non-passive command(s) applied by the "
                        "damper ECU")
    return problems


def _unanswered_problems(rep: dict[str, Any], a: dict[str, Any], allow: int) -> list[str]:
    """More cycles without a command than ``allow`` (with the daemon's account of them), and
    without an injector, unmatched or duplicated commands."""
    problems = []
    if a["unanswered_states"] > allow:
        c = rep.get("unanswered_by_cause") or {}
        why = ""
        if "daemon_skipped_stale" in c:
            why = (f": {c['daemon_skipped_stale']} skipped by the daemon as stale "
                   f"and left unanswered ({c['daemon_skipped_superseded']} skipped as "
                   f"superseded, {c.get('daemon_skipped_answered', 0)} answered with a "
                   "passive fallback), "
                   f"{c['daemon_not_answered_other']} not answered for bad input, "
                   f"{c['not_accounted_by_daemon']} not accounted for by the daemon")
        problems.append(f"{a['unanswered_states']} cycle(s) without a command"
                        + (f" (more than the {allow} the injector broke)" if allow else "")
                        + why)
    if not rep.get("injector") and (a["unmatched_commands"] or a["duplicates"]):
        problems.append(f"{a['unmatched_commands']} unmatched and {a['duplicates']} duplicated "
                        "command(s)")
    return problems


def _realtime_problems(rep: dict[str, Any], pl: dict[str, Any]) -> list[str]:
    """The plant node could not keep real time: states skipped late, or its clock slipped by
    more than the allowed share of the run."""
    problems = []
    skipped = pl.get("states_skipped_late", 0)
    if skipped:
        problems.append(f"{skipped} cycle(s) without a state: the plant node was more than "
                        f"{(pl.get('skip_after_s') or 0) * 1e3:.1f} ms late "
                        "(the machine could not keep real time)")
    slip, dur = float(pl.get("clock_slip_s") or 0.0), float(rep.get("duration_s") or 0.0)
    max_slip = float((rep.get("config") or {}).get("max_slip_fraction", MAX_SLIP_FRACTION))
    if dur and slip > max_slip * dur:
        problems.append(f"the plant's clock slipped {slip:.2f} s in {pl.get('clock_slips')} "
                        f"stall(s), more than {100 * max_slip:g} % of the run (the machine "
                        "could not keep real time)")
    return problems


def _sequence_problems(rep: dict[str, Any], a: dict[str, Any]) -> list[str]:
    """Answers the 4-bit sequence cannot tell, out of order, or sent too late for it
    (:func:`alias_check`)."""
    problems = []
    if a.get("ambiguous_commands"):
        problems.append(f"{a['ambiguous_commands']} answer(s) whose state the 4-bit sequence "
                        "cannot tell (an alias or a burst)")
    if a.get("out_of_order_commands"):
        problems.append(f"{a['out_of_order_commands']} answer(s) to an older state than the "
                        "answer before")
    al = rep.get("alias_check") or {}
    if al.get("ok") is False:
        value = al.get(al.get("basis") or "daemon_latency_max_ms")
        problems.append(f"the daemon sent an answer {value:.1f} ms after "
                        f"its state arrived (>= {al['limit_ms']:g} ms: it could carry a newer "
                        "state's 4-bit sequence)")
    return problems


def _solver_kill_problems(rep: dict[str, Any]) -> list[str]:
    """With ``--kill-solver-every``: every kill restarted, a solver running at each next kill,
    and MPC back after each."""
    kills = rep.get("solver_kills")
    if not kills:
        return []
    problems = []
    restarts = int((rep.get("daemon") or {}).get("worker_restarts") or 0)
    if restarts < kills["kills"]:
        problems.append(f"the daemon restarted its solver {restarts} time(s) after "
                        f"{kills['kills']} kill(s)")
    if kills["no_solver_running"]:
        problems.append(f"{kills['no_solver_running']} time(s) no solver process was "
                        f"running {kills['every_s']:g} s after the previous kill (its "
                        "restart had not finished)")
    stuck = [k for k in kills["at"] if k["pid"] is not None and "resumed_after_s" in k
             and k["resumed_after_s"] is None]
    if stuck:
        problems.append(f"MPC did not resume after {len(stuck)} solver kill(s) (no ACTIVE "
                        f"command within {kills['every_s']:g} s)")
    return problems
