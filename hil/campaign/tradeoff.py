"""Trade-off study: 1-D gain and weight lines of every controller family on the campaign engine.

    spec = load_tradeoff_spec("examples/tradeoff/tradeoff.yaml")
    result = run_tradeoff(spec, "docs/img", cache="out/tradeoff")

The spec (docs/tradeoff.md) is data: a road, seeds, and a list of families, each a registered
controller with base options and one or more lines (one knob, several values, the other knobs at
their base setting). Every value of every line is one controller setting of one campaign, run on
``hil.campaign.engine.run_campaign`` (a Dask LocalCluster by default; rows kept as Parquet in the
cache directory, so a second call runs only what is new). Per setting, the change of az_w RMS,
ax_w RMS and the front tyre force RMS (mean of FL and FR) against the passive truck on the same
seed, mean and 95 % CI over the seeds (``hil.campaign.stats``). Written into ``out``:
tradeoff_az_tyre.png, tradeoff_az_ax.png (hil.campaign.tradeoff_plots), tradeoff_points.json
and tradeoff_points.csv; the Pareto front (``pareto_front``) is taken over every point and the
passive truck, separately for each figure, except the points of families marked
``reference: true`` (physical bounds such as the active actuator), which are drawn beside it.

A knob is ``options.<key>`` (the registry factory's design dict, as the campaign spec checks it)
or ``weights.<field>`` (an MPC ``Weights`` override); ``scale`` multiplies each value (units:
ratio to the passive damping, Hz to rad/s), ``relative: true`` takes each value as a factor on
the preset's weight (the tyre weights are a 4-tuple). A family whose controller is not in the
registry is skipped with a message; a bad key or value raises SpecError naming it.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, TextIO

from hil.campaign.engine import project_version, run_campaign
from hil.campaign.spec import (
    MPC_FAMILY,
    PASSIVE,
    Campaign,
    Report,
    RunSpec,
    SpecError,
    _check_type,
    _non_empty_str,
    _options,
    campaign_from_dict,
    parse_seeds,
)
from hil.campaign.stats import FRONT, Interval, mean_ci95, paired_changes
from hil.campaign.table import unflatten_metrics
from plant.params.yaml_file import read_yaml

TOP_KEYS = ("name", "seeds", "road", "quick", "families")
ROAD_KEYS = ("road_class", "speed", "duration", "params")
QUICK_KEYS = ("seeds", "duration", "values")
FAMILY_KEYS = ("family", "controller", "options", "lines", "reference")
LINE_KEYS = ("knob", "values", "scale", "relative")
KNOB_KINDS = ("options", "weights")
METRICS = ("az_w_rms", "ax_w_rms", "tire_force_rms")
# The figures: (file stem, x change key, y change key, x axis label, y axis label).
FIGURES = (("tradeoff_az_tyre", FRONT, "az_w_rms", "front tyre force RMS (mean of FL, FR)",
            "az_w RMS (ISO 2631 Wk)"),
           ("tradeoff_az_ax", "ax_w_rms", "az_w_rms", "ax_w RMS (ISO 2631 Wd)",
            "az_w RMS (ISO 2631 Wk)"))
POINT_KEYS = ("az_w_rms", "ax_w_rms", FRONT)
_NUM = (int, float)


@dataclass(frozen=True)
class Line:
    """One knob of a family swept over values (value x scale, or x the preset's weight)."""

    knob: str  # "options.c_sky" or "weights.bpillar_z_wk"
    values: tuple[float, ...]
    scale: float = 1.0
    relative: bool = False

    @property
    def kind(self) -> str:
        return self.knob.split(".", 1)[0]

    @property
    def key(self) -> str:
        return self.knob.split(".", 1)[1]


@dataclass(frozen=True)
class Family:
    """A controller family: registry name, base options, its lines; ``where`` for messages.
    A reference family (a physical bound: active-lq, mpc-oracle) is drawn but left out of
    the Pareto front."""

    family: str
    controller: str
    options: dict[str, Any]
    lines: tuple[Line, ...]
    where: str
    reference: bool = False


@dataclass(frozen=True)
class Road:
    """The random road of the study (duration None: the load case's own 50 s)."""

    road_class: str = "B"
    speed: float = 70.0
    duration: float | None = None
    params: str | None = None


@dataclass(frozen=True)
class Quick:
    """What ``--quick`` runs: these seeds, this duration, at most ``values`` values a line."""

    seeds: tuple[int, ...] = (0,)
    duration: float = 10.0
    values: int = 3


@dataclass(frozen=True)
class TradeoffSpec:
    """A validated trade-off spec (base: the folder relative parameter files are found in)."""

    name: str
    seeds: tuple[int, ...]
    road: Road
    families: tuple[Family, ...]
    quick: Quick = Quick()
    base: Path | None = None


@dataclass(frozen=True)
class Setting:
    """One value of one line: its campaign controller entry and its runs, one per seed."""

    family: str
    controller: str
    knob: str
    value: float
    label: str
    options: dict[str, Any]
    weights: dict[str, Any]
    runs: tuple[RunSpec, ...]
    reference: bool = False


@dataclass(frozen=True)
class Plan:
    """The settings to run, the campaign that runs them, the families skipped (with why)."""

    settings: tuple[Setting, ...]
    campaign: Campaign
    skipped: tuple[str, ...]


@dataclass(frozen=True)
class Point:
    """A setting's mean change (%) vs passive with 95 % CI half-widths over its seeds."""

    family: str
    controller: str
    knob: str | None
    value: float | None
    label: str
    seeds: tuple[int, ...]
    change: dict[str, Interval]
    options: dict[str, Any] = field(default_factory=dict)
    weights: dict[str, Any] = field(default_factory=dict)
    reference: bool = False


@dataclass
class TradeoffResult:
    """What run_tradeoff did: the points (passive first), Pareto indices per figure, files."""

    points: list[Point]
    pareto: dict[str, list[int]]
    skipped: list[str]
    failed: list[str]
    files: list[Path]
    ran: int
    cached: int
    wall_time_s: float


# -- the spec ----------------------------------------------------------------------------------
def _mapping(value: Any, where: str, keys: Sequence[str]) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise SpecError(f"{where}: expected a mapping, got {value!r}")
    for k in value:
        if k not in keys:
            raise SpecError(f"{where}.{k}: unknown key (valid: {', '.join(keys)})")
    return value


def _number(value: Any, where: str, *, positive: bool = False) -> float:
    _check_type(value, _NUM, where)
    if positive and not value > 0:
        raise SpecError(f"{where}: must be > 0, got {value!r}")
    return float(value)


def _line(raw: Any, where: str) -> Line:
    raw = _mapping(raw, where, LINE_KEYS)
    knob = raw.get("knob")
    if not isinstance(knob, str) or "." not in knob or knob.split(".", 1)[0] not in KNOB_KINDS \
            or not knob.split(".", 1)[1]:
        raise SpecError(f"{where}.knob: expected 'options.<key>' or 'weights.<field>', "
                        f"got {knob!r}")
    values = raw.get("values")
    if not isinstance(values, list) or not values:
        raise SpecError(f"{where}.values: expected a non-empty list of numbers, got {values!r}")
    vals = tuple(_number(v, f"{where}.values[{i}]") for i, v in enumerate(values))
    if len(set(vals)) != len(vals):
        raise SpecError(f"{where}.values: repeated value in {list(vals)}")
    scale = _number(raw.get("scale", 1.0), f"{where}.scale", positive=True)
    relative = raw.get("relative", False)
    _check_type(relative, (bool,), f"{where}.relative")
    if relative and not knob.startswith("weights."):
        raise SpecError(f"{where}.relative: applies to weights.* knobs only, not {knob!r}")
    if relative and scale != 1.0:
        raise SpecError(f"{where}.scale: give either scale or relative, not both")
    return Line(knob, vals, scale, bool(relative))


def _family(raw: Any, where: str) -> Family:
    raw = _mapping(raw, where, FAMILY_KEYS)
    ctrl = raw.get("controller")
    if not isinstance(ctrl, str) or not ctrl:
        raise SpecError(f"{where}.controller: expected a controller name, got {ctrl!r}")
    if ctrl == PASSIVE:
        raise SpecError(f"{where}.controller: passive is the reference point, not a family")
    name = _non_empty_str(raw.get("family", ctrl), f"{where}.family")
    options = _options(raw.get("options"), f"{where}.options")
    lines = raw.get("lines")
    if not isinstance(lines, list) or not lines:
        raise SpecError(f"{where}.lines: expected a non-empty list, got {lines!r}")
    parsed = tuple(_line(x, f"{where}.lines[{i}]") for i, x in enumerate(lines))
    _unique([ln.knob for ln in parsed], f"{where}.lines[{{}}].knob")
    reference = raw.get("reference", False)
    _check_type(reference, (bool,), f"{where}.reference")
    return Family(name, ctrl, dict(options), parsed, where, bool(reference))


def _unique(names: Sequence[str], where: str) -> None:
    """SpecError at the first name used twice (where: a format with {} for its index)."""
    for i, n in enumerate(names):
        if n in names[:i]:
            raise SpecError(f"{where.format(i)}: {n!r} is used twice")


def tradeoff_spec_from_dict(raw: Any, name: str = "tradeoff",
                            base: Path | None = None) -> TradeoffSpec:
    """Validate a parsed trade-off spec (SpecError naming the key and value)."""
    raw = _mapping(raw, "the spec", TOP_KEYS) if raw is not None else {}
    sname = _non_empty_str(raw.get("name", name), "name")
    seeds = tuple(parse_seeds(raw.get("seeds", "0-2")))
    if not seeds:
        raise SpecError("seeds: no seed given")
    rr = _mapping(raw.get("road") or {}, "road", ROAD_KEYS)
    rc = rr.get("road_class", "B")
    if not isinstance(rc, str):
        raise SpecError(f"road.road_class: expected an ISO 8608 class, got {rc!r}")
    dur = rr.get("duration")
    params = rr.get("params")
    if params is not None and not isinstance(params, str):
        raise SpecError(f"road.params: expected a parameter file path or null, got {params!r}")
    road = Road(rc.upper(), _number(rr.get("speed", 70.0), "road.speed", positive=True),
                None if dur is None else _number(dur, "road.duration", positive=True), params)
    qr = _mapping(raw.get("quick") or {}, "quick", QUICK_KEYS)
    qv = qr.get("values", Quick.values)
    if isinstance(qv, bool) or not isinstance(qv, int) or qv < 1:
        raise SpecError(f"quick.values: expected an int >= 1, got {qv!r}")
    quick = Quick(tuple(parse_seeds(qr.get("seeds", 0), "quick.seeds")),
                  _number(qr.get("duration", Quick.duration), "quick.duration", positive=True),
                  qv)
    fams = raw.get("families")
    if not isinstance(fams, list) or not fams:
        raise SpecError(f"families: expected a non-empty list, got {fams!r}")
    families = tuple(_family(f, f"families[{i}]") for i, f in enumerate(fams))
    _unique([f.family for f in families], "families[{}].family")
    return TradeoffSpec(sname, seeds, road, families, quick, base)


def load_tradeoff_spec(path: str | Path) -> TradeoffSpec:
    """Read and validate a trade-off spec file (SpecError on any problem)."""
    p = Path(path)
    return tradeoff_spec_from_dict(read_yaml(p, SpecError), p.stem, p.parent)


def thin(values: Sequence[float], k: int) -> tuple[float, ...]:
    """At most k of the values, evenly spread, both ends kept (k = 1: the middle one)."""
    n = len(values)
    if n <= k:
        return tuple(values)
    if k == 1:
        return (values[n // 2],)
    idx = sorted({round(i * (n - 1) / (k - 1)) for i in range(k)})
    return tuple(values[i] for i in idx)


def with_overrides(spec: TradeoffSpec, *, seeds: Sequence[int] | None = None,
                   duration: float | None = None, quick: bool = False) -> TradeoffSpec:
    """The spec as the command runs it: --quick (the spec's quick block), then --seeds and
    --duration (ValueError for a duration <= 0)."""
    if quick:
        q = spec.quick
        fams = tuple(replace(f, lines=tuple(replace(ln, values=thin(ln.values, q.values))
                                            for ln in f.lines)) for f in spec.families)
        spec = replace(spec, seeds=q.seeds, road=replace(spec.road, duration=q.duration),
                       families=fams)
    if seeds is not None:
        if not seeds:
            raise SpecError("--seeds: no seed given")
        spec = replace(spec, seeds=tuple(seeds))
    if duration is not None:
        if not (math.isfinite(duration) and duration > 0):
            raise SpecError(f"--duration must be > 0 s, got {duration!r}")
        spec = replace(spec, road=replace(spec.road, duration=float(duration)))
    return spec


# -- the plan: settings -> one campaign ----------------------------------------------------------
def _registered() -> tuple[str, ...]:
    from controller.registry import CONTROLLERS

    return tuple(CONTROLLERS)


def _preset_weight(family: Family, key: str) -> Any:
    from controller.mpc.settings import PRESETS, Weights

    preset = family.options.get("preset", "tuned")
    if preset not in PRESETS:
        raise SpecError(f"{family.where}.options.preset: must be one of {', '.join(PRESETS)}, "
                        f"got {preset!r}")
    if key not in {f.name for f in fields(Weights)}:
        raise SpecError(f"{family.where}: unknown MPC weight {key!r}")
    return getattr(PRESETS[preset].weights, key)


def _as_weight(value: Any) -> Any:
    return [float(v) for v in value] if isinstance(value, tuple) else float(value)


def _knob_value(family: Family, line: Line, value: float) -> Any:
    """What the controller gets for one value of a line (a number, or 4 for the tyre weights)."""
    if not line.relative:
        return value * line.scale
    base = _preset_weight(family, line.key)
    if isinstance(base, tuple):
        return [float(b) * value for b in base]
    return float(base) * value


def _setting(spec: TradeoffSpec, family: Family, li: int, value: float) -> Setting:
    line = family.lines[li]
    where = f"{family.where}.lines[{li}] (value {value:g})"
    options = dict(family.options)
    weights: dict[str, Any] = {}
    if line.kind == "weights" and family.controller not in MPC_FAMILY:
        raise SpecError(f"{family.where}.lines[{li}].knob: weights.* knobs apply to "
                        f"{', '.join(MPC_FAMILY)} only, not {family.controller}")
    knob = _knob_value(family, line, value)
    if line.kind == "options":
        options[line.key] = knob
    elif knob != _as_weight(_preset_weight(family, line.key)):
        weights[line.key] = knob  # the preset's own value: no override, the same runs
    label = f"{family.family} {line.key}={value:g}"
    entry: dict[str, Any] = {"name": family.controller, "label": label, "options": options}
    if weights:
        entry["weights"] = [weights]
    raw = {"name": spec.name, "controllers": [entry], "scenarios": ["random-road"],
           "seeds": list(spec.seeds), "road_classes": [spec.road.road_class],
           "speeds": [spec.road.speed], "durations": [spec.road.duration],
           "params": [spec.road.params], "report": {"plots": False}}
    try:
        camp = campaign_from_dict(raw, spec.name, spec.base)
    except SpecError as exc:
        msg = str(exc).replace("controllers[0].", "").replace("controllers[0]", "controller")
        raise SpecError(f"{where}: {msg}") from exc
    runs = tuple(r for r in camp.runs if not r.is_reference)
    return Setting(family.family, family.controller, line.knob, value, label, options,
                   weights, runs, family.reference)


def plan_tradeoff(spec: TradeoffSpec) -> Plan:
    """Every setting of the registered families and the campaign of their runs (references
    first, each run once: a setting shared by two lines runs once)."""
    known = _registered()
    settings: list[Setting] = []
    skipped: list[str] = []
    for fam in spec.families:
        if fam.controller not in known:
            skipped.append(f"{fam.where}: family {fam.family!r} skipped: controller "
                           f"{fam.controller!r} is not registered (controller/registry.py "
                           f"has: {', '.join(known)})")
            continue
        for li, line in enumerate(fam.lines):
            settings.extend(_setting(spec, fam, li, v) for v in line.values)
    if not settings:
        raise SpecError("families: no family with a registered controller: "
                        + "; ".join(skipped))
    ordered: dict[str, RunSpec] = {}
    for s in settings:
        for r in s.runs:
            ordered.setdefault(r.reference().key, r.reference())
    for s in settings:
        for r in s.runs:
            ordered.setdefault(r.key, r)
    camp = Campaign(spec.name, tuple(ordered.values()), Report(METRICS, plots=False))
    return Plan(tuple(settings), camp, tuple(skipped))


# -- points and the Pareto front -------------------------------------------------------------------
def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point dominates (minimising both coordinates: at least
    as small in both and smaller in one), sorted by x then y; equal points are all kept.
    O(n log n): sort by x, keep a point when its y is below every y of a smaller x."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front: list[int] = []
    best = math.inf  # the smallest y among points of strictly smaller x
    k = 0
    while k < len(order):
        x = points[order[k]][0]
        group = []
        while k < len(order) and points[order[k]][0] == x:
            group.append(order[k])
            k += 1
        y_min = points[group[0]][1]
        if y_min < best:
            front.extend(i for i in group if points[i][1] == y_min)
            best = y_min
    return front


def _passive_point(spec: TradeoffSpec) -> Point:
    zero = Interval(0.0, None, len(spec.seeds))  # the reference itself: no interval
    return Point(PASSIVE, PASSIVE, None, None, PASSIVE, spec.seeds,
                 {k: zero for k in POINT_KEYS})


def points_from_rows(spec: TradeoffSpec, plan: Plan, rows: Sequence[dict[str, Any]]
                     ) -> tuple[list[Point], list[str]]:
    """(points, failures): the passive point, then one point per setting with at least one
    seed whose run and reference are 'ok'; failures name the settings and seeds left out."""
    by_key = {r["key"]: r for r in rows}
    points = [_passive_point(spec)]
    failed: list[str] = []
    for s in plan.settings:
        changes: list[dict[str, Any]] = []
        seeds: list[int] = []
        for run in s.runs:
            row, ref = by_key.get(run.key), by_key.get(run.reference().key)
            if row is None or ref is None or "ok" != row.get("status") \
                    or "ok" != ref.get("status"):
                why = (row or {}).get("error") or (ref or {}).get("error") or "no row"
                failed.append(f"{s.label} seed {run.seed}: {why}")
                continue
            changes.append(paired_changes(row, ref))
            seeds.append(int(run.seed or 0))
        if not changes:
            continue
        change = {k: mean_ci95([c.get(k) for c in changes]) for k in POINT_KEYS}
        points.append(Point(s.family, s.controller, s.knob, s.value, s.label, tuple(seeds),
                            change, s.options, s.weights, s.reference))
    return points, failed


def pareto_of(points: Sequence[Point]) -> dict[str, list[int]]:
    """Per figure (its file stem), the indices of the points on its Pareto front (the
    reference families left out, the passive truck in)."""
    out = {}
    for stem, xkey, ykey, _, _ in FIGURES:
        xy = [(i, p.change[xkey].mean, p.change[ykey].mean) for i, p in enumerate(points)
              if not p.reference]
        kept = [(i, x, y) for i, x, y in xy if x is not None and y is not None]
        front = pareto_front([(x, y) for _, x, y in kept])
        out[stem] = [kept[j][0] for j in front]
    return out


def passive_means(spec: TradeoffSpec, plan: Plan, rows: Sequence[dict[str, Any]]
                  ) -> dict[str, float | None]:
    """The passive truck's absolute values (mean over the seeds): az_w, ax_w (m/s^2), front
    tyre force RMS (N), the metric window (s)."""
    by_key = {r["key"]: r for r in rows if r.get("status") == "ok"}
    refs = {r.reference().key for s in plan.settings for r in s.runs}
    ms = [unflatten_metrics(by_key[k]) for k in refs if k in by_key]
    front = [0.5 * (m["tire_force_rms"][0] + m["tire_force_rms"][1]) for m in ms]
    return {"az_w_rms": mean_ci95([m["az_w_rms"] for m in ms]).mean,
            "ax_w_rms": mean_ci95([m["ax_w_rms"] for m in ms]).mean,
            FRONT: mean_ci95(front).mean, "duration": mean_ci95([m["duration"] for m in ms]).mean}


# -- files ---------------------------------------------------------------------------------------
def point_json(p: Point, fronts: dict[str, list[int]], i: int) -> dict[str, Any]:
    """One point of tradeoff_points.json."""
    return {"family": p.family, "controller": p.controller, "knob": p.knob, "value": p.value,
            "label": p.label, "options": p.options, "weights": p.weights,
            "reference": p.reference, "seeds": list(p.seeds),
            "change_pct": {k: p.change[k].mean for k in POINT_KEYS},
            "change_pct_ci95": {k: p.change[k].ci95 for k in POINT_KEYS},
            "pareto": {stem: i in idx for stem, idx in fronts.items()}}


def write_points(out: Path, spec: TradeoffSpec, points: Sequence[Point],
                 fronts: dict[str, list[int]], extra: dict[str, Any]) -> list[Path]:
    """tradeoff_points.json (metadata and every point) and tradeoff_points.csv (one row a
    point: change and CI per key, Pareto flags)."""
    data = {"name": spec.name, "version": project_version(), "scenario": "random-road",
            "road_class": spec.road.road_class, "speed_kmh": spec.road.speed,
            "duration": spec.road.duration, "params": spec.road.params,
            "seeds": list(spec.seeds), **extra,
            "points": [point_json(p, fronts, i) for i, p in enumerate(points)]}
    jpath = out / "tradeoff_points.json"
    jpath.write_text(json.dumps(data, indent=1, allow_nan=False) + "\n")
    cpath = out / "tradeoff_points.csv"
    cols = (["family", "controller", "knob", "value", "label", "reference", "n_seeds"]
            + [f"{k}{s}" for k in POINT_KEYS for s in ("_change_pct", "_ci95")]
            + [f"pareto_{stem}" for stem, *_ in FIGURES])
    with cpath.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for i, p in enumerate(points):
            w.writerow([p.family, p.controller, p.knob or "", "" if p.value is None else p.value,
                        p.label, int(p.reference), len(p.seeds)]
                       + [_fmt(v) for k in POINT_KEYS for v in (p.change[k].mean,
                                                               p.change[k].ci95)]
                       + [int(i in fronts[stem]) for stem, *_ in FIGURES])
    return [jpath, cpath]


def _fmt(v: float | None) -> str:
    return "" if v is None else f"{v:.6g}"


def format_points(result: TradeoffResult) -> str:
    """Text table: one line a point, mean ±CI of each change, the fronts it is on."""
    head = (f"{'setting':<36} {'n':>2} {'az_w %':>13} {'tyre F %':>13} {'ax_w %':>13}  "
            f"Pareto")
    lines = [head, "-" * len(head)]
    stems = {"tradeoff_az_tyre": "az/tyre", "tradeoff_az_ax": "az/ax"}
    for i, p in enumerate(result.points):
        cells = []
        for k in ("az_w_rms", FRONT, "ax_w_rms"):
            iv = p.change[k]
            cells.append("--" if iv.mean is None else f"{iv.mean:+.1f}"
                         + ("" if iv.ci95 is None else f" ±{iv.ci95:.1f}"))
        on = ", ".join(stems[s] for s, idx in result.pareto.items() if i in idx)
        lines.append(f"{p.label:<36} {len(p.seeds):>2} " + " ".join(f"{c:>13}" for c in cells)
                     + f"  {on}")
    return "\n".join(lines) + "\n"


def run_tradeoff(spec: TradeoffSpec, out: str | Path, *, cache: str | Path,
                 scheduler: str | None = None, workers: int | None = None, rerun: bool = False,
                 progress: bool = True, stream: TextIO | None = None) -> TradeoffResult:
    """Plan, run on the campaign engine (rows kept in ``cache``), and write the figures and
    the points into ``out``. SpecError before any run for a bad spec."""
    from hil.campaign.tradeoff_plots import save_figures

    plan = plan_tradeoff(spec)
    res = run_campaign(plan.campaign, cache, scheduler=scheduler, workers=workers,
                       rerun=rerun, progress=progress, stream=stream)
    points, failed = points_from_rows(spec, plan, res.rows)
    fronts = pareto_of(points)
    outdir = Path(out)
    outdir.mkdir(parents=True, exist_ok=True)
    passive = passive_means(spec, plan, res.rows)
    window = "" if passive["duration"] is None else f"{passive['duration']:g} s, "
    title = (f"random road class {spec.road.road_class}, {spec.road.speed:g} km/h, "
             f"{spec.road.params or 'loaded truck'}, {window}"
             f"seeds {', '.join(map(str, spec.seeds))}")
    files = save_figures(points, fronts, outdir, title, FIGURES)
    extra = {"passive": passive, "skipped": list(plan.skipped),
             "failed": failed, "runs": len(plan.campaign.runs), "ran": res.ran,
             "cached": res.skipped, "wall_time_s": res.wall_time_s, "workers": res.workers}
    files += write_points(outdir, spec, points, fronts, extra)
    return TradeoffResult(points, fronts, list(plan.skipped), failed, files, res.ran,
                          res.skipped, res.wall_time_s)
