"""Daemon configuration: a YAML file of sections, strictly validated at start-up.

Every key, its type, default and meaning is in controller/controller.example.yaml and
docs/daemon.md. An unknown key, a wrong type or a bad value raises :class:`ConfigError` naming
the file and the dotted key; the daemon then exits with code 2.
"""

from __future__ import annotations

import ipaddress
import math
import textwrap
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from dbc.sequence import ALIAS_CYCLES
from dbc.timing import ACTUATION_DELAY, CYCLE, DEADLINE
from plant.params.yaml_file import read_yaml

# Controllers whose solve either releases the GIL (mpc-c, mpc-daqp-c: one ctypes call into the
# generated C solver) or is a few numpy operations on 4-vectors: they may run in a solver thread
# of the daemon (controller.executor thread / auto), where a hung solve cannot hold up the timing
# path.
THREAD_SAFE_CONTROLLERS = frozenset({"mpc-c", "mpc-daqp-c", "passive", "constant"})
# Controllers whose command is a fixed, bounded handful of numpy operations on 4-vectors (no
# iteration, no solver): they may run inline in the loop thread (controller.executor inline),
# where nothing can hang that would not stop the loop itself anyway.
INLINE_CONTROLLERS = frozenset({"passive", "constant"})


class ConfigError(ValueError):
    """Invalid daemon configuration (message names the key and the value)."""


