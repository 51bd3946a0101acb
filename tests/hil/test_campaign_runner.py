"""The campaign's run (hil/campaign/runner.py), the workers' warm-up and the in-process path of
plain ``truck-hil evaluate`` (hil/evaluation.py)."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import pytest

from hil import cli, evaluation
from hil.campaign import campaign_from_dict, execute_run, runner
from hil.campaign.bench import runs_for_overhead
from hil.campaign.table import METRIC_COLUMNS
from plant.params import TruckParams


def tiny(**over):
    spec = {"name": "t", "controllers": ["skyhook"], "seeds": [0], "durations": [0.5],
            "report": {"plots": False}}
    spec.update(over)
    return campaign_from_dict(spec)


def test_parsed_parameter_files_are_kept_per_process():
    c = tiny(params=[None, "tractor_semitrailer_unloaded.yaml"])
    files = {r.params.sha256: r.params for r in c.runs}
    default, unloaded = files["default"], next(f for k, f in files.items() if k != "default")
    assert runner.params_of(default) is runner.default_params()
    assert runner.params_of(unloaded) is runner.params_of(replace(unloaded))
    assert runner.params_of(unloaded) is not runner.params_of(default)
    assert runner.params_of(unloaded) != runner.params_of(default)


def test_controllers_get_the_design_truck_or_their_options():
    seen = []

    def make(name, params, design=None):
        seen.append((name, design))
        return object()

    c = tiny(controllers=["skyhook", {"name": "groundhook", "options": {"c_gnd": 1000}},
                          "mpc", {"name": "mpc", "label": "m2", "options": {"preset": "thesis"}}])
    for r in c.runs:
        if not r.is_reference:
            runner.build_controller(r, runner.default_params(), make=make)
    default = runner.default_params()
    assert seen[0] == ("skyhook", default)  # the loaded truck, not None (no second parse)
    assert seen[1] == ("groundhook", {"c_gnd": 1000.0})
    assert seen[2] == ("mpc", default)
    assert seen[3] == ("mpc", {"preset": "thesis", "design_params": default})


def test_in_process_runs_keep_their_trajectory_and_equal_the_task():
    c = tiny()
    done = runner.run_in_process(c.runs, "t")
    assert [d.run for d in done] == list(c.runs)
    for d in done:
        assert d.trajectory.controller == d.run.controller.name
        assert d.trajectory.scenario == "random-road"
        row = execute_run(d.run, "t")
        assert row["status"] == "ok" and d.row["status"] == "ok"
        assert all(d.row[k] == row[k] for k in METRIC_COLUMNS)


def test_a_refused_controller_raises_in_process_and_is_a_row_on_the_engine():
    c = tiny(controllers=[{"name": "sh-add", "options": {"acc_source": "bogus"}}])
    run = next(r for r in c.runs if not r.is_reference)
    with pytest.raises(runner.RunInputError, match="controller 'sh-add'.*acc_source"):
        runner.run_in_process([run])
    row = execute_run(run)
    assert row["status"] == "error" and "RunInputError" in row["error"]
    assert "acc_source" in row["error"]


def test_the_sensor_seed_enters_the_key_only_when_given():
    run = next(r for r in tiny(estimators=["kalman"]).runs if not r.is_reference)
    assert replace(run, sensor_seed=None).key == run.key
    seeded = replace(run, sensor_seed=3)
    assert seeded.key != run.key and seeded.inputs()["sensor_seed"] == 3
    ref = replace(run.reference(), sensor_seed=3)  # the passive truck reads no sensor
    assert ref.key == run.reference().key


def test_plain_evaluate_runs_on_the_engine_in_process(monkeypatch, capsys):
    calls = []
    real = evaluation.run_in_process

    def spy(runs, *a, **kw):
        calls.append(list(runs))
        return real(runs, *a, **kw)

    monkeypatch.setattr(evaluation, "run_in_process", spy)
    code = cli.main(["evaluate", "--controller", "skyhook", "--scenarios", "bump-single",
                     "--duration", "0.5", "--estimator", "both", "--seed", "3", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0 and set(out) == {"none", "kalman", "kept_pct"}
    (runs,) = calls  # one load case: one call with all its runs
    assert [(r.controller.name, r.estimator) for r in runs] == [
        ("passive", "none"), ("skyhook", "none"), ("skyhook", "kalman")]
    assert runs[0].seed is None  # the bump: no road seed; the sensors get --seed
    assert runs[2].sensor_seed == 3
    assert "estimation_error" in out["kalman"]["bump-single"]["skyhook"]


def test_the_fixed_cost_amortises_from_runs_for_overhead():
    n = runs_for_overhead(1.0, 0.01, 0.5, 0.05)
    assert n == 67
    assert (1.0 + n * 0.01) / (n * 0.5) < 0.05 <= (1.0 + (n - 1) * 0.01) / ((n - 1) * 0.5)
    assert runs_for_overhead(1.0, 0.03, 0.5, 0.05) is None  # per run alone above 5 %
    assert runs_for_overhead(0.0, 0.0, 0.5, 0.05) == 1


def test_workers_warm_up_and_start_quiet():
    import dask
    from distributed import Client

    from hil.campaign.engine import local_cluster
    from hil.campaign.warmup import WarmUp, first_of_each_controller

    c = tiny(controllers=["skyhook", "groundhook"], seeds=[0, 1])
    assert [r.controller.name for r in first_of_each_controller(c.runs)] == [
        "passive", "skyhook", "groundhook"]
    os.environ.pop("MALLOC_TRIM_THRESHOLD_", None)  # as a shell starts the client
    with local_cluster(1) as cluster, Client(cluster) as client:
        before = client.run(runner.default_params.cache_info)
        client.register_plugin(WarmUp(c.runs))
        after = client.run(runner.default_params.cache_info)
        env = client.run(os.environ.get, "MALLOC_TRIM_THRESHOLD_")
        profile = client.run(dask.config.get, "distributed.worker.profile.enabled")
        tick = client.run(dask.config.get, "distributed.admin.tick.interval")
    assert [i.currsize for i in before.values()] == [0]  # a fresh worker
    assert [i.currsize for i in after.values()] == [1]  # the truck parsed before any task
    assert list(env.values()) == [None]
    assert list(profile.values()) == [False] and list(tick.values()) == ["1s"]
    assert isinstance(runner.default_params(), TruckParams)
