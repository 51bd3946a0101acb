"""The soak on sensor frames (``truck-hil soak --estimator kalman``): the plant sends the sensor
frames and feeds its sensor model at every integration point, the daemon estimates the state,
passivity is judged by the plant at the true damper velocity, the log audit matches and times
the commands against the sensor cycles, and the schedule's sensor faults are applied by the
plant, detected by the daemon and left behind. Host: verdict rules and the quick soak on the
virtual bus; vcan: a short soak on a kernel vcan0, judged against the stall canary."""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys

import pytest
import yaml

from hil import soak as S
from hil.faults import fault_from_dict
from hil.stall_canary import StallCanary, load_canary
from tests.conftest import require_vcan
from tests.hil.vcan_judging import machine_judged

STUCK = {"kind": "sensor_stuck", "channel": "height_fl", "start": 2.0, "stop": 2.3}
DROPOUT = {"kind": "sensor_dropout", "channel": "chassis_acc_rr", "start": 3.0, "stop": 3.1}
# states after a sensor fault's last faulty frame in which the daemon still recovers
# (watchdog.recover_cycles, 20) plus the few its estimate needs to settle


def _rep(**plant_audit):
    a = {"non_passive": 0, "unanswered_states": 0, "unmatched_commands": 0, "duplicates": 0}
    pa = {"non_passive_applied": 0, "non_passive_active": 0}
    pa.update(plant_audit)
    return {"audit": a, "plant": {"outputs": "sensors", "sensor_pushes_at_instant": 0,
                                  "audit": pa},
            "memory": {"over_limit": []}, "process_errors": []}


def _fault_rep(applied=60, detected=None, resumed=0.1, kind="sensor_stuck"):
    return {"kind": kind, "channel": "height_fl", "frames": [], "start": 2.0, "stop": 2.3,
            "applied": applied, "wall_first": 1.0, "wall_last": 1.3,
            "detected": {"height_fl/stuck": 22} if detected is None else detected,
            "resumed_after_s": resumed}


def test_verdict_on_sensor_frames_judges_passivity_at_the_true_velocity():
    # outside the true region but not active: the damper saturates it, the soak passes
    assert S.verdict(_rep(non_passive_applied=700))["ok"]
    (p,) = S.verdict(_rep(non_passive_active=1))["problems"]
    assert "active at the true damper velocity" in p
    r = _rep()
    r["plant"]["sensor_pushes_at_instant"] = 3
    assert "at 3 instant(s) only" in S.verdict(r)["problems"][0]
    # the state frames' rule is unchanged
    r = _rep(non_passive_applied=2)
    r["plant"]["outputs"] = "state"
    assert "applied by the damper ECU" in S.verdict(r)["problems"][0]


def test_verdict_wants_each_sensor_fault_detected_and_left_behind():
    r = _rep()
    r["audit"]["unanswered_states"] = 22  # the states the daemon found faulty: not answered
    r["sensor_faults"] = [_fault_rep()]
    v = S.verdict(r)
    assert v["ok"] and v["unanswered_allowed"] == 22, v
    r["audit"]["unanswered_states"] = 23
    assert not S.verdict(r)["ok"]
    r["audit"]["unanswered_states"] = 0
    for fault, says in ((_fault_rep(detected={}), "did not detect"),
                        (_fault_rep(resumed=None), "did not return to ACTIVE"),
                        (_fault_rep(applied=0, detected={}), "never applied")):
        r["sensor_faults"] = [fault]
        (p,) = S.verdict(r)["problems"]
        assert says in p and "height_fl" in p, p


def test_sensor_fault_report_names_what_the_daemon_found_and_when_it_came_back():
    faults = [fault_from_dict(STUCK), fault_from_dict(
        {"kind": "sensor_frame_drop", "frames": ["SensorChassisAccel"], "start": 1, "stop": 2})]
    plant = {"sensor_faults": [{"applied": 60}, {"applied": 200}],
             "sensor_fault_windows": [{"wall_first": 10.0, "wall_last": 10.3},
                                      {"wall_first": 11.0, "wall_last": 12.0}]}
    daemon = {"sensor_faults": {"height_fl/stuck": 22, "height_fr/stuck": 1},
              "sensor_frames": {"missing": {"SensorChassisAccel": 200}}}
    out = S.sensor_fault_report(faults, plant, daemon, [10.45, None])
    assert out[0]["detected"] == {"height_fl/stuck": 22} and out[0]["resumed_after_s"] == 0.15
    assert out[1]["detected"] == {"SensorChassisAccel/missing": 200}
    assert out[1]["resumed_after_s"] is None
    # a dropped frame is no state in the log: it forgives no cycle without a command
    assert S.sensor_fault_unanswered(out) == 22


