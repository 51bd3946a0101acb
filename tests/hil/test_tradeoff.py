"""Trade-off study (hil/campaign/tradeoff.py, truck-hil campaign tradeoff): the Pareto front
against a brute-force check, the spec's errors, the plan, and a tiny sweep through a real
LocalCluster that writes the PNGs and the points files."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from hil.campaign import SpecError
from hil.campaign.tradeoff import (
    load_tradeoff_spec,
    pareto_front,
    plan_tradeoff,
    thin,
    tradeoff_spec_from_dict,
    with_overrides,
)
from hil.cli import main
from hil.commands.campaign_tradeoff import DEFAULT_SPEC

PNG = b"\x89PNG\r\n\x1a\n"


def brute_force_front(points):
    """i is on the front iff no j is <= in both coordinates and < in one (the definition)."""
    return {i for i, (x, y) in enumerate(points)
            if not any(x2 <= x and y2 <= y and (x2 < x or y2 < y) for x2, y2 in points)}


def test_pareto_front_against_brute_force():
    rng = np.random.default_rng(17)
    for trial in range(400):
        n = int(rng.integers(1, 30))
        if trial % 2:  # a coarse grid: ties in x, in y and equal points
            pts = [(float(a), float(b)) for a, b in rng.integers(-3, 4, size=(n, 2))]
        else:
            pts = [(float(a), float(b)) for a, b in rng.normal(size=(n, 2))]
        front = pareto_front(pts)
        assert set(front) == brute_force_front(pts), pts
        assert len(front) == len(set(front))
        assert [pts[i] for i in front] == sorted(pts[i] for i in front)
    assert pareto_front([]) == []
    # hand-made: (1, -5) and (-2, -1) lead; (2, -5) is beaten by (1, -5), (0, 0) by (-2, -1)
    assert pareto_front([(0.0, 0.0), (1.0, -5.0), (-1.0, 1.0), (2.0, -5.0), (-2.0, -1.0)]) \
        == [4, 1]
    assert pareto_front([(1.0, 1.0), (1.0, 1.0), (1.0, 2.0)]) == [0, 1]


def spec(**over):
    raw = {"name": "t", "seeds": [0], "road": {"duration": 2.0},
           "families": [{"family": "skyhook", "controller": "skyhook",
                         "lines": [{"knob": "options.c_sky", "scale": 15000.0,
                                    "values": [2, 8]}]}]}
    raw.update(over)
    return raw


def fam(controller, *lines, **kw):
    return {"controller": controller, "lines": list(lines), **kw}


@pytest.mark.parametrize("raw, words", [
    (spec(colour="red"), ["colour", "unknown key"]),
    (spec(seeds="4-1"), ["seeds", "'4-1'"]),
    (spec(road={"speed": -5}), ["road.speed", "-5"]),
    (spec(road={"lanes": 2}), ["road.lanes"]),
    (spec(quick={"values": 0}), ["quick.values", "0"]),
    (spec(families=[]), ["families", "[]"]),
    (spec(families=[{"lines": []}]), ["families[0].controller", "None"]),
    (spec(families=[fam("skyhook")]), ["families[0].lines", "[]"]),
    (spec(families=[fam("skyhook", {"knob": "c_sky", "values": [1]})]),
     ["families[0].lines[0].knob", "'c_sky'"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1, "big"]})]),
     ["families[0].lines[0].values[1]", "'big'"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1, 1]})]),
     ["families[0].lines[0].values", "repeated"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1], "scale": 0})]),
     ["families[0].lines[0].scale", "0"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1],
                                    "relative": True})]),
     ["families[0].lines[0].relative", "options.c_sky"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1]}),
                    fam("skyhook", {"knob": "options.c_sky", "values": [2]})]),
     ["families[1].family", "'skyhook'", "twice"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1]},
                        {"knob": "options.c_sky", "values": [2]})]),
     ["families[0].lines[1].knob", "'options.c_sky'", "twice"]),
    (spec(families=[fam("skyhook", {"knob": "options.c_sky", "values": [1]}, reference=1)]),
     ["families[0].reference", "1"]),
    (spec(families=[fam("passive", {"knob": "options.x", "values": [1]})]),
     ["families[0].controller", "passive"]),
])
def test_spec_errors_name_the_key_and_value(raw, words):
    with pytest.raises(SpecError) as err:
        tradeoff_spec_from_dict(raw)
    for w in words:
        assert w in str(err.value), (w, str(err.value))


@pytest.mark.parametrize("family, words", [
    (fam("skyhook", {"knob": "options.c_skyy", "values": [1, 2]}),
     ["families[0].lines[0] (value 1)", "options.c_skyy", "unknown option for skyhook"]),
    (fam("skyhook", {"knob": "weights.cab_z_acc", "values": [1]}),
     ["families[0].lines[0].knob", "skyhook"]),
    (fam("mpc", {"knob": "weights.cab_zz", "values": [1]}),
     ["families[0]", "cab_zz", "unknown MPC weight"]),
    (fam("mpc", {"knob": "weights.u", "values": [1]}, options={"preset": "best"}),
     ["families[0].options.preset", "'best'"]),
    (fam("sh-add", {"knob": "options.acc_source", "values": [1]}),
     ["families[0].lines[0] (value 1)", "options.acc_source", "expected string"]),
])
def test_plan_errors_name_the_line_and_value(family, words):
    with pytest.raises(SpecError) as err:
        plan_tradeoff(tradeoff_spec_from_dict(spec(families=[family])))
    for w in words:
        assert w in str(err.value), (w, str(err.value))


def test_unregistered_controllers_are_skipped_with_a_message():
    s = tradeoff_spec_from_dict(spec(families=[
        fam("mpc-nosuch", {"knob": "weights.u", "values": [1]}),
        fam("skyhook", {"knob": "options.c_sky", "values": [30000]})]))
    plan = plan_tradeoff(s)
    (msg,) = plan.skipped
    assert msg.startswith("families[0]: family 'mpc-nosuch' skipped: controller 'mpc-nosuch'")
    assert "not registered" in msg and "skyhook" in msg
    assert [st.label for st in plan.settings] == ["skyhook c_sky=30000"]
    with pytest.raises(SpecError, match="no family with a registered controller"):
        plan_tradeoff(tradeoff_spec_from_dict(spec(families=[
            fam("mpc-nosuch", {"knob": "weights.u", "values": [1]})])))


def test_plan_values_scales_and_shared_runs():
    s = tradeoff_spec_from_dict(spec(seeds=[0, 1], families=[
        fam("mpc", {"knob": "weights.tire", "relative": True, "values": [0.5, 1]},
            {"knob": "weights.cab_z_acc", "values": [5, 10]}, options={"preset": "tuned"}),
        fam("sh-add", {"knob": "options.alpha", "scale": 2 * math.pi, "values": [2]})]))
    plan = plan_tradeoff(s)
    by = {st.label: st for st in plan.settings}
    assert by["mpc tire=0.5"].weights == {"tire": [1.25, 1.25, 0.5, 0.5]}
    assert by["mpc cab_z_acc=10"].weights == {"cab_z_acc": 10.0}
    # the preset's own value (tire x 1, cab_z_acc 5) is the preset itself: the same runs
    assert by["mpc tire=1"].weights == {} == by["mpc cab_z_acc=5"].weights
    assert [r.key for r in by["mpc tire=1"].runs] == [r.key for r in by["mpc cab_z_acc=5"].runs]
    assert by["sh-add alpha=2"].options == {"alpha": pytest.approx(4 * math.pi)}
    assert all(r.seed in (0, 1) and r.duration == 2.0 for st in plan.settings for r in st.runs)
    # 2 passive references, 3 distinct MPC settings and 1 sh-add on 2 seeds, each run once
    assert len(plan.campaign.runs) == 2 + 2 * 4
    assert [r.is_reference for r in plan.campaign.runs[:2]] == [True, True]


def test_quick_and_overrides():
    assert thin([1, 2, 3, 4, 5, 6], 3) == (1, 3, 6)
    assert thin([1, 2, 3, 4, 5], 3) == (1, 3, 5)
    assert thin([1, 2], 3) == (1, 2) and thin([1, 2, 3], 1) == (2,)
    s = load_tradeoff_spec(DEFAULT_SPEC)  # the shipped spec is valid
    q = with_overrides(s, quick=True)
    assert q.seeds == s.quick.seeds and q.road.duration == s.quick.duration
    assert all(len(ln.values) <= s.quick.values for f in q.families for ln in f.lines)
    o = with_overrides(s, seeds=[3, 4], duration=7.5)
    assert o.seeds == (3, 4) and o.road.duration == 7.5 and o.families == s.families
    with pytest.raises(SpecError, match="--duration"):
        with_overrides(s, duration=0.0)


def test_tiny_sweep_on_a_local_cluster_writes_the_figures_and_points(tmp_path, capsys):
    f = tmp_path / "t.yaml"
    f.write_text(yaml.safe_dump(spec(families=[
        fam("skyhook", {"knob": "options.c_sky", "scale": 15000.0, "values": [2, 8]}),
        fam("mpc-nosuch", {"knob": "weights.u", "values": [1]}),
        fam("active-lq", {"knob": "options.rho", "values": [0.85]}, reference=True)])))
    out, cache = tmp_path / "img", tmp_path / "cache"
    args = ["campaign", "tradeoff", "--spec", str(f), "--out", str(out), "--cache", str(cache),
            "--workers", "1", "--no-progress"]
    assert main([*args, "--json"]) == 0
    cap = capsys.readouterr()
    assert "family 'mpc-nosuch' skipped" in cap.err
    res = json.loads(cap.out)
    for name in ("tradeoff_az_tyre.png", "tradeoff_az_ax.png"):
        data = (out / name).read_bytes()
        assert data[:8] == PNG and len(data) > 20_000
    pts = json.loads((out / "tradeoff_points.json").read_text())
    assert pts["points"] == res["points"] and pts["seeds"] == [0] and pts["ran"] == 4
    assert [p["label"] for p in pts["points"]] == ["passive", "skyhook c_sky=2",
                                                   "skyhook c_sky=8", "active-lq rho=0.85"]
    assert [p["options"] for p in pts["points"][1:]] == [{"c_sky": 30000.0},
                                                         {"c_sky": 120000.0}, {"rho": 0.85}]
    assert [p["reference"] for p in pts["points"]] == [False, False, False, True]
    # the change against the passive row of the same seed, from the Parquet table itself
    table = pq.read_table(cache / "runs").to_pylist()
    (ref,) = [r for r in table if r["controller"] == "passive"]
    for p in pts["points"][1:3]:
        (row,) = [r for r in table if r["options"] == json.dumps(p["options"])]
        front, front_ref = (row["tire_force_rms_fl"] + row["tire_force_rms_fr"],
                            ref["tire_force_rms_fl"] + ref["tire_force_rms_fr"])
        want = {"az_w_rms": 100 * (row["az_w_rms"] / ref["az_w_rms"] - 1),
                "ax_w_rms": 100 * (row["ax_w_rms"] / ref["ax_w_rms"] - 1),
                "tire_force_rms_front": 100 * (front / front_ref - 1)}
        assert p["change_pct"] == pytest.approx(want, rel=1e-9)
        assert set(p["change_pct_ci95"].values()) == {None}  # one seed: no interval
    # the active reference is far ahead on az and ax, yet out of the front of the others
    active = pts["points"][3]["change_pct"]
    assert active["az_w_rms"] < -30 and active["ax_w_rms"] < -50
    for stem, xkey in (("tradeoff_az_tyre", "tire_force_rms_front"),
                       ("tradeoff_az_ax", "ax_w_rms")):
        xy = [(p["change_pct"][xkey], p["change_pct"]["az_w_rms"]) for p in pts["points"][:3]]
        assert {i for i, p in enumerate(pts["points"]) if p["pareto"][stem]} \
            == brute_force_front(xy)
    with (out / "tradeoff_points.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["label"] for r in rows] == [p["label"] for p in pts["points"]]
    assert float(rows[2]["az_w_rms_change_pct"]) == pytest.approx(
        pts["points"][2]["change_pct"]["az_w_rms"], rel=1e-5)
    # again: everything from the cache, nothing runs
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "0 runs ran, 4 from the cache, 0 failed" in text and "skyhook c_sky=8" in text


def test_campaign_refuses_tradeoff_options_with_a_spec_file(tmp_path, capsys):
    f = tmp_path / "s.yaml"
    f.write_text(yaml.safe_dump({"controllers": ["skyhook"], "durations": [2.0]}))
    assert main(["campaign", str(f), "--out", str(tmp_path / "o"), "--quick",
                 "--seeds", "0-1"]) == 2
    err = capsys.readouterr().err
    assert "--seeds, --quick: only with 'truck-hil campaign tradeoff'" in err
    assert not (tmp_path / "o").exists()
    assert main(["campaign", "tradeoff", "--out", str(tmp_path / "o"), "--spec",
                 str(tmp_path / "missing.yaml")]) == 2
    assert "cannot read" in capsys.readouterr().err
