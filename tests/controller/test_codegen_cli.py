"""``truck-hil codegen`` and ``truck-hil bench c_controller`` end to end (small runs)."""

from __future__ import annotations

import json
import shutil
import subprocess
from types import SimpleNamespace

import pytest

from hil.benchmarks import c_controller
from hil.cli import main


def test_codegen_command_writes_builds_and_reports(tmp_path, capsys):
    out = tmp_path / "gen"
    assert main(["codegen", "--out", str(out), "--build", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for name in ("tsc.h", "tsc.c", "tsc_config.h", "tsc_data.h", "tsc_data.c", "Makefile"):
        assert (out / name).is_file()
    assert (out / "libtsc.so").is_file() and (out / "memory.json").is_file()
    mem = rep["memory"]
    assert mem["worst_stack"]["tsc_step"] > 0 and mem["const_tables_rodata"] > 0
    assert rep["dimensions"]["NU"] == 28 and rep["preset"] == "tuned"


def test_codegen_thesis_preset_and_makefile(tmp_path, capsys):
    out = tmp_path / "thesis"
    assert main(["codegen", "--out", str(out), "--preset", "thesis", "--solver", "ipm"]) == 0
    text = capsys.readouterr().out
    assert "generated 6 files" in text
    assert "#define TSC_NZ 0" in (out / "tsc_config.h").read_text()
    if shutil.which("make") is None:
        pytest.skip("make not installed")
    p = subprocess.run(["make", "-s", "libtsc.a"], cwd=out, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert (out / "libtsc.a").is_file() and (out / "tsc.su").is_file()


def test_codegen_default_is_the_daqp_path_with_its_library(tmp_path, capsys):
    """The default solver (DAQP) brings DAQP's sources and licence; the Makefile builds them."""
    out = tmp_path / "daqp"
    assert main(["codegen", "--out", str(out), "--build", "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["solver"] == "daqp" and rep["dimensions"]["SOLVER_DAQP"] == 1
    assert "tsc_daqp.c" in rep["files"] and (out / "daqp" / "LICENSE").is_file()
    mem = rep["memory"]
    assert 0 < mem["daqp_arena_bytes"] <= 8 * rep["dimensions"]["DAQP_ARENA_DOUBLES"]
    assert mem["daqp_largest_frame"] > 0 and mem["worst_stack"]["tsc_solve"] > 0
    assert main(["codegen", "--out", str(out), "--solver", "ipm"]) == 0
    text = capsys.readouterr().out
    assert "Newton iterations" in text and "DAQP" not in text
    assert not (out / "daqp").exists()


def test_codegen_bad_params_file_is_a_clear_error(tmp_path, capsys):
    assert main(["codegen", "--out", str(tmp_path / "x"), "--design-params",
                 str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err


def test_bench_report_has_both_controllers_and_ratios():
    rep = c_controller.run(SimpleNamespace(duration=1.0, seed=0, t_start=0.2))
    for key in ("python", "c_ctypes", "c_native_solve", "c_native_step"):
        assert rep[key]["cycles"] == rep["python"]["cycles"] > 100
    assert rep["c_native_solve"]["p50_ratio"] > 0
    assert rep["_meta"]["max_rel_force_diff"] < 1e-6
    text = c_controller.format_report(rep)
    assert "C tsc_step" in text and "py/c p50" in text


def test_cross_compile_for_an_ecu_target(tmp_path, capsys):
    """arm-none-eabi-gcc (Debian gcc-arm-none-eabi + libnewlib-arm-none-eabi), when installed:
    the same sources build with -Werror for a Cortex-R5 with a double-precision FPU."""
    if shutil.which("arm-none-eabi-gcc") is None:
        pytest.skip("arm-none-eabi-gcc not installed (apt-get install gcc-arm-none-eabi "
                    "libnewlib-arm-none-eabi)")
    out = tmp_path / "ecu"
    assert main(["codegen", "--out", str(out), "--json", "--cross-cc", "arm-none-eabi-gcc",
                 "--cross-flags", "-mcpu=cortex-r5 -mfpu=vfpv3-d16 -mfloat-abi=hard"]) == 0
    rep = json.loads(capsys.readouterr().out)
    mem = rep["target"]["memory"]
    assert 0 < mem["worst_stack"]["tsc_step"] < 4096
    assert mem["sections"]["tsc.o"]["bss"] == 0 and mem["const_tables_rodata"] > 0


def test_registry_style_factory_caches_the_build(tmp_path, monkeypatch):
    import tempfile

    import numpy as np

    from controller.base import Controller
    from controller.codegen.ctypes_controller import make_c_mpc
    from plant.params import load_params
    from plant.state import Measurement

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    params = load_params()
    c1 = make_c_mpc(params, {"preset": "thesis"})
    c2 = make_c_mpc(params, {"preset": "thesis"})
    assert isinstance(c1, Controller) and c1.name == "mpc-c"
    assert c1.lib_path == c2.lib_path and c1.lib_path.parent.parent == tmp_path
    assert make_c_mpc(params, None).lib_path != c1.lib_path  # tuned preset: other tables
    x = np.zeros(22)
    x[11:15] = 0.1
    u = c1.command(Measurement(t=0.0, x=x))
    assert np.all(u <= 0) and np.all(np.isfinite(u))  # passive at positive velocity
