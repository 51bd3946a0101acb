"""Daemon configuration (controller/daemon/config.py) and the example file."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from controller.daemon.config import (
    ConfigError,
    config_from_dict,
    documented_keys,
    example_yaml,
    load_config,
)

EXAMPLE = Path(__file__).resolve().parents[2] / "controller" / "controller.example.yaml"


def test_example_file_is_generated_and_loads_to_the_defaults():
    assert EXAMPLE.read_text() == example_yaml(), \
        "regenerate: python -c 'from controller.daemon.config import example_yaml; ...'"
    cfg = load_config(EXAMPLE)
    assert cfg == load_config(None).__class__(**{**load_config(None).__dict__,
                                                 "source": str(EXAMPLE)})


def test_every_key_is_in_the_example_and_documented():
    raw = yaml.safe_load(EXAMPLE.read_text())
    keys = {f"{s}.{k}" for s, sec in raw.items() for k in sec}
    assert keys == set(documented_keys())
    assert all(doc.strip() for doc in documented_keys().values())


def test_docs_mention_every_key():
    docs = Path(__file__).resolve().parents[2] / "docs" / "daemon.md"
    text = docs.read_text()
    missing = [k for k in documented_keys() if f"`{k}`" not in text]
    assert not missing, missing


@pytest.mark.parametrize("raw,match", [
    ({"timing": {"dedline": 0.004}}, r"unknown key\(s\) timing\.dedline"),
    ({"timeing": {}}, r"unknown section\(s\) timeing"),
    ({"timing": {"deadline": "soon"}}, r"timing\.deadline: expected a number, got 'soon'"),
    ({"timing": {"deadline": 0.006}}, r"timing\.deadline .* must not exceed timing\.period"),
    ({"timing": {"deadline": -1}}, r"timing\.deadline: -1 is below the minimum"),
    ({"watchdog": {"recover_cycles": 2.5}}, r"watchdog\.recover_cycles: expected an integer"),
    ({"watchdog": {"recover_cycles": True}}, r"watchdog\.recover_cycles: expected an integer"),
    ({"realtime": {"sched_fifo": "yes"}}, r"realtime\.sched_fifo: expected true/false"),
    ({"realtime": {"cpu_affinity": [0, -1]}}, r"realtime\.cpu_affinity: expected a list"),
    ({"observability": {"log_level": "loud"}}, r"observability\.log_level: must be one of"),
    ({"observability": {"metrics_host": "0.0.0.0"}}, r"metrics_host must be a loopback"),
    ({"bus": {"interface": "udp_multicast"}}, r"udp_multicast is not allowed"),
    ({"bus": {"channel": None}}, r"bus\.channel: must not be null"),
    ({"safety": {"force_rate_max": float("nan")}}, r"safety\.force_rate_max: must be finite"),
    ({"bus": "vcan0"}, r"bus: must be a mapping"),
    (["bus"], r"top level must be a mapping"),
])
def test_bad_config_names_the_key(raw, match):
    with pytest.raises(ConfigError, match=match):
        config_from_dict(raw, "c.yaml")


def test_yaml_1_1_exponent_strings_are_numbers(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("safety:\n  force_rate_max: 2.4e6\n")
    assert load_config(p).safety.force_rate_max == 2.4e6


def test_unreadable_and_invalid_yaml(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config"):
        load_config(tmp_path / "missing.yaml")
    p = tmp_path / "bad.yaml"
    p.write_text("timing: [\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(p)


def test_overrides_win_over_the_file(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("bus:\n  channel: can0\n")
    cfg = load_config(p, {"bus": {"channel": "vcan1"}, "controller": {"name": "passive"}})
    assert cfg.bus.channel == "vcan1" and cfg.controller.name == "passive"


def test_deadline_must_precede_the_actuation_instant():
    with pytest.raises(ConfigError, match=r"timing\.deadline .* less than timing\.actuation_delay"):
        config_from_dict({"timing": {"deadline": 0.004, "actuation_delay": 0.003}}, "c.yaml")


def test_actuation_timing_agrees_across_daemon_plant_mpc_and_offline_loop():
    """Time-triggered actuation: one tau_c (dbc/timing.py, 5 ms) in every part that assumes
    it: the daemon, the plant node, the MPC, the baselines' delay models, the offline loop and
    the campaign runs."""
    import inspect

    from controller.baselines.clipped_lq import ClippedLqController
    from controller.baselines.sh_add import ShAddController
    from controller.daemon.main import timing_mismatch
    from controller.daemon.worker import controller_timing
    from controller.mpc.settings import MpcSettings
    from controller.registry import make_controller
    from dbc.database import CYCLE
    from dbc.timing import ACTUATION_DELAY
    from hil.campaign.runner import TAU_C
    from hil.offline import run_closed_loop
    from hil.plant_node import NodeConfig
    from plant.params import load_params

    cfg = load_config(None)
    node = NodeConfig()
    offline_tau = inspect.signature(run_closed_loop).parameters["tau_c"].default
    sh_tau = inspect.signature(ShAddController).parameters["tau_c"].default
    lq_tau = inspect.signature(ClippedLqController).parameters["tau_c"].default
    assert cfg.timing.actuation_delay == node.tau_c == MpcSettings().tau_c == offline_tau \
        == sh_tau == lq_tau == TAU_C == ACTUATION_DELAY == 0.005
    assert cfg.timing.period == node.period == MpcSettings().ts == CYCLE
    mpc = make_controller("mpc", load_params(), None)
    info = controller_timing(mpc)
    assert info == {"ts": 0.005, "tau_c": 0.005}
    assert timing_mismatch(cfg, info) == ""
    other = load_config(None, {"timing": {"actuation_delay": 0.0025, "deadline": 0.002,
                                          "deadline_margin": 0.0005}})
    assert "timing.actuation_delay = 0.0025 s" in timing_mismatch(other, info)


def test_max_state_age_defaults_to_the_deadline_and_cannot_reach_the_sequence_wrap():
    """An answer must be on the bus before the 4-bit state number recurs (15 periods)."""
    cfg = load_config(None)
    assert cfg.timing.max_state_age is None and cfg.timing.state_age_limit == cfg.timing.deadline
    assert load_config(None, {"timing": {"max_state_age": 0.065}}).timing.state_age_limit == 0.065
    # 0.066 + the 4 ms deadline reaches 14 periods (0.070 s)
    assert load_config(None, {"timing": {"max_state_age": 0.0659}}).timing.state_age_limit \
        == 0.0659
    with pytest.raises(ConfigError, match=r"c\.yaml: timing\.max_state_age \(0\.066 s\)"):
        config_from_dict({"timing": {"max_state_age": 0.066}}, "c.yaml")
    ok = config_from_dict({"timing": {"max_state_age": 1.0},
                           "testing": {"lockstep_plant": True}}, "c.yaml")
    assert ok.timing.state_age_limit == 1.0


def test_executor_auto_uses_a_thread_only_for_gil_releasing_or_trivial_controllers():
    from controller.daemon.config import resolved_executor

    def ex(**kw):
        over: dict = {"controller": {k: v for k, v in kw.items() if k in ("name", "executor")}}
        if "hold_gil" in kw or "factory" in kw:
            over["testing"] = {k: kw[k] for k in ("hold_gil", "factory") if k in kw}
        return resolved_executor(load_config(None, over))

    assert ex(name="mpc-c") == "process"  # the default: measured faster (docs/daemon.md)
    assert ex(name="mpc", executor="auto") == "process"  # the Python IPM holds the GIL
    assert ex(name="mpc-c", executor="auto") == "thread"
    assert ex(name="passive", executor="auto") == "thread"
    assert ex(name="passive", executor="auto", factory="m:f") == "process"
    assert ex(name="mpc", executor="thread") == "thread"
    assert ex(name="mpc-c", executor="process") == "process"
    with pytest.raises(ConfigError, match=r"testing\.hold_gil needs controller\.executor process"):
        config_from_dict({"controller": {"executor": "thread"}, "testing": {"hold_gil": True}},
                         "c.yaml")


@pytest.mark.parametrize("value, decoded, points", [
    (15500.0, "15504", "15488 or 15504"), (15490.0, "15488", "15488 or 15504"),
    (100.5, "96", "96 or 112"), (8.0, "0", "16")])
def test_force_max_off_the_dbc_grid_is_refused(value, decoded, points):
    with pytest.raises(ConfigError) as e:
        load_config(None, {"safety": {"force_max": value}})
    msg = str(e.value)
    assert f"safety.force_max = {value!r} N is not on the DBC's force grid" in msg
    assert "16 N steps" in msg and f"decodes as {decoded} N" in msg
    assert f"({points} N)" in msg


@pytest.mark.parametrize("value", [15488.0, 16.0, 15504.0, 4000])
def test_force_max_on_the_grid_is_accepted(value):
    assert load_config(None, {"safety": {"force_max": value}}).safety.force_max == value


def test_force_grid_is_the_configured_dbcs(tmp_path):
    """The grid is read from bus.dbc: with 32 N force steps 15 488 N is on it, 15 504 N not."""
    from dbc.database import DEFAULT_DBC

    text = DEFAULT_DBC.read_text()
    old = ' SG_ force_fl : 20|11@1- (16,0) [-16000|16000] "N"'
    assert old in text
    dbc = tmp_path / "coarse.dbc"
    dbc.write_text(text.replace(old, ' SG_ force_fl : 20|11@1- (32,0) [-16000|16000] "N"'))
    bus = {"dbc": str(dbc)}
    assert load_config(None, {"bus": bus, "safety": {"force_max": 15488.0}}).safety.force_max \
        == 15488.0
    with pytest.raises(ConfigError, match=r"15504\.0 N is not on .* 32 N steps"):
        load_config(None, {"bus": bus, "safety": {"force_max": 15504.0}})
    # an unreadable DBC is left to the bus.dbc check at start-up
    missing = {"dbc": str(tmp_path / "missing.dbc")}
    assert load_config(None, {"bus": missing, "safety": {"force_max": 15500.0}})
