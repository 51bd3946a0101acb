"""``truck-hil soak``: the closed loop in real time for minutes to hours, with an audit.

    truck-hil soak --duration 10m [--interface socketcan --channel vcan0] [--faults F.yaml]
        [--controller mpc] [--log FILE] [--json] [--memory-limit-mb 50] [--warmup 5s]
        [--slip-after-ms 5] [--max-slip-percent 2] [--kill-solver-every 60s]
        [--estimator none|kalman]

Runs the plant node and the controller daemon as two OS processes on the channel (with
``--faults``: the daemon on ``--controller-channel`` behind the fault-injecting proxy), records
the traffic on the plant's side into ``--log`` (candump -L for .log on socketcan, else any
python-can format by suffix), audits the log, samples the memory of both processes, and prints
the report (``--json``: one object on stdout; see docs/soak.md). ``--interface virtual`` runs
everything in this process on python-can's in-process bus (host-only quick soak).

The plant emulator re-bases its clock when the machine stalls it for more than
``--slip-after-ms`` (one late state, then the normal cadence; counted as clock slips) instead of
bursting the missed states; more than ``--max-slip-percent`` of the run slipped fails the soak.
``--estimator kalman``: the plant sends the sensor frames of a production sensor set instead of
the states, the daemon estimates the state; passivity is then judged by the plant at the true
damper velocity, and the schedule may hold sensor faults (sensor_stuck, ...; applied by the
plant), each of which the daemon must detect and recover from.
Inside User-Mode Linux use ``--controller mpc-c`` (docs/soak.md: the Python MPC and its solver
process do not fit UML's one CPU beside the plant).

Exit codes: 0 ok; 1 a non-passive command, a cycle without a command, too much clock slip, or
memory growth past the limit; 2 bad input; 3 bus error; 4 a process failed (daemon or plant
did not start / crashed).
"""

from __future__ import annotations

import argparse
import json
import sys

from controller.realtime import LOOP_PRIORITY, PLANT_PRIORITY, SOLVER_PRIORITY
from dbc.timing import ACTUATION_DELAY, DEADLINE


def _config(args: argparse.Namespace):
    """The soak's SoakConfig from the command line (hil.soak.SoakError: bad input)."""
    from hil import soak as S

    cfg = S.SoakConfig(
        duration=S.parse_duration(args.duration), interface=args.interface,
        channel=args.channel or ("vcan0" if args.interface == "socketcan" else "soak"),
        controller_channel=args.controller_channel, controller=args.controller,
        daemon_config=args.config, params=args.params, faults=args.faults, log=args.log,
        warmup=S.parse_duration(args.warmup), memory_limit_mb=args.memory_limit_mb,
        segment=args.segment, seed=args.seed, rt=args.rt,
        plant_rt_priority=args.plant_rt_priority,
        plant_answer_wait=(args.plant_answer_wait_ms / 1e3 if args.plant_answer_wait_ms > 0
                           else None),
        command_timeout_cycles=args.command_timeout_cycles,
        actuation_delay=args.actuation_delay, deadline=args.deadline,
        slip_after=None if args.slip_after_ms < 0 else args.slip_after_ms / 1e3,
        max_slip_fraction=args.max_slip_percent / 100.0,
        kill_solver_every=(S.parse_duration(args.kill_solver_every)
                           if args.kill_solver_every else None),
        estimator=args.estimator)
    if args.config and (args.actuation_delay is not None or args.deadline is not None):
        raise S.SoakError("--actuation-delay / --deadline set the daemon's timing when the soak "
                          "writes its config; with --config give them there (timing section) "
                          "and --actuation-delay for the plant only is not supported")
    if cfg.memory_limit_mb <= 0:
        raise S.SoakError(f"--memory-limit-mb must be positive, got {cfg.memory_limit_mb}")
    if cfg.kill_solver_every is not None:
        if cfg.kill_solver_every <= 0:
            raise S.SoakError("--kill-solver-every must be positive, got "
                              f"{args.kill_solver_every!r}")
        if cfg.interface == "virtual":
            raise S.SoakError("--kill-solver-every needs the daemon as its own process "
                              "(--interface socketcan); the virtual soak runs it in-process")
    return cfg


