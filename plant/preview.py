"""Road preview: the road height ahead of the front axle, as a camera or lidar measures it.

``RoadPreview`` is what the controller gets (``Measurement.preview``): heights on the left and
right wheel tracks at distances s_j = j * ds (j = 0..n-1) ahead of the front axle's position at
the time t the profile was measured (index 0 = under the front axle). The controller shifts it
by the distance travelled since t.

``PreviewSensor`` emulates the sensor on a load case (``Excitation``). The Excitation holds
only per-wheel time histories, so the true profile ahead comes from the front wheels' own
future: the front axle's road coordinate x_f(t) = integral of the speed (trapezoid on the
Excitation grid), and the height at distance s ahead of it at time t is the FL (left track) /
FR (right track) road height at the instant tau with x_f(tau) = x_f(t) + s, both found by
linear interpolation on the grid (P.1). Beyond the end of the load case the last height holds.

Sensor model (parameters: plant/params/preview.yaml, ``load_preview``):

    measured at      t_i = i / update_rate, i = 0, 1, ...                               (P.2)
    delivered at     t_i + latency (the newest delivered profile is the one in use)
    heights          h_ij = h_true(t_i, s_j) + n_ij,  n_ij ~ N(0, height_noise^2)       (P.3)
    invalid          with probability dropout_probability per profile: valid = False,
                     heights 0 (a blinded camera, spray, a lidar without returns)
    random numbers   numpy default_rng((seed, i)): the same profile i whatever the order of
                     the calls (offline loop and plant node see the same profiles)

``oracle: true`` replaces P.2-P.3: a profile measured at every call time t itself, exact
heights, no latency, no noise, never invalid (the semi-active bound of issue 17, offline only:
the wire carries at most the DBC's profile rate, dbc/preview.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from plant.excitation import Excitation
from plant.params.loader import PARAMS_DIR, ParamsError, _leaf, load_yaml_file

DEFAULT_PREVIEW = PARAMS_DIR / "preview.yaml"
ORACLE_PREVIEW = PARAMS_DIR / "preview_oracle.yaml"
LEFT, RIGHT = 0, 1  # rows of RoadPreview.heights
_EPS = 1e-9  # s*Hz, rounding guard of the measurement index (P.2)


@dataclass(frozen=True, eq=False)
class RoadPreview:
    """One measured road profile ahead of the front axle.

    t: s, time the profile was measured (the clock of Measurement.t). ds: m, point spacing.
    heights: (2, n) m, road height of the left (row 0) and right (row 1) wheel track at
    s_j = j * ds ahead of the front axle's position at time t (index 0 = under the front axle),
    0 = the road level at the start of the load case. valid: False = the sensor delivered no
    usable profile (heights are then 0 and carry no information).
    """

    t: float
    ds: float
    heights: np.ndarray
    valid: bool = True

    def __post_init__(self) -> None:
        h = np.asarray(self.heights, dtype=float)
        if h.ndim != 2 or h.shape[0] != 2 or h.shape[1] < 1:
            raise ValueError(f"RoadPreview.heights must have shape (2, n >= 1), got {h.shape}")
        if not (math.isfinite(self.ds) and self.ds > 0):
            raise ValueError(f"RoadPreview.ds must be a positive number of metres, got {self.ds!r}")
        if not math.isfinite(self.t):
            raise ValueError(f"RoadPreview.t must be finite, got {self.t!r}")
        if not np.isfinite(h).all():
            raise ValueError("RoadPreview.heights must be finite")
        h.setflags(write=False)
        object.__setattr__(self, "heights", h)

    @property
    def n(self) -> int:
        """Points per track."""
        return int(self.heights.shape[1])

    @property
    def distances(self) -> np.ndarray:
        """(n,) m, s_j = j * ds ahead of the front axle at time t."""
        return self.ds * np.arange(self.n)

    @property
    def range(self) -> float:
        """m, distance of the farthest point."""
        return self.ds * (self.n - 1)


# -- parameters ----------------------------------------------------------------------------
# key -> (unit, zero_ok, lo, hi) of the {value, unit, source} leaves
_META: dict[str, tuple[str, bool, float | None, float | None]] = {
    "range": ("m", False, 0.1, 200.0),
    "spacing": ("m", False, 0.01, 10.0),
    "latency": ("s", True, None, 1.0),
    "update_rate": ("Hz", False, 0.1, 1000.0),
    "height_noise": ("m", True, None, 0.1),
    "dropout_probability": ("1", True, None, 1.0),
}
_KEYS = ("name", "oracle", "seed", *_META)


@dataclass(frozen=True)
class PreviewParams:
    """Preview sensor settings, SI units (see plant/params/preview.yaml for the sources).

    range: m, farthest point ahead; spacing: m, between points; latency: s, from measuring to
    delivering a profile; update_rate: Hz, profiles per second; height_noise: m, std of the
    white height noise per point; dropout_probability: 1, chance that a profile is invalid;
    seed: int, of the sensor's random numbers; oracle: exact, immediate, every call.
    """

    name: str
    range: float
    spacing: float
    latency: float
    update_rate: float
    height_noise: float
    dropout_probability: float
    seed: int = 0
    oracle: bool = False
    source_file: str = field(default="")

    @property
    def n_points(self) -> int:
        """Points per track: s_j = j * spacing for j = 0 .. floor(range / spacing)."""
        return int(math.floor(self.range / self.spacing + 1e-9)) + 1


def preview_from_dict(raw: Any, path: str = "<dict>") -> PreviewParams:
    """Validate a parsed preview-sensor mapping and build PreviewParams.

    Args:
        raw: the parsed YAML (the keys of plant/params/preview.yaml).
        path: the source's name in error messages.

    Raises:
        ParamsError: naming the file, the key and the value.
    """
    if not isinstance(raw, dict):
        raise ParamsError(f"{path}: top level must be a mapping")
    missing = [k for k in _KEYS if k not in raw]
    if missing:
        raise ParamsError(f"{path}: missing key(s) {', '.join(missing)}")
    unknown = raw.keys() - set(_KEYS)
    if unknown:
        raise ParamsError(f"{path}: unknown key(s) {', '.join(sorted(map(str, unknown)))}")
    vals = {k: _leaf(path, k, raw[k], {"unit": u, "zero_ok": z, "negative_ok": False,
                                       "lo": lo, "hi": hi})
            for k, (u, z, lo, hi) in _META.items()}
    oracle, seed = raw["oracle"], raw["seed"]
    if not isinstance(oracle, bool):
        raise ParamsError(f"{path}: oracle: must be true or false, got {oracle!r}")
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ParamsError(f"{path}: seed: must be an integer >= 0, got {seed!r}")
    if vals["spacing"] > vals["range"]:
        raise ParamsError(f"{path}: spacing = {vals['spacing']:g} m must not exceed "
                          f"range = {vals['range']:g} m")
    return PreviewParams(name=str(raw["name"]), oracle=oracle, seed=seed, source_file=path,
                         **vals)


def load_preview(path: str | Path | None = None) -> PreviewParams:
    """Load a preview-sensor YAML file.

    Args:
        path: the file (default plant/params/preview.yaml).

    Raises:
        ParamsError: the file is unreadable, not YAML or invalid.
    """
    return load_yaml_file(path, DEFAULT_PREVIEW, "preview sensor file", preview_from_dict)


# -- the true road ahead -------------------------------------------------------------------
class RoadAhead:
    """The true road ahead of the front axle of a load case (Eq. P.1)."""

    def __init__(self, excitation: Excitation) -> None:
        t, v = excitation.t, np.maximum(excitation.speed, 0.0)
        self.t = t
        self.x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t))])
        self.front = excitation.road[:, :2].T  # (2, N): FL = left track, FR = right track

    def position(self, t: float) -> float:
        """Front-axle road coordinate, m, at time t, s (0 at the start of the load case)."""
        return float(np.interp(t, self.t, self.x))

    def heights(self, t: float, s: np.ndarray) -> np.ndarray:
        """True road heights ahead of the front axle (Eq. P.1).

        Args:
            t: s.
            s: (k,) distances ahead of the front axle's position at t, m.

        Returns:
            (2, k) m: left (row 0) and right (row 1) wheel track.
        """
        target = self.position(t) + np.asarray(s, dtype=float)
        # instant at which the front axle reaches each target (x is non-decreasing; at a
        # standstill np.interp picks one of the equal-x instants: same road height there)
        tau = np.interp(target, self.x, self.t)
        return np.vstack([np.interp(tau, self.t, self.front[LEFT]),
                          np.interp(tau, self.t, self.front[RIGHT])])


class PreviewSensor:
    """The preview sensor on one load case: ``latest(t)`` is the profile in use at t."""

    def __init__(self, params: PreviewParams, excitation: Excitation) -> None:
        self.params = params
        self.road = RoadAhead(excitation)
        self.s = params.spacing * np.arange(params.n_points)
        self._cache: tuple[int, RoadPreview] | None = None

    def index_at(self, t: float) -> int:
        """Index i of the newest profile delivered by time t, s (Eq. P.2); < 0 before the first."""
        p = self.params
        return int(math.floor((t - p.latency) * p.update_rate + _EPS))

    def measure_time(self, i: int) -> float:
        """Time profile i is measured, s: t_i = i / update_rate (Eq. P.2)."""
        return i / self.params.update_rate

    def profile(self, i: int) -> RoadPreview:
        """Profile i (Eq. P.2, P.3), measured at measure_time(i); deterministic in (seed, i)."""
        if self._cache is not None and self._cache[0] == i:
            return self._cache[1]
        p = self.params
        t_i = self.measure_time(i)
        rng = np.random.default_rng((p.seed, i))
        if rng.random() < p.dropout_probability:
            out = RoadPreview(t=t_i, ds=p.spacing, heights=np.zeros((2, self.s.size)),
                              valid=False)
        else:
            h = self.road.heights(t_i, self.s) + p.height_noise * rng.standard_normal(
                (2, self.s.size))
            out = RoadPreview(t=t_i, ds=p.spacing, heights=h, valid=True)
        self._cache = (i, out)
        return out

    def latest(self, t: float) -> RoadPreview | None:
        """The newest profile delivered by time t, s (None before the first; oracle: exact at t)."""
        if self.params.oracle:
            return RoadPreview(t=float(t), ds=self.params.spacing,
                               heights=self.road.heights(float(t), self.s), valid=True)
        i = self.index_at(t)
        return self.profile(i) if i >= 0 else None


def sensor_for(preview: PreviewSensor | PreviewParams | None,
               excitation: Excitation) -> PreviewSensor | None:
    """A sensor on ``excitation``: a new PreviewSensor from settings, a sensor as it is.

    Args:
        preview: settings, a sensor, or None (no sensor: returns None).

    Raises:
        TypeError: preview is none of these.
    """
    if preview is None or isinstance(preview, PreviewSensor):
        return preview
    if isinstance(preview, PreviewParams):
        return PreviewSensor(preview, excitation)
    raise TypeError(f"preview must be a PreviewSensor, PreviewParams or None, got "
                    f"{type(preview).__name__}")
