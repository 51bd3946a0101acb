"""Plant node + controller daemon on python-can's virtual bus (the daemon's loop in a thread,
its solver in its own process): passivity and matching of every command, the damper ECU's
fall-back when the daemon dies, lockstep = offline, and ``truck-hil demo --json``."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from controller.registry import CONTROLLERS, make_controller
from dbc.logs import read_messages
from hil.audit import audit_messages
from hil.cli import main as cli_main
from hil.metrics import compute_metrics
from hil.offline import PLANT_DT, run_closed_loop
from hil.rig import run_rig
from hil.sched import fifo_permitted
from plant.params import load_params
from plant.scenarios import build_scenario

PARAMS = load_params()
HAS_MPC = "mpc" in CONTROLLERS


def road(duration: float, settle: float = 0.5):
    return build_scenario("random-road", PARAMS, PLANT_DT, duration=duration, t_start=settle)


def _count_mismatch(run) -> str:
    """What a failed count check shows (e.g. 501 answers, 500 states: the log audit split a
    state's frames, which hil/rig.py's lockstep spread prevents; tests/hil/test_audit.py):
    the audit's odd records (ambiguous, out of order), the log's first and last frames, the
    node's counters and its commands that are not a single answer."""
    a = run.audit.summary
    odd = [(round(r.t_bus, 6), r.mode, r.state_seq, r.state_n, r.ambiguous, r.out_of_order)
           for r in run.audit.records if r.ambiguous or r.out_of_order]
    ids = [(round(float(m.timestamp), 6), f"{m.arbitration_id:08X}", m.data.hex())
           for m in run.messages]
    node = {k: run.node.summary.get(k) for k in ("states_sent", "actuation", "lockstep_wait_s",
                                                 "tx_errors", "other_frames", "overruns")}
    cmds = [(r.state_n, r.mode, r.duplicate) for r in run.node.commands
            if r.state_n is None or r.duplicate]
    return (f"audit answers {a['answers']} states {a['states']} ambiguous "
            f"{a.get('ambiguous_commands')} out of order {a.get('out_of_order_commands')}; odd "
            f"records {odd[:6]}; node {node}; node's odd commands {cmds[:6]}; frames "
            f"{len(ids)}, first {ids[:8]}, last {ids[-8:]}; daemon "
            f"{ {k: (run.daemon or {}).get(k) for k in ('states', 'commands', 'stale_skipped')} }")


def _matched_one_to_one(run) -> None:
    a = run.audit.summary
    assert a["non_passive"] == 0, a
    assert a["unmatched_commands"] == 0 and a["duplicates"] == 0, a
    assert a["unanswered_states"] == 0, a
    assert a["answers"] == a["states"] == run.node.states_sent, _count_mismatch(run)
    # the plant's own audit of what it received agrees with the audit of the recorded log
    p = run.node.summary["audit"]
    for key in ("answers", "non_passive", "unmatched_commands", "duplicates"):
        assert p[key] == a[key], key
    # every state number answered exactly once, on the plant's side too
    ns = sorted(r.state_n for r in run.node.commands if r.state_n is not None
                and not r.duplicate and r.mode not in ("FAILSAFE_NO_INPUT", "SHUTDOWN"))
    assert ns == list(range(run.node.states_sent))


