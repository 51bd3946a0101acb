"""Fault injector: per-frame behaviour (seeded rates, delay, duplicate, reorder, bit flips,
out-of-range values, floods, injected command-id frames) and, for every fault of the docs/soak.md
table, the closed loop (plant node <-> injector <-> daemon on the virtual bus) showing the
documented behaviour with nothing non-passive ever applied by the damper ECU."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import can
import numpy as np
import pytest

from dbc import database as dbm
from dbc.codec import Codec, DamperCommand, TruckStateFrame
from dbc.e2e import p11_crc_ok
from dbc.receiver import FrameReceiver
from hil.faults import (
    FLOOD_ID,
    Fault,
    FaultConfigError,
    FaultInjector,
    fault_from_dict,
    load_schedule,
    resolve_frames,
)
from tests.hil.fault_rig import run_fault_rig

CODEC = Codec()


class _NullBus:
    def send(self, msg, timeout=None):
        pass

    def recv(self, timeout=None):
        return None

    def shutdown(self):
        pass


def injector(*faults: Fault, seed: int = 0, clock=None) -> FaultInjector:
    kw = {} if clock is None else {"clock": clock}
    return FaultInjector(_NullBus(), _NullBus(), faults, seed=seed, **kw)


def state_frames(n: int = 0) -> list[can.Message]:
    from plant.state import DEFL_RATE

    x = np.zeros(22)
    x[DEFL_RATE] = [0.1, -0.2, 0.05, 0.3]  # damper velocities, m/s
    return CODEC.encode_state(TruckStateFrame(seq=n, x=x, speed=19.4))


def command_frame(seq: int = 0) -> can.Message:
    return CODEC.encode_command(DamperCommand(seq=seq, forces=np.array([160.0, -320.0, 0, 48.0]),
                                              mode=1))


# -- configuration --------------------------------------------------------------------------
def test_frame_selection_by_name_alias_and_id():
    assert resolve_frames(["state"]) == frozenset(dbm.STATE_IDS)
    assert resolve_frames(["DamperCommand"]) == {dbm.ID_COMMAND}
    assert resolve_frames(["0x18FF212F", 5]) == {dbm.ID_CONTROLLER_STATUS, 5}
    assert resolve_frames([]) is None
    with pytest.raises(FaultConfigError, match="unknown frame 'Nope'.*TruckStateDefl"):
        resolve_frames(["Nope"])


def test_schedule_yaml_and_clear_errors():
    s = load_schedule(text="seed: 7\nfaults:\n  - {kind: drop, frames: state, rate: 0.1}\n"
                           "  - {kind: flood, period: 0.002, burst: 3}\n")
    assert s.seed == 7 and [f.kind for f in s.faults] == ["drop", "flood"]
    assert s.faults[0].ids == frozenset(dbm.STATE_IDS)
    with pytest.raises(FaultConfigError, match=r"faults\[0\].*unknown key.*ratee"):
        load_schedule(text="- {kind: drop, ratee: 0.1}")
    with pytest.raises(FaultConfigError, match=r"faults\[0\].*rate is a probability.*1.5"):
        load_schedule(text="- {kind: drop, rate: 1.5}")
    with pytest.raises(FaultConfigError, match="kind must be one of"):
        fault_from_dict({"kind": "melt"})
    with pytest.raises(FaultConfigError, match="direction"):
        fault_from_dict({"kind": "drop", "direction": "sideways"})


# -- per-frame behaviour ----------------------------------------------------------------------
def test_drop_rate_is_seeded_and_close_to_the_rate():
    msgs = state_frames() * 400  # 2000 frames
    counts = []
    for seed in (1, 1, 2):
        inj = injector(Fault("drop", frames=("state",), rate=0.2), seed=seed)
        counts.append(sum(not inj.process(m, "a_to_b") for m in msgs))
    assert counts[0] == counts[1], "same seed, same frames: same drops"
    assert counts[0] != counts[2]
    # binomial(2000, 0.2): mean 400, sd ~18
    assert all(300 < c < 500 for c in counts), counts
    inj = injector(Fault("drop", frames=("state",), rate=1.0, direction="a_to_b"))
    assert inj.process(command_frame(), "b_to_a") != []  # other id and direction untouched
    assert inj.process(state_frames()[0], "b_to_a") != []
    assert inj.process(state_frames()[0], "a_to_b") == []


def test_delay_duplicate_and_time_window():
    t = [0.0]
    inj = injector(Fault("delay", frames=("command",), delay=0.012),
                   Fault("duplicate", frames=("command",), copies=2, start=1.0, stop=2.0),
                   clock=lambda: t[0])
    plan = inj.process(command_frame(), "b_to_a")
    assert [d for d, _ in plan] == [0.012]
    t[0] = 1.5
    cmd = command_frame()
    plan = inj.process(cmd, "b_to_a")
    assert [d for d, _ in plan] == [0.012] * 3
    assert all(bytes(m.data) == bytes(cmd.data) for _, m in plan)
    t[0] = 2.0
    assert len(inj.process(command_frame(), "b_to_a")) == 1
    st = inj.stats()["faults"]
    assert st[1]["selected"] == 1 and st[1]["applied"] == 1


def test_reorder_swaps_neighbours():
    inj = injector(Fault("reorder", frames=(dbm.ID_STATE_DEFL,)))
    f = state_frames()
    out = []
    for m in f:
        out += [x for _, x in inj.process(m, "a_to_b")]
    ids = [m.arbitration_id for m in out]
    assert sorted(ids) == sorted(dbm.STATE_IDS)
    assert ids[:2] == [dbm.ID_STATE_DEFL_RATE, dbm.ID_STATE_DEFL]


def test_bitflip_flips_exactly_n_bits_and_fails_the_crc():
    inj = injector(Fault("bitflip", frames=("state",), bits=3), seed=5)
    rx = FrameReceiver(CODEC)
    for m in state_frames():
        (_, out), = inj.process(m, "a_to_b")
        diff = int.from_bytes(bytes(out.data), "little") ^ int.from_bytes(bytes(m.data), "little")
        assert bin(diff).count("1") == 3
        assert rx.check(out).status.value != "OK"


def test_out_of_range_keeps_a_valid_crc_but_fails_the_range_check():
    inj = injector(Fault("out_of_range", frames=("TruckStateDefl",)))
    m = state_frames()[0]
    (_, out), = inj.process(m, "a_to_b")
    lay = CODEC.layout_for(dbm.ID_STATE_DEFL)
    assert p11_crc_ok(lay.data_id, out.data)
    vals = CODEC.values(lay, out.data)
    assert vals[0] > lay.hi[0]
    assert CODEC.range_error(lay, vals) is not None


def test_flood_outranks_every_dbc_frame_and_inject_payloads():
    inj = injector(Fault("flood", burst=4), Fault("inject", payload="replay"),
                   Fault("inject", payload="corrupt"), Fault("inject", payload="garbage"))
    flood = inj.generated(inj.faults[0])
    assert len(flood) == 4 and all(m.arbitration_id == FLOOD_ID for m in flood)
    prio = dbm.j1939_fields(FLOOD_ID)[0]
    assert all(prio < dbm.j1939_fields(i)[0] for i in (*dbm.STATE_IDS, dbm.ID_COMMAND))
    assert FLOOD_ID < min(*dbm.STATE_IDS, dbm.ID_COMMAND)  # lower id wins arbitration
    lay = CODEC.layouts[dbm.COMMAND_MESSAGE]
    (early,) = inj.generated(inj.faults[1])  # nothing to replay yet: never a valid frame
    assert early.arbitration_id == dbm.ID_COMMAND and not p11_crc_ok(lay.data_id, early.data)
    genuine = command_frame(3)
    inj.process(genuine, "b_to_a")
    (rep,) = inj.generated(inj.faults[1])
    assert bytes(rep.data) == bytes(genuine.data)
    (cor,) = inj.generated(inj.faults[2])
    assert not p11_crc_ok(lay.data_id, cor.data)
    (gar,) = inj.generated(inj.faults[3])
    assert len(gar.data) == dbm.COMMAND_DLC


def test_proxy_threads_forward_both_ways_and_delay_on_the_virtual_bus():
    a_ch, b_ch = f"proxy-a-{time.monotonic_ns()}", f"proxy-b-{time.monotonic_ns()}"
    buses = [can.Bus(interface="virtual", channel=c) for c in (a_ch, b_ch, a_ch, b_ch)]
    plant, ctrl, pa, pb = buses
    inj = FaultInjector(pa, pb, [Fault("delay", frames=("command",), delay=0.03)]).start()
    try:
        for m in state_frames():
            plant.send(m)
        got = [ctrl.recv(1.0) for _ in range(5)]
        assert [bytes(g.data) for g in got] == [bytes(m.data) for m in state_frames()]
        t0 = time.monotonic()
        ctrl.send(command_frame())
        back = plant.recv(1.0)
        assert back is not None and time.monotonic() - t0 >= 0.03
        assert plant.recv(0.05) is None  # nothing echoed, nothing duplicated
    finally:
        stats = inj.stop()
        for b in buses:
            b.shutdown()
    assert stats["forwarded"] == {"a_to_b": 5, "b_to_a": 1}


def test_faults_cli_rejects_a_bad_schedule(tmp_path):
    bad = tmp_path / "f.yaml"
    bad.write_text("- {kind: drop, frames: [Nope]}\n")
    r = subprocess.run([sys.executable, "-m", "hil", "faults", "--interface", "virtual",
                        "--schedule", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "unknown frame 'Nope'" in r.stderr


def test_faults_cli_rt_priority_checked_and_reported(tmp_path):
    import os

    r = subprocess.run([sys.executable, "-m", "hil", "faults", "--interface", "virtual",
                        "--rt-priority", "100", "--duration", "0.2"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--rt-priority must be 0-99, got 100" in r.stderr
    r = subprocess.run([sys.executable, "-m", "hil", "faults", "--interface", "virtual",
                        "--plant-side", "pa", "--controller-side", "pb", "--rt-priority", "20",
                        "--duration", "0.3"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    # SCHED_FIFO where permitted (root), else a warning and normal priority: never a failure
    assert json.loads(r.stdout)["sched_fifo"] is (os.geteuid() == 0), r.stderr
    assert (os.geteuid() == 0) != ("not permitted" in r.stderr)


def test_faults_cli_runs_and_reports(tmp_path):
    out = tmp_path / "s.json"
    r = subprocess.run([sys.executable, "-m", "hil", "faults", "--interface", "virtual",
                        "--fault", "drop:state:0.5", "--duration", "0.3", "--stats-json",
                        str(out)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    st = json.loads(out.read_text())
    assert st["faults"][0]["kind"] == "drop" and st["faults"][0]["rate"] == 0.5


# -- closed loop: the documented behaviour of every fault -------------------------------------
def _no_active(run) -> None:
    bad = run.non_passive_applied()
    assert not bad, f"{len(bad)} non-passive command(s) applied by the damper ECU"
    assert run.audit.summary["non_passive"] == 0
    applied_states = [r.state_n for r in run.applied()]
    assert len(applied_states) == len(set(applied_states)), "a state's command applied twice"


def test_baseline_without_faults_every_state_answered_on_time():
    run = run_fault_rig([])
    _no_active(run)
    s = run.audit.summary
    assert s["ok"], s["violations"]
    assert run.applied_how() == {"on_time": len(run.node.applied_how)}


def test_dropped_commands_leave_exactly_those_cycles_unanswered():
    run = run_fault_rig([Fault("drop", frames=("command",), rate=0.1, direction="b_to_a")])
    _no_active(run)
    dropped = run.injector["faults"][0]["applied"]
    assert dropped > 10
    assert run.audit.summary["unanswered_states"] == dropped
    how = run.applied_how()
    assert how.get("hold", 0) + how.get("failsafe", 0) >= dropped - 2


def test_dropped_state_frames_degrade_the_daemon_to_passive():
    run = run_fault_rig([Fault("drop", frames=("TruckStateBody",), rate=0.05)])
    _no_active(run)
    d = run.daemon
    assert sum(d["input_faults"].values()) > 0
    assert set(run.audit.summary["fallbacks"]) & {"stale_input", "recovering"}
    assert run.audit.summary["unanswered_states"] <= run.injector["faults"][0]["applied"]


def test_duplicated_commands_are_ignored_by_the_damper():
    run = run_fault_rig([Fault("duplicate", frames=("command",), rate=0.2)])
    _no_active(run)
    dups = run.injector["faults"][0]["applied"]
    assert dups > 10
    # an identical copy repeats the E2E counter: the damper's E2E check drops it first
    assert sum(r.e2e == "REPEATED" for r in run.node.commands) == dups
    assert run.audit.summary["e2e_errors"].get("REPEATED") == dups
    assert run.audit.summary["duplicates"] == dups  # the log audit flags them as well
    assert run.audit.summary["unanswered_states"] == 0


def test_bitflipped_states_are_rejected_by_the_daemon_crc():
    run = run_fault_rig([Fault("bitflip", frames=("state",), rate=0.02, direction="a_to_b")])
    _no_active(run)
    faults = run.daemon["input_faults"]
    assert faults.get("crc", 0) + faults.get("wrong_crc", 0) + sum(
        v for k, v in faults.items() if "crc" in k.lower()) > 0, faults
    assert "bad_input" in run.audit.summary["fallbacks"] or "recovering" in \
        run.audit.summary["fallbacks"]


def test_bitflipped_commands_never_reach_the_damper():
    run = run_fault_rig([Fault("bitflip", frames=("command",), rate=0.1, direction="b_to_a")])
    _no_active(run)
    flipped = run.injector["faults"][0]["applied"]
    bad = [r for r in run.node.commands if r.e2e != "OK" and not r.mode]
    assert len(bad) >= flipped - 1 and flipped > 10
    assert not any(r.applied for r in bad)


def test_out_of_range_states_are_not_answered_actively():
    run = run_fault_rig([Fault("out_of_range", frames=("TruckStateDefl",), rate=0.03)])
    _no_active(run)
    assert run.daemon["input_faults"].get("out_of_range", 0) >= 1
    assert run.audit.summary["fallbacks"]


def test_reordered_state_frames_are_handled_passively():
    run = run_fault_rig([Fault("reorder", frames=("TruckStateDeflRate",), rate=0.05)])
    _no_active(run)
    assert run.injector["faults"][0]["applied"] > 0


def test_higher_priority_flood_is_counted_and_every_state_still_answered():
    run = run_fault_rig([Fault("flood", side="b", period=0.002, burst=2)])
    _no_active(run)
    assert run.daemon["unknown_frames"] > 100
    assert run.audit.summary["unanswered_states"] == 0


def test_command_id_from_another_sender_latches_the_daemon_fault():
    run = run_fault_rig([Fault("inject", side="b", payload="replay", start=0.2, period=0.05)])
    _no_active(run)
    assert run.daemon["own_id_frames"] > 0
    assert run.daemon["mode"] == "FAULT"
    # latched: from the first FAULT_LATCHED command on, every command is one (until the
    # goodbye frame). How many there are depends on how fast the lockstep run goes against the
    # injector's wall-clock start (47 of 400 with a loaded host once, when it began at 0.5 s):
    # at least 20 (0.1 s of cycles) shows that it held, the set above that it held to the end
    modes = [r.mode for r in run.audit.records if r.mode is not None]
    first = modes.index("FAULT_LATCHED")
    assert set(modes[first:]) <= {"FAULT_LATCHED", "SHUTDOWN"}, sorted(set(modes[first:]))
    assert modes[first:].count("FAULT_LATCHED") >= 20


def test_injected_command_frames_on_the_plant_side_are_never_applied():
    run = run_fault_rig([Fault("inject", side="a", payload="corrupt", period=0.003),
                         Fault("inject", side="a", payload="replay", period=0.007)])
    _no_active(run)
    assert sum(r.e2e != "OK" for r in run.node.commands) > 50
    assert run.audit.summary["e2e_errors"]


def test_delayed_commands_in_real_time_fall_back_to_the_fail_safe_law():
    run = run_fault_rig([Fault("delay", frames=("command",), delay=0.02)], clock="realtime",
                        duration=1.5)
    _no_active(run)
    how = run.applied_how()
    assert how.get("failsafe", 0) > 0.5 * len(run.node.applied_how), how
    assert how.get("on_time", 0) == 0