def test_the_schedule_splits_into_bus_faults_and_the_plants_sensor_faults(tmp_path):
    f = tmp_path / "f.yaml"
    f.write_text(yaml.safe_dump({"seed": 3, "faults": [STUCK]}))
    with pytest.raises(S.SoakError, match="need --estimator kalman"):
        S.split_schedule(S.SoakConfig(duration=1.0, faults=str(f)))
    bus, sensor = S.split_schedule(S.SoakConfig(duration=1.0, faults=str(f), estimator="kalman"))
    assert bus is None and [x.kind for x in sensor] == ["sensor_stuck"]  # no proxy needed
    f.write_text(yaml.safe_dump({"seed": 3, "faults": [
        STUCK, {"kind": "drop", "frames": ["DamperCommand"], "rate": 0.01}]}))
    bus, sensor = S.split_schedule(S.SoakConfig(duration=1.0, faults=str(f), estimator="kalman"))
    assert [x.kind for x in bus.faults] == ["drop"] and bus.seed == 3 and len(sensor) == 1
    assert S.split_schedule(S.SoakConfig(duration=1.0)) == (None, [])


def test_soak_cli_estimator_choices_are_the_soaks():
    from hil.commands.soak import S_ESTIMATORS

    assert S_ESTIMATORS == S.ESTIMATORS
    r = subprocess.run([sys.executable, "-m", "hil", "soak", "--duration", "1s",
                        "--estimator", "ekf"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--estimator" in r.stderr


def _soak(tmp_path, *extra: str, duration: str = "6s", canary: StallCanary | None = None
          ) -> tuple[int, dict]:
    """The in-process soak on sensor frames; ``canary``: a StallCanary started around it."""
    log = tmp_path / "soak.log"
    argv = [sys.executable, "-m", "hil", "soak", "--interface", "virtual", "--duration",
            duration, "--segment", "2", "--controller", "sh-add", "--warmup", "1s",
            "--estimator", "kalman", "--log", str(log), "--json", *extra]
    with canary if canary is not None else contextlib.nullcontext():
        r = subprocess.run(argv, capture_output=True, text=True, timeout=240)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    rep = json.loads(r.stdout)
    assert r.returncode == (0 if rep["verdict"]["ok"] else 1)
    return r.returncode, rep


def _check_sensor_plant(rep: dict) -> None:
    pl = rep["plant"]
    assert pl["outputs"] == "sensors" and rep["config"]["estimator"] == "kalman"
    # every integration point fed the sensor model, across the segment joins too
    assert pl["sensor_pushes_at_instant"] == 0 and pl["segments"] == 3
    assert pl["sensor_frames_sent"] + pl["sensor_frames_dropped"] == 4 * pl["states_sent"]
    assert pl["speed_frames_sent"] == pytest.approx(pl["states_sent"] / 20, abs=1)
    # the log audit assembled the sensor cycles (no velocity: it judges no passivity)
    assert pl["states_sent"] - 10 <= rep["cycles"] <= pl["states_sent"]
    assert rep["audit"]["non_passive"] == 0 and rep["audit"]["margin_min_N"] is None
    assert rep["daemon"]["sensor_frames"]["cycles"] > 0.9 * pl["states_sent"], \
        rep["daemon"]["sensor_frames"]


def test_quick_soak_on_sensor_frames_on_the_virtual_bus(tmp_path):
    """No fault: nothing active at the true velocity, no sensor found faulty (the sensor
    model's low-pass and the road stay continuous across the segment joins), every state
    answered or a cycle the daemon itself skipped; ``truck-hil audit`` of the log reproduces
    the soak's counts."""
    _, rep = _soak(tmp_path)
    _check_sensor_plant(rep)
    pa = rep["plant"]["audit"]
    assert pa["non_passive_active"] == 0, pa["active_commands"]
    assert pa["saturated_commands"] == pa["saturated_at_application"]
    assert rep["daemon"]["sensor_faults"] == {}
    assert not [p for p in rep["verdict"]["problems"] if "active" in p or "sensor" in p]
    aud = subprocess.run([sys.executable, "-m", "hil", "audit", rep["log"], "--json"],
                         capture_output=True, text=True, timeout=120)
    got = json.loads(aud.stdout)
    got = got.get("summary", got)
    for key in ("states", "commands", "unmatched_commands", "unanswered_states",
                "ambiguous_commands", "fallbacks"):
        assert got[key] == rep["audit"][key], key


def _active_outside_faults(rep: dict) -> list[dict]:
    """The plant's listed active answers that are not within a sensor fault's window (the
    documented tolerance, docs/daemon.md "Estimated state": until the monitor names a stuck
    sensor, at most stuck_samples own samples, the estimate follows the stuck reading; after
    it the daemon answers nothing until the estimate has settled)."""
    wins = [(w["n_first"], w["n_last"]) for w in rep["plant"]["sensor_fault_windows"]]
    return [c for c in rep["plant"]["audit"]["active_commands"]
            if not any(a <= c["state_n"] <= b for a, b in wins)]


def test_quick_soak_with_sensor_faults_detects_names_and_leaves_them_behind(tmp_path):
    """A stuck height sensor and a chassis accelerometer dropout, applied by the plant: the
    daemon finds each on its channel (the states it found faulty are its only cycles without
    a command beyond its own skips), and is ACTIVE again after each."""
    sched = tmp_path / "faults.yaml"
    sched.write_text(yaml.safe_dump({"faults": [STUCK, DROPOUT]}))
    # the in-process soak runs at SCHED_OTHER: its timing is judged against a canary at that
    # class, which a busy machine delays as it delays the soak
    canary = load_canary(tmp_path / "canary.json")
    _, rep = _soak(tmp_path, "--faults", str(sched), canary=canary)
    _check_sensor_plant(rep)
    assert "injector" not in rep  # sensor faults only: no bus proxy
    stuck, drop = rep["sensor_faults"]
    assert stuck["applied"] == 60 and drop["applied"] == 20
    assert set(stuck["detected"]) == {"height_fl/stuck"}, stuck
    assert set(drop["detected"]) == {"chassis_acc_rr/dropout"}, drop
    assert 0 < drop["detected"]["chassis_acc_rr/dropout"] <= 20
    # back to ACTIVE within 1 s of each fault: timing, judged against the canary (the
    # in-process rig answers nothing in time while the machine stops: all deadline misses)
    t0 = rep["plant"]["wall_start"]
    with machine_judged(canary.report, t0, t0 + rep["plant"]["wall_s"]):
        for f in (stuck, drop):
            assert f["resumed_after_s"] is not None and f["resumed_after_s"] < 1.0, f
    d = rep["daemon"]
    assert d["input_faults"]["sensor_stuck"] == stuck["detected"]["height_fl/stuck"]
    # the states found faulty and those after them while the estimate settled (not answered)
    settling = d["input_faults"].get("sensor_settling", 0)
    assert settling > 0
    assert rep["verdict"]["unanswered_allowed"] == settling + sum(
        n for f in rep["sensor_faults"] for n in f["detected"].values())
    pa = rep["plant"]["audit"]
    assert not _active_outside_faults(rep), pa["active_commands"]
    rest = [p for p in rep["verdict"]["problems"] if "active at the true" not in p
            and "cycle(s) without a command" not in p and "slipped" not in p]
    assert not rest, rest
    # Once a sensor is found faulty and for controller/daemon/sensor_wire.py's settle_cycles
    # after it, the daemon leaves the states unanswered (the ECU's own law holds): an active
    # answer can only come before the monitor names the sensor, inside the fault's window
    # (checked above, _active_outside_faults), and only while stuck is not yet detected
    stuck_first = rep["plant"]["sensor_fault_windows"][0]["n_first"]
    for c in pa["active_commands"]:
        assert stuck_first <= c["state_n"] < stuck_first + 20, c  # monitor: 20 own samples
    # what is left of the verdict is timing (the plant's clock slip, cycles left without a
    # command in a stop): judged against the canary too
    with machine_judged(canary.report, t0, t0 + rep["plant"]["wall_s"]):
        assert rep["verdict"]["ok"], rep["verdict"]["problems"]


# -- on a kernel vcan0 ----------------------------------------------------------------------------
@pytest.mark.vcan
def test_short_soak_on_sensor_frames_on_vcan0_passes_its_verdict(tmp_path):
    """12 s of `truck-hil soak --estimator kalman` on vcan0 (the daemon and the plant as their
    own processes): the plant sends the sensor frames, the daemon estimates; nothing active at
    the true velocity and no sensor found faulty (behaviour: strict); the verdict judged
    against the stall canary as the CI soak's (tests/hil/test_hil_vcan.py)."""
    from tests.hil.vcan_rig import CLI, UML, soak_rig_args

    require_vcan("vcan0")
    log = tmp_path / "soak.log"
    ctrl = "mpc-c" if UML else "mpc"
    with StallCanary(tmp_path / "canary.json") as canary:
        r = subprocess.run(CLI + ["soak", "--duration", "12s", "--warmup", "2s", "--controller",
                                  ctrl, "--estimator", "kalman", "--log", str(log), "--json",
                                  *soak_rig_args()],
                           capture_output=True, text=True, timeout=600)
    assert r.returncode in (0, 1), r.stderr[-3000:]
    rep = json.loads(r.stdout)
    pl, pa = rep["plant"], rep["plant"]["audit"]
    assert pl["outputs"] == "sensors" and pl["sensor_pushes_at_instant"] == 0
    assert pa["non_passive_active"] == 0, pa["active_commands"]
    assert rep["audit"]["non_passive"] == 0 and rep["daemon"]["sensor_faults"] == {}
    assert pl["states_sent"] - 10 <= rep["cycles"] <= pl["states_sent"]
    t0 = pl["wall_start"]
    with machine_judged(canary.report, t0 + rep["config"]["warmup"], t0 + pl["wall_s"]):
        assert rep["verdict"]["ok"], rep["verdict"]["problems"]
        assert r.returncode == 0
        assert rep["daemon"]["commands"].get("ACTIVE", 0) > 0.5 * pl["states_sent"]