def _answered_once_and_never_misattributed(run) -> None:
    """Real time on a shared machine: the daemon's own record of every command (the unwrapped
    state number it answers) is the ground truth. Every state is answered exactly once, no
    command is non-passive, and every command the plant attributed is attributed to the state
    it answers. (A command that a stall made later than the 4-bit sequence allows is counted
    unmatched/ambiguous, never given to the wrong state; how often that happens is load.)"""
    a, p = run.audit.summary, run.node.summary["audit"]
    assert a["non_passive"] == 0 and p["non_passive"] == 0, (a, p)
    truth = [int(r["seq64"]) for r in run.extra["daemon_records"]]
    # A state the loop picked up later than timing.max_state_age (or superseded) is skipped,
    # never solved, and counted; answered at once with a passive fallback (reason superseded /
    # late_pickup) or, too old for that, not at all; every state answered at most once.
    skips = run.extra["daemon_skips"]
    skipped = [int(r["seq64"]) for r in skips if not r["answered"]]
    late = {int(r["seq64"]) for r in skips if r["answered"]}
    assert not set(truth) & set(skipped), "a skipped state was answered"
    assert late <= {int(r["seq64"]) for r in run.extra["daemon_records"]
                    if r["reason"] in ("superseded", "late_pickup")}
    assert sorted(truth + skipped) == list(range(run.node.states_sent)), \
        "a state missed or answered twice"
    assert len(skips) == run.daemon["stale_skipped"]
    assert len(late) == run.daemon["stale_answered"]
    assert len(skipped) <= 0.1 * run.node.states_sent, skipped  # rare: a loaded machine
    assert a["unanswered_states"] <= len(skipped) + 2  # the last one(s) may land after the run
    answers = [r for r in run.node.commands if r.mode and r.mode not in
               ("FAILSAFE_NO_INPUT", "SHUTDOWN")]
    assert 0 <= len(truth) - len(answers) <= 2  # the last one(s) may land after the run
    for rec, n in zip(answers, truth, strict=False):
        assert rec.state_n is None or rec.state_n == n, (rec.state_n, n)
    assert a["duplicates"] == 0 and p["duplicates"] == 0


@pytest.mark.parametrize("controller", ["passive"] + (["mpc"] if HAS_MPC else []))
def test_every_command_is_passive_and_matched_in_a_realtime_run(controller):
    run = run_rig(PARAMS, road(2.5), controller=controller, clock="realtime")
    _answered_once_and_never_misattributed(run)
    if controller == "mpc":
        assert run.audit.summary["modes"].get("ACTIVE", 0) > 0  # the MPC did drive the dampers
    # the dampers only ever dissipated
    tr = run.node.trajectory
    assert np.max(tr.damper_force * tr.susp_vel) <= 1e-9


def test_killed_daemon_makes_the_damper_fall_back_within_its_timeout():
    run = run_rig(PARAMS, road(2.5), controller="passive", clock="realtime", kill_at=1.2)
    how = run.node.applied_how
    # the last command the damper applied (on time, or late at the next instant)
    last = max(i for i, h in enumerate(how) if h in ("on_time", "late"))
    assert last < len(how) - 10  # the daemon did stop answering mid-run
    # then at most timeout - 1 = 1 held instant, fail-safe at the latest 2 instants after it,
    # and only fail-safe to the end
    tail = how[last + 1:]
    first_fs = tail.index("failsafe")
    assert first_fs <= 1 and set(tail[:first_fs]) <= {"hold"}
    assert set(tail[first_fs:]) == {"failsafe"}
    last_on = last
    assert run.node.damper_modes[-1] == "FAILSAFE_TIMEOUT"
    tr = run.node.trajectory
    n_ctrl = round(0.005 / PLANT_DT)
    k_fs = (last_on + 1 + first_fs + 1) * n_ctrl
    assert np.all(np.isnan(tr.extra["command"][k_fs:]))  # the damper's own law to the end
    assert tr.t[-1] == pytest.approx(run.node.trajectory.t[-1])  # the run completed
    assert np.max(tr.damper_force * tr.susp_vel) <= 1e-9  # never active
    # the log shows it too: nothing from the controller after the kill, states unanswered
    a = run.audit.summary
    assert a["non_passive"] == 0 and a["unanswered_states"] > 0 and not a["ok"]
    assert "SHUTDOWN" not in a["modes"]  # killed, not stopped


def _lockstep_vs_offline(controller: str, duration: float):
    exc = road(duration)
    off = run_closed_loop(PARAMS, exc, make_controller(controller, PARAMS))
    run = run_rig(PARAMS, exc, controller=controller, clock="lockstep")
    _matched_one_to_one(run)
    assert set(run.node.applied_how) == {"on_time"}
    return compute_metrics(off), compute_metrics(run.node.trajectory), run


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-12)))


