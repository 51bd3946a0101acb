"""Load and validate the sensor parameter file (plant/params/sensors.yaml).

Each leaf is ``{value, unit, source}`` exactly as in the truck parameter files, checked by the
same rules (plant/params/loader.py); errors are a ``ParamsError`` naming the file and the key.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from plant.params.loader import PARAMS_DIR, ParamsError, _leaf, load_yaml_file

DEFAULT_SENSORS = PARAMS_DIR / "sensors.yaml"
GROUPS: dict[str, str] = {  # group -> unit of the measured quantity
    "height": "m",
    "axle_accelerometer": "m/s^2",
    "chassis_accelerometer": "m/s^2",
    "cab_accelerometer": "m/s^2",
    "speed": "m/s",
}


@dataclass(frozen=True)
class SensorSpec:
    """One sensor type. Units: those of the measured quantity q (m, m/s^2 or m/s).

    range_min, range_max: the reading saturates here (q); resolution: quantisation step (q);
    noise_density: white noise density (q/sqrt(Hz)); bias_max: the per-run constant offset is
    uniform in [-bias_max, bias_max] (q); bandwidth: first-order low-pass corner (Hz);
    sample_rate: new readings per second (Hz).
    """

    range_min: float
    range_max: float
    resolution: float
    noise_density: float
    bias_max: float
    bandwidth: float
    sample_rate: float
    unit: str = ""

    @property
    def noise_rms(self) -> float:
        """White noise rms of one reading: density * sqrt(pi/2 * bandwidth) (first-order ENBW)."""
        return self.noise_density * math.sqrt(0.5 * math.pi * self.bandwidth)

    @property
    def time_constant(self) -> float:
        """Low-pass time constant 1 / (2 pi bandwidth), s."""
        return 1.0 / (2.0 * math.pi * self.bandwidth)


def _spec_meta(unit: str) -> dict[str, dict[str, Any]]:
    """Unit and admissible range of every SensorSpec key for a quantity in ``unit``."""
    any_sign = {"zero_ok": True, "negative_ok": True, "lo": None, "hi": None}
    positive = {"zero_ok": False, "negative_ok": False, "lo": None, "hi": None}
    return {
        "range_min": {"unit": unit, **any_sign},
        "range_max": {"unit": unit, **any_sign},
        "resolution": {"unit": unit, **positive},
        "noise_density": {"unit": f"{unit}/sqrt(Hz)", **positive, "zero_ok": True},
        "bias_max": {"unit": unit, **positive, "zero_ok": True},
        "bandwidth": {"unit": "Hz", **positive, "hi": 1e5},
        "sample_rate": {"unit": "Hz", **positive, "hi": 1e5},
    }


@dataclass(frozen=True)
class SensorParams:
    """The sensor set. frame_period: s, the grid readings are taken on (the control period)."""

    name: str
    frame_period: float
    height: SensorSpec
    axle_accelerometer: SensorSpec
    chassis_accelerometer: SensorSpec
    cab_accelerometer: SensorSpec
    speed: SensorSpec
    source_file: str = field(default="")


def _group(path: str, name: str, raw: Any, frame_period: float) -> SensorSpec:
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: section {name!r} must be a mapping")
    meta = _spec_meta(GROUPS[name])
    missing = meta.keys() - raw.keys()
    if missing:
        raise ParamsError(f"{path}: missing key(s) "
                          + ", ".join(f"{name}.{k}" for k in sorted(missing)))
    unknown = raw.keys() - meta.keys()
    if unknown:
        raise ParamsError(f"{path}: unknown key(s) "
                          + ", ".join(f"{name}.{k}" for k in sorted(unknown)))
    v = {k: _leaf(path, f"{name}.{k}", raw[k], m) for k, m in meta.items()}
    spec = SensorSpec(unit=GROUPS[name], **v)
    if not spec.range_min < spec.range_max:
        raise ParamsError(f"{path}: {name}.range_min = {spec.range_min:g} must be below "
                          f"{name}.range_max = {spec.range_max:g}")
    if spec.resolution > 0.01 * (spec.range_max - spec.range_min):
        raise ParamsError(f"{path}: {name}.resolution = {spec.resolution:g} {spec.unit} is "
                          "coarser than 1 % of the range")
    ratio = 1.0 / (spec.sample_rate * frame_period)
    if ratio < 1.0 - 1e-9 or abs(ratio - round(ratio)) > 1e-6 * ratio:
        raise ParamsError(f"{path}: {name}.sample_rate = {spec.sample_rate:g} Hz: its period "
                          f"must be a whole multiple of frame_period = {frame_period:g} s")
    return spec


def _check_fields() -> None:
    names = {f.name for f in fields(SensorSpec)} - {"unit"}
    assert names == set(_spec_meta("m")), names


def sensors_from_dict(raw: Any, path: str = "<dict>") -> SensorParams:
    """Validate a parsed sensor mapping and build SensorParams.

    Args:
        raw: the parsed YAML (every leaf {value, unit, source}).
        path: the source's name in error messages.

    Raises:
        ParamsError: naming the file and the key.
    """
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: top level must be a mapping")
    keys = ("name", "frame_period", *GROUPS)
    for key in keys:
        if key not in raw:
            raise ParamsError(f"{path}: missing key {key!r}")
    unknown = raw.keys() - set(keys)
    if unknown:
        raise ParamsError(f"{path}: unknown key(s) {', '.join(sorted(unknown))}")
    frame = _leaf(path, "frame_period", raw["frame_period"],
                  {"unit": "s", "zero_ok": False, "negative_ok": False, "lo": 1e-4, "hi": 1.0})
    groups = {g: _group(path, g, raw[g], frame) for g in GROUPS}
    return SensorParams(name=str(raw["name"]), frame_period=frame, source_file=path, **groups)


def load_sensors(path: str | Path | None = None) -> SensorParams:
    """Load a sensor parameter YAML file.

    Args:
        path: the file (default plant/params/sensors.yaml).

    Raises:
        ParamsError: the file is unreadable, not YAML or invalid.
    """
    return load_yaml_file(path, DEFAULT_SENSORS, "sensor file", sensors_from_dict)


_check_fields()
