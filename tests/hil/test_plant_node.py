"""Plant emulator node on python-can's virtual bus: actuation instants, timeout, E2E, lockstep.

A scripted responder (a thread on its own bus object) answers each state n with forces f(n)
that the DBC represents exactly, so the held command of the bus run can be compared sample by
sample with hil.offline.run_closed_loop driving a controller that returns f(n) for state n.
The closed loop with the real controller daemon is in test_demo.py.
"""

from __future__ import annotations

import collections
import itertools
import threading
import time

import can
import numpy as np
import pytest

from controller.daemon.loop import LOCKSTEP_MAX_SPREAD
from dbc.codec import Codec, CommandMode, DamperCommand, DamperMode
from dbc.database import ID_DAMPER_STATUS
from dbc.receiver import StateReceiver
from dbc.timing import ACTUATION_DELAY, CYCLE
from hil.offline import PLANT_DT, run_closed_loop
from hil.plant_node import NodeConfig, NodeConfigError, PlantNode
from plant.params import load_params
from plant.scenarios import build_scenario

PARAMS = load_params()
_ch = itertools.count()


def f_of(n: int) -> np.ndarray:
    """Forces for state n: multiples of the 16 N DBC step, changing every cycle."""
    return 16.0 * np.array([n % 7, -(n % 5), 3 * (n % 4), -2 * (n % 3)]) * 10.0


class ScriptedController:
    name = "scripted"

    def reset(self) -> None:
        pass

    def command(self, meas):
        return f_of(meas.seq)


class Responder:
    """Answers state n with f(n) unless ``answer(n)`` is False; ``corrupt(n)`` flips a CRC bit;
    ``mode(n)`` sets the command mode (default PASSIVE); ``delay(n)`` stalls the responder
    before it sends (the answers after it queue up); ``lag(n)`` delays the answer on its way
    to the plant in a FIFO (a gateway or a fault proxy: sent at the later of receipt + lag(n)
    and the previous answer's departure, so never reordered)."""

    def __init__(self, channel: str, answer=None, corrupt=None, mode=None, delay=None,
                 lag=None, interface: str = "virtual") -> None:
        self.bus = can.Bus(interface=interface, channel=channel)
        self.codec = Codec()
        self.rx = StateReceiver(self.codec)
        self.answer = answer or (lambda n: True)
        self.corrupt = corrupt or (lambda n: False)
        self.mode = mode or (lambda n: CommandMode.PASSIVE)
        self.delay = delay or (lambda n: 0.0)
        self.lag = lag
        self.fifo: collections.deque = collections.deque()  # (departure, frame)
        self.stop = threading.Event()
        self.n = -1
        self.statuses: list = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            fifo = self.fifo
            while fifo and fifo[0][0] <= time.monotonic():
                self.bus.send(fifo.popleft()[1])
            wait = 0.02 if not fifo else max(0.0, min(0.02, fifo[0][0] - time.monotonic()))
            msg = self.bus.recv(wait)
            if msg is None:
                continue
            if msg.arbitration_id == ID_DAMPER_STATUS:
                self.statuses.append(self.codec.decode_damper_status(msg))
            st = self.rx.feed(msg)
            if st is None:
                continue
            self.n += 1  # states arrive in order on the virtual bus
            n = self.n
            if not self.answer(n):
                continue
            out = self.codec.encode_command(DamperCommand(seq=st.seq, forces=f_of(n),
                                                          mode=self.mode(n)))
            if self.corrupt(n):
                out.data[0] ^= 0x01
            if self.delay(n):
                time.sleep(self.delay(n))
            if self.lag is not None:
                due = time.monotonic() + self.lag(n)
                self.fifo.append((max(due, self.fifo[-1][0]) if self.fifo else due, out))
                continue
            self.bus.send(out)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.bus.shutdown()


def k_act(exc, m: int, tau_c: float = ACTUATION_DELAY) -> int:
    """Plant sample of actuation instant A_m = t_m + tau_c (the command acts from there)."""
    return round((m * CYCLE + tau_c) / exc.dt)