def test_lockstep_equals_offline_within_quantisation_passive():
    m_off, m_bus, run = _lockstep_vs_offline("passive", 3.0)
    # wire quantisation: states (0.1-0.8 mm, mm/s), forces 16 N; the passive fallback the
    # daemon sends while it recovers at start-up acts before the metric window.
    for key in ("az_w_rms", "ax_w_rms", "pitch_rms", "roll_rms", "tire_force_rms",
                "az_w_ma", "defl_rms"):
        assert _rel(m_bus[key], m_off[key]) < 0.01, key


@pytest.mark.slow
@pytest.mark.skipif(not HAS_MPC, reason="controller 'mpc' is not registered")
def test_lockstep_equals_offline_within_quantisation_mpc():
    m_off, m_bus, run = _lockstep_vs_offline("mpc", 3.0)
    # in lockstep the daemon waits for its solver: no cycle falls back to passive
    assert "FALLBACK_DEADLINE_MISS" not in run.audit.summary["modes"]
    # the MPC amplifies the state quantisation (switched passivity constraints): the
    # trajectories drift apart slowly, the metrics stay within 2 % (measured 0.001-1.5 %)
    for key in ("az_w_rms", "ax_w_rms", "pitch_rms", "tire_force_rms"):
        assert _rel(m_bus[key], m_off[key]) < 0.02, key


def test_demo_json_has_the_keys_and_a_readable_log(tmp_path, capsys):
    out = tmp_path / "demo"
    rc = cli_main(["demo", "--controller", "passive", "--duration", "1.0", "--settle", "0.5",
                   "--json", "--out", str(out)])
    obj = json.loads(capsys.readouterr().out)
    # exit 0 iff the audit is clean apart from states the daemon counted as skipped (a stall
    # of the shared machine can break a real-time run)
    from hil.rig import demo_ok

    assert obj["ok"] == demo_ok(obj["audit"], obj["daemon_skipped_unanswered"])
    assert obj["daemon_skipped_unanswered"] <= obj["daemon_skipped_states"]
    assert rc == (0 if obj["ok"] else 1)
    assert obj["daemon_skipped_states"] == obj["daemon"]["stale_skipped"]
    assert obj["audit"]["non_passive"] == 0
    for key in ("metrics", "change_pct", "timing", "realtime", "audit", "plant", "daemon",
                "files"):
        assert key in obj, key
    # the demo asks for SCHED_FIFO (plant thread 60, daemon loop 50); granted where permitted
    rt = obj["realtime"]
    assert rt["asked"] is True
    assert rt["plant_sched_fifo"] is rt["daemon_sched_fifo"] is fifo_permitted()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # the plant thread's policy restored
    for key in ("states", "commands", "unmatched_commands", "unanswered_states", "non_passive",
                "fallbacks", "e2e_errors", "latency_ms", "period_ms"):
        assert key in obj["audit"], key
    for key in ("p50", "p99", "p999", "max"):
        assert obj["timing"]["latency_ms"][key] is not None
    assert set(obj["metrics"]) == {"passive", "passive-bus"}
    assert set(obj["change_pct"]) == {"passive-bus"}
    # the bus run of the passive controller through the semi-active dampers is not the
    # passive reference truck: the two sets of metrics differ
    assert obj["metrics"]["passive"]["az_w_rms"] != obj["metrics"]["passive-bus"]["az_w_rms"]
    assert (out / "demo.log").is_file()
    assert any(f.endswith("audit_passivity.png") for f in obj["files"])
    # the saved candump log alone reproduces the audit
    again = audit_messages(read_messages(out / "demo.log")).summary
    for key in ("states", "commands", "answers", "non_passive", "unanswered_states"):
        assert again[key] == obj["audit"][key], key


