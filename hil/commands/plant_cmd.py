"""``truck-hil plant``: the plant emulator node (truck sensors + damper ECU) on a CAN bus.

    truck-hil plant --interface socketcan --channel vcan0 --scenario random-road
        [--clock realtime|lockstep] [--params FILE] [--duration S] [--settle S]
        [--outputs state|sensors] [--sensors FILE] [--sensor-seed N] [--sensor-faults FILE]
        [--command-timeout-cycles 2] [--tau-c 0.005] [--skip-late-ms MS]
        [--slip-after-ms MS] [--lockstep-wait S] [--end-on-signal]
        [--json]

Runs one load case of the truck plant on the bus: TruckState frames every 5 ms (``--outputs
sensors``: the sensor readings instead, SensorHeights, SensorAxleAccel, SensorChassisAccel and
ACCS every 5 ms and CCVS1 every 100 ms, from the sensor model of ``--sensors`` with noise and
biases from ``--sensor-seed``, the sensor faults of ``--sensor-faults`` applied), DamperCommands
applied time-triggered at t_n + tau_c through the semi-active damper model, the damper's
fail-safe law after ``--command-timeout-cycles`` missed actuation instants, DamperStatus at
20 Hz (hil/plant_node.py). Start the controller daemon on the same channel first
(``truck-hil controller --interface socketcan --channel vcan0``). At the end it prints the
node's summary (actuation counts, audit of every command received, timing) and the
comfort/handling metrics of the run (``--json``: one object). To keep the traffic, record the
bus beside it (``candump -L vcan0 > run.log`` or ``truck-hil dbc record``) and audit that log
with ``truck-hil audit run.log``.

Exit codes: 0 ok (audit clean), 1 audit violation, 2 bad input, 3 bus error.
"""

from __future__ import annotations

import argparse
import signal
import sys

from controller.realtime import PLANT_PRIORITY
from dbc.timing import ACTUATION_DELAY
from hil.plant_config import CLOCKS, NodeConfig


def _plant(args: argparse.Namespace) -> int:
    from dbc.bus import BusConfigError, open_node_bus
    from hil.audit import format_summary
    from hil.faults import SENSOR_FAULTS, FaultConfigError, load_schedule
    from hil.metrics import compute_metrics
    from hil.offline import PLANT_DT
    from hil.plant_node import PLANT_RECEIVE_IDS, NodeConfig, NodeConfigError, PlantNode
    from hil.report import to_json
    from plant.params import ParamsError, load_params
    from plant.preview import load_preview
    from plant.scenarios import SCENARIOS, build_scenario
    from plant.sensors.params import load_sensors

    def fail(code: int, msg: str) -> int:
        print(f"truck-hil plant: {msg}", file=sys.stderr)
        return code

    if args.scenario not in SCENARIOS:
        return fail(2, f"error: unknown scenario {args.scenario!r}; valid: {', '.join(SCENARIOS)}")
    if not 0 <= args.rt_priority <= 99:
        return fail(2, f"error: --rt-priority must be 0-99, got {args.rt_priority}")
    try:
        params = load_params(args.params)
        exc = build_scenario(args.scenario, params, PLANT_DT, duration=args.duration,
                             t_start=args.settle, seed=args.seed)
        cfg = NodeConfig(clock=args.clock, command_timeout_cycles=args.command_timeout_cycles,
                         tau_c=args.tau_c, skip_state_after=(
                             None if args.skip_late_ms is None else args.skip_late_ms / 1e3),
                         slip_after=(None if args.slip_after_ms is None
                                     else args.slip_after_ms / 1e3),
                         end_on_stop=args.end_on_signal, lockstep_wait=args.lockstep_wait,
                         outputs=args.outputs, sensor_seed=(
                             args.seed if args.sensor_seed is None else args.sensor_seed))
        preview = None if args.preview is None else load_preview(args.preview)
        sensors, sensor_faults = None, []
        if args.outputs == "sensors":
            sensors = load_sensors(args.sensors)
        elif args.sensors is not None or args.sensor_faults is not None:
            raise NodeConfigError("--sensors and --sensor-faults need --outputs sensors")
        if args.sensor_faults is not None:
            sensor_faults = list(load_schedule(args.sensor_faults).faults)
            bus_faults = [f.kind for f in sensor_faults if f.kind not in SENSOR_FAULTS]
            if bus_faults:
                raise FaultConfigError(f"{args.sensor_faults}: {', '.join(bus_faults)}: bus "
                                       "faults belong to truck-hil faults (the proxy), not to "
                                       "the plant node")
    except (ParamsError, ValueError, NodeConfigError) as err:
        return fail(2, f"error: {err}")
    try:
        # socketcan: one raw AF_CAN socket, kernel filter on DamperCommand (dbc/rawcan.py)
        bus = open_node_bus(args.interface, args.channel, PLANT_RECEIVE_IDS)
    except BusConfigError as err:
        return fail(3, f"bus error: {err}")
    try:
        node = PlantNode(params, exc, bus, cfg, preview=preview, sensors=sensors,
                         sensor_faults=sensor_faults)
    except NodeConfigError as err:
        bus.shutdown()
        return fail(2, f"error: {err}")
    print(f"truck-hil plant: {args.scenario} on {args.interface}:{args.channel}, {args.clock}, "
          f"{exc.duration:.1f} s ...", file=sys.stderr, flush=True)
    res, fifo = _run_node(node, bus, args.rt_priority)
    summary = dict(res.summary)
    summary["sched_fifo"] = fifo
    try:
        summary["metrics"] = compute_metrics(res.trajectory)
    except ValueError as err:  # run shorter than the settling
        summary["metrics"] = None
        print(f"truck-hil plant: no metrics: {err}", file=sys.stderr)
    if args.json:
        sys.stdout.write(to_json(summary) + "\n")
    else:
        print(f"plant node: {summary['states_sent']} states, actuation {summary['actuation']}, "
              f"{summary['commands_saturated_at_application']} commands saturated at "
              f"application, {summary['overruns']} overruns (max lateness "
              f"{summary['max_lateness_ms']:.2f} ms), {summary['states_clipped']} states clipped")
        print(format_summary(summary["audit"]))
        m = summary["metrics"]
        if m:
            print(f"metrics: az_w_rms {m['az_w_rms']:.4f} m/s2, ax_w_rms {m['ax_w_rms']:.4f} "
                  f"m/s2, pitch_rms {m['pitch_rms']:.5f} rad, roll_rms {m['roll_rms']:.5f} rad, "
                  f"tire_force_rms {[round(v) for v in m['tire_force_rms']]} N")
    sys.stdout.flush()
    return 0 if summary["audit"]["ok"] else 1