def run_node(duration: float = 0.6, clock: str = "lockstep", interface: str = "virtual",
             channel: str | None = None, **kw):
    channel = channel or f"plant-node-test-{next(_ch)}"
    responder_kw = {k: kw.pop(k) for k in ("answer", "corrupt", "mode", "delay", "lag")
                    if k in kw}
    exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=duration, t_start=0.2)
    resp = Responder(channel, interface=interface, **responder_kw)
    if clock == "lockstep":
        # no newer state before the answer: a cycle whose frames a stalled sender spread (a
        # stop of the UML guest inside the plant's send) still assembles, as in the daemon
        resp.rx.max_spread = LOCKSTEP_MAX_SPREAD
    bus = can.Bus(interface=interface, channel=channel)
    try:
        cfg = NodeConfig(clock=clock, lockstep_wait=kw.pop("lockstep_wait", 1.0), **kw)
        res = PlantNode(PARAMS, exc, bus, cfg).run()
    finally:
        resp.close()
        bus.shutdown()
    res.summary["statuses"] = resp.statuses
    return exc, res


# 2.5 ms (FAST_TIMING) and 7.5 ms between state instants, on the two-sample RK4 grid; 3.75 ms
# between them on a one-sample grid (hil.offline.control_grid); 5 ms (the default) on them
@pytest.mark.parametrize("tau_c", [0.0025, 0.00375, CYCLE, CYCLE + 0.0025])
def test_lockstep_applies_commands_at_the_offline_instants(tau_c):
    """Between two state instants (the default), on one and past one: command n acts from
    sample round((t_n + tau_c) / dt), held until the next, in the node and offline alike."""
    exc, res = run_node(tau_c=tau_c)
    off = run_closed_loop(PARAMS, exc, ScriptedController(), tau_c=tau_c)
    held_bus = res.trajectory.extra["command"]
    held_off = off.extra["command"]
    assert np.array_equal(held_bus, held_off, equal_nan=True)
    first = k_act(exc, 0, tau_c)  # A_0: before it the damper's start-up law (NaN)
    assert np.all(np.isnan(held_bus[:first])) and np.array_equal(held_bus[first], f_of(0))
    # and therefore the same trajectory (the damper is the same model)
    assert np.allclose(res.trajectory.susp_defl, off.susp_defl, rtol=0, atol=1e-12)
    assert set(res.applied_how) == {"on_time"}
    assert res.summary["audit"]["unanswered_states"] == 0


def test_lockstep_on_real_socketcan_equals_offline(vcan0):
    """The same bit-exact check over a kernel vcan (run by ``truck-hil vcan-run``)."""
    # lockstep_wait: a liveness bound far above any stop of the machine (the answer comes)
    exc, res = run_node(interface="socketcan", channel=vcan0, lockstep_wait=10.0)
    off = run_closed_loop(PARAMS, exc, ScriptedController())
    assert np.array_equal(res.trajectory.extra["command"], off.extra["command"], equal_nan=True)
    a = res.summary["audit"]  # (the scripted forces are not meant to be passive)
    assert a["unmatched_commands"] == a["duplicates"] == a["unanswered_states"] == 0


def test_realtime_on_time_commands_are_applied_at_the_same_instants():
    exc, res = run_node(duration=0.8, clock="realtime")
    off = run_closed_loop(PARAMS, exc, ScriptedController())
    held_bus, held_off = res.trajectory.extra["command"], off.extra["command"]
    n_ctrl = round(0.005 / exc.dt)
    on_time = [m for m, how in enumerate(res.applied_how) if how == "on_time"]
    # how many are on time depends on the machine's load (not asserted: no timing claims in
    # tests); each one that is must act exactly at its instant A_m
    assert on_time
    for m in on_time:
        k = (m + 1) * n_ctrl  # A_m = t_m + tau_c
        if k < len(held_off):
            assert np.array_equal(held_bus[k], held_off[k]), m
            assert np.array_equal(held_bus[k], f_of(m)), m


def test_yielding_for_the_answer_changes_nothing_the_damper_does():
    """answer_wait (real time): the node receives each state's answer right after sending it
    instead of at the next instant; the on-time commands still act exactly at their instants
    A_m, and an unanswered state costs at most the wait (the run keeps its instants)."""
    exc, res = run_node(duration=0.6, clock="realtime", answer_wait=0.003,
                        answer=lambda n: n % 10 != 5)
    off = run_closed_loop(PARAMS, exc, ScriptedController())
    held_bus, held_off = res.trajectory.extra["command"], off.extra["command"]
    n_ctrl = round(0.005 / exc.dt)
    on_time = [m for m, how in enumerate(res.applied_how) if how == "on_time"]
    assert on_time and all(m % 10 != 5 for m in on_time)
    for m in on_time:
        k = k_act(exc, m)
        if k < len(held_off):
            assert np.array_equal(held_bus[k], f_of(m)), m
    assert res.states_sent == (exc.t.size - 1) // n_ctrl + 1  # every instant, none lost
    assert res.summary["audit"]["ambiguous_commands"] == 0
    with pytest.raises(NodeConfigError, match="answer_wait"):
        NodeConfig(answer_wait=-1.0)


