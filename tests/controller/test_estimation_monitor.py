"""Sensor monitor (controller/estimation/monitor.py): every fault kind on synthetic frames at
the frame its rule predicts, and none on healthy closed-loop runs of the hardest load cases."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.estimation.model import KF_CHANNELS
from controller.estimation.monitor import (
    DROPOUT,
    IMPLAUSIBLE,
    RANGE,
    STUCK,
    G,
    MonitorSettings,
    SensorMonitor,
)
from plant.sensors.model import CHANNELS, N_CHANNELS, SPEED, SensorModel
from plant.sensors.params import load_sensors

NK = len(KF_CHANNELS)
CH = {n: i for i, n in enumerate(CHANNELS)}


@pytest.fixture(scope="module")
def sm() -> SensorModel:
    return SensorModel.from_params(load_sensors())


def rest(sm: SensorModel) -> np.ndarray:
    """Readings at rest: heights 0, vertical accelerometers g, cab x/y 0, 20 m/s."""
    r = np.zeros(N_CHANNELS)
    r[4:12] = G
    r[CH["cab_acc_z"]] = G
    r[SPEED] = 20.0
    return r


class Frames:
    """Healthy quantised noisy frames around ``base`` (held channels held, S.5)."""

    def __init__(self, sm: SensorModel, seed: int = 0) -> None:
        self.sm, self.rng, self.k = sm, np.random.default_rng(seed), 0
        self.base = rest(sm)
        self.last = self.base.copy()

    def next(self) -> np.ndarray:
        sm = self.sm
        r = self.base + self.rng.normal(0.0, 1.0, N_CHANNELS) * np.maximum(
            sm.noise_rms, 2.0 * sm.resolution)
        r = sm.resolution * np.round(r / sm.resolution)
        own = self.k % np.asarray(sm.hold) == 0
        self.last = np.where(own, r, self.last)
        self.k += 1
        return self.last.copy()


def run(mon: SensorMonitor, frames: list[np.ndarray], innov: np.ndarray | None = None
        ) -> list[list[tuple[str, str]]]:
    e = np.zeros(NK) if innov is None else innov
    return [mon.check(r, e, np.ones(NK)) for r in frames]


def first(out: list[list[tuple[str, str]]], key: tuple[str, str]) -> int | None:
    return next((k for k, f in enumerate(out) if key in f), None)


def test_healthy_frames_raise_nothing(sm):
    mon, fr = SensorMonitor(sm), Frames(sm)
    out = run(mon, [fr.next() for _ in range(2000)])
    assert not any(out)
    assert mon.counts == {}


def test_dropout_at_once_and_named(sm):
    mon, fr = SensorMonitor(sm), Frames(sm)
    frames = [fr.next() for _ in range(50)]
    frames[30][CH["axle_acc_rl"]] = np.nan
    out = run(mon, frames)
    assert first(out, ("axle_acc_rl", DROPOUT)) == 30
    assert out[30] == [("axle_acc_rl", DROPOUT)] and not out[31]
    assert mon.counts == {("axle_acc_rl", DROPOUT): 1}


def test_beyond_range_at_once_rail_after_rail_frames(sm):
    s = MonitorSettings()
    mon, fr = SensorMonitor(sm, s), Frames(sm)
    frames = [fr.next() for _ in range(100)]
    i = CH["height_fr"]
    frames[10][i] = sm.range_max[i] + sm.resolution[i]  # more than half a step beyond
    for k in range(40, 100):
        frames[k][i] = sm.range_min[i]  # held at the lower rail
    out = run(mon, frames)
    assert first(out, ("height_fr", RANGE)) == 10
    assert out[11] == [("height_fr", IMPLAUSIBLE)]  # the way back is a jump (M.1)
    # the rail counts from its first frame; a fault once rail_frames frames sat on it
    assert first(out[40:], ("height_fr", RANGE)) == s.rail_frames - 1
    assert ("height_fr", STUCK) not in {f for o in out for f in o}  # a rail is not stuck


def test_standing_still_is_neither_range_nor_stuck(sm):
    mon, fr = SensorMonitor(sm), Frames(sm)
    fr.base[SPEED] = 0.0
    frames = [fr.next() for _ in range(3000)]
    for r in frames:
        r[SPEED] = 0.0
    assert not any(run(mon, frames))


@pytest.mark.parametrize("name", CHANNELS)
def test_stuck_after_stuck_samples_own_samples(sm, name):
    s = MonitorSettings()
    mon, fr = SensorMonitor(sm, s), Frames(sm, seed=5)
    i = CH[name]
    hold = int(sm.hold[i])
    n = s.stuck_samples * hold
    start = 400
    frames = [fr.next() for _ in range(start + n + 10)]
    for k in range(start, len(frames)):
        frames[k][i] = frames[start][i]
    out = run(mon, frames)
    k = first(out, (name, STUCK))
    if not mon._stuck_applies[i]:  # noise below half a step: a still reading is healthy
        assert k is None
        return
    # stuck once n frames in a row are equal (held channels: n = stuck_samples own samples)
    assert k is not None and start + n - 1 - hold < k <= start + n - 1
    assert all((name, STUCK) in o for o in out[k:])


def test_stuck_test_only_where_noise_moves_the_reading(sm):
    mon = SensorMonitor(sm)
    applies = sm.noise_rms >= MonitorSettings().stuck_noise_ratio * sm.resolution
    assert np.array_equal(mon._stuck_applies, applies)


def test_height_jump_m1_limit(sm):
    s = MonitorSettings()
    i = CH["height_fl"]
    limit = (s.height_rate_max * sm.frame_period + 8 * math.sqrt(2) * sm.noise_rms[i]
             + sm.resolution[i])
    for step, expect in ((0.98 * limit, False), (1.02 * limit, True)):
        mon = SensorMonitor(sm, s)
        frames = [rest(sm) for _ in range(5)]  # (5 frames: too few to be stuck)
        for r in frames[3:]:
            r[i] = step
        out = run(mon, frames)
        assert (("height_fl", IMPLAUSIBLE) in out[3]) is expect
        assert not out[4]  # the step, not the new level, is implausible


def test_innovation_m2_frame_from_closed_form(sm):
    s = MonitorSettings()
    mon, fr = SensorMonitor(sm, s), Frames(sm)
    z = 6.0  # a height innovation of 6 std, sustained
    e = np.zeros(NK)
    e[CH["height_rr"]] = z  # heights are the first KF channels
    frames = [fr.next() for _ in range(200)]
    out = [mon.check(r, e, np.ones(NK)) for r in frames]
    a = sm.frame_period / s.nis_tau
    k_expect = math.ceil(math.log(1 - s.nis_limit_height / z**2) / math.log(1 - a)) - 1
    assert first(out, ("height_rr", IMPLAUSIBLE)) == k_expect
    # an accelerometer needs the accelerometer limit: 6 std is healthy there
    mon2 = SensorMonitor(sm, s)
    e2 = np.zeros(NK)
    e2[CH["chassis_acc_fl"]] = z
    assert not any(mon2.check(r, e2, np.ones(NK)) for r in frames)


@pytest.mark.parametrize("name,offset", [("chassis_acc_rl", 2.0), ("axle_acc_fr", -2.5),
                                         ("cab_acc_z", -2 * G)])
def test_gravity_m3_offset_detected_when_the_two_stage_filter_says(sm, name, offset):
    s = MonitorSettings()
    mon, fr = SensorMonitor(sm, s), Frames(sm, seed=2)
    i = CH[name]
    n = 2000
    frames = [fr.next() for _ in range(n)]
    for r in frames[100:]:
        r[i] += offset
    out = run(mon, frames)
    b = sm.frame_period / s.gravity_tau
    x = np.array([r[i] for r in frames])
    # independent: two first-order stages y_k = y_{k-1} + b (x_k - y_{k-1}) from rest at g
    st1, _ = scipy.signal.lfilter([b], [1, b - 1], x - G, zi=[0.0])
    st2, _ = scipy.signal.lfilter([b], [1, b - 1], st1, zi=[0.0])
    k_expect = int(np.argmax(np.abs(st2) > s.gravity_tolerance))
    assert first(out, (name, IMPLAUSIBLE)) == k_expect
    assert k_expect * sm.frame_period < 8.0  # seconds to detect
    # cab x/y are horizontal: no gravity test
    mon2, fr2 = SensorMonitor(sm, s), Frames(sm, seed=3)
    fr2.base[CH["cab_acc_x"]] = 5.0  # braking hard
    assert not any(run(mon2, [fr2.next() for _ in range(n)]))


def test_settings_validated():
    with pytest.raises(ValueError, match="stuck_samples"):
        MonitorSettings(stuck_samples=1)
    with pytest.raises(ValueError, match="gravity_tolerance"):
        MonitorSettings(gravity_tolerance=0.0)


# -- closed loop: plant -> sensors -> estimator -> controller, the monitor on every frame ------

class MonitoredSource:
    """The offline loop's estimated-state source with the daemon's estimator and monitor in
    it; ``fault(k, y)`` may change the readings of frame k before the estimator sees them."""

    def __init__(self, params, fault=None, seed: int = 0) -> None:
        from controller.estimation.online import make_estimator
        from controller.estimation.source import EstimatedStateSource

        self.src = EstimatedStateSource(params, seed=seed)
        self.est, _ = make_estimator(params)
        self.mon = SensorMonitor(self.src.sensors)
        self.fault = fault
        self.found: list[tuple[float, list[tuple[str, str]]]] = []
        self.frame = 0

    def start(self, *a) -> None:
        self.src.start(*a)
        self.est.reset()
        self.mon.reset()

    def sample(self, k, s) -> None:
        self.src.sample(k, s)

    def measure(self, k, meas):
        from plant.state import Measurement

        y = self.src.stream.read()
        if self.fault is not None:
            y = self.fault(self.frame, y.copy())
        u = self.src._acting_over(k - self.src.n_ctrl)
        x = self.est.update(y, u)
        f = self.mon.check(y, self.est.innovation, self.est.innovation_std)
        if f:
            self.found.append((meas.t, f))
        self.frame += 1
        return Measurement(t=meas.t, x=x.copy(), speed=float(y[SPEED]), seq=meas.seq)

    def commanded(self, k, cmd) -> None:
        self.src.commanded(k, cmd)

    def extra(self) -> dict:
        return {}


def closed_loop(case: str, controller: str, fault=None, params=None):
    from controller.registry import make_controller
    from hil.offline import run_closed_loop
    from plant.params import load_params
    from plant.scenarios import build_scenario

    P = params or load_params()
    src = MonitoredSource(P, fault)
    run_closed_loop(P, build_scenario(case, P, 0.0025), make_controller(controller, P),
                    state_source=src)
    return src


@pytest.mark.parametrize("case,controller,unloaded", [("bump-double", "sh-add", False),
                                                      ("braking", "passive", False),
                                                      ("bump-double", "mpc", True)])
def test_no_false_alarm_on_the_hardest_load_cases(case, controller, unloaded):
    from plant.params import load_params
    from plant.params.loader import DEFAULT_PARAMS

    P = load_params(DEFAULT_PARAMS.with_name("tractor_semitrailer_unloaded.yaml")
                    if unloaded else None)
    src = closed_loop(case, controller, params=P)
    assert src.found == []
    assert np.abs(src.mon.gravity - G)[src.mon._vertical].max() < 0.5 * \
        MonitorSettings().gravity_tolerance


@pytest.mark.parametrize("name,kind,change", [
    ("height_fl", STUCK, "stuck"), ("chassis_acc_rr", DROPOUT, "nan"),
    ("axle_acc_fl", RANGE, "rail"), ("height_rr", IMPLAUSIBLE, "offset"),
    ("chassis_acc_fl", IMPLAUSIBLE, "offset_acc")])
def test_faults_in_the_loop_are_named(name, kind, change):
    i = CH[name]
    k0 = 1400  # 7 s at 5 ms: on the double bump's first bump
    held: dict[str, float] = {}
    rail = float(SensorModel.from_params(load_sensors()).range_max[i])

    def fault(k: int, y: np.ndarray) -> np.ndarray:
        if k < k0:
            return y
        if change == "stuck":
            y[i] = held.setdefault("v", float(y[i]))
        elif change == "nan":
            y[i] = np.nan
        elif change == "rail":
            y[i] = rail  # the axle accelerometer's upper rail
        elif change == "offset":
            y[i] += 0.03  # a 30 mm step of the height reading
        else:
            y[i] += 3.0  # m/s^2
        return y

    src = closed_loop("bump-double", "sh-add", fault)
    hits = [t for t, f in src.found if (name, kind) in f]
    assert hits, src.found[:5]
    t0 = k0 * 0.005
    assert min(hits) >= t0 - 1e-9
    delay = {"stuck": 0.25, "nan": 0.0, "rail": 0.11, "offset": 0.0, "offset_acc": 6.0}[change]
    assert min(hits) - t0 <= delay + 1e-6
    others = {c for _, f in src.found for c, _ in f} - {name}
    # a step or a gross accelerometer reading corrupts the estimate: other channels' innovation
    # tests may trip as well (the named sensor is first)
    assert not others or change in ("offset", "offset_acc", "rail"), others


def test_innovation_m2a_one_frame_limit(sm):
    s = MonitorSettings()
    for group_ch, limit in (("height_fl", s.innovation_limit_height),
                            ("axle_acc_rr", s.innovation_limit_accel)):
        for zval, expect in ((0.97 * limit, False), (1.03 * limit, True)):
            mon, fr = SensorMonitor(sm, s), Frames(sm)
            e = np.zeros(NK)
            out = [mon.check(fr.next(), e, np.ones(NK)) for _ in range(3)]
            e[CH[group_ch]] = -zval
            out.append(mon.check(fr.next(), e, np.ones(NK)))
            assert ((group_ch, IMPLAUSIBLE) in out[3]) is expect
            assert not any(out[:3])


def test_usable_readings_drop_rails_and_beyond_range_but_not_standing_still(sm):
    mon = SensorMonitor(sm)
    r = rest(sm)
    r[CH["axle_acc_fl"]] = sm.range_max[CH["axle_acc_fl"]]  # clipped at the rail
    r[CH["height_rr"]] = sm.range_min[CH["height_rr"]] - 1.0  # beyond
    r[CH["chassis_acc_fr"]] = sm.range_max[CH["chassis_acc_fr"]] - sm.resolution[CH[
        "chassis_acc_fr"]]  # one step inside: usable
    r[SPEED] = 0.0  # standing still: usable
    out = mon.usable(r, np.empty(N_CHANNELS))
    assert np.isnan(out[[CH["axle_acc_fl"], CH["height_rr"]]]).all()
    keep = np.ones(N_CHANNELS, dtype=bool)
    keep[[CH["axle_acc_fl"], CH["height_rr"]]] = False
    assert np.array_equal(out[keep], r[keep])


def test_a_rail_reading_does_not_feed_the_gravity_filter(sm):
    mon, fr = SensorMonitor(sm), Frames(sm)
    i = CH["axle_acc_rl"]
    frames = [fr.next() for _ in range(400)]
    for r in frames[100:120]:
        r[i] = sm.range_max[i]
    out = run(mon, frames)
    assert all(("axle_acc_rl", RANGE) in o for o in out[100 + 19:120])
    assert abs(mon.gravity[i] - G) < 0.05  # the clipped frames were not averaged in
    assert not any(out[121:])
