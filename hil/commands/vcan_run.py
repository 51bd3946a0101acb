"""``truck-hil vcan-run [--vcans vcan0,vcan1] [--timeout S] -- COMMAND...``.

Runs COMMAND with real SocketCAN vcan interfaces: directly on a host with SocketCAN (creating the
interfaces if needed, as root), else inside User-Mode Linux (see :mod:`hil.vcan`). Exits with the
command's status, or 125 if the runner itself failed (message on stderr).
"""

from __future__ import annotations

import argparse
import sys

from controller.realtime import SOFTIRQ_PRIORITY, UML_HOST_PRIORITY
from hil import vcan


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "vcan-run",
        help="run a command with a real SocketCAN vcan0 (natively or inside User-Mode Linux)",
        description=(__doc__ or "").strip().splitlines()[0],
        epilog=(
            "examples:\n"
            "  truck-hil vcan-run -- candump -n 1 vcan0\n"
            "  truck-hil vcan-run --vcans vcan0,vcan1 --timeout 600 -- \\\n"
            "      bash -c 'candump -L vcan0 > cap.log & sleep 1; cansend vcan0 123#11'\n"
            "exit status: the command's own; 125 when the runner failed (UML missing, crashed, "
            "timed out)."
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--vcans",
        default="vcan0",
        help="comma-separated vcan interfaces to provide (default vcan0; '' for none)",
    )
    p.add_argument(
        "--timeout", type=float, default=None, help="kill the command/UML after S seconds (125)"
    )
    p.add_argument(
        "--mode",
        choices=("auto", "native", "uml"),
        default="auto",
        help="auto: native when the host kernel has SocketCAN, else User-Mode Linux",
    )
    _add_uml_options(p)
    p.add_argument("--verbose", "-v", action="store_true", help="print mode and boot time")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- COMMAND [ARGS...]")
    p.set_defaults(func=_main)


def _add_uml_options(p: argparse.ArgumentParser) -> None:
    """The options of the UML guest: its memory, real-time throttling, ksoftirqd priority and
    place on the host."""
    p.add_argument("--mem", default="2G", help="UML guest memory (default 2G; sparse, on /dev/shm)")
    p.add_argument(
        "--rt-throttle",
        action="store_true",
        help="keep the UML guest's real-time throttling (default: off inside UML, where it "
        "stalled the SCHED_FIFO plant and daemon; a native host's setting is never changed)",
    )
    p.add_argument(
        "--softirq-priority",
        type=int,
        default=SOFTIRQ_PRIORITY,
        help=f"SCHED_FIFO priority of ksoftirqd inside UML, which delivers the vcan frames "
        f"(default {SOFTIRQ_PRIORITY}, above the rig's real-time tasks; 0: leave it at "
        "SCHED_OTHER)",
    )
    p.add_argument(
        "--host-cpu",
        default="auto",
        help="host CPU the UML guest is pinned to: auto (the highest allowed CPU, when there "
        "are several), a number, or none (not pinned; every guest syscall then crosses CPUs)",
    )
    p.add_argument(
        "--host-rt-priority",
        type=int,
        default=UML_HOST_PRIORITY,
        help=f"host SCHED_FIFO priority of the UML guest (default {UML_HOST_PRIORITY}, "
        "where permitted and bounded: pinned to one of several CPUs, or the host's real-time "
        "throttling on; 0: SCHED_OTHER)",
    )


def _main(args: argparse.Namespace) -> int:
    command = list(args.command)
    if command and command[0] == "--":
        command = command[1:]
    if not command:
        print("truck-hil vcan-run: no command given (usage: truck-hil vcan-run -- COMMAND)",
              file=sys.stderr)
        return vcan.EXIT_RUNNER_ERROR
    if args.timeout is not None and args.timeout <= 0:
        print(f"truck-hil vcan-run: --timeout must be positive, got {args.timeout}",
              file=sys.stderr)
        return vcan.EXIT_RUNNER_ERROR
    if not 0 <= args.softirq_priority <= 99:
        print(f"truck-hil vcan-run: --softirq-priority must be 0-99, got {args.softirq_priority}",
              file=sys.stderr)
        return vcan.EXIT_RUNNER_ERROR
    if not 0 <= args.host_rt_priority <= 99:
        print(f"truck-hil vcan-run: --host-rt-priority must be 0-99, got "
              f"{args.host_rt_priority}", file=sys.stderr)
        return vcan.EXIT_RUNNER_ERROR
    host_cpu: int | str | None = args.host_cpu
    if args.host_cpu == "none":
        host_cpu = None
    elif args.host_cpu != "auto":
        try:
            host_cpu = int(args.host_cpu)
        except ValueError:
            print(f"truck-hil vcan-run: --host-cpu must be auto, none or a CPU number, got "
                  f"{args.host_cpu!r}", file=sys.stderr)
            return vcan.EXIT_RUNNER_ERROR
    vcans = [v.strip() for v in args.vcans.split(",") if v.strip()]
    sys.stdout.flush()
    result = vcan.run(command, vcans, timeout=args.timeout, mode=args.mode, mem=args.mem,
                       rt_throttle=args.rt_throttle, softirq_priority=args.softirq_priority,
                       host_cpu=host_cpu, host_priority=args.host_rt_priority)
    if args.verbose:
        boot = f", boot {result.boot_s:.2f} s" if result.boot_s is not None else ""
        host = f", guest on {result.host.describe()}" if result.host is not None else ""
        print(
            f"truck-hil vcan-run: mode {result.mode}, exit {result.returncode}, "
            f"wall {result.wall_s:.2f} s{boot}{host}",
            file=sys.stderr,
        )
    return result.returncode
