"""The generated C state estimator behind ``OnlineEstimator``'s interface, via ctypes.

``CEstimator.from_estimator(est)`` generates, compiles and loads the C estimator
(templates/tsc_est.c with ``export_estimator``'s tables) for a Python ``OnlineEstimator``;
``reset``/``update``/``x``/``innovation``/``innovation_std``/``channels`` behave as the Python
ones, so ``EstimatedStateSource`` (controller/estimation/source.py) and the sensor monitor run on
it unchanged. With the MPC: ``CController.from_controller(mpc, estimator=est)`` (or
``make_c_mpc_with_estimator``) builds one library holding both, and ``CEstimator(c.lib_path)``
runs the estimator of that library.
"""

from __future__ import annotations

import ctypes
import hashlib
import tempfile
import time
from pathlib import Path

import numpy as np

from controller.codegen.build import build
from controller.codegen.emitter import EST_TEMPLATE_FILES, TEMPLATES, emit_estimator
from controller.codegen.export import ExportData, export_estimator
from controller.estimation.model import EstimatorSettings
from controller.estimation.online import OnlineEstimator, make_estimator
from plant.params import TruckParams
from plant.sensors.model import CHANNELS, SPEED, SensorModel
from plant.sensors.params import SensorParams

_D = ctypes.POINTER(ctypes.c_double)


def load_estimator_library(path: str | Path) -> ctypes.CDLL:
    """Load the libtsc.so at ``path`` and declare its estimator entry points' signatures.

    Raises ValueError when the library has no state estimator.
    """
    lib = ctypes.CDLL(str(path))
    if not hasattr(lib, "tsc_est_update"):
        raise ValueError(f"codegen: {path} has no state estimator (emit it with estimator=)")
    lib.tsc_est_ctx_size.restype = ctypes.c_uint32
    lib.tsc_est_reset.argtypes = [ctypes.c_void_p, _D]
    lib.tsc_est_reset.restype = None
    lib.tsc_est_update.argtypes = [ctypes.c_void_p, _D, _D, _D, _D]
    lib.tsc_est_update.restype = None
    lib.tsc_est_get.argtypes = [ctypes.c_void_p, _D, _D, _D]
    lib.tsc_est_get.restype = None
    return lib


def _table(lib: ctypes.CDLL, name: str, n: int, ctype=ctypes.c_double) -> np.ndarray:
    return np.array((ctype * n).in_dll(lib, name)[:])


