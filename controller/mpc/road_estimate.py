"""A road estimate that takes the preview sensor's height noise out.

The look-ahead sensor (plant/preview.py) sees each stretch of road two or three times (10 m
range, 3.9 m travelled between its 5 profiles/s at 70 km/h), each point with 3 mm of white
height noise: 2.9 kN of road force at a front tyre. :class:`SmoothedPreview` estimates the
road height of each wheel track as the maximum a posteriori (MAP) profile given every kept
profile and a prior of the road class, and writes it into the RoadMap that answers R
(road_map.py), in place of the cell-wise mean of :class:`LookAheadPreview`.

Model, per wheel track, along the travelled distance s (m), on nodes s_k = s_lo + k D:

    h_{k+1} = h_k + e_k,   e_k ~ N(0, q D)                                           (R.1)
    q = 2 pi^2 Gd(n0) n0^2  (m^2/m)                                                  (R.2)
    y_j = (1 - f_j) h_{k_j} + f_j h_{k_j + 1} + n_j,   n_j ~ N(0, sigma^2)           (R.3)

R.1 is ISO 8608's waviness w = 2 read as a random walk in distance: dh/ds = white noise of
intensity q has the structure function E[(h(s + D) - h(s))^2] = q D, and the one-sided PSD
Gd(n) = Gd(n0) (n / n0)^-2 has int_0^inf 2 Gd(n) (1 - cos 2 pi n D) dn = 2 pi^2 Gd(n0) n0^2 D,
hence R.2 (plant/road.py owns Gd(n0) and n0; class B: q = 1.26e-5 m^2/m, 3.6 mm per metre).
R.3: a profile point at s_j = s(t_p) + j ds (the odometer at the profile's time, as
road_map.py writes it) lies a fraction f_j between nodes k_j and k_j + 1; sigma_j is the
sensor's height_noise (plant/params/preview.yaml). With ``own_road`` the truck's own response
adds a point per cycle and track where the front tyres were: WheelbasePreview's road force
estimated from the measured state (Eq. D.2), w / k_t, at the middle of the last cycle, with
sigma_j = ``state_noise``. That point is also written into the map at once (the road behind
the front axle, which the rear axle meets, needs no sensor), and anchors the next solve.

With ``adaptive_prior`` the intensity is estimated from the kept profiles themselves instead
of taken from the road class: the first differences of a profile's points (spacing ds) have

    E[(y_{j+1} - y_j)^2] = q ds + 2 sigma^2                                            (R.5)

so q = max((mean of the squared differences - 2 sigma^2) / ds, q_floor) over both tracks of
the last ``q_profiles`` profiles. A smooth road (a manoeuvre on flat asphalt) then gets a
stiff prior and the sensor's noise stays out of the map; a class-B road gets about class B's q.

The MAP heights minimise sum_k (h_{k+1} - h_k)^2 / (q D) + sum_j (y_j - a_j^T h)^2 / sigma_j^2,
the normal equations

    J h = b,   J = L^T L / (q D) + sum_j a_j a_j^T / sigma_j^2,  b = sum_j a_j y_j / sigma_j^2 (R.4)

with L the first difference. J is tridiagonal (each a_j has two neighbouring entries), so one
banded Cholesky solve gives both tracks (they share the points' positions). For this linear
Gaussian chain the MAP is the Rauch-Tung-Striebel smoother's mean (tests check both against
an independent least-squares solve and a scalar Kalman filter with RTS pass). The solve runs
once per new profile (5 Hz), over the profiles whose range still reaches the rear axle's
road; the cycles between only read the map.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solveh_banded

from controller.mpc.formulation import MpcFormulation
from controller.mpc.road_map import LookAheadPreview, RoadMap, WheelbasePreview
from plant.road import N0, road_class_gd
from plant.state import Measurement


@dataclass(frozen=True)
class SmootherSettings:
    """node_spacing: m, D of R.1; road_class: ISO 8608 class of the prior (R.2; the design
    road, class B); behind: m kept behind the rear axle (profiles and own points further back
    are dropped); max_profiles: most profiles in one solve (a standstill adds no road);
    own_road: the front tyres' road from the measured state as points of R.3 (off: it
    measured 0.6 points of az_w worse closed loop, docs/control.md "Headroom"), with
    state_noise (m): its error, measured on the true state (loaded truck, class B, 70 km/h:
    0.58 / 0.65 mm rms left / right, docs/control.md); own_points: most kept.
    adaptive_prior: q of Eq. R.1 from the last q_profiles profiles (Eq. R.5) instead of
    road_class, not below q_floor (m^2/m)."""

    node_spacing: float = 0.25
    road_class: str = "B"
    behind: float = 1.0
    max_profiles: int = 8
    own_road: bool = False
    state_noise: float = 0.0006
    own_points: int = 200
    adaptive_prior: bool = False
    q_floor: float = 1e-8
    q_profiles: int = 25

    def __post_init__(self) -> None:
        if not (self.node_spacing > 0 and self.behind >= 0 and self.max_profiles >= 1
                and self.state_noise > 0 and self.own_points >= 1 and self.q_floor > 0
                and self.q_profiles >= 1):
            raise ValueError(f"SmootherSettings: need node_spacing > 0, behind >= 0, "
                             f"max_profiles >= 1, state_noise > 0, own_points >= 1, "
                             f"q_floor > 0, q_profiles >= 1; got {self}")
        road_class_gd(self.road_class)  # raises RoadError naming a bad class


def random_walk_intensity(gd_n0: float, n0: float = N0) -> float:
    """q of Eq. R.2: the random walk with ISO 8608's w = 2 PSD.

    Args:
        gd_n0: Gd(n0), the PSD at n0, m^3.
        n0: the reference spatial frequency, cycles/m.

    Returns:
        q, m^2/m.
    """
    return 2.0 * math.pi ** 2 * gd_n0 * n0 ** 2


def squared_differences(heights: np.ndarray) -> tuple[float, int]:
    """(sum of the squared first differences along each track, m^2; their count) of one
    profile ``heights`` (tracks, n) m: the data of Eq. R.5."""
    d = np.diff(heights, axis=1)
    return float(np.sum(d * d)), int(d.size)


def intensity_of(parts: Iterable[tuple[float, int]], ds: float, sigma: float,
                 q_floor: float) -> float:
    """Eq. R.5 on ``parts`` = (sum of squared differences m^2, count) per profile, spacing
    ``ds`` m, noise ``sigma`` m: q (m^2/m), not below ``q_floor``."""
    total, n = 0.0, 0
    for sq, k in parts:
        total, n = total + sq, n + k
    return max((total / n - 2.0 * sigma ** 2) / ds, q_floor)


def smooth_heights(pos: np.ndarray, y: np.ndarray, s_lo: float, n_nodes: int, spacing: float,
                   q: float, sigma: float | np.ndarray) -> np.ndarray:
    """MAP node heights of Eq. R.4 on nodes s_lo + k spacing (m), k = 0..n_nodes-1.

    Args:
        pos: (n,) m, the points' positions, inside [s_lo, s_lo + (n_nodes - 1) spacing].
        y: (n, tracks) m, the points' heights.
        q: random-walk intensity of Eq. R.2, m^2/m.
        sigma: m, the points' noise, scalar or (n,).

    Returns:
        (n_nodes, tracks) m.
    """
    x = (pos - s_lo) / spacing
    k = np.minimum(np.floor(x).astype(np.int64), n_nodes - 2)
    f = x - k
    g = 1.0 - f
    w = np.broadcast_to(1.0 / np.square(sigma), pos.shape)
    diag = np.full(n_nodes, 2.0 / (q * spacing))
    diag[[0, -1]] = 1.0 / (q * spacing)
    wg, wf = w * g, w * f
    diag += np.bincount(k, wg * g, n_nodes) + np.bincount(k + 1, wf * f, n_nodes)
    off = np.full(n_nodes, -1.0 / (q * spacing))  # upper band, entry 0 unused
    off[1:] += np.bincount(k, wg * f, n_nodes - 1)
    b = np.empty((n_nodes, y.shape[1]))
    for c in range(y.shape[1]):
        b[:, c] = np.bincount(k, wg * y[:, c], n_nodes) + np.bincount(k + 1, wf * y[:, c],
                                                                      n_nodes)
    return solveh_banded(np.vstack([off, diag]), b, check_finite=False)


class SmoothedPreview(LookAheadPreview):
    """R from the preview sensor's profiles through the MAP road of Eq. R.4 (module
    docstring): every new profile is kept with its odometer position, the kept profiles (and
    with ``own_road`` the front tyres' own points) solved together, and the nodes written over
    the map's cells they span."""

    def __init__(self, ctrl: Any, height_noise: float,
                 settings: SmootherSettings | None = None, map_: RoadMap | None = None) -> None:
        if not (math.isfinite(height_noise) and height_noise > 0):
            raise ValueError(f"SmoothedPreview: the sensor's height_noise must be > 0 m, got "
                             f"{height_noise!r} (an exact sensor needs no smoothing: use "
                             f"LookAheadPreview)")
        super().__init__(ctrl, map_)
        self.smoother = st = settings or SmootherSettings()
        self.sigma = float(height_noise)
        self.q = random_walk_intensity(road_class_gd(st.road_class))
        self.behind = self.offsets[2] + 0.5 * self.slope_ds + st.behind  # m behind the front
        self._kept: deque[tuple[float, float, np.ndarray]] = deque(maxlen=st.max_profiles)
        self._sq: deque[tuple[float, int]] = deque(maxlen=st.q_profiles)  # Eq. R.5's data
        self.own = WheelbasePreview(ctrl, self.map) if st.own_road else None
        self._own_pts: deque[tuple[float, np.ndarray]] = deque(maxlen=st.own_points)

    def reset(self) -> None:
        """Clear the map, the kept profiles and the own points."""
        super().reset()
        self._kept.clear()
        self._sq.clear()
        self._own_pts.clear()
        if self.own is not None:
            self.own.reset()

    def road_forces(self, meas: Measurement, f: MpcFormulation) -> np.ndarray:
        """R (n_road_in,) of Eq. P.1 for the cycle of ``meas`` after taking its profile.

        Returns:
            The road forces over the preview, normalised by u_max (RoadMap.road_forces).
        """
        self.map.advance(float(meas.t), float(meas.speed))
        self.take_profile(meas)
        if self.own is not None:
            obs = self.own.observe(meas, f)
            if obs is not None:
                self._own_pts.append(obs)
        return self._forces(meas, f)

    def add_profile(self, s0: float, ds: float, heights: np.ndarray) -> None:
        """Keep a profile, solve Eq. R.4 over the kept ones and write the nodes into the map.

        Profiles that no longer reach the rear axle's road are dropped; the own points join the
        solve. A profile with the same heights as a kept one is that one re-dated (the daemon's
        wire dates one profile state by state): it replaces it, so one measurement never counts
        twice.

        Args:
            s0: odometer at the profile's time, m.
            ds: spacing of the profile's points, m.
            heights: (2, n) m, left and right track at s0 + j ds.
        """
        kept, own, st = self._kept, self._own_pts, self.smoother
        for i, p in enumerate(kept):
            if np.array_equal(p[2], heights):
                del kept[i]
                break
        else:  # a new measurement (not a re-dated copy)
            self._sq.append(squared_differences(heights))
        kept.append((s0, ds, heights))
        reach = self.map.s - self.behind
        while len(kept) > 1 and kept[0][0] + kept[0][1] * (kept[0][2].shape[1] - 1) < reach:
            kept.popleft()
        while own and own[0][0] < reach:
            own.popleft()
        pos = np.concatenate([p[0] + p[1] * np.arange(p[2].shape[1]) for p in kept]
                             + [np.array([o[0] for o in own])])
        y = np.concatenate([p[2] for p in kept] + [np.array([o[1] for o in own]).reshape(-1, 2).T],
                           axis=1).T
        sigma = np.full(pos.size, self.sigma)
        sigma[pos.size - len(own):] = st.state_noise
        D = st.node_spacing
        lo, hi = math.floor(pos.min() / D), math.ceil(pos.max() / D)
        n_nodes = max(hi - lo + 1, 2)
        q = intensity_of(self._sq, ds, self.sigma, st.q_floor) if st.adaptive_prior else self.q
        h = smooth_heights(pos, y, lo * D, n_nodes, D, q, sigma)
        self.map.write(lo * D, D, h.T)
