"""Generated C on the DAQP path (mpc-daqp-c: templates/tsc_daqp.c with DAQP's C library) against
the Python DAQP path (controller/mpc/daqp_solver.py), and its build without a heap.

Tolerance as for mpc-c (docs/embedded-c.md): |u_C - u_Py| <= 1e-6 |u_Py| + 1e-6 N on every
cycle, identical DAQP iteration counts, side switches, rattle rows and fallbacks.
"""

from __future__ import annotations

import ctypes
import io
import re
import shutil
import subprocess
import tarfile

import numpy as np
import pytest

from controller.codegen import build, emit, export_controller
from controller.codegen.build import daqp_object, daqp_sources
from controller.codegen.ctypes_controller import CController, make_c_mpc
from controller.codegen.daqp_source import (
    DAQP_SOURCES,
    DaqpSourceError,
    cache_dir,
    daqp_source,
    unpack_sdist,
)
from controller.codegen.export import daqp_arena_doubles
from controller.mpc.controller import MpcController
from controller.mpc.daqp_solver import DaqpSolver
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.scenarios import SCENARIOS, build_scenario
from tests.controller.test_codegen import SHORT, Lockstep, _check_lockstep

HEAP = ("malloc", "calloc", "realloc", "free")


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def gen(tmp_path_factory, params):
    """(Python mpc-daqp, build dir) of the tuned controller on the DAQP path."""
    ctrl = MpcController(params, solver="daqp")
    out = tmp_path_factory.mktemp("tsc_daqp")
    emit(export_controller(ctrl), out)
    build(out)
    return ctrl, out


def _lockstep(params, py, c, scenario: str, duration: float = SHORT) -> dict:
    lock = Lockstep(py, c)
    run_closed_loop(params, build_scenario(scenario, params, PLANT_DT, duration=duration,
                                           t_start=0.2), lock)
    return _check_lockstep(lock.rows, scenario)


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_commands_equal_python_daqp_on_every_cycle(scenario, params, gen):
    ctrl, out = gen
    c = CController(out / "libtsc.so", name="mpc-daqp-c")
    res = _lockstep(params, ctrl, c, scenario)
    assert res["cycles"] > 300
    assert c.stats.ip_answers == ctrl.solver.fallbacks == 0  # DAQP answered every cycle
    assert c.lib.tsc_daqp_refused() == 0  # no allocation outside the set-up


def test_long_random_road_with_switches_and_rattle_rows(params, gen):
    """12 s of random road: the re-read patterns and the warm start agree over 2400 cycles."""
    ctrl, out = gen
    c = CController(out / "libtsc.so", name="mpc-daqp-c")
    res = _lockstep(params, ctrl, c, "random-road", 12.0)
    assert res["cycles"] > 2400 and res["switches"] > 0


def test_iteration_cap_answers_by_the_interior_point_as_python(params, tmp_path):
    """A 3-iteration cycle budget: DAQP stops, the interior point answers from the passive
    emulation on the same cycles in C as in Python, with the same forces."""
    ctrl = MpcController(params, solver="daqp")
    ctrl.solver = DaqpSolver(ctrl.formulation, max_iter=3, max_iter_cycle=3)
    emit(export_controller(ctrl), tmp_path)
    c = CController(build(tmp_path), name="mpc-daqp-c")
    _lockstep(params, ctrl, c, "bump-double")
    assert 0 < c.stats.ip_answers == ctrl.solver.fallbacks


def test_no_heap_in_the_objects_and_the_arena_fits(gen):
    """Neither DAQP's objects nor ours reference the C library's heap (the arena replaces it);
    the set-up takes less than the arena export.daqp_arena_doubles sized, and more than half
    of it (the estimate is not wildly off)."""
    ctrl, out = gen
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("no nm")
    objs = ["tsc.o", "tsc_daqp.o", *(daqp_object(s) for s in daqp_sources(out))]
    assert len(objs) == 2 + len(DAQP_SOURCES)
    for obj in objs:
        undefined = subprocess.run([nm, "-u", str(out / obj)], capture_output=True, text=True,
                                   check=True).stdout.split()
        assert not set(undefined) & set(HEAP), (obj, set(undefined) & set(HEAP))
    c = CController(out / "libtsc.so", name="mpc-daqp-c")
    cfg = (out / "tsc_config.h").read_text()
    cap = int(re.search(r"#define TSC_DAQP_ARENA_DOUBLES (\d+)", cfg).group(1))
    n_pass = ctrl.formulation.A_plus.shape[0]
    assert cap == daqp_arena_doubles(ctrl.formulation.n_u, (4 + n_pass, 20 + n_pass))
    used = _arena_used(c)
    assert cap * 8 // 2 < used <= cap * 8


