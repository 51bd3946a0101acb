"""``truck-hil evaluate --seeds``: through the campaign engine, means and 95 % CIs in the tables
and the JSON, the single-seed output unchanged, errors before any run.

Real runs are kept tiny (1 s random roads, one LocalCluster worker on 127.0.0.1); the means
and intervals over several seeds are checked against evaluate's own path in
tests/hil/test_campaign.py (test_evaluate_layout_over_seeds_matches_evaluate_per_seed).
"""

from __future__ import annotations

import functools
import json

import pytest

from hil import cli
from hil.campaign import SpecError
from hil.campaign.evaluate import parse_seed_args
from hil.report import format_change_table, format_comparison, format_report, seeds_note

SHORT = ["--controller", "skyhook", "--scenarios", "random-road", "--duration", "1"]


def run(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.mark.parametrize("tokens, seeds", [(["0-9"], list(range(10))), (["3"], [3]),
                                           (["0-2", "5", "1"], [0, 1, 2, 5]),
                                           ([" 4 - 5 "], [4, 5])])
def test_seed_arguments(tokens, seeds):
    assert parse_seed_args(tokens) == seeds


@pytest.mark.parametrize("tokens", [["9-2"], ["x"], ["-1"], ["1.5"], []])
def test_bad_seed_arguments(tokens):
    with pytest.raises(SpecError, match="--seeds"):
        parse_seed_args(tokens)


def test_one_seed_on_the_engine_equals_the_plain_evaluate(capsys):
    code, plain, _ = run(["evaluate", *SHORT, "--json"], capsys)
    assert code == 0
    code, seeded, err = run(["evaluate", *SHORT, "--json", "--seeds", "0", "--workers", "1"],
                            capsys)
    assert code == 0, err
    a, b = json.loads(plain), json.loads(seeded)
    # as before, plus the headroom share (None: active-lq did not run)
    assert set(a["random-road"]["skyhook"]) == {"metrics", "change_pct", "headroom_share_pct"}
    for ctrl in ("passive", "skyhook"):
        e = b["random-road"][ctrl]
        assert set(e) == {"metrics", "change_pct", "change_pct_ci95", "seeds",
                          "headroom_share_pct", "headroom_share_pct_ci95"}
        assert e["headroom_share_pct"] is None and e["headroom_share_pct_ci95"] is None
        assert e["seeds"] == [0]
        assert e["metrics"] == a["random-road"][ctrl]["metrics"]  # bit for bit
        assert e["change_pct"] == a["random-road"][ctrl]["change_pct"]
        assert e["change_pct_ci95"]["az_w_rms"] is None  # one seed: no interval
        assert e["change_pct_ci95"]["tire_force_rms"] == [None] * 4
    assert "2/2 done" in err  # the engine's progress bar


@pytest.mark.parametrize("argv, msg", [
    (["--seeds", "0-1", "--plots", "out"], "--plots"),
    (["--seeds", "9-2"], "--seeds"),
    (["--seeds", "0", "--workers", "0"], "--workers must be >= 1"),
    (["--seeds", "0", "--scheduler", "127.0.0.1:8786"], "tcp://HOST:8786"),
    (["--seeds", "0", "--scheduler", "tcp://127.0.0.1:9", "--workers", "2"], "--workers"),
    (["--workers", "2"], "go with --seeds"),
    (["--out", "x"], "go with --seeds"),
    (["--seeds", "0", "--controller", "nosuch"], "nosuch"),
])
def test_bad_input_exit_2_before_any_run(argv, msg, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, out, err = run(["evaluate", *argv], capsys)
    assert code == 2 and out == ""
    assert msg in err
    assert list(tmp_path.iterdir()) == []


def test_an_unreachable_scheduler_is_exit_1(capsys, monkeypatch):
    import hil.campaign.evaluate as ev

    monkeypatch.setattr(ev, "run_campaign", functools.partial(ev.run_campaign,
                                                              connect_timeout=1.0))
    code, _, err = run(["evaluate", *SHORT, "--seeds", "0", "--scheduler",
                        "tcp://127.0.0.1:9"], capsys)
    assert code == 1 and "cannot reach the Dask scheduler" in err


def _entry(change, ci, seeds):
    return {"metrics": {"az_w_rms": 0.3, "rattle_margin_min": 0.05, "bumpstop_contacts": 0.5},
            "change_pct": change, "change_pct_ci95": ci, "seeds": seeds}


RESULTS = {
    "random-road": {
        "passive": _entry({"az_w_rms": 0.0, "tire_force_rms": [0.0] * 4},
                          {"az_w_rms": 0.0, "tire_force_rms": [0.0] * 4}, [0, 1, 2]),
        "skyhook": _entry({"az_w_rms": -12.34, "tire_force_rms": [-6.0, 1.0, None, 2.0]},
                          {"az_w_rms": 2.51, "tire_force_rms": [1.25, 0.5, None, None]},
                          [0, 1, 2]),
        "mpc": _entry({"az_w_rms": -30.0, "tire_force_rms": [1.0] * 4},
                      {"az_w_rms": 4.0, "tire_force_rms": [0.1] * 4}, [0, 1, 2])},
    "bump-single": {
        "passive": _entry({"az_w_rms": 0.0}, {"az_w_rms": None}, [None]),
        "skyhook": _entry({"az_w_rms": -5.0}, {"az_w_rms": None}, [None])},
}


def test_tables_print_mean_and_ci_half_width():
    table = format_change_table(RESULTS, "skyhook", "rms")
    rr = next(line for line in table.splitlines() if line.startswith("random-road"))
    assert "-12.3 ±2.5" in rr and "-6.0 ±1.2" in rr and "+2.0" in rr and "--" in rr
    bump = next(line for line in table.splitlines() if line.startswith("bump-single"))
    assert "-5.0" in bump and "±" not in bump  # deterministic: one run, no interval
    side = format_comparison(RESULTS, "rms")
    assert "-30.0 ±4.0" in side and "-12.3 ±2.5" in side
    note = seeds_note(RESULTS)
    assert note is not None and "seeds 0, 1, 2 (n = 3" in note and "95 %" in note
    text = format_report(RESULTS)
    assert text.startswith(note) and "0.5" in text  # bump-stop contacts: a mean
    bump_only = {"bump-single": RESULTS["bump-single"]}
    assert "none of these load cases uses the seed" in str(seeds_note(bump_only))


def test_tables_of_one_road_are_as_before():
    one = {s: {c: {"metrics": e["metrics"] | {"bumpstop_contacts": 0},
                   "change_pct": e["change_pct"]} for c, e in per.items()}
           for s, per in RESULTS.items()}
    assert seeds_note(one) is None
    text = format_report(one)
    assert "±" not in text and "Means over" not in text
    assert "-12.3" in text


def test_two_seeds_text_json_and_the_kept_table(capsys, tmp_path):
    import pyarrow.parquet as pq

    argv = ["evaluate", "--controller", "passive", "--scenarios", "random-road", "--duration",
            "1", "--seeds", "0-1", "--workers", "1", "--out", str(tmp_path)]
    code, text, err = run(argv, capsys)
    assert code == 0, err
    assert text.startswith("Means over the random-road seeds 0, 1 (n = 2;")
    rows = pq.read_table(tmp_path / "runs").to_pylist()
    assert sorted(r["seed"] for r in rows) == [0, 1] and len(rows) == 2
    code, out, err = run([*argv, "--json"], capsys)  # again: both runs are in the table
    assert code == 0 and "done" not in err  # nothing ran, no progress bar
    e = json.loads(out)["random-road"]["passive"]
    assert e["seeds"] == [0, 1]
    assert e["metrics"]["az_w_rms"] == pytest.approx(sum(r["az_w_rms"] for r in rows) / 2,
                                                     rel=1e-12)
    assert e["change_pct"]["az_w_rms"] == 0.0 and e["change_pct_ci95"]["az_w_rms"] == 0.0
