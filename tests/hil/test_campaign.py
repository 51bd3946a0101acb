"""Campaigns (hil/campaign): spec validation, the results table, CIs, and real Dask clusters.

The cluster tests start a real ``dask scheduler`` and two ``dask worker`` processes on
127.0.0.1 (no dashboard) and run tiny campaigns (2-3 s random roads) through them; one kills a
worker process mid-run and checks that every run still finishes.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pyarrow.parquet as pq
import pytest
import yaml
from scipy import stats

from hil.campaign import SpecError, campaign_from_dict, execute_run, run_campaign
from hil.campaign.plots import pareto
from hil.campaign.stats import mean_ci95, summarise
from hil.campaign.table import METRIC_COLUMNS, SCHEMA, ResultStore, flatten_metrics
from hil.cli import main

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
UNLOADED = "plant/params/tractor_semitrailer_unloaded.yaml"


def tiny(**over):
    spec = {"name": "tiny", "controllers": ["skyhook"], "scenarios": ["random-road"],
            "seeds": [0, 1], "durations": [2.0], "report": {"plots": False}}
    spec.update(over)
    return spec


# -- the spec ----------------------------------------------------------------------------------
@pytest.mark.parametrize("spec, key", [
    (tiny(seed=[0]), "seed"),
    (tiny(controllers=["skyhook", "nosuch"]), "controllers[1].name"),
    (tiny(controllers=[{"name": "skyhook", "options": {"c_skyy": 1.0}}]),
     "controllers[0].options.c_skyy"),
    (tiny(controllers=[{"name": "skyhook", "options": {"c_sky": "big"}}]),
     "controllers[0].options.c_sky"),
    (tiny(controllers=[{"name": "skyhook", "weights": [{"cab_z_acc": 6.1}]}]),
     "controllers[0].weights"),
    (tiny(controllers=[{"name": "mpc", "weights": [{"cab_zz": 6.1}]}]),
     "controllers[0].weights[0].cab_zz"),
    (tiny(controllers=[{"name": "mpc", "options": {"preset": "best"}}]),
     "controllers[0].options.preset"),
    (tiny(controllers=[{"name": "constant", "options": {"force": [1.0, 2.0]}}]),
     "controllers[0].options.force"),
    (tiny(seeds="9-2"), "seeds"),
    (tiny(seeds=[0, 1.5]), "seeds[1]"),
    (tiny(speeds=[70, -1]), "speeds[1]"),
    (tiny(durations=["long"]), "durations[0]"),
    (tiny(road_classes=["Z"]), "road_classes[0]"),
    (tiny(scenarios=["moon"]), "scenarios[0]"),
    (tiny(params=["no/such/file.yaml"]), "params[0]"),
    (tiny(report={"metrics": ["az_w_rmss"]}), "report.metrics[0]"),
    (tiny(report={"plot": True}), "report.plot"),
    (tiny(runs=[{"controller": "mpc"}]), "controllers"),
    ({"runs": [{"controller": "mpc", "sped": 3}]}, "runs[0].sped"),
])
def test_spec_errors_name_the_key(spec, key):
    with pytest.raises(SpecError) as err:
        campaign_from_dict(spec)
    assert str(err.value).startswith(f"{key}:"), str(err.value)


def test_cli_refuses_a_bad_spec_with_exit_2_before_any_run(tmp_path, capsys):
    spec = tmp_path / "bad.yaml"
    spec.write_text(yaml.safe_dump(tiny(controllers=[{"name": "skyhook",
                                                      "options": {"c_sky": [1, 2]}}])))
    assert main(["campaign", str(spec), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "controllers[0].options.c_sky" in err
    assert not (tmp_path / "out").exists()


def test_expansion_is_the_product_with_one_reference_per_road():
    c = campaign_from_dict(tiny(
        controllers=["passive", "skyhook",
                     {"name": "mpc", "options": {"preset": "thesis"},
                      "weights": [{"cab_z_acc": 6.1}, {"cab_z_acc": 26.1}]}],
        scenarios=["random-road", "bump-single"], seeds="0-2", params=[None, UNLOADED]))
    refs = [r for r in c.runs if r.is_reference]
    others = [r for r in c.runs if not r.is_reference]
    # random road: 3 seeds x 2 trucks; the bump does not use the seed: 1 x 2 trucks
    assert len(refs) == 3 * 2 + 2
    assert len(others) == 3 * len(refs)
    assert len({r.key for r in c.runs}) == len(c.runs)
    assert {r.reference().key for r in others} == {r.key for r in refs}
    assert {r.controller.label for r in others} == {
        "skyhook", "mpc[cab_z_acc=6.1]", "mpc[cab_z_acc=26.1]"}
    assert all(r.seed is None and r.road_class is None for r in c.runs
               if r.scenario == "bump-single")
    assert campaign_from_dict(tiny(name="other")).runs[0].key == c.runs[0].key  # inputs only
    a, b = (campaign_from_dict(tiny(controllers=[{"name": "skyhook", "label": lab,
                                                  "options": {"c_sky": v}}])).runs[-1]
            for lab, v in (("a", 45000), ("b", 45000.0)))
    assert a.key == b.key


def test_explicit_run_list():
    c = campaign_from_dict({"runs": [{"controller": "skyhook", "seed": [3, 4], "duration": 2},
                                     {"controller": {"name": "mpc", "label": "m"},
                                      "scenario": "steering"}]})
    assert [(r.controller.label, r.scenario, r.seed) for r in c.runs] == [
        ("passive", "random-road", 3), ("passive", "random-road", 4), ("passive", "steering", None),
        ("skyhook", "random-road", 3), ("skyhook", "random-road", 4), ("m", "steering", None)]


def test_example_specs_are_valid():
    files = sorted((ROOT / "examples").glob("*.yaml"))
    assert len(files) >= 3
    for f in files:
        c = campaign_from_dict(yaml.safe_load(f.read_text()), f.stem, f.parent)
        assert c.runs


# -- table and statistics ----------------------------------------------------------------------
def test_row_of_a_real_run_fills_every_metric_column(tmp_path):
    c = campaign_from_dict(tiny(seeds=[0], durations=[1.0]))
    row = execute_run(c.runs[0], "tiny", "v0")
    assert row["status"] == "ok", row["error"]
    assert set(METRIC_COLUMNS) <= set(row) and all(row[k] is not None for k in METRIC_COLUMNS)
    assert row["run_duration"] == 1.0 and row["version"] == "v0"
    store = ResultStore(tmp_path)
    store.append(row)
    back = pq.read_table(tmp_path / "runs").to_pylist()
    assert back == [{k: row.get(k) for k in SCHEMA.names}]
    with pytest.raises(ValueError, match="new_metric"):
        flatten_metrics({**{"az_w_rms": 1.0}, "new_metric": 1.0})


def test_a_failing_run_is_a_row_with_its_error():
    c = campaign_from_dict(tiny(seeds=[0], controllers=[
        {"name": "sh-add", "options": {"acc_source": "bogus"}}]))
    row = execute_run(c.runs[-1])
    assert row["status"] == "error" and "acc_source" in row["error"]
    assert all(row.get(k) is None for k in METRIC_COLUMNS)


def test_mean_ci95_is_the_t_interval():
    xs = [1.0, 2.0, 4.0, 7.0]
    iv = mean_ci95(xs + [None])
    lo, hi = stats.t.interval(0.95, len(xs) - 1, loc=np.mean(xs), scale=stats.sem(xs))
    assert iv.n == 4 and iv.mean == pytest.approx(3.5)
    assert iv.ci95 == pytest.approx((hi - lo) / 2)
    assert mean_ci95([2.0]).ci95 is None and mean_ci95([]).mean is None


def test_summary_pairs_each_run_with_its_own_seed():
    def row(key, ref, ctrl, seed, az):
        return {"key": key, "reference_key": ref, "controller": ctrl, "label": ctrl,
                "scenario": "random-road", "params": None, "design_params": None,
                "road_class": "B", "speed_kmh": 70.0, "run_duration": None, "seed": seed,
                "status": "ok", "az_w_rms": az}
    rows = [row("p0", "p0", "passive", 0, 1.0), row("p1", "p1", "passive", 1, 2.0),
            row("s0", "p0", "skyhook", 0, 0.9), row("s1", "p1", "skyhook", 1, 1.6),
            row("p2", "p2", "passive", 2, 1.0), {**row("s2", "p2", "skyhook", 2, 5.0),
                                                 "status": "error"}]
    (g,) = summarise(rows, ["az_w_rms"])
    assert g.seeds == [0, 1] and g.n["az_w_rms"] == 2
    assert g.change_pct["az_w_rms"] == pytest.approx(-15.0)  # mean of -10 % and -20 %
    assert g.change_pct_ci95["az_w_rms"] == pytest.approx(
        stats.t.ppf(0.975, 1) * stats.sem([-10.0, -20.0]))


def test_pareto_front():
    pts = [(0.0, 0.0), (1.0, -5.0), (-1.0, 1.0), (2.0, -5.0), (-2.0, -1.0)]
    assert pareto(pts) == [4, 1]


# -- on a real Dask cluster --------------------------------------------------------------------
def _dask(*args: str, log: Path) -> subprocess.Popen:
    return subprocess.Popen([str(BIN / "dask"), *args], stdout=subprocess.DEVNULL,
                            stderr=log.open("w"), start_new_session=True, cwd=ROOT)


@pytest.fixture
def cluster(tmp_path):
    """A real scheduler and two single-threaded workers (no nanny), each its own process."""
    sfile = tmp_path / "scheduler.json"
    # --dashboard-address: the HTTP server (health, metrics) runs even with --no-dashboard,
    # on all interfaces unless told otherwise
    loopback = ("--no-dashboard", "--dashboard-address", "127.0.0.1:0")
    procs = [_dask("scheduler", "--host", "127.0.0.1", "--port", "0", *loopback,
                   "--scheduler-file", str(sfile), log=tmp_path / "scheduler.log")]
    try:
        for i in range(2):
            procs.append(_dask("worker", "--scheduler-file", str(sfile), "--host", "127.0.0.1",
                               "--nthreads", "1", "--no-nanny", *loopback,
                               "--death-timeout", "60", log=tmp_path / f"worker{i}.log"))
        from distributed import Client

        for _ in range(600):
            if sfile.is_file() and sfile.stat().st_size:
                break
            time.sleep(0.1)
        address = json.loads(sfile.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        with Client(address, timeout=60) as client:
            client.wait_for_workers(2, timeout=120)
            pids = client.run(os.getpid)
        assert set(pids.values()) == {p.pid for p in procs[1:]}
        for p in procs:  # every socket the cluster listens on is on loopback
            listening = [c.laddr.ip for c in psutil.Process(p.pid).net_connections("inet")
                         if c.status == psutil.CONN_LISTEN]
            assert listening and all(ip.startswith("127.") for ip in listening), listening
        yield address, pids, procs
    finally:
        _stop(procs, sfile)


def _stop(procs: list[subprocess.Popen], sfile: Path) -> None:
    """Shut the cluster down through the scheduler, then kill what is left (ours only)."""
    if sfile.is_file() and any(p.poll() is None for p in procs):
        from distributed import Client

        try:
            with Client(scheduler_file=str(sfile), timeout=5) as client:
                client.shutdown()
        except (OSError, TimeoutError):
            pass
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


def test_campaign_on_a_real_scheduler_with_two_workers_and_resume(cluster, tmp_path):
    address, pids, _ = cluster
    c = campaign_from_dict(tiny(controllers=["skyhook", "groundhook"], durations=[1.0]))
    out = tmp_path / "out"
    res = run_campaign(c, out, scheduler=address, progress=False)
    assert res.ran == len(c.runs) == 6 and res.failed == 0 and res.workers == 2
    rows = pq.read_table(out / "runs").to_pylist()
    assert sorted(r["key"] for r in rows) == sorted(r.key for r in c.runs)
    assert {r["worker"] for r in rows} <= set(pids)
    assert all(r["status"] == "ok" and r["wall_time_s"] > 0 for r in rows)
    groups = summarise(rows, ["az_w_rms"])
    assert sorted(g.axes["label"] for g in groups) == ["groundhook", "skyhook"]
    assert all(g.n["az_w_rms"] == 2 and math.isfinite(g.change_pct_ci95["az_w_rms"])
               for g in groups)
    again = run_campaign(c, out, scheduler=address, progress=False)
    assert again.ran == 0 and again.skipped == 6
    assert [r["az_w_rms"] for r in again.rows] == [r["az_w_rms"] for r in res.rows]
    more = run_campaign(campaign_from_dict(tiny(controllers=["skyhook", "groundhook"],
                                                seeds=[0, 1, 2], durations=[1.0])), out,
                        scheduler=address,
                        progress=False)
    assert more.ran == 3 and more.skipped == 6  # seed 2: its reference and two controllers
    class Interrupt(Exception):
        pass

    def stop_after_two(row, client, seen=[]):  # noqa: B006 - a counter for this test
        seen.append(row["key"])
        if len(seen) == 2:
            raise Interrupt

    cut = tmp_path / "cut"
    with pytest.raises(Interrupt):  # an interrupted campaign keeps the runs it finished
        run_campaign(c, cut, scheduler=address, progress=False, on_row=stop_after_two)
    assert len(list((cut / "runs").glob("*.parquet"))) == 2
    rest = run_campaign(c, cut, scheduler=address, progress=False)
    assert rest.ran == 4 and rest.skipped == 2
    redo = run_campaign(c, out, scheduler=address, progress=False, rerun=True)
    assert redo.ran == 6
    assert [r["az_w_rms"] for r in redo.rows] == [r["az_w_rms"] for r in res.rows]  # seeded


def test_a_worker_killed_mid_run_loses_no_run(cluster, tmp_path):
    address, pids, procs = cluster
    ours = {p.pid for p in procs[1:]}
    c = campaign_from_dict(tiny(controllers=["skyhook", "groundhook", "hybrid"], seeds=[0, 1],
                                durations=[3.0]))
    killed: dict[str, object] = {}

    def kill_one(row, client):
        if killed:
            return
        busy = {w: list(ts) for w, ts in client.processing().items() if ts}
        victim = next(iter(busy))
        pid = pids[victim]
        assert pid in ours  # only a process this test started
        os.kill(pid, signal.SIGKILL)
        killed.update(address=victim, tasks=busy[victim])

    res = run_campaign(c, tmp_path / "out", scheduler=address, progress=False, on_row=kill_one)
    assert killed and killed["tasks"]
    assert res.ran == len(c.runs) == 8 and res.failed == 0
    rows = {r["key"]: r for r in pq.read_table(tmp_path / "out" / "runs").to_pylist()}
    assert set(rows) == {r.key for r in c.runs}
    assert all(r["status"] == "ok" for r in rows.values())
    for task in killed["tasks"]:  # the victim's runs were retried on the other worker
        row = rows[str(task).removeprefix("run-")]
        assert row["worker"] != killed["address"]


def test_cli_runs_a_campaign_on_a_local_cluster(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump(tiny(seeds=[0], report={
        "metrics": ["az_w_rms", "ax_w_rms", "tire_force_rms"], "plots": True})))
    out = tmp_path / "out"
    assert main(["campaign", str(spec), "--out", str(out), "--workers", "1", "--json",
                 "--no-progress"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["runs"] == 2 and summary["ran"] == 2 and summary["workers"] == 1
    (g,) = summary["groups"]
    assert g["label"] == "skyhook" and g["seeds"] == [0]
    assert set(g["change_pct"]) == {"az_w_rms", "ax_w_rms", "tire_force_rms_fl",
                                    "tire_force_rms_fr",
                                    "tire_force_rms_rl", "tire_force_rms_rr",
                                    "tire_force_rms_front"}
    assert g["change_pct_ci95"]["az_w_rms"] is None  # one seed: no interval
    assert (out / "summary.json").is_file() and (out / "summary.txt").is_file()
    assert sorted(summary["plots"]) == [
        "tradeoff_random-road_loaded_truck_ax_w_rms.png",
        "tradeoff_random-road_loaded_truck_tire_force_rms_front.png"]
    assert all((out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for f in summary["plots"])
    assert main(["campaign", str(spec), "--out", str(out), "--workers", "1",
                 "--no-progress"]) == 0
    text = capsys.readouterr().out
    assert "skyhook" in text and "(0 ran, 2 already done, 0 failed)" in text


def test_cli_refuses_a_malformed_scheduler_address(tmp_path, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump(tiny()))
    assert main(["campaign", str(spec), "--out", str(tmp_path / "o"), "--scheduler",
                 "127.0.0.1:8786"]) == 2
    assert "--scheduler must be an address like tcp://HOST:8786" in capsys.readouterr().err


def test_an_unreachable_scheduler_is_a_runtime_error(tmp_path):
    with pytest.raises(RuntimeError, match="cannot reach the Dask scheduler"):
        run_campaign(campaign_from_dict(tiny()), tmp_path, scheduler="tcp://127.0.0.1:9",
                     connect_timeout=1.0, progress=False)


def test_bench_campaign_target_measures_1_and_2_workers_against_the_bare_loop(capsys):
    from hil.campaign import bench

    assert [r.controller.label for r in bench.bench_campaign(2, 0.5).runs] == [
        "passive", "skyhook"]  # a 2-run toy campaign
    assert len(bench.bench_campaign(20, 10.0).runs) == 20
    assert main(["bench", "campaign", "--runs", "2", "--duration", "0.5", "--workers", "1", "2",
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["runs"] == 2 and [e["workers"] for e in rep["engine"]] == [1, 2]
    assert all(e["failed"] == 0 and e["equal_to_bare_loop"] for e in rep["engine"])
    assert rep["speedup_workers"] == 2 and rep["speedup"] > 0
    assert rep["overhead_per_run_s"] == pytest.approx(
        (rep["engine"][0]["wall_s"] - rep["bare_loop_s"]) / 2)
    for s in [rep["bare_run_s"]] + [e["run_s"] for e in rep["engine"]]:
        assert s["n"] == 2 and 0 < s["p50_s"] <= s["p99_s"] <= s["max_s"]
    for e in rep["engine"]:  # the runs alone: the wall time less the cluster's start and close
        assert e["close_s"] > 0 and 0 < e["running_s"] < e["wall_s"] - e["start_s"]
    one, two = rep["engine"]
    assert rep["speedup_runs_only"] == pytest.approx(one["running_s"] / two["running_s"])
    assert rep["overhead_per_run_runs_only_s"] == pytest.approx(
        (one["running_s"] - rep["bare_loop_s"]) / 2)
    assert rep["fixed_s"] == pytest.approx(one["start_s"] + one["close_s"])
    assert "runs_for_5pct" in rep and "bare_cold_s" not in rep  # --cold not asked
    assert rep["bare_loop_1blas_s"] > 0 and rep["overhead_runs_only_1blas_pct"] == pytest.approx(
        100 * (one["running_s"] / rep["bare_loop_1blas_s"] - 1))
    text = bench.format_report(rep)
    assert "speed-up 2 workers vs 1" in text and "p99" in text and "engine overhead" in text
    assert "the runs alone" in text and "fixed cost on 1 worker" in text


def test_bench_campaign_cold_times_both_from_a_fresh_process(capsys):
    assert main(["bench", "campaign", "--runs", "2", "--duration", "0.5", "--workers", "1",
                 "--cold", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["bare_cold_s"] > 0 and rep["engine_cold_s"] > 0
    assert rep["overhead_cold_pct"] == pytest.approx(
        100 * (rep["engine_cold_s"] / rep["bare_cold_s"] - 1))


def test_evaluate_layout_over_seeds_matches_evaluate_per_seed():
    import argparse

    from hil.campaign import run_serial
    from hil.campaign.evaluate import evaluate_results, evaluate_spec
    from hil.commands.simulate import run_scenario
    from hil.report import scenario_results
    from plant.params import load_params

    c = campaign_from_dict(evaluate_spec(["skyhook"], ["random-road", "bump-single"], [0, 1],
                                         duration=0.5))
    res = evaluate_results(c, run_serial(c.runs))
    assert set(res) == {"random-road", "bump-single"}
    rr = res["random-road"]["skyhook"]
    assert rr["seeds"] == [0, 1] and res["bump-single"]["skyhook"]["seeds"] == [None]
    per_seed = []
    for seed in (0, 1):  # evaluate's own path, one seed at a time
        args = argparse.Namespace(road_class="B", speed=70.0, seed=seed, duration=0.5)
        trajs = run_scenario("random-road", ["skyhook"], load_params(), None, args)
        per_seed.append(scenario_results(trajs)["skyhook"]["change_pct"])
    for key in ("az_w_rms", "ax_w_rms"):
        vals = [p[key] for p in per_seed]
        assert rr["change_pct"][key] == pytest.approx(np.mean(vals), rel=1e-12)
        assert rr["change_pct_ci95"][key] == pytest.approx(
            stats.t.ppf(0.975, 1) * stats.sem(vals), rel=1e-9)
    fl = [p["tire_force_rms"][0] for p in per_seed]
    assert rr["change_pct"]["tire_force_rms"][0] == pytest.approx(np.mean(fl), rel=1e-12)
    assert res["bump-single"]["skyhook"]["change_pct_ci95"]["az_w_rms"] is None
    assert res["random-road"]["passive"]["change_pct"]["az_w_rms"] == 0.0


def test_weights_and_options_reach_the_controller():
    from controller.mpc.settings import THESIS_SETTINGS
    from hil.campaign.engine import build_controller
    from plant.params import load_params

    c = campaign_from_dict(tiny(controllers=[
        {"name": "mpc", "options": {"preset": "thesis"},
         "weights": [{"cab_z_acc": 6.1, "tire": [1, 1, 1, 1]}]},
        {"name": "skyhook", "options": {"c_sky": 12345.0}}], seeds=[0]))
    mpc, sky = (build_controller(r, load_params()) for r in c.runs if not r.is_reference)
    w = mpc.settings.weights
    assert w.cab_z_acc == 6.1 and w.tire == (1.0, 1.0, 1.0, 1.0)
    assert w.cab_roll == THESIS_SETTINGS.weights.cab_roll  # the rest is the preset's
    assert mpc.settings.damper_lag == THESIS_SETTINGS.damper_lag
    assert np.all(np.asarray(sky.c_sky) == 12345.0)


def test_a_spec_chooses_mpc_previews_road_estimate():
    from controller.mpc.road_estimate import SmoothedPreview
    from hil.campaign.engine import build_controller
    from plant.params import load_params

    c = campaign_from_dict(tiny(controllers=[
        {"name": "mpc-preview", "label": "fused", "options": {"road_estimate": "fused"}},
        {"name": "mpc-preview", "label": "default"}], seeds=[0]))
    fused, default = (build_controller(r, load_params()) for r in c.runs if not r.is_reference)
    assert not isinstance(fused.preview, SmoothedPreview)
    assert isinstance(default.preview, SmoothedPreview)
    with pytest.raises(SpecError, match="road_estimate"):
        campaign_from_dict(tiny(controllers=[{"name": "mpc", "options": {"road_estimate":
                                                                        "fused"}}]))
