"""Synthetic bus traffic from a simple simulated state stream (for fixtures, demos and tests).

Not the plant: each state is a sum of sines (body ~1.5 Hz, axles ~10 Hz) with amplitudes well
inside the DBC ranges, and the controller answers every state with the passive law
u = -clip(c_pass * v, +-F_b) (c_pass = 15 kN*s/m, blow-off F_b = 15 kN: the passive reference
damper of tractor_semitrailer.yaml, digressive), quantised on the wire,
``latency`` after the state. Damper status at 20 Hz, controller status at 10 Hz, as in the DBC.

    python -m dbc.traffic tests/fixtures/traffic_1s.log [--duration 1.0]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import (
    Codec,
    CommandMode,
    ControllerStatus,
    DamperCommand,
    DamperMode,
    DamperStatus,
    TruckStateFrame,
)
from dbc.logs import write_messages
from plant.state import DEFL_RATE, N_STATES

C_PASSIVE = 15.0e3  # N*s/m, passive reference damper (tractor_semitrailer.yaml front_damping)
F_BLOWOFF = 15.0e3  # N, its blow-off force (tractor_semitrailer.yaml damper_blowoff_force)
# Amplitude per state (STATE_NAMES order): deflections, cab, twist, axles; then rates.
_AMP = np.array([0.03, 0.03, 0.035, 0.035, 0.02, 0.02, 0.015, 0.01, 0.02, 0.02, 0.025,
                 0.6, 0.6, 0.7, 0.7, 0.2, 0.2, 0.15, 0.1, 0.8, 0.8, 1.0])


def simulated_state(k: int, dt: float = dbm.CYCLE, seed: int = 0) -> TruckStateFrame:
    """State of cycle k: deterministic sums of sines, rates roughly consistent with positions."""
    rng = np.random.default_rng(seed)
    f = rng.uniform(1.0, 12.0, N_STATES)
    ph = rng.uniform(0, 2 * np.pi, N_STATES)
    t = k * dt
    x = _AMP * np.sin(2 * np.pi * f * t + ph)
    return TruckStateFrame(seq=k, x=x, speed=19.4 + 0.5 * np.sin(0.5 * t), timestamp=t)


def simulated_traffic(duration: float = 1.0, latency: float = 6e-4, t0: float = 1.7e9,
                      codec: Codec | None = None, seed: int = 0,
                      channel: str = "vcan0") -> list[can.Message]:
    """All frames of ``duration`` s of a healthy loop, in bus order, with timestamps."""
    plant, ctrl = codec or Codec(), Codec()
    n = int(round(duration / dbm.CYCLE))
    out: list[can.Message] = []
    misses = fallbacks = 0
    applied = np.zeros(4)
    for k in range(n):
        t = t0 + k * dbm.CYCLE
        st = simulated_state(k, seed=seed)
        frames = plant.encode_state(st)
        for i, m in enumerate(frames):
            m.timestamp = t + i * 3.2e-4  # 160 bits at 500 kbit/s per frame
        out += frames
        q = ctrl.quantize_state(st)  # the controller sees what was sent
        cmd = DamperCommand(seq=q.seq, forces=-C_PASSIVE * q.x[DEFL_RATE],
                            mode=CommandMode.PASSIVE)
        cmd.forces = np.clip(cmd.forces, -F_BLOWOFF, F_BLOWOFF)
        out.append(ctrl.encode_command(cmd, timestamp=frames[-1].timestamp + latency))
        applied = ctrl.quantize_command(cmd).forces
        if k % 10 == 9:
            out.append(plant.encode_damper_status(
                DamperStatus(forces=applied, saturated=np.abs(applied) >= F_BLOWOFF,
                             mode=DamperMode.COMMANDED), timestamp=t + 3.5e-3))
        if k % 20 == 19:
            out.append(ctrl.encode_controller_status(
                ControllerStatus(mode=CommandMode.PASSIVE, solve_time=1.2e-4,
                                 solve_time_max=2.5e-4, deadline_misses=misses,
                                 fallbacks=fallbacks), timestamp=t + 4.0e-3))
    out.sort(key=lambda m: m.timestamp)
    for m in out:
        m.channel = channel
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("output", type=Path, help="log file (.log = candump -L, .asc, .blf, ...)")
    p.add_argument("--duration", type=float, default=1.0, help="seconds of traffic")
    args = p.parse_args(argv)
    n = write_messages(args.output, simulated_traffic(args.duration))
    print(f"wrote {n} frames to {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
