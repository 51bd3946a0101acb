"""``truck-hil evaluate``: the active-lq reference row (on the active actuator) and every
controller's share of the headroom, in the JSON (headroom_share_pct, over seeds with its CI)
and in the text report; the existing keys unchanged."""

from __future__ import annotations

import json
import math

import pytest
from scipy import stats

from hil import cli
from hil.campaign.engine import run_serial
from hil.campaign.evaluate import evaluate_results, evaluate_spec
from hil.campaign.spec import campaign_from_dict
from hil.campaign.table import unflatten_metrics
from hil.commands.evaluate import _controllers
from hil.metrics import change_pct
from hil.report import (
    ACTIVE_BOUND,
    add_headroom_shares,
    format_headroom,
    format_report,
    headroom_share,
)


def run(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_headroom_share_is_the_gain_over_the_bounds_gain():
    assert headroom_share({"az_w_rms": -10.0}, {"az_w_rms": -40.0}) == 25.0
    assert headroom_share({"az_w_rms": 5.0}, {"az_w_rms": -40.0}) == -12.5  # worse than passive
    assert headroom_share({"az_w_rms": -40.0}, {"az_w_rms": -40.0}) == 100.0
    assert math.copysign(1.0, headroom_share({"az_w_rms": 0.0}, {"az_w_rms": -40.0})) == 1.0
    for bound in (0.0, 3.0, None):  # no headroom to share
        assert headroom_share({"az_w_rms": -10.0}, {"az_w_rms": bound}) is None
    assert headroom_share({"az_w_rms": None}, {"az_w_rms": -40.0}) is None


def test_all_includes_the_reference_rows_and_every_registered_controller():
    from controller.registry import CONTROLLERS

    names = _controllers("all")
    assert ACTIVE_BOUND in names and "passive" not in names
    assert set(names) == set(CONTROLLERS) - {"passive"}  # mpc-oracle too, once registered
    # a controller beside the bound: names separated by commas, repeats and passive dropped
    assert _controllers(f"skyhook, {ACTIVE_BOUND},passive,skyhook") == ["skyhook", ACTIVE_BOUND]
    assert _controllers(f"all,{ACTIVE_BOUND}") == names


def _one(change):
    return {"metrics": {"az_w_rms": 1.0, "bumpstop_contacts": 0}, "change_pct": change}


def test_shares_in_the_text_report_only_when_the_bound_ran():
    results = {"random-road": {"passive": _one({"az_w_rms": 0.0}),
                               "skyhook": _one({"az_w_rms": -12.0}),
                               ACTIVE_BOUND: _one({"az_w_rms": -48.0})},
               "bump-single": {"passive": _one({"az_w_rms": 0.0}),
                               "skyhook": _one({"az_w_rms": -5.0})}}
    add_headroom_shares(results)
    assert results["random-road"]["skyhook"]["headroom_share_pct"] == 25.0
    assert results["random-road"][ACTIVE_BOUND]["headroom_share_pct"] == 100.0
    assert results["random-road"]["passive"]["headroom_share_pct"] == 0.0
    assert results["bump-single"]["skyhook"]["headroom_share_pct"] is None
    table = format_headroom(results)
    sky = next(line for line in table.splitlines() if line.startswith("skyhook"))
    assert sky.split()[1:] == ["+25.0", "--"]  # random-road, bump-single
    assert table in format_report(results)
    without = {"bump-single": results["bump-single"]}
    assert format_headroom(without) is None and "Share of the headroom" not in \
        format_report(without)
    over_seeds = {"random-road": {"mpc": _one({"az_w_rms": -9.0}) | {
        "headroom_share_pct": 20.0, "headroom_share_pct_ci95": 2.5}}}
    assert "+20.0 ±2.5" in format_headroom(over_seeds)


def test_evaluate_json_has_the_active_row_and_the_shares(capsys):
    argv = ["evaluate", "--controller", ACTIVE_BOUND, "--scenarios", "random-road",
            "bump-single", "--duration", "2", "--json"]
    code, out, err = run(argv, capsys)
    assert code == 0, err
    data = json.loads(out)
    for scen in ("random-road", "bump-single"):
        assert set(data[scen]) == {"passive", ACTIVE_BOUND}
        for entry in data[scen].values():
            assert set(entry) == {"metrics", "change_pct", "headroom_share_pct"}
        bound = data[scen][ACTIVE_BOUND]
        assert bound["change_pct"]["az_w_rms"] < -20.0  # the active actuator was fitted
        assert bound["headroom_share_pct"] == 100.0
        assert data[scen]["passive"]["headroom_share_pct"] == 0.0
    code, text, err = run(argv[:-1], capsys)
    assert code == 0, err
    assert "Share of the headroom" in text
    assert f"{ACTIVE_BOUND} (%)" not in text  # one controller: no side-by-side block


def test_shares_over_seeds_are_per_seed_ratios_with_their_interval():
    """evaluate --seeds' layout from real 1 s runs (the engine's bare loop): the share is the
    mean of skyhook's per-seed gain over active-lq's on the same seed, and its t-interval."""
    campaign = campaign_from_dict(evaluate_spec(["skyhook", ACTIVE_BOUND], ["random-road"],
                                                [0, 1, 2], duration=1.0))
    rows = run_serial(campaign.runs)
    assert all(r["status"] == "ok" for r in rows), [r["error"] for r in rows]
    res = evaluate_results(campaign, rows)["random-road"]
    by = {(r["label"], r["seed"]): unflatten_metrics(r) for r in rows}
    shares = []
    for seed in (0, 1, 2):
        ref = by[("passive", seed)]
        sky = change_pct(by[("skyhook", seed)], ref)["az_w_rms"]
        bound = change_pct(by[(ACTIVE_BOUND, seed)], ref)["az_w_rms"]
        assert bound < 0
        shares.append(100.0 * sky / bound)
    mean = sum(shares) / 3
    sd = math.sqrt(sum((s - mean) ** 2 for s in shares) / 2)
    assert res["skyhook"]["headroom_share_pct"] == pytest.approx(mean, rel=1e-12)
    assert res["skyhook"]["headroom_share_pct_ci95"] == pytest.approx(
        stats.t.ppf(0.975, 2) * sd / math.sqrt(3), rel=1e-9)
    assert res[ACTIVE_BOUND]["headroom_share_pct"] == pytest.approx(100.0, rel=1e-14)
    assert res[ACTIVE_BOUND]["headroom_share_pct_ci95"] == pytest.approx(0.0, abs=1e-9)
    for entry in res.values():  # the existing keys are all there
        assert {"metrics", "change_pct", "change_pct_ci95", "seeds"} <= set(entry)