@pytest.mark.parametrize("timeout", [2, 3])
def test_failsafe_after_the_command_timeout(timeout):
    last = 40  # the responder answers states 0..last, then stops
    exc, res = run_node(answer=lambda n: n <= last, command_timeout_cycles=timeout,
                        lockstep_wait=0.05)
    how = res.applied_how
    assert all(h == "on_time" for h in how[:last + 1])
    assert how[last + 1:last + timeout] == ["hold"] * (timeout - 1)
    assert how[last + timeout] == "failsafe"
    assert set(how[last + timeout:]) == {"failsafe"}
    assert res.damper_modes[last + timeout] == DamperMode.FAILSAFE_TIMEOUT.name
    held = res.trajectory.extra["command"]
    k_fs = k_act(exc, last + timeout)
    assert np.all(np.isnan(held[k_fs:]))  # the damper's own fail-safe law from A_{last+timeout}
    assert np.array_equal(held[k_fs - 1], f_of(last))  # held until then


def test_corrupted_commands_never_reach_the_damper():
    bad = set(range(20, 30))
    exc, res = run_node(corrupt=lambda n: n in bad, lockstep_wait=0.05)
    how = res.applied_how
    # 20 holds 19, 21.. fail-safe; the first good frame after the gap has a counter jump > 3
    # (P11 WRONG_SEQUENCE: the receiver resyncs on it and uses the next one).
    assert how[20] == "hold" and how[21:31] == ["failsafe"] * 10 and how[31] == "on_time"
    assert res.damper_modes[25] == DamperMode.FAILSAFE_BAD_COMMAND.name
    errs = res.summary["audit"]["e2e_errors"]
    assert errs.get("WRONG_CRC") == len(bad) and errs.get("WRONG_SEQUENCE") == 1
    held = res.trajectory.extra["command"]  # A_m acts from sample k_act(m)
    assert np.array_equal(held[k_act(exc, 21) - 1], f_of(19))
    assert np.all(np.isnan(held[k_act(exc, 21):k_act(exc, 31)]))
    assert np.array_equal(held[k_act(exc, 31)], f_of(31))


def test_late_command_is_applied_at_the_next_instant():
    # lockstep waits 0.1 s per instant; the answer to 30 comes 0.15 s late and 31 is never
    # answered: A_30 holds 29, the late 30 arrives while A_31 waits and is applied there.
    exc, res = run_node(delay=lambda n: 0.15 if n == 30 else 0.0, answer=lambda n: n != 31,
                        lockstep_wait=0.1)
    how = res.applied_how
    assert how[29] == "on_time" and how[30] == "hold" and how[31] == "late"
    assert how[32] == "on_time"
    held = res.trajectory.extra["command"]
    assert np.array_equal(held[k_act(exc, 30)], f_of(29))  # A_30: still 29
    assert np.array_equal(held[k_act(exc, 31)], f_of(30))  # A_31: the late 30
    rec = next(r for r in res.commands if r.state_n == 30)
    assert rec.applied == "late" and rec.t_applied == pytest.approx(exc.t[k_act(exc, 31)])


SKIPS = {20} | set(range(30, 44)) | set(range(60, 75)) | set(range(100, 140))  # 1, 14, 15, 40


def test_answers_after_skipped_states_are_matched_to_their_own_state():
    """Real time: the controller skips runs of 1, 14, 15 and 40 states (as the daemon skips
    stale ones) and answers the rest at once. Every answer is attributed to its own state
    (f(n) is unique per state here) whatever was skipped before it - none ambiguous, none
    unmatched; the skipped states are the unanswered ones."""
    exc, res = run_node(duration=0.95, clock="realtime", answer=lambda n: n not in SKIPS)
    a = res.summary["audit"]
    matched = [r for r in res.commands if r.state_n is not None]
    for r in matched:
        assert np.array_equal(r.forces, f_of(r.state_n)), r.state_n
    # Ambiguous only after a stall of the node itself: this node (no slip_after) then sends its
    # late states in a burst, and 15 states inside the 70 ms window make the state after a
    # 15-state skip share its sequence with the skipped one (fresh-clone CI on a host with
    # steal-time bursts, 2026-12-13 16:00 UTC: 5 ambiguous). Never misattributed (above).
    if a["ambiguous_commands"]:
        assert res.summary["state_send_lateness_ms"]["max"] > 5.0, res.summary
    assert a["out_of_order_commands"] == 0 and a["duplicates"] == 0
    got = {r.state_n for r in matched}
    assert not got & SKIPS
    # timing slack on a loaded host: an answer more than 14 periods late would be unmatched
    sent = set(range(res.states_sent)) - SKIPS
    assert len(got) >= 0.9 * len(sent) and a["unanswered_states"] >= len(SKIPS)
    # right after the 40-state gap the damper is driven by the new answers again
    assert "on_time" in res.applied_how[141:] or "late" in res.applied_how[141:]