def _f(default: Any, *, kind: str, lo: float | None = None, hi: float | None = None,
       choices: tuple | None = None, nullable: bool = False, doc: str = "") -> Any:
    meta = {"kind": kind, "lo": lo, "hi": hi, "choices": choices, "nullable": nullable,
            "doc": doc}
    if isinstance(default, (list, tuple)):
        frozen = tuple(default)
        return field(default_factory=lambda: frozen, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class BusConfig:
    """Section ``bus``: the CAN bus (each field's ``doc`` says what it is)."""

    interface: str = _f("socketcan", kind="str", doc="python-can interface (socketcan, "
                        "virtual, pcan, kvaser, ...); never udp_multicast")
    channel: str = _f("vcan0", kind="str", doc="interface channel (vcan0, can0, PCAN_USBBUS1)")
    bitrate: int | None = _f(None, kind="int", lo=10_000, hi=1_000_000, nullable=True,
                             doc="bit/s for hardware interfaces; null for vcan/virtual")
    fd: bool = _f(False, kind="bool", doc="open the bus in CAN FD mode")
    backend: str = _f("raw", kind="str", choices=("raw", "python-can"),
                      doc="socketcan back end: raw = one raw AF_CAN socket with python-can's "
                          "bus API (dbc/rawcan.py, few syscalls per frame), python-can = "
                          "python-can's SocketcanBus; other interfaces always use python-can")
    dbc: str | None = _f(None, kind="str", nullable=True, doc="DBC file (null: the project's)")
    filter_pgns: bool = _f(False, kind="bool",
                           doc="receive only the TruckState PGNs and the DamperCommand PGN (any "
                               "source: foreign-sender check) via python-can can_filters, in "
                               "the kernel on SocketCAN; other ids are then not even counted")


@dataclass(frozen=True)
class ControllerSection:
    """Section ``controller``: the control law and where it runs."""

    name: str = _f("mpc-daqp", kind="str",
                   doc="controller name of controller.registry (default mpc-daqp: the exact DAQP "
                       "path, chosen by measurement: docs/control.md 'DAQP path')")
    params: str | None = _f(None, kind="str", nullable=True,
                            doc="truck parameter YAML of the real truck (null: loaded truck); "
                                "gives the passivity region and the passive coefficient")
    design_params: str | None = _f(None, kind="str", nullable=True,
                                   doc="controller design parameter YAML (null: = params)")
    time_budget: float = _f(0.0025, kind="float", lo=1e-5, hi=0.1,
                            doc="s, solver budget set on anytime controllers (time_budget_s)")
    executor: str = _f("process", kind="str", choices=("process", "thread", "inline", "auto"),
                       doc="where the controller runs: process (own solver process; measured "
                           "faster here), thread (a solver thread of the daemon: only for "
                           "solves that release the GIL or are short), inline (in the loop "
                           "thread: no IPC; only " + ", ".join(sorted(INLINE_CONTROLLERS))
                       + "); auto = thread for "
                           + ", ".join(sorted(THREAD_SAFE_CONTROLLERS)) + ", else process")
    worker_start: str = _f("forkserver", kind="str", choices=("forkserver", "spawn"),
                           doc="how the solver process is started (executor process): "
                               "forkserver forks it from a server started once with the "
                               "controller's modules imported, so a restart after a solver "
                               "crash skips the imports (docs/daemon.md); spawn starts a fresh "
                               "interpreter each time")


@dataclass(frozen=True)
class TimingConfig:
    """Section ``timing``: cycle, deadline and solver supervision (times in s)."""

    period: float = _f(CYCLE, kind="float", lo=1e-4, hi=1.0, doc="s, state period Ts")
    deadline: float = _f(DEADLINE, kind="float", lo=1e-4, hi=1.0,
                         doc="s after the state's arrival by which the command is on the bus")
    deadline_margin: float = _f(0.0005, kind="float", lo=0.0, hi=0.01,
                                doc="s before the deadline at which the fallback is sent")
    actuation_delay: float = _f(ACTUATION_DELAY, kind="float", lo=0.0, hi=1.0,
                                doc="s, tau_c: the plant applies command n at t_n + tau_c")
    worker_start_timeout: float = _f(120.0, kind="float", lo=0.1, hi=3600.0,
                                     doc="s to wait for the solver process to be ready")
    worker_restart_after: float = _f(1.0, kind="float", lo=0.01, hi=3600.0,
                                     doc="s an unanswered request may age before the solver "
                                         "process is killed and restarted")
    speculative_request: bool = _f(True, kind="bool",
                                   doc="in ACTIVE mode send a clean state to the solver before "
                                       "the plausibility and watchdog checks (overlaps them "
                                       "with the solve; the answer is dropped if they degrade)")
    max_state_age: float | None = _f(None, kind="float", lo=1e-4, hi=1.0, nullable=True,
                                     doc="s, a state older than this when the loop picks it "
                                         "up (its first frame's bus timestamp vs now) is not "
                                         "solved but skipped and counted (input fault "
                                         "stale; see answer_skipped); null = timing.deadline")
    answer_skipped: bool = _f(True, kind="bool",
                              doc="answer a skipped state (stale at pick-up or superseded by a "
                                  "newer one read with it) at once with the passive command, "
                                  "mode FALLBACK_DEADLINE_MISS, while it is younger than 13 "
                                  "periods (the 4-bit state_seq's alias window); false: leave "
                                  "it unanswered (the ECU's command timeout covers it)")
    max_outstanding: int = _f(2, kind="int", lo=1, hi=16,
                              doc="unanswered solver requests before cycles fall back "
                                  "without asking (reason worker_busy)")

    @property
    def state_age_limit(self) -> float:
        """s, the effective max_state_age (null: the deadline)."""
        return self.max_state_age if self.max_state_age is not None else self.deadline


@dataclass(frozen=True)
class WatchdogSection:
    """Section ``watchdog``: the input watchdog and modes (controller/daemon/watchdog.py)."""

    late_after: float = _f(0.0075, kind="float", lo=1e-4, hi=10.0,
                           doc="s between states after which a state is late")
    state_timeout: float = _f(0.020, kind="float", lo=1e-3, hi=10.0,
                              doc="s without a valid state -> FAILSAFE")
    recover_cycles: int = _f(20, kind="int", lo=1, hi=100_000,
                             doc="consecutive good states to leave DEGRADED")
    failsafe_period: float = _f(0.005, kind="float", lo=1e-3, hi=1.0,
                                doc="s, cadence of the fail-safe command in FAILSAFE")


@dataclass(frozen=True)
class PlausibilitySection:
    """Section ``plausibility``: checks of a decoded state beyond the DBC ranges."""

    velocity_max: float = _f(3.0, kind="float", lo=0.01, hi=100.0, doc="m/s, |damper velocity|")
    speed_max: float = _f(40.0, kind="float", lo=0.1, hi=200.0, doc="m/s, vehicle speed")
    deflection_margin: float = _f(0.02, kind="float", lo=0.0, hi=1.0,
                                  doc="m beyond the rattle space still plausible")
    consistency_tolerance: float = _f(0.01, kind="float", lo=0.0, hi=1.0,
                                      doc="m per cycle, |dy - mean(v) Ts|; 0 = off")


@dataclass(frozen=True)
class SafetySection:
    """Section ``safety``: the safety layer on every command (controller/daemon/safety.py)."""

    force_max: float | None = _f(None, kind="float", lo=1.0, hi=1e6, nullable=True,
                                 doc="N, |u| limit (null: dampers.f_max)")
    force_rate_max: float = _f(2.4e6, kind="float", lo=1.0, hi=1e12,
                               doc="N/s against the last command sent")
    passive_coefficient: float | None = _f(None, kind="float", lo=1.0, hi=1e7, nullable=True,
                                           doc="N s/m, c_pass of the passive command "
                                               "(null: dampers.failsafe_coefficient)")
    region_tolerance: float | None = _f(None, kind="float", lo=0.0, hi=1e4, nullable=True,
                                        doc="N outside the passivity region tolerated "
                                            "(null: half the DBC force resolution)")
    saturate_demand: bool = _f(False, kind="bool",
                               doc="saturate the controller's demand onto the region (Alg. 1) "
                                   "before the checks, as the damper would; false = strict: an "
                                   "out-of-region demand is rejected and replaced by passive")


@dataclass(frozen=True)
class RealtimeSection:
    """Section ``realtime``: scheduling, CPUs and garbage collection of the loop and solver."""

    sched_fifo: bool = _f(False, kind="bool", doc="run the loop at SCHED_FIFO (warn if denied)")
    priority: int = _f(50, kind="int", lo=1, hi=99, doc="SCHED_FIFO priority of the loop")
    cpu_affinity: tuple[int, ...] = _f((), kind="intlist", doc="CPUs of the loop ([] = all)")
    worker_cpu_affinity: tuple[int, ...] = _f((), kind="intlist",
                                              doc="CPUs of the solver process ([] = all)")
    gc_freeze: bool = _f(True, kind="bool", doc="gc.freeze + disable; collect between cycles")
    busy_poll: float = _f(0.0, kind="float", lo=0.0, hi=0.005,
                          doc="s; > 0: the loop polls the bus without sleeping from this long "
                              "before to this long after the next state is due, the solver "
                              "process likewise for its next request, and the loop polls "
                              "for the answer this long before sleeping (cuts the wake-up "
                              "latency of a sleeping thread, costs CPU); 0 = off")


@dataclass(frozen=True)
class ObservabilitySection:
    """Section ``observability``: status frame, Prometheus endpoint, logs, summary."""

    status_period: float = _f(0.1, kind="float", lo=0.01, hi=10.0,
                              doc="s, controller status frame cadence (10 Hz)")
    metrics_host: str = _f("127.0.0.1", kind="str", doc="Prometheus endpoint address "
                           "(loopback only)")
    metrics_port: int = _f(9108, kind="int", lo=0, hi=65535, doc="port; 0 = no endpoint")
    log_level: str = _f("info", kind="str", choices=("debug", "info", "warning", "error"),
                        doc="JSON-lines log level on stderr")
    ring_size: int = _f(131072, kind="int", lo=16, hi=10_000_000,
                        doc="cycles kept for the timing summary")
    systemd_notify: bool = _f(True, kind="bool", doc="READY=1 / WATCHDOG=1 if NOTIFY_SOCKET")
    summary_json: str | None = _f(None, kind="str", nullable=True,
                                  doc="also write the exit summary as JSON to this file")


@dataclass(frozen=True)
class EstimationSection:
    """Where the state comes from (docs/estimation.md)."""

    estimator: str = _f("none", kind="str", choices=("none", "kalman"),
                        doc="none: the plant sends the 22 design states (TruckState frames); "
                            "kalman: the truck's own sensors (sensor frames, dbc/sensors.py) "
                            "through the estimator and the sensor monitor")
    sensors: str | None = _f(None, kind="str", nullable=True,
                             doc="sensor set YAML for estimator kalman (null: "
                                 "plant/params/sensors.yaml)")
    velocity_uncertainty: float = _f(0.03, kind="float", lo=0.0, hi=1.0,
                                     doc="m/s, bound of the damper velocity estimate's error "
                                         "(estimator kalman): a damper estimated slower than "
                                         "this gets 0 N, the only force passive for either "
                                         "sign (safety check 7, docs/daemon.md)")


@dataclass(frozen=True)
class TestingSection:
    """Test-only knobs: misbehaving solvers. Never set them on a vehicle."""

    factory: str | None = _f(None, kind="str", nullable=True,
                             doc="module:function(name, params, design) building the controller")
    slow_seqs: tuple[int, ...] = _f((), kind="intlist", doc="state numbers solved slowly "
                                    "(a plan with inject_after_active)")
    slow_s: float = _f(0.006, kind="float", lo=0.0, hi=10.0, doc="s of a slow solve")
    block_seqs: tuple[int, ...] = _f((), kind="intlist", doc="state numbers that block (a plan "
                                     "with inject_after_active)")
    block_s: float = _f(0.05, kind="float", lo=0.0, hi=60.0, doc="s of a blocking solve")
    inject_after_active: int = _f(0, kind="int", lo=0, hi=1_000_000,
                                  doc="0: slow_seqs and block_seqs are the stalled states; N > "
                                      "0: they are a plan and the daemon picks the states: "
                                      "each run of consecutive numbers is one burst of "
                                      "back-to-back stalls, begun at the first state after N "
                                      "consecutive ACTIVE commands that is no earlier than "
                                      "its number (the first burst) or its distance after the "
                                      "previous burst's first state; each pick is logged "
                                      "(warning 'injection', seq64)")
    hold_gil: bool = _f(False, kind="bool", doc="stall inside C code holding the GIL")
    nan_seqs: tuple[int, ...] = _f((), kind="intlist", doc="state numbers answered with NaN")
    active_seqs: tuple[int, ...] = _f((), kind="intlist",
                                      doc="state numbers answered with an active force")
    loop_stall_seqs: tuple[int, ...] = _f((), kind="intlist",
                                          doc="state numbers after whose command the loop "
                                              "thread itself stalls (a lagging daemon)")
    loop_stall_s: float = _f(0.03, kind="float", lo=0.0, hi=10.0,
                             doc="s of a loop stall")
    lockstep_plant: bool = _f(False, kind="bool",
                              doc="the plant runs in lockstep (no newer state before this one "
                                  "is answered or timed out): timing.max_state_age may then "
                                  "exceed 14 periods minus the deadline, and the loop waits "
                                  "up to lockstep_solve_wait for its solver (no time budget) "
                                  "instead of falling back at the wall-clock deadline")
    lockstep_solve_wait: float = _f(0.5, kind="float", lo=0.001, hi=10.0,
                                    doc="s of wall time a lockstep daemon waits for its solver "
                                        "per state (testing.lockstep_plant)")
    max_cycles: int | None = _f(None, kind="int", lo=1, nullable=True,
                                doc="stop after this many answered states")
    max_seconds: float | None = _f(None, kind="float", lo=0.0, nullable=True,
                                   doc="stop after this many seconds")


@dataclass(frozen=True)
class DaemonConfig:
    """The validated configuration: one section each; ``source`` names the file (or defaults)."""

    bus: BusConfig = field(default_factory=BusConfig)
    controller: ControllerSection = field(default_factory=ControllerSection)
    timing: TimingConfig = field(default_factory=TimingConfig)
    watchdog: WatchdogSection = field(default_factory=WatchdogSection)
    plausibility: PlausibilitySection = field(default_factory=PlausibilitySection)
    safety: SafetySection = field(default_factory=SafetySection)
    realtime: RealtimeSection = field(default_factory=RealtimeSection)
    observability: ObservabilitySection = field(default_factory=ObservabilitySection)
    estimation: EstimationSection = field(default_factory=EstimationSection)
    testing: TestingSection = field(default_factory=TestingSection)
    source: str = "<defaults>"


SECTIONS: dict[str, type] = {f.name: f.default_factory for f in fields(DaemonConfig)  # type: ignore[misc]
                             if f.name != "source"}


def _value(where: str, raw: Any, meta: dict[str, Any]) -> Any:
    kind = meta["kind"]
    if raw is None:
        if meta["nullable"]:
            return None
        raise ConfigError(f"{where}: must not be null")
    if kind == "bool":
        if not isinstance(raw, bool):
            raise ConfigError(f"{where}: expected true/false, got {raw!r}")
        return raw
    if kind == "str":
        if not isinstance(raw, str) or not raw.strip():
            raise ConfigError(f"{where}: expected a non-empty string, got {raw!r}")
        if meta["choices"] and raw not in meta["choices"]:
            raise ConfigError(f"{where}: must be one of {', '.join(meta['choices'])}, "
                              f"got {raw!r}")
        return raw
    if kind == "intlist":
        if not isinstance(raw, list) or not all(isinstance(v, int) and not isinstance(v, bool)
                                                and v >= 0 for v in raw):
            raise ConfigError(f"{where}: expected a list of non-negative integers, got {raw!r}")
        return tuple(raw)
    if kind == "int":
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise ConfigError(f"{where}: expected an integer, got {raw!r}")
        value: float = raw
    else:  # float
        if isinstance(raw, str):  # YAML 1.1 reads 2.4e6 as a string
            try:
                raw = float(raw)
            except ValueError:
                raise ConfigError(f"{where}: expected a number, got {raw!r}") from None
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {raw!r}")
        value = float(raw)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {raw!r}")
    if meta["lo"] is not None and value < meta["lo"]:
        raise ConfigError(f"{where}: {raw!r} is below the minimum {meta['lo']:g}")
    if meta["hi"] is not None and value > meta["hi"]:
        raise ConfigError(f"{where}: {raw!r} is above the maximum {meta['hi']:g}")
    return value


def config_from_dict(raw: Any, source: str = "<dict>") -> DaemonConfig:
    """Validate a parsed mapping of sections and build the config.

    Args:
        raw: {section: {key: value}}; None: all defaults.
        source: where ``raw`` comes from, for the error messages (the file).

    Raises:
        ConfigError: an unknown section or key, a wrong type or value, or a failed cross-check.
    """
    if raw is None:
        raw = {}
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: top level must be a mapping of sections")
    unknown = set(raw) - set(SECTIONS)
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {', '.join(sorted(map(str, unknown)))}"
                          f" (known: {', '.join(SECTIONS)})")
    built: dict[str, Any] = {}
    for name, cls in SECTIONS.items():
        sec = raw.get(name) or {}
        if not isinstance(sec, dict):
            raise ConfigError(f"{source}: {name}: must be a mapping, got {sec!r}")
        known = {f.name: f for f in fields(cls)}
        bad = set(sec) - set(known)
        if bad:
            raise ConfigError(f"{source}: unknown key(s) "
                              f"{', '.join(f'{name}.{k}' for k in sorted(map(str, bad)))}")
        values = {k: _value(f"{source}: {name}.{k}", v, dict(known[k].metadata))
                  for k, v in sec.items()}
        built[name] = cls(**values)
    cfg = DaemonConfig(**built, source=source)
    _cross_check(cfg)
    return cfg


