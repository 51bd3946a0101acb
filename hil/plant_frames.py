"""What the plant node puts on the bus, as messages (hil/plant_node.py sends them):

- :class:`StateFrames` (``outputs = "state"``): the 22 model states as the five TruckState
  frames (sequence n, E2E counter n mod 15); values outside the DBC ranges are clipped (a
  saturating sensor) and counted;
- :class:`SensorFrames` (``outputs = "sensors"``): the sensor model (plant/sensors) fed with
  the true sensor quantities at every plant integration point (``SensorStream``), one frame of
  readings per control instant with noise and biases from ``sensor_seed``, the sensor faults of
  a schedule (hil.faults SensorFaults: stuck, dropout, frame drop, out of range, offset) applied
  to the readings, and the sensor frames of the DBC (dbc/sensors.py: SensorHeights,
  SensorAxleAccel, SensorChassisAccel and ACCS every cycle with the cycle's sequence number as
  their counter, CCVS1 before them whenever the speed sensor has a new sample, every 100 ms,
  with its own counter). Readings outside the wire's range are clipped (counted); NaN (a
  reading not available) stays NaN;
- :class:`PreviewFrames`: the road preview sensor's newest profile as RoadPreview1..4;
- :func:`status_message`: DamperStatus (forces applied, sticky saturation flags, damper mode).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import can
import numpy as np

from dbc import database as dbm
from dbc.codec import (
    SEQ_MODULUS,
    Codec,
    DamperMode,
    DamperStatus,
    SignalRangeError,
    TruckStateFrame,
)
from dbc.preview import PreviewCodec, wire_problem
from dbc.sensors import SensorCodec
from hil.faults import SENSOR_FAULTS, Fault, FaultConfigError, SensorFaults
from hil.plant_config import NodeConfig, NodeConfigError
from plant.excitation import Excitation
from plant.preview import PreviewSensor, RoadPreview
from plant.sensors.model import (
    CHANNELS,
    SPEED,
    SensorModel,
    SensorStream,
    SignalRows,
    true_signals,
)
from plant.sensors.params import SensorParams, load_sensors
from plant.state import DEFL_RATE, N_STATES
from plant.truck import I_LAG, TruckPlant


def check_state_outputs(sensors: SensorParams | None, faults: Sequence[Fault]) -> None:
    """outputs "state": a sensor set or sensor faults are a configuration error."""
    if sensors is not None or any(f.kind in SENSOR_FAULTS for f in faults):
        raise NodeConfigError("a sensor set and sensor faults need outputs 'sensors'")


class SensorFrames:
    """The sensor model, its stream, the frames' codec and the faults (module docstring)."""

    def __init__(self, cfg: NodeConfig, plant: TruckPlant, exc: Excitation, codec: Codec,
                 sensors: SensorParams | None, faults: Sequence[Fault]) -> None:
        self.plant = plant
        self.frames_sent = 0
        self.speed_frames_sent = 0
        self.frames_dropped = 0
        self.readings_clipped = 0
        self.pushes_at_instant = 0  # instants a driver reached without on_sample
        self.readings: list[np.ndarray] = []  # the readings as sent, one row per cycle
        self._speed_counter = -1
        self.pushed = -1  # the plant sample the stream was fed last
        # the samples pushed since the last frame (states, excitation rows): their true
        # signals are computed in one vectorised call when the frame is read, since one call
        # costs about as much for a cycle's samples as for one (the plant's 5 ms budget)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        sp = sensors if sensors is not None else load_sensors()
        self.model = model = SensorModel.from_params(sp)
        where = sp.source_file or "sensors"
        if abs(model.frame_period - cfg.period) > 1e-12:
            raise NodeConfigError(f"{where}: frame_period = {model.frame_period:g} s must be "
                                  f"the node's period {cfg.period:g} s (one frame of readings "
                                  "per cycle)")
        self.codec = SensorCodec(codec)
        self.wire_lo, self.wire_hi = self.codec.limits()
        bad = (model.range_min < self.wire_lo - 1e-9) | (model.range_max > self.wire_hi + 1e-9)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise NodeConfigError(f"{where}: {CHANNELS[i]} range [{model.range_min[i]:g}, "
                                  f"{model.range_max[i]:g}] is wider than the wire's "
                                  f"[{self.wire_lo[i]:g}, {self.wire_hi[i]:g}]")
        self._signal_rows = SignalRows.build(plant)
        self.exc_rows = plant.excitation_rows(exc)  # a driver of segments sets its own
        # the plant's hook runs at every RK4 integration point: every second sample
        self._stream = SensorStream(model, 2.0 * exc.dt, cfg.sensor_seed)
        try:
            self.faults = SensorFaults(faults, model.range_min, model.range_max,
                                       self.wire_lo, self.wire_hi)
        except FaultConfigError as exc_:
            raise NodeConfigError(str(exc_)) from None

    def push(self, k: int, s: np.ndarray) -> None:
        """Plant state s at sample k (an integration point): queue it for the sensors'
        low-pass (fed at the next :meth:`frames`, in order)."""
        if self.pushed == k:
            return
        self._pending.append((np.array(s, dtype=float), np.array(self.exc_rows[k])))
        self.pushed = k

    def _feed(self) -> None:
        """Feed the queued samples' true signals (Eq. S.0-S.2) to the low-pass, in order."""
        if not self._pending:
            return
        states, rows = zip(*self._pending, strict=True)
        self._pending.clear()
        for x in true_signals(self.plant, np.stack(states), np.stack(rows), self._signal_rows):
            self._stream.push(x)

    def frames(self, n: int, t_sim: float) -> list[can.Message]:
        """Cycle n (simulated time t_sim): one frame of readings, the faults, the frames."""
        self._feed()
        new_speed = self._stream.frame % int(self.model.hold[SPEED]) == 0
        readings = self._stream.read()
        drop: frozenset[str] = frozenset()
        if self.faults:
            readings, drop = self.faults.apply(t_sim, readings)
        clipped = np.clip(readings, self.wire_lo, self.wire_hi)  # NaN stays NaN
        if not np.array_equal(clipped, readings, equal_nan=True):
            self.readings_clipped += 1
        msgs = []
        if new_speed:
            self._speed_counter = (self._speed_counter + 1) % SEQ_MODULUS
            if dbm.SPEED_MESSAGE in drop:
                self.frames_dropped += 1
            else:
                msgs.append(self.codec.encode_speed(clipped[SPEED], self._speed_counter))
                self.speed_frames_sent += 1
        for name, m in zip(dbm.SENSOR_MESSAGES, self.codec.encode(clipped, n), strict=True):
            if name in drop:
                self.frames_dropped += 1
            else:
                msgs.append(m)
                self.frames_sent += 1
        self.readings.append(clipped)
        return msgs

    def summary(self, seed: int) -> dict[str, Any]:
        """The node summary's sensor counts (a JSON contract: the keys stay)."""
        return {"sensor_seed": seed,
                "sensor_frames_sent": self.frames_sent,
                "speed_frames_sent": self.speed_frames_sent,
                "sensor_frames_dropped": self.frames_dropped,
                "sensor_readings_clipped": self.readings_clipped,
                "sensor_pushes_at_instant": self.pushes_at_instant,
                "sensor_faults": self.faults.stats()}


