"""``truck-hil simulate`` / ``evaluate``: JSON schema, clean stdout, progress on stderr, errors.

The closed loop is replaced by a fake backend (synthetic trajectories) so these tests check the
command plumbing; test_real_backend_* runs the real plant when hil.offline exists.
"""

import json
from types import SimpleNamespace

import pytest

from dbc.timing import ACTUATION_DELAY
from hil import cli
from hil.commands import simulate
from hil.metrics import METRIC_KEYS
from plant.scenarios import SCENARIOS
from tests.hil.fake_traj import make_traj

CONTROLLERS = ("passive", "constant", "mpc")
SCALE = {"passive": 1.0, "constant": 0.9, "mpc": 0.5}


@pytest.fixture
def fake(monkeypatch):
    calls = []

    def make_controller(name, params, design_params=None):
        if name not in CONTROLLERS:
            raise ValueError(f"unknown controller {name!r}")
        return SimpleNamespace(name=name, design=design_params)

    def run_closed_loop(params, excitation, controller, dampers="semi-active", dt_ctrl=0.005,
                        tau_c=0.005):
        calls.append((excitation.name, controller.name, dampers, dt_ctrl, tau_c))
        return make_traj(duration=excitation.duration + excitation.dt, fs=1 / excitation.dt,
                         scale=SCALE[controller.name], scenario=excitation.name)

    monkeypatch.setattr(simulate, "_backend",
                        lambda: (run_closed_loop, make_controller, CONTROLLERS, 0.002))
    return calls


def run(argv, capsys):
    code = cli.main(argv)
    out = capsys.readouterr()
    return code, out.out, out.err


def test_simulate_json_schema(fake, capsys):
    code, out, err = run(["simulate", "--scenario", "bump-single", "--controller", "mpc",
                          "--json"], capsys)
    assert code == 0
    data = json.loads(out)  # stdout is exactly one JSON object
    assert list(data) == ["bump-single"]
    assert set(data["bump-single"]) == {"passive", "mpc"}
    for ctrl in ("passive", "mpc"):
        entry = data["bump-single"][ctrl]
        assert set(entry) == {"metrics", "change_pct"}
        assert set(METRIC_KEYS) <= set(entry["metrics"])
        assert set(METRIC_KEYS) <= set(entry["change_pct"])
        assert len(entry["metrics"]["tire_force_rms"]) == 4
    passive = data["bump-single"]["passive"]["change_pct"]
    assert all(v in (0.0, None) for v in passive.values() if not isinstance(v, list))
    assert data["bump-single"]["mpc"]["change_pct"]["az_w_rms"] == pytest.approx(-50.0, abs=0.5)
    assert passive["yaw_rate_dev_rms"] is None  # reference zero -> null
    # the passive reference ran with passive dampers, the controller with semi-active ones
    assert ("bump-single", "passive", "passive", 0.005, ACTUATION_DELAY) in fake
    assert ("bump-single", "mpc", "semi-active", 0.005, ACTUATION_DELAY) in fake
    assert "[" in err and "2/2" in err  # progress bar on stderr


def test_simulate_text_tables(fake, capsys):
    code, out, _ = run(["simulate", "--controller", "mpc", "--duration", "3"], capsys)
    assert code == 0
    assert "Percentage change in RMS" in out and "random-road" in out and "tf1" in out
    assert "-50.0" in out


def test_simulate_passive_only_runs_once(fake, capsys):
    code, out, _ = run(["simulate", "--scenario", "braking", "--json"], capsys)
    assert code == 0
    assert list(json.loads(out)["braking"]) == ["passive"]
    assert len(fake) == 1


def test_bad_params_file_exit_2(fake, capsys, tmp_path):
    bad = tmp_path / "truck.yaml"
    bad.write_text("name: x\ngravity: {value: 9.81, unit: m/s^2, source: s}\n")
    code, out, err = run(["simulate", "--params", str(bad), "--json"], capsys)
    assert code == 2 and out == ""
    assert str(bad) in err and "missing key" in err
    code, _, err = run(["evaluate", "--params", str(tmp_path / "nope.yaml")], capsys)
    assert code == 2 and "cannot read" in err


def test_unknown_controller_and_bad_options(fake, capsys):
    code, out, err = run(["simulate", "--controller", "skyhook-x"], capsys)
    assert code == 2 and "skyhook-x" in err and "mpc" in err and out == ""
    code, _, err = run(["simulate", "--speed", "-5"], capsys)
    assert code == 2 and "speed" in err
    with pytest.raises(SystemExit) as e:
        cli.main(["simulate", "--scenario", "slalom"])
    assert e.value.code == 2
    with pytest.raises(SystemExit):
        cli.main(["simulate", "--road-class", "Z"])


def test_evaluate_all(fake, capsys):
    code, out, err = run(["evaluate", "--json", "--duration", "2"], capsys)
    assert code == 0
    data = json.loads(out)
    assert list(data) == list(SCENARIOS)
    for scen in SCENARIOS:
        assert set(data[scen]) == set(CONTROLLERS)
    assert len(fake) == 5 * 3
    assert "15/15" in err


def test_evaluate_passive_prints_all_five(fake, capsys):
    code, out, _ = run(["evaluate", "--controller", "passive", "--duration", "2"], capsys)
    assert code == 0
    for scen in SCENARIOS:
        assert scen in out
    assert len(fake) == 5


def test_evaluate_plots(fake, capsys, tmp_path):
    code, _, err = run(["evaluate", "--controller", "mpc", "--scenarios", "random-road",
                        "steering", "--duration", "3", "--plots", str(tmp_path)], capsys)
    assert code == 0
    names = {p.name for p in tmp_path.glob("*.png")}
    assert "random-road_spectra_cab_acc.png" in names
    assert "random-road_time_tire_force.png" in names
    assert "steering_time_yaw_rate.png" in names
    assert all((tmp_path / n).stat().st_size > 1000 for n in names)


def _real_backend_available():
    try:
        simulate._backend()
    except RuntimeError:
        return False
    return True


@pytest.mark.skipif(not _real_backend_available(), reason="hil.offline not available yet")
def test_real_backend_simulate_json(capsys):
    code, out, err = run(["simulate", "--scenario", "bump-double", "--controller", "passive",
                          "--duration", "2", "--json"], capsys)
    assert code == 0, err
    data = json.loads(out)
    m = data["bump-double"]["passive"]["metrics"]
    assert set(METRIC_KEYS) <= set(m)
    assert m["az_w_rms"] > 0 and m["tire_force_ma"][0] > 0
