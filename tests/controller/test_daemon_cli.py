"""The daemon as a process: exit codes, SIGTERM with a summary, the Prometheus endpoint."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def _daemon(*args: str, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("NOTIFY_SOCKET", None)
    return subprocess.Popen([sys.executable, "-m", "controller", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _failsafe_count(body: str) -> float:
    key = 'truckhil_commands_total{mode="FAILSAFE_NO_INPUT"} '
    for line in body.splitlines():
        if line.startswith(key):
            return float(line[len(key):])
    return 0.0


def test_config_error_exit_2_names_the_key(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("watchdog:\n  recover_cycle: 5\n")
    p = _daemon("--config", str(cfg))
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2
    assert "watchdog.recover_cycle" in err and str(cfg) in err


def test_bus_error_exit_3():
    p = _daemon("--interface", "socketcan", "--channel", "nonexistent-can9",
                "--metrics-port", "0")
    out, err = p.communicate(timeout=60)
    assert p.returncode == 3, err
    assert "nonexistent-can9" in err


def test_unknown_controller_exit_4():
    p = _daemon("--interface", "virtual", "--channel", "cli-test-4", "--controller", "nosuch",
                "--metrics-port", "0")
    out, err = p.communicate(timeout=120)
    assert p.returncode == 4, err
    assert "nosuch" in err


def test_sigterm_stops_cleanly_with_summary_and_metrics(tmp_path):
    port = _free_port()
    summary = tmp_path / "summary.json"
    p = _daemon("--interface", "virtual", "--channel", "cli-test-term", "--controller",
                "passive", "--metrics-port", str(port), "--summary-json", str(summary))
    try:
        body = ""
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=1) as r:
                    body = r.read().decode()
                if _failsafe_count(body) >= 10:
                    break
            except OSError:
                pass
            time.sleep(0.2)
        assert "truckhil_mode 3.0" in body  # FAILSAFE: no state on this bus
        assert 'truckhil_commands_total{mode="FAILSAFE_NO_INPUT"}' in body
        assert "truckhil_latency_seconds_bucket" in body
        p.send_signal(signal.SIGTERM)
        out, err = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err
    assert "controller daemon summary" in out
    s = json.loads(summary.read_text())
    assert s["stop_reason"] == "SIGTERM" and s["commands"]["SHUTDOWN"] == 1
    assert s["failsafe_frames"] > 10
    logs = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    assert any(rec["event"] == "ready" for rec in logs)


def test_force_max_off_the_grid_exit_2_names_the_key_and_value(tmp_path):
    cfg = tmp_path / "c.yaml"
    cfg.write_text("safety:\n  force_max: 15500\n")
    p = _daemon("--config", str(cfg))
    out, err = p.communicate(timeout=60)
    assert p.returncode == 2, err
    assert "safety.force_max = 15500.0 N is not on the DBC's force grid" in err


def test_every_override_option_reaches_its_config_key_and_absent_ones_none():
    """Each option of CLI_OVERRIDES parses into its section.key; options not given override
    nothing; every section.key is a field of DaemonConfig."""
    import argparse
    import dataclasses

    from controller.daemon.config import DaemonConfig
    from controller.daemon.main import CLI_OVERRIDES, _overrides, add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert _overrides(p.parse_args([])) == {}
    argv = ["--interface", "socketcan", "--channel", "can1", "--bitrate", "250000",
            "--bus-backend", "raw", "--controller", "mpc", "--design-params", "d.yaml",
            "--metrics-port", "9100", "--log-level", "DEBUG", "--summary-json", "s.json",
            "--sched-fifo", "--duration", "2.5", "--estimator", "kalman", "--sensors", "x.yaml"]
    assert _overrides(p.parse_args(argv)) == {
        "bus": {"interface": "socketcan", "channel": "can1", "bitrate": 250000,
                "backend": "raw"},
        "controller": {"name": "mpc", "design_params": "d.yaml"},
        "observability": {"metrics_port": 9100, "log_level": "DEBUG", "summary_json": "s.json"},
        "realtime": {"sched_fifo": True}, "testing": {"max_seconds": 2.5},
        "estimation": {"estimator": "kalman", "sensors": "x.yaml"}}
    sections = {f.name: f.type for f in dataclasses.fields(DaemonConfig)}
    for _, sec, key in CLI_OVERRIDES:
        assert sec in sections, sec
        section_cls = type(getattr(DaemonConfig(), sec))
        assert key in {f.name for f in dataclasses.fields(section_cls)}, (sec, key)
