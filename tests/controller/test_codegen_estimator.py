"""Generated C state estimator (templates/tsc_est.c) against the Python OnlineEstimator.

Both estimators get the same sensor readings (the closed loop's own, from EstimatedStateSource,
with the command that acted over the last cycle) and are compared on every cycle: the 22-state
estimate per state group, the innovation and the Kalman filter state. With the MPC (the C MPC
on the C estimate, the Python MPC on the Python estimate) the forces are compared with the
codegen tolerance of tests/controller/test_codegen.py. Tolerance (docs/embedded-c.md):
|x_C - x_Py| <= 1e-10 of the group's largest |x_Py| in the run (the innovation likewise per
channel); numpy's products run in BLAS (other summation order), the C's in row order, so the
results agree to rounding level, not bit for bit.
"""

from __future__ import annotations

import ctypes
import json
import re
import shutil
import subprocess

import numpy as np
import pytest

from controller.codegen import build, emit, export_controller, memory_report
from controller.codegen.build import CFLAGS, call_graph, worst_stack
from controller.codegen.ctypes_controller import (
    CController,
    make_c_mpc_with_estimator,
)
from controller.codegen.ctypes_estimator import (
    CEstimator,
    PairedEstimator,
    make_c_estimator,
)
from controller.codegen.export import export_estimator
from controller.estimation.kinematic import FrontEndSettings
from controller.estimation.model import EstimatorSettings
from controller.estimation.online import make_estimator
from controller.estimation.source import EstimatedStateSource
from controller.mpc.controller import MpcController
from hil.cli import main
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.scenarios import SCENARIOS, build_scenario
from plant.sensors.model import CAB_Y, HEIGHT, SPEED
from plant.state import Measurement

if shutil.which("gcc") is None:  # pragma: no cover - the build needs a C compiler
    pytest.skip("gcc not installed", allow_module_level=True)

RTOL_GROUP = 1e-10  # of the group's largest |x| in the run
RTOL, ATOL = 1e-6, 1e-6  # forces, as tests/controller/test_codegen.py
SHORT = 1.2  # s of each load case after a 0.2 s start
GROUPS = {"deflections": [0, 1, 2, 3], "damper velocities": [11, 12, 13, 14],
          "cab": [4, 5, 6], "cab rates": [15, 16, 17], "frame twist": [7],
          "twist rate": [18], "axles": [8, 9, 10], "axle rates": [19, 20, 21]}


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def gen(tmp_path_factory, params):
    """(Python MpcController, Python OnlineEstimator, output dir with MPC + estimator built)."""
    ctrl = MpcController(params)
    est, _ = make_estimator(params)
    out = tmp_path_factory.mktemp("tsc_est")
    emit(export_controller(ctrl), out, estimator=export_estimator(est))
    build(out)
    return ctrl, est, out


class EstimatedLockstep:
    """Python MPC on the Python estimate, C MPC on the C estimate; the plant gets Python's."""

    name = "lockstep-estimated"

    def __init__(self, py: MpcController, c: CController, dual: PairedEstimator) -> None:
        self.py, self.c, self.dual = py, c, dual
        self.forces: list[tuple[np.ndarray, np.ndarray]] = []

    def reset(self) -> None:
        self.py.reset()
        self.c.reset()
        self.forces.clear()

    def command(self, meas: Measurement) -> np.ndarray:
        u_py = self.py.command(meas)
        u_c = self.c.command(Measurement(t=meas.t, x=self.dual.c_x, speed=meas.speed))
        self.forces.append((u_py.copy(), u_c.copy()))
        return u_py


def compare(rows, label: str) -> dict:
    """Assert the per-group tolerance; return the largest differences (absolute, per group)."""
    xp, xc, ip, ic, zp, zc = (np.array([r[i] for r in rows]) for i in range(6))
    assert np.array_equal(np.isfinite(xp), np.isfinite(xc)), label
    fin = np.isfinite(xp)
    res: dict = {"cycles": len(rows)}
    for name, idx in GROUPS.items():
        d = np.abs(np.where(fin[:, idx], xc[:, idx] - xp[:, idx], 0.0))
        scale = float(np.max(np.abs(np.where(fin[:, idx], xp[:, idx], 0.0)), initial=0.0))
        res[name] = (float(d.max()), scale)
        bad = d > RTOL_GROUP * scale
        assert not bad.any(), (f"{label}: {name} cycle {int(np.flatnonzero(bad.any(1))[0])}: "
                               f"|C - Py| {d.max():.3g} > {RTOL_GROUP:g} * {scale:.3g}")
    di = np.abs(ic - ip)
    assert np.all(di <= RTOL_GROUP * np.max(np.abs(ip), axis=0) + 1e-15), label
    res["innovation"] = float(di.max())
    fz = np.isfinite(zp)
    res["z (forces, road)"] = float(np.max(np.abs(np.where(fz, zc - zp, 0.0))[:, 22:]))
    return res


