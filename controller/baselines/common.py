"""Shared pieces of the baseline controllers: corner kinematics from the measured state.

The 22-state of plant/state.py holds relative coordinates only (Eq. 2.10). The absolute
vertical velocity of the chassis ("sprung") point and of the axle ("unsprung") point at each
damper comes from the design model's transformation T (controller/design_model.py, Eq. 2.10):
x~ = T^-1 x gives the absolute DoFs [z12, phi12, z34, phi34, z_t, phi_tf, phi_tr, theta_t, ...],
and the rows of T for y_1..y_4 split into a chassis part S and an axle part -U:

    y_i = S_i x~_DoF - U_i x~_DoF,   v_sprung = S Td^-1 x', v_unsprung = U Td^-1 x'

(x' = the 11 rate states, Td the 11x11 block of T). So v_sprung - v_unsprung is the measured
damper velocity exactly. The corner velocities only depend on the damper half spacings and the
wheelbase (the chassis is rigid in pitch and heave, two bodies in roll), not on the trailer
projection's shift of the reference point.

Sprung acceleration (needed by ADD, Savaresi 2007): the 22-state carries no accelerations. We
use the design model's prediction x'' = A x + B u_prev (the semi-active system, c_b = 0, so B
carries the full damper force; u_prev = the last force commanded). The chassis corner
accelerations then do not depend on the (unknown) road: the tyres act on the axles only.
The alternative ``acc_source="difference"`` is a backward difference of the corner velocity
over the controller period (noisier, one sample late).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np

from controller.design_model import N_DOF, DesignModel, build_design_model
from plant.damper_region import PassivityRegion
from plant.params import TruckParams, load_params
from plant.state import DEFL_RATE, N_DAMPERS, N_STATES, Measurement

_AXLE_DOFS = (0, 1, 2, 3)  # z12, phi12, z34, phi34 in x~_DoF (design_model Eq. 2.2)


def design_params_or_default(design: object) -> TruckParams:
    """The TruckParams a baseline designs from: ``design`` if it is one, else the loaded truck.

    Same default as the MPC (controller/mpc/controller.py), so a comparison uses one design model.
    """
    return design if isinstance(design, TruckParams) else load_params()


def options_from(design: object) -> dict:
    """Controller options when the registry passes a dict as design_params (else empty)."""
    return dict(design) if isinstance(design, dict) else {}


def design_truck(design: object) -> TruckParams | None:
    """The TruckParams a registry design_params names: itself, or a dict's 'design_params'
    (controller.registry.make_controller wraps one so as to add the option 'tau_c'); else
    None (the loaded truck)."""
    if isinstance(design, dict):
        design = design.get("design_params")
    return design if isinstance(design, TruckParams) else None


def parallel_passive(v_rel: np.ndarray, c_p: np.ndarray) -> np.ndarray:
    """Force (N) of a passive damper c_p (N*s/m) in parallel: -c_p v_rel (m/s)."""
    return -np.asarray(c_p) * np.asarray(v_rel, dtype=float)


@dataclass(frozen=True)
class CornerKinematics:
    """Linear maps from the 22-state to absolute vertical corner velocities/accelerations.

    sprung, unsprung: (4, 22) matrices; v_s = sprung @ x (m/s) at the chassis point above damper
    i, v_u = unsprung @ x at the axle point below it (FL, FR, RL, RR). A, B: the design model's
    semi-active relative system (x' = A x + B u, SI units) for the acceleration prediction.
    """

    sprung: np.ndarray
    unsprung: np.ndarray
    A: np.ndarray
    B: np.ndarray

    @classmethod
    def from_model(cls, model: DesignModel) -> CornerKinematics:
        """The maps of ``model``: its T (Eq. 2.10) and semi-active relative system (c_b = 0)."""
        T = model.transformation()
        Td = T[:N_DOF, :N_DOF]
        Td_inv = np.linalg.inv(Td)
        rows = Td[:N_DAMPERS]
        axle = np.zeros_like(rows)
        axle[:, _AXLE_DOFS] = -rows[:, _AXLE_DOFS]  # y_i = chassis part - axle part
        chassis = rows + axle
        S = np.zeros((N_DAMPERS, N_STATES))
        U = np.zeros((N_DAMPERS, N_STATES))
        S[:, N_DOF:] = chassis @ Td_inv
        U[:, N_DOF:] = axle @ Td_inv
        sys = model.relative(cb=0.0)
        return cls(sprung=S, unsprung=U, A=sys.A, B=sys.B)

    def velocities(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Absolute vertical corner velocities.

        Args:
            x: (22,) measured state, SI.

        Returns:
            (v_sprung, v_unsprung), each (4,) m/s, FL FR RL RR, positive up.
        """
        return self.sprung @ x, self.unsprung @ x

    def sprung_acceleration(self, x: np.ndarray, u_prev: np.ndarray) -> np.ndarray:
        """Predicted chassis-corner vertical acceleration from x' = A x + B u_prev.

        Args:
            x: (22,) measured state, SI.
            u_prev: (4,) damper force, N.

        Returns:
            (4,) m/s^2, FL FR RL RR, positive up.
        """
        xdot = self.A @ x + self.B @ u_prev
        return self.sprung @ xdot


class BaselineBase:
    """Common state handling: kinematics, damper region, final saturation, reset."""

    name = "baseline"

    def __init__(self, params: TruckParams, design: TruckParams | None = None) -> None:
        self.params = params
        self.design_params = design_params_or_default(design)
        self.model = build_design_model(self.design_params)
        self.kin = CornerKinematics.from_model(self.model)
        self.region = PassivityRegion.from_params(params.dampers)
        self.b_pass = self.model.b_pass.copy()  # (4,) N*s/m, passive damper of the design truck
        self._u_prev = np.zeros(N_DAMPERS)

    def tuned_gain(self, value: float | np.ndarray | None, ratio: float,
                   what: str) -> np.ndarray:
        """A per-damper gain (4,) N*s/m: ``value``, or ``ratio`` * b_pass when it is None.

        Raises:
            ValueError: the gain is not finite and >= 0 (message names ``what``).
        """
        return per_damper(ratio * self.b_pass if value is None else value, what)

    def reset(self) -> None:
        """Forget the previous command."""
        self._u_prev = np.zeros(N_DAMPERS)

    def demand(self, meas: Measurement, x: np.ndarray) -> np.ndarray:
        """The unsaturated force demand; subclasses implement the control law.

        Args:
            meas: the measurement x comes from.
            x: (22,) measured state, SI, all finite.

        Returns:
            (4,) N, FL FR RL RR (a non-finite entry becomes the passive demand -b_pass v).
        """
        raise NotImplementedError

    def command(self, meas: Measurement) -> np.ndarray:
        """The damper command for one measurement: the law's demand, limited (limit()).

        A non-finite state emulates the passive damper on the finite velocities (0 N elsewhere).

        Args:
            meas: the measurement; meas.x must be (22,).

        Returns:
            (4,) N, FL FR RL RR (positive = expanding); kept as the previous command.
        """
        x = np.asarray(meas.x, dtype=float)
        if x.shape != (N_STATES,):
            raise ValueError(f"{self.name}: measurement x has shape {x.shape}, "
                             f"expected ({N_STATES},)")
        v = x[DEFL_RATE]
        if not np.all(np.isfinite(x)):
            # Non-finite state: emulate the passive damper on what is finite (0 N elsewhere).
            v_safe = np.where(np.isfinite(v), v, 0.0)
            u = self.region.saturate(v_safe, -self.b_pass * v_safe)
        else:
            u_des = self.demand(meas, x)
            u_des = np.where(np.isfinite(u_des), u_des, -self.b_pass * v)
            u = self.limit(v, u_des)
        self._u_prev = u
        return u

    def limit(self, v: np.ndarray, u_des: np.ndarray) -> np.ndarray:
        """The command sent for a demand: saturated onto the passivity region (Alg. 1).

        Args:
            v: (4,) damper velocity, m/s.
            u_des: (4,) demand, N.

        Returns:
            (4,) N, as the semi-active damper would apply the demand.
        """
        return self.region.saturate(v, u_des)


class ParallelPassiveBase(BaselineBase):
    """A law on the corner velocities plus a passive damper ``c_p`` (4,) N*s/m in parallel."""

    c_p: np.ndarray

    def law(self, v_s: np.ndarray, v_u: np.ndarray, v_rel: np.ndarray) -> np.ndarray:
        """The law's force demand without the parallel damper; subclasses implement it.

        Args:
            v_s, v_u: (4,) absolute vertical chassis- and axle-point velocities, m/s.
            v_rel: (4,) damper velocity, m/s.

        Returns:
            (4,) N.
        """
        raise NotImplementedError

    def demand(self, meas: Measurement, x: np.ndarray) -> np.ndarray:
        """The law plus the parallel passive demand: (4,) N before saturation
        (arguments as ``BaselineBase.demand``)."""
        v_s, v_u = self.kin.velocities(x)
        v_rel = x[DEFL_RATE]
        return self.law(v_s, v_u, v_rel) + parallel_passive(v_rel, self.c_p)


_Baseline = TypeVar("_Baseline", bound=BaselineBase)


def make_with_options(cls: Callable[..., _Baseline], params: TruckParams, design: object,
                      *names: str) -> _Baseline:
    """A registry factory's body: ``cls`` on ``params`` with its options from ``design``.

    Args:
        cls: the controller class; takes (params, design, **options).
        design: the registry's design_params: a TruckParams to design from, or a dict of
            options (missing ones are passed as None: the tuned defaults).
        names: the keyword options ``cls`` takes from the dict.
    """
    opts = options_from(design)
    return cls(params, design if isinstance(design, TruckParams) else None,
               **{name: opts.get(name) for name in names})


def per_damper(value: float | np.ndarray, what: str) -> np.ndarray:
    """Broadcast a gain to (4,) and check it is finite and non-negative.

    Args:
        value: scalar or (4,) FL FR RL RR, N*s/m.
        what: its name in the error message.

    Returns:
        (4,) N*s/m, a copy.
    """
    arr = np.broadcast_to(np.asarray(value, dtype=float), (N_DAMPERS,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{what} must be finite and >= 0 (4 values FL, FR, RL, RR), got {arr}")
    return arr
