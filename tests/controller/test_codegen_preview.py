"""Generated C with road preview (mpc-preview-c: the DAQP path over x0e = [x0, R], its road
source in Python) against the Python mpc-preview it is generated from.

Tolerance as for mpc-c (docs/embedded-c.md): |u_C - u_Py| <= 1e-6 |u_Py| + 1e-6 N on every
cycle, identical DAQP iteration counts, side switches, rattle rows and fallbacks; the look-ahead
sensor's profiles reach both (run_closed_loop emulates the sensor the controller expects).
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess

import numpy as np
import pytest

from controller.codegen.build import CFLAGS
from controller.codegen.ctypes_controller import CController, cached_build
from controller.daemon.worker.solver import controller_timing
from controller.mpc.controller import MpcController
from controller.registry import C_CONTROLLERS, DELAY_DESIGNED, make_controller
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.scenarios import SCENARIOS, build_scenario
from tests.controller.test_codegen import SHORT, Lockstep, _check_lockstep, require_cppcheck


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def lib(params):
    """libtsc.so of mpc-preview (the codegen cache: built once per distinct controller)."""
    return cached_build(make_controller("mpc-preview", params))


class RoadSpy:
    """Wraps a road source: keeps the largest |R| it gave (so the test sees the preview act)."""

    def __init__(self, src) -> None:
        self.src, self.largest = src, 0.0

    def reset(self) -> None:
        self.src.reset()

    def road_forces(self, meas, formulation):
        R = self.src.road_forces(meas, formulation)
        if R is not None:
            self.largest = max(self.largest, float(np.abs(R).max()))
        return R


def _pair(params, lib) -> tuple[MpcController, CController, Lockstep]:
    py = make_controller("mpc-preview", params)
    road = make_controller("mpc-preview", params)
    assert isinstance(py, MpcController) and isinstance(road, MpcController)
    c = CController(lib, name="mpc-preview-c", road=road)
    lock = Lockstep(py, c)
    lock.preview_sensor = py.preview_sensor  # type: ignore[attr-defined]  # the sensor's profiles
    return py, c, lock


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_commands_equal_python_preview_on_every_cycle(scenario, params, lib):
    py, c, lock = _pair(params, lib)
    spy = RoadSpy(c._road.preview)
    c._road.preview = spy  # type: ignore[assignment]
    run_closed_loop(params, build_scenario(scenario, params, PLANT_DT, duration=SHORT,
                                           t_start=0.2), lock)
    res = _check_lockstep(lock.rows, scenario)
    assert res["cycles"] > 300
    assert c.stats.ip_answers == py.solver.fallbacks == 0  # DAQP answered every cycle
    assert c.lib.tsc_daqp_refused() == 0
    # the preview acted: R reached the C (road force up to thousands of N on every load case)
    assert spy.largest * py.formulation.u_max > 1e3


def test_long_random_road_with_preview(params, lib):
    """6 s of random road: the warm start and the switch patterns agree over 1200 cycles."""
    _, _, lock = _pair(params, lib)
    run_closed_loop(params, build_scenario("random-road", params, PLANT_DT, duration=6.0,
                                           t_start=0.2), lock)
    res = _check_lockstep(lock.rows, "random-road")
    assert res["cycles"] > 1200 and res["switches"] > 0


class NoRoad:
    """A road source that never has R (Python predicts with R = 0, C takes tsc_solve)."""

    def reset(self) -> None:
        pass

    def road_forces(self, meas, formulation):
        return None


def test_no_road_is_r_zero_on_both_sides(params, lib):
    py, c, lock = _pair(params, lib)
    py.preview = NoRoad()  # type: ignore[assignment]
    c._road.preview = NoRoad()  # type: ignore[assignment]
    run_closed_loop(params, build_scenario("bump-single", params, PLANT_DT, duration=SHORT,
                                           t_start=0.2), lock)
    assert _check_lockstep(lock.rows, "bump-single")["cycles"] > 300


def test_the_road_source_must_match_the_library(params, lib):
    road = make_controller("mpc-preview", params)
    plain = make_controller("mpc-daqp", params)
    plain_lib = cached_build(plain)
    assert CController(plain_lib).n_road == 0
    with pytest.raises(ValueError, match="needs the road source"):
        CController(lib, name="mpc-preview-c")
    with pytest.raises(ValueError, match="needs the road source"):
        CController(plain_lib, road=road)
    wheelbase = make_controller("mpc-preview-wheelbase", params)
    with pytest.raises(ValueError, match="wheelbase"):
        CController(cached_build(wheelbase), road=wheelbase)
    c = CController(lib, name="mpc-preview-c", road=road)
    road.preview = type("Short", (), {"reset": lambda s: None,  # type: ignore[assignment]
                                      "road_forces": lambda s, m, f: np.zeros(3)})()
    meas = type("M", (), {"x": np.zeros(22), "preview": None})()
    with pytest.raises(ValueError, match=rf"R must have shape \({c.n_road},\)"):
        c.command(meas)  # type: ignore[arg-type]


def test_registry_entry_delay_design_and_timing(params):
    assert "mpc-preview-c" in C_CONTROLLERS and "mpc-preview-c" in DELAY_DESIGNED
    c = make_controller("mpc-preview-c", params, tau_c=0.0025)
    assert isinstance(c, CController) and c.name == "mpc-preview-c"
    assert c.n_road == c._road.formulation.n_road_in > 0
    assert controller_timing(c) == {"ts": 0.005, "tau_c": 0.0025}  # the daemon's check
    assert c.preview_sensor is not None and not c.preview_sensor.oracle


def test_preview_tables_and_a_strict_clean_build(params, lib, tmp_path):
    """The x0 tables carry R's columns bit for bit (x0e = [x0, R]), E_tau is emitted, and the
    preview branches of the templates compile with -pedantic and pass cppcheck."""
    f = make_controller("mpc-preview", params).formulation
    so = ctypes.CDLL(str(lib))
    for name, ref in (("Ft", f.F.T), ("Mgx", f.Mgx), ("Md_allT", f.Md_all.T), ("K_x", f._K_x),
                      ("Bvx", f.Bvx), ("E_tau", f.E_tau)):
        arr = np.ctypeslib.as_array((ctypes.c_double * ref.size).in_dll(so, f"tsc_{name}"))
        assert np.array_equal(arr, np.ravel(ref)), name
    assert f.Mgx.shape[1] == f.nxe == f.nx + f.n_road_in
    out = lib.parent
    cfg = (out / "tsc_config.h").read_text()
    assert f"#define TSC_NR {f.n_road_in}" in cfg and f"#define TSC_NXE {f.nxe}" in cfg
    inc = f"-I{out / 'daqp' / 'include'}"
    for src in ("tsc.c", "tsc_daqp.c"):
        p = subprocess.run([shutil.which("gcc") or "gcc", *CFLAGS, "-pedantic", "-Wshadow",
                            "-Wstrict-prototypes", inc, "-c", str(out / src), "-o",
                            str(tmp_path / "t.o")], capture_output=True, text=True, cwd=tmp_path)
        assert p.returncode == 0, p.stderr
    p = subprocess.run([require_cppcheck(), "--std=c99",
                        "--enable=warning,style,performance,portability", "--error-exitcode=1",
                        "--inline-suppr", "--quiet", f"-I{out}", str(out / "tsc.c")],
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr
