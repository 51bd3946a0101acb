"""The five load cases of thesis Section 4.1, built as ``Excitation`` time histories.

Every case starts with T_START = 5 s of settling on a flat road at constant speed; the inputs
begin at t_start (thesis ch. 4: "inputs and disturbances are applied after five seconds").
The choices the thesis leaves open are documented here and in docs/evaluation.md:

- random-road: ISO 8608 class B at 70 km/h for 50 s (thesis: 50 s, ISO 8608; 70 km/h is the
  speed of its other load cases; class B is the issue's default — motorways measure as class A,
  poor secondary roads as B-C (Mucka 2018, notes 3.1), so B is a demanding-but-common road).
  The road starts at the front axle at t_start, faded in over FADE_LENGTH (no height step).
- bump-single / bump-double: raised half-cosine, 80 mm high, BUMP_LENGTH = 2 m long (0.10 s at
  70 km/h, as Fig. 4.2), met by the front axle BUMP_DELAY = 1 s after t_start; single = left
  track only, double = both tracks. 7 s after t_start (the trailer axles pass 0.6 s later).
- braking: from 70 km/h to standstill in 3.6 s (thesis 4.1.2). Jerk-limited: the deceleration
  rises and falls along raised-cosine ramps of BRAKE_RAMP = 0.5 s, so the peak is
  v0 / (3.6 s - 0.5 s) = 6.3 m/s^2 (0.64 g, below the tyre friction 0.8). Other speeds keep the
  thesis's mean deceleration (19.44 m/s / 3.6 s = 5.4 m/s^2): stop time = v0 / 5.4 m/s^2.
- steering: one full sine of front-wheel steer (a single lane change to avoid an object), period
  STEER_PERIOD = 2.5 s (0.4 Hz, the single-sine frequency of the ISO 14791 / SAE J2179
  rearward-amplification test for articulated trucks). Amplitude from a kinematic peak lateral
  acceleration of STEER_LAT_ACC = 0.4 g: delta0 = atan(a_y * wheelbase / v^2) = 0.039 rad at
  70 km/h; with understeer and the yaw lag, the loaded passive plant reaches ~0.24 g of tractor
  lateral acceleration (0.15 g for 0.25 g kinematic), with no wheel lift-off.
  Fig. 4.3 of the thesis shows ~0.1 rad, which at 70 km/h means an ideal yaw rate of 0.51 rad/s
  and ~1 g lateral acceleration: beyond the tyre friction and any loaded semitrailer's rollover
  threshold (~0.35-0.4 g), so we scale it down to a severe manoeuvre the truck survives.
"""

from __future__ import annotations

import math

import numpy as np

from plant.excitation import N_WHEELS, Excitation
from plant.params.loader import TruckParams
from plant.road import (
    BUMP_HEIGHT,
    BUMP_LENGTH,
    N_MAX,
    bump_profile,
    fade_in,
    iso8608_road,
    road_class_gd,
    wheel_offsets,
)

SCENARIOS: tuple[str, ...] = ("random-road", "bump-single", "bump-double", "braking", "steering")
T_START = 5.0  # s, settling time before any input (thesis ch. 4)
DEFAULT_DURATION: dict[str, float] = {  # s after t_start
    "random-road": 50.0, "bump-single": 7.0, "bump-double": 7.0, "braking": 10.0, "steering": 10.0,
}
FADE_LENGTH = 5.0  # m, raised-cosine fade-in of the random road at x = 0
BUMP_DELAY = 1.0  # s after t_start at which the front axle reaches the bump
BRAKE_TIME_70 = 3.6  # s, 70 km/h -> 0 (thesis 4.1.2)
BRAKE_RAMP = 0.5  # s, raised-cosine rise and fall of the deceleration
MEAN_BRAKE_DECEL = (70.0 / 3.6) / BRAKE_TIME_70  # m/s^2, 5.40
STEER_PERIOD = 2.5  # s, one full sine (0.4 Hz)
STEER_LAT_ACC = 0.4 * 9.81  # m/s^2, kinematic peak lateral acceleration of the lane change
STEER_MAX = 0.1  # rad, cap on the steer amplitude (thesis Fig. 4.3 level) at low speed
MAX_SPEED_KMH = 150.0


