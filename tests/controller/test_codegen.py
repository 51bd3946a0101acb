"""Generated C controller (controller/codegen) against the Python one it is generated from.

Tolerance (docs/embedded-c.md): forces |u_C - u_Py| <= 1e-6 * |u_Py| + 1e-6 N on every cycle,
identical fallbacks, Newton iteration counts and passivity switches; the DamperCommand frames
of tsc_step are byte-identical to the Python codec's for the same TruckState frames.
"""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import subprocess
from dataclasses import replace

import can
import numpy as np
import pytest

from controller.codegen import build, emit, export_controller, memory_report
from controller.codegen.build import CFLAGS, call_graph, worst_stack
from controller.codegen.ctypes_controller import CController
from controller.codegen.reference import PythonStep
from controller.daemon.safety import SafetyModel
from controller.mpc.controller import MpcController
from controller.mpc.settings import THESIS_SETTINGS, TUNED_SETTINGS
from dbc import database as dbm
from dbc.codec import Codec, CommandMode, DamperCommand, TruckStateFrame
from dbc.e2e import p11_crc
from hil.offline import PLANT_DT, run_closed_loop
from plant.params import load_params
from plant.params.loader import UNLOADED_PARAMS
from plant.scenarios import SCENARIOS, build_scenario
from plant.state import Measurement

RTOL, ATOL = 1e-6, 1e-6  # relative, N
SHORT = 1.6  # s of each load case after a 0.2 s start (bumps at 1.2 s)


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def codec():
    return Codec()


@pytest.fixture(scope="module")
def gen(tmp_path_factory, params):
    """(Python MpcController, built output dir) for the default (tuned) controller."""
    ctrl = MpcController(params)
    out = tmp_path_factory.mktemp("tsc")
    emit(export_controller(ctrl), out)
    build(out)
    return ctrl, out


@pytest.fixture()
def cctl(gen):
    return CController(gen[1] / "libtsc.so")


class Lockstep:
    """Both controllers see the same measurement; the plant gets the Python command."""

    name = "lockstep"

    def __init__(self, py: MpcController, c: CController) -> None:
        self.py, self.c = py, c
        self.rows: list[tuple] = []

    def reset(self) -> None:
        self.py.reset()
        self.c.reset()
        self.rows.clear()

    def command(self, meas: Measurement) -> np.ndarray:
        u_py = self.py.command(meas)
        u_c = self.c.command(meas)
        s = self.c.stats
        ran = bool(np.all(np.isfinite(meas.x)))  # Python keeps the last figures otherwise
        self.rows.append((u_py.copy(), u_c.copy(), self.py.stats.fallbacks, s.fallbacks,
                          self.py.stats.last_iterations if ran else 0, s.iterations,
                          self.py.stats.last_switches if ran else 0, s.switches,
                          self.py.stats.last_rs_rows if ran else 0, s.rs_rows))
        return u_py


def _check_lockstep(rows, label: str) -> dict:
    up = np.array([r[0] for r in rows])
    uc = np.array([r[1] for r in rows])
    err = np.abs(uc - up)
    bad = err > ATOL + RTOL * np.abs(up)
    assert not bad.any(), (f"{label}: cycle {int(np.flatnonzero(bad.any(axis=1))[0])} "
                           f"C {uc[bad.any(axis=1)][0]} vs Python {up[bad.any(axis=1)][0]}")
    for i, what in ((2, "fallbacks"), (4, "iterations"), (6, "switches"), (8, "rattle rows")):
        a = [r[i] for r in rows]
        b = [r[i + 1] for r in rows]
        first = next((k for k in range(len(a)) if a[k] != b[k]), None)
        assert first is None, f"{label}: {what} differ at cycle {first}: {a[first]} vs {b[first]}"
    return {"cycles": len(rows), "max_rel": float(np.max(err / np.maximum(np.abs(up), 1.0))),
            "switches": int(sum(r[6] for r in rows))}