def test_lockstep_over_a_kernel_vcan_equals_offline(vcan0):
    """Plant node + daemon + recorder on a real SocketCAN vcan (``truck-hil vcan-run``)."""
    exc = road(2.0)
    off = run_closed_loop(PARAMS, exc, make_controller("passive", PARAMS))
    run = run_rig(PARAMS, exc, interface="socketcan", channel=vcan0, controller="passive",
                  clock="lockstep")
    _matched_one_to_one(run)
    m_off, m_bus = compute_metrics(off), compute_metrics(run.node.trajectory)
    for key in ("az_w_rms", "ax_w_rms", "pitch_rms", "tire_force_rms"):
        assert _rel(m_bus[key], m_off[key]) < 0.01, key


def test_demo_verdict_forgives_only_the_states_the_daemon_counted_as_skipped():
    from hil.rig import demo_ok

    clean = {"ok": True, "violations": [], "unanswered_states": 0}
    gap = {"ok": False, "violations": ["3 state(s) without an answer"], "unanswered_states": 3}
    bad = {"ok": False, "violations": ["1 non-passive command(s) (margin < -16 N)",
                                       "3 state(s) without an answer"], "unanswered_states": 3}
    assert demo_ok(clean, 0)
    assert demo_ok(gap, 3) and not demo_ok(gap, 2)  # a gap the daemon did not own up to
    assert not demo_ok(bad, 10)  # nothing excuses a non-passive command


def _sensor_run_is_clean(run) -> None:
    """A run on sensor frames: the log audit matches every command to a sensor cycle (it has
    no velocity to judge), the plant judges every command at the true damper velocity."""
    a, p = run.audit.summary, run.node.summary["audit"]
    assert run.node.summary["outputs"] == "sensors"
    assert a["unmatched_commands"] == 0 and a["duplicates"] == 0, a
    assert a["unanswered_states"] == 0 and a["answers"] == a["states"] == run.node.states_sent
    assert a["non_passive"] == 0  # nothing judged from the log
    assert p["non_passive_active"] == 0, p  # never active at the damper
    assert p["answers"] == a["answers"]
    assert run.daemon["sensor_faults"] == {} and run.daemon["input_faults"] == {}, run.daemon


def test_demo_on_sensor_frames_lockstep_json(tmp_path, capsys):
    rc = cli_main(["demo", "--controller", "sh-add", "--clock", "lockstep", "--estimator",
                   "kalman", "--duration", "1.5", "--settle", "0.5", "--json", "--out",
                   str(tmp_path / "demo")])
    obj = json.loads(capsys.readouterr().out)
    assert rc == 0 and obj["ok"] and obj["estimator"] == "kalman", obj["audit"]["violations"]
    assert obj["plant"]["outputs"] == "sensors"
    assert obj["audit"]["unanswered_states"] == 0 and obj["audit"]["unmatched_commands"] == 0
    assert obj["daemon"]["sensor_frames"]["cycles"] == obj["audit"]["states"]
    # the controller on the estimate still improves on the passive truck
    assert obj["change_pct"]["sh-add-bus"]["az_w_rms"] < 0


def test_sensor_frames_over_a_kernel_vcan(vcan0):
    """Plant node on sensor frames + daemon with the estimator + recorder on a real SocketCAN
    vcan (``truck-hil vcan-run``), lockstep: every command matched and passive at the true
    damper velocity, the sensor frames' E2E clean."""
    run = run_rig(PARAMS, road(2.0), interface="socketcan", channel=vcan0, controller="sh-add",
                  clock="lockstep", node_config=_sensor_node("lockstep"),
                  daemon_overrides={"estimation": {"estimator": "kalman"}})
    _sensor_run_is_clean(run)
    assert run.audit.summary["e2e_errors"] == {}


def _sensor_node(clock: str):
    from hil.plant_node import NodeConfig

    return NodeConfig(clock=clock, outputs="sensors", sensor_seed=1)


def test_sensor_frames_lockstep_on_the_virtual_bus():
    run = run_rig(PARAMS, road(1.5), controller="mpc" if HAS_MPC else "sh-add",
                  clock="lockstep", node_config=_sensor_node("lockstep"),
                  daemon_overrides={"estimation": {"estimator": "kalman"}})
    _sensor_run_is_clean(run)