def _check(name: str, params: TruckParams, dt: float, road_class: str, speed_kmh: float,
           duration: float | None) -> None:
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid scenarios: {', '.join(SCENARIOS)}")
    if not (isinstance(dt, (int, float)) and math.isfinite(dt) and 0 < dt <= 0.01):
        raise ValueError(f"time step dt must be in (0, 0.01] s, got {dt!r}")
    if not (isinstance(speed_kmh, (int, float)) and math.isfinite(speed_kmh)
            and 0 < speed_kmh <= MAX_SPEED_KMH):
        raise ValueError(f"speed must be in (0, {MAX_SPEED_KMH:g}] km/h, got {speed_kmh!r}")
    road_class_gd(road_class)  # raises RoadError (a ValueError) naming the valid classes
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise ValueError(f"duration must be a positive number of seconds, got {duration!r}")


def _time_grid(dt: float, total: float) -> np.ndarray:
    n = int(round(total / dt)) + 1
    return np.arange(n) * dt


def _road_from_profile(s: np.ndarray, speed: np.ndarray, params: TruckParams,
                       height_slope) -> tuple[np.ndarray, np.ndarray]:
    """Road (N, 10) and road rate under every wheel; height_slope(x, side) -> (z, dz/dx)."""
    offsets, sides = wheel_offsets(params)
    road = np.zeros((s.size, N_WHEELS))
    rate = np.zeros_like(road)
    for j in range(N_WHEELS):
        z, dz = height_slope(s - offsets[j], int(sides[j]))
        road[:, j] = z
        rate[:, j] = dz * speed
    return road, rate


def braking_profile(t: np.ndarray, t0: float, v0: float, stop_time: float,
                    ramp: float = BRAKE_RAMP) -> tuple[np.ndarray, np.ndarray]:
    """Jerk-limited stop from v0 at t0 to standstill at t0 + stop_time.

    Deceleration shape r(tau) in [0, 1]: raised-cosine rise over ``ramp``, plateau, raised-cosine
    fall to 0 at stop_time; peak a = v0 / (stop_time - ramp) so that speed hits 0 exactly there.
    Speed is the analytic integral of the acceleration; before t0 it is v0, after the stop 0.

    Args:
        t: time, s (any shape).
        t0: start of braking, s; v0: initial speed, m/s; stop_time: s.
        ramp: rise and fall time of the deceleration, s (at most stop_time / 2 is used).

    Returns:
        (speed in m/s, acceleration in m/s^2, negative while braking), each of t's shape.
    """
    ramp = min(ramp, 0.5 * stop_time)
    a_peak = v0 / (stop_time - ramp)
    tau = np.asarray(t, dtype=float) - t0

    def ramp_int(u: np.ndarray) -> np.ndarray:  # integral of 0.5(1 - cos(pi s / ramp)) ds, 0..u
        """Integral of shape() over [0, u], u in s (result in s)."""
        return 0.5 * (u - ramp / np.pi * np.sin(np.pi * u / ramp))

    def shape(u: np.ndarray) -> np.ndarray:
        """Raised-cosine rise 0 -> 1 of the deceleration over u in [0, ramp], s."""
        return 0.5 * (1.0 - np.cos(np.pi * u / ramp))

    tc = np.clip(tau, 0.0, stop_time)
    r = np.where(tc < ramp, shape(tc), np.where(tc > stop_time - ramp, shape(stop_time - tc), 1.0))
    r = np.where((tau <= 0) | (tau >= stop_time), 0.0, r)
    integral = np.where(
        tc < ramp, ramp_int(tc),
        np.where(tc > stop_time - ramp, (stop_time - ramp) - ramp_int(stop_time - tc),
                 0.5 * ramp + (tc - ramp)))
    speed = np.maximum(v0 - a_peak * integral, 0.0)
    speed = np.where(tau >= stop_time, 0.0, speed)
    return speed, -a_peak * r