def assert_aliases_reattributed(res) -> list:
    """No answer is left on the wrong state (f(n) is unique per state here); every answer
    re-attributed after the fact was first matched exactly a whole number of sequence spans
    (15 states) too new; the summary counts them. Returns the re-attributed records."""
    for r in res.commands:
        if r.state_n is not None:
            assert np.array_equal(r.forces, f_of(r.state_n)), (r.state_n, r.forces)
    re = [r for r in res.commands if r.realiased]
    for r in re:
        assert r.ambiguous and r.state_n is None and r.margin is None and r.latency is None
        assert any(np.array_equal(r.forces, f_of(r.matched_n - 15 * k)) for k in (1, 2, 3)), \
            r.matched_n
    s = res.summary
    assert s["realiased_commands"] == len(re)
    assert s["realiased_applied"] == sum(bool(r.applied) for r in re)
    assert s["audit"]["ambiguous_commands"] >= len(re)
    return re


def test_a_controller_that_breaks_its_age_guarantee_is_reattributed_and_flagged():
    """Real time; the controller stalls 0.1 s (20 cycles) on state 30, then works through the
    queue in order: its answers to 30..35 carry the 4-bit sequence of 45..50, which were sent
    before them - online they cannot be told at first from answers after skipped states (the
    daemon's age guarantee is what rules them out). The next in-order answer (36 or 37, to a
    state below them) shows the alias: those answers are re-attributed as ambiguous, with
    their checks withdrawn, the chain goes on from the new answer, and the audit fails."""
    exc, res = run_node(duration=0.8, clock="realtime", delay=lambda n: 0.1 if n == 30 else 0)
    a = res.summary["audit"]
    for r in res.commands:
        if r.out_of_order:
            assert not r.applied and r.state_n is None
    assert len(assert_aliases_reattributed(res)) >= 5
    assert a["duplicates"] == 0 and not a["ok"]


def test_an_upstream_delay_spike_past_the_sequence_span_is_reattributed_not_misattributed():
    """Real time; the answers reach the plant through a FIFO delay (a gateway, the fault
    proxy) of 20 ms, and the answer to state 40 is held 88 ms: it and the answers queued behind
    it arrive together about 17.6 periods after state 40, when 55..57 already carry the 4-bit
    sequence of 40..42. The first of them match 55..57 (too new); the next answer of the burst
    (to 43 or 44, below them) re-attributes them as ambiguous. Nothing is left on a wrong
    state, none is a duplicate when the real answers to 55..57 arrive, and the run goes on
    normally (the rig's watchdog check: the proxy delayed answers 73-130 ms in UML)."""
    exc, res = run_node(duration=0.8, clock="realtime",
                        lag=lambda n: 0.088 if n == 40 else 0.020)
    a = res.summary["audit"]
    re = assert_aliases_reattributed(res)
    assert 1 <= len(re) <= 4, [r.matched_n for r in re]
    assert a["duplicates"] == 0 and a["out_of_order_commands"] == 0
    assert {r.matched_n for r in re} <= set(range(55, 59))
    late = [r.state_n for r in res.commands if r.state_n is not None and r.state_n >= 60]
    assert len(late) >= 0.9 * (res.states_sent - 60)  # the chain goes on after the burst


def test_a_run_answered_in_order_reattributes_nothing():
    """Real time, every state answered at once: no answer is re-attributed, none flagged (the
    cases where re-attribution must not fire are the matcher tests below)."""
    exc, res = run_node(duration=0.4, clock="realtime")
    assert res.summary["realiased_commands"] == 0
    assert all(not r.ambiguous and not r.out_of_order for r in res.commands)