class CEstimator:
    """OnlineEstimator's interface on the generated C (one tsc_est_ctx per instance):
    readings (16,) in plant.sensors.model.CHANNELS order, SI, NaN = missing -> x (22,)."""

    def __init__(self, lib_path: str | Path) -> None:
        self.lib_path = Path(lib_path)
        self.lib = load_estimator_library(self.lib_path)
        self._ctx = ctypes.create_string_buffer(int(self.lib.tsc_est_ctx_size()))
        # dimensions from the library itself (tsc_est_dims: NREAD, NU, NZ, NY, NX, NF, NOUT)
        dims = _table(self.lib, "tsc_est_dims", 7, ctypes.c_int32)
        self.n_readings, n_u, self.n_z, ny, n_x = (int(d) for d in dims[:5])
        if (self.n_readings, n_u, n_x) != (len(CHANNELS), 4, 22):
            raise ValueError(f"codegen: {lib_path}: estimator dimensions {dims} do not fit "
                             f"{len(CHANNELS)} readings, 4 forces, 22 states")
        ch = _table(self.lib, "tsc_est_channels", ny, ctypes.c_int32)
        self.innovation_std = _table(self.lib, "tsc_est_innovation_std", ny)  # (NY,) SI
        self.channels: tuple[str, ...] = tuple(CHANNELS[int(i)] for i in ch)
        self.innovation = np.zeros(ny)
        self._x = np.zeros(n_x)
        self._r = np.zeros(self.n_readings)
        self._u = np.zeros(n_u)
        self._p = [a.ctypes.data_as(_D) for a in (self._r, self._u, self._x, self.innovation)]
        self.reset()

    @classmethod
    def from_estimator(cls, est: OnlineEstimator, out_dir: str | Path | None = None
                       ) -> CEstimator:
        """Generate + compile the C estimator for ``est`` alone and load it.

        Args:
            out_dir: build directory (default: a new temporary one).
        """
        out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="tsc_est_"))
        emit_estimator(export_estimator(est), out)
        return cls(build(out))

    @property
    def x(self) -> np.ndarray:
        """(22,) the estimate in plant.state.STATE_NAMES order, SI (overwritten each cycle)."""
        return self._x

    @property
    def z(self) -> np.ndarray:
        """(n_z,) copy of the Kalman filter's state."""
        z = np.zeros(self.n_z)
        self.lib.tsc_est_get(self._ctx, z.ctypes.data_as(_D), None, None)
        return z

    def reset(self, z0: np.ndarray | None = None) -> None:
        """tsc_est_reset: start again from ``z0`` (n_z,) (default: static equilibrium)."""
        if z0 is None:
            self.lib.tsc_est_reset(self._ctx, None)
        else:
            z = np.ascontiguousarray(z0, dtype=float)
            if z.shape != (self.n_z,):
                raise ValueError(f"CEstimator.reset: z0 must have shape ({self.n_z},)")
            self.lib.tsc_est_reset(self._ctx, z.ctypes.data_as(_D))
        self.lib.tsc_est_get(self._ctx, None, self._p[2], self._p[3])

    def update(self, readings: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """tsc_est_update: one estimator cycle.

        Args:
            readings: (16,) SI, CHANNELS order, NaN = missing.
            u_prev: (4,) N, FL FR RL RR, the command acting since the previous frame.

        Returns:
            (22,) the estimate, SI (a view: copy to keep).
        """
        self._r[:] = readings
        self._u[:] = u_prev
        self.lib.tsc_est_update(self._ctx, *self._p)
        return self._x

    @staticmethod
    def speed(readings: np.ndarray) -> float:
        """The speed channel of ``readings`` (16,), m/s (passed through, not filtered)."""
        return float(readings[SPEED])


class PairedEstimator:
    """OnlineEstimator's interface on a Python and a C estimator fed the same readings and
    command each cycle (for the equivalence tests and the bench): Python's estimate is handed
    on, ``c_x`` holds the C one. Records per cycle the inputs, both estimates, innovations and
    filter states (``rows``) and each call's perf_counter time (the order alternates)."""

    def __init__(self, py: OnlineEstimator, c: CEstimator) -> None:
        self.py, self.c = py, c
        self.inputs: list[tuple[np.ndarray, np.ndarray]] = []
        self.rows: list[tuple[np.ndarray, ...]] = []
        self.t_py: list[float] = []
        self.t_c: list[float] = []
        self.c_x = c.x.copy()

    @property
    def x(self) -> np.ndarray:
        """(22,) the Python estimate, SI."""
        return self.py.x

    @property
    def innovation(self) -> np.ndarray:
        """The Python estimator's innovation, SI."""
        return self.py.innovation

    def reset(self, z0: np.ndarray | None = None) -> None:
        """Reset both estimators to ``z0`` (n_z,) (default: static equilibrium)."""
        self.py.reset(z0)
        self.c.reset(z0)

    def update(self, readings: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Update both with ``readings`` (16,) and ``u_prev`` (4,) N; record the cycle.

        Returns:
            (22,) the Python estimate, SI.
        """
        self.inputs.append((np.array(readings, float), np.array(u_prev, float)))
        first, second = (self.py, self.c) if len(self.inputs) % 2 else (self.c, self.py)
        t0 = time.perf_counter()
        first.update(readings, u_prev)
        t1 = time.perf_counter()
        second.update(readings, u_prev)
        t2 = time.perf_counter()
        self.t_py.append(t1 - t0 if first is self.py else t2 - t1)
        self.t_c.append(t2 - t1 if first is self.py else t1 - t0)
        self.c_x = self.c.x.copy()
        self.rows.append((self.py.x.copy(), self.c_x, self.py.innovation.copy(),
                          self.c.innovation.copy(), self.py.z.copy(), self.c.z))
        return self.py.x


def estimator_hash(data: ExportData, h=None):
    """Update ``h`` (or start a sha256) with the estimator's templates and tables ``data``.

    Returns:
        The hash object.
    """
    h = h or hashlib.sha256()
    for name in EST_TEMPLATE_FILES:
        h.update((TEMPLATES / name).read_bytes())
    h.update(repr(sorted(data.ints.items())).encode())
    for k, a in (*data.arrays.items(), *data.int_arrays.items()):
        h.update(k.encode())
        h.update(np.ascontiguousarray(a).tobytes())
    return h


def make_c_estimator(params: TruckParams, sensors: SensorParams | None = None,
                     settings: EstimatorSettings | None = None,
                     cache_dir: str | Path | None = None) -> tuple[CEstimator, SensorModel]:
    """``make_estimator`` in C, for the same arguments.

    Args:
        cache_dir: where the build lives (default $TMPDIR), in
            truck-hil-codegen-est-<hash of tables and templates>.

    Returns:
        (CEstimator, SensorModel).
    """
    est, sm = make_estimator(params, sensors, settings)
    data = export_estimator(est)
    root = Path(cache_dir) if cache_dir is not None else Path(tempfile.gettempdir())
    out = root / f"truck-hil-codegen-est-{estimator_hash(data).hexdigest()[:16]}"
    lib = out / "libtsc.so"
    if not lib.exists():
        emit_estimator(data, out)
        build(out)
    return CEstimator(lib), sm
