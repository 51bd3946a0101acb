"""MpcController: the thesis's MPC behind the Controller protocol (controller/base.py).

Each call: state x_i (22, plant/state.py) -> predicted state at t_i + tau_c (Eq. 3.1) -> QP ->
solver -> u_i (4, N). The answer is always passive: the QP's sent input u_0 is constrained to the
inner passivity box at the predicted and the measured damper velocity; a final
``PassivityRegion.saturate`` at the measured velocity catches what remains (``stats.clipped``
counts how often it changed the answer by more than 1 mN). On solver failure or a non-finite
answer the controller emulates the passive damper (saturated) for that cycle.

The model comes from the *design* parameters (default: the loaded truck), the damper region
from the truck's own damper parameters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from controller.design_model import DesignModel, DesignOptions, build_design_model
from controller.mpc.daqp_solver import DaqpSolver
from controller.mpc.formulation import MpcFormulation
from controller.mpc.ipm import InteriorPointSolver, SolveResult
from controller.mpc.osqp_solver import OsqpSolver
from controller.mpc.prediction import RoadEstimator
from controller.mpc.settings import PRESETS, TUNED_SETTINGS, MpcSettings
from plant.damper_region import PassivityRegion
from plant.params import TruckParams, load_params
from plant.state import Measurement

if TYPE_CHECKING:
    from controller.mpc.road_map import LookAheadPreview, WheelbasePreview
    from plant.preview import PreviewParams


@dataclass
class MpcStats:
    """Per-call solver statistics (last call) and counters since reset, for the daemon."""

    calls: int = 0
    fallbacks: int = 0  # passive emulation used (solver failure / non-finite)
    clipped: int = 0  # final saturation changed the answer (> 1e-3 N)
    clip_max: float = 0.0  # N, largest change the final saturation made since reset
    budget_stops: int = 0
    last_iterations: int = 0
    last_solve_time: float = 0.0  # s, solver only
    last_call_time: float = 0.0  # s, whole command()
    last_status: str = ""
    last_switches: int = 0
    last_rs_rows: int = 0
    history: list[tuple[int, float]] = field(default_factory=list)  # (iters, solve s), if kept


class MpcController:
    """Model predictive controller with switched passivity constraints (thesis Chapter 3)."""

    def __init__(self, params: TruckParams, design_params: TruckParams | None = None, *,
                 solver: str = "ipm", settings: MpcSettings | None = None,
                 design_options: DesignOptions | None = None,
                 time_budget_s: float | None = None, keep_history: bool = False) -> None:
        if solver not in ("ipm", "osqp", "daqp"):
            raise ValueError(f"MpcController: solver must be 'ipm', 'osqp' or 'daqp', got "
                             f"{solver!r}")
        self.params = params
        self.design_params = design_params if design_params is not None else load_params()
        self.settings = st = settings or TUNED_SETTINGS
        self.model: DesignModel = build_design_model(self.design_params, design_options)
        self.region = PassivityRegion.from_params(params.dampers)
        self.formulation = MpcFormulation(self.model, self.region, st)
        self.road_estimator = (RoadEstimator(self.formulation, st.road)
                               if st.road is not None else None)
        self.solver_name = solver
        self.name = {"ipm": "mpc", "osqp": "mpc-osqp", "daqp": "mpc-daqp"}[solver]
        if solver == "ipm":
            self.solver: InteriorPointSolver | OsqpSolver | DaqpSolver = InteriorPointSolver(
                mu=st.mu, eta=st.eta, n_max=st.n_max)
        elif solver == "daqp":
            self.solver = DaqpSolver(self.formulation)
        else:
            self.solver = OsqpSolver(self.formulation)
        self.time_budget_s = time_budget_s
        self.keep_history = keep_history
        self.b_pass = self.model.b_pass
        # road source with road_forces(meas, formulation) -> R and reset() (road_map.py)
        self.preview: LookAheadPreview | WheelbasePreview | None = None
        self.preview_sensor: PreviewParams | None = None  # the sensor this controller expects
        self.stats = MpcStats()
        self._u_prev = np.zeros(4)
        self._z = np.zeros(self.formulation.n_internal)  # lag / ISO filter states (model)
        self.last_result: SolveResult | None = None
        reg = self.region
        self._sat_c = (reg.c_min, reg.c_max, reg.f_max)

    def _saturate(self, v: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, float]:
        """PassivityRegion.saturate(v, u) for finite v, u (4,) with the same IEEE operations
        (np.tanh on the array, the rest on Python floats: fewer numpy calls), and the largest
        change it made, N."""
        c_min, c_max, f_max = self._sat_c
        speed = np.abs(v)
        th = np.tanh(c_max * speed / f_max).tolist()
        out = u.tolist()
        change = 0.0
        for i, (sp, t, vi) in enumerate(zip(speed.tolist(), th, v.tolist(), strict=True)):
            hi = f_max * t
            lo = c_min * sp
            if hi < lo:
                lo = hi
            # signed bounds -sign(v) * (lo, hi), ordered: v > 0: (-hi, -lo); v < 0: (lo, hi)
            if vi > 0:
                lo, hi = -hi, -lo
            elif not vi < 0:
                lo = hi = 0.0
            ui = out[i]
            us = lo if ui < lo else (hi if ui > hi else ui)  # np.clip
            out[i] = us
            d = abs(us - ui)
            if d > change:
                change = d
        return np.array(out), change

    def reset(self) -> None:
        """Clear the previous command, internal states, statistics and the road source."""
        self._u_prev = np.zeros(4)
        self._z = np.zeros(self.formulation.n_internal)
        self.stats = MpcStats()
        self.last_result = None
        if self.road_estimator is not None:
            self.road_estimator.reset()
        if self.preview is not None:
            self.preview.reset()
        if isinstance(self.solver, OsqpSolver | DaqpSolver):
            self.solver.reset()

    def road_forces(self, meas: Measurement) -> np.ndarray | None:
        """R of Eq. P.1 for the cycle of ``meas``, from ``self.preview``.

        Returns:
            (n_road_in,) road forces over the preview, normalised by u_max; None without a road
            source (the QP then predicts with R = 0).
        """
        src = self.preview
        return None if src is None else src.road_forces(meas, self.formulation)

    def passive_force(self, v: np.ndarray) -> np.ndarray:
        """The fallback: passive emulation -b_pass v saturated onto the damper's region.

        Args:
            v: (4,) damper velocities, m/s, FL FR RL RR.

        Returns:
            (4,) N, FL FR RL RR.
        """
        return self.region.saturate(v, -self.b_pass * v)

    def command(self, meas: Measurement) -> np.ndarray:
        """One MPC cycle (module docstring): QP, solve, final saturation, or the fallback.

        Returns:
            (4,) N, FL FR RL RR: inside the passivity region at the measured damper velocity.
        """
        t0 = time.perf_counter()
        x = np.asarray(meas.x, dtype=float)
        v = x[11:15]
        st = self.stats
        st.calls += 1
        u = None
        qp = None
        est = self.road_estimator
        finite = bool(np.isfinite(x).all())
        if est is not None and finite:  # road-force states (prediction.py, Eq. D.2)
            self._z[:est.nr] = est.update(x, self._u_prev / self.formulation.u_max)
        z_now = self._z
        if finite:
            try:
                f, u_prev_n = self.formulation, self._u_prev / self.formulation.u_max
                if f.n_preview:
                    qp = f.qp(x, u_prev_n, v, self._z, self.road_forces(meas))
                else:
                    qp = f.qp(x, u_prev_n, v, self._z)
                res = self.solver.solve(qp, self.time_budget_s)
                self.last_result = res
                st.last_iterations, st.last_solve_time = res.iterations, res.elapsed
                st.last_status, st.last_switches = res.status, res.switches
                st.last_rs_rows = qp.A_rs.shape[0]
                st.budget_stops += res.status == "budget"
                if self.keep_history:
                    st.history.append((res.iterations, res.elapsed))
                if res.success:
                    u = res.U[:4] * self.formulation.u_max
            except (np.linalg.LinAlgError, ValueError, FloatingPointError):
                st.last_status = "failed"
                u = None
        if u is None or not np.isfinite(u).all():
            st.fallbacks += 1
            v_safe = np.where(np.isfinite(v), v, 0.0)
            u = self.passive_force(v_safe)
        else:
            u_sat, change = self._saturate(v, u)  # v finite here (finite x)
            if change > 1e-3:
                st.clipped += 1
                st.clip_max = max(st.clip_max, change)
            u = u_sat
        um = self.formulation.u_max
        if qp is not None and np.isfinite(qp.x0).all():
            self._z = self.formulation.next_internal(qp.x0, u / um)
        else:
            x_safe = np.where(np.isfinite(x), x, 0.0)
            x0 = self.formulation.predict_x0(x_safe, self._u_prev / um, self._z)
            self._z = self.formulation.next_internal(x0, u / um)
        if est is not None:
            if finite:
                est.remember(x, z_now)
            else:
                est.reset()
        self._u_prev = u.copy()
        st.last_call_time = time.perf_counter() - t0
        return u


def make_mpc(params: TruckParams, design=None, solver: str = "ipm") -> MpcController:
    """Registry factory of the MPC.

    Args:
        params: the truck (plant) parameters; the damper region comes from them.
        design: None (design model from the loaded truck), a TruckParams
            (``--design-params FILE``), or a dict with optional keys 'design_params'
            (TruckParams), 'preset' (a key of PRESETS, default 'tuned'), 'settings'
            (MpcSettings, overrides the preset), 'tau_c' (s, the actuation delay to design
            for, overrides the settings'), 'time_budget_s' (s), 'preview' (PREVIEW_KINDS) with
            'road_estimate' (ROAD_ESTIMATES, attach_preview).
        solver: 'ipm', 'osqp' or 'daqp'.
    """
    if design is None or isinstance(design, TruckParams):
        return MpcController(params, design, solver=solver)
    if isinstance(design, dict):
        unknown = set(design) - {"design_params", "settings", "time_budget_s", "preset",
                                 "preview", "road_estimate", "tau_c"}
        if unknown:
            raise ValueError(f"mpc design options: unknown key(s) {', '.join(sorted(unknown))}")
        preset = design.get("preset", "tuned")
        if preset not in PRESETS:
            raise ValueError(f"mpc design options: preset must be one of "
                             f"{', '.join(PRESETS)}, got {preset!r}")
        settings = design.get("settings") or PRESETS[preset]
        if design.get("tau_c") is not None:
            settings = replace(settings, tau_c=float(design["tau_c"]))
        ctrl = MpcController(params, design.get("design_params"), solver=solver,
                             settings=settings, time_budget_s=design.get("time_budget_s"))
        if design.get("preview") is not None:
            attach_preview(ctrl, design["preview"], design.get("road_estimate"))
        return ctrl
    raise ValueError(f"mpc design_params: expected TruckParams, dict or None, got {design!r}")


PREVIEW_KINDS = ("oracle", "sensor", "wheelbase")
# How the 'sensor' preview turns profiles into the road (docs/control.md, "Headroom"):
# 'smoothed' the MAP road of controller/mpc/road_estimate.py with the design road class's
# prior, 'adaptive' the same with the prior's roughness estimated from the profiles (Eq. R.5:
# smooth roads keep the sensor's noise out, bumps are rounded more), 'fused' the cell-wise mean
# of the profiles (road_map.py).
ROAD_ESTIMATES = ("smoothed", "adaptive", "fused")
DEFAULT_ROAD_ESTIMATE = "smoothed"


def attach_preview(ctrl: MpcController, kind: str,
                   road_estimate: str | None = None) -> MpcController:
    """Give ``ctrl`` its road source (road_map.py, road_estimate.py) and name.

    For 'oracle' and 'sensor' also the preview sensor it expects on the truck
    (``preview_sensor``: plant/params/preview_oracle.yaml, preview.yaml; offline runs attach
    it, hil/offline.py).

    Args:
        ctrl: an MPC built with MpcSettings.preview_s > 0.
        kind: one of PREVIEW_KINDS.
        road_estimate: one of ROAD_ESTIMATES, for 'sensor' only (None: the default).

    Returns:
        ``ctrl``, changed in place.
    """
    from controller.mpc.road_estimate import SmoothedPreview, SmootherSettings
    from controller.mpc.road_map import LookAheadPreview, WheelbasePreview
    from plant.preview import DEFAULT_PREVIEW, ORACLE_PREVIEW, load_preview

    if kind not in PREVIEW_KINDS:
        raise ValueError(f"mpc design options: preview must be one of "
                         f"{', '.join(PREVIEW_KINDS)}, got {kind!r}")
    if road_estimate is not None and (road_estimate not in ROAD_ESTIMATES or kind != "sensor"):
        raise ValueError(f"mpc design options: road_estimate must be one of "
                         f"{', '.join(ROAD_ESTIMATES)}, with preview 'sensor'; got "
                         f"{road_estimate!r} with preview {kind!r}")
    if not ctrl.formulation.n_preview:
        raise ValueError("mpc design options: preview needs settings with preview_s > 0")
    if kind == "wheelbase":
        ctrl.preview = WheelbasePreview(ctrl)
    elif kind == "oracle":
        ctrl.preview = LookAheadPreview(ctrl)
        ctrl.preview_sensor = load_preview(ORACLE_PREVIEW)
    else:
        ctrl.preview_sensor = sensor = load_preview(DEFAULT_PREVIEW)
        est = road_estimate or DEFAULT_ROAD_ESTIMATE
        if est in ("smoothed", "adaptive"):
            ctrl.preview = SmoothedPreview(ctrl, sensor.height_noise, SmootherSettings(
                adaptive_prior=est == "adaptive"))
        else:
            ctrl.preview = LookAheadPreview(ctrl)
    ctrl.name = f"mpc-{'oracle' if kind == 'oracle' else 'preview'}" + (
        "-wheelbase" if kind == "wheelbase" else "")
    return ctrl