@pytest.mark.parametrize("request_mode", [CommandMode.FAILSAFE_NO_INPUT,
                                          CommandMode.FAILSAFE_INVALID_INPUT])
def test_failsafe_request_mode_selects_the_failsafe_law(request_mode):
    exc, res = run_node(mode=lambda n: (request_mode if 10 <= n < 15
                                        else CommandMode.PASSIVE), lockstep_wait=0.05)
    assert res.applied_how[10:15] == ["requested"] * 5 and res.applied_how[15] == "on_time"
    a = res.summary["audit"]
    assert a["failsafe_frames"] == 5 and a["unanswered_states"] == 5


def test_audit_margin_matches_an_independent_passivity_check():
    exc, res = run_node(duration=0.4)
    from plant.damper_region import PassivityRegion

    region = PassivityRegion.from_params(PARAMS.dampers)
    for r in res.commands:
        u, v = r.forces, r.v_state
        lo = np.minimum(region.c_min * np.abs(v), region.f_max * np.tanh(
            region.c_max * np.abs(v) / region.f_max))
        hi = region.f_max * np.tanh(region.c_max * np.abs(v) / region.f_max)
        mag = -np.sign(v) * u  # >= 0 for a force of the passive sign
        inside = np.where(v == 0, u == 0, (mag >= lo - 1e-9) & (mag <= hi + 1e-9))
        assert (r.margin >= -1e-9) == bool(np.all(inside))
        assert r.latency is not None and r.latency >= 0


def test_damper_status_at_the_dbc_rate_with_applied_forces():
    exc, res = run_node(duration=0.5)
    sts = res.summary.pop("statuses")
    assert len(sts) == (res.states_sent + 9) // 10  # every 10th instant: 50 ms
    assert sts[0].mode == DamperMode.STARTUP and sts[-1].mode == DamperMode.COMMANDED
    # the applied force is the damper model's (lag + region at the true velocity)
    tr = res.trajectory
    n_ctrl = round(0.005 / exc.dt)
    for i, st in enumerate(sts[1:], start=1):
        k = 10 * i * n_ctrl
        assert np.allclose(st.forces, tr.damper_force[k], atol=8.0 + 1e-6), i
    # the scripted forces leave the region: the damper must have saturated some
    assert any(st.saturated.any() for st in sts)


def test_bad_configuration_names_the_field():
    with pytest.raises(NodeConfigError, match="clock"):
        NodeConfig(clock="fast")
    with pytest.raises(NodeConfigError, match="command_timeout_cycles"):
        NodeConfig(command_timeout_cycles=0)
    exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=0.1, t_start=0.1)
    bus = can.Bus(interface="virtual", channel="plant-node-bad")
    try:
        with pytest.raises(NodeConfigError, match="plant node timing: tau_c = 0.001 s is not "
                                                  "a whole multiple of the plant step"):
            PlantNode(PARAMS, exc, bus, NodeConfig(tau_c=0.001))  # not on the sample grid
        assert PlantNode(PARAMS, exc, bus, NodeConfig(tau_c=0.00125)).sub == 1  # one sample
    finally:
        bus.shutdown()


def test_time_stays_wall_clock_in_realtime():
    t0 = time.monotonic()
    exc, res = run_node(duration=0.5, clock="realtime")
    wall = time.monotonic() - t0
    assert wall >= exc.duration  # never faster than real time (absolute schedule)


def test_plant_command_without_a_controller_stays_on_the_failsafe_law(capsys):
    import json

    from hil.cli import main as cli_main

    rc = cli_main(["plant", "--interface", "virtual", "--channel", "plant-cli-alone",
                   "--duration", "0.2", "--settle", "0.1", "--json"])
    obj = json.loads(capsys.readouterr().out)
    assert rc == 1  # every state unanswered: an audit violation
    assert obj["actuation"] == {"startup": obj["states_sent"] - 1}
    assert obj["audit"]["unanswered_states"] == obj["states_sent"]
    assert obj["metrics"]["damper_power_max"] <= 0.0


