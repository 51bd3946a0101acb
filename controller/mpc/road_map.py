"""Where the MPC's preview R (controller/mpc/preview.py, Eq. P.1) comes from.

:class:`RoadMap` keeps the road height of the left and right wheel track along the travelled
distance s (m, the front axle's odometer, integrated from Measurement.speed) on a ring of cells
of ``cell`` metres. Two sources write into it:

* :class:`LookAheadPreview`: every new, valid ``Measurement.preview`` (plant/preview.py: heights
  at s_j = j ds ahead of the front axle at the profile's time t_p) is written at
  s(t_p) + s_j, each cell the mean of the profiles that saw it (``fuse``; road_estimate.py's
  SmoothedPreview, the mpc-preview default, writes the MAP road of the kept profiles instead).
* :class:`WheelbasePreview`: no sensor. The front tyres' road force is estimated every cycle
  from the one-step prediction error of the measured state (the least-squares fit of Eq. D.2 on
  the velocity rows, with the preview input E of Eq. P.1), turned into a height
  r = w / k_t (tyre damping neglected) and written at the front axle's position; the rear axle
  meets it a wheelbase later.

Both answer R the same way (:meth:`RoadMap.road_forces`): tyre l at time tau is at
s_l(tau) = s(t_i) + v (tau - t_i) - offset_l (offset 0 front, wheelbase rear); its road force is
w = k_t r + c_t r' with r the map's height there and r' = v dr/ds (the map's slope over one
profile spacing); unknown points hold the nearest known height of the same tyre's sequence,
a tyre with none gets r = 0 (the thesis's r = 0, Eq. 3.3).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from controller.mpc.formulation import MpcFormulation
from plant.state import Measurement

TRACK_OF_TYRE = np.array([0, 1, 0, 1])  # FL, FR, RL, RR -> left (0) / right (1) track
SAME_PROFILE_S = 0.1  # s, re-dated copies of one profile (half the wire's 0.2 s period)


class RoadMap:
    """Road heights (m) of two tracks on a ring of ``n_cells`` cells of ``cell`` m, and the
    odometer s(t) (m) of the front axle with the last ``history_s`` seconds of (t, s)."""

    fuse_max = 8  # measurements a fused cell averages over (write)

    def __init__(self, cell: float = 0.05, length: float = 64.0,
                 history_s: float = 1.0) -> None:
        if not (cell > 0 and length > 2 * cell and history_s > 0):
            raise ValueError(f"RoadMap: need cell > 0, length > 2 cell, history_s > 0; got "
                             f"{cell}, {length}, {history_s}")
        self.cell = cell
        self.n_cells = int(math.ceil(length / cell))
        self.history_s = history_s
        self.reset()

    def reset(self) -> None:
        """Forget every height and the odometer (s = 0)."""
        self.h = np.full((2, self.n_cells), np.nan)
        self.count = np.zeros(self.n_cells)  # measurements fused into each cell (write)
        self.stamp = np.full(self.n_cells, -1, dtype=np.int64)  # absolute cell index held
        self.t: float | None = None
        self.s = 0.0
        self.v = 0.0
        self._hist: deque[tuple[float, float]] = deque()

    def advance(self, t: float, speed: float) -> None:
        """Odometer to time ``t`` (s) at ``speed`` (m/s), trapezoidal."""
        if self.t is not None and t > self.t:
            self.s += 0.5 * (self.v + speed) * (t - self.t)
        self.t, self.v = t, speed
        hist = self._hist
        hist.append((t, self.s))
        while hist and hist[0][0] < t - self.history_s:
            hist.popleft()

    def s_at(self, t: float) -> float | None:
        """Odometer (m) at an earlier time ``t`` (s).

        Linear between the kept samples, extrapolated at the current speed up to ``history_s``
        before the oldest one (a profile dated before the controller's first state).

        Returns:
            s(t), m; None if t is older still.
        """
        hist = self._hist
        if not hist or t < hist[0][0] - self.history_s:
            return None
        if t < hist[0][0]:
            return hist[0][1] - self.v * (hist[0][0] - t)
        if t >= hist[-1][0]:
            return hist[-1][1] + self.v * (t - hist[-1][0])
        ts = np.fromiter((h[0] for h in hist), float, len(hist))
        ss = np.fromiter((h[1] for h in hist), float, len(hist))
        return float(np.interp(t, ts, ss))

    def write(self, s0: float, ds: float, heights: np.ndarray, fuse: bool = False) -> None:
        """Write a profile onto the cells it spans (linear interpolation).

        With ``fuse`` a cell that already holds this stretch of road keeps the mean of the last
        ``fuse_max`` measurements of it (independent height noise shrinks as 1/sqrt(count)),
        else the new value replaces it.

        Args:
            s0: odometer of the first point, m.
            ds: spacing of the points, m.
            heights: (2, n) m, left and right track at s0 + j ds.
        """
        n = heights.shape[1]
        c0 = int(math.ceil(s0 / self.cell - 1e-9))  # cells on the profile's ends count
        c1 = int(math.floor((s0 + (n - 1) * ds) / self.cell + 1e-9))
        if c1 < c0:
            c1 = c0 = int(round(s0 / self.cell))
        cells = np.arange(c0, c1 + 1)
        pos = np.clip((cells * self.cell - s0) / ds, 0.0, n - 1.0)
        idx = cells % self.n_cells
        grid = np.arange(n, dtype=float)
        seen = self.stamp[idx] == cells
        count = np.where(seen, self.count[idx], 0) if fuse else np.zeros(idx.size)
        gain = 1.0 / (count + 1.0)
        for track in (0, 1):
            new = np.interp(pos, grid, heights[track])
            old = np.where(seen, self.h[track, idx], new)
            self.h[track, idx] = old + gain * (new - old)
        self.count[idx] = np.minimum(count + 1, self.fuse_max - 1)
        self.stamp[idx] = cells

    def heights(self, s: np.ndarray, track: np.ndarray) -> np.ndarray:
        """Heights (m) at positions ``s`` (m) on ``track`` (0 left, 1 right; same shape as s).

        Returns:
            Same shape as s; NaN where unknown.
        """
        x = s / self.cell
        c = np.floor(x).astype(np.int64)
        frac = x - c
        i0, i1 = c % self.n_cells, (c + 1) % self.n_cells
        h0 = np.where(self.stamp[i0] == c, self.h[track, i0], np.nan)
        h1 = np.where(self.stamp[i1] == c + 1, self.h[track, i1], np.nan)
        h = h0 + frac * (h1 - h0)
        h = np.where(frac < 1e-9, h0, h)  # on a cell: its own value (the next may be unknown)
        return np.where(frac > 1 - 1e-9, h1, h)

    def road_forces(self, meas: Measurement, f: MpcFormulation, offsets: np.ndarray,
                    k_t: np.ndarray, c_t: np.ndarray, slope_ds: float) -> np.ndarray:
        """R of Eq. P.1 for the cycle of ``meas`` from the map (module docstring).

        Args:
            f: the formulation (tau_c, Ts, Np, u_max).
            offsets: (4,) m behind the front axle, FL FR RL RR.
            k_t: (4,) tyre stiffness, N/m.
            c_t: (4,) tyre damping, N s/m.
            slope_ds: base of the road-rate difference quotient, m.

        Returns:
            (n_road_in,) = (4 (Np + 1),) road forces normalised by u_max, block 0 for
            [t_i, t_i + tau_c], FL FR RL RR within a block.
        """
        st = f.settings
        tau = np.concatenate([[0.5 * st.tau_c], st.tau_c + (np.arange(f.n_preview) + 0.5) * st.ts])
        v = self.v
        s = self.s + v * tau[:, None] - offsets[None, :]  # (Np+1, 4)
        n = s.shape[0]
        shifts = np.array([0.0, 0.5 * slope_ds, -0.5 * slope_ds])[:, None, None]
        pts = (s[None] + shifts).reshape(3 * n, 4)  # here, ahead, behind: one map lookup
        h = self.heights(pts, np.broadcast_to(TRACK_OF_TYRE, pts.shape))
        # the three lookups side by side as columns, so one hold-fill does them all
        filled = _hold_fill(h.reshape(3, n, 4).transpose(1, 0, 2).reshape(n, 12))
        r, r_ahead, r_back = filled.reshape(n, 3, 4).transpose(1, 0, 2)
        rate = v * (r_ahead - r_back) / slope_ds
        return ((k_t * r + c_t * rate) / f.u_max).ravel()


def _hold_fill(r: np.ndarray) -> np.ndarray:
    """NaNs of each column replaced by the nearest earlier known value, leading ones by the
    first known, all-NaN columns by 0 (all columns at once: a per-cycle path)."""
    known = ~np.isnan(r)
    if known.all():
        return r.copy()
    rows = np.arange(r.shape[0])[:, None]
    last = np.maximum.accumulate(np.where(known, rows, -1), axis=0)
    last = np.where(last < 0, np.argmax(known, axis=0)[None, :], last)  # leading: the first
    out = np.take_along_axis(r, last, axis=0)
    out[:, ~known.any(axis=0)] = 0.0
    return out


class _MapPreview:
    """Shared part of the two sources: the map, the tyres' offsets and coefficients."""

    slope_ds = 0.5  # m, base of the road-rate difference quotient

    def __init__(self, ctrl: Any, map_: RoadMap | None = None) -> None:
        m = ctrl.model
        self.map = map_ or RoadMap()
        wb = ctrl.params.geometry.wheelbase
        self.offsets = np.array([0.0, 0.0, wb, wb])
        self.k_t, self.c_t = m.k_pars[:4].copy(), m.b_pars(0.0)[:4].copy()

    def reset(self) -> None:
        """Clear the map."""
        self.map.reset()

    def _forces(self, meas: Measurement, f: MpcFormulation) -> np.ndarray:
        return self.map.road_forces(meas, f, self.offsets, self.k_t, self.c_t, self.slope_ds)


class LookAheadPreview(_MapPreview):
    """R from the preview sensor's profiles (Measurement.preview), each stretch of road the
    mean of the profiles that saw it (``fuse``; RoadMap.write)."""

    fuse = True

    def __init__(self, ctrl: Any, map_: RoadMap | None = None) -> None:
        super().__init__(ctrl, map_)
        self._last: tuple[float, np.ndarray] | None = None  # (t, heights) last written
        self.profiles = 0  # profiles written since reset
        self.too_old = 0  # profiles older than the odometer history (not written)

    def reset(self) -> None:
        """Clear the map, the last profile and the counters."""
        super().reset()
        self._last = None
        self.profiles = self.too_old = 0

    def road_forces(self, meas: Measurement, f: MpcFormulation) -> np.ndarray:
        """R (n_road_in,) of Eq. P.1, normalised, for ``meas`` after taking its profile."""
        self.map.advance(float(meas.t), float(meas.speed))
        self.take_profile(meas)
        return self._forces(meas, f)

    def take_profile(self, meas: Measurement) -> None:
        """Add ``meas.preview`` (add_profile) if it is a new, valid profile."""
        m = self.map
        pv = getattr(meas, "preview", None)
        # a profile is new unless its heights are the last one's and its date is within
        # SAME_PROFILE_S of it (the daemon's wire re-dates one profile at every state, so its
        # t moves a little; a flat road measured again later has the same heights)
        if pv is not None and pv.valid and not (
                self._last is not None and abs(pv.t - self._last[0]) < SAME_PROFILE_S
                and np.array_equal(pv.heights, self._last[1])):
            self._last = (pv.t, pv.heights)
            s0 = m.s_at(pv.t)
            if s0 is None:
                self.too_old += 1
            else:
                self.add_profile(s0, pv.ds, pv.heights)
                self.profiles += 1

    def add_profile(self, s0: float, ds: float, heights: np.ndarray) -> None:
        """Write a new profile measured at odometer ``s0`` (m): heights (2, n) m at s0 + j ds."""
        self.map.write(s0, ds, heights, fuse=self.fuse)


class WheelbasePreview(_MapPreview):
    """R without a sensor: the front tyres' road, estimated from the measured state, mapped for
    the rear axle (module docstring). The estimate over [t_{i-1}, t_i] is the least-squares fit
    w^ = P (x_i - x^_i(0)) of Eq. D.2 with E = MpcFormulation.E_cycle (the cycle's response to a
    held road force) on the 11 velocity rows; x^_i(0) is the prediction from the controller's
    augmented state at t_{i-1} and the commands acting over the cycle."""

    def __init__(self, ctrl: Any, map_: RoadMap | None = None) -> None:
        super().__init__(ctrl, map_)
        f = ctrl.formulation
        self.ctrl = ctrl
        self.A1 = f._A_rest @ f.A_tau
        self.Bp = f._A_rest @ f.B_tau  # u_{i-2}, acting from t_{i-1}
        self.Bc = f._B_rest  # u_{i-1}, acting from t_{i-1} + tau_c
        self.P = np.linalg.pinv(f.E_cycle[11:22])  # (4, 11)
        self.ts = f.settings.ts
        self.reset()

    def reset(self) -> None:
        """Clear the map, the previous state and command and the front estimate."""
        super().reset()
        self._xa_prev: np.ndarray | None = None
        self._u_pp = np.zeros(4)
        self._last: tuple[float, np.ndarray] | None = None  # (s, front heights (2,))
        self.w_front = np.zeros(2)  # last estimate of the front road forces, N

    def road_forces(self, meas: Measurement, f: MpcFormulation) -> np.ndarray:
        """R (n_road_in,) of Eq. P.1, normalised, for ``meas`` after its front estimate."""
        self.map.advance(float(meas.t), float(meas.speed))
        self.observe(meas, f)
        return self._forces(meas, f)

    def observe(self, meas: Measurement, f: MpcFormulation) -> tuple[float, np.ndarray] | None:
        """This cycle's front road estimate (Eq. D.2), written into the map.

        Args:
            meas: the cycle's measurement (the map's odometer already at meas.t).
            f: the controller's formulation.

        Returns:
            (s_mid (m), heights (2,) m, left and right) at the middle of the last cycle; None
            without one (the first state, a non-finite one).
        """
        m, ctrl = self.map, self.ctrl
        x = np.asarray(meas.x, dtype=float)
        u_prev_n = ctrl._u_prev / f.u_max  # u_{i-1}
        obs = None
        if self._xa_prev is not None and np.isfinite(x).all():
            pred = self.A1 @ self._xa_prev + self.Bp @ self._u_pp + self.Bc @ u_prev_n
            w = self.P @ (x - pred[:22])[11:22] * f.u_max  # N, the cycle's road forces
            self.w_front = w[:2]
            s_mid = m.s - 0.5 * m.v * self.ts
            h = w[:2] / self.k_t[:2]
            if self._last is not None and s_mid > self._last[0]:
                s0, h0 = self._last
                m.write(s0, s_mid - s0, np.stack([h0, h], axis=1))
            self._last = obs = (s_mid, h)
        self._xa_prev = np.concatenate([x, ctrl._z[:f.nx - 22]]) if np.isfinite(x).all() \
            else None
        self._u_pp = u_prev_n.copy()
        return obs