def _cross_check(cfg: DaemonConfig) -> None:
    s, t, w = cfg.source, cfg.timing, cfg.watchdog
    if t.deadline > t.period:
        raise ConfigError(f"{s}: timing.deadline ({t.deadline:g} s) must not exceed "
                          f"timing.period ({t.period:g} s)")
    if t.actuation_delay > 0 and t.deadline >= t.actuation_delay:
        raise ConfigError(f"{s}: timing.deadline ({t.deadline:g} s) must be less than "
                          f"timing.actuation_delay ({t.actuation_delay:g} s): the command must be "
                          f"on the bus before the plant applies it")
    if t.deadline_margin >= t.deadline:
        raise ConfigError(f"{s}: timing.deadline_margin must be less than timing.deadline")
    age = t.state_age_limit
    if age + t.deadline >= ALIAS_CYCLES * t.period and not cfg.testing.lockstep_plant:
        raise ConfigError(
            f"{s}: timing.max_state_age ({age:g} s) + timing.deadline must stay below "
            f"{ALIAS_CYCLES} periods ({ALIAS_CYCLES * t.period:g} s): an answer to an older "
            f"state could carry the 4-bit state_seq of a newer one (docs/dbc.md, sequence "
            f"numbers); only a lockstep plant (testing.lockstep_plant) makes older answers "
            f"unambiguous")
    _check_offline_only(s, cfg.controller.name)
    if cfg.estimation.estimator == "kalman":
        _check_sensors(cfg)
    if cfg.controller.executor == "inline":
        inj = [k for k in ("slow_seqs", "block_seqs", "nan_seqs", "active_seqs")
               if getattr(cfg.testing, k)] + (["hold_gil"] if cfg.testing.hold_gil else [])
        if cfg.controller.name not in INLINE_CONTROLLERS or cfg.testing.factory or inj:
            raise ConfigError(
                f"{s}: controller.executor inline runs the controller in the loop thread: only "
                f"for {sorted(INLINE_CONTROLLERS)} (bounded numpy laws), without "
                f"testing.factory or solver injections; got controller.name "
                f"{cfg.controller.name!r}" + (f", testing.{', testing.'.join(inj)}" if inj
                                              else "")
                + (", testing.factory" if cfg.testing.factory else ""))
    if cfg.testing.inject_after_active:
        from controller.daemon.injection import InjectionPlan

        try:
            InjectionPlan.from_testing(cfg.testing)
        except ValueError as exc:
            raise ConfigError(f"{s}: {exc}") from None
    if cfg.testing.hold_gil and cfg.controller.executor == "thread":
        raise ConfigError(f"{s}: testing.hold_gil needs controller.executor process: a stall "
                          f"holding the GIL in a solver thread would stop the timing path too")
    if cfg.safety.force_max is not None:
        _check_force_grid(s, cfg.safety.force_max, cfg.bus.dbc)
    if w.late_after < t.period:
        raise ConfigError(f"{s}: watchdog.late_after must be >= timing.period")
    if w.state_timeout < w.late_after:
        raise ConfigError(f"{s}: watchdog.state_timeout must be >= watchdog.late_after")
    if cfg.bus.interface == "udp_multicast":
        raise ConfigError(f"{s}: bus.interface: udp_multicast is not allowed (it leaves the "
                          f"host); use socketcan or virtual")
    try:
        ip = ipaddress.ip_address(cfg.observability.metrics_host)
    except ValueError:
        raise ConfigError(f"{s}: observability.metrics_host: not an IP address: "
                          f"{cfg.observability.metrics_host!r}") from None
    if not ip.is_loopback:
        raise ConfigError(f"{s}: observability.metrics_host must be a loopback address, got "
                          f"{cfg.observability.metrics_host!r}")


