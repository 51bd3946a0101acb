"""The daemon's wire on a truck's own sensors (issue 20; docs/estimation.md, docs/dbc.md).

``SensorWire`` is a :class:`~controller.daemon.wire.DbcWire` that assembles the sensor frames
(dbc/sensors.py: SensorHeights, SensorAxleAccel, SensorChassisAccel, ACCS every 5 ms, CCVS1
every 100 ms) instead of the five TruckState frames. Each complete cycle of readings goes
through the estimator (controller/estimation/online.py; a reading beyond its sensor's range
or on a rail is given to it as missing) and the sensor monitor
(controller/estimation/monitor.py); the StateEvent the loop gets carries the estimate as its
state, and the monitor's findings as input faults (``sensor_<kind>``) with the sensors named
in ``StateEvent.sensors``. Everything after it (plausibility, watchdog, the solver, the
passivity check against the estimated damper velocity) is the state wire's path unchanged.

After a sensor fault the estimate is not trusted for ``settle_cycles`` more cycles (default 40,
0.2 s): those states carry the input fault ``sensor_settling``, so they are not answered
either (the damper ECU's own law holds) and the watchdog's recovery starts after them: right
after a fault the velocity estimate can still be off by more than the safety band, and a
recovering passive answer taken at it could be active at the true velocity.

A sensor cycle lost on the way (a frame dropped, or given up incomplete by the assembler) is a
step the estimator would otherwise skip: one step behind, its damper velocity estimate is off
by the velocity change over a period (~0.1 m/s on the random road, decaying over ~25 cycles),
far outside the safety band. So each cycle the counter says is missing, up to
:data:`MAX_BRIDGED` in a row, is bridged by a step on readings interpolated linearly between
the cycles either side of the gap, with the force acting then (a step on no readings would
keep the front end integrating the last acceleration: ~0.04 m/s off; over two lost cycles
the interpolation is ~0.06 m/s off). A longer gap, or a silence long enough for the 15-value
counter to have wrapped (:func:`bridge_gap`), cannot be bridged: the estimate then settles
for ``settle_cycles`` as after a sensor fault. docs/estimation.md has the measurements.

The estimator's input is the force acting over the last cycle: the damper ECU applies
command n at t_n + tau_c (timing.actuation_delay), tau_c / Ts = q + f (q whole, 0 <= f < 1),
so over [t_{k-1}, t_k) the command that answered cycle k - 1 - q acts for the share 1 - f and
the one before it for the share f; the estimator gets their time-weighted mean (its input
is held over the cycle, first-order exact in Ts). The loop reports every state-answering
command it sent (:meth:`SensorWire.commanded`); where none was sent, or the ECU was asked to
use its own fail-safe law, the estimator takes that law (-c_fs v at the estimated velocity).
"""

from __future__ import annotations

import math

import numpy as np

from controller.daemon import watchdog as W
from controller.daemon.wire import DbcWire, StateEvent
from controller.estimation.monitor import MonitorSettings, SensorMonitor
from controller.estimation.online import make_estimator
from plant.params import TruckParams
from plant.sensors.params import SensorParams
from plant.state import DEFL_RATE, Measurement

MAX_BRIDGED = 1  # lost sensor cycles in a row the estimator steps through (interpolated)


def bridge_gap(last_seq: int | None, last_t: float, seq: int, t: float, period: float | None,
               modulus: int) -> int | None:
    """Sensor cycles lost between the last cycle and this one, if the estimator can bridge them.

    Args:
        last_seq, last_t: counter and bus time (s) of the last cycle (None: no cycle yet).
        seq, t: counter and bus time (s) of this cycle.
        period: s, the sensor frame period (None: bus time is not real time, as in lockstep,
            where the plant waits for answers; only the counter counts).
        modulus: the counter's modulus (15).

    Returns:
        0..MAX_BRIDGED cycles to predict through; None when the gap cannot be bridged: more than
        MAX_BRIDGED lost, or so long a silence (a whole counter turn, ``modulus`` - 1 periods
        beyond the counter's gap) that the counter may have wrapped.
    """
    if last_seq is None:
        return 0
    gap = (seq - last_seq - 1) % modulus
    if gap > MAX_BRIDGED or (period is not None and t - last_t > (gap + modulus) * period):
        return None
    return gap


