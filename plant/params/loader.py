"""Load and validate a truck parameter file (see tractor_semitrailer.yaml for the sources)."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, TypeVar

from plant.params.yaml_file import read_yaml

PARAMS_DIR = Path(__file__).resolve().parent
DEFAULT_PARAMS = PARAMS_DIR / "tractor_semitrailer.yaml"
UNLOADED_PARAMS = PARAMS_DIR / "tractor_semitrailer_unloaded.yaml"
_T = TypeVar("_T")


class ParamsError(ValueError):
    """A parameter file is missing a key, has a wrong unit or an unphysical value."""


def _p(unit: str, *, zero_ok: bool = False, negative_ok: bool = False,
       lo: float | None = None, hi: float | None = None) -> Any:
    """Declare a parameter field with its required unit and admissible range."""
    return field(metadata={"unit": unit, "zero_ok": zero_ok, "negative_ok": negative_ok,
                           "lo": lo, "hi": hi})


@dataclass(frozen=True)
class AxleParams:
    mass: float = _p("kg", lo=50, hi=5000)
    roll_inertia: float = _p("kg*m^2", hi=1e4)
    track_width: float = _p("m", lo=1.0, hi=3.0)
    spring_spacing: float = _p("m", lo=0.2, hi=3.0)
    damper_spacing: float = _p("m", lo=0.2, hi=3.0)
    wheel_radius: float = _p("m", lo=0.2, hi=1.0)


@dataclass(frozen=True)
class TireParams:
    front_stiffness: float = _p("N/m", lo=1e4, hi=1e8)  # per side
    front_damping: float = _p("N*s/m", zero_ok=True, hi=1e5)
    rear_stiffness: float = _p("N/m", lo=1e4, hi=1e8)  # per side (dual pair)
    rear_damping: float = _p("N*s/m", zero_ok=True, hi=1e5)
    trailer_stiffness: float = _p("N/m", lo=1e4, hi=1e8)  # per side
    trailer_damping: float = _p("N*s/m", zero_ok=True, hi=1e5)
    front_cornering_stiffness: float = _p("N/rad", lo=1e3, hi=1e8)  # per axle
    rear_cornering_stiffness: float = _p("N/rad", lo=1e3, hi=1e8)  # per axle
    trailer_cornering_stiffness: float = _p("N/rad", lo=1e3, hi=1e8)  # per axle
    friction_coefficient: float = _p("1", lo=0.05, hi=1.5)
    # Magic Formula p_Ky2: load at which the cornering stiffness peaks / nominal load
    cornering_peak_load_ratio: float = _p("1", lo=0.5, hi=10.0)


@dataclass(frozen=True)
class SuspensionParams:
    front_stiffness: float = _p("N/m", lo=1e3, hi=1e8)  # both sides together
    front_roll_stiffness: float = _p("N*m/rad", zero_ok=True, hi=1e8)  # total incl. springs
    front_damping: float = _p("N*s/m", lo=1e2, hi=1e6)  # passive, per damper
    rear_stiffness: float = _p("N/m", lo=1e3, hi=1e8)
    rear_roll_stiffness: float = _p("N*m/rad", zero_ok=True, hi=1e8)
    rear_damping: float = _p("N*s/m", lo=1e2, hi=1e6)
    # passive damper blow-off: F = -clip(c_pass v, -F_b, F_b), per damper, both axles
    damper_blowoff_force: float = _p("N", lo=1e2, hi=1e6)
    roll_damping_ratio: float = _p("1", zero_ok=True, hi=2.0)
    rattle_compression_front: float = _p("m", lo=0.005, hi=0.5)
    rattle_compression_rear: float = _p("m", lo=0.005, hi=0.5)
    rattle_extension: float = _p("m", lo=0.005, hi=0.5)
    bumpstop_stiffness: float = _p("N/m", lo=1e4, hi=1e9)
    bumpstop_engagement: float = _p("m", lo=1e-4, hi=0.1)


@dataclass(frozen=True)
class ChassisParams:
    mass: float = _p("kg", lo=500, hi=3e4)
    pitch_inertia: float = _p("kg*m^2", hi=1e6)
    front_roll_inertia: float = _p("kg*m^2", hi=1e5)
    rear_roll_inertia: float = _p("kg*m^2", hi=1e5)
    yaw_inertia: float = _p("kg*m^2", hi=1e7)
    cog_x: float = _p("m", hi=10.0)  # behind the front axle
    cog_height: float = _p("m", lo=0.2, hi=3.0)
    torsion_stiffness: float = _p("N*m/rad", lo=1e2, hi=1e9)
    torsion_damping: float = _p("N*m*s/rad", zero_ok=True, hi=1e7)
    roll_center_height_front: float = _p("m", zero_ok=True, hi=3.0)
    roll_center_height_rear: float = _p("m", zero_ok=True, hi=3.0)


@dataclass(frozen=True)
class CabParams:
    mass: float = _p("kg", lo=100, hi=5000)
    roll_inertia: float = _p("kg*m^2", hi=1e5)
    pitch_inertia: float = _p("kg*m^2", hi=1e5)
    cog_x: float = _p("m", negative_ok=True, zero_ok=True, lo=-3.0, hi=5.0)  # behind front axle
    cog_height: float = _p("m", lo=0.5, hi=4.0)
    heave_stiffness: float = _p("N/m", lo=1e2, hi=1e8)
    heave_damping: float = _p("N*s/m", zero_ok=True, hi=1e6)
    roll_stiffness: float = _p("N*m/rad", lo=1e2, hi=1e8)
    roll_damping: float = _p("N*m*s/rad", zero_ok=True, hi=1e6)
    pitch_stiffness: float = _p("N*m/rad", lo=1e2, hi=1e8)
    pitch_damping: float = _p("N*m*s/rad", zero_ok=True, hi=1e6)
    bpillar_dx: float = _p("m", negative_ok=True, zero_ok=True, lo=-3.0, hi=3.0)
    bpillar_dy: float = _p("m", negative_ok=True, zero_ok=True, lo=-2.0, hi=2.0)
    bpillar_dz: float = _p("m", negative_ok=True, zero_ok=True, lo=-2.0, hi=3.0)
    mount_height: float = _p("m", lo=0.5, hi=3.0)  # cab suspension (lateral/longitudinal links)


@dataclass(frozen=True)
class GeometryParams:
    wheelbase: float = _p("m", lo=2.0, hi=8.0)
    fifth_wheel_x: float = _p("m", lo=0.5, hi=8.0)  # behind the front axle
    fifth_wheel_height: float = _p("m", lo=0.5, hi=2.0)
    fifth_wheel_roll_stiffness: float = _p("N*m/rad", lo=1e3, hi=1e10)


@dataclass(frozen=True)
class TrailerParams:
    sprung_mass: float = _p("kg", lo=1000, hi=6e4)
    pitch_inertia: float = _p("kg*m^2", hi=1e7)
    roll_inertia: float = _p("kg*m^2", hi=1e6)
    yaw_inertia: float = _p("kg*m^2", hi=1e7)
    kingpin_to_cog: float = _p("m", lo=0.5, hi=15.0)
    kingpin_to_axles: float = _p("m", lo=1.0, hi=15.0)  # to the centre of the axle group
    axle_spacing: float = _p("m", lo=0.5, hi=3.0)
    cog_height: float = _p("m", lo=0.3, hi=4.0)
    axle_mass: float = _p("kg", lo=50, hi=3000)
    axle_roll_inertia: float = _p("kg*m^2", hi=1e4)
    track_width: float = _p("m", lo=1.0, hi=3.0)
    spring_spacing: float = _p("m", lo=0.2, hi=3.0)
    suspension_stiffness: float = _p("N/m", lo=1e3, hi=1e8)  # per axle, both sides
    suspension_damping: float = _p("N*s/m", lo=1e2, hi=1e6)  # per axle, both sides
    roll_stiffness: float = _p("N*m/rad", zero_ok=True, hi=1e8)  # per axle
    roll_center_height: float = _p("m", zero_ok=True, hi=3.0)  # trailer axles, above ground


@dataclass(frozen=True)
class DamperParams:
    """Semi-active damper (one per tractor wheel): passivity region and actuator lag."""

    c_min: float = _p("N*s/m", lo=1.0, hi=1e6)  # linear lower limit of the region
    c_max: float = _p("N*s/m", lo=1.0, hi=1e7)  # initial slope of the saturating upper limit
    f_max: float = _p("N", lo=10.0, hi=1e6)  # saturation force of the upper limit
    time_constant: float = _p("s", lo=1e-4, hi=0.2)  # first-order force lag
    failsafe_coefficient: float = _p("N*s/m", lo=1.0, hi=1e6)  # no-valid-command law


@dataclass(frozen=True)
class StaticLoads:
    front_axle: float = _p("kg", lo=100, hi=3e4)
    rear_axle: float = _p("kg", lo=100, hi=3e4)
    trailer_axle: float = _p("kg", lo=100, hi=3e4)  # per axle


@dataclass(frozen=True)
class TruckParams:
    """The whole truck. Every value SI; see the YAML for its unit and source."""

    name: str
    gravity: float
    front_axle: AxleParams
    rear_axle: AxleParams
    tires: TireParams
    suspension: SuspensionParams
    chassis: ChassisParams
    cab: CabParams
    geometry: GeometryParams
    trailer: TrailerParams
    dampers: DamperParams
    static_loads: StaticLoads
    source_file: str = ""

    def replace(self, **changes: Any) -> TruckParams:
        """A copy with ``changes`` (field name -> new value) applied (dataclasses.replace)."""
        return dataclasses.replace(self, **changes)

    # -- statics (pure functions of the parameters) -------------------------------------------
    def kingpin_load(self) -> float:
        """Static vertical load of the semitrailer on the fifth wheel, kg."""
        t = self.trailer
        return t.sprung_mass * (t.kingpin_to_axles - t.kingpin_to_cog) / t.kingpin_to_axles

    def computed_static_loads(self) -> tuple[float, float, float]:
        """(front axle, rear axle, each trailer axle) static loads in kg, from the statics."""
        g, c, ch, t = self.geometry, self.cab, self.chassis, self.trailer
        L = g.wheelbase
        kp = self.kingpin_load()
        front = (self.front_axle.mass + ch.mass * (L - ch.cog_x) / L
                 + c.mass * (L - c.cog_x) / L + kp * (L - g.fifth_wheel_x) / L)
        rear = (self.rear_axle.mass + ch.mass * ch.cog_x / L + c.mass * c.cog_x / L
                + kp * g.fifth_wheel_x / L)
        trailer = (t.sprung_mass - kp) / 3.0 + t.axle_mass
        return front, rear, trailer


_SECTIONS: dict[str, type] = {
    "front_axle": AxleParams, "rear_axle": AxleParams, "tires": TireParams,
    "suspension": SuspensionParams, "chassis": ChassisParams, "cab": CabParams,
    "geometry": GeometryParams, "trailer": TrailerParams, "dampers": DamperParams,
    "static_loads": StaticLoads,
}
STATIC_LOAD_TOLERANCE = 0.005  # relative


def _leaf(path: str, key: str, raw: Any, meta: dict[str, Any]) -> float:
    where = f"{path}: {key}"
    if not isinstance(raw, dict):
        raise ParamsError(f"{where}: expected a mapping {{value, unit, source}}, got {raw!r}")
    missing = {"value", "unit", "source"} - raw.keys()
    if missing:
        raise ParamsError(f"{where}: missing {', '.join(sorted(missing))}")
    extra = raw.keys() - {"value", "unit", "source"}
    if extra:
        raise ParamsError(f"{where}: unknown field(s) {', '.join(sorted(extra))}")
    unit = str(raw["unit"])
    if unit != meta["unit"]:
        raise ParamsError(f"{where}: unit must be {meta['unit']!r}, got {unit!r}")
    if not str(raw["source"]).strip():
        raise ParamsError(f"{where}: empty source (give a public source or 'estimate: why')")
    value = raw["value"]
    if isinstance(value, str):  # PyYAML (YAML 1.1) reads 1.0e6 as a number but 0.95e6 as text
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamsError(f"{where}: value must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value):
        raise ParamsError(f"{where}: value must be finite, got {value!r}")
    if value < 0 and not meta["negative_ok"]:
        raise ParamsError(f"{where}: must not be negative, got {value:g} {unit}")
    if value == 0 and not meta["zero_ok"]:
        raise ParamsError(f"{where}: must be positive, got 0 {unit}")
    if meta["lo"] is not None and value < meta["lo"] and value != 0:
        raise ParamsError(f"{where}: {value:g} {unit} is unphysical (below {meta['lo']:g})")
    if meta["hi"] is not None and value > meta["hi"]:
        raise ParamsError(f"{where}: {value:g} {unit} is unphysical (above {meta['hi']:g})")
    return value


def _section(path: str, name: str, cls: type, raw: Any) -> Any:
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: section {name!r} must be a mapping")
    wanted = {f.name: f for f in fields(cls)}
    missing = wanted.keys() - raw.keys()
    if missing:
        keys = ", ".join(f"{name}.{k}" for k in sorted(missing))
        raise ParamsError(f"{path}: missing key(s) {keys}")
    unknown = raw.keys() - wanted.keys()
    if unknown:
        keys = ", ".join(f"{name}.{k}" for k in sorted(unknown))
        raise ParamsError(f"{path}: unknown key(s) {keys}")
    values = {k: _leaf(path, f"{name}.{k}", raw[k], dict(f.metadata)) for k, f in wanted.items()}
    return cls(**values)


def params_from_dict(raw: Any, path: str = "<dict>") -> TruckParams:
    """Validate a parsed parameter mapping and build TruckParams.

    Args:
        raw: the parsed YAML (every leaf {value, unit, source}).
        path: the source's name in error messages.

    Raises:
        ParamsError: naming the file and the key (missing, unknown, wrong unit, unphysical or
            inconsistent value).
    """
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: top level must be a mapping")
    for key in ("name", "gravity", *_SECTIONS):
        if key not in raw:
            raise ParamsError(f"{path}: missing key {key!r}")
    unknown = raw.keys() - {"name", "gravity", *_SECTIONS}
    if unknown:
        raise ParamsError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}")
    gravity = _leaf(path, "gravity", raw["gravity"],
                    {"unit": "m/s^2", "zero_ok": False, "negative_ok": False, "lo": 9.7, "hi": 9.9})
    sections = {n: _section(path, n, cls, raw[n]) for n, cls in _SECTIONS.items()}
    params = TruckParams(name=str(raw["name"]), gravity=gravity, source_file=path, **sections)
    _check_consistency(path, params)
    return params


def _check_consistency(path: str, p: TruckParams) -> None:
    if not 0 < p.chassis.cog_x < p.geometry.wheelbase:
        raise ParamsError(f"{path}: chassis.cog_x must lie between the axles (0 .. wheelbase)")
    if not 0 < p.geometry.fifth_wheel_x < p.geometry.wheelbase + 1.0:
        raise ParamsError(f"{path}: geometry.fifth_wheel_x must lie near the drive axle")
    if p.trailer.kingpin_to_cog >= p.trailer.kingpin_to_axles:
        raise ParamsError(f"{path}: trailer.kingpin_to_cog must be less than kingpin_to_axles")
    if p.dampers.c_min * 0.5 >= p.dampers.c_max:
        raise ParamsError(f"{path}: dampers.c_max must exceed dampers.c_min")
    for axle in ("front_axle", "rear_axle"):
        a: AxleParams = getattr(p, axle)
        if a.damper_spacing > a.track_width + 0.5:
            raise ParamsError(f"{path}: {axle}.damper_spacing wider than the track")
    _check_damper_coverage(path, p)
    computed = p.computed_static_loads()
    for key, value in zip(("front_axle", "rear_axle", "trailer_axle"), computed, strict=True):
        stated = getattr(p.static_loads, key)
        if abs(stated - value) > STATIC_LOAD_TOLERANCE * value:
            raise ParamsError(
                f"{path}: static_loads.{key} = {stated:g} kg but the masses and positions give "
                f"{value:.1f} kg (tolerance {STATIC_LOAD_TOLERANCE:.1%})")


def _check_damper_coverage(path: str, p: TruckParams) -> None:
    """The semi-active damper must be able to emulate the passive reference damper.

    Passive curve (plant/damper.py): F_p(v) = min(c_p |v|, F_b), c_p = front/rear_damping,
    F_b = suspension.damper_blowoff_force. Semi-active upper limit (plant/damper_region.py):
    F_hi(v) = f_max tanh(c_max |v| / f_max), concave and increasing. F_hi - c_p |v| is concave,
    so F_hi >= F_p on [0, v_k] (v_k = F_b / c_p) iff c_p <= c_max and F_hi(v_k) >= F_b; beyond
    v_k F_p is constant and F_hi increasing. So the two conditions below cover every velocity.
    """
    d, s = p.dampers, p.suspension
    for key, c_p in (("front_damping", s.front_damping), ("rear_damping", s.rear_damping)):
        if c_p > d.c_max:
            raise ParamsError(
                f"{path}: dampers.c_max = {d.c_max:g} N*s/m is below suspension.{key} = "
                f"{c_p:g} N*s/m: the semi-active damper cannot emulate the passive damper at "
                "low velocity")
        v_k = s.damper_blowoff_force / c_p
        f_hi = d.f_max * math.tanh(d.c_max * v_k / d.f_max)
        if f_hi < s.damper_blowoff_force:
            raise ParamsError(
                f"{path}: dampers.f_max = {d.f_max:g} N does not cover the passive damper "
                f"curve: at v = {v_k:.3g} m/s the passive force is "
                f"suspension.damper_blowoff_force = {s.damper_blowoff_force:g} N "
                f"(suspension.{key} = {c_p:g} N*s/m) but the semi-active upper limit "
                f"f_max tanh(c_max v / f_max) is {f_hi:.1f} N; raise dampers.f_max or "
                "dampers.c_max, or lower suspension.damper_blowoff_force")


def load_params(path: str | Path | None = None) -> TruckParams:
    """Load a truck parameter YAML file.

    Args:
        path: the file (default DEFAULT_PARAMS, the loaded tractor-semitrailer).

    Raises:
        ParamsError: the file is unreadable, not YAML or invalid.
    """
    return load_yaml_file(path, DEFAULT_PARAMS, "parameter file", params_from_dict)


def load_yaml_file(path: str | Path | None, default: Path, what: str,
                   from_dict: Callable[[Any, str], _T]) -> _T:
    """``from_dict`` of a YAML file's top level and the file's name.

    Args:
        path: the file (None: ``default``).
        what: what the file is, for the "cannot read {what}" message.
        from_dict: validates the parsed document (raw, path) into the result.

    Raises:
        ParamsError: the file is unreadable, not YAML or invalid.
    """
    p = Path(path) if path is not None else default
    return from_dict(read_yaml(p, ParamsError, what), str(p))
