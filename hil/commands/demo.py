"""``truck-hil demo``: plant emulator + controller daemon closing the loop on a CAN bus.

    truck-hil demo [--interface virtual] [--channel NAME] [--controller mpc-daqp] [--duration 15]
        [--settle 5] [--clock realtime|lockstep] [--no-rt] [--json] [--out ./out/demo]

Default: python-can's in-process ``virtual`` bus (no hardware, no root). The virtual bus does
not cross processes, so the plant node (main thread), the daemon's control loop (a thread, with
its solver in its own process as always) and a recorder (a thread) share one process, each on
its own bus object of the same channel. ``--interface socketcan --channel vcan0`` runs the same
on a real (v)can. The run is real time: ``--settle`` s of flat road, then ``--duration`` s of
ISO 8608 class B random road at 70 km/h (default 5 + 15 = 20 s).

Printed: the comfort/handling table (hil.report: the bus run vs an offline run of the passive
reference truck on the same road), the timing (state-to-command latency and command period
p50/p99/p99.9/max from the bus timestamps, plus the daemon's own view), and the audit summary
(hil.audit, from the recorded frames). Saved into ``--out``: ``demo.log`` (candump -L format,
``can.Logger``), the hil.report plots and the audit plots. ``--json`` prints one object with
keys ``metrics`` ({"passive": reference, "<controller>-bus": the bus run}), ``change_pct``,
``timing``, ``realtime`` (SCHED_FIFO asked and granted: plant thread, daemon loop), ``audit``,
``plant``, ``daemon``, ``files``. Real time: the plant node's thread, the daemon's loop and its
solver process run at SCHED_FIFO where permitted (``--no-rt``: not), with a message where not.
Exit codes: 0 ok, 1 the audit found a violation, 2 bad input, 3 bus error, 4 solver error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from controller.realtime import PLANT_PRIORITY
from hil.plant_config import CLOCKS
from hil.rig import ANSWER_WAIT_S, demo_ok, run_rig, timing_from, unanswered_skips

DEFAULT_CONTROLLER = "mpc-daqp"  # the daemon's default (controller/daemon/config.py)
DEMO_DURATION = 15.0  # s of random road after the settling
DEMO_SETTLE = 5.0  # s of flat road first (thesis: 5 s settling)


# -- the command ------------------------------------------------------------------------------
def _resolve_controller(name: str | None) -> tuple[str, str | None]:
    from controller.registry import CONTROLLERS

    if name is None:
        if DEFAULT_CONTROLLER in CONTROLLERS:
            return DEFAULT_CONTROLLER, None
        return "passive", (f"controller {DEFAULT_CONTROLLER!r} is not registered in "
                           "controller.registry; running the 'passive' controller")
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; valid: {', '.join(sorted(CONTROLLERS))}")
    return name, None


def format_timing(t: dict[str, Any]) -> str:
    from hil.audit import format_percentiles
    from hil.stats import plain_keys

    lines = ["Timing (bus timestamps)",
             f"  state-to-command latency  {format_percentiles(t['latency_ms'])}",
             f"  command period            {format_percentiles(t['period_ms'])}",
             f"  daemon deadline {t['deadline_ms']} ms, deadline misses {t['deadline_misses']}, "
             f"plant overruns {t['plant_overruns']} (max lateness "
             f"{t['plant_max_lateness_ms']:.2f} ms), wall time {t['wall_s']:.1f} s"]
    sl = t.get("plant_state_send_lateness_ms") or {}
    if sl.get("n"):
        lines.append(f"  state sent after its instant {format_percentiles(sl)}")
    daemon = t.get("daemon") or {}  # the daemon's metrics: the unit in every key
    dl = plain_keys(daemon.get("latency") or {})
    if dl.get("n"):
        lines.append(f"  daemon's own latency      p50 {dl['p50']:.3f}  p99 {dl['p99']:.3f}"
                     f"  p99.9 {dl['p999']:.3f}  max {dl['max']:.3f} ms (n={dl['n']})")
    ds = plain_keys(daemon.get("solve") or {})
    if ds.get("n"):
        lines.append(f"  solve time                p50 {ds['p50']:.3f}  p99 {ds['p99']:.3f}"
                     f"  max {ds['max']:.3f} ms")
    return "\n".join(lines)


class _Fail(Exception):
    """The demo stops: ``code`` is the exit code, the message goes to stderr."""

    def __init__(self, code: int, msg: str) -> None:
        super().__init__(msg)
        self.code = code


def _demo(args: argparse.Namespace) -> int:
    from hil.audit import format_summary
    from hil.metrics import compute_metrics
    from hil.offline import run_closed_loop
    from hil.report import format_change_table, format_comparison, metrics_results, to_json

    try:
        params, controller, exc, node_cfg = _setup(args)
        run = _run(args, params, exc, controller, node_cfg)
        ref = run_closed_loop(params, exc, None, dampers="passive")
        traj = run.node.trajectory
        label = f"{controller}-bus"  # the bus run; "passive" is the passive reference truck
        traj.controller = label
        m_bus, m_ref = compute_metrics(traj), compute_metrics(ref)
        results = {"random-road": metrics_results({"passive": m_ref, label: m_bus})}
        out = Path(args.out)
        files = _save_files(args, run, params, {"passive": ref, label: traj}, out)
    except _Fail as err:
        print(f"truck-hil demo: {err}", file=sys.stderr)
        return err.code
    timing = timing_from(run)
    _warn_timing(args, run)
    obj = _report(args, run, controller, label, {"passive": m_ref, label: m_bus},
                  results["random-road"][label]["change_pct"], timing, files)
    if args.json:
        sys.stdout.write(to_json(obj) + "\n")
    else:
        plant = obj["plant"]
        parts = [format_comparison(results, "rms"), format_change_table(results, label, "ma"),
                 format_timing(timing), format_summary(run.audit.summary),
                 f"Plant node: actuation {plant['actuation']}, saturated at application "
                 f"{plant['commands_saturated_at_application']}, states clipped "
                 f"{plant['states_clipped']}"
                 + (f"; at the true damper velocity: "
                    f"{run.node.summary['audit'].get('non_passive_active', 0)} commands active, "
                    f"{run.node.summary['audit'].get('non_passive_outside_region', 0)} outside "
                    f"the region (saturated by the damper)" if args.estimator == "kalman"
                    else ""),
                 f"Saved {len(files)} files into {out} (bus log: {files[0]})"]
        sys.stdout.write("\n\n".join(parts) + "\n")
    sys.stdout.flush()
    return 0 if obj["ok"] else 1


def _setup(args: argparse.Namespace) -> tuple[Any, str, Any, Any]:
    """(params, controller, road, node config) from the arguments; _Fail 2 on bad input."""
    from hil.offline import PLANT_DT
    from hil.plant_node import NodeConfig, NodeConfigError
    from plant.params import ParamsError, load_params
    from plant.scenarios import build_scenario

    try:
        params = load_params(args.params)
        controller, note = _resolve_controller(args.controller)
        exc = build_scenario("random-road", params, PLANT_DT, duration=args.duration,
                             t_start=args.settle, seed=args.seed)
        # realtime: after each state the plant node waits up to 3 ms for its answer before
        # integrating on (as the soak's plant): it hands the shared GIL to the daemon's loop
        # instead of holding it through the integration while the state waits for pick-up
        node_cfg = NodeConfig(clock=args.clock,
                              command_timeout_cycles=args.command_timeout_cycles,
                              answer_wait=ANSWER_WAIT_S if args.clock == "realtime" else None,
                              outputs="sensors" if args.estimator == "kalman" else "state",
                              sensor_seed=args.seed)
    except (ParamsError, ValueError, NodeConfigError) as err:
        raise _Fail(2, f"error: {err}") from err
    if note:
        print(f"truck-hil demo: {note}", file=sys.stderr)
    return params, controller, exc, node_cfg


def _run(args: argparse.Namespace, params: Any, exc: Any, controller: str,
         node_cfg: Any) -> Any:
    """The rig on the bus (hil.rig.run_rig); _Fail 3 on a bus error, 4 on a solver error."""
    from dbc.bus import BusConfigError

    channel = args.channel
    print(f"truck-hil demo: {controller} on {args.interface}:{channel or '(private virtual)'}, "
          f"{args.clock}, {args.settle:g} s settling + {args.duration:g} s random road ...",
          file=sys.stderr, flush=True)
    try:
        overrides = ({"estimation": {"estimator": "kalman"}} if args.estimator == "kalman"
                     else None)
        return run_rig(params, exc, interface=args.interface, channel=channel,
                       controller=controller, clock=args.clock, node_config=node_cfg,
                       params_path=args.params, realtime=not args.no_rt,
                       daemon_overrides=overrides)
    except BusConfigError as err:
        raise _Fail(3, f"bus error: {err}") from err
    except Exception as err:  # noqa: BLE001 - the solver process is the usual culprit
        from controller.daemon.worker import WorkerError

        if isinstance(err, WorkerError):
            raise _Fail(4, f"solver error: controller {controller!r}: {err}") from err
        raise


def _save_files(args: argparse.Namespace, run: Any, params: Any, trajs: dict[str, Any],
                out: Path) -> list[str]:
    """The bus log, the report's and the audit's plots into ``out``; _Fail 2 when it cannot."""
    from dbc.logs import write_messages
    from hil.audit import save_audit_plots
    from hil.report import save_plots
    from plant.damper_region import PassivityRegion

    channel = args.channel
    files: list[str] = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        log_path = out / "demo.log"
        write_messages(log_path, run.messages,
                       channel=channel if args.interface != "virtual" and channel else "vcan0")
        files.append(str(log_path))
        files += [str(p) for p in save_plots(trajs, out, "random-road")]
        files += [str(p) for p in save_audit_plots(
            run.audit.records, PassivityRegion.from_params(params.dampers), out)]
    except OSError as err:
        raise _Fail(2, f"error: cannot write into --out {out}: {err}") from err
    return files


def _warn_timing(args: argparse.Namespace, run: Any) -> None:
    """Say on stderr when SCHED_FIFO was refused or the plant node did not keep real time."""
    rt = run.extra["realtime"]
    if rt["asked"] and not (rt["plant_sched_fifo"] and rt["daemon_sched_fifo"]):
        print("truck-hil demo: SCHED_FIFO was not permitted (needs root, CAP_SYS_NICE or an "
              f"RLIMIT_RTPRIO, e.g. `ulimit -r {PLANT_PRIORITY}`): plant and daemon ran at normal "
              "priority, so other load on this machine shows in their timing", file=sys.stderr)
    overruns = run.node.summary.get("overruns") or 0
    if args.clock == "realtime" and overruns > 0.05 * max(run.node.states_sent, 1):
        print(f"truck-hil demo: warning: the plant node was late on {overruns} of "
              f"{run.node.states_sent} cycles: this machine did not keep real time for plant, "
              "daemon and recorder in one process (the audit shows the consequences); "
              "--clock lockstep runs the same loop in simulated time", file=sys.stderr)


def _report(args: argparse.Namespace, run: Any, controller: str, label: str,
            metrics: dict[str, Any], change: dict[str, Any], timing: dict[str, Any],
            files: list[str]) -> dict[str, Any]:
    """The demo's JSON object (module docstring)."""
    plant = {k: v for k, v in run.node.summary.items() if k != "audit"}
    plant["audit_ok"] = run.node.summary["audit"]["ok"]
    return {
        "scenario": "random-road", "controller": controller, "interface": args.interface,
        "channel": run.extra["channel"], "clock": args.clock, "settle_s": args.settle,
        "duration_s": args.duration,
        "label": label, "metrics": metrics,
        "change_pct": {label: change},
        "timing": timing, "realtime": run.extra["realtime"], "audit": run.audit.summary,
        "plant": plant,
        "daemon": run.daemon, "daemon_skipped_states": len(run.extra["daemon_skips"]),
        "daemon_skipped_unanswered": unanswered_skips(run.extra["daemon_skips"]),
        "estimator": args.estimator,
        "ok": demo_ok(run.audit.summary, unanswered_skips(run.extra["daemon_skips"]),
                      run.node.summary["audit"] if args.estimator == "kalman" else None),
        "files": files,
    }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--interface", default="virtual",
                   help="python-can interface (default: virtual, in-process); socketcan for vcan0")
    p.add_argument("--channel", default=None,
                   help="bus channel (default: a private virtual channel; vcan0 for socketcan)")
    p.add_argument("--controller", default=None,
                   help=f"controller of the daemon (default {DEFAULT_CONTROLLER}, or passive "
                        "where it is not registered)")
    p.add_argument("--params", metavar="FILE", help="truck parameter YAML (default: loaded)")
    p.add_argument("--duration", type=float, default=DEMO_DURATION,
                   help=f"seconds of random road after the settling (default {DEMO_DURATION:g})")
    p.add_argument("--settle", type=float, default=DEMO_SETTLE,
                   help=f"seconds of flat road first (default {DEMO_SETTLE:g})")
    p.add_argument("--seed", type=int, default=0, help="random-road seed (default 0)")
    p.add_argument("--clock", choices=CLOCKS, default="realtime",
                   help="plant clock (default realtime)")
    p.add_argument("--command-timeout-cycles", type=int, default=2,
                   help="damper ECU command timeout in cycles (default 2)")
    p.add_argument("--no-rt", action="store_true",
                   help="realtime clock: run plant and daemon at normal priority (default: "
                        "SCHED_FIFO where permitted, plant 60 > daemon loop 50 > solver 49)")
    p.add_argument("--out", default="out/demo", help="output directory (default ./out/demo)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--estimator", choices=("none", "kalman"), default="none",
                   help="none: the plant sends the 22 model states (default); kalman: the "
                        "plant sends a production sensor set's frames (plant/params/"
                        "sensors.yaml, noise from --seed) and the daemon estimates the state "
                        "(docs/estimation.md); the passivity verdict is then the plant's, "
                        "at the true damper velocity")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="closed loop: plant emulator + controller daemon on a bus",
                       description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=lambda a: _guard(a))


def _guard(args: argparse.Namespace) -> int:
    if args.interface == "socketcan" and args.channel is None:
        args.channel = "vcan0"
    return _demo(args)



