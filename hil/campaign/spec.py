"""Campaign specs: a YAML file of axes (or an explicit run list), validated before any run.

Layout (docs/campaign.md has the full table)::

    name: my-study                     # optional, default: the file's stem
    controllers: [mpc, {name: skyhook, options: {c_sky: 45000}},
                  {name: mpc, label: mpc-q6, options: {preset: thesis},
                   weights: [{cab_z_acc: 6.1}, {cab_z_acc: 10.1}]}]     # or: all
    scenarios: [random-road]           # load cases (plant.scenarios.SCENARIOS)
    seeds: 0-9                         # int, list of ints, or "A-B"
    road_classes: [B]                  # ISO 8608 (random-road only)
    speeds: [70]                       # km/h
    durations: [null]                  # s after the 5 s settling; null = the load case's own
    params: [null, plant/params/tractor_semitrailer_unloaded.yaml]   # null = loaded truck
    design_params: [null]              # the controllers' design model (null = their default)
    estimators: [none, kalman]         # the state the controllers see: none = the plant's true
                                       # 22 states, kalman = controller/estimation's estimate
                                       # from the sensors (sensor seed = road seed); default none
    report: {metrics: [az_w_rms, ax_w_rms, tire_force_rms], plots: true}

or ``runs: [{controller: ..., scenario: ..., seed: ..., ...}, ...]`` instead of the axes. Every
run gets its passive reference (the passive truck on the same road, seed and parameters), so
comparisons are paired. Errors raise SpecError naming the key (``controllers[2].options.rho``).
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Collection
from dataclasses import dataclass, field, fields
from itertools import product
from pathlib import Path
from typing import Any

from plant.params.yaml_file import read_yaml

PASSIVE = "passive"
MPC_FAMILY = ("mpc", "mpc-osqp", "mpc-c", "mpc-daqp", "mpc-daqp-c", "mpc-oracle",
              "mpc-preview", "mpc-preview-wheelbase", "mpc-preview-c")
# The preset an MPC's weight overrides start from when the spec names none (the factory's own).
MPC_DEFAULT_PRESET = {"mpc-oracle": "preview", "mpc-preview": "preview-sensor",
                      "mpc-preview-wheelbase": "preview", "mpc-preview-c": "preview-sensor"}
# Options each registry factory reads from a design_params dict (controller/registry.py and the
# factories it calls), with their YAML types; a key not listed here would be ignored silently
# by the factory, so the spec refuses it.
_NUM = (int, float)
CONTROLLER_OPTIONS: dict[str, dict[str, tuple[type, ...]]] = {
    "passive": {},
    "constant": {"force": (int, float, list)},
    "skyhook": {"c_sky": _NUM, "c_p": _NUM},
    "groundhook": {"c_gnd": _NUM, "c_p": _NUM},
    "hybrid": {"gain": _NUM, "alpha": _NUM, "c_p": _NUM},
    "clipped-lq": {"rho": _NUM, "cab_z_acc": _NUM, "damper_lag": (bool,)},
    "sh-add": {"alpha": _NUM, "c_high": _NUM, "acc_source": (str,)},
    "active-lq": {"rho": _NUM, "cab_z_acc": _NUM, "damper_lag": (bool,)},
    "mpc": {"preset": (str,), "time_budget_s": _NUM},
    "mpc-osqp": {"preset": (str,), "time_budget_s": _NUM},
    "mpc-c": {"preset": (str,), "time_budget_s": _NUM},
    "mpc-daqp-c": {"preset": (str,)},
    **{name: {"preset": (str,), "time_budget_s": _NUM}
       for name in ("mpc-daqp", "mpc-oracle", "mpc-preview-wheelbase")},
    "mpc-preview": {"preset": (str,), "time_budget_s": _NUM, "road_estimate": (str,)},
    "mpc-preview-c": {"preset": (str,), "road_estimate": (str,)},
}
TOP_KEYS = ("name", "controllers", "scenarios", "seeds", "road_classes", "speeds", "durations",
            "params", "design_params", "estimators", "runs", "report")
AXIS_KEYS = ("controllers", "scenarios", "seeds", "road_classes", "speeds", "durations",
             "params", "design_params", "estimators")
RUN_KEYS = ("controller", "scenario", "seed", "road_class", "speed", "duration", "params",
            "design_params", "estimator")
ESTIMATORS = ("none", "kalman")
CONTROLLER_KEYS = ("name", "label", "options", "weights")
REPORT_KEYS = ("metrics", "plots")
DEFAULT_REPORT_METRICS = ("az_w_rms", "ax_w_rms", "ay_w_rms", "tire_force_rms")


class SpecError(ValueError):
    """A bad campaign spec; the message names the key."""


@dataclass(frozen=True)
class ControllerVariant:
    """One controller setting: registry name, options dict, MPC weight overrides, label."""

    name: str
    label: str
    options: dict[str, Any] = field(default_factory=dict)
    weights: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class ParamsFile:
    """A truck parameter file as the spec names it, its text and its SHA-256 (None: default)."""

    name: str | None  # as written in the spec (None = the loaded truck of plant/params)
    text: str | None
    sha256: str


@dataclass(frozen=True)
class RunSpec:
    """One simulation: every input of the run (picklable, sent to the Dask worker as is).

    seed and road_class are None for load cases that do not use them (all but random-road).
    speed in km/h; duration in s after the 5 s settling (None: the load case's own).
    estimator: 'none' (the controller sees the true state) or 'kalman' (the estimate,
    controller/estimation/source.py, sensor seed = the road seed or 0).
    sensor_seed: the estimator's sensor-noise seed when it is not the road's (plain ``truck-hil
    evaluate --seed N`` seeds the sensors of every load case with N); None: the road seed or 0.
    """

    controller: ControllerVariant
    scenario: str
    seed: int | None
    road_class: str | None
    speed: float
    duration: float | None
    params: ParamsFile
    design_params: ParamsFile
    estimator: str = "none"
    sensor_seed: int | None = None

    @property
    def is_reference(self) -> bool:
        return self.controller.name == PASSIVE

    def inputs(self) -> dict[str, Any]:
        """The inputs that determine the result (the label and file names do not; the
        estimator only when it is not 'none' and the sensor seed only when given, so the keys of
        runs without them stay as they were)."""
        ref = self.is_reference
        est: dict[str, Any] = ({} if ref or self.estimator == "none"
                               else {"estimator": self.estimator})
        if not ref and self.sensor_seed is not None:
            est["sensor_seed"] = self.sensor_seed
        return {**est, "controller": self.controller.name,
                "options": {} if ref else self.controller.options,
                "weights": {} if ref else self.controller.weights,
                "scenario": self.scenario, "seed": self.seed, "road_class": self.road_class,
                "speed_kmh": self.speed, "duration": self.duration,
                "params_sha256": self.params.sha256,
                "design_params_sha256": None if ref else self.design_params.sha256}

    @property
    def key(self) -> str:
        """Hash of the run's inputs (16 hex digits): the resume key."""
        text = json.dumps(self.inputs(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def reference(self) -> RunSpec:
        """The passive reference of this run: the passive truck on the same road and truck."""
        return RunSpec(ControllerVariant(PASSIVE, PASSIVE), self.scenario, self.seed,
                       self.road_class, self.speed, self.duration, self.params, DEFAULT_FILE)


@dataclass(frozen=True)
class Report:
    """What the summary reports: metric keys (evaluate --json keys) and whether to plot."""

    metrics: tuple[str, ...] = DEFAULT_REPORT_METRICS
    plots: bool = True


@dataclass(frozen=True)
class Campaign:
    """A validated spec: its name, the runs (references included, each once) and the report."""

    name: str
    runs: tuple[RunSpec, ...]
    report: Report

    def by_key(self) -> dict[str, RunSpec]:
        return {r.key: r for r in self.runs}


def _sha(text: str | None) -> str:
    return hashlib.sha256((text or "").encode()).hexdigest() if text is not None else "default"


DEFAULT_FILE = ParamsFile(None, None, "default")


_TYPE_NAMES = {bool: "true/false", int: "int", float: "number", list: "list", str: "string"}


def _type_name(types: tuple[type, ...]) -> str:
    names = [_TYPE_NAMES.get(t, t.__name__) for t in types if not (t is int and float in types)]
    return " or ".join(names)


def _check_type(value: Any, types: tuple[type, ...], where: str) -> None:
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok:
        raise SpecError(f"{where}: expected {_type_name(types)}, got {value!r}")
    if isinstance(value, float) and not math.isfinite(value):
        raise SpecError(f"{where}: must be finite, got {value!r}")


def _as_list(value: Any, where: str) -> list[Any]:
    return value if isinstance(value, list) else [value]


def _non_empty_str(value: Any, where: str) -> str:
    """``value`` if it is a non-empty string, else SpecError at ``where``."""
    if not isinstance(value, str) or not value:
        raise SpecError(f"{where}: expected a non-empty string, got {value!r}")
    return value


def _options(value: Any, where: str) -> dict[str, Any]:
    """An 'options' field: a mapping (missing or empty: {}), else SpecError at ``where``."""
    options = value or {}
    if not isinstance(options, dict):
        raise SpecError(f"{where}: expected a mapping, got {options!r}")
    return options


def _names(value: Any, where: str, valid: Collection[str], what: str) -> list[str]:
    """A name or list of names, each one of ``valid`` (SpecError names ``what``, e.g. 'load
    case', at the first unknown one)."""
    out = []
    for i, s in enumerate(_as_list(value, where)):
        if s not in valid:
            raise SpecError(f"{where}[{i}]: unknown {what} {s!r} (valid: {', '.join(valid)})")
        out.append(s)
    return out


def _known() -> tuple[str, ...]:
    from controller.registry import CONTROLLERS

    return tuple(CONTROLLERS)


def _weights_fields() -> dict[str, Any]:
    from controller.mpc.settings import Weights

    return {f.name: f for f in fields(Weights)}


def _floats(d: dict[str, Any]) -> dict[str, Any]:
    """Numbers as floats (so 45000 and 45000.0 give the same run key); bools, strings kept."""
    def num(v: Any) -> Any:
        if isinstance(v, list):
            return [num(x) for x in v]
        return float(v) if isinstance(v, int) and not isinstance(v, bool) else v
    return {k: num(v) for k, v in d.items()}


def _controller(value: Any, where: str) -> list[ControllerVariant]:
    """One entry of ``controllers`` -> its variants (one per weight set, or one)."""
    known = _known()
    if isinstance(value, str):
        value = {"name": value}
    if not isinstance(value, dict):
        raise SpecError(f"{where}: expected a controller name or mapping, got {value!r}")
    for k in value:
        if k not in CONTROLLER_KEYS:
            raise SpecError(f"{where}.{k}: unknown key (valid: {', '.join(CONTROLLER_KEYS)})")
    name = value.get("name")
    if not isinstance(name, str):
        raise SpecError(f"{where}.name: expected a controller name, got {name!r}")
    if name not in known:
        raise SpecError(f"{where}.name: unknown controller {name!r} (valid: all, "
                        f"{', '.join(known)})")
    label = _non_empty_str(value.get("label", name), f"{where}.label")
    options = _options(value.get("options"), f"{where}.options")
    allowed = CONTROLLER_OPTIONS.get(name, {})
    for k, v in options.items():
        if k not in allowed:
            raise SpecError(f"{where}.options.{k}: unknown option for {name} (valid: "
                            f"{', '.join(allowed) or 'none'})")
        _check_type(v, allowed[k], f"{where}.options.{k}")
        if isinstance(v, list):  # constant's force: 4 values, one a damper
            if len(v) != 4:
                raise SpecError(f"{where}.options.{k}: expected 4 numbers, got {v!r}")
            for j, x in enumerate(v):
                _check_type(x, _NUM, f"{where}.options.{k}[{j}]")
    if "preset" in options:
        from controller.mpc.settings import PRESETS

        if options["preset"] not in PRESETS:
            raise SpecError(f"{where}.options.preset: must be one of {', '.join(PRESETS)}, "
                            f"got {options['preset']!r}")
    sets = value.get("weights")
    if sets is None:
        return [ControllerVariant(name, label, _floats(options))]
    if name not in MPC_FAMILY:
        raise SpecError(f"{where}.weights: weight overrides apply to {', '.join(MPC_FAMILY)} "
                        f"only, not {name}")
    wfields = _weights_fields()
    out = []
    for i, ws in enumerate(_as_list(sets, f"{where}.weights")):
        w_where = f"{where}.weights[{i}]"
        if not isinstance(ws, dict) or not ws:
            raise SpecError(f"{w_where}: expected a mapping of MPC weights, got {ws!r}")
        for k, v in ws.items():
            if k not in wfields:
                raise SpecError(f"{w_where}.{k}: unknown MPC weight (valid: "
                                f"{', '.join(wfields)})")
            if k == "tire":
                if not (isinstance(v, list) and len(v) == 4):
                    raise SpecError(f"{w_where}.tire: expected 4 numbers, got {v!r}")
                for j, x in enumerate(v):
                    _check_type(x, _NUM, f"{w_where}.tire[{j}]")
            else:
                _check_type(v, _NUM, f"{w_where}.{k}")
        tag = ",".join(f"{k}={v}" for k, v in ws.items())
        out.append(ControllerVariant(name, f"{label}[{tag}]", _floats(options), _floats(ws)))
    return out


def _controllers(value: Any, where: str = "controllers") -> list[ControllerVariant]:
    if value == "all":
        value = list(_known())
    if not isinstance(value, list) or not value:
        raise SpecError(f"{where}: expected 'all' or a non-empty list, got {value!r}")
    out: list[ControllerVariant] = []
    for i, entry in enumerate(value):
        out.extend(_controller(entry, f"{where}[{i}]"))
    return out


def parse_seeds(value: Any, where: str = "seeds") -> list[int]:
    """Seeds from an int, a list of ints or a range 'A-B' (inclusive)."""
    if isinstance(value, str):
        m = re.fullmatch(r"\s*(\d+)\s*-\s*(\d+)\s*", value)
        if not m or int(m.group(1)) > int(m.group(2)):
            raise SpecError(f"{where}: expected an int, a list of ints or 'A-B', got {value!r}")
        return list(range(int(m.group(1)), int(m.group(2)) + 1))
    seeds = _as_list(value, where)
    for i, s in enumerate(seeds):
        if isinstance(s, bool) or not isinstance(s, int) or s < 0:
            raise SpecError(f"{where}[{i}]: expected an int >= 0, got {s!r}")
    if not seeds:
        raise SpecError(f"{where}: empty")
    return list(dict.fromkeys(seeds))


def _scenarios(value: Any, where: str) -> list[str]:
    from plant.scenarios import SCENARIOS

    return _names(value, where, SCENARIOS, "load case")


def _road_classes(value: Any, where: str) -> list[str]:
    from plant.road import ROAD_CLASSES

    out = []
    for i, c in enumerate(_as_list(value, where)):
        if not isinstance(c, str) or c.upper() not in ROAD_CLASSES:
            raise SpecError(f"{where}[{i}]: unknown ISO 8608 class {c!r} (valid: "
                            f"{', '.join(ROAD_CLASSES)})")
        out.append(c.upper())
    return out


def _numbers(value: Any, where: str, *, allow_none: bool, positive: bool) -> list[Any]:
    out: list[float | None] = []
    for i, v in enumerate(_as_list(value, where)):
        if v is None and allow_none:
            out.append(None)
            continue
        _check_type(v, _NUM, f"{where}[{i}]")
        if positive and not v > 0:
            raise SpecError(f"{where}[{i}]: must be > 0, got {v!r}")
        out.append(float(v))
    return out


def _params_file(value: Any, where: str, base: Path | None) -> ParamsFile:
    """Resolve a parameter file (relative to the working directory, then the spec's folder,
    then the shipped plant/params/), read and validate it."""
    from plant.params import load_params
    from plant.params.loader import ParamsError

    if value is None:
        return DEFAULT_FILE
    if not isinstance(value, str) or not value:
        raise SpecError(f"{where}: expected a parameter file path or null, got {value!r}")
    import plant.params as pp

    candidates = [Path(value)]
    if base is not None:
        candidates.append(base / value)
    candidates.append(Path(pp.__file__).parent / Path(value).name)
    path = next((c for c in candidates if c.is_file()), None)
    if path is None:
        raise SpecError(f"{where}: parameter file {value!r} not found")
    try:
        load_params(path)
    except ParamsError as exc:
        raise SpecError(f"{where}: {exc}") from exc
    text = path.read_text()
    return ParamsFile(value, text, _sha(text))


def _params_list(value: Any, where: str, base: Path | None) -> list[ParamsFile]:
    return [_params_file(v, f"{where}[{i}]", base) for i, v in enumerate(_as_list(value, where))]


def _estimators(value: Any, where: str) -> list[str]:
    return _names(value, where, ESTIMATORS, "estimator")


def _run(controller: ControllerVariant, scenario: str, seed: int, road_class: str, speed: float,
         duration: float | None, params: ParamsFile, design: ParamsFile, estimator: str,
         where: str) -> RunSpec:
    random = scenario == "random-road"
    if controller.name == PASSIVE:
        design = DEFAULT_FILE
        estimator = "none"  # the passive truck reads no state
    elif design.text is not None and controller.options and controller.name not in MPC_FAMILY:
        raise SpecError(f"{where}: {controller.name} takes either options or a design_params "
                        f"file (controller/baselines), not both")
    return RunSpec(controller, scenario, seed if random else None,
                   road_class if random else None, speed, duration, params, design, estimator)


def _report(value: Any) -> Report:
    from hil.campaign.table import METRIC_BASE_KEYS

    if value is None:
        return Report()
    if not isinstance(value, dict):
        raise SpecError(f"report: expected a mapping, got {value!r}")
    for k in value:
        if k not in REPORT_KEYS:
            raise SpecError(f"report.{k}: unknown key (valid: {', '.join(REPORT_KEYS)})")
    metrics = value.get("metrics", list(DEFAULT_REPORT_METRICS))
    if not isinstance(metrics, list) or not metrics:
        raise SpecError(f"report.metrics: expected a non-empty list, got {metrics!r}")
    for i, m in enumerate(metrics):
        if m not in METRIC_BASE_KEYS:
            raise SpecError(f"report.metrics[{i}]: unknown metric {m!r} (valid: "
                            f"{', '.join(METRIC_BASE_KEYS)})")
    plots = value.get("plots", True)
    _check_type(plots, (bool,), "report.plots")
    return Report(tuple(metrics), bool(plots))


def campaign_from_dict(raw: Any, name: str = "campaign", base: Path | None = None) -> Campaign:
    """Validate a parsed spec and expand it into runs (references first, each run once)."""
    if not isinstance(raw, dict):
        raise SpecError(f"the spec must be a mapping of keys, got {type(raw).__name__}")
    for k in raw:
        if k not in TOP_KEYS:
            raise SpecError(f"{k}: unknown key (valid: {', '.join(TOP_KEYS)})")
    cname = _non_empty_str(raw.get("name", name), "name")
    report = _report(raw.get("report"))
    runs: list[RunSpec] = []
    if "runs" in raw:
        mixed = [k for k in AXIS_KEYS if k in raw]
        if mixed:
            raise SpecError(f"{mixed[0]}: give either the axes or an explicit 'runs' list")
        if not isinstance(raw["runs"], list) or not raw["runs"]:
            raise SpecError(f"runs: expected a non-empty list, got {raw['runs']!r}")
        for i, r in enumerate(raw["runs"]):
            where = f"runs[{i}]"
            if not isinstance(r, dict):
                raise SpecError(f"{where}: expected a mapping, got {r!r}")
            for k in r:
                if k not in RUN_KEYS:
                    raise SpecError(f"{where}.{k}: unknown key (valid: {', '.join(RUN_KEYS)})")
            if "controller" not in r:
                raise SpecError(f"{where}.controller: missing")
            ctrls = _controller(r["controller"], f"{where}.controller")
            scen = _scenarios(r.get("scenario", "random-road"), f"{where}.scenario")
            seed = parse_seeds(r.get("seed", 0), f"{where}.seed")
            rc = _road_classes(r.get("road_class", "B"), f"{where}.road_class")
            sp = _numbers(r.get("speed", 70.0), f"{where}.speed", allow_none=False,
                          positive=True)
            du = _numbers(r.get("duration"), f"{where}.duration", allow_none=True,
                          positive=True)
            pf = _params_list(r.get("params"), f"{where}.params", base)
            dp = _params_list(r.get("design_params"), f"{where}.design_params", base)
            es = _estimators(r.get("estimator", "none"), f"{where}.estimator")
            for axes in product(ctrls, scen, seed, rc, sp, du, pf, dp, es):
                runs.append(_run(*axes, where=where))
    else:
        if "controllers" not in raw:
            raise SpecError("controllers: missing (or give an explicit 'runs' list)")
        ctrls = _controllers(raw["controllers"])
        scen = _scenarios(raw.get("scenarios", ["random-road"]), "scenarios")
        seeds = parse_seeds(raw.get("seeds", 0))
        rcs = _road_classes(raw.get("road_classes", ["B"]), "road_classes")
        sps = _numbers(raw.get("speeds", [70.0]), "speeds", allow_none=False, positive=True)
        dus = _numbers(raw.get("durations", [None]), "durations", allow_none=True, positive=True)
        pfs = _params_list(raw.get("params", [None]), "params", base)
        dps = _params_list(raw.get("design_params", [None]), "design_params", base)
        ests = _estimators(raw.get("estimators", ["none"]), "estimators")
        for axes in product(ctrls, scen, seeds, rcs, sps, dus, pfs, dps, ests):
            runs.append(_run(*axes, where="controllers"))
    ordered: dict[str, RunSpec] = {}
    for r in runs:  # references first (the cheapest runs), then the rest in spec order
        ordered.setdefault(r.reference().key, r.reference())
    for r in runs:
        ordered.setdefault(r.key, r)
    return Campaign(cname, tuple(ordered.values()), report)


def load_campaign(path: str | Path) -> Campaign:
    """Read and validate a spec file (SpecError on any problem, naming the key)."""
    p = Path(path)
    return campaign_from_dict(read_yaml(p, SpecError), p.stem, p.parent)
