"""``truck-hil sweep`` on the campaign engine: the weight override reaches the MPC, the output is
what the direct loop gives (keys, order and numbers), progress, errors before any run.

Real runs are short (1 s random roads after the settling, one LocalCluster worker on 127.0.0.1).
"""

import json
from dataclasses import replace

import numpy as np
import pytest

from hil import cli
from hil.campaign import campaign_from_dict
from hil.campaign.engine import build_controller
from hil.campaign.sweep import KEYS, sweep_spec
from hil.commands import sweep
from plant.params import load_params


@pytest.mark.parametrize("solver, name", [("ipm", "mpc"), ("osqp", "mpc-osqp")])
def test_weight_override_reaches_the_mpc_settings(solver, name):
    from controller.mpc.osqp_solver import OsqpSolver
    from controller.mpc.settings import PRESETS

    p = load_params()
    for preset in ("thesis", "tuned"):
        c = campaign_from_dict(sweep_spec([6.1, 26.1, 6.1], solver, preset))
        runs = [r for r in c.runs if not r.is_reference]
        assert [r.controller.weights for r in runs] == [{"cab_z_acc": 6.1},
                                                        {"cab_z_acc": 26.1}]
        assert all(r.controller.name == name for r in runs)
        ctrl = build_controller(runs[0], p)
        assert ctrl.settings.weights.cab_z_acc == pytest.approx(6.1)
        base = PRESETS[preset]
        # Everything else as in the preset.
        assert ctrl.settings == replace(base, weights=replace(base.weights, cab_z_acc=6.1))
        assert isinstance(ctrl.solver, OsqpSolver) == (solver == "osqp")
        assert ctrl.name == name


@pytest.fixture(scope="module")
def swept():
    """One engine sweep of two values on a 1 s road (3 runs), JSON and stderr."""
    import io
    from contextlib import redirect_stderr, redirect_stdout

    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        rc = cli.main(["sweep", "--values", "6.1", "26.1", "--duration", "1", "--json",
                       "--workers", "1"])
    assert rc == 0, err.getvalue()
    return json.loads(out.getvalue()), err.getvalue(), out.getvalue()


def test_sweep_json_equals_the_direct_loop(swept):
    from controller.mpc import MpcController
    from controller.mpc.settings import PRESETS
    from hil.commands.simulate import DT_CTRL, TAU_C
    from hil.metrics import change_pct, compute_metrics
    from hil.offline import PLANT_DT, run_closed_loop
    from plant.scenarios import build_scenario

    res, err, text = swept
    p = load_params()
    exc = build_scenario("random-road", p, PLANT_DT, road_class="B", speed_kmh=70.0, seed=0,
                         duration=1.0)
    ref = compute_metrics(run_closed_loop(p, exc, None, dampers="passive"))
    base = PRESETS["thesis"]
    mpc = MpcController(p, None, solver="ipm",
                        settings=replace(base, weights=replace(base.weights, cab_z_acc=6.1)))
    m = compute_metrics(run_closed_loop(p, exc, mpc, dt_ctrl=DT_CTRL, tau_c=TAU_C))
    # the command's layout before the engine, built here the way it built it
    direct = {"scenario": "random-road", "road_class": "B", "speed_kmh": 70.0, "seed": 0,
              "duration": float(exc.t[-1] - exc.t_start), "solver": "ipm", "preset": "thesis",
              "passive": {k: ref[k] for k in KEYS},
              "rows": [{"cab_z_acc": 6.1, "metrics": {k: m[k] for k in KEYS},
                        "change_pct": {k: v for k, v in change_pct(m, ref).items()
                                       if k in KEYS}}]}
    want = json.loads(json.dumps(direct))
    assert list(res) == list(want)
    assert {k: v for k, v in res.items() if k != "rows"} == {
        k: v for k, v in want.items() if k != "rows"}
    row = res["rows"][0]
    assert list(row) == ["cab_z_acc", "metrics", "change_pct"]
    assert list(row["change_pct"]) == list(want["rows"][0]["change_pct"])  # key order too
    # Equal to rounding: the engine's worker processes run OpenBLAS single-threaded (Dask sets
    # OMP/OPENBLAS/MKL_NUM_THREADS=1), this process multi-threaded; the MPC's matrix products
    # then round differently (~1e-14 relative; with OPENBLAS_NUM_THREADS=1 here too the direct
    # loop gives the engine's numbers bit for bit). The passive truck is equal bit for bit.
    assert row["cab_z_acc"] == 6.1
    for part in ("metrics", "change_pct"):
        for k, v in want["rows"][0][part].items():
            assert row[part][k] == pytest.approx(v, rel=1e-9, abs=1e-12), (part, k)
    assert [r["cab_z_acc"] for r in res["rows"]] == [6.1, 26.1]
    for r in res["rows"]:
        assert len(r["change_pct"]["tire_force_rms"]) == 4
        mm, rr = r["metrics"]["az_w_rms"], res["passive"]["az_w_rms"]
        assert r["change_pct"]["az_w_rms"] == pytest.approx(100 * (mm - rr) / rr)
    # Different weights gave different closed loops (the override is not ignored).
    assert not np.isclose(res["rows"][0]["metrics"]["az_w_rms"],
                          res["rows"][1]["metrics"]["az_w_rms"])
    assert "3/3" in err and "[" in err
    assert text.count("\n") == 1  # stdout is the one JSON object


def test_sweep_text_table(swept):
    out = sweep.format_table(swept[0])
    assert "Q_zc_ddot" in out and "tf1" in out and "26.1" in out and "seed 0, 1 s" in out
    assert len(out.splitlines()) == 3 + 2


@pytest.mark.parametrize("argv, msg", [(["--values", "-1"], "--values"),
                                       (["--values", "nan"], "--values"),
                                       (["--speed", "0"], "speed"),
                                       (["--workers", "0"], "--workers"),
                                       (["--scheduler", "localhost"], "tcp://HOST:8786"),
                                       (["--params", "no/such.yaml"], "no/such.yaml")])
def test_sweep_bad_input_exit_2(capsys, argv, msg):
    assert cli.main(["sweep", *argv]) == 2
    out = capsys.readouterr()
    assert msg in out.err and out.out == ""
