"""The generated C controller behind the Controller protocol (controller/base.py), via ctypes.

``CController.from_controller(mpc)`` generates, compiles and loads the C library for a Python
``MpcController`` (same formulation, same tables); ``command(meas)`` calls ``tsc_solve`` and
``step(frames)`` calls ``tsc_step`` (five TruckState frames in, DamperCommand frame out), so the
closed-loop scenarios of hil/offline.py run with the C code in the loop.
"""

from __future__ import annotations

import ctypes
import hashlib
import tempfile
from pathlib import Path

import numpy as np

from controller.codegen.build import build
from controller.codegen.ctypes_estimator import CEstimator, estimator_hash
from controller.codegen.daqp_source import SDIST_SHA256
from controller.codegen.emitter import DAQP_TEMPLATE_FILES, TEMPLATE_FILES, TEMPLATES, emit
from controller.codegen.export import export_controller, export_estimator
from controller.estimation.online import OnlineEstimator, make_estimator
from controller.mpc.controller import MpcController, make_mpc
from controller.mpc.road_map import WheelbasePreview
from plant.state import N_DAMPERS, N_STATES, Measurement


class TscStats(ctypes.Structure):
    _fields_ = [("calls", ctypes.c_uint32), ("fallbacks", ctypes.c_uint32),
                ("iterations", ctypes.c_int32), ("switches", ctypes.c_int32),
                ("rs_rows", ctypes.c_int32), ("status", ctypes.c_int32),
                ("reject", ctypes.c_uint32), ("frame_error", ctypes.c_int32),
                ("ip_answers", ctypes.c_uint32)]


_D = ctypes.POINTER(ctypes.c_double)
_U8 = ctypes.POINTER(ctypes.c_uint8)


def load_library(path: str | Path) -> ctypes.CDLL:
    """Load the libtsc.so at ``path`` and declare the entry points' signatures."""
    lib = ctypes.CDLL(str(path))
    lib.tsc_ctx_size.restype = ctypes.c_uint32
    lib.tsc_init.argtypes = [ctypes.c_void_p]
    lib.tsc_init.restype = None
    lib.tsc_solve.argtypes = [ctypes.c_void_p, _D, _D]
    lib.tsc_solve.restype = ctypes.c_int
    lib.tsc_solve_road.argtypes = [ctypes.c_void_p, _D, _D, _D]
    lib.tsc_solve_road.restype = ctypes.c_int
    lib.tsc_n_road.restype = ctypes.c_uint32
    lib.tsc_step.argtypes = [ctypes.c_void_p, _U8, _U8]
    lib.tsc_step.restype = ctypes.c_int
    lib.tsc_quantize_forces.argtypes = [_D, _D]
    lib.tsc_quantize_forces.restype = None
    lib.tsc_pack_command.argtypes = [ctypes.c_int32, ctypes.c_int32, _D, ctypes.c_int32, _U8]
    lib.tsc_pack_command.restype = None
    lib.tsc_crc8_p11.argtypes = [ctypes.c_uint16, _U8]
    lib.tsc_crc8_p11.restype = ctypes.c_uint8
    lib.tsc_saturate.argtypes = [_D, _D, _D]
    lib.tsc_saturate.restype = None
    lib.tsc_get_stats.argtypes = [ctypes.c_void_p, ctypes.POINTER(TscStats)]
    lib.tsc_get_stats.restype = None
    return lib


