"""How the vcan rig tests (test_hil_vcan.py) tell the machine's doing from the daemon's: the
canary-judged assertions, the daemon's structured log, and the judgement of the solver stalls
the daemon injects at states it picks itself (testing.inject_after_active).

The stalls: each burst of the plan begins at the first state after ``after_active``
consecutive ACTIVE commands (controller/daemon/injection.py), and the daemon logs each state it
stalled (event ``injection``). So the first state of every burst follows an ACTIVE cycle by the
daemon's own rule, and the deadline rule is judged on every run. What the machine can still
cause, the only XFAILs left (:func:`judge_stalls`, :func:`judge_unasked`,
:func:`judge_plan_made`): a stop between the picked state's request and the watchdog's verdict
on it (it arrived late: a logged input fault, not a deadline fallback), a stop that left a
burst's later state stale (skipped, never asked), a stop before the state after a slow one (its
stale states extend the watchdog's recovery), a machine that never left the daemon the quiet
stretch it needs to begin the next burst, and, as in every timing check, a stalled cycle
answered late or a state left unanswered inside a stop that took at least that time
(:func:`judge_late_events`). The run lasts until the plan is made, so on a machine that stops
often it is longer than a fixed run, with more such stops.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import pytest

from dbc.codec import CommandMode
from hil.stall_canary import CanaryReport

FALLBACK_MODES = {m.name for m in CommandMode if m.is_fallback}
STOP_S = 0.003  # s: a machine stop that can make a cycle miss its send time (3.5 ms in UML's
# rig timing, test_hil_vcan.RIG_TIMING)
RECOVER_STATES = 150  # states (0.75 s) within which the daemon is ACTIVE again after a stall
# (state, stalls) of each burst of a plan: its listed first state and its states' stalls
Plan = Sequence[tuple[int, Sequence[str]]]


@contextlib.contextmanager
def machine_judged(canary: CanaryReport | None, t0: float, t1: float):
    """Aggregate timing assertions inside are strict, except when the canary saw the machine
    stop within the measured window [t0, t1] (wall s, the bus log's clock)."""
    try:
        yield
    except (AssertionError, KeyError) as exc:  # KeyError: a state with no answer at all
        if canary is not None and canary.machine_stalled(t0, t1):
            pytest.xfail(f"the machine stopped during the run ({canary.describe()}): {exc}")
        if canary is None:
            raise
        seen = [ms for _, ms in canary.stalls(t0, t1)]
        raise AssertionError(f"{exc} (no machine stop in the window: the canary lost "
                             f"{canary.stopped_s(t0, t1):.2f} s of {t1 - t0:.0f} s, its latest "
                             f"wake-up {max(seen, default=0.0):.1f} ms late)") from exc


def judge_late_events(canary: CanaryReport | None, late: list[tuple[float, float, float]],
                      what: str) -> None:
    """Fail for late events ``(t0, t1, excess s)`` (wall s of the event's window, and how much
    later than its bound it was) unless the canary explains every one of them (XFAIL)."""
    if not late:
        return
    worst = max(e for _, _, e in late)
    unexplained = [ev for ev in late if canary is None or not canary.explains(*ev)]
    if not unexplained:
        assert canary is not None
        pytest.xfail(f"{len(late)} {what}, each inside a machine stop at least as long as its "
                     f"excess (worst {worst * 1e3:.2f} ms; {canary.describe()})")
    t0, t1, e = unexplained[0]
    seen = canary.stopped_s(t0, t1) * 1e3 if canary is not None else float("nan")
    pytest.fail(f"{len(unexplained)} of {len(late)} {what} without a machine stop to explain "
                f"them (worst excess {worst * 1e3:.2f} ms; first at {t0:.3f}: "
                f"{e * 1e3:.2f} ms late, canary stopped {seen:.2f} ms in its window)")


def daemon_events(err_file: Path, event: str) -> list[dict]:
    """The daemon's log records of ``event`` (JSON lines on its stderr), in order."""
    out = []
    for line in err_file.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if isinstance(rec, dict) and rec.get("event") == event:
            out.append(rec)
    return out


def input_fault_states(err_file: Path) -> set[int]:
    """The states (seq64) at which the daemon's watchdog left ACTIVE: its ``mode`` records that
    name the state that caused them."""
    return {e["seq64"] for e in daemon_events(err_file, "mode")
            if e.get("seq64") is not None and e["new"] != "ACTIVE"}


# -- solver stalls at states the daemon picks ---------------------------------------------------
def stall_testing(plan: Plan, after_active: int, **more) -> dict:
    """The daemon's ``testing`` section for ``plan``: its states as slow_seqs / block_seqs,
    picked at run time after ``after_active`` ACTIVE commands; ``more``: further keys."""
    listed = [(first + j, kind) for first, kinds in plan for j, kind in enumerate(kinds)]
    return {"slow_seqs": [n for n, k in listed if k == "slow"],
            "block_seqs": [n for n, k in listed if k == "block"],
            "inject_after_active": after_active, **more}


def picked_bursts(err_file: Path) -> list[list[dict]]:
    """The daemon's ``injection`` records, one list per burst, in the plan's order."""
    by_burst: dict[int, list[dict]] = {}
    for e in daemon_events(err_file, "injection"):
        by_burst.setdefault(e["burst"], []).append(e)
    return [by_burst[b] for b in sorted(by_burst)]


def wait_for_bursts(err_file: Path, bursts: int, timeout: float, *procs) -> None:
    """Return once the daemon logged a pick of burst ``bursts - 1`` (the plan's last), after
    ``timeout`` s, or when one of ``procs`` (Popen) has ended."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and all(p.poll() is None for p in procs):
        if len(picked_bursts(err_file)) >= bursts:
            return
        time.sleep(0.1)


def unanswered_events(aud, period: float, max_age: float, send_at: float
                      ) -> list[tuple[float, float, float]]:
    """The audit's runs of unanswered states (``unanswered_at``: the longest ones) as late
    events for :func:`judge_late_events`: a run of k states starting at t0 is the machine's
    (or the rig's) only if the daemon lost all but its send time ``send_at`` of each state's
    ``max_age`` (the age up to which it answers, late, with a fallback) over the run: excess
    (k - 1) period + max_age - send_at, in the window [t0 - period, t0 + (k - 1) period +
    max_age]. The window opens a period early: the daemon takes up state n only after the
    state before it, so a stop inside that state's period delays n as much."""
    s = aud.summary
    if not s["unanswered_states"]:
        return []
    t_first = aud.first_state_t if aud.first_state_t is not None else aud.state_times[0]
    out = []
    for run in s["unanswered_at"]:
        t0, span = t_first + run["t_s"], (run["states"] - 1) * period
        out.append((t0 - period, t0 + span + max_age, span + max_age - send_at))
    # runs beyond those listed are shorter than every listed one: judged by the listed ones
    return out


def state_time(by_state: dict, n: int) -> float:
    """Bus time (s) state n completed, from its answer's record (nan: not answered)."""
    r = by_state.get(n)
    return r.t_bus - r.latency if r is not None and r.latency is not None else float("nan")


def check_picks(picked: list[list[dict]], plan: Plan) -> list[list[int]]:
    """The stalled states of each burst, checked against the daemon's rule (strict): each state
    at its place in its burst with the plan's stall there, each burst's first state no earlier
    than its due state (the plan's first; then the plan's distance after the previous burst's
    first state). Returns the states, one list per burst."""
    assert len(picked) <= len(plan), picked
    out: list[list[int]] = []
    due = plan[0][0]
    for i, recs in enumerate(picked):
        start = recs[0]["seq64"]
        assert recs[0]["position"] == 0 and start >= due, (i, recs[0], due)
        for e in recs:
            assert e["seq64"] == start + e["position"], (i, e)
            assert e["stall"] == plan[i][1][e["position"]], (i, e, plan[i])
        out.append([e["seq64"] for e in recs])
        if i + 1 < len(plan):
            due = start + plan[i + 1][0] - plan[i][0]
    return out


def judge_unasked(bursts: list[list[int]], plan: Plan, by_state: dict,
                  canary: CanaryReport | None) -> None:
    """A burst state the daemon did not stall was never asked (skipped unsolved: picked up
    stale): the machine's only if it stopped within that burst (XFAIL), else a failure."""
    for states, (_, kinds) in zip(bursts, plan, strict=False):
        start = states[0]
        missing = [start + j for j in range(len(kinds)) if start + j not in states]
        if missing:
            with machine_judged(canary, state_time(by_state, start),
                                state_time(by_state, start + len(kinds))):
                raise AssertionError(f"burst states {missing} not stalled (never asked)")


def judge_plan_made(bursts: list[list[int]], plan: Plan, by_state: dict,
                    canary: CanaryReport | None, t_end: float, quiet_s: float) -> None:
    """Every burst of the plan was begun, or from the next burst's due state to the run's end
    ``t_end`` the daemon never had ``quiet_s`` without losing STOP_S or more at once to the
    machine or the rig above it (``canary``: the contention canary), the ACTIVE run the burst
    waits for (XFAIL); else a failure."""
    if len(bursts) == len(plan):
        return
    i = len(bursts)
    due = bursts[-1][0] + plan[i][0] - plan[i - 1][0] if bursts else plan[0][0]
    t0 = state_time(by_state, due)
    assert not math.isnan(t0), f"the run ended before state {due}, where burst {i} was due"
    stops = [t for t, ms in canary.stalls(t0, t_end) if ms >= STOP_S * 1e3] if canary else []
    edges = [t0, *sorted(stops), t_end]
    longest = max(b - a for a, b in zip(edges, edges[1:], strict=False))
    what = (f"{i} of {len(plan)} bursts begun; from state {due} (due) to the end the longest "
            f"stretch without a stop >= {STOP_S * 1e3:g} ms: {longest:.2f} s")
    if canary is not None and longest < quiet_s:
        pytest.xfail(f"{what}, under the {quiet_s:.2f} s a burst waits for ({canary.describe()})")
    pytest.fail(f"{what}: the daemon never had the ACTIVE run to begin the next burst")


def judge_stalls(by_state: dict, bursts: list[list[int]], plan: Plan, input_faults: set[int],
                 canary: CanaryReport | None) -> None:
    """Every stalled state is answered with a fallback, each burst's first one after an ACTIVE
    cycle with FALLBACK_DEADLINE_MISS (:func:`_asked_after_active`); the state after a slow
    burst is driven again (:func:`_driven_again`); ACTIVE again within RECOVER_STATES after
    every burst (after a block the states that queued behind it arrive stale: the watchdog
    wants its 20 good ones)."""
    for states, (_, kinds) in zip(bursts, plan, strict=False):
        for n in states:
            assert by_state[n].mode in FALLBACK_MODES, (n, by_state[n].mode)
        _asked_after_active(by_state, states[0], input_faults, canary)
        n = states[0] + len(kinds)  # the state after the burst
        if "block" not in kinds:
            _driven_again(by_state, n, input_faults, canary)
        after = [by_state[k].mode for k in range(n, n + RECOVER_STATES) if k in by_state]
        assert "ACTIVE" in after, (n, after)


def _asked_after_active(by_state: dict, n: int, input_faults: set[int],
                        canary: CanaryReport | None) -> None:
    """Burst state ``n`` follows an ACTIVE cycle (the daemon's rule: strict) and, the solver
    asked, is FALLBACK_DEADLINE_MISS. Another fallback is the watchdog's verdict on a state that
    arrived late after its speculative request (a logged input fault at n): the machine's when
    it stopped between states n-1 and n (XFAIL); otherwise a failure."""
    prev = by_state.get(n - 1)
    assert prev is not None and prev.mode == "ACTIVE", (n - 1, prev.mode if prev else None)
    mode = by_state[n].mode
    if mode == "FALLBACK_DEADLINE_MISS":
        return
    t0, t1 = state_time(by_state, n - 1), state_time(by_state, n)
    what = f"state {n}, stalled after an ACTIVE cycle, answered {mode}"
    if n in input_faults and canary is not None and canary.machine_stalled(t0, t1):
        pytest.xfail(f"{what}: an input fault at it, the machine stopped before it "
                     f"({canary.describe()})")
    pytest.fail(f"{what} (input fault logged there: {n in input_faults})")


def _driven_again(by_state: dict, n: int, input_faults: set[int],
                  canary: CanaryReport | None) -> None:
    """The state after a slow burst is ACTIVE, or a deadline fallback while the solver is
    still busy, unless the daemon logged an input fault in the 25 states before it (then it is
    recovering, rightly: the watchdog's 20 good cycles). Recovering without one only if the
    machine stopped there (its stale states extend the watchdog's recovery: XFAIL)."""
    faulted = {k for k in input_faults if n - 25 <= k <= n}
    mode = by_state[n].mode
    if faulted:
        assert mode in FALLBACK_MODES, (n, mode, faulted)
    elif mode not in ("ACTIVE", "FALLBACK_DEADLINE_MISS"):
        with machine_judged(canary, state_time(by_state, n - 25), state_time(by_state, n)):
            raise AssertionError((n, mode, "no input fault logged by the daemon"))