def test_plant_command_rt_priority_runs_the_node_at_sched_fifo_and_restores(capsys):
    """--rt-priority N: the node runs at SCHED_FIFO N where permitted (the JSON says so) and the
    calling thread is back at its old policy afterwards; out of 0-99 is refused (exit 2,
    naming the option); without it the node runs at normal priority."""
    import json
    import os

    from controller.realtime import PLANT_PRIORITY, fifo_permitted
    from hil.cli import main as cli_main

    argv = ["plant", "--interface", "virtual", "--channel", "plant-cli-rt", "--duration",
            "0.05", "--settle", "0", "--json"]
    before = os.sched_getscheduler(0)
    cli_main(argv + ["--rt-priority", str(PLANT_PRIORITY)])
    assert json.loads(capsys.readouterr().out)["sched_fifo"] is fifo_permitted()
    assert os.sched_getscheduler(0) == before
    cli_main(argv)
    assert json.loads(capsys.readouterr().out)["sched_fifo"] is False
    assert cli_main(argv + ["--rt-priority", "100"]) == 2
    assert "--rt-priority must be 0-99, got 100" in capsys.readouterr().err


def test_bench_plant_node_reports_per_cycle_cost():
    import argparse

    from hil.benchmarks import plant_node as bench

    r = bench.run(argparse.Namespace(duration=0.3))
    assert r["cycles"] == round(1.3 / 0.005)  # one busy sample per instant after the first
    assert 0 < r["busy_cpu_ms"]["p50"] <= r["busy_cpu_ms"]["max"]
    assert r["audit_ok"] and "p99" in bench.format_report(r)


def test_timing_ring_keeps_the_newest_samples():
    from hil.plant_node import Ring

    r = Ring(5)
    for i in range(12):
        r.append(float(i))
    assert len(r) == 5 and r.values().tolist() == [7.0, 8.0, 9.0, 10.0, 11.0]
    r2 = Ring(5)
    r2.append(3.0)
    assert np.asarray(r2).tolist() == [3.0]


def test_stale_states_are_not_sent_when_asked():
    # any lateness at all counts as stale here: no state is sent, the damper stays on the
    # fail-safe law and nothing is answered
    exc, res = run_node(duration=0.2, clock="realtime", skip_state_after=1e-12)
    assert res.summary["states_skipped_late"] == res.states_sent
    assert res.summary["audit"]["answers"] == 0
    assert set(res.applied_how) == {"startup"}
    with pytest.raises(NodeConfigError, match="skip_state_after"):
        NodeConfig(skip_state_after=-1.0)


def test_states_are_never_sent_closer_than_the_minimum_gap():
    """min_state_gap (real time): two states' sends are always at least that far apart, even
    when an instant is late and the next one is due at once (the sleep never returns early:
    a lower bound, not a timing claim). 4.5 ms of a 5 ms period makes it bind on any late
    instant; without it a stalled instant is followed by the next one at once."""
    exc, res = run_node(duration=0.4, clock="realtime", min_state_gap=0.0045)
    gaps = np.diff(res.state_send_times)
    assert gaps.size > 50 and gaps.min() >= 0.0045 * 0.98, gaps.min()
    with pytest.raises(NodeConfigError, match="min_state_gap"):
        NodeConfig(min_state_gap=-1e-3)


class _StallingNode(PlantNode):
    """Stalls (sleeps) once, at instant ``at``, for ``stall`` s: a machine that deschedules
    the node."""

    at, stall = 60, 0.04

    def _actuate(self, n, t_sim, s):
        if n == self.at:
            time.sleep(self.stall)
        super()._actuate(n, t_sim, s)


def _stall_gap(d: np.ndarray) -> int:
    """Index of the gap the injected stall made: the longest gap between the sends of the
    states around instant ``_StallingNode.at`` (not of the whole run: a loaded machine stalls
    the node elsewhere too)."""
    lo = _StallingNode.at - 3
    return lo + int(np.argmax(d[lo:_StallingNode.at + 3]))


def _schedule_shift(sends: np.ndarray, period: float = 0.005) -> float:
    """How far (s) the node's send schedule moved over the stall: the median offset of the
    sends from the instants' nominal times (n periods) well after the stall, less the same
    before it. Medians over 20 instants: a loaded machine's own late sends do not move it."""
    n = np.arange(sends.size)
    off = sends - n * period
    at = _StallingNode.at
    return float(np.median(off[at + 20:at + 40]) - np.median(off[at - 40:at - 20]))


