"""Tuning helpers: the selection rule and the MPC stage cost on plant data (no tuning runs)."""

import numpy as np
import pytest

from controller.mpc.settings import Weights
from hil.tuning import Record, mpc_stage_cost, select, summarise
from plant.params import load_params


def rec(az, tf_front, bs=0, **knobs):
    return Record(knobs=knobs, az_w_rms=az, ax_w_rms=0.0, tyre_front_rms=tf_front,
                  tyre_rear_rms=0.0, bumpstop_contacts=bs)


PASSIVE = rec(0.30, 2000.0)


def test_select_takes_the_most_comfortable_feasible_candidate():
    cands = [rec(0.20, 2100.0, g=1), rec(0.25, 1990.0, g=2), rec(0.26, 1900.0, g=3),
             rec(0.10, 1900.0, bs=1, g=4)]  # g=4: bump-stop contact the passive truck has not
    best = select(cands, PASSIVE)
    assert best.knobs == {"g": 2} and best.feasible
    assert [c.feasible for c in cands] == [False, True, True, False]
    assert cands[0].tyre_front_excess_pct == pytest.approx(5.0)
    # A tolerance admits the 5 % excess.
    assert select(cands, PASSIVE, tyre_tol_pct=5.01).knobs == {"g": 1}


def test_select_without_feasible_candidates_takes_the_least_violation():
    cands = [rec(0.20, 2100.0, g=1), rec(0.35, 2050.0, g=2)]
    best = select(cands, PASSIVE)
    assert best.knobs == {"g": 2} and not best.feasible
    with pytest.raises(ValueError):
        select([], PASSIVE)


def test_summarise_averages_seeds():
    m = [{"az_w_rms": 0.2, "ax_w_rms": 0.1, "tire_force_rms": [1, 3, 10, 20],
          "bumpstop_contacts": 0},
         {"az_w_rms": 0.4, "ax_w_rms": 0.3, "tire_force_rms": [3, 5, 30, 40],
          "bumpstop_contacts": 2}]
    r = summarise(m, {"k": 1.0})
    assert (r.az_w_rms, r.ax_w_rms) == pytest.approx((0.3, 0.2))
    assert (r.tyre_front_rms, r.tyre_rear_rms) == pytest.approx((3.0, 25.0))
    assert r.bumpstop_contacts == 2


def test_mpc_stage_cost_of_tyre_forces_and_inputs_alone():
    p = load_params()
    w = Weights()
    n = 3
    tf = np.tile([1000.0, -500.0, 2000.0, 0.0], (n, 1))
    u = np.tile([2250.0, 0.0, 0.0, 0.0], (n, 1))
    x = np.zeros((n, 22))
    # With x = 0 and only u_1 the accelerations are D u; check the tyre and input terms by hand
    # against u = 0 and against the cost with the tyre forces removed.
    c_tf = mpc_stage_cost(x, np.zeros((n, 4)), tf, p, w)
    by_hand = sum((wt * f / 5000.0) ** 2 for wt, f in zip(w.tire, tf[0], strict=True))
    np.testing.assert_allclose(c_tf, by_hand)
    c_u = mpc_stage_cost(x, u, np.zeros((n, 4)), p, w)
    assert np.all(c_u > w.u**2 * 1.0)  # the input term (u/u_max = 1) plus the accelerations


def test_mpc_objective_on_plant_adds_the_iso_terms_only_when_asked():
    """hil.tuning.mpc_objective_on_plant: ``iso=True`` adds the (non-negative) Wk/Wd b-pillar
    terms, so the score rises with their weights > 0 and stays the same with them at 0."""
    from controller.registry import make_controller
    from hil.offline import PLANT_DT
    from hil.tuning import mpc_objective_on_plant
    from plant.scenarios import build_scenario

    p = load_params()
    exc = build_scenario("random-road", p, PLANT_DT, seed=0, duration=1.0)
    w_iso = Weights(bpillar_z_wk=3.0, bpillar_x_wd=2.0)
    w_none = Weights(bpillar_z_wk=0.0, bpillar_x_wd=0.0)
    j = {(name, iso): mpc_objective_on_plant(p, exc, make_controller("passive", p),
                                             weights=w, iso=iso)
         for name, w in (("iso", w_iso), ("none", w_none)) for iso in (False, True)}
    assert j[("iso", True)] > j[("iso", False)] * 1.001
    assert j[("none", True)] == pytest.approx(j[("none", False)], rel=1e-12)
    assert j[("iso", False)] == pytest.approx(j[("none", False)], rel=1e-12)