def steering_profile(t: np.ndarray, t0: float, amplitude: float,
                     period: float = STEER_PERIOD) -> np.ndarray:
    """One full sine of steer angle, amplitude * sin(2 pi (t - t0) / period), on [t0, t0 + period].

    Args:
        t: time, s (any shape); t0: start, s; amplitude: rad; period: s.

    Returns:
        Front-wheel steer angle, rad (positive = to the left), of t's shape; 0 outside.
    """
    tau = np.asarray(t, dtype=float) - t0
    inside = (tau >= 0) & (tau <= period)
    return np.where(inside, amplitude * np.sin(2.0 * np.pi * tau / period), 0.0)


def steer_amplitude(params: TruckParams, speed: float, lat_acc: float = STEER_LAT_ACC) -> float:
    """Steer amplitude whose kinematic lateral acceleration v^2 tan(delta) / L is lat_acc.

    Args:
        speed: v, m/s; lat_acc: m/s^2.

    Returns:
        Amplitude delta, rad, capped at STEER_MAX.
    """
    return min(math.atan(lat_acc * params.geometry.wheelbase / speed**2), STEER_MAX)


def build_scenario(name: str, params: TruckParams, dt: float, *, road_class: str = "B",
                   speed_kmh: float = 70.0, seed: int = 0, duration: float | None = None,
                   t_start: float = T_START, bump_length: float = BUMP_LENGTH,
                   steer_lat_acc: float = STEER_LAT_ACC) -> Excitation:
    """Build load case ``name`` (one of SCENARIOS) on the grid t = k * dt.

    Args:
        params: the truck (wheel positions, wheelbase, front track width).
        dt: grid step, s, in (0, 0.01].
        road_class, seed: ISO 8608 class and random seed; only for 'random-road'.
        speed_kmh: constant speed, km/h, in (0, MAX_SPEED_KMH] (initial speed for 'braking').
        duration: s after t_start (default DEFAULT_DURATION[name]).
        t_start: settling time before any input, s.
        bump_length: bump length along the road, m (the bump cases).
        steer_lat_acc: kinematic peak lateral acceleration of the lane change, m/s^2.

    Raises:
        ValueError: with the valid choices, on a bad name, class, speed, dt or duration.
    """
    _check(name, params, dt, road_class, speed_kmh, duration)
    v0 = speed_kmh / 3.6
    span = DEFAULT_DURATION[name] if duration is None else float(duration)
    t = _time_grid(dt, t_start + span)
    speed = np.full(t.size, v0)
    accel = np.zeros(t.size)
    steer = np.zeros(t.size)
    road = np.zeros((t.size, N_WHEELS))
    rate = np.zeros_like(road)

    if name == "braking":
        stop = BRAKE_TIME_70 * v0 / (70.0 / 3.6)  # keeps the thesis's mean deceleration
        speed, accel = braking_profile(t, t_start, v0, stop)
    elif name == "steering":
        steer = steering_profile(t, t_start, steer_amplitude(params, v0, steer_lat_acc))
    else:
        s = v0 * (t - t_start)  # front-axle road coordinate, 0 at t_start
        if name == "random-road":
            track = params.front_axle.track_width
            prof = iso8608_road(max(v0 * span, FADE_LENGTH) + 1.0, road_class=road_class,
                                track_width=track, seed=seed, n_max=N_MAX)

            def height_slope(x: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
                """Faded-in road height (m) and slope (m/m) of track side at x (m)."""
                w, dw = fade_in(x, FADE_LENGTH)
                z, dz = prof.height(x, side), prof.slope(x, side)
                return w * z, w * dz + dw * z
        else:
            start = v0 * BUMP_DELAY
            sides = (0,) if name == "bump-single" else (0, 1)

            def height_slope(x: np.ndarray, side: int) -> tuple[np.ndarray, np.ndarray]:
                """Bump height (m) and slope (m/m) of track side at x (m); 0 off the bump."""
                if side not in sides:
                    return np.zeros_like(x), np.zeros_like(x)
                return bump_profile(x, start=start, length=bump_length, height=BUMP_HEIGHT)
        road, rate = _road_from_profile(s, speed, params, height_slope)

    return Excitation(name=name, dt=float(dt), t=t, road=road, road_rate=rate, speed=speed,
                      accel=accel, steer=steer, t_start=float(t_start))