# ---------------------------------------------------------------------------- tables, build
def test_tables_are_the_python_doubles_and_dimensions(gen):
    _, est, out = gen
    lib = ctypes.CDLL(str(out / "libtsc.so"))
    t = est.tables()
    for name in ("Ad", "Bd", "C", "K", "offset", "rest", "innovation_std", "M0", "Af", "Bf",
                 "Cf", "Df"):
        ref = np.ravel(t[name])
        arr = np.ctypeslib.as_array((ctypes.c_double * ref.size).in_dll(lib, f"tsc_est_{name}"))
        assert np.array_equal(arr, ref), name  # bit-identical
    for name in ("channels", "replaced"):
        ref = np.ravel(t[name])
        arr = np.ctypeslib.as_array((ctypes.c_int32 * ref.size).in_dll(lib, f"tsc_est_{name}"))
        assert np.array_equal(arr, ref), name
    cfg = (out / "tsc_est_config.h").read_text()
    nz, nf = t["Ad"].shape[0], t["Af"].shape[0]
    assert f"#define TSC_EST_NZ {nz}" in cfg and f"#define TSC_EST_NF {nf}" in cfg
    c = CEstimator(out / "libtsc.so")
    assert c.channels == est.channels and np.array_equal(c.innovation_std, est.innovation_std)
    assert c.n_z == est.z.size and c.x.shape == (22,) and c.innovation.shape == (15,)


def test_no_dynamic_memory_no_recursion_static_stack(gen, tmp_path):
    _, _, out = gen
    src = (out / "tsc_est.c").read_text()
    assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", src)
    calls = call_graph(src)
    assert "matvec" in calls["tsc_est_update"] and "front_end" in calls["tsc_est_update"]
    for fn in calls:
        worst_stack(fn, {}, calls)  # raises on a cycle
    nm = shutil.which("nm")
    if nm is not None:
        und = subprocess.run([nm, "-u", str(out / "tsc_est.o")], capture_output=True,
                             text=True).stdout.split()
        used = {s for s in und if s not in ("U", "w") and not s.startswith("tsc_")}
        assert used <= {"memcpy", "memset", "_GLOBAL_OFFSET_TABLE_"}, used
    rep = memory_report(out)
    assert rep.estimator and 0 < rep.worst_stack["tsc_est_update"] < 512
    assert set(rep.stack_kind.values()) == {"static"}
    assert rep.sections["tsc_est.o"]["data"] == rep.sections["tsc_est.o"]["bss"] == 0
    t = gen[1].tables()
    assert rep.est_rodata >= 8 * sum(t[k].size for k in ("Ad", "Bd", "C", "K", "M0", "Af", "Bf",
                                                          "Cf", "Df"))
    assert 8 * (4 * t["Ad"].shape[0] + 3 * t["Af"].shape[0]) < rep.est_ctx_size < 8192
    d = rep.as_dict()
    assert d["est_ctx_size"] == rep.est_ctx_size and d["worst_stack"]["tsc_step"] > 0
    cc = shutil.which("gcc")
    p = subprocess.run([cc, *CFLAGS, "-pedantic", "-Wshadow", "-Wstrict-prototypes", "-c",
                        str(out / "tsc_est.c"), "-o", str(tmp_path / "e.o")],
                       capture_output=True, text=True, cwd=out)
    assert p.returncode == 0, p.stderr


