"""The soak's road: random-road segments, flat at both ends, cycled by the soak plant."""

from __future__ import annotations

import numpy as np

from hil.soak.config import FADE_OUT_S, N_ROADS, SEGMENT_S, SoakError


# -- road segments ------------------------------------------------------------------------------
def soak_segments(params, dt: float, segment: float = SEGMENT_S, n_roads: int = N_ROADS,
                  seed: int = 0, speed_kmh: float = 70.0) -> list:
    """``n_roads`` random-road Excitations of ``segment`` s, flat at both ends.

    Each is build_scenario('random-road', t_start=0.2 s) multiplied by a raised-cosine window
    w(t) over its last FADE_OUT_S (road' = w road, rate' = w rate + w' road), so consecutive
    segments join at zero height. The segment length is a whole number of control periods."""
    from dbc import database as dbm
    from plant.scenarios import build_scenario

    per = int(round(dbm.CYCLE / dt))
    n_cycles = max(int(round(segment / dbm.CYCLE)), 2 * int(FADE_OUT_S / dbm.CYCLE) + 10)
    t_start = 0.2
    out = []
    for i in range(n_roads):
        exc = build_scenario("random-road", params, dt, speed_kmh=speed_kmh, seed=seed + i,
                             duration=n_cycles * dbm.CYCLE - t_start + 1e-9, t_start=t_start)
        n = n_cycles * per + 1  # the last sample is the next segment's first instant
        if exc.t.size < n:
            raise SoakError(f"segment {segment:g} s: scenario grid too short ({exc.t.size} < {n})")
        t = exc.t[:n]
        tau = np.clip((t[-1] - t) / FADE_OUT_S, 0.0, 1.0)
        w = 0.5 * (1.0 - np.cos(np.pi * tau))
        dw = np.where(tau < 1.0, -0.5 * np.pi / FADE_OUT_S * np.sin(np.pi * tau), 0.0)
        road = exc.road[:n] * w[:, None]
        rate = exc.road_rate[:n] * w[:, None] + exc.road[:n] * dw[:, None]
        out.append(type(exc)(name=f"soak-road-{seed + i}", dt=exc.dt, t=t.copy(), road=road,
                             road_rate=rate, speed=exc.speed[:n].copy(),
                             accel=exc.accel[:n].copy(), steer=exc.steer[:n].copy(),
                             t_start=0.0))
    return out
