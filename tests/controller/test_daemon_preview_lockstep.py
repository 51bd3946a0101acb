"""End to end on the virtual bus: the plant node (lockstep) emulates the preview sensor and
sends RoadPreview1..4, the daemon's loop runs mpc-preview and its controller writes the
profiles into its road map; the preview counters reach the daemon's metrics and summary, an
ignored frame its JSON log (wire.preview_log = the daemon's JsonLog.emit, as main.py sets it)."""

from __future__ import annotations

import argparse
import importlib
import io
import json
import threading
import uuid

import can

from controller.daemon import main as daemon_main
from controller.daemon.config import load_config
from controller.daemon.logs import JsonLog
from controller.daemon.loop import ControlLoop
from controller.daemon.metrics import StatsCollector
from controller.daemon.wire import DbcWire
from controller.daemon.worker import make_worker
from controller.registry import make_controller
from dbc import database as dbm
from dbc.bus import open_bus
from hil.offline import PLANT_DT
from hil.plant_node import NodeConfig, PlantNode
from plant.params import load_params
from plant.preview import PreviewSensor, load_preview
from plant.scenarios import build_scenario

P = load_params()
FACTORY = "tests.controller.test_daemon_preview_lockstep:stash"
BUILT: list = []  # the controllers the daemon's solver thread built (stash)


def built() -> list:
    """BUILT of the module the daemon imported the factory from (pytest may import this file
    under another name)."""
    return importlib.import_module(FACTORY.partition(":")[0]).BUILT


def stash(name, params, design):
    """testing.factory: the registry's controller, kept here so the test can look inside."""
    ctrl = make_controller(name, params, design)
    BUILT.append(ctrl)
    return ctrl


def corrupting(bus: can.BusABC, frame_no: int) -> list[int]:
    """Flip a bit of the ``frame_no``-th RoadPreview frame the plant sends (its CRC fails);
    returns the list the preview frame ids sent are appended to."""
    sent: list[int] = []
    send = bus.send

    def patched(msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id in dbm.PREVIEW_IDS:
            sent.append(msg.arbitration_id)
            if len(sent) == frame_no:
                msg.data[5] ^= 0x10
        send(msg, timeout)

    bus.send = patched  # type: ignore[method-assign]
    return sent


def run_lockstep(duration: float = 1.2):
    ch = f"preview-lockstep-{uuid.uuid4().hex}"
    cfg = load_config(None, {
        "bus": {"interface": "virtual", "channel": ch},
        "controller": {"name": "mpc-preview", "executor": "thread"},
        "observability": {"metrics_port": 0, "systemd_notify": False},
        "realtime": {"gc_freeze": False},
        "watchdog": {"late_after": 0.5, "state_timeout": 2.0},
        "timing": {"max_state_age": 1.0},
        "testing": {"lockstep_plant": True,
                    "factory": FACTORY}})
    stream = io.StringIO()
    log = JsonLog("info", stream=stream)
    wire = DbcWire()
    wire.preview_log = log.emit
    bus = open_bus("virtual", ch)  # before the plant's first frame: nothing is missed
    worker = make_worker(cfg, daemon_main.worker_spec(cfg))
    worker.start(wait=60)
    loop = ControlLoop(cfg, bus, wire, worker, P, log)
    summary: dict = {}
    th = threading.Thread(target=lambda: summary.update(loop.run()), daemon=True)
    th.start()
    exc = build_scenario("random-road", P, PLANT_DT, duration=duration, t_start=0.2)
    plant_bus = can.Bus(interface="virtual", channel=ch)
    sent = corrupting(plant_bus, 4 + 3)  # RoadPreview3 of the second profile
    try:
        node = PlantNode(P, exc, plant_bus, NodeConfig(clock="lockstep", lockstep_wait=5.0),
                         preview=PreviewSensor(load_preview(), exc))
        res = node.run()
    finally:
        loop.request_stop("test")
        th.join(30)
        plant_bus.shutdown()
        bus.shutdown()
        log.close()
    assert not th.is_alive()
    return node, res, loop, wire, summary, sent, stream.getvalue()


def test_the_daemon_running_mpc_preview_gets_the_plant_nodes_profiles():
    built().clear()
    node, res, loop, wire, summary, sent, logged = run_lockstep()
    assert len(sent) == 4 * node.previews_sent and node.previews_sent == 7
    counts = wire.preview_stats()
    assert counts["profiles"] == node.previews_sent - 1  # the corrupted one is ignored
    assert counts["bad_frame"] == 1 and counts["partial"] == 1
    # every state answered by the controller itself (lockstep: the plant waited for each)
    assert summary["states"] == res.summary["states_sent"]
    assert summary["commands"].get("ACTIVE", 0) >= 0.9 * summary["states"], summary["commands"]
    ctrl = built()[-1]
    assert ctrl.name == "mpc-preview"
    valid = counts["profiles"] - counts.get("invalid", 0)
    # profiles written into its road map (0 if the solver's Measurement lost the preview).
    # Not one per profile: LookAheadPreview writes a profile again whenever its date changes,
    # and the wire dates it state by state in the plant's clock while meas.t is bus time
    # (in lockstep the two differ, which also makes the first profiles older than the road
    # map's odometer history: too_old)
    assert valid > 0 and ctrl.preview.profiles > 0
    # the counters in the summary and on /metrics, the ignored frames in the JSON log
    assert summary["preview"] == counts
    samples = {(s.name, s.labels.get("kind")): s.value
               for fam in StatsCollector(loop.stats).collect() for s in fam.samples}
    assert samples[("truckhil_preview_profiles_total", None)] == counts["profiles"]
    assert samples[("truckhil_preview_ignored_total", "bad_frame")] == 1
    assert samples[("truckhil_preview_ignored_total", "partial")] == 1
    assert samples[("truckhil_preview_stale_total", None)] == counts.get("stale", 0)
    recs = [json.loads(line) for line in logged.splitlines()]
    ignored = [r for r in recs if r["event"] == "preview_ignored"]
    assert [r["kind"] for r in ignored] == ["bad_frame", "partial"]
    assert all(r["level"] == "warning" and r["logger"] == "truck-hil-controller"
               for r in ignored)


def test_main_logs_preview_warnings_through_the_daemons_json_log(monkeypatch):
    seen: dict = {}

    def fake_run(cfg, params, wire, log):
        seen.update(wire=wire, log=log)
        return 0

    monkeypatch.setattr(daemon_main, "_run", fake_run)
    p = argparse.ArgumentParser()
    daemon_main.add_arguments(p)
    assert daemon_main.run(p.parse_args(["--controller", "mpc-preview"])) == 0
    assert seen["wire"].preview_log == seen["log"].emit