# ---------------------------------------------------------------------------- build, memory
def test_generated_files_and_tables_are_the_python_doubles(gen):
    ctrl, out = gen
    f = ctrl.formulation
    lib = ctypes.CDLL(str(out / "libtsc.so"))
    for name, ref in (("H2", 2.0 * f.H), ("Md_allT", f.Md_all.T), ("A_plus", f.A_plus),
                      ("Ft", f.F.T), ("K_x", f._K_x), ("A_tau", f.A_tau)):
        arr = np.ctypeslib.as_array((ctypes.c_double * ref.size).in_dll(lib, f"tsc_{name}"))
        assert np.array_equal(arr, np.ravel(ref)), name  # bit-identical, not just close
    cfg = (out / "tsc_config.h").read_text()
    assert f"#define TSC_NU {f.n_u}" in cfg and f"#define TSC_NX {f.nx}" in cfg


def test_strict_c99_pedantic_compile(gen, tmp_path):
    """The template also compiles with -pedantic (no GNU extensions), -Wshadow and
    -Wstrict-prototypes."""
    _, out = gen
    cc = shutil.which("gcc")
    p = subprocess.run([cc, *CFLAGS, "-pedantic", "-Wshadow", "-Wstrict-prototypes",
                        "-c", str(out / "tsc.c"), "-o", str(tmp_path / "t.o")],
                       capture_output=True, text=True, cwd=tmp_path)
    assert p.returncode == 0, p.stderr


def test_no_dynamic_memory_no_recursion(gen):
    _, out = gen
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("nm (binutils) not installed")
    und = subprocess.run([nm, "-u", str(out / "tsc.o")], capture_output=True,
                         text=True).stdout.split()
    used = {s for s in und if s not in ("U", "w") and not s.startswith("tsc_")}
    assert used <= {"tanh", "sqrt", "rint", "memcpy", "memset", "_GLOBAL_OFFSET_TABLE_"}, used
    src = (out / "tsc.c").read_text()
    assert not re.search(r"\b(malloc|calloc|realloc|free|alloca)\s*\(", src)
    # the call graph used for the stack figure: complete edges, no recursion
    calls = call_graph(src)
    assert {"tsc_solve_road", "tsc_pack_command", "tsc_unpack_state"} <= set(calls["tsc_step"])
    assert calls["tsc_solve"] == ("tsc_solve_road",)  # tsc_solve_road without a road
    assert {"chol_solve", "switch_step", "flip_group"} <= set(calls["ipm_solve"])
    assert "region_bounds" in calls["tsc_saturate"]
    for fn in calls:
        worst_stack(fn, {}, calls)  # raises on any cycle
    with pytest.raises(ValueError, match="recursion"):
        worst_stack("a", {}, {"a": ("b",), "b": ("a",)})


def test_memory_report_from_stack_usage_and_sections(gen):
    _, out = gen
    rep = memory_report(out)
    # static helpers called once are inlined at -O2: their frame is in the caller's figure
    assert rep.stack["tsc_solve"] > 0 and rep.stack["tsc_step"] > 0
    assert set(rep.stack_kind.values()) == {"static"}  # no variable-length stack frames
    assert (rep.worst_stack["tsc_step"]
            >= rep.worst_stack["tsc_solve_road"] + rep.stack["tsc_step"])
    assert rep.worst_stack["tsc_solve"] >= rep.worst_stack["tsc_solve_road"]
    assert rep.worst_stack["tsc_step"] < 8192
    ctrl = gen[0]
    f = ctrl.formulation
    table_bytes = 8 * (f.Md_all.size + f.H.size + f.F.size + f.A_plus.size + f.Bvx.size)
    assert rep.rodata >= table_bytes
    assert rep.sections["tsc.o"]["bss"] == 0 and rep.sections["tsc.o"]["data"] == 0
    assert rep.ctx_size >= 8 * (f.n_u * f.n_u + (f.A_plus.shape[0] + 8) * f.n_u)


