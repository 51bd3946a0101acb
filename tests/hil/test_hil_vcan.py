"""HIL on a real SocketCAN vcan0: plant emulator and controller daemon as two OS processes.

Run inside the runner (one UML boot for the whole suite; ONE CPU for everything there)::

    truck-hil vcan-run --vcans vcan0,vcan1 -- .venv/bin/python -m pytest -m vcan tests/hil

Processes: ``truck-hil controller`` (daemon, kernel receive filters, states answered up to 45 ms
old), ``truck-hil plant`` (or the soak's segmented plant; raw AF_CAN socket, clock slip after a
stall instead of a burst), ``python -m hil.candump`` recording the plant's channel (candump -L
format, kernel receive timestamps), and ``truck-hil faults`` between vcan0 (plant) and vcan1
(daemon) for the watchdog checks. Every check reads the recorded log through hil.audit,
independently of the processes. All of them run inside User-Mode Linux too (one UML boot for
the suite; CI runs them there).

Timing bounds (environment: User-Mode Linux 6.1 on a 2-vCPU Firecracker guest, one UML CPU,
~8-21 us per syscall, a shared host; see docs/soak.md): every matched command is on the bus
within the daemon's 4 ms deadline (+ 2 ms tolerance for the UML scheduler) or is a marked
fallback; the first second after start is warm-up and is not measured.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from controller.daemon.config import TimingConfig
from dbc import database as dbm
from dbc.codec import Codec, CommandMode, DamperMode
from dbc.logs import read_messages
from hil.audit import audit_log, audit_messages, clock_window, force_tolerance
from hil.stall_canary import Canaries, CanaryReport, StallCanary
from tests.conftest import require_vcan
from tests.hil.vcan_judging import (
    FALLBACK_MODES,
    check_picks,
    input_fault_states,
    judge_late_events,
    judge_plan_made,
    judge_stalls,
    judge_unasked,
    machine_judged,
    picked_bursts,
    stall_testing,
    state_time,
    unanswered_events,
    wait_for_bursts,
)
from tests.hil.vcan_rig import (
    CLI,
    LOCKSTEP_CFG,
    MAX_STATE_AGE,
    RIG_TIMING,
    UML,
    Rig,
    soak_rig_args,
)

pytestmark = pytest.mark.vcan

DEADLINE = (RIG_TIMING or {}).get("deadline", TimingConfig().deadline)  # s, the rig daemon's
UML_TOL = 0.002  # s, scheduler slack on UML's one CPU
# At most this share of the answers may be deadline fallbacks that the rig above the daemon
# does not explain: the daemon must mostly drive the dampers, but where UML's one CPU is nearly
# saturated (a slow host) the daemon and its solver miss deadlines on their own. How often it
# makes the deadline is the bench's and the soak's figure (docs/soak.md), not a pass mark here.
OWN_MISS_SHARE = 0.5
SEND_AT = DEADLINE - TimingConfig().deadline_margin  # s, the daemon's send time
DEADLINE_TAKEN_S = SEND_AT / 3.5  # s: a deadline fallback with this much of its cycle taken by
# the rig above the daemon (contention canary) is the rig's: skyhook's own answer needs far less
# than the rest of the time to its send time (1 ms of 3.5 ms in UML)
WARMUP = 1.0  # s after the first state, not measured

AFTER_EVENT_S = 3.0  # s of run after a test's event (restart ready, SIGCONT, last fault)
TOL_N = force_tolerance()


# Timing checks (every cycle answered by its deadline, jitter bounds, the slow/blocking solves'
# per-cycle bounds, the fail-safe timeout, the short soak's verdict) are strict, judged against
# the machine in the same run: a stall canary (hil/stall_canary.py: a top-priority process
# that wakes every 1 ms) runs beside the rig, and where the daemon's own timing is judged, a
# contention canary right above the daemon's loop too (hil.stall_canary.Canaries): on UML's one
# CPU the plant node, the proxy and the softirq run above the daemon and take the CPU from it,
# which the stall canary cannot see. A late event is the machine's (or the rig's) only when
# its canary lost at least the time by which it was late inside that event's own window
# (CanaryReport.explains); then the check is an expected failure that prints the canary's
# figures. A late event without that is a real failure. Aggregate bounds
# (percentiles, clock slip) are excused only by a stall in their whole window
# (CanaryReport.machine_stalled). Behaviour checks (passivity, matching, watchdogs, latch,
# fail-safe, recovery) are strict with no such exception, and their windows are timed from the
# events the test saw (the daemon ready, SIGCONT, the proxy's last fault), not from the plant's
# start. The judging helpers: tests/hil/vcan_judging.py.


@pytest.fixture
def rig(vcan0, tmp_path):
    r = Rig(tmp_path, vcan0)
    yield r
    r.close()


def finish(rig: Rig):
    """Stop everything, then audit the recorded log."""
    summary = rig.stop_daemon()
    time.sleep(0.2)
    rig.close()
    return audit_log(rig.log), summary


def _env(plant: dict | None) -> str:
    """The plant's real-time health, shown with every failure: a stall longer than 15 cycles
    makes the 4-bit state sequence ambiguous (answers match the wrong state)."""
    if not plant:
        return ""
    return (f" [plant overruns {plant.get('overruns')}, clock slips {plant.get('clock_slips')}"
            f" ({plant.get('clock_slip_s', 0):.2f} s), max lateness "
            f"{plant.get('max_lateness_ms', 0):.1f} ms: UML on a loaded host if large]")


def assert_passive_and_matched(aud, plant: dict | None = None) -> None:
    s = aud.summary
    assert s["non_passive"] == 0, f"{s['violations']}{_env(plant)}"
    assert s["unmatched_commands"] == 0 and s["duplicates"] == 0, \
        f"{s['violations']}{_env(plant)}"


def late_active_commands(aud) -> list[tuple[float, float, float]]:
    """Non-fallback commands after the deadline (+ UML slack), after the warm-up, as
    (state time, command time, excess s) events."""
    first = aud.state_times[0]
    bound = DEADLINE + UML_TOL
    return [(r.t_bus - r.latency, r.t_bus, r.latency - bound) for r in aud.records
            if r.state_n is not None and r.t_bus > first + WARMUP and r.latency is not None
            and r.latency > bound and r.mode not in FALLBACK_MODES]


def assert_recovered(aud, t_event: float, run: int = 100) -> None:
    """After the event (bus time, s) the daemon drives the dampers again: some `run`
    consecutive answers (0.5 s) are all ACTIVE or FALLBACK_DEADLINE_MISS (a cycle reached late
    is answered with that passive fallback: the machine's doing), at least 80 % of them
    ACTIVE. A window anywhere after the event, not the run's last second: a UML stall near the
    end must not hide a recovery that happened."""
    modes = [r.mode for r in aud.records if r.state_n is not None and r.t_bus > t_event]
    ok = np.array([m in ("ACTIVE", "FALLBACK_DEADLINE_MISS") for m in modes], dtype=int)
    act = np.array([m == "ACTIVE" for m in modes], dtype=int)
    assert len(modes) >= run, f"{len(modes)} answers after the event"
    win_ok = np.convolve(ok, np.ones(run, dtype=int), "valid")
    win_act = np.convolve(act, np.ones(run, dtype=int), "valid")
    good = (win_ok == run) & (win_act >= 0.8 * run)
    assert good.any(), (f"no {run} answers in a row ACTIVE/deadline fallback after the event "
                        f"(best {win_ok.max()}, modes {set(modes)})")


def applied_never_active(plant: dict) -> None:
    a = plant["audit"]
    assert a["non_passive"] == 0, f"{a['violations']}{_env(plant)}"


# -- every command passive, matched one-to-one, by the deadline --------------------------------
@pytest.fixture(scope="module")
def realtime_run(tmp_path_factory):
    """One 6 s real-time skyhook run (plant, daemon, recorder), judged by the two tests below:
    what must hold anywhere (passivity, one-to-one matching) and the timing."""
    tmp = tmp_path_factory.mktemp("realtime")
    r = Rig(tmp, require_vcan("vcan0"))
    try:
        with Canaries(tmp) as canaries:
            r.start_daemon("skyhook")
            r.start_recorder()
            plant = r.plant(duration=6.0, settle=1.0)
            aud, daemon = finish(r)
    finally:
        r.close()
    return aud, daemon, plant, canaries


def test_realtime_run_every_command_passive_and_matched(realtime_run):
    aud, _, plant, _ = realtime_run
    assert_passive_and_matched(aud, plant)
    applied_never_active(plant)
    assert aud.summary["states"] == plant["states_sent"] >= 1395  # the plant slips, never skips


def test_realtime_run_answered_on_time_with_bounded_jitter(realtime_run):
    aud, daemon, plant, canaries = realtime_run
    judge_late_events(canaries.daemon, late_active_commands(aud),
                      "non-fallback command(s) after the deadline")
    with machine_judged(canaries.machine, aud.state_times[0] + WARMUP, aud.state_times[-1]):
        _answered_on_time_with_bounded_jitter(aud, daemon, plant, canaries.daemon)


def _answered_on_time_with_bounded_jitter(aud, daemon, plant, contention: CanaryReport | None
                                          ) -> None:
    """Jitter after warm-up, UML bounds (one CPU for the rig, a shared host that stalls it):
    the daemon's own latency (each answer's, less what the contention canary lost in its
    window: the CPU the rig above the daemon took) p50 before the send time (most answers
    are the solver's, in time: how far inside it depends on the machine's speed, which the
    bench measures) and p99 within the deadline + UML slack; the command period centred on Ts;
    at most 2 % of the run lost to the plant's clock slips; at most OWN_MISS_SHARE of the
    states answered with a deadline fallback that the rig above the daemon does not explain
    (less than DEADLINE_TAKEN_S taken in its window)."""
    s = aud.summary
    assert s["unanswered_states"] == 0, f"{s['violations']}{_env(plant)}"
    first = aud.state_times[0]
    rec = [r for r in aud.records if r.state_n is not None and not r.duplicate
           and r.t_bus > first + WARMUP]
    lat = np.array([r.latency for r in rec])
    t_cmd = np.array([r.t_bus for r in rec])
    taken = (contention.stopped_each_s(t_cmd - lat, t_cmd) if contention is not None
             else np.zeros_like(lat))
    own = lat - taken
    per = np.diff(np.sort(t_cmd))
    assert np.percentile(own, 50) < SEND_AT, f"own latency p50 {np.percentile(own, 50)} s"
    assert np.percentile(own, 99) < DEADLINE + UML_TOL, \
        f"own latency p99 {np.percentile(own, 99) * 1e3} ms (raw p99 " \
        f"{np.percentile(lat, 99) * 1e3} ms){_env(plant)}"
    assert abs(np.percentile(per, 50) - 0.005) < 0.0005
    assert plant["clock_slip_s"] <= 0.02 * 7.0, _env(plant)
    missed = np.array([r.mode == "FALLBACK_DEADLINE_MISS" for r in rec])
    own_misses = int(np.sum(missed & (taken < DEADLINE_TAKEN_S)))
    assert own_misses <= OWN_MISS_SHARE * len(rec), \
        f"{own_misses} of {len(rec)} answers deadline fallbacks the rig does not explain " \
        f"({int(missed.sum())} in all){_env(plant)}"


# -- lockstep over vcan equals the offline run --------------------------------------------------
def _offline_metrics(controller: str, duration: float, settle: float):
    from controller.registry import make_controller
    from hil.metrics import compute_metrics
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.params import load_params
    from plant.scenarios import build_scenario

    params = load_params()
    exc = build_scenario("random-road", params, PLANT_DT, duration=duration, t_start=settle)
    return compute_metrics(run_closed_loop(params, exc, make_controller(controller, params)))


def _rel(a, b) -> float:
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


@pytest.mark.parametrize("controller,tol", [("passive", 0.01), ("mpc", 0.02)])
def test_lockstep_over_vcan_equals_offline(rig, controller, tol):
    rig.timing = None  # lockstep keeps no wall-clock deadline: the default timing, as offline
    rig.start_daemon(controller, config=LOCKSTEP_CFG)
    rig.start_recorder()
    plant = rig.plant(duration=2.0, settle=0.5, clock="lockstep")
    finish(rig)
    # the lockstep window: an answer may be older than the real-time audit's 70 ms, and the
    # machine may hold the plant between two frames of one state (hil.audit.clock_window)
    aud = audit_messages(read_messages(rig.log), **clock_window("lockstep")._asdict())
    assert_passive_and_matched(aud, plant)
    assert set(plant["actuation"]) == {"on_time"}, plant["actuation"]
    # no cycle fell back: the lockstep daemon waited for its solver (before 2026-12-13 it kept
    # its wall-clock deadline, missed it on ~170 cycles in UML, and this check was skipped)
    assert "FALLBACK_DEADLINE_MISS" not in aud.summary["modes"], aud.summary["modes"]
    off = _offline_metrics(controller, 2.0, 0.5)
    for key in ("az_w_rms", "ax_w_rms", "pitch_rms", "tire_force_rms"):
        assert _rel(plant["metrics"][key], off[key]) < tol, key


# -- deadline fallback on injected slow solves ------------------------------------------------
# The daemon picks the stalled states itself (testing.inject_after_active; the judgement and
# the XFAILs the machine can still cause: tests/hil/vcan_judging.py): each burst begins at the
# first state after AFTER_ACTIVE consecutive ACTIVE commands, no earlier than its listed state
# (then its listed distance after the previous burst), and the daemon logs each state it
# stalled. On a quiet machine those are the listed states; on one that stops for 100-170 ms a
# burst waits for the daemon to be ACTIVE again instead of meeting it in a fallback (before, 2
# of 3 CI runs judged nothing). The plant runs until the daemon began the last burst, then
# AFTER_PLAN_S.
STALL_PLAN = ((250, ("slow", "slow")), (350, ("slow",)), (450, ("block",)))
AFTER_ACTIVE = 30  # ACTIVE commands (0.15 s) before each burst: more than the watchdog's 20
# recovery cycles and the 25 states before the cycle after a slow burst (judge_stalls)
PLAN_WAIT_S = 10.0  # s the test waits for the daemon to begin every burst (quiet: ~2.3 s)
AFTER_PLAN_S = 1.5  # s of run after that: the recovery checks' 150 states and a margin
QUIET_S = (AFTER_ACTIVE + 25) * 0.005  # s without a stop the daemon needs to begin a burst
# (its recovery and the ACTIVE run)


def test_slow_and_blocking_solves_fall_back_at_the_deadline(rig):
    err = rig.tmp / "daemon.err"
    with Canaries(rig.tmp) as canaries:
        rig.start_daemon("skyhook", config={"testing": stall_testing(
            STALL_PLAN, AFTER_ACTIVE, slow_s=0.008, block_s=0.05)})
        rig.start_recorder()
        p = rig.until_stopped()
        rig.wait_first_state(p)
        wait_for_bursts(err, len(STALL_PLAN), PLAN_WAIT_S, p, rig.daemon)
        time.sleep(AFTER_PLAN_S)
        plant = rig.stop_plant(p)
        aud, daemon = finish(rig)
    assert_passive_and_matched(aud, plant)
    applied_never_active(plant)
    by_state = {r.state_n: r for r in aud.records if r.state_n is not None}
    bursts = check_picks(picked_bursts(err), STALL_PLAN)
    judge_stalls(by_state, bursts, STALL_PLAN, input_fault_states(err), canaries.machine)
    # the daemon counts each burst's first state as a deadline fallback (its `deadline_misses`
    # counts only commands put on the bus after their deadline, which these are not)
    assert daemon["fallbacks"].get("deadline", 0) >= len(bursts), daemon["fallbacks"]
    # each stalled cycle is answered at its deadline: later is a timing failure unless the
    # machine stopped inside that cycle for at least as long
    bound = DEADLINE + UML_TOL
    late = [(state_time(by_state, n), by_state[n].t_bus, by_state[n].latency - bound)
            for states in bursts for n in states if by_state[n].latency > bound]
    judge_late_events(canaries.daemon, late, "stalled cycle(s) answered after the deadline")
    judge_unasked(bursts, STALL_PLAN, by_state, canaries.machine)
    judge_plan_made(bursts, STALL_PLAN, by_state, canaries.daemon, aud.state_times[-1],
                    QUIET_S)
    # every state answered: a state the daemon could not get to before it was MAX_STATE_AGE
    # old is the machine's (or the rig's) only if that is where its time went (last: the
    # likeliest XFAIL on a stalling machine must not hide the checks above)
    judge_late_events(canaries.daemon, unanswered_events(aud, 0.005, MAX_STATE_AGE, SEND_AT),
                      "run(s) of unanswered states")


# -- watchdogs: corrupted, stale, out-of-range, foreign frames, stopped stream -------------------
def test_watchdogs_through_the_fault_injector(rig, vcan1):
    # fault windows are relative to the proxy's start, which comes after the plant's first state
    sched = {"seed": 3, "faults": [
        {"kind": "bitflip", "frames": ["state"], "rate": 0.05, "direction": "a_to_b",
         "start": 0.5, "stop": 1.0},
        {"kind": "duplicate", "frames": ["TruckStateBody"], "rate": 0.2, "direction": "a_to_b",
         "start": 1.3, "stop": 1.8},
        {"kind": "out_of_range", "frames": ["TruckStateDefl"], "rate": 0.1,
         "direction": "a_to_b", "start": 2.1, "stop": 2.6},
        {"kind": "flood", "side": "b", "period": 0.002, "start": 2.9, "stop": 3.4},
        {"kind": "inject", "side": "b", "payload": "replay", "period": 0.1, "start": 3.8,
         "stop": 3.95}]}
    rig.start_daemon("skyhook", channel=vcan1, filters=False)  # it counts the flood frames
    rig.start_recorder()
    p = rig.until_stopped()
    rig.wait_first_state(p)
    rig.start_faults(sched)  # returns once the proxy forwards: its clock started before
    time.sleep(3.95 + AFTER_EVENT_S)  # the last fault window ends 3.95 s into the proxy's run
    plant = rig.stop_plant(p)
    time.sleep(0.3)  # stream stopped: the daemon is on its own cadence now
    aud, daemon = finish(rig)
    applied_never_active(plant)
    assert aud.summary["non_passive"] == 0, f"{aud.summary['violations']}{_env(plant)}"
    faults = daemon["input_faults"]
    assert faults, daemon
    assert daemon["unknown_frames"] > 50
    assert daemon["own_id_frames"] >= 1 and daemon["mode"] == "FAULT"
    # latched: from the first FAULT_LATCHED command on, nothing active to the end of the run
    modes = [r.mode for r in aud.records if r.mode]
    assert "FAULT_LATCHED" in modes, set(modes)
    after = modes[modes.index("FAULT_LATCHED"):]
    assert len(after) > 100 and "ACTIVE" not in after, set(after)
    assert set(aud.summary["fallbacks"]) & {"bad_input", "stale_input", "recovering"}
    inj = json.loads((rig.tmp / "faults.json").read_text())
    assert all(f["applied"] > 0 for f in inj["faults"]), inj
    assert inj["sched_fifo"] is (os.geteuid() == 0), inj  # the wire above the daemon


def test_stopped_state_stream_gives_failsafe_frames_at_the_daemon_cadence(rig):
    with StallCanary(rig.tmp / "canary.json") as canary:
        rig.start_daemon("passive")
        rig.start_recorder()
        rig.plant(duration=1.0, settle=0.3)
        time.sleep(0.5)
        aud, daemon = finish(rig)
    last_state = aud.state_times[-1]
    codec = Codec()
    after = [(float(m.timestamp), codec.decode_command(m).mode) for m in read_messages(rig.log)
             if m.arbitration_id == dbm.ID_COMMAND and m.timestamp > last_state + 0.05]
    # behaviour: from 50 ms after the last state on, only the fail-safe (and the goodbye)
    assert after and {m for _, m in after} <= {CommandMode.FAILSAFE_NO_INPUT,
                                               CommandMode.SHUTDOWN}, {m for _, m in after}
    assert daemon["mode"] in ("FAILSAFE", "INIT")
    fs = [t for t, m in after if m == CommandMode.FAILSAFE_NO_INPUT]
    with machine_judged(canary.report, last_state + 0.05, fs[-1]):  # timing: its cadence
        assert len(fs) > 40, len(fs)
        assert abs(np.median(np.diff(fs)) - 0.005) < 0.001


# -- SIGKILL / SIGSTOP / restart of the daemon ----------------------------------------------------
def _damper_status(log: Path):
    codec = Codec()
    return [(float(m.timestamp), codec.decode_damper_status(m).mode)
            for m in read_messages(log) if m.arbitration_id == dbm.ID_DAMPER_STATUS]


def _last_command_before(log: Path, t: float) -> float:
    return max(float(m.timestamp) for m in read_messages(log)
               if m.arbitration_id == dbm.ID_COMMAND and m.timestamp <= t)


def test_sigkill_of_the_daemon_plant_falls_back_within_its_timeout(rig):
    with StallCanary(rig.tmp / "canary.json") as canary:
        d = rig.start_daemon("skyhook")
        rig.start_recorder()
        p = rig.plant(duration=3.0, settle=0.5, wait=False)
        rig.wait_first_state(p)
        time.sleep(1.5)
        t_kill = time.time()
        d.send_signal(signal.SIGKILL)
        plant = rig.finish_plant(p, 3.5)
        rig.close()
    aud = audit_log(rig.log)
    applied_never_active(plant)
    assert aud.summary["non_passive"] == 0, f"{aud.summary['violations']}{_env(plant)}"
    assert "SHUTDOWN" not in aud.summary["modes"]  # killed: no goodbye frame
    # how many instants the plant ran after the kill is timing (finish_plant waits 3.5 s)
    with machine_judged(canary.report, t_kill, t_kill + 3.5):
        assert plant["actuation"].get("failsafe", 0) > 100, plant["actuation"]
    last_cmd = _last_command_before(rig.log, t_kill + 1.0)
    st = [(t, m) for t, m in _damper_status(rig.log) if t > last_cmd]
    first_fs = next(t for t, m in st if m == DamperMode.FAILSAFE_TIMEOUT)
    assert all(m == DamperMode.FAILSAFE_TIMEOUT for t, m in st if t > first_fs)
    # timing: command timeout 2 cycles + the next actuation + the 50 ms status cadence, +
    # scheduler slack for the plant node (SCHED_OTHER here, beside the recorder)
    bound = 3 * 0.005 + 0.05 + (0.05 if UML else 0.01)
    late = first_fs - last_cmd - bound
    judge_late_events(canary.report, [(last_cmd, first_fs, late)] if late > 0 else [],
                      f"fail-safe status after the last command ({_env(plant)})")


def test_sigstop_then_sigcont_fails_safe_and_recovers(rig):
    d = rig.start_daemon("skyhook")
    rig.start_recorder()
    p = rig.until_stopped()
    rig.wait_first_state(p)
    time.sleep(1.5)
    d.send_signal(signal.SIGSTOP)
    time.sleep(0.4)
    d.send_signal(signal.SIGCONT)
    t_cont = time.time()
    time.sleep(AFTER_EVENT_S)
    plant = rig.stop_plant(p)
    aud, daemon = finish(rig)
    applied_never_active(plant)
    assert aud.summary["non_passive"] == 0, f"{aud.summary['violations']}{_env(plant)}"
    assert plant["actuation"].get("failsafe", 0) >= 40  # >= 0.2 s of the 0.4 s stop
    assert_recovered(aud, t_cont)


def test_restart_of_the_daemon_mid_run_recovers(rig):
    d = rig.start_daemon("skyhook")
    rig.start_recorder()
    p = rig.until_stopped()  # however long the restarted daemon takes to come up
    rig.wait_first_state(p)
    time.sleep(1.5)
    d.send_signal(signal.SIGKILL)
    d.wait(10)
    t_restart = time.time()
    rig.daemon_json = rig.tmp / "daemon2.json"
    rig.start_daemon("skyhook", name="daemon2")  # returns once it is on the bus
    time.sleep(AFTER_EVENT_S)
    plant = rig.stop_plant(p)
    aud, daemon = finish(rig)
    applied_never_active(plant)
    assert aud.summary["non_passive"] == 0, f"{aud.summary['violations']}{_env(plant)}"
    after = [r for r in aud.records if r.state_n is not None and r.t_bus > t_restart]
    assert len(after) > 200, "the restarted daemon answered too few states"
    assert_recovered(aud, t_restart)
    assert plant["actuation"].get("failsafe", 0) > 0 and plant["actuation"]["on_time"] > 500


# -- the short soak of CI -----------------------------------------------------------------------
@pytest.fixture(scope="module")
def short_soak(tmp_path_factory):
    require_vcan("vcan0")
    tmp = tmp_path_factory.mktemp("soak")
    log = tmp / "soak.log"
    # the "CI runs a short soak (a few minutes)": 2 minutes, 24 000 states (20 s
    # before 2026-12-13 session 9); TRUCK_HIL_CI_SOAK to change
    dur = os.environ.get("TRUCK_HIL_CI_SOAK", "2m")
    # inside UML the daemon runs the generated C MPC (docs/soak.md: the Python MPC and its
    # solver process do not fit UML's one CPU beside the plant); elsewhere the Python MPC
    ctrl = "mpc-c" if UML else "mpc"
    # at the rig's real-time ladder (soak_rig_args: --rt), as every rig process: at normal
    # priority the plant's clock slips whatever the canary sees
    with StallCanary(tmp / "canary.json") as canary:
        r = subprocess.run(CLI + ["soak", "--duration", dur, "--controller", ctrl, "--log",
                                  str(log), "--json", *soak_rig_args()],
                           capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    return r.returncode, json.loads(r.stdout), log, canary.report


def test_short_soak_log_audit_reproduces_the_soak_counts(short_soak):
    _, rep, log, _ = short_soak
    # the recorder's own counts: every frame it read is a line of the log
    assert rep["recorder_frames"] == log.read_bytes().count(b"\n") > 0
    assert isinstance(rep["recorder_dropped"], int)
    # `audit --stream` is the soak's own audit (StreamAudit): every key the same
    aud = subprocess.run(CLI + ["audit", str(log), "--json", "--stream"], capture_output=True,
                         text=True, timeout=600)
    got = json.loads(aud.stdout)
    got = got.get("summary", got)
    for key in ("states", "commands", "unmatched_commands", "unanswered_states", "non_passive",
                "ambiguous_commands", "fallbacks", "e2e_errors", "latency_ms", "period_ms"):
        assert got[key] == rep["audit"][key], key
    assert aud.returncode == (0 if rep["audit"]["ok"] else 1)
    # whatever the verdict, nothing non-passive reached the dampers and no state was skipped
    assert rep["plant"]["audit"]["non_passive_applied"] == 0
    assert rep["plant"]["states_skipped_late"] == 0


def test_short_soak_on_vcan0_passes_its_verdict(short_soak):
    code, rep, _, canary = short_soak
    t0 = rep["plant"]["wall_start"]
    with machine_judged(canary, t0 + rep["config"]["warmup"], t0 + rep["plant"]["wall_s"]):
        assert rep["verdict"]["ok"], rep["verdict"]["problems"]
        assert code == 0


@pytest.mark.slow  # 55 s of soak, ~70 s in UML: scripts/test.sh --slow
def test_soak_with_solver_kills_restarts_the_solver_and_stays_passive(tmp_path):
    """The soak SIGKILLs the daemon's solver process twice, 15 s apart: the daemon restarts
    it each time (non-blocking, docs/daemon.md), answers the cycles meanwhile with the passive
    fallback (reason worker_down on the daemon's side, solver failure on the wire), nothing
    non-passive reaches the bus or the dampers, and MPC resumes after each kill."""
    require_vcan("vcan0")
    log = tmp_path / "kill.log"
    ctrl = "mpc-c" if UML else "mpc"
    # UML: MPC came back 1.6-1.9 s after a kill with the forkserver (controller.worker_start,
    # 2026-12-13 11:05), 3.9-21.9 s when each restart spawned a fresh interpreter: each kill
    # gets 15 s for MPC to come back
    r = subprocess.run(CLI + ["soak", "--duration", "55s", "--warmup", "5s", "--controller",
                              ctrl, "--kill-solver-every", "15s", "--log", str(log), "--json",
                              *soak_rig_args()],
                       capture_output=True, text=True, timeout=900)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    rep = json.loads(r.stdout)
    kills = rep["solver_kills"]
    assert kills["kills"] == 2 and kills["no_solver_running"] == 0, kills
    assert rep["daemon"]["worker_restarts"] >= 2, rep["daemon"]
    assert rep["audit"]["non_passive"] == 0 and rep["plant"]["audit"]["non_passive_applied"] == 0
    aud = audit_log(log)
    assert aud.summary["non_passive"] == 0
    degraded = ("FALLBACK_RECOVERING", "FALLBACK_STALE_INPUT", "FAILSAFE_NO_INPUT")
    for k in kills["at"]:
        assert k["resumed_after_s"] is not None, kills
        after = [r for r in aud.records if r.mode and k["wall"] < r.t_bus]
        modes = [r.mode for r in after]
        if k["solver_failure_fallbacks"]:
            start = modes.index("FALLBACK_SOLVER_FAILURE")
        else:
            # The kill stalled the guest (UML: SIGKILL and the fork of the next solver on its
            # one CPU), the daemon went degraded on the late input, and a degraded daemon does
            # not ask its solver: it restarted it without a solver-failure frame (CI, 15:48
            # UTC). MPC is back at the first ACTIVE but the window's first command.
            assert set(modes[:50]) & set(degraded), modes[:50]
            start = 0
        back = next(r.t_bus for r in after[start + 1:] if r.mode == "ACTIVE")
        assert back - k["wall"] == pytest.approx(k["resumed_after_s"], abs=1e-3)
    if not UML:  # a quiet CPU: the wire says it
        assert all(k["solver_failure_fallbacks"] > 0 for k in kills["at"]), kills
    problems = [p for p in rep["verdict"]["problems"] if "solver" in p]
    assert not problems, problems