class CController:
    """Controller protocol on the generated C library (one tsc_ctx per instance).

    A library built with road preview (``tsc_n_road() > 0``: an MPC with preview_s > 0) needs
    ``road``: the Python MpcController it was generated from, whose road source
    (``road_forces(meas)``: the look-ahead sensor's road map, controller/mpc/road_map.py) gives
    R each cycle; the C solves with it (``tsc_solve_road``). Its ``preview_sensor`` is this
    controller's (the sensor an offline run emulates). The road source must not read the
    Python controller's own commands (the wheelbase preview does: refused)."""

    def __init__(self, lib_path: str | Path, name: str = "mpc-c",
                 road: MpcController | None = None) -> None:
        self.lib_path = Path(lib_path)
        self.lib = load_library(self.lib_path)
        self.name = name
        self.n_road = int(self.lib.tsc_n_road())
        if bool(self.n_road) != (road is not None):
            raise ValueError(f"CController {name}: the library reads {self.n_road} road preview "
                             f"values, so it needs the road source's MpcController exactly "
                             f"when that is > 0 (road given: {road is not None})")
        if road is not None:
            if road.formulation.n_road_in != self.n_road or road.preview is None:
                raise ValueError(f"CController {name}: the road source must be an MPC with a "
                                 f"preview of {self.n_road} values")
            if isinstance(road.preview, WheelbasePreview):
                raise ValueError(f"CController {name}: the wheelbase preview estimates from "
                                 "the Python controller's own commands; not generated")
        self._road = road
        self.preview_sensor = None if road is None else road.preview_sensor
        if road is not None:  # the design timing the daemon checks (worker controller_timing)
            self.settings = road.settings
        self._ctx = ctypes.create_string_buffer(int(self.lib.tsc_ctx_size()))
        self._x = np.zeros(N_STATES)
        self._u = np.zeros(N_DAMPERS)
        self._frames = (ctypes.c_uint8 * 40)()
        self._cmd = (ctypes.c_uint8 * 8)()
        self.last_return = 0
        self.reset()

    @classmethod
    def from_controller(cls, ctrl: MpcController, out_dir: str | Path | None = None,
                        name: str = "mpc-c", table_type: str = "double",
                        estimator: OnlineEstimator | None = None) -> CController:
        """Generate + compile the C library for ``ctrl`` and load it.

        Args:
            ctrl: an interior-point MpcController (export_controller checks the structure).
            out_dir: build directory (default: a new temporary one).
            name: the controller's name.
            table_type: 'double' or 'float' (the large model tables, emitter.emit).
            estimator: the library also gets this state estimator (``CEstimator(c.lib_path)``
                runs it, controller/codegen/ctypes_estimator.py).
        """
        out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="tsc_"))
        est = None if estimator is None else export_estimator(estimator)
        emit(export_controller(ctrl), out, table_type=table_type, estimator=est)
        return cls(build(out), name=name)

    @property
    def stats(self) -> TscStats:
        """A copy of the C controller's statistics (tsc_get_stats)."""
        out = TscStats()
        self.lib.tsc_get_stats(self._ctx, ctypes.byref(out))
        return out

    def reset(self) -> None:
        """tsc_init: clear the controller (and the road source) before a new run."""
        self.lib.tsc_init(self._ctx)
        if self._road is not None:
            self._road.reset()

    def command(self, meas: Measurement) -> np.ndarray:
        """tsc_solve on meas.x (22,), SI; its return code is kept in ``last_return``.

        Returns:
            (4,) N, FL FR RL RR, inside the passivity region at meas.x's damper velocities.
        """
        x = np.ascontiguousarray(meas.x, dtype=float)
        if x.shape != (N_STATES,):
            raise ValueError(f"CController.command: x must have shape ({N_STATES},), "
                             f"got {x.shape}")
        u = np.empty(N_DAMPERS)
        R = None
        if self._road is not None and np.isfinite(x).all():  # as MpcController.command
            R = self._road.road_forces(meas)
        if R is None:
            self.last_return = self.lib.tsc_solve(self._ctx, x.ctypes.data_as(_D),
                                                  u.ctypes.data_as(_D))
            return u
        R = np.ascontiguousarray(R, dtype=float)
        if R.shape != (self.n_road,):
            raise ValueError(f"CController.command: R must have shape ({self.n_road},), "
                             f"got {R.shape}")
        self.last_return = self.lib.tsc_solve_road(self._ctx, x.ctypes.data_as(_D),
                                                   R.ctypes.data_as(_D), u.ctypes.data_as(_D))
        return u

    def step(self, frames: list[bytes | bytearray]) -> tuple[bytes, int]:
        """tsc_step: the whole bus cycle with the passivity check and passive fallback.

        Args:
            frames: the five 8-byte TruckState frames, DBC order.

        Returns:
            (the 8-byte DamperCommand frame, its mode: TSC_MODE_* of templates/tsc.h).
        """
        if len(frames) != 5 or any(len(f) != 8 for f in frames):
            raise ValueError("CController.step: need five 8-byte TruckState frames")
        ctypes.memmove(self._frames, b"".join(bytes(f) for f in frames), 40)
        mode = self.lib.tsc_step(self._ctx, self._frames, self._cmd)
        return bytes(self._cmd), int(mode)

    def quantize_forces(self, forces: np.ndarray) -> np.ndarray:
        """(4,) N: what a receiver decodes of ``forces`` (4,) N sent in a DamperCommand frame."""
        f = np.ascontiguousarray(forces, dtype=float)
        out = np.empty(N_DAMPERS)
        self.lib.tsc_quantize_forces(f.ctypes.data_as(_D), out.ctypes.data_as(_D))
        return out