def require_cppcheck(env=None, which=shutil.which) -> str:
    """Path of cppcheck; skip with a clear message when absent, but fail under CI=true."""
    env = os.environ if env is None else env
    exe = which("cppcheck")
    if exe is None:
        msg = "cppcheck not installed (apt-get install cppcheck)"
        if env.get("CI", "").lower() == "true":
            pytest.fail(f"{msg}: required under CI=true", pytrace=False)
        pytest.skip(msg)
    return exe


def test_missing_cppcheck_skips_locally_and_fails_in_ci():
    with pytest.raises(pytest.skip.Exception, match="cppcheck not installed"):
        require_cppcheck({}, lambda _: None)
    with pytest.raises(pytest.fail.Exception, match="required under CI=true"):
        require_cppcheck({"CI": "true"}, lambda _: None)


def test_cppcheck_clean(gen):
    exe = require_cppcheck()
    _, out = gen
    p = subprocess.run([exe, "--std=c99", "--enable=warning,style,performance,portability",
                        "--error-exitcode=1", "--inline-suppr", "--quiet",
                        f"-I{out}", str(out / "tsc.c")], capture_output=True, text=True)
    assert p.returncode == 0, p.stdout + p.stderr


# ---------------------------------------------------------------------------- frame layer
def test_crc_and_command_frames_match_the_codec(cctl, codec):
    rng = np.random.default_rng(1)
    lib = cctl.lib
    buf = (ctypes.c_uint8 * 8)()
    for _ in range(300):
        data = rng.integers(0, 256, 8, dtype=np.uint8)
        buf[:] = bytes(data)
        did = int(rng.integers(0, 65536))
        assert lib.tsc_crc8_p11(did, buf) == p11_crc(did, bytes(data))
    forces = np.concatenate([rng.uniform(-12000, 12000, (200, 4)),
                             (rng.integers(-700, 700, (50, 4)) + 0.5) * 16.0])  # exact ties
    for k, f in enumerate(forces):
        mode, seq, ctr = int(k % 11), int(k % 15), int((3 * k) % 15)
        ref = codec.encode_command(DamperCommand(seq=seq, forces=f, mode=CommandMode(mode)),
                                   counter=ctr)
        ff = np.ascontiguousarray(f)
        lib.tsc_pack_command(mode, seq, ff.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                             ctr, buf)
        assert bytes(buf) == bytes(ref.data), (k, f)
        q = codec.quantize_command(DamperCommand(seq=0, forces=f)).forces
        assert np.array_equal(cctl.quantize_forces(f), q)


def test_state_frames_unpack_and_reject_like_the_codec(cctl, codec):
    rng = np.random.default_rng(2)
    lo, hi, _, _ = codec.state_limits()
    lib = cctl.lib
    x_out = np.zeros(22)
    speed = ctypes.c_double()
    ctr = ctypes.c_int32()
    lib.tsc_unpack_state.argtypes = [ctypes.POINTER(ctypes.c_uint8),
                                     ctypes.POINTER(ctypes.c_double),
                                     ctypes.POINTER(ctypes.c_double),
                                     ctypes.POINTER(ctypes.c_int32)]
    frames = (ctypes.c_uint8 * 40)()

    def unpack(datas):
        frames[:] = b"".join(bytes(d) for d in datas)
        return lib.tsc_unpack_state(frames, x_out.ctypes.data_as(ctypes.POINTER(ctypes.c_double)),
                                    ctypes.byref(speed), ctypes.byref(ctr))

    for k in range(100):
        x = rng.uniform(lo, hi)
        msgs = codec.encode_state(TruckStateFrame(seq=k, x=x, speed=20.0))
        assert unpack([m.data for m in msgs]) == 0
        ref = codec.decode_state(msgs)
        assert np.array_equal(x_out, ref.x) and ctr.value == ref.seq and speed.value == ref.speed
    datas = [bytearray(m.data) for m in msgs]
    bad = [bytearray(d) for d in datas]
    bad[2][4] ^= 0x10
    assert unpack(bad) == 1  # CRC
    bad = [bytearray(d) for d in datas]
    bad[0][1] |= 0x0F
    bad[0][0] = p11_crc(codec.state.data_ids[0], bad[0])
    assert unpack(bad) == 2  # counter 15 (invalid in P11)
    other = codec.encode_state(TruckStateFrame(seq=ref.seq + 1, x=x, speed=20.0))
    assert unpack([*datas[:4], other[4].data]) == 3  # frames of two cycles
    bad = [bytearray(d) for d in datas]
    word = int.from_bytes(bad[0], "little") | (0x3FF << 12)  # defl_fl raw 1023: 0.2046 m > 0.2
    bad[0] = bytearray(word.to_bytes(8, "little"))
    bad[0][0] = p11_crc(codec.state.data_ids[0], bad[0])
    assert unpack(bad) == 4