def _run_node(node, bus, rt_priority: int):
    """Run the node (SIGTERM / SIGINT end it at its next instant) at SCHED_FIFO
    ``rt_priority`` where given and permitted, then close its bus: (result, FIFO granted)."""
    from hil.sched import sched_fifo_while

    old = {s: signal.signal(s, lambda *_: node.stop.set()) for s in (signal.SIGTERM,
                                                                      signal.SIGINT)}
    try:
        if not rt_priority:
            return node.run(), False
        with sched_fifo_while(rt_priority, "truck-hil plant") as fifo:
            return node.run(), fifo
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        bus.shutdown()


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("plant", help="run the plant emulator node (sensors + damper ECU) on a bus",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--interface", default="socketcan", help="python-can interface "
                   "(default socketcan; virtual only works in-process)")
    p.add_argument("--channel", default="vcan0", help="bus channel (default vcan0)")
    p.add_argument("--scenario", default="random-road", help="load case (default random-road)")
    p.add_argument("--clock", choices=CLOCKS, default="realtime",
                   help="wall-clock real time (default) or simulated-time lockstep")
    p.add_argument("--params", metavar="FILE", help="truck parameter YAML (default: loaded)")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds after the settling (default: the load case's own)")
    p.add_argument("--settle", type=float, default=5.0, help="seconds of settling (default 5)")
    p.add_argument("--seed", type=int, default=0, help="random-road seed (default 0)")
    p.add_argument("--preview", metavar="FILE", default=None,
                   help="emulate a road preview sensor from this YAML (e.g. "
                        "plant/params/preview.yaml) and send its profiles as RoadPreview1..4 "
                        "(default: no preview sensor)")
    p.add_argument("--outputs", choices=("state", "sensors"), default="state",
                   help="what the sensor node sends: state (the five TruckState frames, "
                        "default) or sensors (the sensor readings: docs/dbc.md)")
    p.add_argument("--sensors", metavar="FILE", default=None,
                   help="--outputs sensors: the sensor set (default plant/params/sensors.yaml)")
    p.add_argument("--sensor-seed", type=int, default=None,
                   help="--outputs sensors: seed of the sensor noise and biases (default: "
                        "--seed)")
    p.add_argument("--sensor-faults", metavar="FILE", default=None,
                   help="--outputs sensors: a fault schedule of sensor_* faults (hil/faults.py; "
                        "times in simulated s) applied to the readings before encoding")
    p.add_argument("--command-timeout-cycles", type=int, default=2,
                   help="missed actuation instants before the fail-safe law (default 2)")
    p.add_argument("--tau-c", type=float, default=ACTUATION_DELAY,
                   help=f"actuation delay tau_c, s (default {ACTUATION_DELAY:g}, as the daemon's "
                        f"timing.actuation_delay; dbc/timing.py)")
    p.add_argument("--skip-late-ms", type=float, default=None,
                   help="realtime: do not send a state already this many ms late (default: "
                        "send every state, however late)")
    p.add_argument("--slip-after-ms", type=float, default=None,
                   help="realtime: an instant reached this many ms late re-bases the clock (one "
                        "late state, then the normal cadence; counted as clock slips) instead "
                        "of catching up in a burst (default: catch up)")
    p.add_argument("--lockstep-wait", type=float, default=NodeConfig.lockstep_wait,
                   help="lockstep: wall s to wait for the answer to a state before holding the "
                        f"last command (default {NodeConfig.lockstep_wait:g})")
    p.add_argument("--end-on-signal", action="store_true",
                   help="SIGTERM/SIGINT end the run at the next instant and print the results "
                        "(default: stop sending states, run the damper ECU to the end)")
    p.add_argument("--rt-priority", type=int, default=0, metavar="N",
                   help="SCHED_FIFO priority of the node, 1-99 (0: normal; skipped with a "
                        "warning where not permitted). The rig runs it at "
                        f"{PLANT_PRIORITY}, above the daemon (controller/realtime.py): the "
                        "emulated truck keeps real time first")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.set_defaults(func=_plant)