def _arena_used(c: CController) -> int:
    """Bytes of the arena the set-up took (tsc_daqp_arena_bytes)."""
    c.lib.tsc_daqp_arena_bytes.restype = ctypes.c_uint32
    c.lib.tsc_daqp_arena_bytes.argtypes = [ctypes.c_void_p]
    return int(c.lib.tsc_daqp_arena_bytes(c._ctx))


def test_too_small_arena_gives_the_interior_point_on_every_cycle(params, tmp_path):
    """A 100-double arena is below what DAQP's set-up needs: it is not set up, and every cycle
    is the interior point's answer, equal to the Python interior-point MPC's (mpc)."""
    ctrl = MpcController(params, solver="daqp")
    data = export_controller(ctrl)
    data.ints["DAQP_ARENA_DOUBLES"] = 100
    emit(data, tmp_path)
    c = CController(build(tmp_path), name="mpc-daqp-c")
    ipm = MpcController(params)
    lock = Lockstep(ipm, c)
    run_closed_loop(params, build_scenario("bump-single", params, PLANT_DT, duration=0.8,
                                           t_start=0.2), lock)
    up = np.array([r[0] for r in lock.rows])
    uc = np.array([r[1] for r in lock.rows])
    np.testing.assert_allclose(uc, up, rtol=1e-6, atol=1e-6)
    assert c.stats.ip_answers == len(lock.rows) == c.stats.calls


def test_the_makefile_builds_the_static_library(gen, tmp_path):
    """The emitted Makefile (the ECU build) compiles DAQP and the controller into libtsc.a."""
    _, out = gen
    make = shutil.which("make")
    if make is None:
        pytest.skip("no make")
    shutil.copytree(out, tmp_path / "lib", ignore=shutil.ignore_patterns("*.o", "*.su", "*.so"))
    subprocess.run([make, "-s", "libtsc.a"], cwd=tmp_path / "lib", check=True,
                   capture_output=True)
    members = subprocess.run(["ar", "t", "libtsc.a"], cwd=tmp_path / "lib", check=True,
                             capture_output=True, text=True).stdout.split()
    assert {"tsc.o", "tsc_data.o", "tsc_daqp.o", "daqp_api.o", "daqp_daqp.o"} <= set(members)


def test_the_interior_point_build_has_no_daqp(params, tmp_path):
    """Emitting mpc after mpc-daqp into one directory leaves no DAQP file behind."""
    emit(export_controller(MpcController(params, solver="daqp")), tmp_path)
    assert (tmp_path / "daqp" / "LICENSE").is_file()
    emit(export_controller(MpcController(params)), tmp_path)
    assert not (tmp_path / "daqp").exists() and not (tmp_path / "tsc_daqp.c").exists()
    assert daqp_sources(tmp_path) == ()


def test_registry_name_and_solver_checks(params):
    c = make_c_mpc(params, None, "daqp")
    assert c.name == "mpc-daqp-c"
    with pytest.raises(ValueError, match="solver must be one of"):
        make_c_mpc(params, None, "osqp")
    ctrl = MpcController(params, solver="daqp")
    ctrl.solver = DaqpSolver(ctrl.formulation, shift_horizon=True)
    with pytest.raises(ValueError, match="unshifted"):
        export_controller(ctrl)
    with pytest.raises(ValueError, match="interior-point .* DAQP"):
        export_controller(MpcController(params, solver="osqp"))


# ---------------------------------------------------------------------------- DAQP's sources
def test_sources_pinned_and_complete():
    root = daqp_source()
    assert "MIT" in (root / "LICENSE").read_text()
    assert all((root / "csrc" / "src" / n).is_file() for n in DAQP_SOURCES)