def test_region_saturation_and_passive_law_match_python(cctl, gen):
    ctrl = gen[0]
    rng = np.random.default_rng(3)
    lib = cctl.lib
    dp = ctypes.POINTER(ctypes.c_double)
    lib.tsc_passive_command.argtypes = [dp, dp]
    py = PythonStep(ctrl)
    safety: SafetyModel = py.safety
    for _ in range(200):
        v = np.ascontiguousarray(rng.normal(0, 0.3, 4) * rng.choice([1e-4, 1.0, 5.0]))
        u = np.ascontiguousarray(rng.uniform(-15000, 15000, 4))
        out = np.empty(4)
        lib.tsc_saturate(v.ctypes.data_as(dp), u.ctypes.data_as(dp), out.ctypes.data_as(dp))
        np.testing.assert_allclose(out, ctrl.region.saturate(v, u), rtol=1e-14, atol=1e-9)
        lib.tsc_passive_command(v.ctypes.data_as(dp), out.ctypes.data_as(dp))
        assert np.array_equal(out, safety.passive(v)[0])


# ---------------------------------------------------------------------------- closed loop
@pytest.mark.parametrize("scenario", SCENARIOS)
def test_commands_equal_python_on_every_cycle(scenario, params, gen, cctl):
    ctrl = gen[0]
    lock = Lockstep(ctrl, cctl)
    ex = build_scenario(scenario, params, PLANT_DT, duration=SHORT, t_start=0.2)
    run_closed_loop(params, ex, lock)
    res = _check_lockstep(lock.rows, scenario)
    assert res["cycles"] == len(lock.rows) > 300


def test_fallback_on_non_finite_state_is_the_same(params, gen, cctl):
    ctrl = gen[0]
    lock = Lockstep(ctrl, cctl)
    lock.reset()
    rng = np.random.default_rng(4)
    for k in range(30):
        x = rng.normal(0, 0.01, 22)
        if k % 7 == 3:
            x[k % 22] = np.nan if k % 2 else np.inf
        lock.command(Measurement(t=0.005 * k, x=x))
    _check_lockstep(lock.rows, "non-finite")
    assert lock.rows[-1][3] >= 4  # the C controller fell back on every non-finite state


class FrameLockstep:
    """Encode the measured (DBC-clipped) state as the five TruckState frames; the C tsc_step and
    the Python reference (codec, MPC, safety model, codec) each answer; the plant gets the
    Python command as decoded from its frame."""

    name = "frames"

    def __init__(self, ref: PythonStep, c: CController, codec: Codec) -> None:
        self.ref, self.c, self.codec = ref, c, codec
        self.lo, self.hi, self.slo, self.shi = codec.state_limits()
        self.modes: list[tuple[int, int]] = []
        self.mismatch: list[int] = []

    def reset(self) -> None:
        self.ref.reset()
        self.c.reset()

    def command(self, meas: Measurement) -> np.ndarray:
        x = np.clip(meas.x, self.lo, self.hi)
        msgs = self.codec.encode_state(TruckStateFrame(
            seq=meas.seq, x=x, speed=float(np.clip(meas.speed, self.slo, self.shi))))
        a, ma = self.ref.step(msgs)
        b, mb = self.c.step([m.data for m in msgs])
        if a != b or ma != mb:
            self.mismatch.append(len(self.modes))
        self.modes.append((ma, mb))
        msg = can.Message(arbitration_id=dbm.ID_COMMAND, data=a, is_extended_id=True)
        return self.codec.decode_command(msg).forces


@pytest.mark.parametrize("scenario", ["bump-double", "steering"])
def test_command_frames_byte_identical(scenario, params, gen, cctl, codec):
    ref = PythonStep(gen[0], codec)
    lock = FrameLockstep(ref, cctl, codec)
    ex = build_scenario(scenario, params, PLANT_DT, duration=SHORT, t_start=0.2)
    run_closed_loop(params, ex, lock)
    assert not lock.mismatch, f"frames differ at cycles {lock.mismatch[:5]}"
    assert len(lock.modes) > 300


def test_bad_and_stale_frames_give_passive_fallback_modes(cctl, codec):
    cctl.reset()
    x = np.zeros(22)
    msgs = codec.encode_state(TruckStateFrame(seq=3, x=x, speed=20.0))
    datas = [bytes(m.data) for m in msgs]
    frame, mode = cctl.step(datas)
    assert mode == CommandMode.ACTIVE
    frame, mode = cctl.step(datas)  # the same counter again: stale
    assert mode == CommandMode.FALLBACK_STALE_INPUT
    cmd = codec.decode_command(can.Message(arbitration_id=dbm.ID_COMMAND, data=frame,
                                           is_extended_id=True))
    assert cmd.mode == CommandMode.FALLBACK_STALE_INPUT and np.all(cmd.forces == 0)
    bad = [bytearray(d) for d in datas]
    bad[1][3] ^= 1
    frame, mode = cctl.step(bad)
    assert mode == CommandMode.FALLBACK_BAD_INPUT and cctl.stats.frame_error == 1
    cmd = codec.decode_command(can.Message(arbitration_id=dbm.ID_COMMAND, data=frame,
                                           is_extended_id=True))
    assert cmd.counter == 2 and cmd.seq == 3  # own alive counter advanced, last good state


def test_faulty_frame_sequences_give_the_same_bytes(params, gen, cctl, codec):
    """Corrupted CRCs, invalid and mixed counters, out-of-range values and repeated cycles
    among good ones: tsc_step and the Python reference send the same frames throughout."""
    ref = PythonStep(gen[0], codec)
    ref.reset()
    cctl.reset()
    rng = np.random.default_rng(5)
    lo, hi, _, _ = codec.state_limits()
    prev = None
    for k in range(120):
        x = rng.uniform(lo, hi) * 0.05
        msgs = codec.encode_state(TruckStateFrame(seq=k, x=x, speed=20.0))
        kind = k % 6
        if kind == 1:  # CRC error
            msgs[k % 5].data[5] ^= 0x04
        elif kind == 3 and prev is not None:  # the previous cycle again (stale)
            msgs = prev
        elif kind == 5:  # frames of two cycles
            msgs[4] = codec.encode_state(TruckStateFrame(seq=k + 1, x=x, speed=20.0))[4]
        prev = msgs
        a, ma = ref.step(msgs)
        b, mb = cctl.step([m.data for m in msgs])
        assert (a, ma) == (b, mb), f"cycle {k} (kind {kind}): {a.hex()} {ma} vs {b.hex()} {mb}"
        assert ma == {1: CommandMode.FALLBACK_BAD_INPUT, 3: CommandMode.FALLBACK_STALE_INPUT,
                      5: CommandMode.FALLBACK_BAD_INPUT}.get(kind, ma)


def test_other_dimensions_and_preset_need_no_c_change(tmp_path, params):
    """Thesis preset (no lag, no ISO states: NZ = 0) with shorter horizons: same templates."""
    st = replace(THESIS_SETTINGS, nu=5, ny=120, rs_rows_max=8, n_max=6)
    ctrl = MpcController(params, settings=st)
    c = CController.from_controller(ctrl, tmp_path)
    assert "#define TSC_NZ 0" in (tmp_path / "tsc_config.h").read_text()
    lock = Lockstep(ctrl, c)
    ex = build_scenario("bump-single", params, PLANT_DT, duration=SHORT, t_start=0.2)
    run_closed_loop(params, ex, lock)
    _check_lockstep(lock.rows, "thesis nu=5")
    assert TUNED_SETTINGS.nu != st.nu