def test_clock_slip_after_a_stall_sends_every_state_without_a_burst():
    channel = f"plant-node-test-{next(_ch)}"
    exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=0.6, t_start=0.2)
    resp = Responder(channel)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        node = _StallingNode(PARAMS, exc, bus, NodeConfig(clock="realtime", slip_after=0.005))
        res = node.run()
    finally:
        resp.close()
        bus.shutdown()
    n_inst = int(round(exc.duration / 0.005)) + 1
    assert res.states_sent == n_inst and res.summary["states_skipped_late"] == 0
    assert res.summary["clock_slips"] >= 1
    assert res.summary["clock_slip_s"] >= 0.03  # the 40 ms stall, less the 5 ms slack
    d = np.diff(res.state_send_times)
    # one long gap at the stall, then the cadence goes on from there: the schedule moved by
    # the stall (less the slack), no catch-up of the ~8 missed instants
    assert d[_stall_gap(d)] > 0.03
    assert _schedule_shift(res.state_send_times) >= 0.03


def test_without_slip_a_stall_is_caught_up_in_a_burst():
    channel = f"plant-node-test-{next(_ch)}"
    exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=0.6, t_start=0.2)
    resp = Responder(channel)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        res = _StallingNode(PARAMS, exc, bus, NodeConfig(clock="realtime")).run()
    finally:
        resp.close()
        bus.shutdown()
    assert res.summary["clock_slips"] == 0
    d = np.diff(res.state_send_times)
    assert d[_stall_gap(d)] > 0.03
    assert _schedule_shift(res.state_send_times) < 0.015  # the missed instants caught up


def test_sent_state_table_stays_bounded_when_states_are_skipped():
    # states skipped late leave gaps in n: the table of sent states must still be pruned by age
    # (it leaked one entry per skipped state: the soak plant's memory growth)
    channel = f"plant-node-test-{next(_ch)}"
    exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=0.2, t_start=0.0)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        node = PlantNode(PARAMS, exc, bus, NodeConfig())
        s = node.plant.initial_state()
        for n in range(0, 6000, 3):
            node._send_state(n, 0, s)
        assert max(node._sent) == 5997
        assert len(node._sent) <= node.matcher.keep_sent // 3 + 1
        assert min(node._sent) > 5997 - node.matcher.keep_sent
    finally:
        bus.shutdown()


def test_prune_moves_finished_records_out_and_keeps_recent_answers():
    exc, res = run_node(duration=0.3)
    channel = f"plant-node-test-{next(_ch)}"
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        node = PlantNode(PARAMS, exc, bus, NodeConfig())
        node.records = list(res.commands)
        node._answers = {r.state_n: r for r in res.commands if r.state_n is not None}
        keep = 30
        done = node.prune(keep)
        assert {id(r) for r in done} | {id(r) for r in node.records} == \
            {id(r) for r in res.commands}
        assert all(r.state_n is None or r.state_n < keep for r in done)
        assert all(r.state_n >= keep for r in node.records) and min(node._answers) >= keep
    finally:
        bus.shutdown()


class MatcherBench:
    """The damper ECU's matcher alone (PlantNode._on_frame), fed crafted frames: states n
    'sent' at n * 5 ms (no bus traffic), commands with chosen bus times - deterministic."""

    TS = 0.005

    def __init__(self) -> None:
        exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=0.1, t_start=0.0)
        self.bus = can.Bus(interface="virtual", channel=f"matcher-{next(_ch)}")
        self.node = PlantNode(PARAMS, exc, self.bus, NodeConfig(clock="realtime"))
        self.codec = Codec()

    def send_states(self, upto: int) -> None:
        node = self.node
        for n in range(node._n_next, upto + 1):
            t = n * self.TS
            node._sent[n] = (t, t + 1e-4, np.zeros(4))
            node._n_next = n + 1

    def answer(self, n: int, t_bus: float):
        """A fresh (in-sequence) command answering state n, seen at bus time t_bus; the
        states sent by then are 'sent' first. Returns its record."""
        self.send_states(int(np.floor(t_bus / self.TS - 1e-9)))
        msg = self.codec.encode_command(DamperCommand(seq=n % 15, forces=f_of(n),
                                                      mode=CommandMode.PASSIVE))
        msg.timestamp = t_bus
        self.node._on_frame(msg)
        return self.node.records[-1]

    def close(self) -> None:
        self.bus.shutdown()


@pytest.fixture
def matcher():
    m = MatcherBench()
    yield m
    m.close()


def test_matcher_reattributes_the_tail_that_an_in_order_answer_shows_too_new(matcher):
    ts = matcher.TS
    first = [matcher.answer(n, n * ts + 0.001) for n in range(40)]
    assert [r.state_n for r in first] == list(range(40))
    # a FIFO delay spike: 40..42 arrive 80 ms old, the queue behind them right after
    spiked = [matcher.answer(n, n * ts + 0.080) for n in (40, 41, 42)]
    spiked.append(matcher.answer(43, 0.2910))  # 76 ms old: 58 was sent at 0.290
    assert [r.state_n for r in spiked] == [55, 56, 57, 58]  # what the sequence alone says
    assert matcher.answer(44, 0.2912).state_n is None  # 71 ms old: past the age window
    nxt = matcher.answer(45, 0.2914)  # an in-order answer below them
    assert nxt.state_n == 45 and not nxt.out_of_order
    for r, n in zip(spiked, (40, 41, 42, 43), strict=True):
        assert r.realiased and r.ambiguous and r.state_n is None and r.matched_n == n + 15
        assert r.margin is None and r.v_state is None
    node = matcher.node
    assert node.realiased == 4 and node.realiased_applied == 0
    assert not {55, 56, 57, 58} & set(node._answers) and node.matcher.last_answered == 45
    later = [matcher.answer(n, max(n * ts + 0.002, 0.2916 + 1e-4 * (n - 46)))
             for n in range(46, 70)]
    assert [r.state_n for r in later] == list(range(46, 70))  # 55..58: no duplicates
    assert not any(r.duplicate or r.out_of_order for r in later)
    s = node.summary()
    assert s["realiased_commands"] == 4 and s["audit"]["ambiguous_commands"] == 4
    assert s["audit"]["duplicates"] == 0 and s["audit"]["unmatched_commands"] == 1


def test_matcher_keeps_out_of_order_what_no_alias_explains(matcher):
    ts = matcher.TS
    for n in range(47):
        matcher.answer(n, n * ts + 0.001)
    for n in (48, 49, 50):  # 47 skipped
        matcher.answer(n, n * ts + 0.001)
    # a late answer to the skipped 47: the tail 48..50 has no older alias in (46, 47)
    odd = matcher.answer(47, 50 * ts + 0.002)
    assert odd.out_of_order and odd.state_n is None
    # a fresh copy of the answer to 45 (answered before): a duplicate, nothing re-attributed
    dup = matcher.answer(45, 50 * ts + 0.003)
    assert dup.duplicate and dup.state_n == 45
    node = matcher.node
    assert node.realiased == 0 and node.matcher.last_answered == 50
    assert all(r.state_n == n for r, n in zip(node.records[47:50], (48, 49, 50), strict=True))


def test_matcher_does_not_reach_past_what_was_pruned(matcher):
    """An answer handed to the running audit (PlantNode.prune) is final: a tail that reaches
    below the pruned part is not re-attributed (the new answer is out of order instead)."""
    ts = matcher.TS
    for n in range(40):
        matcher.answer(n, n * ts + 0.001)
    spiked = [matcher.answer(n, n * ts + 0.080) for n in (40, 41)]  # -> 55, 56
    matcher.node.prune(56)  # 55 handed on
    spiked.append(matcher.answer(42, 0.2860))  # 76 ms old -> 57
    assert [r.state_n for r in spiked] == [55, 56, 57]
    assert matcher.answer(43, 0.2861).state_n is None  # 71 ms old: unmatched
    nxt = matcher.answer(44, 0.2862)
    assert nxt.out_of_order and matcher.node.realiased == 0
    assert spiked[2].state_n == 57 and not spiked[2].realiased


def test_end_on_stop_ends_the_run_at_the_next_instant_and_keeps_what_ran():
    """stop set with end_on_stop: no more states and no more integration, a trajectory of
    the samples that ran; without it the node runs the load case to its end."""
    channel = f"plant-node-test-{next(_ch)}"
    exc = build_scenario("random-road", PARAMS, PLANT_DT, duration=5.0, t_start=0.2)
    resp = Responder(channel)
    bus = can.Bus(interface="virtual", channel=channel)
    try:
        node = PlantNode(PARAMS, exc, bus, NodeConfig(clock="lockstep", end_on_stop=True))
        sent = node.on_instant

        def on_instant(n, k, t_sim, s, send=True):
            if n == 60:
                node.stop.set()
            sent(n, k, t_sim, s, send)

        node.on_instant = on_instant  # type: ignore[method-assign]
        res = node.run()
    finally:
        resp.close()
        bus.shutdown()
    assert res.states_sent == 61  # instants 0..60; instant 61 ends the run
    n_samples = res.trajectory.t.shape[0]
    assert n_samples == 61 * round(0.005 / PLANT_DT) + 1 < exc.t.shape[0]
    assert res.summary["audit"]["unanswered_states"] <= 1
