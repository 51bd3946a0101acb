"""In-process rig for the fault tests: plant node (side a) <-> FaultInjector <-> daemon (side b),
plus a recorder on the plant's side, all on python-can's in-process virtual bus."""

from __future__ import annotations

import itertools
import os
import sys
import time
from dataclasses import dataclass

import can

from dbc.bus import open_bus
from hil.audit import audit_messages, force_tolerance
from hil.candump import BusRecorder
from hil.faults import Fault, FaultInjector
from hil.offline import PLANT_DT
from hil.plant_node import NodeConfig, PlantNode
from hil.rig import DaemonThread
from plant.params import load_params
from plant.scenarios import build_scenario

PARAMS = load_params()
TOL = force_tolerance()
_ch = itertools.count()
# As hil.rig.run_rig: simulated time runs faster than the wall clock, so the daemon's
# arrival-interval checks are relaxed (its deadline stays a wall-clock one, <= Ts).
# Lockstep: the plant sends no newer state before this one is answered or timed out, so the
# daemon may answer a state however late it picks it up (no 4-bit sequence aliasing).
LOCKSTEP_DAEMON = {"watchdog": {"late_after": 0.5, "state_timeout": 2.0},
                   "timing": {"max_state_age": 1.0}, "testing": {"lockstep_plant": True}}


@dataclass
class FaultRun:
    node: object  # NodeResult
    daemon: dict
    injector: dict
    audit: object  # AuditResult
    messages: list[can.Message]

    def applied(self):
        return [r for r in self.node.commands if r.applied]

    def non_passive_applied(self) -> list:
        return [r for r in self.applied() if r.margin is None or r.margin < -TOL]

    def applied_how(self) -> dict[str, int]:
        h = self.node.applied_how
        return {k: h.count(k) for k in set(h)}


def excitation(duration: float = 2.0, seed: int = 0):
    return build_scenario("random-road", PARAMS, PLANT_DT, duration=duration, t_start=0.3,
                          seed=seed)


def run_fault_rig(faults: list[Fault], *, duration: float = 2.0, clock: str = "lockstep",
                  controller: str = "passive", seed: int = 0, daemon_overrides=None,
                  node_config: NodeConfig | None = None) -> FaultRun:
    tag = f"{os.getpid()}-{next(_ch)}"
    ch_a, ch_b = f"faults-a-{tag}", f"faults-b-{tag}"
    over = {k: dict(v) for k, v in (daemon_overrides or {}).items()}
    if clock == "lockstep":
        for sec, vals in LOCKSTEP_DAEMON.items():
            for k, v in vals.items():
                over.setdefault(sec, {}).setdefault(k, v)
    cfg = node_config or NodeConfig(clock=clock, lockstep_wait=0.1)
    daemon = DaemonThread("virtual", ch_b, controller, None, over)
    recorder = BusRecorder("virtual", ch_a)
    inj = FaultInjector(open_bus("virtual", ch_a), open_bus("virtual", ch_b), faults, seed=seed)
    plant_bus = open_bus("virtual", ch_a)
    old = sys.getswitchinterval()
    sys.setswitchinterval(0.0002)
    try:
        daemon.start()
        inj.start()
        node = PlantNode(PARAMS, excitation(duration, seed), plant_bus, cfg)
        res = node.run()
        time.sleep(0.02)
    finally:
        sys.setswitchinterval(old)
        stats = inj.stop()
        for b in inj.buses.values():
            b.shutdown()
        summary = daemon.stop()
        recorder.stop()
        messages = recorder.messages
        plant_bus.shutdown()
    return FaultRun(res, summary, stats, audit_messages(messages), messages)