def cached_build(ctrl: MpcController, cache_dir: str | Path | None = None,
                 table_type: str = "double", estimator: OnlineEstimator | None = None) -> Path:
    """libtsc.so for ``ctrl``, generated and compiled once per distinct controller.

    The build directory is named after a hash of the exported tables and the templates.

    Args:
        cache_dir: where the build directories live (default: the temporary directory).
        table_type: 'double' or 'float' (emitter.emit).
        estimator: the library also gets this state estimator.

    Returns:
        The path of libtsc.so.
    """
    data = export_controller(ctrl)
    est = None if estimator is None else export_estimator(estimator)
    h = hashlib.sha256(table_type.encode())
    for name in (*TEMPLATE_FILES, *DAQP_TEMPLATE_FILES):
        h.update((TEMPLATES / name).read_bytes())
    h.update(SDIST_SHA256.encode())
    for d in (data.ints, data.floats):
        h.update(repr(sorted(d.items())).encode())
    for k, a in (*data.arrays.items(), *data.int_arrays.items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(a).tobytes())
    if est is not None:
        h.update(b"estimator")
        estimator_hash(est, h)
    root = Path(cache_dir) if cache_dir is not None else Path(tempfile.gettempdir())
    out = root / f"truck-hil-codegen-{h.hexdigest()[:16]}"
    lib = out / "libtsc.so"
    if not lib.exists():
        emit(data, out, table_type=table_type, estimator=est)
        build(out)
    return lib


C_NAMES = {"ipm": "mpc-c", "daqp": "mpc-daqp-c"}


def make_c_mpc(params, design=None, solver: str = "ipm") -> CController:
    """Registry-style factory: the generated C of ``make_mpc``'s controller on ``solver``.

    Args:
        params: the truck (plant) parameters.
        design: as make_mpc: None, a TruckParams or the options dict.
        solver: 'ipm' (mpc-c) or 'daqp' (mpc-daqp-c: DAQP's C library in the build).
    """
    if solver not in C_NAMES:
        raise ValueError(f"make_c_mpc: solver must be one of {', '.join(C_NAMES)}, got "
                         f"{solver!r}")
    return CController(cached_build(make_mpc(params, design, solver)), name=C_NAMES[solver])


def make_c_mpc_preview(params, design=None) -> CController:
    """Registry-style factory of ``mpc-preview-c``: the generated C of mpc-preview (the
    look-ahead sensor's MPC on the DAQP path, controller.registry), its road source in Python.

    Args:
        params: the truck (plant) parameters.
        design: as the mpc-preview factory (an options dict, a TruckParams or None).
    """
    from controller.registry import make_controller

    py = make_controller("mpc-preview", params, design)
    assert isinstance(py, MpcController)
    return CController(cached_build(py), name="mpc-preview-c", road=py)


def make_c_mpc_with_estimator(params, design=None, sensors=None, settings=None
                              ) -> tuple[CController, CEstimator]:
    """``make_c_mpc`` with the daemon's state estimator in the same generated library.

    The estimate of ``CEstimator.update`` is the state to give ``CController.command``.

    Args:
        params: the truck (plant) parameters.
        design: as make_mpc.
        sensors: the SensorParams of ``make_estimator`` (on the MPC's design parameters).
        settings: its EstimatorSettings.

    Returns:
        (C MPC, C estimator).
    """
    mpc = make_mpc(params, design, "ipm")
    est, _ = make_estimator(mpc.design_params, sensors, settings)
    lib = cached_build(mpc, estimator=est)
    return CController(lib, name="mpc-c"), CEstimator(lib)