def test_random_far_off_states_match(gen, cctl):
    """200 random states well outside the load cases' range (deflections ~3 cm, velocities
    ~0.5 m/s): clamped passive emulation, loosened passivity rows and rattle rows."""
    ctrl = gen[0]
    lock = Lockstep(ctrl, cctl)
    lock.reset()
    rng = np.random.default_rng(6)
    scale = np.r_[[0.03] * 11, [0.5] * 11]
    for k in range(200):
        lock.command(Measurement(t=0.005 * k, x=rng.normal(0, 1, 22) * scale))
    _check_lockstep(lock.rows, "random states")
    assert sum(r[9] > 0 for r in lock.rows) > 0


def test_rattle_space_rows_and_their_selection_match(tmp_path, params):
    """The load cases never come within kappa * d_rs of the bump stops; a 60 mm rs_margin makes
    the adaptive rattle rows (Eq. 3.22-3.25) active, rs_rows_max = 3 forces the selection of
    the deepest candidates."""
    st = replace(TUNED_SETTINGS, rs_margin=0.06, rs_rows_max=3)
    ctrl = MpcController(params, settings=st)
    c = CController.from_controller(ctrl, tmp_path)
    lock = Lockstep(ctrl, c)
    ex = build_scenario("bump-double", params, PLANT_DT, duration=SHORT, t_start=0.2)
    run_closed_loop(params, ex, lock)
    _check_lockstep(lock.rows, "rattle rows")
    rs = [r[9] for r in lock.rows]
    assert sum(n > 0 for n in rs) >= 5 and max(rs) == 3


def test_unloaded_truck_plant_with_loaded_design(tmp_path, gen, cctl):
    unloaded = load_params(UNLOADED_PARAMS)
    ctrl = gen[0]  # design: loaded truck; same damper region
    lock = Lockstep(ctrl, cctl)
    ex = build_scenario("braking", unloaded, PLANT_DT, duration=SHORT, t_start=0.2)
    run_closed_loop(unloaded, ex, lock)
    _check_lockstep(lock.rows, "unloaded braking")


def test_float_tables_halve_the_flash_and_stay_close(tmp_path, params, gen):
    """table_type='float': model tables as float (arithmetic in double). Not the 1e-5
    equivalence: forces within 1 N of Python (the wire grid is 16 N), same fallbacks."""
    ctrl = gen[0]
    c = CController.from_controller(ctrl, tmp_path, table_type="float")
    assert "const float tsc_Md_allT" in (tmp_path / "tsc_data.c").read_text()
    rep = memory_report(tmp_path)
    assert rep.rodata < 0.55 * memory_report(gen[1]).rodata
    lock = Lockstep(ctrl, c)
    ex = build_scenario("bump-single", params, PLANT_DT, duration=SHORT, t_start=0.2)
    run_closed_loop(params, ex, lock)
    up = np.array([r[0] for r in lock.rows])
    uc = np.array([r[1] for r in lock.rows])
    assert np.max(np.abs(uc - up)) < 1.0
    assert [r[2] for r in lock.rows] == [r[3] for r in lock.rows]
    with pytest.raises(ValueError, match="table_type"):
        emit(export_controller(ctrl), tmp_path / "x", table_type="half")


@pytest.mark.slow
def test_long_random_road_commands_and_frames(params, gen, cctl, codec):
    """12 s of random road: forces within tolerance and frames byte-identical on every cycle."""
    ctrl = gen[0]
    lock = Lockstep(ctrl, cctl)
    ex = build_scenario("random-road", params, PLANT_DT, duration=12.0, t_start=0.2)
    run_closed_loop(params, ex, lock)
    res = _check_lockstep(lock.rows, "random-road 12 s")
    assert res["cycles"] > 2400 and res["switches"] > 0
    flock = FrameLockstep(PythonStep(ctrl, codec), cctl, codec)
    run_closed_loop(params, ex, flock)
    assert not flock.mismatch