def test_env_directory_must_hold_the_sources(tmp_path, monkeypatch):
    """TSC_DAQP_SRC wins over the cache; a directory without the sources is a clear error."""
    root = daqp_source()
    shutil.copytree(root, tmp_path / "d")
    monkeypatch.setenv("TSC_DAQP_SRC", str(tmp_path))
    with pytest.raises(DaqpSourceError, match=f"TSC_DAQP_SRC={tmp_path}: no csrc"):
        daqp_source()
    monkeypatch.setenv("TSC_DAQP_SRC", str(tmp_path / "d"))
    assert daqp_source() == tmp_path / "d"
    monkeypatch.delenv("TSC_DAQP_SRC")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "empty"))
    assert cache_dir() == tmp_path / "empty" / "truck-hil" / "daqp-0.11.0"
    with pytest.raises(DaqpSourceError, match="not in"):
        daqp_source(fetch_missing=False)


def test_archive_with_another_hash_is_refused(tmp_path):
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tar:
        info = tarfile.TarInfo("daqp-0.11.0/LICENSE")
        info.size = 3
        tar.addfile(info, io.BytesIO(b"MIT"))
    archive = tmp_path / "daqp-0.11.0.tar.gz"
    archive.write_bytes(buf.getvalue())
    with pytest.raises(DaqpSourceError, match="SHA-256 .* is not the pinned"):
        unpack_sdist(archive, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def _archive(path, names: list[str]) -> None:
    with tarfile.open(path, "w:gz") as tar:
        for name in names:
            info = tarfile.TarInfo(name)
            info.size = 1
            tar.addfile(info, io.BytesIO(b"x"))


def test_archive_with_the_pinned_hash_unpacks_only_licence_and_csrc(tmp_path, monkeypatch):
    import controller.codegen.daqp_source as ds

    top = "daqp-0.11.0/"
    names = [top + "LICENSE", top + "csrc/include/daqp.h", top + "setup.py",
             *(top + "csrc/src/" + n for n in DAQP_SOURCES)]
    archive = tmp_path / "ok.tar.gz"
    _archive(archive, names)
    monkeypatch.setattr(ds, "SDIST_SHA256", ds.sha256_of(archive))
    root = unpack_sdist(archive, tmp_path / "out")
    assert root == tmp_path / "out" and (root / "csrc" / "src" / "api.c").is_file()
    assert not (root / "setup.py").exists()  # only what the C build needs
    bad = tmp_path / "bad.tar.gz"
    _archive(bad, [*names, top + "csrc/../../evil.c"])
    monkeypatch.setattr(ds, "SDIST_SHA256", ds.sha256_of(bad))
    with pytest.raises(DaqpSourceError, match="leaves the release"):
        unpack_sdist(bad, tmp_path / "out2")
    short = tmp_path / "short.tar.gz"
    _archive(short, names[:2])
    monkeypatch.setattr(ds, "SDIST_SHA256", ds.sha256_of(short))
    with pytest.raises(DaqpSourceError, match="no complete DAQP C library"):
        unpack_sdist(short, tmp_path / "out3")
    # nothing is left behind by the refused archives
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["out"]


def test_measured_stack_matches_the_static_bound_and_counts_daqp(params, gen, tmp_path):
    """The painted-stack harness: on the interior-point build (fully bounded statically) it
    measures the static worst case of tsc_solve within the harness's own frame; on the DAQP
    build it measures DAQP's calls too, which the static figure of our code cannot."""
    from hil.benchmarks.c_controller import stack_high_water, state_frames

    ctrl = MpcController(params, solver="daqp")
    states: list[np.ndarray] = []

    class Recorder:
        name = "recorder"

        def reset(self):
            ctrl.reset()

        def command(self, meas):
            states.append(meas.x.copy())
            return ctrl.command(meas)

    run_closed_loop(params, build_scenario("bump-double", params, PLANT_DT, duration=1.0,
                                           t_start=0.2), Recorder())
    x = np.array(states)
    frames = state_frames(x)
    emit(export_controller(MpcController(params)), tmp_path)
    build(tmp_path)
    ipm = stack_high_water(tmp_path, x, frames)
    assert ipm["tsc_solve_static"] <= ipm["tsc_solve"] <= ipm["tsc_solve_static"] + 256, ipm
    assert ipm["tsc_step_static"] <= ipm["tsc_step"] <= ipm["tsc_step_static"] + 256, ipm
    dq = stack_high_water(gen[1], x, frames)
    assert dq["tsc_solve"] > dq["tsc_solve_static"] + 256, dq  # DAQP's frames are in it