def _check_sensors(cfg: DaemonConfig) -> None:
    """estimation.sensors must load, and its frame period be the control period (one reading
    frame per cycle)."""
    from plant.params import ParamsError
    from plant.sensors.params import load_sensors

    s, t = cfg.source, cfg.timing
    try:
        sp = load_sensors(cfg.estimation.sensors)
    except ParamsError as exc:
        raise ConfigError(f"{s}: estimation.sensors: {exc}") from None
    if abs(sp.frame_period - t.period) > 1e-9:
        raise ConfigError(f"{s}: estimation.sensors {sp.source_file}: frame_period "
                          f"{sp.frame_period:g} s must equal timing.period {t.period:g} s")


def _check_offline_only(source: str, name: str) -> None:
    """controller.name must be a controller the truck can run (controller.base.offline_only,
    by name, nothing built): not an active-only one (e.g. active-lq: a force actuator that no
    damper of the truck is; the safety layer would replace its every non-passive force by the
    passive command), not a preview oracle (mpc-oracle: the true road ahead, which no sensor
    measures)."""
    from controller.registry import registered_offline_only

    reason = registered_offline_only(name)
    if reason:
        raise ConfigError(f"{source}: controller.name: {reason}")


def _check_force_grid(source: str, force_max: float, dbc_path: str | None) -> None:
    """safety.force_max must be a point of the DBC's force grid (DamperCommand.force_fl: raw =
    round((u - offset) / scale)): a force clipped to a limit between two grid points can decode
    one step above it, fail the safety layer's exact |u| <= force_max and be replaced by 0 N
    (under the damper's minimum force). A DBC that cannot be read is left to bus.dbc's check."""
    from dbc import database as dbm

    try:
        sig = dbm.load_database(dbc_path).get_message_by_name(
            dbm.COMMAND_MESSAGE).get_signal_by_name("force_fl")
        scale, offset = float(sig.scale), float(sig.offset)
    except (OSError, ValueError, KeyError):
        return
    for f in (force_max, -force_max):
        raw = (f - offset) / scale
        if abs(raw - round(raw)) > 1e-9 * max(1.0, abs(raw)):
            k = math.floor((force_max - offset) / scale)
            points = [p for p in (k * scale + offset, (k + 1) * scale + offset) if p > 0]
            decoded = round((force_max - offset) / scale) * scale + offset
            effect = ("above the limit: the safety layer would replace it by 0 N"
                      if decoded > force_max else "so the limit is not the force sent")
            raise ConfigError(
                f"{source}: safety.force_max = {force_max!r} N is not on the DBC's force grid "
                f"(DamperCommand.force_fl: {scale:g} N steps, offset {offset:g} N): a force "
                f"clipped to it decodes as {decoded:g} N, {effect}; use a grid point ("
                + " or ".join(f"{p:g}" for p in points)
                + " N) or null (the largest grid point <= dampers.f_max)")


