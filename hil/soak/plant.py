"""The soak's plant process: ``run_plant`` (a ``SoakPlant``, hil/soak/node.py, on the bus) and
the plant process's entry point (``python -m hil.soak plant ...``, hil/soak/__main__.py)."""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import threading
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.soak.config import MIN_STATE_GAP_S, SEGMENT_S, SLIP_AFTER_S
from hil.soak.segments import soak_segments

if TYPE_CHECKING:
    from hil.faults import Fault


def run_plant(interface: str, channel: str, duration: float, params_path: str | None = None,
              segment: float = SEGMENT_S, seed: int = 0, timeout_cycles: int = 2,
              stop: threading.Event | None = None, rt_priority: int = 0,
              ready=None, skip_after: float | None = None,
              slip_after: float | None = SLIP_AFTER_S,
              min_gap: float | None = MIN_STATE_GAP_S,
              answer_wait: float | None = None, outputs: str = "state",
              sensor_faults: Sequence[Fault] = (), tau_c: float | None = None
              ) -> dict[str, Any]:
    """The plant node of a soak on ``interface:channel`` for ``duration`` s (real time).
    ``outputs="sensors"``: the sensor frames instead of the states (noise and biases from
    ``seed``, the road's seed), with the sensor faults of the schedule (hil/faults.py)."""
    from dbc.bus import open_node_bus
    from hil.faults import raise_receive_buffer
    from hil.offline import PLANT_DT
    from hil.plant_node import PLANT_RECEIVE_IDS, NodeConfig
    from hil.sched import try_sched_fifo
    from hil.soak.node import SoakPlant
    from plant.params import load_params

    params = load_params(params_path)
    segs = soak_segments(params, PLANT_DT, segment, seed=seed)
    if rt_priority:
        try_sched_fifo(rt_priority, "soak plant")
    bus = open_node_bus(interface, channel, PLANT_RECEIVE_IDS)
    raise_receive_buffer(bus)
    cfg = NodeConfig(clock="realtime", command_timeout_cycles=timeout_cycles,
                     skip_state_after=skip_after, slip_after=slip_after, min_state_gap=min_gap,
                     answer_wait=answer_wait, outputs=outputs, sensor_seed=seed)
    if tau_c is not None:
        cfg = replace(cfg, tau_c=tau_c)
    try:
        node = SoakPlant(params, segs[0], bus, cfg, stop=stop, sensor_faults=sensor_faults)
        # warm the numerical path once before real time (numpy lazy imports, caches)
        node.plant.simulate(segs[0].__class__(name="warm", dt=segs[0].dt, t=segs[0].t[:41],
                                              road=segs[0].road[:41],
                                              road_rate=segs[0].road_rate[:41],
                                              speed=segs[0].speed[:41],
                                              accel=segs[0].accel[:41],
                                              steer=segs[0].steer[:41], t_start=0.0))
        node.plant.set_command(None)
        node.cache_rows(segs)
        gc.collect()
        gc.freeze()  # what exists now is never scanned again by the cyclic GC
        if ready is not None:
            ready()
        out = node.run_soak(segs, duration)
    finally:
        bus.shutdown()
    out["pid"] = os.getpid()
    return out


# -- `python -m hil.soak plant ...` (the plant process of a soak) --------------------------------
def plant_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m hil.soak plant")
    p.add_argument("--interface", default="socketcan")
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--duration", type=float, required=True)
    p.add_argument("--params")
    p.add_argument("--segment", type=float, default=SEGMENT_S)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--command-timeout-cycles", type=int, default=2)
    p.add_argument("--rt-priority", type=int, default=0)
    p.add_argument("--slip-after", type=float, default=None,
                   help="s: an instant later than this re-bases the clock (default: never)")
    p.add_argument("--tau-c", type=float, default=None,
                   help="s: the actuation delay (default NodeConfig's, dbc/timing.py)")
    p.add_argument("--answer-wait", type=float, default=None,
                   help="s: after each state wait this long for its answer (default: no)")
    p.add_argument("--outputs", choices=("state", "sensors"), default="state",
                   help="sensors: the sensor frames (noise from --seed) instead of the states")
    p.add_argument("--sensor-faults", metavar="SCHEDULE.yaml",
                   help="with --outputs sensors: the schedule's sensor faults (others ignored)")
    p.add_argument("--out", required=True)
    p.add_argument("--ready-file", help="touched when the plant enters real time")
    a = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    sensor_faults: list = []
    if a.sensor_faults:
        from hil.faults import SENSOR_FAULTS, load_schedule

        sensor_faults = [f for f in load_schedule(a.sensor_faults).faults
                         if f.kind in SENSOR_FAULTS]
    out = run_plant(a.interface, a.channel, a.duration, a.params, a.segment, a.seed,
                    a.command_timeout_cycles, stop=stop, rt_priority=a.rt_priority,
                    slip_after=a.slip_after, answer_wait=a.answer_wait, outputs=a.outputs,
                    tau_c=a.tau_c,
                    sensor_faults=sensor_faults,
                    ready=(lambda: Path(a.ready_file).touch()) if a.ready_file else None)
    Path(a.out).write_text(json.dumps(out, indent=1, default=float))
    return 0