class SensorWire(DbcWire):
    """DbcWire on sensor frames with the estimator in it (module docstring).

    Args:
        params: the truck the estimator's design model is built on (the daemon's
            controller.params).
        sensors: the sensor set; its frame period must be ``period``.
        period: s, the control period (timing.period).
        actuation_delay: s, tau_c.
        monitor: the sensor monitor's thresholds (default MonitorSettings()).
        settle_cycles: cycles the estimate is not trusted after a sensor fault or a gap.
        clocked: the bus time is real time (False in lockstep: a silence then says nothing
            about lost cycles, :func:`bridge_gap`).

    Raises:
        ValueError: the frame period is not ``period``, or settle_cycles < 0.
    """

    def __init__(self, params: TruckParams, sensors: SensorParams, *, period: float,
                 actuation_delay: float, dbc_path: str | None = None,
                 monitor: MonitorSettings | None = None, settle_cycles: int = 40,
                 clocked: bool = True) -> None:
        super().__init__(dbc_path)
        from dbc.sensors import SensorAssembler

        if abs(sensors.frame_period - period) > 1e-9:
            raise ValueError(f"sensor set {sensors.name!r}: frame_period "
                             f"{sensors.frame_period:g} s must equal timing.period {period:g} s")
        whole, frac = divmod(actuation_delay / period, 1.0)
        if frac > 1.0 - 1e-6:  # a whole number of periods, rounded down
            whole, frac = whole + 1.0, 0.0
        frac = 0.0 if frac < 1e-6 else frac
        self.sx = SensorAssembler(self.codec)
        self._input = self.sx
        self.estimator, self.sensor_model = make_estimator(params, sensors)
        self.monitor = SensorMonitor(self.sensor_model, monitor)
        self._speed_name = self._dbm.SPEED_MESSAGE
        self._input_messages = (*self._dbm.SENSOR_MESSAGES, self._speed_name)
        self._input_names = frozenset(self._input_messages)
        self._back = 1 + int(whole)  # cycles from the answered state to the acting one
        self._frac = frac  # share of the cycle the command before it still acts
        self._u_old = np.zeros(4)
        self._u_mix = np.zeros(4)
        self._c_fs = params.dampers.failsafe_coefficient
        n = self.seq_modulus
        self._sent = np.zeros((n, 4))  # forces of the command answering seq s
        self._sent_at = np.full(n, -1, dtype=np.int64)  # the cycle index it answered
        self._seq_cycle = np.full(n, -1, dtype=np.int64)  # cycle index of the last seq s
        self._cycles = 0
        self._open: int | None = None  # counter of the cycle being assembled
        self._u = np.zeros(4)
        if settle_cycles < 0:
            raise ValueError(f"settle_cycles must be >= 0, got {settle_cycles!r}")
        self.settle_cycles = int(settle_cycles)
        self._settle = 0  # cycles left in which the estimate is still settling
        self._y = np.empty(len(self.sensor_model.range_min))  # readings the estimator uses
        self._prev_y = np.full(len(self.sensor_model.range_min), np.nan)  # last cycle's readings
        self._gap_y = np.empty(len(self.sensor_model.range_min))  # a lost cycle's readings
        self._period = float(period) if clocked else None
        self._last_seq: int | None = None  # counter and bus time of the last cycle
        self._last_t = 0.0
        self.state_frames_ignored = 0
        self.bridged_cycles = 0  # lost cycles the estimator predicted through
        self.unbridged_gaps = 0  # gaps it could not bridge (the estimate settled after them)

    # -- the loop's side ----------------------------------------------------------------------
    def commanded(self, seq: int, forces: np.ndarray, mode_name: str) -> None:
        """The loop put a command answering wire state ``seq`` on the bus.

        Args:
            forces: (4,) N, FL FR RL RR, the command's forces.
            mode_name: its CommandMode's name (a fail-safe request is not kept: the estimator
                then takes the fail-safe law).
        """
        s = int(seq) % self.seq_modulus
        if self._DbcMode[mode_name].requests_failsafe or self._seq_cycle[s] < 0:
            return
        self._sent[s] = forces
        self._sent_at[s] = self._seq_cycle[s]

    def cycle_pending(self) -> bool:
        """As ``DbcWire.cycle_pending``: a sensor cycle is being assembled."""
        return self._open is not None

    def sensor_stats(self) -> dict:
        """The assembler's counts and the monitor's per-sensor fault counts.

        Returns:
            The assembler's sensor_stats() with ``faults`` ("channel/kind": count),
            ``state_frames_ignored``, ``bridged_cycles`` and ``unbridged_gaps``.
        """
        out = self.sx.sensor_stats()
        out["faults"] = {f"{c}/{k}": n for (c, k), n in sorted(self.monitor.counts.items())}
        out["state_frames_ignored"] = self.state_frames_ignored
        out["bridged_cycles"] = self.bridged_cycles
        out["unbridged_gaps"] = self.unbridged_gaps
        return out

    # -- the input group's hooks (DbcWire.feed): the sensor frames ------------------------------
    def _is_input(self, name: str) -> bool:
        """As ``DbcWire._is_input``: a sensor or speed frame (a state frame is counted)."""
        if name in self._state_names:
            self.state_frames_ignored += 1  # a plant sending states: not this wire's input
            return False
        return name in self._input_names

    def _opened(self, res) -> bool:
        """As ``DbcWire._opened``: a sensor frame with a new counter opened a cycle."""
        if res.name == self._speed_name or self._open == res.counter:
            return False
        self._open = res.counter
        return True

    def _acting(self, s: int) -> np.ndarray:
        """(4,) N acting over the last cycle, for the cycle with wire seq ``s``: the mean of
        the two commands acting in it by their shares (module docstring)."""
        u = self._sent_force(s, self._back, self._u)
        if not self._frac:
            return u
        old = self._sent_force(s, self._back + 1, self._u_old)
        np.multiply(u, 1.0 - self._frac, out=self._u_mix)
        np.multiply(old, self._frac, out=self._u_old)
        self._u_mix += self._u_old
        return self._u_mix

    def _sent_force(self, s: int, back: int, out: np.ndarray) -> np.ndarray:
        """(4,) N of the command that answered the cycle ``back`` before seq ``s``; the
        fail-safe law at the estimated velocity (into ``out``) where none was sent."""
        a = (s - back) % self.seq_modulus
        if self._sent_at[a] >= 0 and self._sent_at[a] == self._cycles - back:
            return self._sent[a]
        np.multiply(self.estimator.x[DEFL_RATE], -self._c_fs, out=out)
        return out

    def _step(self, s: int, readings: np.ndarray) -> np.ndarray:
        """One estimator step for the cycle with wire seq ``s`` (readings NaN: lost)."""
        x = self.estimator.update(readings, self._acting(s))
        self._seq_cycle[s] = self._cycles
        self._sent_at[s] = -1
        self._cycles += 1
        return x

    def _bridge(self, s: int, t: float, y: np.ndarray) -> bool:
        """Step through the cycles lost before seq ``s`` (bus time t, usable readings y) on
        readings interpolated from the last cycle's to y; False if the gap cannot be bridged."""
        gap = bridge_gap(self._last_seq, self._last_t, s, t, self._period, self.seq_modulus)
        self._last_seq, self._last_t = s, t
        if gap is None:
            self.unbridged_gaps += 1
            return False
        for j in range(1, gap + 1):  # prev + (y - prev) j / (gap + 1), in place
            np.subtract(y, self._prev_y, out=self._gap_y)
            self._gap_y *= j / (gap + 1)
            self._gap_y += self._prev_y
            self._step((s - gap - 1 + j) % self.seq_modulus, self._gap_y)
        self.bridged_cycles += gap
        return True

    def _state_event(self, cyc, t_arrival: float) -> StateEvent:
        """As ``DbcWire._state_event``, on a sensor cycle: estimate, monitor, settle."""
        self._open = None
        s = int(cyc.seq) % self.seq_modulus
        y = cyc.readings
        usable = self.monitor.usable(y, self._y)
        bridged = self._bridge(s, float(cyc.timestamp), usable)
        self._prev_y[:] = usable
        x = self._step(s, usable)
        found = self.monitor.check(y, self.estimator.innovation, self.estimator.innovation_std)
        speed = float(y[-1]) if math.isfinite(y[-1]) else 0.0
        meas = Measurement(t=float(cyc.timestamp), x=x.copy(), speed=speed, seq=s)
        meas.preview = self._preview_for(meas.t)
        faults = sorted({f"sensor_{kind}" for _, kind in found})
        if found or not bridged:  # a fault, or a gap not bridged: not trusted from here on
            self._settle = self.settle_cycles
            if not found:
                faults = [W.SENSOR_SETTLING]
        elif self._settle:
            self._settle -= 1
            faults = [W.SENSOR_SETTLING]
        return StateEvent(meas, s, t_arrival, faults, sensors=tuple(found))