def resolved_executor(cfg: DaemonConfig) -> str:
    """The executor ``controller.executor`` resolves to.

    auto: a solver thread only for THREAD_SAFE_CONTROLLERS, never for a test factory or a
    GIL-holding injection; inline only when asked for.

    Returns:
        'thread', 'process' or 'inline'.
    """
    e = cfg.controller.executor
    if e != "auto":
        return e
    ok = (cfg.controller.name in THREAD_SAFE_CONTROLLERS and cfg.testing.factory is None
          and not cfg.testing.hold_gil)
    return "thread" if ok else "process"


def load_config(path: str | Path | None, overrides: dict[str, dict[str, Any]] | None = None
                ) -> DaemonConfig:
    """Read and validate a YAML config.

    Args:
        path: the YAML file; None: the defaults.
        overrides: {section: {key: value}} (the command line's), winning over the file.

    Raises:
        ConfigError: naming the file and the dotted key.
    """
    raw: dict[str, Any] = {}
    source = "<defaults>"
    if path is not None:
        source = str(Path(path))
        loaded = read_yaml(path, ConfigError, "config", source=source,
                           not_mapping="top level must be a mapping of sections")
        raw = dict(loaded or {})
    for sec, vals in (overrides or {}).items():
        merged = dict(raw.get(sec) or {})
        merged.update({k: v for k, v in vals.items()})
        raw[sec] = merged
    return config_from_dict(raw, source)


