"""Controller factories by name: ``make_controller(name, params, design_params=None)``.

Adding a controller is one line in ``CONTROLLERS``: a factory ``(params, design_params)``
returning an object with the Controller protocol (controller/base.py). ``params`` is the truck
(plant) parameter set; ``design_params`` is whatever the controller designs from: the design
model's TruckParams (``--design-params FILE`` in simulate/evaluate), a dict of options, or None.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from controller.base import (
    ACTIVE,
    SEMI_ACTIVE,
    Controller,
    actuator_of,
    offline_reason,
    reads_oracle,
)
from controller.simple import ConstantForceController, PassiveController
from plant.params import TruckParams

Factory = Callable[[TruckParams, Any], Controller]


def _constant(params: TruckParams, design: Any = None) -> Controller:
    """design_params: {'force': N (scalar or 4 values)}, default 0 N (the region's lower limit)."""
    force = design.get("force", 0.0) if isinstance(design, dict) else 0.0
    return ConstantForceController(force=force)


def _passive(params: TruckParams, design: Any = None) -> Controller:
    """The passive damper emulated through the semi-active damper (design_params unused)."""
    return PassiveController.from_params(params)


def _baseline(name: str, delay_designed: bool = False) -> Factory:
    """Factory for a baseline controller (imported lazily: start-up stays cheap);
    ``delay_designed``: its law predicts over the actuation delay (option 'tau_c')."""

    def factory(params: TruckParams, design: Any = None) -> Controller:
        """The baseline for truck ``params`` with the baseline's ``design`` options."""
        from controller.baselines import make

        return make(name, params, design)

    if delay_designed:
        factory.delay_designed = True  # type: ignore[attr-defined]  # option 'tau_c'
    return factory


def _mpc(solver: str) -> Factory:
    """Factory for the MPC with the given solver path ('ipm' or 'osqp'), imported lazily."""

    def factory(params: TruckParams, design: Any = None) -> Controller:
        """The MPC on this solver for truck ``params``; ``design``: None, TruckParams or dict."""
        from controller.mpc import make_mpc

        return make_mpc(params, design, solver)

    factory.delay_designed = True  # type: ignore[attr-defined]  # option 'tau_c'
    return factory


# The preset each preview MPC starts from (controller/mpc/formulation.py PRESETS).
DEFAULT_PRESET = {"oracle": "preview", "sensor": "preview-sensor", "wheelbase": "preview"}


def _mpc_preview(kind: str) -> Factory:
    """Factory for the MPC with road preview ('oracle', 'sensor', 'wheelbase'; design dict
    options of make_mpc, 'settings' defaulting to the preview preset), on the exact DAQP path
    (with preview the exact answer is worth it over the 8-iteration IP: docs/control.md)."""

    def factory(params: TruckParams, design: Any = None) -> Controller:
        """The preview MPC for truck ``params``; ``design``: options dict, TruckParams or None."""
        from controller.mpc import make_mpc
        from controller.mpc.settings import PRESETS

        opts = dict(design) if isinstance(design, dict) else (
            {} if design is None else {"design_params": design})
        opts.setdefault("preset", DEFAULT_PRESET[kind])
        if opts.get("settings") is None:
            opts["settings"] = PRESETS[opts["preset"]]
        opts["preview"] = kind
        return make_mpc(params, opts, "daqp")

    factory.preview_oracle = kind == "oracle"  # type: ignore[attr-defined]  # offline only
    factory.delay_designed = True  # type: ignore[attr-defined]  # option 'tau_c'
    return factory


def _mpc_c(solver: str) -> Factory:
    """Factory for the MPC as generated C99 (controller/codegen) on ``solver`` ('ipm' or
    'daqp'), built with gcc and called via ctypes."""

    def factory(params: TruckParams, design: Any = None) -> Controller:
        """The generated C MPC for truck ``params``; ``design`` as make_mpc."""
        from controller.codegen.ctypes_controller import make_c_mpc

        return make_c_mpc(params, design, solver)

    factory.delay_designed = True  # type: ignore[attr-defined]  # option 'tau_c'
    return factory


def _mpc_preview_c(params: TruckParams, design: Any = None) -> Controller:
    """mpc-preview as generated C (the DAQP path) with its road source in Python."""
    from controller.codegen.ctypes_controller import make_c_mpc_preview

    return make_c_mpc_preview(params, design)


_mpc_preview_c.delay_designed = True  # type: ignore[attr-defined]  # option 'tau_c'

# The generated C MPCs (controller/codegen: gcc at first use, one ctypes call per cycle).
C_CONTROLLERS = ("mpc-c", "mpc-daqp-c", "mpc-preview-c")

CONTROLLERS: dict[str, Factory] = {
    "passive": _passive,
    "constant": _constant,
    "skyhook": _baseline("skyhook"),
    "groundhook": _baseline("groundhook"),
    "hybrid": _baseline("hybrid"),
    "clipped-lq": _baseline("clipped-lq", delay_designed=True),
    "sh-add": _baseline("sh-add", delay_designed=True),
    "active-lq": _baseline("active-lq", delay_designed=True),
    "mpc": _mpc("ipm"),
    "mpc-osqp": _mpc("osqp"),
    "mpc-daqp": _mpc("daqp"),
    "mpc-c": _mpc_c("ipm"),
    "mpc-daqp-c": _mpc_c("daqp"),
    "mpc-oracle": _mpc_preview("oracle"),
    "mpc-preview": _mpc_preview("sensor"),
    "mpc-preview-wheelbase": _mpc_preview("wheelbase"),
    "mpc-preview-c": _mpc_preview_c,
}


# The controllers that predict over the actuation delay: their factory is marked
# ``delay_designed`` and takes the design option 'tau_c' (s).
DELAY_DESIGNED = frozenset(n for n, f in CONTROLLERS.items()
                           if getattr(f, "delay_designed", False))


def make_controller(name: str, params: TruckParams, design_params: Any = None,
                    tau_c: float | None = None) -> Controller:
    """Build the controller registered under ``name``.

    Args:
        name: a key of CONTROLLERS (ValueError lists the known names).
        params: the truck (plant) parameter set.
        design_params: what the controller designs from (module docstring), or None.
        tau_c: s, the actuation delay of the loop it runs in (the daemon's
            timing.actuation_delay): a DELAY_DESIGNED controller predicts over it; None: its
            preset's (dbc/timing.py). Others ignore it.

    Returns:
        The controller (TypeError if the factory returned no Controller).
    """
    try:
        factory = CONTROLLERS[name]
    except KeyError:
        known = ", ".join(sorted(CONTROLLERS))
        raise ValueError(f"unknown controller {name!r} (known: {known})") from None
    if tau_c is not None and name in DELAY_DESIGNED:
        design_params = ({**design_params, "tau_c": tau_c} if isinstance(design_params, dict)
                         else {"design_params": design_params, "tau_c": tau_c})
    ctrl = factory(params, design_params)
    if not isinstance(ctrl, Controller):
        raise TypeError(f"factory for {name!r} returned {type(ctrl).__name__}, not a Controller")
    return ctrl


def registered_actuator(name: str) -> str:
    """The actuator registry controller ``name`` declares, without building it.

    Returns:
        Its factory's ``actuator`` attribute, a baseline's module ACTUATOR
        (controller/baselines), else 'semi-active' (also for a name that is not registered:
        the registry refuses it).
    """
    from controller.baselines import BASELINES, actuator

    factory = CONTROLLERS.get(name)
    if factory is None:
        return SEMI_ACTIVE
    if hasattr(factory, "actuator"):
        return actuator_of(factory)
    return actuator(name) if name in BASELINES else SEMI_ACTIVE


def registered_offline_only(name: str) -> str:
    """:func:`offline_only` for registry controller ``name``, without building it.

    Reads its declared actuator (:func:`registered_actuator`) and its factory's
    ``preview_oracle``.

    Returns:
        The reason, or '' if the truck can run it (also for a name that is not registered: the
        registry refuses it).
    """
    factory = CONTROLLERS.get(name)
    if factory is None:
        return ""
    return offline_reason(name, registered_actuator(name) == ACTIVE, reads_oracle(factory))
