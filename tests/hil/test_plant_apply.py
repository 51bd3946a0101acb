"""hil/plant_apply.py: the damper ECU's apply rule, one table row per case (inputs at the
actuation instant A_n -> what the damper drives, its mode, whether it is timed out)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dbc.codec import DamperMode
from hil.plant_apply import HOW, EcuInputs, apply_rule, choose
from hil.plant_records import CommandRecord
from plant.damper_region import PassivityRegion
from plant.params import load_params

REGION = PassivityRegion.from_params(load_params().dampers)
V = np.array([0.3, -0.2, 0.1, -0.4])  # m/s, damper velocities at A_n
U_MIN, U_MAX = REGION.bounds(V)
INSIDE = 0.5 * (U_MIN + U_MAX)  # N, admissible at V
TOL = 1e-6
TIMEOUT = 2


def answer(n: int, applied: str = "", forces: np.ndarray = INSIDE) -> CommandRecord:
    return CommandRecord(t_bus=0.0, e2e="OK", mode="PASSIVE", state_n=n,
                         forces=np.array(forces, dtype=float), applied=applied)


def inputs(n: int = 10, due: str | None = None, newest: int = -1, newest_applied: str | None = None,
           requested: bool = False, bad: bool = False, mode: DamperMode = DamperMode.STARTUP,
           timed_out: bool = False) -> EcuInputs:
    """due: "fresh" gives state n an answer; newest_applied: None gives the newest answer no
    record (taken back), else its ``applied`` ("" = not applied yet)."""
    rec_n = answer(n) if due == "fresh" else None
    newest_rec = (None if newest < 0 or newest_applied is None
                  else rec_n if newest == n and rec_n is not None
                  else answer(newest, newest_applied))
    return EcuInputs(n=n, due=rec_n, newest=newest, newest_rec=newest_rec,
                     failsafe_requested=requested, bad_since_valid=bad,
                     timeout_cycles=TIMEOUT, mode=mode, timed_out=timed_out)


C, T, B, S = (DamperMode.COMMANDED, DamperMode.FAILSAFE_TIMEOUT,
              DamperMode.FAILSAFE_BAD_COMMAND, DamperMode.STARTUP)
# id: inputs -> (how, which answer is applied: "due" / "newest" / None, mode, timed_out)
TABLE = {
    # the controller's request for the fail-safe law comes first, whatever else is there
    "requested, answer due": (inputs(due="fresh", newest=10, newest_applied="", requested=True),
                              ("requested", None, C, False)),
    "requested at startup": (inputs(requested=True), ("requested", None, C, False)),
    "requested after timeout": (inputs(newest=5, newest_applied="on_time", requested=True,
                                       mode=T, timed_out=True), ("requested", None, C, False)),
    # the answer to state n: applied on time, leaving the timeout
    "on time": (inputs(due="fresh", newest=10, newest_applied=""),
                ("on_time", "due", C, False)),
    "on time after timeout": (inputs(due="fresh", newest=10, newest_applied="", mode=T,
                                     timed_out=True), ("on_time", "due", C, False)),
    "on time, bad frames too": (inputs(due="fresh", newest=10, newest_applied="", bad=True),
                                ("on_time", "due", C, False)),
    # nothing received yet
    "startup": (inputs(), ("startup", None, S, False)),
    "startup, bad frames": (inputs(bad=True), ("startup", None, S, False)),
    # the newest answer is timeout_cycles or more behind: the fail-safe law
    "timeout at the limit": (inputs(newest=10 - TIMEOUT, newest_applied="on_time", mode=C),
                             ("failsafe", None, T, True)),
    "timeout, not applied": (inputs(newest=10 - TIMEOUT, newest_applied=""),
                             ("failsafe", None, T, True)),
    "timeout, long ago": (inputs(newest=1, newest_applied="on_time"),
                          ("failsafe", None, T, True)),
    "timeout, bad frames": (inputs(newest=10 - TIMEOUT, newest_applied="on_time", bad=True),
                            ("failsafe", None, B, True)),
    "timeout, answer taken back": (inputs(newest=7, newest_applied=None),
                                   ("failsafe", None, T, True)),
    # within the timeout, no answer to n: a late answer not applied yet goes on now
    "late": (inputs(newest=10 - TIMEOUT + 1, newest_applied=""), ("late", "newest", C, False)),
    "late after timeout": (inputs(newest=9, newest_applied="", mode=T, timed_out=True),
                           ("late", "newest", C, False)),
    # ... else the last command holds, mode and timeout unchanged
    "hold on time": (inputs(newest=9, newest_applied="on_time", mode=C),
                     ("hold", None, C, False)),
    "hold late": (inputs(newest=9, newest_applied="late", mode=C), ("hold", None, C, False)),
    "hold, answer taken back": (inputs(newest=9, newest_applied=None, mode=C),
                                ("hold", None, C, False)),
    "hold keeps a timeout": (inputs(newest=9, newest_applied="on_time", mode=T, timed_out=True),
                             ("hold", None, T, True)),
    "hold keeps a bad-command mode": (inputs(newest=9, newest_applied="on_time", mode=B,
                                             bad=True), ("hold", None, B, False)),
}


@pytest.mark.parametrize("inp, want", TABLE.values(), ids=TABLE.keys())
def test_apply_rule_table(inp, want):
    how, which, mode, timed_out = want
    act = apply_rule(inp, V, REGION, TOL)
    rec = {"due": inp.due, "newest": inp.newest_rec, None: None}[which]
    assert (act.how, act.record, act.mode, act.timed_out) == (how, rec, mode, timed_out)
    assert choose(inp) == (how, rec)
    assert act.failsafe_law == (how in ("requested", "startup", "failsafe"))
    if rec is None:
        assert act.deviation is None and act.saturated is None
    else:  # admissible at V: nothing to saturate
        assert act.deviation is not None and act.saturated is not None
        assert np.all(act.deviation <= 1e-9) and not act.saturated.any()


def test_the_table_covers_every_outcome():
    assert {want[0] for _, want in TABLE.values()} == set(HOW)


def test_the_inputs_are_left_as_they_were():
    inp = inputs(newest=9, newest_applied="")
    before = dataclasses.replace(inp)
    act = apply_rule(inp, V, REGION, TOL)
    assert act.how == "late" and inp == before and inp.newest_rec.applied == ""


@pytest.mark.parametrize("excess, flagged", [
    (np.array([0.0, 0.0, 0.0, 0.0]), [False, False, False, False]),
    (np.array([0.0, 0.0, 150.0, 0.0]), [False, False, True, False]),
    (np.array([-80.0, 0.0, 0.0, 40.0]), [True, False, False, True]),
    (np.array([0.0, 0.5e-6, 0.0, 0.0]), [False, False, False, False]),  # within tolerance
])
def test_saturation_at_application_is_measured_at_the_damper_velocity(excess, flagged):
    # a command pushed outside the region at V by ``excess`` N (+: above u_max, -: below
    # u_min) is saturated back by exactly that much, per damper
    forces = np.where(excess > 0, U_MAX + excess, np.where(excess < 0, U_MIN + excess, INSIDE))
    inp = dataclasses.replace(inputs(), due=answer(10, forces=forces), newest=10)
    act = apply_rule(inp, V, REGION, TOL)
    assert act.how == "on_time"
    np.testing.assert_allclose(act.deviation, np.abs(excess), atol=1e-9)
    assert act.saturated.tolist() == flagged


def test_the_same_command_is_admissible_at_one_velocity_and_saturated_at_another():
    inp = dataclasses.replace(inputs(), due=answer(10, forces=INSIDE), newest=10)
    assert not apply_rule(inp, V, REGION, TOL).saturated.any()
    # the velocities reversed: the passive forces now have the wrong sign (active)
    assert apply_rule(inp, -V, REGION, TOL).saturated.all()