def documented_keys() -> dict[str, str]:
    """Every dotted key with its doc string (used to check the example file and the docs).

    Returns:
        {"section.key": doc}.
    """
    out = {}
    for name, cls in SECTIONS.items():
        for f in fields(cls):
            out[f"{name}.{f.name}"] = f.metadata["doc"]
    return out


_SECTION_DOCS = {
    "bus": "CAN bus (opened with dbc.bus.open_bus; any python-can interface except "
           "udp_multicast)",
    "controller": "the control law, built once in the solver process",
    "timing": "cycle, deadline and solver-process supervision",
    "watchdog": "input watchdog and modes (docs/daemon.md, 'Modes')",
    "plausibility": "checks of a decoded state beyond the DBC ranges",
    "safety": "the safety layer on every command (controller/daemon/safety.py)",
    "realtime": "real-time hygiene of the loop thread",
    "observability": "status frame, Prometheus endpoint, logs, summary",
    "estimation": "where the state comes from (docs/estimation.md)",
    "testing": "TESTS ONLY: misbehaving solvers and run limits; never set on a vehicle",
}


def _yaml_value(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return "[" + ", ".join(str(x) for x in v) + "]"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def example_yaml() -> str:
    """The example config: every key with its default and documentation."""
    lines = ["# truck-hil controller daemon configuration: every key, with its default.",
             "# Generated by controller.daemon.config.example_yaml(); tests keep it in step.",
             "# Run: truck-hil controller --config controller.yaml   (or python -m controller)",
             "# Units SI (s, N, m). Unknown keys, wrong types or bad values -> exit code 2."]
    defaults = DaemonConfig()
    for name, cls in SECTIONS.items():
        lines += ["", f"{name}:  # {_SECTION_DOCS[name]}"]
        sec = getattr(defaults, name)
        for f in fields(cls):
            val = f"  {f.name}: {_yaml_value(getattr(sec, f.name))}"
            line = f"{val:<34}# {f.metadata['doc']}"
            if len(line) <= 100:
                lines.append(line)
            else:
                lines += textwrap.wrap(f.metadata["doc"], 96, initial_indent="  # ",
                                       subsequent_indent="  # ")
                lines.append(val)
    return "\n".join(lines) + "\n"