class StateFrames:
    """outputs "state": the measured 22-state vector and speed as the TruckState frames."""

    def __init__(self, plant: TruckPlant, codec: Codec) -> None:
        self.plant, self.codec = plant, codec
        # DBC range of the state vector in x order (plus speed): a saturating sensor.
        lo = np.empty(N_STATES + 1)
        hi = np.empty(N_STATES + 1)
        lo[codec.state_perm] = codec.state.lo
        hi[codec.state_perm] = codec.state.hi
        self._x_lo, self._x_hi = lo[:N_STATES], hi[:N_STATES]
        self._speed_lo, self._speed_hi = float(lo[N_STATES]), float(hi[N_STATES])
        self.clipped = 0  # states with a value clipped to its DBC range

    def frames(self, n: int, exc: Excitation, k: int,
               s: np.ndarray) -> tuple[list[can.Message], np.ndarray]:
        """State n (plant sample k of exc, plant state s): its frames and the damper velocity
        (4,) m/s as sent (quantised), for the audit."""
        meas = self.plant.measure(s, t=float(exc.t[k]), speed=float(exc.speed[k]), seq=n)
        x = np.clip(meas.x, self._x_lo, self._x_hi)
        speed = min(max(meas.speed, self._speed_lo), self._speed_hi)
        if not np.array_equal(x, meas.x) or speed != meas.speed:
            self.clipped += 1
        frame = TruckStateFrame(seq=n, x=x, speed=speed)
        msgs = self.codec.encode_state(frame)
        return msgs, self.codec.quantize_state(frame).x[DEFL_RATE].copy()


class PreviewFrames:
    """The road preview sensor's profiles (plant/preview.py) as RoadPreview1..4 frames."""

    def __init__(self, sensor: PreviewSensor | None, codec: Codec, period: float) -> None:
        if sensor is not None:
            why = wire_problem(sensor.params, codec, period)
            if why:
                raise NodeConfigError(why)
        self.sensor, self.period = sensor, period
        self._codec = PreviewCodec(codec)
        self._last = -1  # index of the newest profile sent
        self.sent = 0
        self.out_of_range = 0  # sent invalid: a height outside the DBC range

    def frames(self, t_sim: float) -> list[can.Message]:
        """After a state at t_sim: the newest profile delivered by then, if not sent yet, with
        its age at the next state cycle (the daemon dates it there: dbc/preview.py)."""
        sensor = self.sensor
        assert sensor is not None
        i = sensor.index_at(t_sim)
        if i < 0 or i == self._last:
            return []
        self._last = i
        prof = sensor.profile(i)
        age = t_sim + self.period - prof.t
        try:
            msgs = self._codec.encode(prof, i, age)
        except SignalRangeError:  # a height beyond +-0.127 m: say so rather than clip
            self.out_of_range += 1
            msgs = self._codec.encode(RoadPreview(t=prof.t, ds=prof.ds, heights=np.zeros_like(
                prof.heights), valid=False), i, age)
        self.sent += 1
        return msgs


def status_message(plant: TruckPlant, codec: Codec, s: np.ndarray, saturated: np.ndarray,
                   mode: DamperMode) -> can.Message:
    """DamperStatus at plant state s: the forces the dampers apply now (clipped to the
    signal's range), the saturation flags since the last status, the damper mode. Raises
    ValueError if the codec cannot encode it."""
    st = codec.layouts[dbm.DAMPER_STATUS_MESSAGE]
    f_max = float(st.hi[st.index("force_applied_fl")])
    v = plant.measure_rows[DEFL_RATE] @ s
    u = np.clip(plant.damper.saturate_fast(v, s[I_LAG]), -f_max, f_max)
    return codec.encode_damper_status(DamperStatus(forces=u, saturated=saturated, mode=mode))
