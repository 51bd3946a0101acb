"""Road profiles as functions of distance: ISO 8608 random roads (two correlated tracks) and bumps.

A profile is a function of the longitudinal road coordinate x (m). A wheel whose axle sits
``offset`` metres behind the tractor front axle is at road coordinate ``s(t) - offset`` when the
front axle has travelled ``s(t)``; at constant speed v the rear wheels therefore see exactly the
front profile delayed by offset / v (thesis 4.1.1: rear axles follow the front track).

ISO 8608 (notes 3.1): displacement PSD Gd(n) = Gd(n0) * (n / n0)^-w, n0 = 0.1 cycles/m, w = 2,
Gd(n0) = the geometric mean of the class, 4^(k+1) * 1e-6 m^3 for class index k = 1 (A) .. 8 (H).
Synthesis (notes 3.2a): z(x) = sum_i sqrt(2 Gd(n_i) dn) cos(2 pi n_i x + phi_i) with phases
uniform on [0, 2 pi). The frequencies lie on the uniform grid n_i = i / L_p of an FFT of period
L_p, so the sum is evaluated exactly (to rounding) by one inverse real FFT on a fine x grid; the
slope dz/dx comes from the same spectrum times i 2 pi n. Between grid points we interpolate
linearly on a grid at least 40 points per shortest wavelength (error < 0.3 %).

Left/right (notes 3.3): isotropic surface (Kamash & Robson 1978); for w = 2 the normalised
cross-spectrum of two tracks B apart is gamma(n) = 2 pi n B K1(2 pi n B) (real; its square is the
magnitude-squared coherence). The right track uses the same amplitudes with phases
psi_i = phi_i +- arccos(gamma_i) (random sign per line): each line then has exactly the PSD of
the left track and the cross-spectrum A_i^2/2 (gamma_i +- j sqrt(1 - gamma_i^2)), whose expected
value is gamma_i G. Compared with the mixing form of notes 3.3, z_R = sum A_i [gamma_i
cos(theta_i + phi_i) + sqrt(1 - gamma_i^2) cos(theta_i + psi_i)], it has the same expected
spectra but no random scatter of the right track's line amplitudes.
Both tracks follow two lines B apart; every axle (tractor and trailer) runs in these two lines
(straight driving; the small track-width differences between axles are neglected).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import k1

from plant.params.loader import TruckParams

N0 = 0.1  # cycles/m, ISO 8608 reference spatial frequency
WAVINESS = 2.0  # ISO 8608 waviness w
ROAD_CLASSES: tuple[str, ...] = ("A", "B", "C", "D", "E", "F", "G", "H")
# Geometric-mean Gd(n0) per class, m^3 (notes 3.1; NOT the upper limits, see the pitfalls there).
GD_N0: dict[str, float] = {c: 4.0 ** (k + 1) * 1e-6 for k, c in enumerate(ROAD_CLASSES, start=1)}
# Default synthesis band, cycles/m. 0.011-2.83 c/m is the usual ISO 8608 band (notes 3.1);
# wavelengths below ~0.35 m are filtered out by the tyre contact patch (~0.2-0.3 m long) anyway.
N_MIN = 0.011
N_MAX = 2.83

BUMP_HEIGHT = 0.08  # m, peak-to-peak of the raised half-cosine (thesis 4.1.1)
# Bump length along the road, m. The thesis gives no length; Fig. 4.2 shows the bump lasting
# about 0.1 s, which at the 70 km/h of the other load cases (19.4 m/s) is ~2 m. A 2 m long
# 80 mm obstacle (an object lying across the road, seen through the tyre's enveloping) is our
# documented choice; see docs/evaluation.md.
BUMP_LENGTH = 2.0


class RoadError(ValueError):
    """Invalid road option (class, band, length, ...)."""


def road_class_gd(road_class: str) -> float:
    """Gd(n0) of an ISO 8608 class (the geometric mean of the class).

    Args:
        road_class: 'A'..'H' (case and surrounding blanks ignored).

    Returns:
        Gd(n0), m^3, at n0 = N0 = 0.1 cycles/m.
    """
    key = str(road_class).strip().upper()
    if key not in GD_N0:
        raise RoadError(f"road class {road_class!r} is not an ISO 8608 class "
                        f"(valid: {', '.join(ROAD_CLASSES)})")
    return GD_N0[key]


def iso8608_psd(n: np.ndarray | float, road_class: str = "B") -> np.ndarray:
    """One-sided ISO 8608 displacement PSD Gd(n) = Gd(n0) (n / n0)^-w, w = 2.

    Args:
        n: spatial frequency, cycles/m (any shape).
        road_class: 'A'..'H'.

    Returns:
        Gd(n), m^3 (= m^2 per cycle/m), of n's shape.
    """
    n = np.asarray(n, dtype=float)
    return road_class_gd(road_class) * (n / N0) ** (-WAVINESS)


def isotropic_coherence(n: np.ndarray | float, track_width: float) -> np.ndarray:
    """Normalised L/R cross-spectrum gamma(n) = 2 pi n B K1(2 pi n B) (isotropic road, w = 2).

    gamma -> 1 as n -> 0 (long waves hit both tracks alike) and decays to ~0 for n*B >> 1.

    Args:
        n: spatial frequency, cycles/m (any shape).
        track_width: B, distance between the two tracks, m.

    Returns:
        gamma, of n's shape, clipped to [0, 1].
    """
    n = np.asarray(n, dtype=float)
    arg = 2.0 * np.pi * n * float(track_width)
    with np.errstate(invalid="ignore", over="ignore"):
        g = np.where(arg > 0, arg * k1(np.maximum(arg, 1e-300)), 1.0)
    return np.clip(g, 0.0, 1.0)


@dataclass(frozen=True)
class TwoTrackRoad:
    """A sampled two-track road: heights and slopes on the grid x[j] = x0 + j * dx (m).

    height(x, side) and slope(x, side) interpolate linearly; outside the grid the road is flat
    (height 0, slope 0). side 0 = left, 1 = right.
    """

    x0: float
    dx: float
    z: np.ndarray  # (2, M) m
    dzdx: np.ndarray  # (2, M) m/m

    @property
    def length(self) -> float:
        """Length of the grid, m (the last point is at x0 + length)."""
        return self.dx * (self.z.shape[1] - 1)

    def _interp(self, arr: np.ndarray, x: np.ndarray, side: int) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        grid = self.x0 + self.dx * np.arange(arr.shape[1])
        return np.interp(x, grid, arr[side], left=0.0, right=0.0)

    def height(self, x: np.ndarray, side: int) -> np.ndarray:
        """Road height of track ``side`` (0 = left, 1 = right), linear between grid points.

        Args:
            x: road coordinates, m (any shape).

        Returns:
            Height, m, of x's shape (0 outside the grid).
        """
        return self._interp(self.z, x, side)

    def slope(self, x: np.ndarray, side: int) -> np.ndarray:
        """Road slope dz/dx of track ``side`` (0 = left, 1 = right); road rate = slope * speed.

        Args:
            x: road coordinates, m (any shape).

        Returns:
            Slope, m/m, of x's shape (0 outside the grid).
        """
        return self._interp(self.dzdx, x, side)


def _grid_step(n_max: float, dx: float | None) -> float:
    """Grid step: 40 points per shortest wavelength by default; a given dx must resolve n_max."""
    if dx is None:
        return 1.0 / (40.0 * n_max)
    if not 0 < dx < 0.5 / n_max:
        raise RoadError(f"grid step dx={dx!r} m must be positive and below 1/(2 n_max) = "
                        f"{0.5 / n_max:.4g} m")
    return float(dx)


def iso8608_road(length: float, *, road_class: str = "B", track_width: float = 2.0, seed: int = 0,
                 n_min: float = N_MIN, n_max: float = N_MAX, dx: float | None = None,
                 coherent: bool = True) -> TwoTrackRoad:
    """Synthesise a two-track ISO 8608 road of at least ``length`` starting at x = 0.

    The profile is periodic with period L_p >= length + 1/n_min, so every frequency of the band
    is represented.

    Args:
        length: m.
        road_class: 'A'..'H'.
        track_width: B, m: sets the L/R coherence.
        seed: of numpy's default_rng (a reproducible road).
        n_min, n_max: synthesis band, cycles/m.
        dx: grid step, m, below 1/(2 n_max) (default: 40 points per shortest wavelength).
        coherent: False gives independent tracks.
    """
    gd0 = road_class_gd(road_class)
    if not (np.isfinite(length) and length > 0):
        raise RoadError(f"road length must be positive, got {length!r} m")
    if not 0 < n_min < n_max:
        raise RoadError(f"need 0 < n_min < n_max, got n_min={n_min!r}, n_max={n_max!r} cycles/m")
    if track_width <= 0:
        raise RoadError(f"track width must be positive, got {track_width!r} m")
    step = _grid_step(n_max, dx)
    period = float(length) + 1.0 / n_min
    m = int(2 ** np.ceil(np.log2(period / step)))  # FFT size (power of two, fast)
    period = m * step
    dn = 1.0 / period
    k = np.arange(m // 2 + 1)
    n = k * dn
    band = (n >= n_min) & (n <= n_max)
    amp = np.zeros_like(n)
    amp[band] = np.sqrt(2.0 * gd0 * (n[band] / N0) ** (-WAVINESS) * dn)
    rng = np.random.default_rng(seed)
    phi = rng.uniform(0.0, 2.0 * np.pi, size=n.shape)
    sign = rng.choice([-1.0, 1.0], size=n.shape)
    gamma = isotropic_coherence(n, track_width) if coherent else np.zeros_like(n)
    psi = phi + sign * np.arccos(gamma)
    # irfft: x_j = sum_k (2/m) Re(X_k e^{i 2 pi k j / m}) for 0 < k < m/2,
    # so X_k = (m/2) A e^{i phi}.
    left = 0.5 * m * amp * np.exp(1j * phi)
    right = 0.5 * m * amp * np.exp(1j * psi)
    spec = np.vstack([left, right])
    deriv = spec * (1j * 2.0 * np.pi * n)
    z = np.fft.irfft(spec, n=m, axis=1)
    dzdx = np.fft.irfft(deriv, n=m, axis=1)
    keep = min(m, int(np.ceil(length / step)) + 2)
    return TwoTrackRoad(x0=0.0, dx=step, z=z[:, :keep], dzdx=dzdx[:, :keep])


def sum_of_sinusoids(x: np.ndarray, n: np.ndarray, amp: np.ndarray,
                     phase: np.ndarray) -> np.ndarray:
    """Direct evaluation sum_i amp_i cos(2 pi n_i x + phase_i) (reference for tests).

    Args:
        x: (M,) road coordinates, m.
        n: (K,) spatial frequencies, cycles/m; amp: (K,) amplitudes, m; phase: (K,) rad.

    Returns:
        (M,) heights, m.
    """
    x = np.asarray(x, dtype=float)
    return np.cos(2.0 * np.pi * np.outer(x, n) + phase) @ amp


def bump_profile(x: np.ndarray, *, start: float, length: float = BUMP_LENGTH,
                 height: float = BUMP_HEIGHT) -> tuple[np.ndarray, np.ndarray]:
    """Raised half-cosine bump (thesis 4.1.1) at road coordinates x.

    z = height/2 * (1 - cos(2 pi (x - start) / length)) for start <= x <= start + length, else 0:
    rises smoothly from 0 to ``height`` (default 80 mm) and back, with continuous slope.

    Args:
        x: road coordinates, m (any shape).
        start, length: where the bump begins and its length along the road, m.
        height: peak height, m.

    Returns:
        (z in m, slope dz/dx in m/m), each of x's shape.
    """
    if length <= 0 or height < 0:
        raise RoadError(f"bump needs length > 0 and height >= 0, got {length!r} m, {height!r} m")
    x = np.asarray(x, dtype=float)
    u = (x - start) / length
    inside = (u >= 0.0) & (u <= 1.0)
    z = np.where(inside, 0.5 * height * (1.0 - np.cos(2.0 * np.pi * u)), 0.0)
    dz = np.where(inside, 0.5 * height * 2.0 * np.pi / length * np.sin(2.0 * np.pi * u), 0.0)
    return z, dz


def axle_offsets(params: TruckParams) -> np.ndarray:
    """Distance of each axle behind the tractor front axle.

    Trailer axle group centre = fifth wheel + kingpin_to_axles; its three axles are one
    axle_spacing apart around that centre (straight driving, articulation angle 0).

    Returns:
        (5,) m: front, drive, trailer 1..3.
    """
    g, tr = params.geometry, params.trailer
    centre = g.fifth_wheel_x + tr.kingpin_to_axles
    return np.array([0.0, g.wheelbase, centre - tr.axle_spacing, centre, centre + tr.axle_spacing])


def wheel_offsets(params: TruckParams) -> tuple[np.ndarray, np.ndarray]:
    """Where each wheel runs, in WHEEL_NAMES order (plant/excitation.py).

    Returns:
        (offsets, sides), each (10,): m behind the front axle; track 0 = left, 1 = right.
    """
    axles = axle_offsets(params)
    return np.repeat(axles, 2), np.tile([0, 1], axles.size)


def fade_in(x: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Raised-cosine taper 0 -> 1 over 0 <= x <= length and its derivative.

    Used to start a random road without a height step at x = 0 (the truck leaves a flat road).

    Args:
        x: road coordinates, m (any shape).
        length: taper length, m (<= 0: a step at x = 0).

    Returns:
        (w, dw/dx in 1/m), each of x's shape.
    """
    x = np.asarray(x, dtype=float)
    if length <= 0:
        return (x >= 0).astype(float), np.zeros_like(x)
    u = np.clip(x / length, 0.0, 1.0)
    w = 0.5 * (1.0 - np.cos(np.pi * u))
    dw = np.where((x > 0) & (x < length), 0.5 * np.pi / length * np.sin(np.pi * u), 0.0)
    return w, dw