def test_cppcheck_clean(gen):
    from tests.controller.test_codegen import require_cppcheck

    exe = require_cppcheck()
    _, _, out = gen
    p = subprocess.run([exe, "--std=c99", "--enable=warning,style,performance,portability",
                        "--error-exitcode=1", "--inline-suppr", "--quiet", f"-I{out}",
                        str(out / "tsc_est.c")], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


def test_makefile_builds_both_and_the_mpc_alone_has_no_estimator(gen, tmp_path):
    _, _, out = gen
    work = tmp_path / "mk"
    shutil.copytree(out, work, ignore=shutil.ignore_patterns("*.o", "*.su", "*.so"))
    assert "tsc_est.o tsc_est_data.o" in (work / "Makefile").read_text()
    if shutil.which("make") is not None and shutil.which("ar") is not None:
        p = subprocess.run(["make", "-s", "libtsc.a"], cwd=work, capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
        names = subprocess.run(["ar", "t", "libtsc.a"], cwd=work, capture_output=True,
                               text=True).stdout.split()
        assert names == ["tsc.o", "tsc_data.o", "tsc_est.o", "tsc_est_data.o"]
    # emitting the MPC alone into the same directory removes the estimator again
    emit(export_controller(gen[0]), work)
    assert not (work / "tsc_est.c").exists()
    assert "tsc_est" not in (work / "Makefile").read_text()
    with pytest.raises(ValueError, match="no state estimator"):
        CEstimator(build(work))


# ---------------------------------------------------------------------------- closed loop
def _run_estimated(params, gen, scenario: str, duration: float = SHORT):
    ctrl, _, out = gen
    src = EstimatedStateSource(params)
    dual = PairedEstimator(src.estimator, CEstimator(out / "libtsc.so"))
    src.estimator = dual  # type: ignore[assignment]
    lock = EstimatedLockstep(ctrl, CController(out / "libtsc.so"), dual)
    ex = build_scenario(scenario, params, PLANT_DT, duration=duration, t_start=0.2)
    run_closed_loop(params, ex, lock, state_source=src)
    return dual, lock


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_c_estimator_and_mpc_equal_python_on_every_cycle(scenario, params, gen):
    """The closed loop on the estimate: per cycle the C estimate equals Python's (per state
    group) and the C MPC on the C estimate gives Python's forces."""
    dual, lock = _run_estimated(params, gen, scenario)
    res = compare(dual.rows, scenario)
    assert res["cycles"] == len(lock.forces) > 250
    up = np.array([f[0] for f in lock.forces])
    uc = np.array([f[1] for f in lock.forces])
    err = np.abs(uc - up)
    assert np.all(err <= ATOL + RTOL * np.abs(up)), f"{scenario}: force {err.max():.3g} N"
    assert np.any(np.abs(up) > 100.0)  # the MPC really acted


@pytest.fixture(scope="module")
def recorded(params, gen):
    """(readings, u_prev) of every cycle of a random-road run on the estimate."""
    dual, _ = _run_estimated(params, gen, "random-road")
    return np.array([i[0] for i in dual.inputs]), np.array([i[1] for i in dual.inputs])


def _replay(py, c, ys, us, resets=()) -> list:
    rows = []
    py.reset()
    c.reset()
    for k, (y, u) in enumerate(zip(ys, us, strict=True)):
        if k in resets:
            z0 = py.z + 1e-3
            py.reset(z0)
            c.reset(z0)
            assert np.array_equal(c.x, py.x) and np.array_equal(c.z, py.z)
        xp = py.update(y, u).copy()
        xc = c.update(y, u).copy()
        rows.append((xp, xc, py.innovation.copy(), c.innovation.copy(), py.z.copy(), c.z))
    return rows


def test_missing_readings_and_resets_replayed(recorded, gen, params):
    """The run's readings with NaN: a height missing from the start (held at rest), 5 % of the
    entries dropped at random, whole frames dropped, the speed missing, two resets (one to a
    given z0)."""
    ys, us = recorded
    ys = ys.copy()
    rng = np.random.default_rng(7)
    ys[:40, HEIGHT.start] = np.nan
    ys[rng.random(ys.shape) < 0.05] = np.nan
    ys[100:110] = np.nan
    ys[150:, SPEED] = np.nan
    n_nan = int(np.isnan(ys).sum())
    assert n_nan > 0.05 * ys.size
    py, _ = make_estimator(params)
    c = CEstimator(gen[2] / "libtsc.so")
    res = compare(_replay(py, c, ys, us, resets=(60, 200)), "NaN replay")
    assert res["cycles"] == len(ys)
    # a missing channel gives no innovation (the prediction stands in), in both
    assert np.array_equal(c.innovation == 0.0, py.innovation == 0.0)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
def test_infinite_reading_gives_the_same_non_finite_estimate(recorded, gen, params):
    ys, us = recorded
    ys = ys[:30].copy()
    ys[25, CAB_Y] = np.inf  # innovation 0 for it; the front end's held input is infinite
    py, _ = make_estimator(params)
    c = CEstimator(gen[2] / "libtsc.so")
    rows = _replay(py, c, ys, us[:30])
    compare(rows, "inf")
    assert not np.all(np.isfinite(rows[-1][0]))  # both non-finite at the same entries


def test_retuned_and_filter_only_estimators_need_no_c_change(recorded, tmp_path, params):
    """Other settings (a retuned front end and no front end at all: NF = 0) change only the
    tables; the same template gives Python's answers."""
    ys, us = recorded
    for i, s in enumerate((EstimatorSettings(front_end=FrontEndSettings(q_v=0.05, f_hp=0.1)),
                           EstimatorSettings(front_end=None, accel_noise=2.0))):
        py, _ = make_estimator(params, settings=s)
        c = CEstimator.from_estimator(py, tmp_path / f"e{i}")
        compare(_replay(py, c, ys[:200], us[:200], resets=(50,)), f"settings {i}")
        nf = 0 if s.front_end is None else py.front_end.Af.shape[0]
        assert f"#define TSC_EST_NF {nf}" in (tmp_path / f"e{i}" / "tsc_est_config.h").read_text()


def test_interface_errors_and_factories(gen, params, tmp_path, monkeypatch):
    import tempfile

    c = CEstimator(gen[2] / "libtsc.so")
    with pytest.raises(ValueError, match="z0 must have shape"):
        c.reset(np.zeros(3))
    assert CEstimator.speed(np.arange(16.0)) == 15.0
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    e1, sm = make_c_estimator(params)
    e2, _ = make_c_estimator(params)
    assert e1.lib_path == e2.lib_path and e1.lib_path.parent.parent == tmp_path
    assert sm.frame_period == 0.005
    ctl, est = make_c_mpc_with_estimator(params, {"preset": "thesis"})
    assert ctl.lib_path == est.lib_path and ctl.name == "mpc-c"
    est.reset()
    x = est.update(np.r_[np.zeros(4), np.full(8, 9.81), 0.0, 0.0, 9.81, 19.4], np.zeros(4))
    u = ctl.command(Measurement(t=0.0, x=x))
    assert np.all(np.isfinite(u)) and x.shape == (22,)


# ---------------------------------------------------------------------------- CLI
def test_codegen_cli_estimator_option(tmp_path, capsys):
    out = tmp_path / "gen"
    assert main(["codegen", "--out", str(out), "--estimator", "kalman", "--build",
                 "--json"]) == 0
    rep = json.loads(capsys.readouterr().out)
    for name in ("tsc_est.h", "tsc_est.c", "tsc_est_config.h", "tsc_est_data.h",
                 "tsc_est_data.c", "tsc.c", "libtsc.so"):
        assert (out / name).is_file(), name
    nz = make_estimator(load_params())[0].z.size
    assert rep["estimator"]["dimensions"]["NZ"] == nz and rep["dimensions"]["NU"] == 28
    assert rep["memory"]["est_ctx_size"] > 0 and rep["memory"]["worst_stack"]["tsc_est_update"]
    assert main(["codegen", "--out", str(tmp_path / "t"), "--estimator", "kalman", "--solver",
                 "ipm"]) == 0
    text = capsys.readouterr().out
    assert "generated 11 files" in text and f"estimator: Kalman filter {nz} states" in text
    assert main(["codegen", "--out", str(tmp_path / "x"), "--sensors", "s.yaml"]) == 2
    assert "--estimator kalman" in capsys.readouterr().err
    assert main(["codegen", "--out", str(tmp_path / "x"), "--estimator", "kalman", "--sensors",
                 str(tmp_path / "missing.yaml")]) == 2
    assert "missing.yaml" in capsys.readouterr().err


def test_bench_c_estimator_report():
    from types import SimpleNamespace

    from hil.benchmarks import c_estimator

    rep = c_estimator.run(SimpleNamespace(duration=0.5, seed=0, t_start=0.2))
    for key in ("python", "c_ctypes", "c_native_update"):
        assert rep[key]["cycles"] == rep["python"]["cycles"] > 100
    assert rep["_meta"]["max_abs_estimate_diff"] < 1e-12
    assert rep["_meta"]["max_abs_estimate_diff_native"] < 1e-12
    assert "C tsc_est_update" in c_estimator.format_report(rep)