def _main(args: argparse.Namespace) -> int:
    from dbc.bus import BusConfigError
    from hil import soak as S
    from hil.faults import FaultConfigError

    try:
        cfg = _config(args)
    except (S.SoakError, FaultConfigError) as exc:
        print(f"truck-hil soak: {exc}", file=sys.stderr)
        return S.EXIT_INPUT

    def say(text: str) -> None:
        print(f"truck-hil soak: {text}", file=sys.stderr, flush=True)

    say(f"{cfg.duration:g} s on {cfg.interface}:{cfg.channel}"
        + (f" with faults {cfg.faults}" if cfg.faults else ""))
    try:
        code, rep = S.run_soak(cfg, say)
    except (S.SoakError, FaultConfigError) as exc:
        print(f"truck-hil soak: {exc}", file=sys.stderr)
        return S.EXIT_INPUT
    except BusConfigError as exc:
        print(f"truck-hil soak: bus error: {exc}", file=sys.stderr)
        return S.EXIT_BUS
    if code not in (S.EXIT_OK, S.EXIT_VIOLATION):
        print(f"truck-hil soak: failed: {'; '.join(rep.get('process_errors', []))}",
              file=sys.stderr)
        if args.json:
            sys.stdout.write(json.dumps(rep, indent=1, default=str) + "\n")
        return code
    if args.json:
        sys.stdout.write(json.dumps(rep, indent=1, default=str) + "\n")
    else:
        sys.stdout.write(S.format_report(rep) + "\n")
    if not rep["verdict"]["ok"]:
        say("FAILED: " + "; ".join(rep["verdict"]["problems"]))
    return code


S_ESTIMATORS = ("none", "kalman")  # hil.soak.config.ESTIMATORS (not imported at CLI start)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("soak", help="closed-loop soak in real time with audit and memory check",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", default="10m", help="e.g. 90s, 10m, 2h (default 10m)")
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface: socketcan (default) or virtual (in-process)")
    p.add_argument("--channel", default=None, help="plant channel (default vcan0)")
    p.add_argument("--controller-channel", default=None,
                   help="with --faults: the daemon's channel behind the proxy (default vcan1)")
    p.add_argument("--controller", default="mpc", help="controller of the daemon (default mpc)")
    p.add_argument("--config", help="daemon YAML config")
    p.add_argument("--params", help="truck parameter YAML (default: loaded truck)")
    p.add_argument("--faults", metavar="SCHEDULE.yaml", help="fault schedule (docs/soak.md)")
    p.add_argument("--log", help="bus log to write (default: a temporary candump .log)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.add_argument("--memory-limit-mb", type=float, default=50.0,
                   help="max RSS growth per process after the warm-up (default 50 MB)")
    p.add_argument("--warmup", default="5s", help="excluded from timing and memory baselines")
    p.add_argument("--segment", type=float, default=30.0, help="s of road per plant segment")
    p.add_argument("--seed", type=int, default=0, help="road seed")
    p.add_argument("--rt", action="store_true",
                   help=f"SCHED_FIFO for the daemon loop ({LOOP_PRIORITY}, its solver "
                        f"{SOLVER_PRIORITY}) and the plant (--plant-rt-priority) where permitted")
    p.add_argument("--plant-rt-priority", type=int, default=PLANT_PRIORITY,
                   help=f"with --rt: the plant's SCHED_FIFO priority (default {PLANT_PRIORITY}: "
                        "above the daemon, so the emulated truck keeps real time first)")
    p.add_argument("--plant-answer-wait-ms", type=float, default=3.0,
                   help="the plant waits up to this long for each state's answer before "
                        "integrating on (yields the CPU to the controller; default 3, 0 = no)")
    p.add_argument("--command-timeout-cycles", type=int, default=2,
                   help="damper ECU command timeout (cycles)")
    p.add_argument("--actuation-delay", type=float, default=None, metavar="S",
                   help="s, the loop's actuation delay tau_c: the plant applies command n at "
                        "t_n + S, the daemon's timing.actuation_delay (its MPC is designed for "
                        f"it); default the daemon's (dbc/timing.py, {ACTUATION_DELAY:g})")
    p.add_argument("--deadline", type=float, default=None, metavar="S",
                   help="s, the daemon's timing.deadline (below --actuation-delay); default "
                        f"the daemon's ({DEADLINE:g})")
    p.add_argument("--slip-after-ms", type=float, default=5.0,
                   help="the plant re-bases its clock on an instant later than this (default 5 "
                        "ms = one period; -1: never, catch up in a burst)")
    p.add_argument("--kill-solver-every", metavar="DURATION",
                   help="SIGKILL the daemon's solver process this often after the warm-up "
                        "(e.g. 60s): the daemon must restart it, answering every cycle with "
                        "the passive fallback meanwhile; the report's solver_kills")
    p.add_argument("--estimator", choices=S_ESTIMATORS, default="none",
                   help="kalman: the plant sends the sensor frames (noise from --seed) and the "
                        "daemon estimates the state (estimation.estimator kalman); the "
                        "schedule may then hold sensor faults (docs/soak.md)")
    p.add_argument("--max-slip-percent", type=float, default=2.0,
                   help="verdict: max share of the run the plant's clock may slip (default 2)")
    p.set_defaults(func=_main)
